"""The correction monitor (estimation/correction_monitor.py): leaky sums, settle time, hold."""

from __future__ import annotations

import math

import pytest

from motoekf.estimation.correction_monitor import CorrectionMonitor, CorrectionParams


def _feed(mon, rate_roll, rate_pitch, t0, t1, start=0.0, dt=0.01):
    t = t0
    while t < t1:
        mon.update(t, rate_roll * dt, rate_pitch * dt, t - start)
        t += dt
    return t


def test_a_sustained_correction_rate_reads_rate_times_tau():
    mon = CorrectionMonitor(CorrectionParams(limits=(math.inf, math.inf)))
    _feed(mon, 0.01, -0.02, 0.0, 30.0)
    assert mon.sums[0] == pytest.approx(0.01 * 2.0, rel=0.01)
    assert mon.sums[1] == pytest.approx(-0.02 * 2.0, rel=0.01)
    assert not mon.degraded(30.0)


def test_beyond_the_limit_degraded_for_the_hold_then_not():
    mon = CorrectionMonitor()
    rate = 1.5 * mon.params.limits[0] / mon.params.tau_s  # settles at 1.5 x the limit
    t = _feed(mon, rate, 0.0, 0.0, 20.0, start=-10.0)
    assert mon.degraded(t) and mon.alarms == 1
    t = _feed(mon, 0.0, 0.0, t, t + 5.0, start=-10.0)  # the sum decays under the limit at once, the hold stays
    assert mon.degraded(t)
    assert not mon.degraded(t + mon.params.hold_s)
    assert mon.alarms == 1


def test_pitch_alone_degrades_too_and_noise_does_not():
    mon = CorrectionMonitor()
    t = _feed(mon, 0.0, -1.5 * mon.params.limits[1] / mon.params.tau_s, 0.0, 20.0, start=-10.0)
    assert mon.degraded(t)
    quiet = CorrectionMonitor()
    t, sign = 0.0, 1.0
    while t < 60.0:  # corrections that alternate (the filter's ordinary work) sum to nothing
        quiet.update(t, sign * 0.002, -sign * 0.002, 100.0)
        sign, t = -sign, t + 0.01
    assert quiet.alarms == 0


def test_convergence_after_an_initialisation_is_no_alarm():
    mon = CorrectionMonitor()
    rate = 3.0 * mon.params.limits[0] / mon.params.tau_s
    _feed(mon, rate, 0.0, 0.0, mon.params.settle_s - 0.1, start=0.0)
    assert mon.alarms == 0
    mon.reset()
    assert mon.sums == [0.0, 0.0] and not mon.degraded(0.0)


def test_quiet_once_the_sums_are_back_within_a_fraction_of_the_limits():
    mon = CorrectionMonitor()
    limit, tau = mon.params.limits[0], mon.params.tau_s
    t = _feed(mon, 0.8 * limit / tau, 0.0, 0.0, 10.0, start=0.0)  # 80 % of the limit: no alarm, not quiet
    assert not mon.quiet and mon.alarms == 0
    _feed(mon, 0.0, 0.0, t, t + 3.0 * tau, start=0.0)
    assert mon.quiet
