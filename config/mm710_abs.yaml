# A bus motoekf did not define: a Bosch MM7.10-style IMU (0x174, 0x178, 0x17C)
# and ABS wheel speeds in m/s (0x1A0). Units come from dbc/mm710_abs.dbc (°/s, g, m/s).
bus:
  interface: socketcan
  channel: can0

dbc: ../dbc/mm710_abs.dbc

inputs:
  gyro_x: MM7_TX2.RollRate
  gyro_y: MM7_TX3.PitchRate
  gyro_z: MM7_TX1.YawRate
  accel_x: MM7_TX2.AX
  accel_y: MM7_TX1.AY
  accel_z: MM7_TX3.AZ
  front_wheel: {speed: ABS_WHEEL_SPEED.FrontWheelSpeed}
  rear_wheel: {speed: ABS_WHEEL_SPEED.RearWheelSpeed}

imu_mounting: {x: +x, y: +y, z: +z}
trigger: MM7_TX3

stale_after_s:
  imu: 0.05
  wheels: 0.10

outputs:
  attitude: MOTOEKF_ATTITUDE
  diagnostics: MOTOEKF_DIAG

estimator:
  preset: experimental

vehicle:
  speed_source: front
