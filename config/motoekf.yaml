# motoekf on the bike: the motoekf DBC on SocketCAN can0.
# Relative paths are relative to this file. Angles in degrees here, SI inside.
bus:
  interface: socketcan          # any python-can interface (socketcan, virtual, pcan, kvaser, ...)
  channel: can0
  options: {}                   # extra keyword arguments for can.Bus (bitrate, fd, ...)

# The bus definition(s), by file name: beside this file first, else the ones packaged with
# motoekf (motoekf.dbc, mm710_abs.dbc). A list merges several (DBC or ARXML) into one bus,
# e.g. a vendor's and ours: [bike.dbc, motoekf.dbc]; a frame ID or message name defined
# twice is refused.
dbc: motoekf.dbc

# Which message and signal feeds each input. Units come from the DBC unit
# strings (deg/s, rad/s, m/s^2, g, m/s, km/h); an unknown unit needs
# {signal: MSG.SIG, scale: FACTOR_TO_SI}. invert: true negates a signal and keeps its unit:
# the Bosch MM7.10's roll rate, sent against the right-hand rule, is
#   gyro_x: {signal: MM7_TX2.RollRate, invert: true}
# Multiplexed signals cannot be inputs.
inputs:
  gyro_x: IMU_GYRO.GyroX
  gyro_y: IMU_GYRO.GyroY
  gyro_z: IMU_GYRO.GyroZ
  accel_x: IMU_ACCEL.AccelX
  accel_y: IMU_ACCEL.AccelY
  accel_z: IMU_ACCEL.AccelZ
  front_wheel:
    tooth_count: WHEEL_FRONT.FrontToothCount   # cumulative, wraps at 2^16
    edge_time: WHEEL_FRONT.FrontEdgeTime       # latest tooth edge, us, wraps at 2^32
  rear_wheel:
    tooth_count: WHEEL_REAR.RearToothCount
    edge_time: WHEEL_REAR.RearEdgeTime
  # a wheel may give a ready speed instead:  front_wheel: {speed: ABS_SPEED.Front}

# How the IMU is mounted: each body axis (x forward, y left, z up) as a signed sensor axis.
imu_mounting: {x: +x, y: +y, z: +z}
# What is left after that mapping: the sensor's orientation in the body frame as Euler ZXY
# angles (body = Rz(yaw) Rx(roll) Ry(pitch) sensor), e.g. a unit bolted 3 deg nose-down.
imu_misalignment_deg: {roll: 0.0, pitch: 0.0, yaw: 0.0}

trigger: IMU_ACCEL              # the message that completes a sample and steps the estimator

stale_after_s:
  imu: 0.05
  wheels: 0.10

outputs:
  attitude: MOTOEKF_ATTITUDE    # our signal names; another message names its signals per quantity:
  #   attitude: {message: BIKE_ATTITUDE, signals: {roll: LeanAngle, pitch: PitchAngle,
  #              roll_std: ..., pitch_std: ..., valid: ..., counter: ..., imu_stale: ...}}
  # (status bits: valid, imu_stale, speed_stale, converging, wheel_disagree, standstill,
  # input_rejected); a quantity not mapped is not sent; angles in each signal's unit
  diagnostics: [MOTOEKF_DIAG, MOTOEKF_INPUT_CHECKS, MOTOEKF_BUS_CHECKS]  # each every period
  diagnostics_period_s: 1.0
  # attitude_cycle_s: 0.01      # the attitude frame's cycle where its DBC has no GenMsgCycleTime: at most one
  #                             # frame per half of it on average, whatever the trigger does

estimator:
  preset: experimental          # Table 4.1: simulation (q 1e-3, r 100) or experimental (q 1e-6, r 375)
  # q: 1.0e-6                   # (rad/s)^2, overrides the preset
  # r: 375.0                    # (m/s^2)^2
  # kq: 1.0
  # kr: 1.0
  initial_roll_deg: 0.0
  initial_pitch_deg: 0.0
  initial_roll_std_deg: 30.0
  initial_pitch_std_deg: 10.0
  max_gap_s: 0.1                # a longer gap between samples re-initialises the filter
  settle_s: 3.0                 # 'converging' (not valid) this long after each (re)initialisation
  gravity_mps2: 9.80665
  gyro_bias_at_standstill: true # re-estimate the gyro bias whenever the bike stands still
  gyro_bias_min_s: 0.5          # ... from at least this long of the middle of a standstill
  gyro_bias_motion_s: 0.1       # ... at rest while the rates low-passed this long stay < 3 deg/s (0: each sample)
  initial_gyro_bias_dps: [0.0, 0.0, 0.0]  # body axes, until the first standstill

# The IMU as its datasheet gives it (defaults: a typical automotive MEMS IMU, Bosch MM7.10 / SMI230
# class). The default filter's noise levels and validity tests derive from these, per unit time:
# gyro noise -> roll/pitch process noise; bias drift -> the pitch- and yaw-rate bias walks; turn-on bias
# -> the biases' initial std; scale factor and cross-axis -> the correction test's allowance and an
# accelerometer term in R (as process noise too with estimator.extended.rate_error_time_s); accel bias -> the
# std floor; bandwidth -> the delay compensated in the output.
imu_spec:
  gyro_noise_density_dps_per_rt_hz: 0.05
  gyro_bias_drift_dps_per_rt_s: 0.003
  gyro_turn_on_bias_dps: 1.0
  gyro_scale_error_pct: 1.0
  gyro_misalignment_deg: 0.5
  accel_bias_mps2: 0.1
  accel_scale_error_pct: 1.0
  accel_misalignment_deg: 0.5
  bandwidth_hz: 7.0               # the sensor's own 2nd-order low-pass: group delay sqrt(2)/(2 pi f) = 32 ms

# estimator.model: extended (default) drives the outputs; paper is the paper's filter, as published.
# estimator.extended (the default filter's model errors; each also settable):
#   model_error_mps2: [1.0, 2.0, 1.0]   # misfit of eq. (6) per axis x, y, z (tyre slip, sideslip, heave)
#   model_error_time_s: 0.01            # its correlation time: R per sample = model_error^2 * max(1, this / Ts)
#   rate_error_time_s: 0.0              # > 0: gyro scale/cross-axis errors also as process noise, white over this
#   rate_derivative_tau_s: 0.02         # low-pass of the rates' derivative for the lever arm
#   roll_bias_walk_dps_per_rt_s: 0.02   # the roll-rate bias also takes the roll axis' model error
#   yaw_bias_walk_dps_per_rt_s: 0.02    # unobservable on straights: must follow a thermal drift there
#   max_valid_std_deg: 2.0
# estimator.validity (what Valid needs besides fresh, checked inputs):
#   correction_sigmas: 3.0              # sustained corrections beyond 3 sigma of the filter's own std ...
#   correction_floor_deg: 3.0           # ... and at least this
#   correction_window_s: 2.0
#   correction_hold_s: 15.0
#   innovation_window_s: 0.5            # low-passed innovations beyond these limits degrade the output
#   innovation_limit_x_mps2: 1.0
#   innovation_limit_y_mps2: 0.45
#   innovation_limit_z_mps2: 1.2
#   innovation_hold_s: 2.0
#   lever_arm_sigmas: 3.0               # widen those limits by N sigma of the lever arm's misfit
#   sensor_sigmas: 0.0                  # ... and of imu_spec's systematic misfit

baseline:
  crossover_hz: 0.02            # frequency-separation baseline; 0.02 Hz was its best on the simulated rides

vehicle:
  speed_source: front           # the other wheel is the fallback
  # radius_m: upright rolling radius; crown_radius_m: tyre cross-section radius, so that the
  # rolling radius at lean is radius_m - crown_radius_m * (1 - cos(roll)) (0 switches it off)
  front: {teeth: 48, radius_m: 0.30, crown_radius_m: 0.06}
  rear: {teeth: 48, radius_m: 0.31, crown_radius_m: 0.08}
  # imu_position_m: [0.0, 0.0, 0.7]   # the IMU from the rear tyre's contact point (x fwd, y left, z up; tape)
  imu_position_std_m: 0.2       # how well that is known (per axis): a tape measure gives 0.05
  standstill_s: 0.5             # no tooth edge for this long -> V = 0
  disagree_rel: 0.20            # flag |Vf - Vr| > max(disagree_abs_mps, disagree_rel * V)
  disagree_abs_mps: 1.5
