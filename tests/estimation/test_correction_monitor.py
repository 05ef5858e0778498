"""The correction monitor (estimation/correction_monitor.py): leaky sums in units of the filter's sigma."""

from __future__ import annotations

import math

import pytest

from motoekf.estimation.correction_monitor import CorrectionMonitor, CorrectionParams

VAR = math.radians(1.5) ** 2  # a reported roll/pitch variance whose 3 sigma is above the 3 deg floor, rad^2
LIMIT = CorrectionParams().sigmas * math.sqrt(VAR)  # the default limit with no process noise


def _feed(mon, rate_roll, rate_pitch, t0, t1, start=0.0, dt=0.01, var=VAR, q=0.0):
    t = t0
    while t < t1:
        mon.update(t, rate_roll * dt, rate_pitch * dt, t - start, var, var, q * dt, q * dt)
        t += dt
    return t


def test_a_sustained_correction_rate_reads_rate_times_tau():
    mon = CorrectionMonitor(CorrectionParams(sigmas=100.0))
    _feed(mon, 0.01, -0.02, 0.0, 30.0)
    assert mon.sums[0] == pytest.approx(0.01 * 2.0, rel=0.01)
    assert mon.sums[1] == pytest.approx(-0.02 * 2.0, rel=0.01)
    assert not mon.degraded(30.0)


def test_beyond_the_limit_degraded_for_the_hold_then_not():
    mon = CorrectionMonitor()
    rate = 1.5 * LIMIT / mon.params.tau_s  # settles at 1.5 x the limit
    t = _feed(mon, rate, 0.0, 0.0, 20.0, start=-10.0)
    assert mon.degraded(t) and mon.alarms == 1
    t = _feed(mon, 0.0, 0.0, t, t + 5.0, start=-10.0)  # the sum decays under the limit at once, the hold stays
    assert mon.degraded(t)
    assert not mon.degraded(t + mon.params.hold_s)
    assert mon.alarms == 1


def test_the_limit_grows_with_the_filter_s_own_uncertainty():
    """The same corrections: an alarm for a filter that claims 0.75 deg, none for one whose prediction added
    the noise those corrections undo (rate-proportional gyro noise in a corner), nor for a larger variance."""
    rate = 1.5 * LIMIT / 2.0
    sure = CorrectionMonitor()
    _feed(sure, rate, 0.0, 0.0, 20.0, start=-10.0)
    assert sure.alarms == 1
    noisy = CorrectionMonitor()  # q tau = (1.5 LIMIT)^2: the limit sigmas sqrt(VAR + q tau) is above the sum
    _feed(noisy, rate, 0.0, 0.0, 20.0, start=-10.0, q=(1.5 * LIMIT) ** 2 / 2.0)
    assert noisy.alarms == 0
    unsure = CorrectionMonitor()
    _feed(unsure, rate, 0.0, 0.0, 20.0, start=-10.0, var=4.0 * VAR)
    assert unsure.alarms == 0


def test_the_limit_is_never_below_its_floor():
    sure = CorrectionMonitor()  # 0.3 deg of sigma: 3 sigma is 0.9 deg, the floor 3 deg holds
    _feed(sure, 0.8 * sure.params.floor / 2.0, 0.0, 0.0, 20.0, start=-10.0, var=math.radians(0.3) ** 2)
    assert sure.alarms == 0
    _feed(sure, 1.5 * sure.params.floor / 2.0, 0.0, 20.0, 40.0, start=-10.0, var=math.radians(0.3) ** 2)
    assert sure.alarms == 1


def test_pitch_alone_degrades_too_and_noise_does_not():
    mon = CorrectionMonitor()
    t = _feed(mon, 0.0, -1.5 * LIMIT / mon.params.tau_s, 0.0, 20.0, start=-10.0)
    assert mon.degraded(t)
    quiet = CorrectionMonitor()
    t, sign = 0.0, 1.0
    while t < 60.0:  # corrections that alternate (the filter's ordinary work) sum to nothing
        quiet.update(t, sign * 0.002, -sign * 0.002, 100.0, VAR, VAR)
        sign, t = -sign, t + 0.01
    assert quiet.alarms == 0


def test_convergence_after_an_initialisation_is_no_alarm():
    mon = CorrectionMonitor()
    rate = 3.0 * LIMIT / mon.params.tau_s
    _feed(mon, rate, 0.0, 0.0, mon.params.settle_s - 0.1, start=0.0)
    assert mon.alarms == 0
    mon.reset()
    assert mon.sums == [0.0, 0.0] and not mon.degraded(0.0)


def test_quiet_once_the_sums_are_back_within_a_fraction_of_the_limits():
    mon = CorrectionMonitor()
    tau = mon.params.tau_s
    t = _feed(mon, 0.8 * LIMIT / tau, 0.0, 0.0, 10.0, start=0.0)  # 80 % of the limit: no alarm, not quiet
    assert not mon.quiet and mon.alarms == 0
    _feed(mon, 0.0, 0.0, t, t + 3.0 * tau, start=0.0)
    assert mon.quiet


def test_the_limit_keeps_the_window_s_larger_variance():
    """A filter unsure on the straight (4 VAR, 2 x LIMIT) that becomes sure at lean (VAR) and then undoes the
    error it had (1.4 x LIMIT within 0.3 s): the sums undo the error of the window's start, no alarm. A filter
    sure for 10 s (five windows) before the same corrections: an alarm."""
    def ride(mon, t_sure):
        t = 0.0
        while t < 20.0:
            var = 4.0 * VAR if t < t_sure else VAR
            d = 1.4 * LIMIT / 30.0 if 14.0 <= t < 14.3 else 0.0
            mon.update(t, d, 0.0, t + 10.0, var, var)
            t += 0.01
        return mon.alarms

    assert ride(CorrectionMonitor(), 14.0) == 0
    assert ride(CorrectionMonitor(), 4.0) == 1
