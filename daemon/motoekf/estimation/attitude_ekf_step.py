"""The one definition of the attitude EKF's step, as plain functions on floats and flat vectors.

``predict_step`` and ``update_step`` are the paper's eq. (11)-(15) in closed form (see
attitude_ekf.py for the model and the information-form update). They take and return plain
floats (state phi, theta in rad; covariance p11, p12, p22 in rad^2). ``filter_step`` is the whole
per-sample step around them (which samples are taken, ``sample_interval``; re-initialisation after
a gap; predict-only samples; the counters) on a flat state vector ``s`` (S_* indices) and the
constants ``prm`` (K_* indices). They use nothing but ``math`` and arithmetic, so that:

- the live filter (``AttitudeEKF``, a holder of ``s`` and ``prm``) runs them as ordinary Python, and
- numba's ``njit`` compiles the very same source into the bank kernel (offline/attitude_ekf_bank.py,
  through jit_compiler.jit_functions), when numba (the ``motoekf[fast]`` extra) is installed.

Do not call numpy here, do not raise, do not allocate: numba must type every line, and the
live path pays for every call.
"""

from __future__ import annotations

import math

from ..vector_layout import VectorLayout

REFUSED = -1.0  # sample_interval: the sample is not taken (counted as rejected)

# the flat state s of filter_step (the paper's P is indexed from 1: p11 is roll's variance)
STATE = VectorLayout("S_", "STATE_SIZE", "s", """
    phi,theta       rad     roll and pitch
    p11,p12,p22     rad^2   their covariance
    prev_t          s       the previous sample taken: its time
    pwx,pwy,pwz     rad/s   ... its body rates
    has_prev        flag    ... there is one
    e1,e2,e3        m/s^2   the last innovation per body axis
    nis             1       its normalised innovation squared
    resets          count   re-initialisations after a gap
    rejected        count   samples refused (non-finite, time not advancing)
    start           s       the first sample since the last (re)start (NaN: none)
""")
# generated from STATE by `python -m motoekf.vector_layout --write`: edit STATE, not these lines
(S_PHI, S_THETA, S_P11, S_P12, S_P22, S_PREV_T, S_PWX, S_PWY, S_PWZ, S_HAS_PREV, S_E1, S_E2, S_E3, S_NIS, S_RESETS,
 S_REJECTED, S_START) = range(17)
STATE_SIZE = 17
# end of generated STATE
STATE.verify(globals())

# the constants prm of filter_step
PRM = VectorLayout("K_", "PRM_SIZE", "prm", """
    q11,q22         rad^2   Q = diag(q11, q22), added per step (eq. 18)
    ir1,ir2,ir3     (m/s^2)^-2  R^-1's diagonal
    grav            m/s^2   gravity
    max_roll,max_pitch  rad  the attitude's limits
    max_gap         s       a longer interval re-initialises
    phi0,theta0     rad     the initial state
    p0_11,p0_22     rad^2   its variances
""")
# generated from PRM by `python -m motoekf.vector_layout --write`: edit PRM, not these lines
(K_Q11, K_Q22, K_IR1, K_IR2, K_IR3, K_GRAV, K_MAX_ROLL, K_MAX_PITCH, K_MAX_GAP, K_PHI0, K_THETA0, K_P0_11,
 K_P0_22) = range(13)
PRM_SIZE = 13
# end of generated PRM
PRM.verify(globals())


def sample_interval(prev_t: float | None, t: float, inputs_sum: float, max_gap_s: float) -> float:
    """The interval (s) a filter integrates over to the sample at t, for both EKFs.

    REFUSED for a non-finite input (``inputs_sum``: the sum of every input used, NaN or inf if any
    is) or a time that does not advance; 0.0 for the first sample or after a gap longer than
    ``max_gap_s`` (start afresh rather than integrate blindly across it); else t - prev_t.
    """
    if not math.isfinite(inputs_sum):
        return REFUSED
    if prev_t is None:
        return 0.0
    ts = t - prev_t
    if ts <= 0.0:
        return REFUSED
    return 0.0 if ts > max_gap_s else ts


def predict_step(
    phi: float, theta: float, p11: float, p12: float, p22: float,
    wx: float, wy: float, wz: float, ts: float,
    q11: float, q22: float, max_roll: float, max_pitch: float,
) -> tuple[float, float, float, float, float]:
    """A priori step over ts (s) with the previous sample's body rates (rad/s), eq. (12), (14), (15).

    Returns (phi, theta, p11, p12, p22): Euler-forward state clamped to +-max_roll, +-max_pitch (rad),
    P = A P A^T + Q with A = I + Ac ts + (Ac ts)^2 / 2 and Q = diag(q11, q22).
    """
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    tp = sp / cp
    h = -st * wx + ct * wz
    # Ac = [[0, a12], [a21, a22]]
    a12 = h
    a21 = -h / (cp * cp)
    a22 = tp * (ct * wx + st * wz)
    # Euler forward on the state
    phi = phi + (ct * wx + st * wz) * ts
    theta = theta + (tp * st * wx + wy - tp * ct * wz) * ts
    phi = max_roll if phi > max_roll else (-max_roll if phi < -max_roll else phi)
    theta = max_pitch if theta > max_pitch else (-max_pitch if theta < -max_pitch else theta)
    # A = I + M + M^2/2 with M = Ac ts
    m12, m21, m22 = a12 * ts, a21 * ts, a22 * ts
    b = 0.5 * m12 * m21
    A11 = 1.0 + b
    A12 = m12 + 0.5 * m12 * m22
    A21 = m21 + 0.5 * m22 * m21
    A22 = 1.0 + m22 + b + 0.5 * m22 * m22
    # P = A P A^T + Q
    t11 = A11 * p11 + A12 * p12
    t12 = A11 * p12 + A12 * p22
    t21 = A21 * p11 + A22 * p12
    t22 = A21 * p12 + A22 * p22
    return (phi, theta, t11 * A11 + t12 * A12 + q11, t11 * A21 + t12 * A22, t21 * A21 + t22 * A22 + q22)


def update_step(
    phi: float, theta: float, p11: float, p12: float, p22: float,
    ax: float, ay: float, az: float, wx: float, wz: float, vdot: float, v: float,
    grav: float, ir1: float, ir2: float, ir3: float,
    p0_11: float, p0_22: float, max_roll: float, max_pitch: float,
) -> tuple[float, float, float, float, float, float, float, float, float, bool]:
    """A posteriori step with the measured specific force (m/s^2) and this sample's inputs, eq. (12), (13), (15).

    ``ir1..ir3`` are the diagonal of R^-1; ``p0_11, p0_22`` the initial covariance, used instead of
    P- if P- is not positive definite (impossible within EkfParams' bounds; then the last value
    is True and the caller re-initialises its other state). Returns (phi, theta, p11, p12, p22,
    e1, e2, e3, nis, restarted): the clamped posterior state, P+, the innovation y - g(x-, u)
    (m/s^2) and the normalised innovation squared.
    """
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    tp = sp / cp
    sec2 = 1.0 / (cp * cp)
    hv = (-st * wx + ct * wz) * v
    hv_t = (-ct * wx - st * wz) * v
    cpg = cp * grav
    # innovation e = y - g(x-, u)
    e1 = ax - (-cpg * st + ct * vdot + tp * st * hv)
    e2 = ay - (sp * grav + hv)
    e3 = az - (cpg * ct + st * vdot - tp * ct * hv)
    # C (3x2)
    c11 = sp * st * grav + sec2 * st * hv
    c12 = -cpg * ct - st * vdot + tp * (ct * hv + st * hv_t)
    c21 = cpg
    c22 = hv_t
    c31 = -sp * ct * grav - sec2 * ct * hv
    c32 = -cpg * st + ct * vdot - tp * (-st * hv + ct * hv_t)
    # information matrix: P-^-1 + C^T R^-1 C
    det = p11 * p22 - p12 * p12
    restarted = False
    if not det > 0.0:  # cannot happen with the parameter bounds; never divide by it if it did
        p11, p12, p22 = p0_11, 0.0, p0_22
        det = p11 * p22 - p12 * p12
        restarted = True
    idet = 1.0 / det
    i11 = p22 * idet + c11 * c11 * ir1 + c21 * c21 * ir2 + c31 * c31 * ir3
    i12 = -p12 * idet + c11 * c12 * ir1 + c21 * c22 * ir2 + c31 * c32 * ir3
    i22 = p11 * idet + c12 * c12 * ir1 + c22 * c22 * ir2 + c32 * c32 * ir3
    jdet = 1.0 / (i11 * i22 - i12 * i12)
    n11, n12, n22 = i22 * jdet, -i12 * jdet, i11 * jdet
    # b = C^T R^-1 e ; dx = P+ b
    w1, w2, w3 = e1 * ir1, e2 * ir2, e3 * ir3
    b1 = c11 * w1 + c21 * w2 + c31 * w3
    b2 = c12 * w1 + c22 * w2 + c32 * w3
    d1 = n11 * b1 + n12 * b2
    d2 = n12 * b1 + n22 * b2
    phi = phi + d1
    theta = theta + d2
    phi = max_roll if phi > max_roll else (-max_roll if phi < -max_roll else phi)
    theta = max_pitch if theta > max_pitch else (-max_pitch if theta < -max_pitch else theta)
    nis = e1 * w1 + e2 * w2 + e3 * w3 - (b1 * d1 + b2 * d2)
    return phi, theta, n11, n12, n22, e1, e2, e3, nis, restarted



def reset_state(s, prm, phi: float, theta: float) -> None:
    """s back to the state (rad) phi, theta with the initial covariance and no time; counters kept."""
    s[S_PHI], s[S_THETA], s[S_P11], s[S_P12], s[S_P22] = phi, theta, prm[K_P0_11], 0.0, prm[K_P0_22]
    s[S_PREV_T], s[S_PWX], s[S_PWY], s[S_PWZ], s[S_HAS_PREV] = math.nan, 0.0, 0.0, 0.0, 0.0
    s[S_E1], s[S_E2], s[S_E3], s[S_NIS] = 0.0, 0.0, 0.0, 0.0
    s[S_START] = math.nan


def reinitialise_state(s, prm) -> None:
    """A re-initialisation (after a gap or on request): the configured initial state, counted in S_RESETS."""
    s[S_RESETS] += 1.0
    reset_state(s, prm, prm[K_PHI0], prm[K_THETA0])


def filter_step(s, prm, t: float, wx: float, wy: float, wz: float, ax: float, ay: float, az: float,
                v: float, vdot: float, measure: bool) -> bool:
    """One sample at time t (s): gyro (rad/s), accel (m/s^2), V (m/s), dV/dt (m/s^2), body axes.

    Predicts with the previous sample's gyro over the actual interval, then updates
    (``measure=False``: predicts only, V and dV/dt ignored). Returns False (counted in
    S_REJECTED) when the sample is refused: a non-finite input, or a time that does not advance.
    A gap longer than K_MAX_GAP re-initialises (counted in S_RESETS) instead of integrating blindly.
    """
    total = wx + wy + wz + ax + ay + az + t + ((v + vdot) if measure else 0.0)
    has_prev = s[S_HAS_PREV] != 0.0
    ts = sample_interval(s[S_PREV_T] if has_prev else None, t, total, prm[K_MAX_GAP])
    if ts == REFUSED:
        s[S_REJECTED] += 1.0
        return False
    max_roll, max_pitch = prm[K_MAX_ROLL], prm[K_MAX_PITCH]
    if has_prev and ts == 0.0:  # a gap
        reinitialise_state(s, prm)
        has_prev = False
    phi, theta, p11, p12, p22 = s[S_PHI], s[S_THETA], s[S_P11], s[S_P12], s[S_P22]
    if has_prev:
        phi, theta, p11, p12, p22 = predict_step(phi, theta, p11, p12, p22, s[S_PWX], s[S_PWY], s[S_PWZ], ts,
                                                 prm[K_Q11], prm[K_Q22], max_roll, max_pitch)
    if measure:
        (phi, theta, p11, p12, p22, e1, e2, e3, nis, restarted) = update_step(
            phi, theta, p11, p12, p22, ax, ay, az, wx, wz, vdot, v,
            prm[K_GRAV], prm[K_IR1], prm[K_IR2], prm[K_IR3], prm[K_P0_11], prm[K_P0_22], max_roll, max_pitch)
        if restarted:
            reinitialise_state(s, prm)
            has_prev = False
        s[S_E1], s[S_E2], s[S_E3], s[S_NIS] = e1, e2, e3, nis
    s[S_PHI], s[S_THETA], s[S_P11], s[S_P12], s[S_P22] = phi, theta, p11, p12, p22
    if not has_prev:
        s[S_START] = t
    s[S_PREV_T], s[S_PWX], s[S_PWY], s[S_PWZ], s[S_HAS_PREV] = t, wx, wy, wz, 1.0
    return True


# every function of the step, for jit_compiler.jit_functions
KERNEL_FUNCTIONS = (sample_interval, predict_step, update_step, reset_state, reinitialise_state, filter_step)
