"""The default filter's plain-float step against its numpy reference, and the step's own pieces.

``attitude_bias_ekf_step`` is the one definition the live filter runs as Python and the offline
kernels compile; ``bias_ekf_reference.py`` is the same filter written with numpy 5x5 matrices
(how it was before). Whole rides with every fault go through the pipeline with either.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bias_ekf_reference import ReferenceBiasEKF
from bias_ekf_reference import measurement_model as reference_measurement
from motoekf.attitude_pipeline import AttitudePipeline
from motoekf.bus.can_log import read_log
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.estimation import attitude_bias_ekf_step as step
from motoekf.estimation.attitude_bias_ekf import AttitudeBiasEKF, BiasEkfParams, measurement_model, parameter_vector
from motoekf.estimation.wheel_speed import accel_long_variance, speed_at_lean
from motoekf.sim.ride_simulator import simulate, write_candump


def _frames(tmp_path, scenario, duration, seed):
    log = tmp_path / f"{scenario}.log"
    config = load_config(DEFAULT_CONFIG)
    write_candump(simulate(scenario, duration_s=duration, seed=seed), log, config.dbc_path)
    return config, list(read_log(log))


@pytest.mark.parametrize(("scenario", "duration", "seed"), [("faults", 150.0, 11), ("mountain", 90.0, 4),
                                                            ("slalom", 40.0, 2)])
def test_plain_step_follows_the_numpy_reference(tmp_path, scenario, duration, seed):
    """Whole rides through the pipeline; beside it the numpy reference gets what the default filter got
    (the pipeline's bias_ekf_inputs hook: inputs, anchors, the monitor's bias windows, restarts)."""
    config, frames = _frames(tmp_path, scenario, duration, seed)
    pipe = AttitudePipeline(config)
    ref = ReferenceBiasEKF(config.bias_ekf, gravity=config.gravity)
    e = pipe.bias_ekf
    before = {"open": (-math.inf, -math.inf), "clock_steps": 0}  # the pipeline's bias windows before this step
    n = worst = 0

    def follow(t, raw, accel, v_wheel, vdot_wheel, ratio, measure, anchor):
        nonlocal n, worst
        if pipe.stats.clock_steps != before["clock_steps"]:  # the pipeline restarted its filters
            ref.reinitialise()
            before["clock_steps"], before["open"] = pipe.stats.clock_steps, (-math.inf, -math.inf)
        if anchor is not None:
            ref.anchor_bias(anchor)
        ref._open_roll_until, ref._open_pitch_until = before["open"]
        x = ref.s
        v, vdot = speed_at_lean(x[0], x[1], (raw[0] - x[2], raw[1] - x[3], raw[2] - x[4]), v_wheel, vdot_wheel,
                                ratio, config.lean_rate_term)
        ref.step(t, raw, accel, v, vdot, measure, accel_long_variance(vdot, vdot_wheel))
        before["open"] = (e.aux[step.A_OPEN_ROLL], e.aux[step.A_OPEN_PITCH])
        n += 1
        assert e.gated_now == ref.gated_now, f"t={t}"
        got = (e.roll, e.pitch, e.roll_std, e.pitch_std, *e.bias, *e.innovation, e.nis)
        want = (ref.roll, ref.pitch, ref.roll_std, ref.pitch_std, *ref.bias, *ref.innovation, ref.nis)
        worst = max(worst, max(abs(a - b) / (1.0 + abs(b)) for a, b in zip(got, want, strict=True)))

    pipe.bias_ekf_inputs = follow
    for f in frames:
        pipe.process(*f)
    assert n > 3000
    print(scenario, "worst relative difference", worst)
    assert worst < 1e-11, worst
    assert (e.resets, e.rejected, e.gated) == (ref.resets, ref.rejected, ref.gated)
    assert sum(e.gated) > 0 or scenario != "faults"  # the kerb strikes were gated
    assert e.resets > 0 or scenario != "faults"  # and the IMU gaps re-initialised it
    np.testing.assert_allclose(e.P, ref.P, rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(e.x, ref.x, rtol=1e-9, atol=1e-12)


def test_sequential_axes_equal_the_joint_update():
    """The three axes one after the other (each innovation less what the others moved) = K = P H^T S^-1."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        a = rng.normal(size=(5, 5))
        p = a @ a.T * 1e-3 + np.eye(5) * 1e-4
        h = rng.normal(size=(3, 5))
        h[:, 3] = 0.0
        r = rng.uniform(0.5, 4.0, 3)
        e = rng.normal(size=3)
        s = list(rng.normal(size=5)) + list(p[np.triu_indices(5)])
        x0 = np.array(s[:5])
        for i in range(3):
            d = e[i] - h[i] @ (np.array(s[:5]) - x0)
            step.scalar_update(s, *h[i], d, r[i])
        k = p @ h.T @ np.linalg.inv(h @ p @ h.T + np.diag(r))
        np.testing.assert_allclose(s[:5], x0 + k @ e, rtol=1e-10, atol=1e-13)
        want = p - k @ h @ p
        np.testing.assert_allclose(s[5:], want[np.triu_indices(5)], rtol=1e-9, atol=1e-14)


def test_block_prediction_equals_f_p_ft():
    rng = np.random.default_rng(6)
    for _ in range(50):
        a = rng.normal(size=(5, 5))
        p = a @ a.T * 1e-3
        x = [rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), *rng.normal(scale=0.01, size=3)]
        w, ts = rng.normal(size=3), 0.01
        q = BiasEkfParams(gyro_scale_error=0.02, gyro_cross_axis=0.01, rate_error_time_s=0.7,
                          yaw_bias_walk=math.radians(0.05))
        ekf = ReferenceBiasEKF(q)
        ekf.x, ekf.P = np.array(x, float), p.copy()
        ekf.predict(w, w, ts, 0.0)
        s = x + list(p[np.triu_indices(5)])
        prm = parameter_vector(q)
        v_roll, v_pitch = step.rate_error_variance(x[0], x[1], *(w - np.array(x[2:])), prm[step.K_GYRO_SCALE2],
                                                   prm[step.K_GYRO_CROSS2])
        q_roll = (prm[step.K_Q_ANG] + prm[step.K_RATE_ERROR_TIME] * v_roll) * ts
        q_pitch = (prm[step.K_Q_ANG] + prm[step.K_RATE_ERROR_TIME] * v_pitch) * ts
        step.predict_step(s, *w, ts, q_roll, q_pitch, q.roll_bias_walk**2 * ts, q.bias_walk**2 * ts,
                          q.yaw_bias_walk**2 * ts, q.max_abs_roll, q.max_abs_pitch)
        np.testing.assert_allclose(s[:5], ekf.x, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(s[5:], ekf.P[np.triu_indices(5)], rtol=1e-11, atol=1e-16)


def test_measurement_jacobian_matches_finite_differences():
    rng = np.random.default_rng(7)
    for _ in range(30):
        phi, theta = rng.uniform(-1.2, 1.2), rng.uniform(-0.6, 0.6)
        wm, b = rng.normal(size=3), rng.normal(scale=0.05, size=3)
        v, vdot, g = rng.uniform(0, 60), rng.normal(scale=4), 9.81

        def y(x, wm=wm, v=v, vdot=vdot, g=g):
            return np.array(measurement_model(x[0], x[1], wm - x[2:], v, vdot, g)[0])

        x = np.array([phi, theta, *b])
        _, h = measurement_model(phi, theta, wm - b, v, vdot, g)
        num = np.column_stack([(y(x + d) - y(x - d)) / 2e-6 for d in np.eye(5) * 1e-6])
        np.testing.assert_allclose(h, num, rtol=1e-5, atol=1e-6)
        y_ref, h_ref = reference_measurement(phi, theta, wm - b, v, vdot, g)
        np.testing.assert_allclose(h, h_ref, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(y(x), y_ref, rtol=1e-14, atol=1e-14)


def test_x_and_p_are_copies_of_the_flat_state():
    ekf = AttitudeBiasEKF()
    assert ekf.P.shape == (5, 5) and np.allclose(ekf.P, ekf.P.T)
    assert math.isclose(ekf.P[0, 0], ekf.s[step.P00]) and math.isclose(ekf.P[4, 4], ekf.s[step.P44])
    ekf.x[0] = 1.0  # a copy: the filter is untouched
    assert ekf.s[0] == 0.0


def _bias_step_functions():
    from motoekf.estimation.attitude_bias_ekf_step import KERNEL_FUNCTIONS

    return KERNEL_FUNCTIONS


@pytest.mark.numba
def test_numba_compiles_the_same_step(tmp_path):
    """filter_step compiled by numba (the offline kernels) = the Python the live filter runs, to 1e-12."""
    from motoekf.offline.jit_compiler import jit_functions, numba_missing_reason

    if numba_missing_reason():
        pytest.skip(numba_missing_reason())
    import numba

    fs = jit_functions(numba.njit, _bias_step_functions())
    config, frames = _frames(tmp_path, "faults", 60.0, 3)
    pipeline = AttitudePipeline(config)
    live = pipeline.bias_ekf
    after = []  # the filter's state after each step, with that step's inputs (the pipeline's hook)

    def record(t, raw, accel, v_wheel, vdot_wheel, ratio, measure, anchor):
        after.append((np.array(live.s), np.array(live.aux), t, raw, accel, v_wheel, vdot_wheel, ratio, measure,
                      anchor))

    pipeline.bias_ekf_inputs = record
    for f in frames:
        pipeline.process(*f)
    assert len(after) > 5000 and pipeline.stats.clock_steps == 0
    prm = np.array(live.prm)
    worst = 0.0
    for k in range(1, len(after), 7):
        s0, aux0 = after[k - 1][0].copy(), after[k - 1][1].copy()
        _, _, t, gyro, accel, v_wheel, vdot_wheel, ratio, measure, anchor = after[k]
        if anchor is not None:
            step.anchor_step(s0, *anchor, prm[step.K_ANCHOR_VAR])
        v, vdot = speed_at_lean(s0[0], s0[1], (gyro[0] - s0[2], gyro[1] - s0[3], gyro[2] - s0[4]), v_wheel,
                                vdot_wheel, ratio, config.lean_rate_term)
        vdot_var = accel_long_variance(vdot, vdot_wheel)
        s_py, aux_py = [float(x) for x in s0], [float(x) for x in aux0]
        s_nb, aux_nb = s0.copy(), aux0.copy()
        a = step.filter_step(s_py, aux_py, list(prm), t, *gyro, *accel, v, vdot, measure, vdot_var)
        b = fs["filter_step"](s_nb, aux_nb, prm, t, *gyro, *accel, v, vdot, measure, vdot_var)
        assert a == b
        np.testing.assert_array_equal(np.array(s_py), after[k][0])  # the step replayed = the pipeline's, exactly
        np.testing.assert_array_equal(np.isfinite(aux_py), np.isfinite(aux_nb))
        fin = np.isfinite(aux_nb)
        worst = max(worst, float(np.max(np.abs(np.array(s_py) - s_nb) / (1.0 + np.abs(s_nb)))),
                    float(np.max(np.abs(np.array(aux_py)[fin] - aux_nb[fin]) / (1.0 + np.abs(aux_nb[fin])))))
    assert worst < 1e-12, worst
