"""The one definition of the pipeline's step, as plain functions on flat state vectors.

``sample_step`` is what ``AttitudePipeline.step`` does with one sample: the standstill gyro
bias, the input checks, both filters, the frequency-separation baseline, both monitors and the
status bits. ``frame_step`` is one decoded frame: the host-clock check, the sample assembly
with the frame's E2E verdict (the E2E checks read the frame's bytes: they run in Python, before)
and, on the trigger frame, ``sample_step``. Their state is a tuple ``st`` of
flat float vectors and their constants a tuple ``prm`` (the X_* indices below), each the state or
constants of one of the pipeline's objects (the objects hold them): Python lists in the live
pipeline, which runs these functions as ordinary Python, and float64 arrays in replay's compiled
kernel (offline/batch_replay.py), which numba compiles from this very source.

As in the filters' steps: only ``math``, arithmetic and indexing here; no numpy, no raising, no
allocation. Units: rad, rad/s, m/s, m/s^2, s.
"""

from __future__ import annotations

import math

from .bus.sample_assembler import (
    KERNEL_FUNCTIONS as ASSEMBLER_FUNCTIONS,
)
from .bus.sample_assembler import (
    Q_ACCEL_LONG,
    Q_AX,
    Q_AY,
    Q_AZ,
    Q_DISAGREE,
    Q_GX,
    Q_GY,
    Q_GZ,
    Q_IMU_STALE,
    Q_IMU_UPDATED,
    Q_SOURCE,
    Q_SPEED,
    Q_SPEED_STALE,
    Q_STANDSTILL,
    Q_T,
    ROW_TRIGGER,
    assembler_add,
    assembler_reset,
    assembler_sample,
)
from .estimation import attitude_bias_ekf_step as bias_step_module
from .estimation import attitude_ekf_step as paper_step_module
from .estimation.attitude_bias_ekf_step import (
    A_CORR_PITCH,
    A_CORR_ROLL,
    A_DWX,
    A_DWY,
    A_DWZ,
    A_E0,
    A_E1,
    A_E2,
    A_GATED_NOW,
    A_NIS,
    A_OPEN_PITCH,
    A_OPEN_ROLL,
    A_OUT_PITCH,
    A_OUT_ROLL,
    A_Q_PITCH,
    A_Q_ROLL,
    A_RATE_ERR_PITCH,
    A_RATE_ERR_ROLL,
    A_RESETS,
    A_START,
    BIAS_X,
    BIAS_Y,
    BIAS_Z,
    K_ANCHOR_VAR,
    K_FLOOR2,
    K_R_LEVER,
    P00,
    P11,
    PITCH,
    ROLL,
    anchor_step,
    lever_arm_variance,
    reset_aux,
)
from .estimation.attitude_bias_ekf_step import filter_step as bias_filter_step
from .estimation.attitude_ekf import euler_rates
from .estimation.attitude_ekf_step import S_E1, S_E2, S_E3, S_NIS, S_P11, S_P22, S_PHI, S_START, S_THETA
from .estimation.attitude_ekf_step import filter_step as paper_filter_step
from .estimation.attitude_ekf_step import reinitialise_state as paper_reinitialise
from .estimation.attitude_result import (
    CHECK_FROZEN,
    CHECK_GATED_X,
    CHECK_GATED_Y,
    CHECK_GATED_Z,
    CHECK_INPUT_LOST,
    CHECK_OUT_OF_RANGE,
    CHECK_REPEATED,
    CHECK_SPEED_JUMP,
    CONVERGING,
    DEGRADED,
    IMU_STALE,
    INPUT_REJECTED,
    SPEED_STALE,
    STANDSTILL,
    VALID,
    WHEEL_DISAGREE,
)
from .estimation.correction_monitor import KERNEL_FUNCTIONS as CORRECTION_FUNCTIONS
from .estimation.correction_monitor import S_QUIET as COR_QUIET
from .estimation.correction_monitor import (
    corrections_degraded,
    corrections_reset,
    corrections_restart,
    corrections_update,
)
from .estimation.frequency_separation import KERNEL_FUNCTIONS as BASELINE_FUNCTIONS
from .estimation.frequency_separation import S_ROLL as BL_ROLL
from .estimation.frequency_separation import baseline_reset, baseline_step
from .estimation.gyro_bias import KERNEL_FUNCTIONS as GYRO_BIAS_FUNCTIONS
from .estimation.gyro_bias import S_BIAS_X, S_BIAS_Y, S_BIAS_Z, S_UPDATES, gyro_bias_reset, gyro_bias_step
from .estimation.innovation_monitor import K_HOLD as MON_HOLD
from .estimation.innovation_monitor import KERNEL_FUNCTIONS as MONITOR_FUNCTIONS
from .estimation.innovation_monitor import S_OPEN_PITCH as MON_OPEN_PITCH
from .estimation.innovation_monitor import S_OPEN_ROLL as MON_OPEN_ROLL
from .estimation.innovation_monitor import (
    monitor_allowance,
    monitor_degraded,
    monitor_reset,
    monitor_update,
)
from .estimation.input_integrity import FROZEN, OK, SKIP, integrity_check_imu, integrity_reset, integrity_speed_ok
from .estimation.input_integrity import KERNEL_FUNCTIONS as INTEGRITY_FUNCTIONS
from .estimation.wheel_speed import KERNEL_FUNCTIONS as WHEEL_FUNCTIONS
from .estimation.wheel_speed import SOURCE_FRONT, SOURCE_REAR, accel_long_variance, speed_at_lean
from .vector_layout import VectorLayout

CLOCK_STEP_S = 1.0  # a frame this much older than the newest one: the host clock stepped back, or an outlier
CLOCK_JUMP_S = 60.0  # a frame this much newer than the newest one: the clock stepped forward, or an outlier
# frames in a row that agree (within CLOCK_STEP_S) on a time that far off make it a clock step; fewer are
# outliers, dropped and counted (one frame stamped years off restarted the estimator). At the ~500 frames/s
# of a 100 Hz IMU-and-wheels bus, 8 frames are 16 ms: lost at a real step, which restarts the state anyway
CLOCK_CONFIRM_FRAMES = 8
CLOCK_OK, CLOCK_OUTLIER, CLOCK_STEP = 0, 1, 2  # clock_check's verdicts

# the tuples st (states) and prm (constants): which object's vector is where, in this order (prm has an empty
# vector where an object has no constants of its own); AttitudePipeline binds them (PIPELINE_BINDINGS)
PIPELINE_OBJECTS = VectorLayout("X_", "STATE_VECTORS", "state_vectors", """
    pipe            -       the pipeline's own state (PIPE_STATE) and constants (PIPE_PRM)
    ekf             -       the paper's filter (attitude_ekf_step)
    bekf            -       the default filter's state and constants (attitude_bias_ekf_step)
    bekf_aux        -       ... its other state over time (no constants)
    monitor         -       the innovation monitor
    corrections     -       the correction monitor
    integrity       -       the input checks
    gyro_bias       -       the standstill gyro bias
    baseline        -       the frequency-separation baseline
    assembler       -       the sample assembler
    front,rear      -       the wheels
    vehicle         -       the vehicle speed
""")
# generated from PIPELINE_OBJECTS by `python -m motoekf.vector_layout --write`: edit PIPELINE_OBJECTS, not these lines
(X_PIPE, X_EKF, X_BEKF, X_BEKF_AUX, X_MONITOR, X_CORRECTIONS, X_INTEGRITY, X_GYRO_BIAS, X_BASELINE, X_ASSEMBLER,
 X_FRONT, X_REAR, X_VEHICLE) = range(13)
STATE_VECTORS = 13
# end of generated PIPELINE_OBJECTS
PIPELINE_OBJECTS.verify(globals())

# the pipeline's own state st[X_PIPE]: its counters, then its time state by the object it goes with
PIPE_STATE = VectorLayout("P_", "PIPE_STATE_SIZE", "_ps", """
    samples         count   samples stepped
    rejected_samples  count  samples the input checks or a filter refused
    stale_events    count   the IMU or the speed turned stale
    clock_steps     count   the host clock stepped: the estimator state restarted
    bad_timestamps  count   frames dropped for a non-finite or absurd time
    last_t          s       with the assembler: the newest frame's time
    was_stale_imu,was_stale_speed  flag  ... the last sample's staleness
    anchored        count   with the gyro bias: standstill bias estimates given to the default filter so far
    settled_start,corrected_start  s  with the default filter: its start times (NaN: none)
    outlier_times   count   frames dropped for a time far from the others'
    step_t          s       with the assembler: a clock step's candidate time ...
    step_frames     count   ... and the frames in a row that agree on it
    prev_vdot       m/s^2   with the default filter (5-axis IMU): the last dV/dt ...
    prev_vdot_t     s       ... its time
    pitch_unsure_until  s   ... until then a dV/dt transient leaves its pitch unchecked
""")
# generated from PIPE_STATE by `python -m motoekf.vector_layout --write`: edit PIPE_STATE, not these lines
(P_SAMPLES, P_REJECTED_SAMPLES, P_STALE_EVENTS, P_CLOCK_STEPS, P_BAD_TIMESTAMPS, P_LAST_T, P_WAS_STALE_IMU,
 P_WAS_STALE_SPEED, P_ANCHORED, P_SETTLED_START, P_CORRECTED_START, P_OUTLIER_TIMES, P_STEP_T, P_STEP_FRAMES,
 P_PREV_VDOT, P_PREV_VDOT_T, P_PITCH_UNSURE_UNTIL) = range(17)
PIPE_STATE_SIZE = 17
# end of generated PIPE_STATE
PIPE_STATE.verify(globals())
# what the wheels' dV/dt lags the accelerometer by, at most (s): the derivative's 8 Hz Butterworth (28 ms) less
# nothing of the sensor's own low-pass; its error at a jerk j is up to DVDT_LAG_S * j (a 5-axis IMU's pitch has no
# gyro to hold it through a braking onset, so there that error goes into the longitudinal axis' R)
DVDT_LAG_S = 0.03
# a 5-axis IMU's pitch follows that error: beyond this much of it (m/s^2: 4.7 deg of pitch) the output is
# degraded until the transient has settled (PITCH_SETTLE_S after it). On our circuit/race/urban rides with an
# automotive IMU: 0 s valid while pitch > 5 deg wrong at 0.8 (0.3 s at 1.5); valid 73 / 31 / 63 %
DVDT_LAG_LIMIT_MPS2 = 0.8
PITCH_SETTLE_S = 1.0

# the pipeline's constants prm[X_PIPE]
PIPE_PRM = VectorLayout("C_", "PIPE_PRM_SIZE", "_pp", """
    paper           flag    the paper's filter drives the outputs (estimator.model: paper)
    lean_rate_term  flag    V is corrected for the lean rate's term
    max_valid_std   rad     a larger roll or pitch std is degraded
    settle          s       converging this long after a start
    resettle        s       ... after a re-initialisation
    gravity         m/s^2   gravity
    crown_front,crown_rear  1  each wheel's crown radius / rolling radius (0: V not corrected for the lean)
    pitch_rate_assumed  flag  a 5-axis IMU (no pitch-rate gyro): assumed_pitch_rate takes its place
""")
# generated from PIPE_PRM by `python -m motoekf.vector_layout --write`: edit PIPE_PRM, not these lines
(C_PAPER, C_LEAN_RATE_TERM, C_MAX_VALID_STD, C_SETTLE, C_RESETTLE, C_GRAVITY, C_CROWN_FRONT, C_CROWN_REAR,
 C_PITCH_RATE_ASSUMED) = range(9)
PIPE_PRM_SIZE = 9
# end of generated PIPE_PRM
PIPE_PRM.verify(globals())

# one result res (AttitudeResult's fields, flattened: innovation and gyro bias as three each)
RESULT = VectorLayout("R_", "RESULT_SIZE", "res", """
    t               s       the sample's time
    roll,pitch      rad     the output attitude
    roll_std,pitch_std  rad  its stds
    speed           m/s     V the output's filter was given
    accel           m/s^2   ... and dV/dt
    baseline        rad     the frequency-separation baseline's roll
    status          count   the status bits
    nis             1       the output filter's NIS
    e0,e1,e2        m/s^2   its innovation
    paper_roll,paper_pitch  rad  the paper's filter, always
    bias_x,bias_y,bias_z  rad/s  the default filter's gyro bias
    checks          count   the CHECK_* bits
""")
# generated from RESULT by `python -m motoekf.vector_layout --write`: edit RESULT, not these lines
(R_T, R_ROLL, R_PITCH, R_ROLL_STD, R_PITCH_STD, R_SPEED, R_ACCEL, R_BASELINE, R_STATUS, R_NIS, R_E0, R_E1, R_E2,
 R_PAPER_ROLL, R_PAPER_PITCH, R_BIAS_X, R_BIAS_Y, R_BIAS_Z, R_CHECKS) = range(19)
RESULT_SIZE = 19
# end of generated RESULT
RESULT.verify(globals())

# what the filters were given in this sample (rec), for the tuner's hooks (AttitudePipeline.paper_ekf_inputs,
# bias_ekf_inputs): the paper filter's inputs (gyro less the standstill bias), the default filter's anchor
RECORD = VectorLayout("REC_", "RECORD_SIZE", "rec", """
    fed             flag    both filters were given this sample (or neither)
    t               s       its time
    gx,gy,gz        rad/s   the gyro less the standstill bias
    ax,ay,az        m/s^2   the specific force
    v_wheel         m/s     V of the wheels
    vdot_wheel      m/s^2   dV/dt of the wheels
    ratio           1       the source wheel's crown ratio
    measure         flag    a measurement update (else predict only)
    anchored        flag    the default filter was given a standstill bias before this step ...
    anchor_x,anchor_y,anchor_z  rad/s  ... this one
""")
# generated from RECORD by `python -m motoekf.vector_layout --write`: edit RECORD, not these lines
(REC_FED, REC_T, REC_GX, REC_GY, REC_GZ, REC_AX, REC_AY, REC_AZ, REC_V_WHEEL, REC_VDOT_WHEEL, REC_RATIO, REC_MEASURE,
 REC_ANCHORED, REC_ANCHOR_X, REC_ANCHOR_Y, REC_ANCHOR_Z) = range(16)
RECORD_SIZE = 16
# end of generated RECORD
RECORD.verify(globals())

# a frame's E2E verdict (bus/e2e.py, run in Python before frame_step): bits of ``code``
E2E_DROPPED = 1  # the frame failed its E2E checks: its values are not used
E2E_LOST = 2  # at a trigger frame: an input frame of this sample was lost (the sample is not used)


def initial_pipe_state() -> list[float]:
    """st[X_PIPE] of a new pipeline: no counts, no time, inputs not yet fresh (no stale event at start)."""
    ps = [0.0] * PIPE_STATE_SIZE
    ps[P_LAST_T] = -math.inf
    ps[P_WAS_STALE_IMU] = ps[P_WAS_STALE_SPEED] = 1.0
    ps[P_SETTLED_START] = ps[P_CORRECTED_START] = math.nan
    ps[P_PITCH_UNSURE_UNTIL] = -math.inf
    return ps


def pipeline_restart(st, prm) -> None:
    """Forget every time-dependent state (inputs, wheels, filters, monitors); keep counters and the gyro bias.

    (The E2E checks, which the live pipeline runs in Python, are reset by ``AttitudePipeline.restart``.)
    """
    assembler_reset(st[X_ASSEMBLER], st[X_FRONT], prm[X_FRONT], st[X_REAR], prm[X_REAR], st[X_VEHICLE],
                    prm[X_VEHICLE])
    paper_reinitialise(st[X_EKF], prm[X_EKF])
    b_aux = st[X_BEKF_AUX]
    b_aux[A_RESETS] += 1.0
    reset_aux(st[X_BEKF], b_aux)
    monitor_reset(st[X_MONITOR])
    corrections_reset(st[X_CORRECTIONS])
    integrity_reset(st[X_INTEGRITY])
    baseline_reset(st[X_BASELINE])
    gyro_bias_reset(st[X_GYRO_BIAS])
    ps = st[X_PIPE]
    ps[P_SETTLED_START] = ps[P_CORRECTED_START] = math.nan
    forget_last_time(ps)
    ps[P_WAS_STALE_IMU] = ps[P_WAS_STALE_SPEED] = 1.0


def forget_last_time(ps) -> None:
    """No frame seen yet, for ``clock_check`` (part of a restart)."""
    ps[P_LAST_T] = -math.inf
    ps[P_STEP_FRAMES] = 0.0


def clock_check(ps, t: float) -> int:
    """The verdict on a frame's host time t (s) against the newest frame's: CLOCK_OK, CLOCK_OUTLIER (drop and
    count it), or CLOCK_STEP (the clock stepped: the caller restarts the pipeline and counts it).

    A frame a little out of order (less than CLOCK_STEP_S back) passes: the wheels and the filters ignore
    what is older. One further back, or more than CLOCK_JUMP_S ahead, is an outlier, unless it is the
    CLOCK_CONFIRM_FRAMES-th in a row to agree on the new time: then the clock stepped (NTP, RTC).
    """
    last = ps[P_LAST_T]
    if last == -math.inf or last - CLOCK_STEP_S <= t <= last + CLOCK_JUMP_S:
        if t > last:
            ps[P_LAST_T] = t
        ps[P_STEP_FRAMES] = 0.0
        return CLOCK_OK
    if ps[P_STEP_FRAMES] > 0.0 and abs(t - ps[P_STEP_T]) <= CLOCK_STEP_S:
        ps[P_STEP_FRAMES] += 1.0
        ps[P_STEP_T] = max(ps[P_STEP_T], t)
    else:
        ps[P_STEP_T] = t
        ps[P_STEP_FRAMES] = 1.0
    if ps[P_STEP_FRAMES] >= CLOCK_CONFIRM_FRAMES:
        return CLOCK_STEP
    ps[P_OUTLIER_TIMES] += 1.0
    return CLOCK_OUTLIER


def _bias_filter_step(st, prm, q, v_wheel: float, vdot_wheel: float, ratio: float, measure: bool,
                      res, rec) -> int:
    """The default filter's step with the raw gyro, its standstill anchor and the monitors.

    Returns the CHECK_* bits; leaves the V and dV/dt it was given in res[R_SPEED], res[R_ACCEL].
    """
    ps, b_s, b_aux, b_prm = st[X_PIPE], st[X_BEKF], st[X_BEKF_AUX], prm[X_BEKF]
    gb = st[X_GYRO_BIAS]
    rec[REC_ANCHORED] = 0.0
    if gb[S_UPDATES] > ps[P_ANCHORED] and q[Q_STANDSTILL] == 0.0:
        # a standstill just ended with a bias estimate: anchor the bias states
        bx, by, bz = gb[S_BIAS_X], gb[S_BIAS_Y], gb[S_BIAS_Z]
        anchor_step(b_s, bx, by, bz, b_prm[K_ANCHOR_VAR])
        ps[P_ANCHORED] = gb[S_UPDATES]
        rec[REC_ANCHORED], rec[REC_ANCHOR_X], rec[REC_ANCHOR_Y], rec[REC_ANCHOR_Z] = 1.0, bx, by, bz
    t, gx, gy, gz = q[Q_T], q[Q_GX], q[Q_GY], q[Q_GZ]
    ax, ay, az = q[Q_AX], q[Q_AY], q[Q_AZ]
    w = (gx - b_s[BIAS_X], gy - b_s[BIAS_Y], gz - b_s[BIAS_Z])  # the bias-corrected rates
    v, vdot = speed_at_lean(b_s[ROLL], b_s[PITCH], w, v_wheel, vdot_wheel, ratio, prm[X_PIPE][C_LEAN_RATE_TERM] != 0.0)
    res[R_SPEED], res[R_ACCEL] = v, vdot
    vdot_var = accel_long_variance(vdot, vdot_wheel)
    if prm[X_PIPE][C_PITCH_RATE_ASSUMED] != 0.0:
        dt = t - ps[P_PREV_VDOT_T]
        if 0.0 < dt < 1.0:
            lag = DVDT_LAG_S * (vdot - ps[P_PREV_VDOT]) / dt
            vdot_var += lag * lag
            if abs(lag) > DVDT_LAG_LIMIT_MPS2:
                ps[P_PITCH_UNSURE_UNTIL] = t + PITCH_SETTLE_S
        ps[P_PREV_VDOT], ps[P_PREV_VDOT_T] = vdot, t
    if not bias_filter_step(b_s, b_aux, b_prm, t, gx, gy, gz, ax, ay, az, v, vdot, measure, vdot_var):
        return 0
    checks = 0
    if measure and b_aux[A_START] != t:
        gated = int(b_aux[A_GATED_NOW])
        checks = (CHECK_GATED_X if gated & 1 else 0) | (CHECK_GATED_Y if gated & 2 else 0) | (
            CHECK_GATED_Z if gated & 4 else 0)
        mon, mon_prm = st[X_MONITOR], prm[X_MONITOR]
        wcx, wcy, wcz = gx - b_s[BIAS_X], gy - b_s[BIAS_Y], gz - b_s[BIAS_Z]  # with the biases after the step
        roll_rate = euler_rates(b_s[ROLL], b_s[PITCH], wcx, wcy, wcz)[0]
        lx, ly, lz = lever_arm_variance(wcx, wcy, wcz, b_aux[A_DWX], b_aux[A_DWY], b_aux[A_DWZ], b_prm[K_R_LEVER])
        sx, sy, sz = monitor_allowance(mon_prm, ax, ay, az, wcx, wcy, wcz, v, math.sqrt(lx), math.sqrt(ly),
                                       math.sqrt(lz))
        monitor_update(mon, mon_prm, t, b_aux[A_E0], b_aux[A_E1], b_aux[A_E2], (gated & 1) != 0, (gated & 2) != 0,
                       (gated & 4) != 0, v, roll_rate, prm[X_PIPE][C_GRAVITY], math.sqrt(vdot_var), sx, sy, sz)
        until = t + mon_prm[MON_HOLD]  # the monitor lets the bias states follow a step for its hold time
        if mon[MON_OPEN_ROLL] != 0.0:
            b_aux[A_OPEN_ROLL] = max(b_aux[A_OPEN_ROLL], until)
        if mon[MON_OPEN_PITCH] != 0.0:
            b_aux[A_OPEN_PITCH] = max(b_aux[A_OPEN_PITCH], until)
        start = b_aux[A_START]
        cor = st[X_CORRECTIONS]
        if start != ps[P_CORRECTED_START]:  # a new start: the old filter's corrections are not this one's
            corrections_restart(cor)
            ps[P_CORRECTED_START] = start
        floor2 = b_prm[K_FLOOR2]
        corrections_update(cor, prm[X_CORRECTIONS], t, b_aux[A_CORR_ROLL], b_aux[A_CORR_PITCH], t - start,
                           b_s[P00] + floor2, b_s[P11] + floor2, b_aux[A_Q_ROLL], b_aux[A_Q_PITCH],
                           b_aux[A_RATE_ERR_ROLL], b_aux[A_RATE_ERR_PITCH])
    return checks


def assumed_pitch_rate(s, gx: float, gz: float) -> float:
    """The body pitch rate (rad/s) that keeps the pitch constant (theta_dot = 0 in eq. 5) at the default filter's
    roll and pitch in ``s``, with its bias-corrected roll and yaw rates: the pitch-rate input of a 5-axis IMU."""
    phi, theta = s[ROLL], s[PITCH]
    return math.tan(phi) * (math.cos(theta) * (gz - s[BIAS_Z]) - math.sin(theta) * (gx - s[BIAS_X]))


def input_status(ps, q) -> int:
    """The status bits the inputs alone give (stale, wheels disagree, standstill); counts stale events in ps."""
    imu_stale = q[Q_IMU_STALE] != 0.0
    speed_stale = q[Q_SPEED_STALE] != 0.0
    if imu_stale and ps[P_WAS_STALE_IMU] == 0.0:
        ps[P_STALE_EVENTS] += 1.0
    if speed_stale and ps[P_WAS_STALE_SPEED] == 0.0:
        ps[P_STALE_EVENTS] += 1.0
    ps[P_WAS_STALE_IMU] = 1.0 if imu_stale else 0.0
    ps[P_WAS_STALE_SPEED] = 1.0 if speed_stale else 0.0
    status = (IMU_STALE if imu_stale else 0) | (SPEED_STALE if speed_stale else 0)
    if q[Q_DISAGREE] != 0.0:
        status |= WHEEL_DISAGREE
    if q[Q_STANDSTILL] != 0.0:
        status |= STANDSTILL
    return status


def estimators_step(st, prm, q, res, rec) -> tuple[int, int, float, float, float]:
    """Both filters on one fresh IMU sample q: the standstill gyro bias, the input checks, the paper's filter
    and its baseline, the default filter and its monitors.

    Returns (status bits, CHECK_* bits, V (m/s), dV/dt (m/s^2) of the filter that drives the output, the
    baseline roll (rad)); rec: what the filters got.
    """
    ps, pp = st[X_PIPE], prm[X_PIPE]
    ekf, b_s, baseline = st[X_EKF], st[X_BEKF], st[X_BASELINE]
    t = q[Q_T]
    measure = q[Q_SPEED_STALE] == 0.0
    gb = st[X_GYRO_BIAS]
    if pp[C_PITCH_RATE_ASSUMED] != 0.0:
        q[Q_GY] = assumed_pitch_rate(b_s, q[Q_GX], q[Q_GZ])
    rgx, rgy, rgz = q[Q_GX], q[Q_GY], q[Q_GZ]
    gyro_bias_step(gb, prm[X_GYRO_BIAS], t, rgx, rgy, rgz, measure and q[Q_STANDSTILL] != 0.0)
    gyro = (rgx - gb[S_BIAS_X], rgy - gb[S_BIAS_Y], rgz - gb[S_BIAS_Z])
    ax, ay, az = q[Q_AX], q[Q_AY], q[Q_AZ]
    v_wheel, vdot_wheel = q[Q_SPEED], q[Q_ACCEL_LONG]
    source = q[Q_SOURCE]
    ratio = pp[C_CROWN_FRONT] if source == SOURCE_FRONT else (pp[C_CROWN_REAR] if source == SOURCE_REAR else 0.0)
    baseline_roll = baseline[BL_ROLL]
    verdict = integrity_check_imu(st[X_INTEGRITY], prm[X_INTEGRITY], t, rgx, rgy, rgz, ax, ay, az,
                                  v_wheel if measure else 0.0, q[Q_IMU_UPDATED] != 0.0)
    if verdict == SKIP:
        return 0, CHECK_REPEATED, math.nan, math.nan, baseline_roll  # no new IMU data: the last estimate stands
    if verdict != OK:
        ps[P_REJECTED_SAMPLES] += 1.0
        check = CHECK_FROZEN if verdict == FROZEN else CHECK_OUT_OF_RANGE
        return INPUT_REJECTED, check, math.nan, math.nan, baseline_roll
    status = checks = 0
    if measure and not integrity_speed_ok(st[X_INTEGRITY], prm[X_INTEGRITY], t, v_wheel):
        measure = False  # this sample's speed is not believable: predict only
        status, checks = SPEED_STALE, CHECK_SPEED_JUMP
    # the estimators' inputs: gyro less the standstill bias, V and dV/dt as the wheels give them, the source
    # wheel's crown ratio (each filter scales V by 1 - ratio (1 - cos roll) at its own roll)
    v, vdot = speed_at_lean(ekf[S_PHI], ekf[S_THETA], gyro, v_wheel, vdot_wheel, ratio, pp[C_LEAN_RATE_TERM] != 0.0)
    rec[REC_FED], rec[REC_T], rec[REC_GX], rec[REC_GY], rec[REC_GZ] = 1.0, t, gyro[0], gyro[1], gyro[2]
    rec[REC_AX], rec[REC_AY], rec[REC_AZ] = ax, ay, az
    rec[REC_V_WHEEL], rec[REC_VDOT_WHEEL] = v_wheel, vdot_wheel
    rec[REC_RATIO], rec[REC_MEASURE] = ratio, 1.0 if measure else 0.0
    if paper_filter_step(ekf, prm[X_EKF], t, gyro[0], gyro[1], gyro[2], ax, ay, az, v, vdot, measure):
        if measure:
            kb = 1.0 - ratio * (1.0 - math.cos(baseline[BL_ROLL]))
            baseline_roll = baseline_step(baseline, prm[X_BASELINE], t, gyro[0], gyro[2], v_wheel * kb)
    else:
        status |= INPUT_REJECTED
        ps[P_REJECTED_SAMPLES] += 1.0
    checks |= _bias_filter_step(st, prm, q, v_wheel, vdot_wheel, ratio, measure, res, rec)
    if pp[C_PAPER] == 0.0:
        v, vdot = res[R_SPEED], res[R_ACCEL]  # what the default filter was given
    return status, checks, v, vdot, baseline_roll


def status_bits(st, prm, t: float, status: int, roll_std: float, pitch_std: float) -> int:
    """The validity rule: status (the input bits so far) with CONVERGING, DEGRADED and VALID set at time t (s),
    for the filter that drives the output (prm[X_PIPE][C_PAPER]) with the output's stds (rad).

    Paper's filter: converging for settle_s after each start. Default filter: converging for settle_s
    (resettle_s after a re-initialisation) and until its corrections are quiet once; degraded while a
    monitor (innovations, corrections) holds, while a std exceeds max_valid_std, or through a dV/dt
    transient a 5-axis IMU's pitch cannot be checked in. VALID: fresh, checked inputs and none of those.
    """
    ps, pp = st[X_PIPE], prm[X_PIPE]
    if pp[C_PAPER] != 0.0:
        start = st[X_EKF][S_START]
        if start != start or t - start < pp[C_SETTLE]:
            status |= CONVERGING
    else:
        b_aux = st[X_BEKF_AUX]
        settle = pp[C_SETTLE] if b_aux[A_RESETS] == 0.0 else pp[C_RESETTLE]
        start = b_aux[A_START]
        if start != start or t - start < settle:
            status |= CONVERGING
        elif ps[P_SETTLED_START] != start:  # converged once the accelerometers stopped correcting it
            if st[X_CORRECTIONS][COR_QUIET] != 0.0:
                ps[P_SETTLED_START] = start
            else:
                status |= CONVERGING
        if monitor_degraded(st[X_MONITOR], t) or corrections_degraded(st[X_CORRECTIONS], t):
            status |= DEGRADED
        if max(roll_std, pitch_std) > pp[C_MAX_VALID_STD] or t < ps[P_PITCH_UNSURE_UNTIL]:
            status |= DEGRADED
    if not status & (IMU_STALE | SPEED_STALE | CONVERGING | INPUT_REJECTED | DEGRADED):
        status |= VALID
    return status


def sample_step(st, prm, q, input_lost: bool, res, rec) -> None:
    """One assembled sample q (bus/sample_assembler.py's Q_* layout) through the estimators: the result in res.

    ``input_lost``: an input frame of this sample was dropped (E2E): no estimator step, status
    InputRejected. Both filters run on every sample (the paper's as the reference, beside the
    default); prm[X_PIPE][C_PAPER] chooses the one the outputs come from. rec: what the filters got.
    Stages: ``input_status``, ``estimators_step``, the output's filter, ``status_bits``.
    """
    ps, pp = st[X_PIPE], prm[X_PIPE]
    ekf, b_s, b_aux = st[X_EKF], st[X_BEKF], st[X_BEKF_AUX]
    ps[P_SAMPLES] += 1.0
    t = q[Q_T]
    status = input_status(ps, q)
    checks = 0
    rec[REC_FED] = 0.0
    v = vdot = math.nan
    baseline_roll = st[X_BASELINE][BL_ROLL]
    if input_lost:
        status |= INPUT_REJECTED
        checks = CHECK_INPUT_LOST
    elif not status & IMU_STALE:
        more, checks, v, vdot, baseline_roll = estimators_step(st, prm, q, res, rec)
        status |= more
    if (input_lost or status & IMU_STALE) and q[Q_SOURCE] != 0.0:  # no estimator step: V, dV/dt of the wheels
        v, vdot = q[Q_SPEED], q[Q_ACCEL_LONG]
    if pp[C_PAPER] != 0.0:
        roll, pitch = ekf[S_PHI], ekf[S_THETA]
        roll_std, pitch_std = math.sqrt(ekf[S_P11]), math.sqrt(ekf[S_P22])
        nis, e0, e1, e2 = ekf[S_NIS], ekf[S_E1], ekf[S_E2], ekf[S_E3]
    else:
        roll, pitch = b_aux[A_OUT_ROLL], b_aux[A_OUT_PITCH]
        floor2 = prm[X_BEKF][K_FLOOR2]
        roll_std, pitch_std = math.sqrt(b_s[P00] + floor2), math.sqrt(b_s[P11] + floor2)
        nis, e0, e1, e2 = b_aux[A_NIS], b_aux[A_E0], b_aux[A_E1], b_aux[A_E2]
    status = status_bits(st, prm, t, status, roll_std, pitch_std)
    res[R_T], res[R_ROLL], res[R_PITCH], res[R_ROLL_STD], res[R_PITCH_STD] = t, roll, pitch, roll_std, pitch_std
    res[R_SPEED], res[R_ACCEL], res[R_BASELINE], res[R_STATUS], res[R_NIS] = v, vdot, baseline_roll, status, nis
    res[R_E0], res[R_E1], res[R_E2], res[R_PAPER_ROLL], res[R_PAPER_PITCH] = e0, e1, e2, ekf[S_PHI], ekf[S_THETA]
    res[R_BIAS_X], res[R_BIAS_Y], res[R_BIAS_Z], res[R_CHECKS] = b_s[BIAS_X], b_s[BIAS_Y], b_s[BIAS_Z], checks


def frame_clock(st, prm, t: float) -> int:
    """``clock_check`` of a frame at host time t (s), with the pipeline restarted (and the clock step counted) on
    CLOCK_STEP: the one handling of the verdict, live and in the kernel; returns it (CLOCK_OUTLIER: drop the frame).
    """
    ps = st[X_PIPE]
    clock = clock_check(ps, t)
    if clock == CLOCK_STEP:
        pipeline_restart(st, prm)  # the host clock stepped (NTP, RTC): old times mean nothing now
        ps[P_CLOCK_STEPS] += 1.0
    return clock


def assemble_checked(st, prm, row, t: float, values, q, dropped: bool) -> bool:
    """One frame at host time t (s) into the assembly, after the clock check and its E2E verdict (``dropped``):
    True with the sample in q on the trigger frame (a dropped one too: its values are not used, but the step
    happens, rejected)."""
    if not dropped:
        return assembler_add(st[X_ASSEMBLER], prm[X_ASSEMBLER], row, st[X_FRONT], prm[X_FRONT], st[X_REAR],
                             prm[X_REAR], st[X_VEHICLE], prm[X_VEHICLE], t, values, q)
    if row[ROW_TRIGGER] == 0.0:
        return False  # dropped (counted by the E2E checks) before it reaches the assembler
    assembler_sample(st[X_ASSEMBLER], prm[X_ASSEMBLER], st[X_FRONT], prm[X_FRONT], st[X_REAR], prm[X_REAR],
                     st[X_VEHICLE], prm[X_VEHICLE], t, q)
    return True


def frame_step(st, prm, row, t: float, values, q, res, rec, code: int) -> bool:
    """One decoded frame at host time t (s): True with the result in res on the trigger frame.

    ``row``: the frame's row of the assembler's action table; ``values``: its decoded values; ``code``: its
    E2E verdict (E2E_* bits; 0 without E2E checks), which the caller worked out for this frame after the
    same clock check (a restart resets the E2E checks' history; an outlier time never reaches them).
    """
    if frame_clock(st, prm, t) == CLOCK_OUTLIER:
        return False
    if not assemble_checked(st, prm, row, t, values, q, (code & E2E_DROPPED) != 0):
        return False
    sample_step(st, prm, q, (code & E2E_LOST) != 0, res, rec)
    return True


# every function of the step with its callees, for jit_compiler.jit_functions
KERNEL_FUNCTIONS = tuple(dict.fromkeys((
    *paper_step_module.KERNEL_FUNCTIONS, *bias_step_module.KERNEL_FUNCTIONS, *WHEEL_FUNCTIONS, *ASSEMBLER_FUNCTIONS,
    *INTEGRITY_FUNCTIONS, *GYRO_BIAS_FUNCTIONS, *MONITOR_FUNCTIONS, *CORRECTION_FUNCTIONS, *BASELINE_FUNCTIONS,
    speed_at_lean, accel_long_variance, pipeline_restart, forget_last_time, clock_check,
    _bias_filter_step, assumed_pitch_rate, input_status, estimators_step, status_bits, sample_step,
    frame_clock, assemble_checked, frame_step,
)))
