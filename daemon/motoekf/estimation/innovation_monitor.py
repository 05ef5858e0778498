"""Persistent inconsistency between the accelerometers and the model: degraded output, opened bias.

A single-sample outlier is the filter's business (it gates it). What the gate cannot see is a
small but persistent misfit: a gyro bias that stepped, a model that no longer holds. Those
show as innovations (measured - predicted specific force, m/s^2) that keep one sign. The
monitor low-passes each axis' innovation:

- over ``tau_s`` (0.5 s): beyond ``limits`` (m/s^2; the lateral axis carries roll, about
  g * 2.6 deg = 0.45 m/s^2) the output is *degraded* (not valid) for at least ``hold_s``. The
  lateral limit grows while the bike rolls in or out of a corner: the sideslip the model
  neglects builds up then, and its rate puts V d(beta)/dt ~ V slip_gain g roll_rate into the
  lateral axis (the paper's largest model error), so the allowance is that, low-passed alike;
  the longitudinal limit grows with the uncertainty of dV/dt the filter was given (tyre slip,
  a derivative at its clip), low-passed alike;
- over ``open_tau_s`` (1 s): beyond ``open_limits`` the roll-rate bias (lateral axis) or the
  pitch-rate bias (longitudinal axis) is let to move fast for ``hold_s``, so that the filter
  follows a bias step within seconds instead of minutes.

Gated samples do not enter the averages (a kerb strike is no persistent misfit). Units: s, m/s^2.

The monitor is plain functions on a flat state vector ``s`` (S_* indices) and the constants
``prm`` (K_* indices, ``monitor_parameters``), like attitude_ekf_step.py: ``InnovationMonitor``
holds ``s`` and ``prm`` and runs them as Python; numba compiles the same source offline
(``KERNEL_FUNCTIONS``, jit_compiler.jit_functions).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..vector_layout import ConstantsSlot, VectorLayout

# the flat state s
STATE = VectorLayout("S_", "STATE_SIZE", "s", """
    fast[3]         m/s^2   the innovations low-passed over tau_s (body x, y, z)
    slow[3]         m/s^2   ... over open_tau_s
    slip            m/s^2   the roll-in allowance over tau_s
    slip_slow       m/s^2   ... over open_tau_s
    base            m/s^2   the lateral misfit's long-run level
    long            m/s^2   the dV/dt uncertainty over tau_s
    has_prev_t      flag    there was an update since the reset
    prev_t          s       its time
    degraded_until  s       the output is degraded until then
    open_roll,open_pitch  flag  let the roll-/pitch-rate bias move fast
    alarms          count   times the output turned degraded (kept by a reset)
    sensor[3]       m/s^2   the allowance for the sensor's and the lever arm's misfit (x, y, z) over tau_s
""")
# generated from STATE by `python -m motoekf.vector_layout --write`: edit STATE, not these lines
S_FAST = 0  # [3]
S_SLOW = 3  # [3]
(S_SLIP, S_SLIP_SLOW, S_BASE, S_LONG, S_HAS_PREV_T, S_PREV_T, S_DEGRADED_UNTIL, S_OPEN_ROLL, S_OPEN_PITCH,
 S_ALARMS) = range(6, 16)
S_SENSOR = 16  # [3]
STATE_SIZE = 19
# end of generated STATE
STATE.verify(globals())

# the constants prm
PRM = VectorLayout("K_", "PRM_SIZE", "prm", """
    tau_s           s       the innovations' low-pass
    limit_x,limit_y,limit_z  m/s^2  beyond these (low-passed) the output is degraded
    open_tau_s      s       the slow low-pass
    open_limit_x,open_limit_y  m/s^2  beyond these (slow) the pitch-/roll-rate bias walks open
    hold            s       how long an alarm (and an opening) holds
    degrade_limit   m/s^2   the lateral misfit against its long-run level that degrades
    baseline_tau_s  s       that level's low-pass
    slip_gain       rad/(m/s^2)  the roll-in allowance per m/s^2 of lateral misfit
    sensor_sigmas   1       the allowance for the sensor's errors, in their sigmas
    gyro_scale2,gyro_cross2,accel_scale2,accel_cross2  1  the sensor's scale and cross-axis errors, sigma^2
    lever_sigmas    1       the allowance for the lever arm's uncertainty, in its sigmas
""")
# generated from PRM by `python -m motoekf.vector_layout --write`: edit PRM, not these lines
(K_TAU_S, K_LIMIT_X, K_LIMIT_Y, K_LIMIT_Z, K_OPEN_TAU_S, K_OPEN_LIMIT_X, K_OPEN_LIMIT_Y, K_HOLD, K_DEGRADE_LIMIT,
 K_BASELINE_TAU_S, K_SLIP_GAIN, K_SENSOR_SIGMAS, K_GYRO_SCALE2, K_GYRO_CROSS2, K_ACCEL_SCALE2, K_ACCEL_CROSS2,
 K_LEVER_SIGMAS) = range(17)
PRM_SIZE = 17
# end of generated PRM
PRM.verify(globals())


@dataclass(frozen=True)
class MonitorParams:
    tau_s: float = 0.5
    limits: tuple[float, float, float] = (1.0, 0.45, 1.2)  # m/s^2, body x, y, z
    open_tau_s: float = 1.0
    open_limits: tuple[float, float] = (0.5, 0.25)  # m/s^2, body x (pitch-rate bias), y (roll-rate bias)
    hold_s: float = 2.0
    degrade_limit: float = 0.2  # m/s^2: the 1 s lateral misfit beyond this plus the roll-in allowance degrades
    baseline_tau_s: float = 30.0  # s: the lateral misfit's long-run level (an accelerometer bias) is no alarm
    slip_gain: float = 0.006  # rad of sideslip per m/s^2 of lateral acceleration: allowance on the y limit
    # the IMU's declared scale-factor and cross-axis errors (imu_spec; 1 sigma, fraction and rad) make a
    # misfit of eq. (6) that grows with the specific force and with psi_dot V; the limits grow by
    # sensor_sigmas times its std (sensor_misfit), so a sensor within its datasheet is no alarm. Off (0) by
    # default: on the tuning set (bench_bias_steps) 1 sigma of it let roll-rate bias steps pass valid for
    # 2.7 s against 0.7 s without, and the correction test in sigma units already removed the false alarms
    # the sensor's errors caused on race circuits
    sensor_sigmas: float = 0.0
    # the configured IMU position's uncertainty (vehicle.imu_position_std_m) puts a misfit into every roll or
    # pitch transient (w_dot x d): the limits grow by lever_sigmas times its std
    lever_sigmas: float = 3.0
    gyro_scale_error: float = 0.0
    gyro_cross_axis: float = 0.0
    accel_scale_error: float = 0.0
    accel_cross_axis: float = 0.0


def monitor_parameters(params: MonitorParams) -> list[float]:
    """The constants prm (K_* indices) of the monitor, s and m/s^2."""
    return [float(params.tau_s), float(params.limits[0]), float(params.limits[1]), float(params.limits[2]),
            float(params.open_tau_s), float(params.open_limits[0]), float(params.open_limits[1]),
            float(params.hold_s), float(params.degrade_limit), float(params.baseline_tau_s),
            float(params.slip_gain), float(params.sensor_sigmas), float(params.gyro_scale_error) ** 2,
            float(params.gyro_cross_axis) ** 2, float(params.accel_scale_error) ** 2,
            float(params.accel_cross_axis) ** 2, float(params.lever_sigmas)]


def monitor_reset(s) -> None:
    """Forget the averages and the hold; the alarm count is kept."""
    for i in range(3):
        s[S_FAST + i] = 0.0
        s[S_SLOW + i] = 0.0
    s[S_SLIP], s[S_SLIP_SLOW], s[S_BASE], s[S_LONG] = 0.0, 0.0, 0.0, 0.0
    s[S_SENSOR], s[S_SENSOR + 1], s[S_SENSOR + 2] = 0.0, 0.0, 0.0
    s[S_HAS_PREV_T], s[S_PREV_T] = 0.0, 0.0
    s[S_DEGRADED_UNTIL], s[S_OPEN_ROLL], s[S_OPEN_PITCH] = -math.inf, 0.0, 0.0


def monitor_initial_state() -> list[float]:
    """A fresh state s: no update seen, no alarm."""
    s = [0.0] * STATE_SIZE
    monitor_reset(s)
    return s


def monitor_degraded(s, t: float) -> bool:
    """Whether the output at t (s) is within a degraded hold."""
    return t < s[S_DEGRADED_UNTIL]


def monitor_axis(s, i: int, e: float, a_fast: float, a_slow: float, limit: float) -> bool:
    """Axis i's innovation e (m/s^2) into its averages; True when the fast one is beyond limit (m/s^2)."""
    fast = s[S_FAST + i]
    fast = fast + a_fast * (e - fast)
    s[S_FAST + i] = fast
    slow = s[S_SLOW + i]
    s[S_SLOW + i] = slow + a_slow * (e - slow)
    return abs(fast) > limit


def sensor_misfit(prm, ax: float, ay: float, az: float, wx: float, wy: float, wz: float,
                  speed: float) -> tuple[float, float, float]:
    """The misfit (1 sigma, m/s^2, body x, y, z) that the IMU's declared scale-factor and cross-axis errors put
    into eq. (6) at specific force a (m/s^2), body rates w (rad/s) and V (m/s): the accelerometer's own, and
    the gyro's through the centripetal term (psi_dot V: yaw rate on y, roll rate through sin(theta))."""
    gs, gc, acs, acc = prm[K_GYRO_SCALE2], prm[K_GYRO_CROSS2], prm[K_ACCEL_SCALE2], prm[K_ACCEL_CROSS2]
    xx, yy, zz = ax * ax, ay * ay, az * az
    yaw_rate_var = gs * wz * wz + gc * (wx * wx + wy * wy)
    v2 = speed * speed
    return (math.sqrt(acs * xx + acc * (yy + zz)), math.sqrt(acs * yy + acc * (xx + zz) + v2 * yaw_rate_var),
            math.sqrt(acs * zz + acc * (xx + yy)))


def monitor_allowance(prm, ax: float, ay: float, az: float, wx: float, wy: float, wz: float, speed: float,
                      lever_x: float, lever_y: float, lever_z: float) -> tuple[float, float, float]:
    """What the limits grow by (m/s^2, body x, y, z): sensor_sigmas times ``sensor_misfit`` plus lever_sigmas
    times the lever arm's misfit std (lever_*, m/s^2) at this sample."""
    k, kl = prm[K_SENSOR_SIGMAS], prm[K_LEVER_SIGMAS]
    if k == 0.0:  # the default: no sensor allowance, nothing to compute on the live path
        return kl * lever_x, kl * lever_y, kl * lever_z
    sx, sy, sz = sensor_misfit(prm, ax, ay, az, wx, wy, wz, speed)
    return k * sx + kl * lever_x, k * sy + kl * lever_y, k * sz + kl * lever_z


def axes_alarm(s, prm, e0: float, e1: float, e2: float, gated_x: bool, gated_y: bool, gated_z: bool,
               a_fast: float, a_slow: float) -> bool:
    """Each axis not gated low-passed (``monitor_axis``; weights a_fast, a_slow); True when one is beyond its limit:
    x's widened by the dV/dt uncertainty, y's by the roll-in allowance, each by the sensor's allowance (m/s^2)."""
    alarm = False
    if not gated_x and monitor_axis(s, 0, e0, a_fast, a_slow, prm[K_LIMIT_X] + s[S_LONG] + s[S_SENSOR]):
        alarm = True
    if not gated_y and monitor_axis(s, 1, e1, a_fast, a_slow, prm[K_LIMIT_Y] + s[S_SLIP] + s[S_SENSOR + 1]):
        alarm = True
    if not gated_z and monitor_axis(s, 2, e2, a_fast, a_slow, prm[K_LIMIT_Z] + s[S_SENSOR + 2]):
        alarm = True
    return alarm


def lateral_drift(s, prm, t: float, e1: float, gated_y: bool, dt: float) -> bool:
    """The slow lateral innovation (m/s^2) off its long-run level by more than degrade_limit and the slow roll-in
    allowance; the level learned (over baseline_tau_s) only from trusted stretches (y not gated, not degraded)."""
    if not gated_y and not monitor_degraded(s, t):
        a_base = dt / prm[K_BASELINE_TAU_S]
        s[S_BASE] += (a_base if a_base < 1.0 else 1.0) * (e1 - s[S_BASE])
    return abs(s[S_SLOW + 1] - s[S_BASE]) > prm[K_DEGRADE_LIMIT] + s[S_SLIP_SLOW]


def monitor_update(s, prm, t: float, e0: float, e1: float, e2: float, gated_x: bool, gated_y: bool,
                   gated_z: bool, speed: float, roll_rate: float, gravity: float, accel_long_std: float,
                   allow_x: float, allow_y: float, allow_z: float) -> None:
    """One filter update at time t (s): innovation e (m/s^2), gated axes, V (m/s), roll rate (rad/s), gravity
    (m/s^2), the uncertainty of dV/dt (m/s^2, std) the filter was given and the allowance for the sensor's and
    the lever arm's misfit (``monitor_allowance``, m/s^2)."""
    dt = t - s[S_PREV_T] if s[S_HAS_PREV_T] != 0.0 else 0.0
    s[S_HAS_PREV_T], s[S_PREV_T] = 1.0, t
    dt = dt if dt > 0.0 else 0.0  # as max(0.0, dt): NaN counts as 0
    a_fast = dt / prm[K_TAU_S]
    a_fast = a_fast if a_fast < 1.0 else 1.0
    a_slow = dt / prm[K_OPEN_TAU_S]
    a_slow = a_slow if a_slow < 1.0 else 1.0
    slip = prm[K_SLIP_GAIN] * gravity * abs(speed * roll_rate)
    s[S_SLIP] += a_fast * (slip - s[S_SLIP])
    s[S_SLIP_SLOW] += a_slow * (slip - s[S_SLIP_SLOW])  # the same allowance, low-passed like the slow averages
    s[S_LONG] += a_fast * (accel_long_std - s[S_LONG])
    s[S_SENSOR] += a_fast * (allow_x - s[S_SENSOR])
    s[S_SENSOR + 1] += a_fast * (allow_y - s[S_SENSOR + 1])
    s[S_SENSOR + 2] += a_fast * (allow_z - s[S_SENSOR + 2])
    alarm = axes_alarm(s, prm, e0, e1, e2, gated_x, gated_y, gated_z, a_fast, a_slow)
    s[S_OPEN_PITCH] = 1.0 if abs(s[S_SLOW]) > prm[K_OPEN_LIMIT_X] else 0.0
    s[S_OPEN_ROLL] = 1.0 if abs(s[S_SLOW + 1]) > prm[K_OPEN_LIMIT_Y] else 0.0
    if lateral_drift(s, prm, t, e1, gated_y, dt):
        alarm = True  # a roll-rate bias moving outside a roll-in: roll itself is moving
    if alarm:
        if not monitor_degraded(s, t):
            s[S_ALARMS] += 1.0
        s[S_DEGRADED_UNTIL] = t + prm[K_HOLD]


# every function of the monitor, for jit_compiler.jit_functions
KERNEL_FUNCTIONS = (monitor_reset, monitor_degraded, monitor_axis, axes_alarm, lateral_drift, sensor_misfit,
                    monitor_allowance, monitor_update)


class InnovationMonitor:
    """Feed ``update`` once per filter update; ``degraded`` says whether the output may be trusted.

    Holds the state ``s`` and constants ``prm`` of the functions above.
    """

    alarms = STATE.slot("alarms")  # times the output turned degraded
    degraded_until = STATE.slot("degraded_until")  # s
    open_roll = STATE.slot("open_roll")  # let the roll-rate bias move fast
    open_pitch = STATE.slot("open_pitch")  # let the pitch-rate bias move fast

    params = ConstantsSlot(monitor_parameters)  # setting them rewrites prm in place

    def __init__(self, params: MonitorParams | None = None) -> None:
        self.s = monitor_initial_state()
        self.prm = [0.0] * PRM_SIZE
        self.params = params or MonitorParams()


    def reset(self) -> None:
        """Forget the averages and the hold; the alarm count is kept."""
        monitor_reset(self.s)

    def degraded(self, t: float) -> bool:
        """Whether the output at t (s) is within a degraded hold."""
        return t < self.s[S_DEGRADED_UNTIL]

    def update(self, t: float, innovation: Sequence[float], gated: Sequence[bool], speed: float = 0.0,
               roll_rate: float = 0.0, gravity: float = 9.80665, accel_long_std: float = 0.0,
               allowance: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """One filter update at time t (s): innovation (m/s^2), gated axes, V (m/s), roll rate (rad/s), the
        uncertainty of dV/dt (m/s^2, std) the filter was given and the limits' allowance (m/s^2,
        monitor_allowance)."""
        monitor_update(self.s, self.prm, t, innovation[0], innovation[1], innovation[2], bool(gated[0]),
                       bool(gated[1]), bool(gated[2]), speed, roll_rate, gravity, accel_long_std, allowance[0],
                       allowance[1], allowance[2])
