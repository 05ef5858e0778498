# A bus motoekf did not define: a Bosch MM7.10 IMU (0x174, 0x178, 0x17C) in the layout of Bosch
# Engineering's public driver (off_highway_sensor_drivers, off_highway_mm7p10), and ABS wheel speeds
# in m/s (0x1A0). Units come from dbc/mm710_abs.dbc (°/s, g, m/s).
bus:
  interface: socketcan
  channel: can0

dbc: mm710_abs.dbc              # beside this file, else the one packaged with motoekf

inputs:
  gyro_x: {signal: MM7_TX2.RollRate, invert: true}   # sent with the opposite sign to the right-hand rule
  gyro_y: MM7_TX3.PitchRate
  gyro_z: MM7_TX1.YawRate
  accel_x: MM7_TX2.AX
  accel_y: MM7_TX1.AY
  accel_z: MM7_TX3.AZ
  # speed_kind: wheel_rotation (the default: the wheel's rate times a nominal radius, as ABS units send it;
  # scaled for the rolling radius at lean by vehicle.<wheel>.crown_radius_m) or ground (a unit that sends the
  # speed over the ground already, corrected for lean: taken as it is)
  front_wheel: {speed: ABS_WHEEL_SPEED.FrontWheelSpeed, speed_kind: wheel_rotation}
  rear_wheel: {speed: ABS_WHEEL_SPEED.RearWheelSpeed, speed_kind: wheel_rotation}
  # End-to-end protection of the IMU frames (README "E2E protection"): the three frames of one
  # sample carry the same 4-bit message counter (group imu) and a status nibble per signal, whose
  # bits 0-2 say "IMU not available", "signal failure", "initialisation in progress": 0 and 8 are
  # usable. A frame failing a check is dropped and counted; the step whose sample lost a frame is
  # InputRejected (not valid, no estimator step).
  # The CRC in byte 7: Bosch's public driver does not check it and does not give its algorithm.
  # CRC-8/SAE-J1850 over bytes 0-6 and the frame ID (two bytes, little-endian, after the data) is an
  # assumption here: check it against your unit's data sheet. If E2eCrcErrors counts every frame
  # (replay warns that no step was valid), your unit's CRC differs: remove the crc lines.
  e2e:
    MM7_TX1:
      counter: {signal: TX1Counter, group: imu}
      crc: {signal: TX1Crc, algorithm: CRC-8/SAE-J1850, data_id: 0x0174, bytes: [0, 6]}
      status: {YawRateStatus: [0, 8], AYStatus: [0, 8]}
    MM7_TX2:
      counter: {signal: TX2Counter, group: imu}
      crc: {signal: TX2Crc, algorithm: CRC-8/SAE-J1850, data_id: 0x0178, bytes: [0, 6]}
      status: {RollRateStatus: [0, 8], AXStatus: [0, 8]}
    MM7_TX3:
      counter: {signal: TX3Counter, group: imu}
      crc: {signal: TX3Crc, algorithm: CRC-8/SAE-J1850, data_id: 0x017C, bytes: [0, 6]}
      status: {PitchRateStatus: [0, 8], AZStatus: [0, 8]}

imu_mounting: {x: +x, y: +y, z: +z}
trigger: MM7_TX3

stale_after_s:
  imu: 0.05
  wheels: 0.10

outputs:
  attitude: MOTOEKF_ATTITUDE
  diagnostics: [MOTOEKF_DIAG, MOTOEKF_BUS_CHECKS]  # the E2E counters in MOTOEKF_BUS_CHECKS

estimator:
  preset: experimental

vehicle:
  speed_source: front
