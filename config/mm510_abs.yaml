# A Bosch MM5.10 (5-axis: yaw rate + AY, roll rate + AX, AZ; no pitch-rate gyro) and an ABS unit's wheel
# speeds, read from cantools' own test DBC (dbc/mm510_abs.dbc = cantools tests/files/dbc/abs.dbc at c1dcd39,
# MIT, Copyright (c) 2015-2019 Erik Moqvist: the notice is in motoekf's LICENSE), not written for motoekf. The output goes in
# motoekf's own messages. The roll rate's sign is the right-hand rule's here: the DBC does not say, and the
# MM7.10's driver negates its roll rate; check yours (`motoekf calibrate` on a ride, or a lean on the stand).
bus: {interface: socketcan, channel: can0}
dbc: [mm510_abs.dbc, motoekf.dbc]
inputs:
  gyro_x: MM5_10_TX2.Roll_Rate
  gyro_z: MM5_10_TX1.Yaw_Rate   # no gyro_y: the MM5.10 has no pitch-rate gyro
  accel_x: MM5_10_TX2.AX1
  accel_y: MM5_10_TX1.AY1
  accel_z: MM5_10_TX3.AZ
  front_wheel: {speed: BREMSE_33.whlspeed_FL, speed_kind: wheel_rotation}
  rear_wheel: {speed: BREMSE_33.whlspeed_RL, speed_kind: wheel_rotation}
trigger: MM5_10_TX3
outputs:
  attitude: MOTOEKF_ATTITUDE
  diagnostics: MOTOEKF_DIAG
