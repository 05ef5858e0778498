"""Vehicle speed V (m/s) and its derivative dV/dt (m/s^2) from wheel encoders.

Pure objects, no I/O, SI units throughout (m, m/s, m/s^2, s; host times in
seconds, encoder edge times in integer microseconds).

Encoder frames (`EncoderWheel.add_frame`) carry a cumulative tooth count that
wraps at 2^16 and the time of the latest tooth edge in the encoder's own
microsecond clock, which wraps at 2^32 and has an unknown offset from host
time. Every frame whose count advanced gives one exact point (count, edge time);
V is the tooth distance between the newest point and an older one divided by
their edge-time difference, so it has no tooth-count quantisation (only the
1 us timestamp resolution). The older point is the newest one at least
``window_s`` of encoder time and ``min_teeth`` teeth back (or the oldest kept).

Standstill: after the newest edge the wheel has moved less than one tooth
pitch, so V <= pitch / (time since that edge). The time since the edge is
measured in host time from the receive time of the first frame that showed the
edge up to the newest frame (an under-estimate, hence a safe bound), minus
``jitter_s`` of slack against receive-time jitter. V = min(edge-timed V, bound);
it decays monotonically once edges stop, and is exactly 0 (standstill) once
``standstill_s`` passes with no new edge.

Sensor resets: a count that goes backwards (difference mod 2^16 >= 2^15), an
edge time that goes backwards (mod 2^32 >= 2^31), a count change without an
edge-time change or vice versa, or a jump faster than ``max_speed_mps`` is
treated as an encoder reset: the wheel's history restarts from that frame (V is
nan until the next edge, 0 after ``standstill_s`` without one) and
``EncoderWheel.resets`` is incremented. Frames with a non-finite count or edge time
are ignored; fractional values are truncated toward zero, as ``int()`` does, then wrapped
(values of 2^53 and beyond, which only a 64-bit raw signal near its top can carry, are
wrapped as the float64 they decode to).

dV/dt (`VehicleSpeed`) is the derivative state of a 2nd-order Butterworth
low-pass (default 8 Hz) of the selected V, discretised exactly for the actual
sample interval (input averaged over the interval), so dV/dt is that filter
applied to the true dV/dt, delayed by the V window. The IMU accelerations pass a
7 Hz 2nd-order filter (low-frequency delay ~32 ms), so a similar delay is
wanted on dV/dt. Defaults (window_s = 15 ms, 8 Hz) were chosen on an exact
48-tooth encoder model at 100 Hz (V ~ 12 m/s, +4 / -8 m/s^2 phases with 0.15 s
jerk ramps, then 1 + 3 + 6 Hz sinusoidal accelerations), with random tooth
pitch errors of 0 / 0.5 % / 1 % (sigma). RMS dV/dt error against the true
dV/dt passed through the 7 Hz IMU filter (m/s^2), and fitted delays:

    window  cutoff  RMS err (0, 0.5 %, 1 %)   V delay  dV/dt delay
    0 ms    7 Hz    0.26  0.35  0.54          9 ms     46 ms
    0 ms    10 Hz   0.15  0.45  0.86          9 ms     35 ms
    15 ms   7 Hz    0.31  0.37  0.51          9 ms     48 ms
    15 ms   8 Hz    0.24  0.35  0.56          9 ms     44 ms   <- default
    15 ms   10 Hz   0.18  0.41  0.75          9 ms     38 ms
    30 ms   10 Hz   0.27  0.39  0.63          10 ms    42 ms

(V delay is small because the window mean is referred to the newest edge with a
rough acceleration, see EncoderWheel.add_frame.) Pure noise at constant speed
with 0.5 % tooth errors, 15 ms / 8 Hz, measured before that correction was
added: ~0.15 m/s^2 RMS at 5-25 m/s (~0.3 with 1 %). Against the unfiltered true
dV/dt the RMS error is ~0.95 m/s^2 on that profile, almost all of it delay.

One definition: every formula is a plain function on flat float vectors (``wheel_*``,
``encoder_*``, ``signal_*``, ``vehicle_*``): a wheel's constants ``wp`` (WP_*) and state ``w``
(W_*), the vehicle's constants ``vp`` (VP_*) and state ``vs`` (V_*). They use nothing but
``math``, arithmetic, comparisons and indexing (booleans and integers stored as floats, the
tooth history a ring buffer in ``w``), so the classes below, thin holders of those vectors, run
them as ordinary Python and numba compiles the same source for a batch kernel
(``KERNEL_FUNCTIONS``, jit_compiler.jit_functions). Do not raise, allocate or use numpy there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

from ..vector_layout import VectorLayout

__all__ = ["SpeedEstimate", "EncoderWheel", "SpeedSignalWheel", "VehicleSpeed"]

_COUNT_MASK = 0xFFFF
_COUNT_HALF = 1 << 15
_TIME_MASK = 0xFFFFFFFF
_TIME_HALF = 1 << 31
_COUNT_MOD = 65536.0  # tooth counts wrap at 2^16
_TIME_MOD = 4294967296.0  # edge times wrap at 2^32 us
_EXACT_INT = 4503599627370496.0  # 2^52: every float at least this large is an integer
_COUNT_HALF_F = float(_COUNT_HALF)
_TIME_HALF_F = float(_TIME_HALF)
# the previous edge is so long ago (~32 min) that the 32-bit edge time may have wrapped more than once, s
_WRAP_GUARD_S = _TIME_HALF * 0.9e-6
_NAN = math.nan
_ZETA = math.sqrt(0.5)  # Butterworth damping of the dV/dt filter
# below this a repeated V usually means "no tooth this frame", not a lost frame: no extrapolation
_EXTRAPOLATE_MIN_MPS = 3.0
_SLOPE_TAU_S = 0.05  # smoothing of each wheel's own slope for the braking test, s
_LOCK_MARGIN = 0.02  # under braking, the other wheel drives V when it reads this much faster
_LOCK_MARGIN_MPS = 0.3  # ... and by this much more (tooth quantisation at low speed)

# which wheel drives V (SpeedEstimate.source), stored as a float in the vectors
SOURCE_NONE, SOURCE_FRONT, SOURCE_REAR = 0, 1, 2
SOURCE_NAMES = ("none", "front", "rear")
_SRC_NONE, _SRC_FRONT, _SRC_REAR = float(SOURCE_NONE), float(SOURCE_FRONT), float(SOURCE_REAR)
# the kind of a wheel, wp[WP_KIND]
WHEEL_NONE, WHEEL_ENCODER, WHEEL_SIGNAL = 0, 1, 2

# a wheel's constants wp (one layout for every kind; unused fields 0)
WHEEL_PRM = VectorLayout("WP_", "WP_SIZE", "wp", """
    kind            count   WHEEL_*
    stale_s         s       no frame for this long: unavailable
    teeth           count   encoder: teeth per revolution
    radius          m       ... the rolling radius
    pitch           m       ... the arc length per tooth
    window_s        s       ... the minimum edge-timing window
    min_teeth       count   ... the minimum teeth in the window
    standstill_s    s       ... no edge this long: 0 m/s
    jitter_s        s       ... the receive-time jitter slack
    max_speed       m/s     ... a faster jump is a reset
    vmax_tooth_us   us      ... the time per tooth at max_speed
    win_us          us      edge timing: the window
    span_us         us      ... the points kept span this
    history         count   ... and are at most this many
    standstill_mps  m/s     speed signal: below this, 0
""")
# generated from WHEEL_PRM by `python -m motoekf.vector_layout --write`: edit WHEEL_PRM, not these lines
(WP_KIND, WP_STALE_S, WP_TEETH, WP_RADIUS, WP_PITCH, WP_WINDOW_S, WP_MIN_TEETH, WP_STANDSTILL_S, WP_JITTER_S,
 WP_MAX_SPEED, WP_VMAX_TOOTH_US, WP_WIN_US, WP_SPAN_US, WP_HISTORY, WP_STANDSTILL_MPS) = range(15)
WP_SIZE = 15
# end of generated WHEEL_PRM
WHEEL_PRM.verify(globals())

# an encoder wheel's state w: the fixed part, then a ring of points (counts at W_RING + k, edge times at
# W_RING + history + k)
ENCODER_STATE = VectorLayout("W_", "W_RING", "w", """
    resets          count   encoder resets (every kind of wheel has this counter first)
    has_raw         flag    a raw frame was received: the newest ...
    raw_count       count   ... its tooth count (mod 2^16)
    raw_edge        us      ... its edge time (mod 2^32)
    count           count   the unwrapped tooth count
    edge_us         us      the unwrapped edge time
    edge_host       s       the host time of that edge
    last_rx         s       the last frame's host time
    v_edge          m/s     the speed from the last two edges
    v_win           m/s     edge timing: the window's mean speed
    c_win           us      ... its centre
    a_hat           m/s^2   ... a rough acceleration
    head,len        count   the ring's head and length
""")
# generated from ENCODER_STATE by `python -m motoekf.vector_layout --write`: edit ENCODER_STATE, not these lines
(W_RESETS, W_HAS_RAW, W_RAW_COUNT, W_RAW_EDGE, W_COUNT, W_EDGE_US, W_EDGE_HOST, W_LAST_RX, W_V_EDGE, W_V_WIN, W_C_WIN,
 W_A_HAT, W_HEAD, W_LEN) = range(14)
W_RING = 14
# end of generated ENCODER_STATE
ENCODER_STATE.verify(globals())

# a speed signal wheel's state w (after the resets counter of every wheel, W_RESETS)
SIGNAL_STATE = VectorLayout("W_SIG_", "_SIGNAL_STATE_SIZE", "w", """
    v               m/s     the held value
    t               s       its receive time
""", first=1)
# generated from SIGNAL_STATE by `python -m motoekf.vector_layout --write`: edit SIGNAL_STATE, not these lines
(W_SIG_V, W_SIG_T) = range(1, 3)
_SIGNAL_STATE_SIZE = 3
# end of generated SIGNAL_STATE
SIGNAL_STATE.verify(globals())

# the vehicle's constants vp
VEHICLE_PRM = VectorLayout("VP_", "VP_SIZE", "vp", """
    source          count   the configured speed source, SOURCE_*
    dis_rel         1       the wheels disagree beyond this fraction ...
    dis_abs         m/s     ... and this much
    dis_hold        s       ... for this long
    cutoff_hz       Hz      dV/dt's Butterworth low-pass
    max_extrapolate  s      a repeated speed is extrapolated at most this long
    braking         m/s^2   braking harder than this: the faster wheel drives V
    max_accel       m/s^2   the largest plausible dV/dt
    wn              rad/s   the low-pass' natural frequency
    sig             rad/s   ... its decay rate
    wd              rad/s   ... its damped frequency
""")
# generated from VEHICLE_PRM by `python -m motoekf.vector_layout --write`: edit VEHICLE_PRM, not these lines
(VP_SOURCE, VP_DIS_REL, VP_DIS_ABS, VP_DIS_HOLD, VP_CUTOFF_HZ, VP_MAX_EXTRAPOLATE, VP_BRAKING, VP_MAX_ACCEL, VP_WN,
 VP_SIG, VP_WD) = range(11)
VP_SIZE = 11
# end of generated VEHICLE_PRM
VEHICLE_PRM.verify(globals())

# the vehicle's state vs
VEHICLE_STATE = VectorLayout("V_", "VEHICLE_STATE_SIZE", "vs", """
    t               s       the last filter update
    x1              m/s     the low-passed V
    x2              m/s^2   the low-passed dV/dt
    u               m/s     the last input
    src             count   the source wheel, SOURCE_*
    dis_since       s       the wheels disagree since then
    v_raw           m/s     the last raw V
    t_new           s       when it changed
    dt_c            s       the cached interval ...
    p11,p12,p21,p22  1      ... and its transition matrix
    sl_t            s       the source selection: last time
    sl_vf,sl_vr     m/s     ... front and rear speeds
    sl_af,sl_ar     m/s^2   ... front and rear slopes
    lock            count   ... the wheel that drives V while the preferred one locks under braking (SOURCE_*)
""")
# generated from VEHICLE_STATE by `python -m motoekf.vector_layout --write`: edit VEHICLE_STATE, not these lines
(V_T, V_X1, V_X2, V_U, V_SRC, V_DIS_SINCE, V_V_RAW, V_T_NEW, V_DT_C, V_P11, V_P12, V_P21, V_P22, V_SL_T, V_SL_VF,
 V_SL_VR, V_SL_AF, V_SL_AR, V_LOCK) = range(19)
VEHICLE_STATE_SIZE = 19
# end of generated VEHICLE_STATE
VEHICLE_STATE.verify(globals())

# out of vehicle_update: SpeedEstimate's fields in order (booleans 1.0/0.0)
ESTIMATE = VectorLayout("E_", "ESTIMATE_SIZE", "e", """
    speed           m/s     V
    accel           m/s^2   dV/dt
    front,rear      m/s     each wheel's speed
    source          count   SOURCE_*
    disagree        flag    the wheels disagree
    standstill      flag    the vehicle stands
""")
# generated from ESTIMATE by `python -m motoekf.vector_layout --write`: edit ESTIMATE, not these lines
(E_SPEED, E_ACCEL, E_FRONT, E_REAR, E_SOURCE, E_DISAGREE, E_STANDSTILL) = range(7)
ESTIMATE_SIZE = 7
# end of generated ESTIMATE
ESTIMATE.verify(globals())

class SpeedEstimate(NamedTuple):
    """Speed and acceleration at one estimator sample (SI units).

    speed_mps and accel_mps2 are nan only when source == "none".
    """

    speed_mps: float  # V used by the estimator, m/s
    accel_mps2: float  # smoothed dV/dt, m/s^2
    front_mps: float  # front wheel speed, m/s; nan when unavailable
    rear_mps: float  # rear wheel speed, m/s; nan when unavailable
    source: str  # "front", "rear", or "none"
    wheel_disagree: bool  # implausible front/rear disagreement (wheelspin, wheelie, locking)
    standstill: bool  # every available wheel reports exactly 0 m/s


# --- the functions (Python and numba) ------------------------------------------------------


def wheel_mask(x: float, modulus: float) -> float:
    """``int(x) & (modulus - 1)`` for a finite x and a power-of-two modulus (< 2^53), exactly, as a float."""
    if -_EXACT_INT < x < _EXACT_INT:  # larger magnitudes are integers already
        x = float(int(x))  # truncated toward zero
    return x % modulus  # floor modulo, exact for an integer x (numba has no math.fmod)


def wheel_timing_reset(w) -> None:
    """Forget all points of the edge timing."""
    w[W_HEAD] = 0.0
    w[W_LEN] = 0.0
    w[W_V_WIN] = _NAN  # mean speed over the newest window, m/s
    w[W_C_WIN] = 0.0  # centre time of that window, us (encoder clock, unwrapped)
    w[W_A_HAT] = 0.0  # rough acceleration for the window-centre correction, m/s^2


def wheel_timing_restart(w, wp, count: float, edge_us: float) -> None:
    """Start the edge timing afresh from this one point (tooth count, edge time in us); no speed yet."""
    w[W_HEAD] = 0.0
    w[W_LEN] = 1.0
    w[W_RING] = count
    w[W_RING + int(wp[WP_HISTORY])] = edge_us
    w[W_V_WIN] = _NAN
    w[W_A_HAT] = 0.0


def ring_push(w, wp, c_n: float, e_n: float) -> tuple[int, int]:
    """Append a point (unwrapped tooth count, edge time in us) to the ring (the oldest is overwritten when it holds
    WP_HISTORY) and drop the points older than WP_SPAN_US (2 are always kept); returns (head, length)."""
    hist = int(wp[WP_HISTORY])
    ring_e = W_RING + hist
    head = int(w[W_HEAD])
    n = int(w[W_LEN])
    if n < hist:
        k = head + n
        if k >= hist:
            k -= hist
        n += 1
    else:  # full: overwrite the oldest
        k = head
        head += 1
        if head >= hist:
            head = 0
    w[W_RING + k] = c_n
    w[ring_e + k] = e_n
    span = wp[WP_SPAN_US]
    while n > 2 and e_n - w[ring_e + head] > span:
        head += 1
        if head >= hist:
            head = 0
        n -= 1
    w[W_HEAD] = head
    w[W_LEN] = n
    return head, n


def window_start(w, wp, c_n: float, e_n: float, head: int, n: int) -> int:
    """The ring slot of the newest older point at least WP_WIN_US and WP_MIN_TEETH back from the newest (c_n, e_n),
    else the oldest kept."""
    hist = int(wp[WP_HISTORY])
    ring_e = W_RING + hist
    win = wp[WP_WIN_US]
    mt = wp[WP_MIN_TEETH]
    j = n - 2
    k = head + j
    if k >= hist:
        k -= hist
    while j > 0 and (e_n - w[ring_e + k] < win or c_n - w[W_RING + k] < mt):
        j -= 1
        k -= 1
        if k < 0:
            k += hist
    return k


def window_acceleration(w, v_win: float, centre: float, span: float) -> float:
    """A rough acceleration (m/s^2) from window to window: the EMA over ~30 ms of their slopes (the window means
    v_win in m/s at their centres in us), clamped to +-15 m/s^2; 0 for a window over 0.1 s (low speed, restart)."""
    v_prev = w[W_V_WIN]
    a_hat = w[W_A_HAT]
    if span > 100_000:
        a_hat = 0.0
        w[W_A_HAT] = 0.0
    elif v_prev == v_prev:
        dc_us = centre - w[W_C_WIN]
        if dc_us > 0.0:
            a_raw = (v_win - v_prev) * 1e6 / dc_us
            a_hat += (a_raw - a_hat) * (1.0 - math.exp(-dc_us * (1e-6 / 0.03)))
            a_hat = 15.0 if a_hat > 15.0 else (-15.0 if a_hat < -15.0 else a_hat)
            w[W_A_HAT] = a_hat
    w[W_V_WIN] = v_win
    w[W_C_WIN] = centre
    return a_hat


def wheel_timing_add_edge(w, wp, c_n: float, e_n: float) -> float:
    """Add a newer point (unwrapped tooth count, edge time in us); the speed at that edge (m/s, >= 0).

    The speed is the mean over the newest window of at least WP_WIN_US and WP_MIN_TEETH,
    referred to the newest edge with a rough acceleration. Points older than WP_SPAN_US are
    dropped; at most WP_HISTORY points are kept (the oldest is overwritten).
    """
    head, n = ring_push(w, wp, c_n, e_n)
    k = window_start(w, wp, c_n, e_n, head, n)
    span = e_n - w[W_RING + int(wp[WP_HISTORY]) + k]
    v_win = (c_n - w[W_RING + k]) * wp[WP_PITCH] * 1e6 / span
    # The window mean is the speed at the window centre, whose age varies from frame to frame; referred to the
    # newest edge with the rough acceleration, which removes that jitter and most of the window delay.
    a_hat = window_acceleration(w, v_win, e_n - 0.5 * span, span)
    v = v_win + a_hat * 0.5 * span * 1e-6
    return v if v > 0.0 else 0.0


def encoder_reset(w, wp) -> None:
    """Forget all frames of an encoder wheel (W_RESETS is kept)."""
    w[W_HAS_RAW] = 0.0
    w[W_RAW_COUNT] = 0.0
    w[W_RAW_EDGE] = 0.0
    w[W_COUNT] = 0.0  # unwrapped tooth count
    w[W_EDGE_US] = 0.0  # unwrapped edge time, us
    wheel_timing_reset(w)
    w[W_EDGE_HOST] = _NAN  # host receive time of the first frame showing the newest edge, s
    w[W_LAST_RX] = _NAN  # host receive time of the newest accepted frame, s
    w[W_V_EDGE] = _NAN  # edge-timed speed, referred to the newest edge, m/s


def encoder_restart(w, wp, t_rx: float, count: float, edge: float) -> None:
    """History restarts from this frame (host time t_rx in s, raw count, raw edge time in us)."""
    w[W_HAS_RAW] = 1.0
    w[W_RAW_COUNT] = count
    w[W_RAW_EDGE] = edge
    w[W_COUNT] = count
    w[W_EDGE_US] = edge
    wheel_timing_restart(w, wp, count, edge)
    w[W_EDGE_HOST] = t_rx
    w[W_LAST_RX] = t_rx
    w[W_V_EDGE] = _NAN


def encoder_add_frame(w, wp, t_rx: float, tooth_count: float, edge_time_us: float) -> None:
    """Add a frame: host receive time t_rx (s), tooth count (mod 2^16), edge time (us, mod 2^32).

    Non-finite values are ignored; fractions are truncated toward zero as ``int()`` does.
    """
    if not (math.isfinite(tooth_count) and math.isfinite(edge_time_us) and math.isfinite(t_rx)):
        return
    count = wheel_mask(tooth_count, _COUNT_MOD)
    edge = wheel_mask(edge_time_us, _TIME_MOD)
    if w[W_HAS_RAW] == 0.0:
        encoder_restart(w, wp, t_rx, count, edge)
        return
    if t_rx < w[W_LAST_RX]:  # out of order: ignore
        return
    w[W_LAST_RX] = t_rx
    dc = count - w[W_RAW_COUNT]
    if dc < 0.0:
        dc += _COUNT_MOD
    de = edge - w[W_RAW_EDGE]
    if de < 0.0:
        de += _TIME_MOD
    if dc == 0.0:
        if de == 0.0:
            return  # no new edge
        w[W_RESETS] += 1.0  # edge time changed without a tooth
        encoder_restart(w, wp, t_rx, count, edge)
        return
    if t_rx - w[W_EDGE_HOST] > _WRAP_GUARD_S:
        # the previous edge is so long ago (~32 min) that the 32-bit edge time may have wrapped
        # more than once: start afresh from this edge (not a sensor fault)
        encoder_restart(w, wp, t_rx, count, edge)
        return
    if dc >= _COUNT_HALF_F or de == 0.0 or de >= _TIME_HALF_F or de < dc * wp[WP_VMAX_TOOTH_US]:
        w[W_RESETS] += 1.0  # backwards count / time, or implausibly fast
        encoder_restart(w, wp, t_rx, count, edge)
        return
    w[W_RAW_COUNT] = count
    w[W_RAW_EDGE] = edge
    c_n = w[W_COUNT] + dc
    e_n = w[W_EDGE_US] + de
    w[W_COUNT] = c_n
    w[W_EDGE_US] = e_n
    w[W_EDGE_HOST] = t_rx
    w[W_V_EDGE] = wheel_timing_add_edge(w, wp, c_n, e_n)


def encoder_speed_at(w, wp, t: float) -> float:
    """Encoder wheel speed (m/s) at host time t (s); nan if never seen, stale, or not enough edges yet."""
    last_rx = w[W_LAST_RX]
    if not t - last_rx <= wp[WP_STALE_S]:  # also catches nan (never seen)
        return _NAN
    elapsed = last_rx - w[W_EDGE_HOST]
    if elapsed >= wp[WP_STANDSTILL_S]:
        return 0.0
    v = w[W_V_EDGE]
    e = elapsed - wp[WP_JITTER_S]
    if e > 0.0:
        bound = wp[WP_PITCH] / e
        if bound < v:
            return bound
    return v


def signal_reset(w, wp) -> None:
    """Forget the held value of a speed-signal wheel."""
    w[W_SIG_V] = _NAN
    w[W_SIG_T] = _NAN


def signal_add_speed(w, wp, t_rx: float, speed_mps: float) -> None:
    """Add a speed value (m/s) received at host time t_rx (s); < 0 or non-finite: ignored."""
    v = float(speed_mps)
    if not (v >= 0.0 and math.isfinite(v) and math.isfinite(t_rx)):
        return
    w[W_SIG_V] = 0.0 if v < wp[WP_STANDSTILL_MPS] else v
    w[W_SIG_T] = t_rx


def signal_speed_at(w, wp, t: float) -> float:
    """Latest speed (m/s) at host time t (s); nan before the first value or when stale."""
    if not t - w[W_SIG_T] <= wp[WP_STALE_S]:
        return _NAN
    return w[W_SIG_V]


def wheel_reset(w, wp) -> None:
    """Forget all frames of any wheel kind (W_RESETS is kept)."""
    kind = wp[WP_KIND]
    if kind == WHEEL_ENCODER:
        encoder_reset(w, wp)
    elif kind == WHEEL_SIGNAL:
        signal_reset(w, wp)


def wheel_value_time(w, wp) -> float:
    """Host time (s) of a speed-signal wheel's latest value, which may repeat the one before (a value
    quantised coarser than the speed changes between frames); -inf for an encoder (its V is new with each
    edge) or an absent wheel."""
    if wp[WP_KIND] == WHEEL_SIGNAL and w[W_SIG_T] == w[W_SIG_T]:
        return w[W_SIG_T]
    return -math.inf


def wheel_speed_at(w, wp, t: float) -> float:
    """Speed (m/s) of any wheel kind at host time t (s); always nan for an absent wheel."""
    kind = wp[WP_KIND]
    if kind == WHEEL_ENCODER:
        return encoder_speed_at(w, wp, t)
    if kind == WHEEL_SIGNAL:
        return signal_speed_at(w, wp, t)
    return _NAN


def preferred_source(vp, vf: float, vr: float, f_ok: bool, r_ok: bool) -> tuple[float, float]:
    """(source as SOURCE_*, V in m/s): VP_SOURCE while it is available (f_ok/r_ok: not nan), else the other."""
    if vp[VP_SOURCE] == _SRC_FRONT:
        if f_ok:
            return _SRC_FRONT, vf
        if r_ok:
            return _SRC_REAR, vr
        return _SRC_NONE, _NAN
    if r_ok:
        return _SRC_REAR, vr
    if f_ok:
        return _SRC_FRONT, vf
    return _SRC_NONE, _NAN


def wheel_slopes(vs, t: float, vf: float, vr: float) -> None:
    """Each wheel's own slope (m/s^2), smoothed over _SLOPE_TAU_S, to host time t (s) with both wheels' speeds."""
    dt = t - vs[V_SL_T]
    if 0.0 < dt < 0.2 and vs[V_SL_VF] == vs[V_SL_VF] and vs[V_SL_VR] == vs[V_SL_VR]:
        a = dt / (dt + _SLOPE_TAU_S)
        vs[V_SL_AF] += a * ((vf - vs[V_SL_VF]) / dt - vs[V_SL_AF])
        vs[V_SL_AR] += a * ((vr - vs[V_SL_VR]) / dt - vs[V_SL_AR])
    else:
        vs[V_SL_AF] = 0.0
        vs[V_SL_AR] = 0.0
    vs[V_SL_T] = t
    vs[V_SL_VF] = vf
    vs[V_SL_VR] = vr


def locked_wheel(vs, vp, src: float, v: float, vf: float, vr: float) -> float:
    """The wheel (SOURCE_*) that drives V while the preferred one (src, v in m/s) locks under braking, or
    SOURCE_NONE: both slow down harder than VP_BRAKING and the other reads clearly faster; it stays on the faster
    wheel until the two agree again (also while the other spins up)."""
    lock = vs[V_LOCK]
    if lock == _SRC_NONE:
        other, vo = (_SRC_REAR, vr) if src == _SRC_FRONT else (_SRC_FRONT, vf)
        braking = vp[VP_BRAKING]
        if vs[V_SL_AF] < -braking and vs[V_SL_AR] < -braking and vo > v * (1.0 + _LOCK_MARGIN) + _LOCK_MARGIN_MPS:
            lock = other
    else:
        vl, vn = (vf, vr) if lock == _SRC_FRONT else (vr, vf)
        if vl <= vn * (1.0 + 0.5 * _LOCK_MARGIN) + 0.5 * _LOCK_MARGIN_MPS:
            lock = _SRC_NONE
    return lock


def vehicle_select(vs, vp, t: float, vf: float, vr: float, f_ok: bool, r_ok: bool) -> tuple[float, float]:
    """(source as SOURCE_*, V in m/s) at host time t (s) from the wheel speeds vf, vr (m/s; f_ok/r_ok: not nan).

    VP_SOURCE is preferred while it is available, the other is the fallback. While both wheels
    decelerate harder than VP_BRAKING (each wheel's own smoothed slope, m/s^2) and the other
    wheel reads clearly faster, the preferred one is locking: the other drives V (the lock
    hand-over, V_LOCK) until the two agree again.
    """
    src, v = preferred_source(vp, vf, vr, f_ok, r_ok)
    if not (f_ok and r_ok):
        vs[V_SL_T] = _NAN
        vs[V_LOCK] = _SRC_NONE
        return src, v
    wheel_slopes(vs, t, vf, vr)
    lock = locked_wheel(vs, vp, src, v, vf, vr)
    vs[V_LOCK] = lock
    if lock != _SRC_NONE:
        return lock, (vf if lock == _SRC_FRONT else vr)
    return src, v


def vehicle_phi(vs, vp, dt: float) -> tuple[float, float, float, float]:
    """State transition of the 2nd-order low-pass over dt (s), exact, cached in vs for repeated dt."""
    if dt == vs[V_DT_C]:
        return vs[V_P11], vs[V_P12], vs[V_P21], vs[V_P22]
    w = vp[VP_WN]
    sig = vp[VP_SIG]
    wd = vp[VP_WD]
    ex = math.exp(-sig * dt)
    c = math.cos(wd * dt)
    s = math.sin(wd * dt) / wd
    p11, p12, p21, p22 = ex * (c + sig * s), ex * s, -ex * w * w * s, ex * (c - sig * s)
    vs[V_DT_C] = dt
    vs[V_P11] = p11
    vs[V_P12] = p12
    vs[V_P21] = p21
    vs[V_P22] = p22
    return p11, p12, p21, p22


def vehicle_reset(vs, vp) -> None:
    """Restart the dV/dt filter, the disagreement timer and the front/rear selection (not the wheels)."""
    vs[V_T] = _NAN  # time of the previous filter update, s
    vs[V_X1] = _NAN  # low-passed V, m/s
    vs[V_X2] = 0.0  # its derivative, m/s^2
    vs[V_U] = _NAN  # previous filter input, m/s
    vs[V_SRC] = _SRC_NONE
    vs[V_DIS_SINCE] = _NAN
    vs[V_V_RAW] = _NAN  # last raw V of the selected wheel, m/s
    vs[V_T_NEW] = _NAN  # time it last changed, s
    vs[V_SL_T] = _NAN  # t, vf, vr of the last selection; smoothed slopes (m/s^2)
    vs[V_SL_VF] = _NAN
    vs[V_SL_VR] = _NAN
    vs[V_SL_AF] = 0.0
    vs[V_SL_AR] = 0.0
    vs[V_LOCK] = _SRC_NONE  # the wheel that drives V while the preferred one locks under braking


def wheels_disagree(vs, vp, vf: float, vr: float, t: float, f_ok: bool, r_ok: bool) -> bool:
    """Front and rear (m/s) differ by more than disagree_rel of the faster and disagree_abs_mps, for disagree_hold_s
    or longer by host time t (s); the start of the disagreement in vs[V_DIS_SINCE] (NaN: none)."""
    if f_ok and r_ok:
        hi = vf if vf > vr else vr
        thr = vp[VP_DIS_REL] * hi
        if thr < vp[VP_DIS_ABS]:
            thr = vp[VP_DIS_ABS]
        if abs(vf - vr) > thr:
            if vs[V_DIS_SINCE] != vs[V_DIS_SINCE]:
                vs[V_DIS_SINCE] = t
            return t - vs[V_DIS_SINCE] >= vp[VP_DIS_HOLD]
    vs[V_DIS_SINCE] = _NAN
    return False


def vehicle_forget(vs, out, o: int) -> None:
    """No wheel drives V: the low-pass forgets everything and out[o:o+7] says unknown."""
    vs[V_T] = _NAN
    vs[V_X1] = _NAN
    vs[V_X2] = 0.0
    vs[V_U] = _NAN
    vs[V_SRC] = _SRC_NONE
    vs[V_V_RAW] = _NAN
    out[o + E_SPEED] = _NAN
    out[o + E_ACCEL] = _NAN
    out[o + E_SOURCE] = _SRC_NONE
    out[o + E_STANDSTILL] = 0.0


def speed_input(vs, vp, v: float, src: float, t: float, tf: float, tr: float, x1: float) -> tuple[float, float]:
    """The input V (m/s) the low-pass takes at t (s) from the source wheel's v, and its state x1 (m/s) for it.

    A source switch shifts x1 so that it is not seen as acceleration. The same value again (at least
    _EXTRAPOLATE_MIN_MPS) is extrapolated with the smoothed dV/dt from the later of its change and its
    latest frame (tf, tr: each wheel's; a frame that repeats a quantised value is news: extrapolating past it fed
    dV/dt back into V until V ran off by several m/s; an ABS speed of 1/64 m/s at 100 Hz repeats below 1.6 m/s^2).
    """
    if src != vs[V_SRC]:
        x1 += v - vs[V_U]
        vs[V_U] = v
        vs[V_SRC] = src
        vs[V_V_RAW] = v
        vs[V_T_NEW] = t
    elif v != vs[V_V_RAW] or v < _EXTRAPOLATE_MIN_MPS:
        vs[V_V_RAW] = v
        vs[V_T_NEW] = t
    else:
        latest = tf if src == _SRC_FRONT else tr
        age = t - (vs[V_T_NEW] if vs[V_T_NEW] > latest else latest)
        if 0.0 < age <= vp[VP_MAX_EXTRAPOLATE]:
            v += vs[V_X2] * age
            if v < 0.0:
                v = 0.0
    return v, x1


def vehicle_low_pass(vs, vp, v: float, x1: float, t: float) -> float:
    """The Butterworth low-pass of V advanced to t (s) with the input v (m/s; first-order hold over the
    interval); returns its dV/dt (m/s^2) clipped to +-max_accel_mps2 (no motorcycle changes speed faster: a wheel
    that locks or spins up faster than that is not the vehicle)."""
    dt = t - vs[V_T]
    if dt > 0.0:
        p11, p12, p21, p22 = vehicle_phi(vs, vp, dt)
        u = 0.5 * (vs[V_U] + v)
        d1 = x1 - u
        x2 = vs[V_X2]
        vs[V_X1] = u + p11 * d1 + p12 * x2
        vs[V_X2] = p21 * d1 + p22 * x2
        vs[V_T] = t
        vs[V_U] = v
    else:
        vs[V_X1] = x1
    a = vs[V_X2]
    amax = vp[VP_MAX_ACCEL]
    return -amax if a < -amax else (amax if a > amax else a)


def vehicle_update_speeds(vs, vp, vf: float, vr: float, t: float, out, o: int, tf: float = -math.inf,
                          tr: float = -math.inf) -> None:
    """The estimate at host time t (s) from the wheel speeds vf, vr (m/s, nan: unavailable) into out[o:o+7];
    tf, tr: the host times (s) of the wheels' latest values (``wheel_value_time``; -inf: unknown)."""
    f_ok = vf == vf
    r_ok = vr == vr
    src, v = vehicle_select(vs, vp, t, vf, vr, f_ok, r_ok)
    disagree = wheels_disagree(vs, vp, vf, vr, t, f_ok, r_ok)
    out[o + E_FRONT] = vf
    out[o + E_REAR] = vr
    out[o + E_DISAGREE] = 1.0 if disagree else 0.0
    if src == _SRC_NONE:
        vehicle_forget(vs, out, o)
        return
    standstill = (not f_ok or vf == 0.0) and (not r_ok or vr == 0.0)
    out[o + E_SOURCE] = src
    out[o + E_STANDSTILL] = 1.0 if standstill else 0.0
    x1 = vs[V_X1]
    if x1 != x1:  # (re)initialise at rest on the first valid V
        vs[V_X1] = v
        vs[V_X2] = 0.0
        vs[V_U] = v
        vs[V_T] = t
        vs[V_SRC] = src
        vs[V_V_RAW] = v
        vs[V_T_NEW] = t
        out[o + E_SPEED] = v
        out[o + E_ACCEL] = 0.0
        return
    v, x1 = speed_input(vs, vp, v, src, t, tf, tr, x1)
    out[o + E_ACCEL] = vehicle_low_pass(vs, vp, v, x1, t)
    out[o + E_SPEED] = v


def vehicle_update_at(vs, vp, fw, fp, rw, rp, t: float, out, o: int) -> None:
    """``vehicle_update`` into out[o:o+7]."""
    vehicle_update_speeds(vs, vp, wheel_speed_at(fw, fp, t), wheel_speed_at(rw, rp, t), t, out, o,
                          wheel_value_time(fw, fp), wheel_value_time(rw, rp))


def vehicle_update(vs, vp, fw, fp, rw, rp, t: float, out) -> None:
    """The estimate at host time t (s) from the front (fw, fp) and rear (rw, rp) wheels into out[0:7].

    out: V (m/s), dV/dt (m/s^2), front and rear speed (m/s), source (SOURCE_*),
    wheel_disagree and standstill (1.0/0.0): SpeedEstimate's fields in order.
    """
    vehicle_update_at(vs, vp, fw, fp, rw, rp, t, out, 0)


# every function of the wheel speed, for jit_compiler.jit_functions
KERNEL_FUNCTIONS = (wheel_mask, wheel_timing_reset, wheel_timing_restart, ring_push, window_start, window_acceleration,
                    wheel_timing_add_edge, encoder_reset, encoder_restart, encoder_add_frame, encoder_speed_at,
                    signal_reset, signal_add_speed, signal_speed_at, wheel_reset, wheel_value_time, wheel_speed_at,
                    preferred_source, wheel_slopes, locked_wheel, vehicle_select, vehicle_phi, vehicle_reset,
                    wheels_disagree, vehicle_forget, speed_input, vehicle_low_pass, vehicle_update_speeds,
                    vehicle_update_at, vehicle_update)


# --- the constants (set-up, may raise) --------------------------------------------------------


def encoder_parameters(teeth: int = 48, radius_m: float = 0.30, window_s: float = 0.015, standstill_s: float = 0.5,
                       min_teeth: int = 1, stale_s: float = 0.1, jitter_s: float = 0.002,
                       max_speed_mps: float = 120.0, history: int = 32) -> list[float]:
    """The constants wp of an encoder wheel (see EncoderWheel); ValueError for bad ones."""
    if teeth < 1 or not radius_m > 0 or not window_s >= 0 or not standstill_s > 0:
        raise ValueError("teeth >= 1, radius_m > 0, window_s >= 0 and standstill_s > 0 required")
    if min_teeth < 1 or not stale_s > 0 or not jitter_s >= 0 or not max_speed_mps > 0 or history < 2:
        raise ValueError("min_teeth >= 1, stale_s > 0, jitter_s >= 0, max_speed_mps > 0, history >= 2")
    wp = [0.0] * WP_SIZE
    wp[WP_KIND] = float(WHEEL_ENCODER)
    teeth = int(teeth)
    radius_m = float(radius_m)
    window_s = float(window_s)
    standstill_s = float(standstill_s)
    max_speed_mps = float(max_speed_mps)
    pitch = 2.0 * math.pi * radius_m / teeth
    wp[WP_TEETH], wp[WP_RADIUS], wp[WP_PITCH] = float(teeth), radius_m, pitch
    wp[WP_WINDOW_S], wp[WP_MIN_TEETH] = window_s, float(int(min_teeth))
    wp[WP_STANDSTILL_S], wp[WP_STALE_S], wp[WP_JITTER_S] = standstill_s, float(stale_s), float(jitter_s)
    wp[WP_MAX_SPEED] = max_speed_mps
    wp[WP_VMAX_TOOTH_US] = pitch / max_speed_mps * 1e6  # minimum plausible edge-time difference per tooth, us
    wp[WP_WIN_US] = window_s * 1e6
    wp[WP_SPAN_US] = max(window_s, standstill_s) * 1e6
    wp[WP_HISTORY] = float(int(history))
    return wp


def signal_parameters(standstill_mps: float = 0.3, stale_s: float = 0.5) -> list[float]:
    """The constants wp of a speed-signal wheel (see SpeedSignalWheel); ValueError for bad ones."""
    if not standstill_mps >= 0 or not stale_s > 0:
        raise ValueError("standstill_mps >= 0 and stale_s > 0 required")
    wp = [0.0] * WP_SIZE
    wp[WP_KIND] = float(WHEEL_SIGNAL)
    wp[WP_STANDSTILL_MPS] = float(standstill_mps)
    wp[WP_STALE_S] = float(stale_s)
    return wp


def no_wheel_parameters() -> list[float]:
    """The constants wp of an absent wheel (its speed is always nan)."""
    wp = [0.0] * WP_SIZE
    wp[WP_KIND] = float(WHEEL_NONE)
    return wp


def wheel_initial_state(wp: Sequence[float]) -> list[float]:
    """A fresh state w for a wheel with the constants wp (no frames, no resets)."""
    kind = wp[WP_KIND]
    if kind == WHEEL_ENCODER:
        size = W_RING + 2 * int(wp[WP_HISTORY])
    elif kind == WHEEL_SIGNAL:
        size = _SIGNAL_STATE_SIZE
    else:
        size = 1
    w = [0.0] * size
    wheel_reset(w, wp)
    return w


def vehicle_parameters(source_code: int = SOURCE_FRONT, disagree_rel: float = 0.2, disagree_abs_mps: float = 1.5,
                       disagree_hold_s: float = 0.2, accel_cutoff_hz: float = 8.0, max_extrapolate_s: float = 0.1,
                       braking_mps2: float = 2.0, max_accel_mps2: float = 15.0) -> list[float]:
    """The constants vp of the vehicle speed (see VehicleSpeed; source_code SOURCE_FRONT or SOURCE_REAR)."""
    if source_code not in (SOURCE_FRONT, SOURCE_REAR):
        raise ValueError("source must be 'front' or 'rear'")
    if not accel_cutoff_hz > 0 or not disagree_rel >= 0 or not disagree_abs_mps >= 0:
        raise ValueError("accel_cutoff_hz > 0, disagree_rel >= 0 and disagree_abs_mps >= 0 required")
    if not disagree_hold_s >= 0:
        raise ValueError("disagree_hold_s >= 0 required")
    vp = [0.0] * VP_SIZE
    vp[VP_SOURCE] = float(source_code)
    vp[VP_DIS_REL], vp[VP_DIS_ABS], vp[VP_DIS_HOLD] = float(disagree_rel), float(disagree_abs_mps), float(
        disagree_hold_s)
    vp[VP_CUTOFF_HZ] = float(accel_cutoff_hz)
    vp[VP_MAX_EXTRAPOLATE], vp[VP_BRAKING] = float(max_extrapolate_s), float(braking_mps2)
    vp[VP_MAX_ACCEL] = float(max_accel_mps2)
    wn = 2.0 * math.pi * vp[VP_CUTOFF_HZ]
    vp[VP_WN] = wn
    vp[VP_SIG] = _ZETA * wn  # decay rate and damped frequency of the low-pass (rad/s), for vehicle_phi
    vp[VP_WD] = wn * math.sqrt(1.0 - _ZETA * _ZETA)
    return vp


def vehicle_initial_state(vp: Sequence[float]) -> list[float]:
    """A fresh state vs for the vehicle speed with the constants vp."""
    vs = [0.0] * VEHICLE_STATE_SIZE
    vs[V_DT_C], vs[V_P11], vs[V_P22] = _NAN, 1.0, 1.0
    vehicle_reset(vs, vp)
    return vs


# --- the holders (the live objects) ----------------------------------------------------------


class EncoderWheel:
    """One wheel from (cumulative tooth count, latest edge time) frames.

    teeth: encoder teeth per revolution; radius_m: rolling radius (m).
    window_s: minimum encoder-time span of the edge-timing window (s); the
    span is at least ``min_teeth`` teeth, so it gets longer at low speed.
    standstill_s: no new edge for this long (s) -> V = 0 (standstill).
    stale_s: no frame at all for this long (s) -> speed() is nan (unavailable).
    jitter_s: slack (s) subtracted from the time since the last edge before
    applying the pitch / time bound, against receive-time jitter.
    max_speed_mps: faster apparent jumps are treated as a sensor reset.
    (``encoder_*`` on the state ``w`` with the constants ``wp``.)
    """

    __slots__ = ("w", "wp")

    def __init__(
        self,
        teeth: int = 48,
        radius_m: float = 0.30,
        window_s: float = 0.015,
        standstill_s: float = 0.5,
        *,
        min_teeth: int = 1,
        stale_s: float = 0.1,
        jitter_s: float = 0.002,
        max_speed_mps: float = 120.0,
        history: int = 32,
    ) -> None:
        self.wp = encoder_parameters(teeth, radius_m, window_s, standstill_s, min_teeth, stale_s, jitter_s,
                                     max_speed_mps, history)
        self.w = wheel_initial_state(self.wp)

    teeth = WHEEL_PRM.slot("teeth", writable=False)  # Encoder teeth per revolution.
    radius_m = WHEEL_PRM.slot("radius", writable=False)  # Rolling radius, m.
    pitch_m = WHEEL_PRM.slot("pitch", writable=False)  # Arc length per tooth, m.
    window_s = WHEEL_PRM.slot("window_s", writable=False)  # Minimum edge-timing window, s.
    min_teeth = WHEEL_PRM.slot("min_teeth", writable=False)  # Minimum teeth in the window.
    standstill_s = WHEEL_PRM.slot("standstill_s", writable=False)  # No edge this long -> 0 m/s, s.
    stale_s = WHEEL_PRM.slot("stale_s", writable=False)  # No frame this long -> unavailable, s.
    jitter_s = WHEEL_PRM.slot("jitter_s", writable=False)  # Receive-time jitter slack, s.
    max_speed_mps = WHEEL_PRM.slot("max_speed", writable=False)  # Faster jumps are a reset, m/s.

    resets = ENCODER_STATE.slot("resets")  # sensor resets seen (a diagnostic counter, kept by reset())

    def reset(self) -> None:
        """Forget all frames (the ``resets`` diagnostic counter is kept)."""
        encoder_reset(self.w, self.wp)

    def add_frame(self, t_rx: float, tooth_count: int, edge_time_us: int) -> None:
        """Add a frame: host receive time t_rx (s), tooth count (mod 2^16), edge time (us, mod 2^32)."""
        try:
            count = int(tooth_count) & _COUNT_MASK
            edge = int(edge_time_us) & _TIME_MASK
            t_rx = float(t_rx)
        except (TypeError, ValueError, OverflowError):
            return
        encoder_add_frame(self.w, self.wp, t_rx, float(count), float(edge))

    def speed(self, t: float) -> float:
        """Wheel speed (m/s) at host time t (s); nan if never seen, stale, or not enough edges yet."""
        return encoder_speed_at(self.w, self.wp, t)


class SpeedSignalWheel:
    """A ready speed signal (m/s) as ABS units broadcast, instead of ticks.

    Sample-and-hold of the latest accepted value; values < 0 or non-finite are
    ignored (they neither change the value nor refresh it). Values below
    ``standstill_mps`` (m/s) are reported as exactly 0 (standstill). After
    ``stale_s`` (s) without an accepted value the wheel is unavailable (nan).
    (``signal_*`` on the state ``w`` with the constants ``wp``.)
    """

    __slots__ = ("w", "wp")

    def __init__(self, standstill_mps: float = 0.3, *, stale_s: float = 0.5) -> None:
        self.wp = signal_parameters(standstill_mps, stale_s)
        self.w = wheel_initial_state(self.wp)

    standstill_mps = WHEEL_PRM.slot("standstill_mps", writable=False)  # Below this -> 0, m/s.
    stale_s = WHEEL_PRM.slot("stale_s", writable=False)  # No value this long -> unavailable, s.

    def reset(self) -> None:
        """Forget the held value."""
        signal_reset(self.w, self.wp)

    def add_speed(self, t_rx: float, speed_mps: float) -> None:
        """Add a speed value (m/s) received at host time t_rx (s)."""
        try:
            v = float(speed_mps)
            t_rx = float(t_rx)
        except (TypeError, ValueError, OverflowError):
            return
        signal_add_speed(self.w, self.wp, t_rx, v)

    def speed(self, t: float) -> float:
        """Latest speed (m/s) at host time t (s); nan before the first value or when stale."""
        return signal_speed_at(self.w, self.wp, t)


_NO_WHEEL_WP = no_wheel_parameters()
_OUR_WHEELS = (EncoderWheel, SpeedSignalWheel)


class VehicleSpeed:
    """Combines front and rear wheels; front drives V by default, rear as fallback; smooths dV/dt.

    front, rear: EncoderWheel, SpeedSignalWheel (anything with speed(t)) or None.
    source: preferred wheel, "front" or "rear"; the other is the fallback.
    disagree_rel, disagree_abs_mps, disagree_hold_s: wheel_disagree is set when
    |Vf - Vr| > max(disagree_abs_mps, disagree_rel * max(Vf, Vr)) for at least
    disagree_hold_s (s).
    accel_cutoff_hz: cutoff of the 2nd-order Butterworth low-pass whose
    derivative is dV/dt (Hz).
    braking_mps2: while both wheels decelerate harder than this (each wheel's own
    smoothed slope), the faster of the two drives V, as an ABS reference speed
    does: under braking both tyres slip backwards and the slower one is locking.
    (A front wheel braked in a wheelie does not count: the rear is not slowing.)
    max_accel_mps2: dV/dt is clipped to +-this (about 1.5 g: more than any
    motorcycle brakes or accelerates) so a locking or spinning wheel cannot put a
    non-physical spike into the estimator.
    max_extrapolate_s: while the selected wheel repeats the same value (>= 3 m/s)
    (no new frame/edge, e.g. lost frames), V is extrapolated from it with the
    smoothed dV/dt for up to this long (s), clipped at 0; this avoids a flat-then-
    step input that would show up as a dV/dt spike.

    ``vehicle_update`` on the state ``vs`` with the constants ``vp``; ``fw, fp`` and ``rw, rp``
    are the front and rear wheels' vectors (an absent wheel's when None).
    """

    __slots__ = ("_front", "_rear", "vs", "vp", "fw", "fp", "rw", "rp", "_ours", "_out")

    def __init__(
        self,
        front: object | None,
        rear: object | None,
        source: str = "front",
        disagree_rel: float = 0.2,
        disagree_abs_mps: float = 1.5,
        disagree_hold_s: float = 0.2,
        accel_cutoff_hz: float = 8.0,
        *,
        max_extrapolate_s: float = 0.1,
        braking_mps2: float = 2.0,
        max_accel_mps2: float = 15.0,
    ) -> None:
        if source not in ("front", "rear"):
            raise ValueError("source must be 'front' or 'rear'")
        self.vp = vehicle_parameters(SOURCE_NAMES.index(source), disagree_rel, disagree_abs_mps, disagree_hold_s,
                                     accel_cutoff_hz, max_extrapolate_s, braking_mps2, max_accel_mps2)
        self.vs = vehicle_initial_state(self.vp)
        self._front = front
        self._rear = rear
        # a wheel of ours (or none) runs inside vehicle_update; anything else with speed(t) is asked in Python
        self._ours = all(x is None or isinstance(x, _OUR_WHEELS) for x in (front, rear))
        self.fw, self.fp = ([0.0], _NO_WHEEL_WP) if not isinstance(front, _OUR_WHEELS) else (front.w, front.wp)
        self.rw, self.rp = ([0.0], _NO_WHEEL_WP) if not isinstance(rear, _OUR_WHEELS) else (rear.w, rear.wp)
        self._out = [0.0] * ESTIMATE_SIZE

    front = property(lambda self: self._front, doc="The front wheel object, or None.")
    rear = property(lambda self: self._rear, doc="The rear wheel object, or None.")
    source = property(lambda self: SOURCE_NAMES[int(self.vp[VP_SOURCE])], doc='Preferred wheel, "front" or "rear".')
    disagree_rel = VEHICLE_PRM.slot("dis_rel", writable=False)  # Relative disagreement threshold.
    disagree_abs_mps = VEHICLE_PRM.slot("dis_abs", writable=False)  # Absolute disagreement threshold, m/s.
    disagree_hold_s = VEHICLE_PRM.slot("dis_hold", writable=False)  # Disagreement hold time, s.
    accel_cutoff_hz = VEHICLE_PRM.slot("cutoff_hz", writable=False)  # dV/dt low-pass cutoff, Hz.
    max_extrapolate_s = VEHICLE_PRM.slot("max_extrapolate", writable=False)  # Extrapolation limit, s.
    braking_mps2 = VEHICLE_PRM.slot("braking", writable=False)  # Braking threshold of the lock hand-over, m/s^2.
    max_accel_mps2 = VEHICLE_PRM.slot("max_accel", writable=False)  # dV/dt clip, m/s^2.

    def reset(self) -> None:
        """Restart the dV/dt filter and the disagreement timer (the wheels are not reset)."""
        vehicle_reset(self.vs, self.vp)

    def update(self, t: float) -> SpeedEstimate:
        """Estimate at host time t (s); call once per estimator sample, t monotonic."""
        o = self._out
        if self._ours:
            vehicle_update(self.vs, self.vp, self.fw, self.fp, self.rw, self.rp, t, o)
        else:
            f, r = self._front, self._rear
            vehicle_update_speeds(self.vs, self.vp, f.speed(t) if f is not None else _NAN,
                                  r.speed(t) if r is not None else _NAN, t, o, 0)
        return SpeedEstimate(o[0], o[1], o[2], o[3], SOURCE_NAMES[int(o[4])], o[5] != 0.0, o[6] != 0.0)


def speed_at_lean(roll: float, pitch: float, gyro: tuple[float, float, float], v_wheel: float, vdot_wheel: float,
                  ratio: float, lean_rate_term: bool = True) -> tuple[float, float]:
    """V and dV/dt (m/s, m/s^2) of the vehicle from the wheel's, at this roll and pitch (rad).

    The rolling radius shrinks with lean: V = k V_wheel with k = 1 - ratio (1 - cos roll), ratio the
    tyre's crown radius over its rolling radius, so dV/dt = k dV_wheel/dt + V_wheel dk/dt with
    dk/dt = -ratio sin(roll) roll_rate, roll_rate = cos(pitch) wx + sin(pitch) wz (eq. 5, corrected
    first row; gyro in rad/s, bias-corrected). ``lean_rate_term=False`` leaves the dk/dt part out.
    """
    k = 1.0 - ratio * (1.0 - math.cos(roll))
    vdot = vdot_wheel * k
    if lean_rate_term and ratio:
        roll_rate = math.cos(pitch) * gyro[0] + math.sin(pitch) * gyro[2]
        vdot -= v_wheel * ratio * math.sin(roll) * roll_rate
    return v_wheel * k, vdot


DVDT_SLIP = 0.1  # relative uncertainty of dV/dt from the wheels (tyre slip)
DVDT_CLIP_MPS2 = 14.9  # the wheel-speed derivative is clipped at 15 m/s^2 (above): at the clip it is unknown
DVDT_AT_CLIP_STD = 10.0  # m/s^2


def accel_long_variance(vdot: float, vdot_wheel: float) -> float:
    """Variance ((m/s^2)^2) of the dV/dt the filters are given (vdot, m/s^2) from the wheel's (vdot_wheel).

    As good as the tyre's slip allows (DVDT_SLIP of it), and unknown (DVDT_AT_CLIP_STD) at the clip
    of the wheel-speed derivative (a locked or spinning wheel, a coarse speed signal).
    """
    d = DVDT_SLIP * vdot  # squared by multiplying: x ** 2 is C's pow() in Python but x * x compiled (1 ulp apart)
    return d * d + (DVDT_AT_CLIP_STD * DVDT_AT_CLIP_STD if abs(vdot_wheel) >= DVDT_CLIP_MPS2 else 0.0)
