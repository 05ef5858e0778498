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
``EncoderWheel.resets`` is incremented. Non-finite or non-integer input frames
are ignored.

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
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

__all__ = ["SpeedEstimate", "EncoderWheel", "SpeedSignalWheel", "VehicleSpeed"]

_COUNT_MASK = 0xFFFF
_COUNT_HALF = 1 << 15
_TIME_MASK = 0xFFFFFFFF
_TIME_HALF = 1 << 31
_NAN = math.nan
_ZETA = math.sqrt(0.5)  # Butterworth damping of the dV/dt filter
# below this a repeated V usually means "no tooth this frame", not a lost frame: no extrapolation
_EXTRAPOLATE_MIN_MPS = 3.0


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


class ToothEdgeTiming:
    """Edge-timed speed of one wheel from its unwrapped (tooth count, edge time) points.

    pitch_m: arc length per tooth (m). The speed is the mean over the newest window
    of at least window_s (s) and min_teeth teeth, referred to the newest edge with a
    rough acceleration. Points older than span_s (s) are dropped; at most
    ``history`` points are kept.
    """

    __slots__ = ("pitch_m", "min_teeth", "_win_us", "_span_us", "_hc", "_he", "_v_win", "_c_win", "_a_hat")

    def __init__(self, pitch_m: float, window_s: float, min_teeth: int, span_s: float, history: int) -> None:
        self.pitch_m = pitch_m
        self.min_teeth = min_teeth
        self._win_us = window_s * 1e6
        self._span_us = span_s * 1e6
        self._hc: deque[int] = deque(maxlen=history)
        self._he: deque[int] = deque(maxlen=history)
        self.reset()

    def reset(self) -> None:
        """Forget all points."""
        self._hc.clear()
        self._he.clear()
        self._v_win = _NAN  # mean speed over the newest window, m/s
        self._c_win = 0.0  # centre time of that window, us (encoder clock, unwrapped)
        self._a_hat = 0.0  # rough acceleration for the window-centre correction, m/s^2

    def restart(self, count: int, edge_us: int) -> None:
        """Start afresh from this one point (tooth count, edge time in us); no speed yet."""
        self._hc.clear()
        self._he.clear()
        self._hc.append(count)
        self._he.append(edge_us)
        self._v_win = _NAN
        self._a_hat = 0.0

    def add_edge(self, c_n: int, e_n: int) -> float:
        """Add a newer point (unwrapped tooth count, edge time in us); the speed at that edge (m/s, >= 0)."""
        hc = self._hc
        he = self._he
        hc.append(c_n)
        he.append(e_n)
        span = self._span_us
        while len(he) > 2 and e_n - he[0] > span:
            he.popleft()
            hc.popleft()
        # newest older point at least window_s and min_teeth back (else the oldest kept)
        win = self._win_us
        mt = self.min_teeth
        j = len(he) - 2
        while j > 0 and (e_n - he[j] < win or c_n - hc[j] < mt):
            j -= 1
        span = e_n - he[j]
        v_win = (c_n - hc[j]) * self.pitch_m * 1e6 / span
        centre = e_n - 0.5 * span
        # The window mean is the speed at the window centre, whose age varies from frame to frame;
        # refer it to the newest edge with a rough acceleration (EMA over ~30 ms of window-to-window
        # slopes, clamped to +-15 m/s^2), which removes that jitter and most of the window delay.
        v_prev = self._v_win
        a_hat = self._a_hat
        if span > 100_000:  # > 0.1 s: low speed / restart, no correction
            a_hat = 0.0
            self._a_hat = 0.0
        elif v_prev == v_prev:
            dc_us = centre - self._c_win
            if dc_us > 0.0:
                a_raw = (v_win - v_prev) * 1e6 / dc_us
                a_hat += (a_raw - a_hat) * (1.0 - math.exp(-dc_us * (1e-6 / 0.03)))
                a_hat = 15.0 if a_hat > 15.0 else (-15.0 if a_hat < -15.0 else a_hat)
                self._a_hat = a_hat
        self._v_win = v_win
        self._c_win = centre
        v = v_win + a_hat * 0.5 * span * 1e-6
        return v if v > 0.0 else 0.0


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
    """

    __slots__ = (
        "teeth",
        "radius_m",
        "pitch_m",
        "window_s",
        "min_teeth",
        "standstill_s",
        "stale_s",
        "jitter_s",
        "max_speed_mps",
        "resets",
        "_vmax_tooth_us",
        "_raw_count",
        "_raw_edge",
        "_count",
        "_edge_us",
        "_timing",
        "_edge_host",
        "_last_rx",
        "_v_edge",
    )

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
        if teeth < 1 or not radius_m > 0 or not window_s >= 0 or not standstill_s > 0:
            raise ValueError("teeth >= 1, radius_m > 0, window_s >= 0 and standstill_s > 0 required")
        if min_teeth < 1 or not stale_s > 0 or not jitter_s >= 0 or not max_speed_mps > 0 or history < 2:
            raise ValueError("min_teeth >= 1, stale_s > 0, jitter_s >= 0, max_speed_mps > 0, history >= 2")
        self.teeth = int(teeth)
        self.radius_m = float(radius_m)
        self.pitch_m = 2.0 * math.pi * self.radius_m / self.teeth
        self.window_s = float(window_s)
        self.min_teeth = int(min_teeth)
        self.standstill_s = float(standstill_s)
        self.stale_s = float(stale_s)
        self.jitter_s = float(jitter_s)
        self.max_speed_mps = float(max_speed_mps)
        # minimum plausible edge-time difference per tooth, in us
        self._vmax_tooth_us = self.pitch_m / self.max_speed_mps * 1e6
        self._timing = ToothEdgeTiming(self.pitch_m, self.window_s, self.min_teeth,
                                       max(self.window_s, self.standstill_s), int(history))
        self.resets = 0
        self.reset()

    def reset(self) -> None:
        """Forget all frames (the ``resets`` diagnostic counter is kept)."""
        self._raw_count: int | None = None
        self._raw_edge = 0
        self._count = 0  # unwrapped tooth count
        self._edge_us = 0  # unwrapped edge time, us
        self._timing.reset()
        self._edge_host = _NAN  # host receive time of the first frame showing the newest edge, s
        self._last_rx = _NAN  # host receive time of the newest accepted frame, s
        self._v_edge = _NAN  # edge-timed speed, referred to the newest edge, m/s

    def _restart(self, t_rx: float, count: int, edge: int) -> None:
        self._raw_count = count
        self._raw_edge = edge
        self._count = count
        self._edge_us = edge
        self._timing.restart(count, edge)
        self._edge_host = t_rx
        self._last_rx = t_rx
        self._v_edge = _NAN

    def add_frame(self, t_rx: float, tooth_count: int, edge_time_us: int) -> None:
        """Add a frame: host receive time t_rx (s), tooth count (mod 2^16), edge time (us, mod 2^32)."""
        try:
            count = int(tooth_count) & _COUNT_MASK
            edge = int(edge_time_us) & _TIME_MASK
            t_rx = float(t_rx)
        except (TypeError, ValueError, OverflowError):
            return
        if not math.isfinite(t_rx):
            return
        last_rx = self._last_rx
        if self._raw_count is None:
            self._restart(t_rx, count, edge)
            return
        if t_rx < last_rx:  # out of order: ignore
            return
        self._last_rx = t_rx
        dc = (count - self._raw_count) & _COUNT_MASK
        de = (edge - self._raw_edge) & _TIME_MASK
        if dc == 0:
            if de == 0:
                return  # no new edge
            self.resets += 1  # edge time changed without a tooth
            self._restart(t_rx, count, edge)
            return
        if t_rx - self._edge_host > _TIME_HALF * 0.9e-6:
            # the previous edge is so long ago (~32 min) that the 32-bit edge time may have wrapped
            # more than once: start afresh from this edge (not a sensor fault)
            self._restart(t_rx, count, edge)
            return
        if dc >= _COUNT_HALF or de == 0 or de >= _TIME_HALF or de < dc * self._vmax_tooth_us:
            self.resets += 1  # backwards count / time, or implausibly fast
            self._restart(t_rx, count, edge)
            return
        self._raw_count = count
        self._raw_edge = edge
        c_n = self._count + dc
        e_n = self._edge_us + de
        self._count = c_n
        self._edge_us = e_n
        self._edge_host = t_rx
        self._v_edge = self._timing.add_edge(c_n, e_n)

    def speed(self, t: float) -> float:
        """Wheel speed (m/s) at host time t (s); nan if never seen, stale, or not enough edges yet."""
        last_rx = self._last_rx
        if not t - last_rx <= self.stale_s:  # also catches nan (never seen)
            return _NAN
        elapsed = last_rx - self._edge_host
        if elapsed >= self.standstill_s:
            return 0.0
        v = self._v_edge
        e = elapsed - self.jitter_s
        if e > 0.0:
            bound = self.pitch_m / e
            if bound < v:
                return bound
        return v


class SpeedSignalWheel:
    """A ready speed signal (m/s) as ABS units broadcast, instead of ticks.

    Sample-and-hold of the latest accepted value; values < 0 or non-finite are
    ignored (they neither change the value nor refresh it). Values below
    ``standstill_mps`` (m/s) are reported as exactly 0 (standstill). After
    ``stale_s`` (s) without an accepted value the wheel is unavailable (nan).
    """

    __slots__ = ("standstill_mps", "stale_s", "_v", "_t")

    def __init__(self, standstill_mps: float = 0.3, *, stale_s: float = 0.5) -> None:
        if not standstill_mps >= 0 or not stale_s > 0:
            raise ValueError("standstill_mps >= 0 and stale_s > 0 required")
        self.standstill_mps = float(standstill_mps)
        self.stale_s = float(stale_s)
        self.reset()

    def reset(self) -> None:
        """Forget the held value."""
        self._v = _NAN
        self._t = _NAN

    def add_speed(self, t_rx: float, speed_mps: float) -> None:
        """Add a speed value (m/s) received at host time t_rx (s)."""
        try:
            v = float(speed_mps)
            t_rx = float(t_rx)
        except (TypeError, ValueError, OverflowError):
            return
        if not (v >= 0.0 and math.isfinite(v) and math.isfinite(t_rx)):
            return
        self._v = 0.0 if v < self.standstill_mps else v
        self._t = t_rx

    def speed(self, t: float) -> float:
        """Latest speed (m/s) at host time t (s); nan before the first value or when stale."""
        if not t - self._t <= self.stale_s:
            return _NAN
        return self._v


_SLOPE_TAU_S = 0.05  # smoothing of each wheel's own slope for the braking test, s
_LOCK_MARGIN = 0.02  # under braking, the other wheel drives V when it reads this much faster
_LOCK_MARGIN_MPS = 0.3  # ... and by this much more (tooth quantisation at low speed)


class FrontRearSelection:
    """Which wheel drives V at each update, and its speed (m/s).

    source ("front" or "rear") is preferred while it is available, the other is
    the fallback. While both wheels decelerate harder than braking_mps2 (each
    wheel's own smoothed slope, m/s^2) and the other wheel reads clearly faster,
    the preferred one is locking: the other drives V (the lock hand-over) until
    the two agree again.
    """

    __slots__ = ("source", "braking_mps2", "_slopes", "_lock")

    def __init__(self, source: str, braking_mps2: float) -> None:
        self.source = source
        self.braking_mps2 = braking_mps2
        self.reset()

    def reset(self) -> None:
        """Forget the slopes and any lock hand-over."""
        self._slopes = [_NAN, _NAN, _NAN, 0.0, 0.0]  # t, vf, vr of the last update; smoothed slopes (m/s^2)
        self._lock = "none"  # the wheel that drives V while the preferred one locks under braking

    def select(self, t: float, vf: float, vr: float, f_ok: bool, r_ok: bool) -> tuple[str, float]:
        """(source, V) at host time t (s) from the wheel speeds vf, vr (m/s; f_ok/r_ok: not nan)."""
        if self.source == "front":
            src, v = ("front", vf) if f_ok else (("rear", vr) if r_ok else ("none", _NAN))
        else:
            src, v = ("rear", vr) if r_ok else (("front", vf) if f_ok else ("none", _NAN))
        if f_ok and r_ok:
            sl = self._slopes
            dt = t - sl[0]
            if 0.0 < dt < 0.2 and sl[1] == sl[1] and sl[2] == sl[2]:
                a = dt / (dt + _SLOPE_TAU_S)
                sl[3] += a * ((vf - sl[1]) / dt - sl[3])
                sl[4] += a * ((vr - sl[2]) / dt - sl[4])
            else:
                sl[3] = sl[4] = 0.0
            sl[0], sl[1], sl[2] = t, vf, vr
            if self._lock == "none":
                # both wheels slowing down and the other one clearly faster: the preferred one locks
                other, vo = ("rear", vr) if src == "front" else ("front", vf)
                if sl[3] < -self.braking_mps2 and sl[4] < -self.braking_mps2 \
                        and vo > v * (1.0 + _LOCK_MARGIN) + _LOCK_MARGIN_MPS:
                    self._lock = other
            else:  # stay on the faster wheel until the two agree again (also while the other spins up)
                vl, vn = (vf, vr) if self._lock == "front" else (vr, vf)
                if vl <= vn * (1.0 + 0.5 * _LOCK_MARGIN) + 0.5 * _LOCK_MARGIN_MPS:
                    self._lock = "none"
            if self._lock != "none":
                src, v = (self._lock, vf if self._lock == "front" else vr)
        else:
            self._slopes[0] = _NAN
            self._lock = "none"
        return src, v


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
    """

    __slots__ = (
        "front",
        "rear",
        "source",
        "disagree_rel",
        "disagree_abs_mps",
        "disagree_hold_s",
        "accel_cutoff_hz",
        "_wn",
        "_sig",
        "_wd",
        "_dt_c",
        "_p",
        "_t",
        "_x1",
        "_x2",
        "_u",
        "_src",
        "_dis_since",
        "max_extrapolate_s",
        "_v_raw",
        "_t_new",
        "braking_mps2",
        "_selection",
        "max_accel_mps2",
    )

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
        if not accel_cutoff_hz > 0 or not disagree_rel >= 0 or not disagree_abs_mps >= 0:
            raise ValueError("accel_cutoff_hz > 0, disagree_rel >= 0 and disagree_abs_mps >= 0 required")
        if not disagree_hold_s >= 0:
            raise ValueError("disagree_hold_s >= 0 required")
        self.front = front
        self.rear = rear
        self.source = source
        self.disagree_rel = float(disagree_rel)
        self.disagree_abs_mps = float(disagree_abs_mps)
        self.disagree_hold_s = float(disagree_hold_s)
        self.accel_cutoff_hz = float(accel_cutoff_hz)
        self.max_extrapolate_s = float(max_extrapolate_s)
        self.braking_mps2 = float(braking_mps2)
        self.max_accel_mps2 = float(max_accel_mps2)
        self._wn = 2.0 * math.pi * self.accel_cutoff_hz
        self._sig = _ZETA * self._wn  # decay rate and damped frequency of the low-pass (rad/s), for _phi
        self._wd = self._wn * math.sqrt(1.0 - _ZETA * _ZETA)
        self._dt_c = _NAN
        self._p = (1.0, 0.0, 0.0, 1.0)
        self._selection = FrontRearSelection(self.source, self.braking_mps2)
        self.reset()

    def reset(self) -> None:
        """Restart the dV/dt filter and the disagreement timer (the wheels are not reset)."""
        self._t = _NAN  # time of the previous filter update, s
        self._x1 = _NAN  # low-passed V, m/s
        self._x2 = 0.0  # its derivative, m/s^2
        self._u = _NAN  # previous filter input, m/s
        self._src = "none"
        self._dis_since = _NAN
        self._v_raw = _NAN  # last raw V of the selected wheel, m/s
        self._t_new = _NAN  # time it last changed, s
        self._selection.reset()

    def _phi(self, dt: float) -> tuple[float, float, float, float]:
        """State transition of the 2nd-order low-pass over dt (s), exact, cached for repeated dt."""
        if dt == self._dt_c:
            return self._p
        w = self._wn
        sig = self._sig
        wd = self._wd
        ex = math.exp(-sig * dt)
        c = math.cos(wd * dt)
        s = math.sin(wd * dt) / wd
        p = (ex * (c + sig * s), ex * s, -ex * w * w * s, ex * (c - sig * s))
        self._dt_c = dt
        self._p = p
        return p

    def update(self, t: float) -> SpeedEstimate:
        """Estimate at host time t (s); call once per estimator sample, t monotonic."""
        f = self.front
        r = self.rear
        vf = f.speed(t) if f is not None else _NAN
        vr = r.speed(t) if r is not None else _NAN
        f_ok = vf == vf
        r_ok = vr == vr
        src, v = self._selection.select(t, vf, vr, f_ok, r_ok)

        # front/rear disagreement, held for disagree_hold_s
        disagree = False
        if f_ok and r_ok:
            hi = vf if vf > vr else vr
            thr = self.disagree_rel * hi
            if thr < self.disagree_abs_mps:
                thr = self.disagree_abs_mps
            if abs(vf - vr) > thr:
                if self._dis_since != self._dis_since:
                    self._dis_since = t
                disagree = t - self._dis_since >= self.disagree_hold_s
            else:
                self._dis_since = _NAN
        else:
            self._dis_since = _NAN

        if src == "none":
            self._t = _NAN
            self._x1 = _NAN
            self._x2 = 0.0
            self._u = _NAN
            self._src = "none"
            self._v_raw = _NAN
            return SpeedEstimate(_NAN, _NAN, vf, vr, "none", disagree, False)

        standstill = (not f_ok or vf == 0.0) and (not r_ok or vr == 0.0)
        x1 = self._x1
        if x1 != x1:  # (re)initialise at rest on the first valid V
            self._x1 = v
            self._x2 = 0.0
            self._u = v
            self._t = t
            self._src = src
            self._v_raw = v
            self._t_new = t
            return SpeedEstimate(v, 0.0, vf, vr, src, disagree, standstill)
        if src != self._src:  # shift the filter so a source switch is not seen as acceleration
            x1 += v - self._u
            self._u = v
            self._src = src
            self._v_raw = v
            self._t_new = t
        elif v != self._v_raw or v < _EXTRAPOLATE_MIN_MPS:
            self._v_raw = v
            self._t_new = t
        else:  # same value again: no new information, extrapolate with the smoothed dV/dt
            age = t - self._t_new
            if 0.0 < age <= self.max_extrapolate_s:
                v += self._x2 * age
                if v < 0.0:
                    v = 0.0
        dt = t - self._t
        if dt > 0.0:
            p11, p12, p21, p22 = self._phi(dt)
            u = 0.5 * (self._u + v)  # input averaged over the interval (first-order hold)
            d1 = x1 - u
            x2 = self._x2
            self._x1 = u + p11 * d1 + p12 * x2
            self._x2 = p21 * d1 + p22 * x2
            self._t = t
            self._u = v
        else:
            self._x1 = x1
        # no motorcycle changes speed faster than max_accel_mps2: a wheel that locks or spins up
        # faster than that is not the vehicle, so dV/dt is clipped to the physical range
        a, amax = self._x2, self.max_accel_mps2
        a = -amax if a < -amax else (amax if a > amax else a)
        return SpeedEstimate(v, a, vf, vr, src, disagree, standstill)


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
    return (DVDT_SLIP * vdot) ** 2 + (DVDT_AT_CLIP_STD**2 if abs(vdot_wheel) >= DVDT_CLIP_MPS2 else 0.0)
