"""The EKF against the paper's equations, written out independently with numpy."""

import math

import numpy as np
import pytest

from motoekf.estimation.attitude_ekf import (
    PRESETS,
    AttitudeEKF,
    EkfParams,
    body_rates,
    euler_rates,
    output_jacobian,
    output_model,
    state_derivative,
    state_jacobian,
)

G = 9.80665
rng = np.random.default_rng(7)


def eq3_matrix(phi, theta):
    """Body rates = M(phi, theta) @ [phi_dot, theta_dot, psi_dot], eq. (3)."""
    sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    return np.array([[ct, 0, -st * cp], [0, 1, sp], [st, 0, cp * ct]])


def eq5_matrix(phi, theta, corrected=True):
    sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    tp = sp / cp
    first = [ct, 0, st] if corrected else [ct, 0, -st]
    return np.array([first, [tp * st, 1, -tp * ct], [-st / cp, 0, ct / cp]])


@pytest.mark.parametrize("phi,theta", [(0.6, 0.1), (-0.9, -0.2), (0.3, 0.35), (-0.05, 0.5)])
def test_eq5_composed_with_eq3_is_identity(phi, theta):
    np.testing.assert_allclose(eq5_matrix(phi, theta) @ eq3_matrix(phi, theta), np.eye(3), atol=1e-14)
    # and the implementation agrees with the matrices
    rates = rng.normal(size=3)
    w = body_rates(phi, theta, *rates)
    np.testing.assert_allclose(euler_rates(phi, theta, *w), rates, atol=1e-14)
    np.testing.assert_allclose(w, eq3_matrix(phi, theta) @ rates, atol=1e-14)


def test_printed_first_row_of_eq5_is_wrong_by_2_sin_theta_wz():
    phi, theta = 0.7, 0.08
    w = np.array([0.1, 0.05, 0.8])
    printed = eq5_matrix(phi, theta, corrected=False) @ w
    right = eq5_matrix(phi, theta) @ w
    assert printed[0] - right[0] == pytest.approx(-2 * math.sin(theta) * w[2], rel=1e-12)
    assert not np.allclose(eq5_matrix(phi, theta, corrected=False) @ eq3_matrix(phi, theta), np.eye(3))
    assert state_derivative([phi, theta], [*w, G, 0, 10])[0] == pytest.approx(right[0], rel=1e-14)


def test_output_model_is_specific_force_in_a_coordinated_frame():
    """g(x, u) equals R^T ([dV/dt, psi_dot V, 0] rotated by yaw + [0, 0, g]) for the ZXY rotation."""
    phi, theta = -0.6, 0.05
    psi_dot, v, vdot = 0.4, 20.0, -3.0
    w = body_rates(phi, theta, 0.0, 0.0, psi_dot)
    y = output_model([phi, theta], [*w, G, vdot, v])
    rx = np.array([[1, 0, 0], [0, math.cos(phi), -math.sin(phi)], [0, math.sin(phi), math.cos(phi)]])
    ry = np.array([[math.cos(theta), 0, math.sin(theta)], [0, 1, 0], [-math.sin(theta), 0, math.cos(theta)]])
    r = rx @ ry  # yaw 0: body -> inertial
    expected = r.T @ np.array([vdot, psi_dot * v, G])
    np.testing.assert_allclose(y, expected, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_jacobians_equal_finite_differences(seed):
    r = np.random.default_rng(seed)
    x = np.array([r.uniform(-1.0, 1.0), r.uniform(-0.3, 0.3)])
    u = np.array([*r.normal(scale=0.5, size=3), G, r.uniform(-8, 5), r.uniform(0, 60)])
    h = 1e-6
    for fun, jac in ((state_derivative, state_jacobian), (output_model, output_jacobian)):
        num = np.column_stack([(fun(x + h * e, u) - fun(x - h * e, u)) / (2 * h) for e in np.eye(2)])
        np.testing.assert_allclose(jac(x, u), num, rtol=1e-6, atol=1e-6)


def reference_step(x, P, u_prev, u, y, ts, params, grav=G):
    """Eq. (12)-(15) literally, gain form with Joseph update, numpy."""
    Q = params.q * np.diag([1.0, params.kq])
    R = params.r * np.diag([1.0, params.kr, 1.0])
    ac = state_jacobian(x, u_prev)
    A = np.eye(2) + ac * ts + 0.5 * (ac * ts) @ (ac * ts)
    x = x + state_derivative(x, u_prev) * ts
    P = A @ P @ A.T + Q
    C = output_jacobian(x, u)
    S = C @ P @ C.T + R
    K = P @ C.T @ np.linalg.inv(S)
    e = y - output_model(x, u)
    x = x + K @ e
    IKC = np.eye(2) - K @ C
    P = IKC @ P @ IKC.T + K @ R @ K.T
    return x, P, e, float(e @ np.linalg.solve(S, e))


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_step_matches_the_printed_equations(preset):
    params = EkfParams.preset(preset, kq=2.0, kr=3.0)
    ekf = AttitudeEKF(params)
    x = np.array([0.3, -0.05])
    P = np.array([[0.02, 0.003], [0.003, 0.01]])
    ekf.set_state(x, P)
    u_prev = np.array([0.2, -0.1, 0.5, G, 2.0, 25.0])
    u = np.array([0.25, -0.05, 0.45, G, 2.5, 25.1])
    y = np.array([1.0, 2.0, 9.0])
    ts = 0.0103
    ekf.predict(*u_prev[:3], ts)
    ekf.update(*y, u[0], u[2], u[4], u[5])
    x_ref, P_ref, e_ref, nis_ref = reference_step(x, P, u_prev, u, y, ts, params)
    np.testing.assert_allclose(ekf.x, x_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(ekf.P, P_ref, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(ekf.y, e_ref, rtol=1e-12)
    assert ekf.nis == pytest.approx(nis_ref, rel=1e-9)


def test_covariance_stays_symmetric_positive_definite_for_an_hour():
    """360 000 steps (one hour at 100 Hz) of random inputs, tiny q: P stays SPD and bounded."""
    ekf = AttitudeEKF(EkfParams.preset("experimental"))
    r = np.random.default_rng(3)
    gyro = r.normal(scale=0.4, size=(360_000, 3))
    acc = r.normal(loc=[0, 0, G], scale=2.0, size=(360_000, 3))
    for k in range(gyro.shape[0]):
        ekf.step(k * 0.01, gyro[k], acc[k], 20.0, 0.0)
        if k % 10_000 == 0:
            P = ekf.P
            assert P[0, 1] == P[1, 0]
            assert np.all(np.linalg.eigvalsh(P) > 0)
    P = ekf.P
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.all(np.isfinite(ekf.x))
    assert abs(ekf.roll) <= ekf.params.max_abs_roll


def test_rejects_non_finite_and_non_advancing_samples():
    ekf = AttitudeEKF()
    assert ekf.step(0.0, (0, 0, 0), (0, 0, G), 10.0, 0.0)
    x = ekf.x.copy()
    assert not ekf.step(0.01, (math.nan, 0, 0), (0, 0, G), 10.0, 0.0)
    assert not ekf.step(0.01, (0, 0, 0), (0, math.inf, G), 10.0, 0.0)
    assert not ekf.step(0.01, (0, 0, 0), (0, 0, G), math.nan, 0.0)
    assert not ekf.step(0.0, (0, 0, 0), (0, 0, G), 10.0, 0.0)  # time did not advance
    assert ekf.rejected == 4
    np.testing.assert_array_equal(ekf.x, x)
    # without a measurement, V and dV/dt are not used and may be nan
    assert ekf.step(0.01, (0, 0, 0), (0, 0, G), math.nan, math.nan, measure=False)


def test_gap_reinitialises_instead_of_integrating():
    params = EkfParams(max_gap_s=0.1)
    ekf = AttitudeEKF(params)
    for k in range(100):
        ekf.step(k * 0.01, (0.0, 0.0, 0.0), (0.0, G * math.sin(0.3), G * math.cos(0.3)), 0.0, 0.0)
    assert ekf.resets == 0
    # a huge roll rate across a 5 s gap must not be integrated
    ekf.step(6.0, (2.0, 0.0, 0.0), (0.0, G * math.sin(0.3), G * math.cos(0.3)), 0.0, 0.0)
    assert ekf.resets == 1
    assert ekf.roll_std > math.radians(5)  # back to the initial covariance, then one update


def test_roll_is_kept_away_from_90_degrees():
    ekf = AttitudeEKF(EkfParams(max_abs_roll=math.radians(80)))
    for k in range(300):
        ekf.step(k * 0.01, (5.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.0, measure=False)
    assert ekf.roll == pytest.approx(math.radians(80))
    assert np.all(np.isfinite(ekf.P))


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_converges_from_30_degrees_wrong_roll_on_model_data(preset):
    """Steady 40 deg right-hand turn generated by the model itself; start at roll = 10 deg instead."""
    phi, theta, v = math.radians(40.0), math.radians(1.0), 20.0
    psi_dot = -G * math.tan(phi) / v  # right turn: yaw rate < 0, roll > 0
    w = body_rates(phi, theta, 0.0, 0.0, psi_dot)
    y = output_model([phi, theta], [*w, G, 0.0, v])
    ekf = AttitudeEKF(EkfParams.preset(preset, initial_roll=phi - math.radians(30)))
    # measured: |error| 1.38 deg at 2 s, 0.77 at 2.5 s, 0.40 max overshoot (experimental);
    # 0.42 deg at 1 s, 0.01 at 2.5 s (simulation)
    for k in range(1000):
        ekf.step(k * 0.01, w, y, v, 0.0)
        if k == 299:  # 3 s
            assert abs(math.degrees(ekf.roll - phi)) < 1.0
        if k >= 300:
            assert abs(math.degrees(ekf.roll - phi)) < 0.6
    assert abs(math.degrees(ekf.roll - phi)) < 0.2
    assert abs(math.degrees(ekf.pitch - theta)) < 0.5


def test_agrees_with_the_same_model_on_filterpy():
    """Independent implementation: filterpy's ExtendedKalmanFilter (gain form, Joseph update)."""
    import sys

    from motoekf.config import REPO_ROOT

    sys.path.insert(0, str(REPO_ROOT / "bench"))
    from filterpy_reference import FilterpyAttitudeEKF
    from motoekf.sim.ride_simulator import simulate

    ride = simulate("slalom", duration_s=20.0, seed=3)
    params = EkfParams.preset("experimental")
    mine = AttitudeEKF(params)
    ref = FilterpyAttitudeEKF(params, G)
    u_prev = None
    worst = 0.0
    for k in range(ride.t.size):
        mine.step(ride.t[k], ride.gyro[k], ride.accel_meas[k], ride.speed[k], ride.accel[k])
        u = np.array([*ride.gyro[k], G, ride.accel[k], ride.speed[k]])
        ref.step(ride.t[k] - ride.t[k - 1] if k else 0.0, u_prev, u, ride.accel_meas[k])
        u_prev = u
        worst = max(worst, float(np.max(np.abs(mine.x - ref.x))))
    np.testing.assert_allclose(mine.P, ref.P, rtol=1e-9, atol=1e-15)
    assert worst < 1e-9
