"""The one definition of the default filter's step (attitude_bias_ekf.py), as plain functions.

The state x = [roll phi, pitch theta, bias_x, bias_y, bias_z] (rad, rad/s) and the upper triangle
of its covariance P live in one flat sequence ``s`` (a Python list in the live filter, a float64
array in the compiled kernels; the layout STATE below: s[ROLL] ... s[P44]). The filter's other state
over time lives in ``aux`` (the layout AUX, A_* indices) and its constants in ``prm`` (PRM, K_*;
``attitude_bias_ekf.parameter_vector`` builds it from BiasEkfParams). The index constants are
generated from those layouts (motoekf/vector_layout.py). ``filter_step`` is the whole per-sample step (the sample rule,
initialisation, prediction, update, output) that ``AttitudeBiasEKF.step`` and the bank kernel run.

The functions change ``s`` and ``aux`` in place and use nothing but ``math``, arithmetic and indexing, so
that the live service runs them as ordinary Python, fast on floats (no 5x5 numpy calls), and
numba's ``njit`` compiles the very same source for the offline kernels (offline/jit_compiler.py).
Do not call numpy here, do not raise, do not allocate.

The covariance propagation uses the block structure of the transition F = I + Fc ts =
[[A, B], [0, I]] (attitude rows only; the biases are random walks): the bias block of P is
unchanged, P_ab becomes A P_ab + B P_bb and P_aa becomes (A P_aa + B P_ba) A^T + P_ab' B^T.
The update takes the three accelerometer axes one after the other with the linearisation of
the prior (each axis' innovation less what the axes before it already moved), which for a
diagonal R is exactly the joint update.

Units: rad, rad/s, m/s, m/s^2, s. Body x forward, y left, z up.
"""

from __future__ import annotations

import math

from ..vector_layout import VectorLayout
from .attitude_ekf import euler_rates
from .attitude_ekf_step import REFUSED, sample_interval

INF = math.inf
NAN = math.nan

STATE = VectorLayout("", "STATE_SIZE", "s", """
    roll            rad     phi, body x from the horizontal
    pitch           rad     theta
    bias_x,bias_y,bias_z  rad/s  the gyro's bias per body axis (x = [roll, pitch, bias_x, bias_y, bias_z])
    p[5]            cov     P, the upper triangle of x's covariance, row by row (rad^2, rad^2/s, (rad/s)^2)
""")
# generated from STATE by `python -m motoekf.vector_layout --write`: edit STATE, not these lines
(ROLL, PITCH, BIAS_X, BIAS_Y, BIAS_Z, P00, P01, P02, P03, P04, P11, P12, P13, P14, P22, P23, P24, P33, P34,
 P44) = range(20)
STATE_SIZE = 20
# end of generated STATE
STATE.verify(globals())

AUX = VectorLayout("A_", "AUX_SIZE", "aux", """
    has_prev        flag    a sample was taken since the (re)start
    prev_t          s       its time
    pwx,pwy,pwz     rad/s   its raw body rates
    start           s       the last (re)initialisation from the measurements (NaN: none yet)
    open_roll,open_pitch  s  the roll-/pitch-rate bias walks are opened (prm q_open) until then (innovation monitor)
    gate_x,gate_y,gate_z  s  since when axis i has been gated (inf: not gated)
    resets          count   (re)initialisations after the first: gaps, restarts
    rejected        count   samples refused (non-finite, time not advancing)
    gated_x,gated_y,gated_z  count  samples whose axis i was gated
    e0,e1,e2        m/s^2   the last innovation per body axis, before gating
    nis             1       its normalised innovation squared over the axes used
    gated_now       count   the last sample's gated axes as bits (1 x, 2 y, 4 z)
    out_roll,out_pitch  rad  the output: roll and pitch predicted over prm lead
    corr_roll,corr_pitch  rad  how far the last measurement update moved roll and pitch (0: none)
    dwx,dwy,dwz     rad/s^2  the body rates' derivative, low-passed over prm wdot_tau
    q_roll,q_pitch  rad^2   the process noise the last prediction added to roll and pitch
    rate_err_roll,rate_err_pitch  rad/s  std of the roll, pitch rate errors of the gyro's scale, cross-axis errors
    f01,f10,f11,f02,f04,f12,f13,f14  1  the last prediction's F, attitude rows (all 0: none; for the smoother)
    opened          flag    this step's update opened the attitude covariance (gated for gate_hold; the smoother)
""")
# generated from AUX by `python -m motoekf.vector_layout --write`: edit AUX, not these lines
(A_HAS_PREV, A_PREV_T, A_PWX, A_PWY, A_PWZ, A_START, A_OPEN_ROLL, A_OPEN_PITCH, A_GATE_X, A_GATE_Y, A_GATE_Z, A_RESETS,
 A_REJECTED, A_GATED_X, A_GATED_Y, A_GATED_Z, A_E0, A_E1, A_E2, A_NIS, A_GATED_NOW, A_OUT_ROLL, A_OUT_PITCH,
 A_CORR_ROLL, A_CORR_PITCH, A_DWX, A_DWY, A_DWZ, A_Q_ROLL, A_Q_PITCH, A_RATE_ERR_ROLL, A_RATE_ERR_PITCH, A_F01, A_F10,
 A_F11, A_F02, A_F04, A_F12, A_F13, A_F14, A_OPENED) = range(41)
AUX_SIZE = 41
# end of generated AUX
AUX.verify(globals())

PRM = VectorLayout("K_", "PRM_SIZE", "prm", """
    grav            m/s^2   gravity
    r0,r1,r2        (m/s^2)^2  R: eq. (6)'s misfit per body axis, per sample below model_time
    rx,ry,rz        m       the IMU's position from the model's reference point (body)
    gate2           1       an axis is gated beyond this many squared sigmas of its innovation
    gate_hold       s       an axis gated this long is taken again and the covariance opened
    roll_var0,pitch_var0  rad^2  roll and pitch variances after an initialisation (and the opening)
    max_roll,max_pitch  rad  the attitude's limits
    max_gap         s       a longer interval re-initialises from the measurements
    q_ang           rad^2/s  roll and pitch random walk (the gyro's white noise)
    q_bx            (rad/s)^2/s  the roll-rate bias random walk
    q_b             (rad/s)^2/s  the pitch-rate bias random walk
    q_open          (rad/s)^2/s  the roll-/pitch-rate bias walk while the innovation monitor opened it
    lead            s       the output is predicted over this (the IMU's own delay)
    anchor_var      (rad/s)^2  variance of a standstill bias estimate (the anchor)
    floor2          rad^2   added to the variances in the reported stds (the unobservable accelerometer bias)
    rate_error_time  s      the gyro's scale/cross-axis rate errors also as process noise, white over this (0: not)
    r_accel_scale,r_accel_cross  1  the accelerometer's scale, cross-axis errors, sigma^2 (accel_error_variance)
    wdot_tau        s       low-pass of the rates' derivative for the lever arm
    model_time      s       how long eq. (6)'s misfit stays correlated: R per sample is r_i max(1, model_time / ts)
    bz_walk         (rad/s)^2/s  the yaw-rate bias random walk
    r_lever         m^2     variance per axis of the configured IMU position: R_i += its lever-arm error's variance
    gyro_scale2,gyro_cross2  1  the gyro's scale-factor and cross-axis errors, sigma^2 (rate_error_variance)
    q_pitch_unmeasured  rad^2/s  pitch process noise for a pitch rate no gyro measures (a 5-axis IMU; 0: measured)
""")
# generated from PRM by `python -m motoekf.vector_layout --write`: edit PRM, not these lines
(K_GRAV, K_R0, K_R1, K_R2, K_RX, K_RY, K_RZ, K_GATE2, K_GATE_HOLD, K_ROLL_VAR0, K_PITCH_VAR0, K_MAX_ROLL, K_MAX_PITCH,
 K_MAX_GAP, K_Q_ANG, K_Q_BX, K_Q_B, K_Q_OPEN, K_LEAD, K_ANCHOR_VAR, K_FLOOR2, K_RATE_ERROR_TIME, K_R_ACCEL_SCALE,
 K_R_ACCEL_CROSS, K_WDOT_TAU, K_MODEL_TIME, K_BZ_WALK, K_R_LEVER, K_GYRO_SCALE2, K_GYRO_CROSS2,
 K_Q_PITCH_UNMEASURED) = range(31)
PRM_SIZE = 31
# end of generated PRM
PRM.verify(globals())


def clamp(value: float, limit: float) -> float:
    """value limited to [-limit, limit]."""
    return limit if value > limit else (-limit if value < -limit else value)


def measurement(
    phi: float, theta: float, wx: float, wz: float, v: float, vdot: float, grav: float
) -> tuple[float, float, float, float, float, float, float, float, float, float, float, float, float, float, float]:
    """Eq. (6) with bias-corrected rates (rad/s): the specific force it predicts (m/s^2) and dh/dx.

    Returns (y0, y1, y2, h00, h01, h02, h04, h10, h11, h12, h14, h20, h21, h22, h24): the rows of
    dh/dx over [phi, theta, bias_x, bias_y, bias_z] (the bias_y column is 0). The bias columns
    follow from w = w_measured - bias: d(psi_dot V cos phi)/d(bias_x) = sin(theta) V,
    d/d(bias_z) = -cos(theta) V.
    """
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    tp = sp / cp
    sec2 = 1.0 / (cp * cp)
    hv = (-st * wx + ct * wz) * v  # cos(phi) psi_dot V
    hv_t = (-ct * wx - st * wz) * v
    cpg = cp * grav
    bx, bz = st * v, -ct * v  # d(hv)/d(bias_x), d(hv)/d(bias_z)
    return (
        -cpg * st + ct * vdot + tp * st * hv, sp * grav + hv, cpg * ct + st * vdot - tp * ct * hv,
        sp * st * grav + sec2 * st * hv, -cpg * ct - st * vdot + tp * (ct * hv + st * hv_t), tp * st * bx, tp * st * bz,
        cpg, hv_t, bx, bz,
        -sp * ct * grav - sec2 * ct * hv, -cpg * st + ct * vdot - tp * (-st * hv + ct * hv_t), -tp * ct * bx,
        -tp * ct * bz,
    )


def lever_arm_accel(wx: float, wy: float, wz: float, ax: float, ay: float, az: float,
                    rx: float, ry: float, rz: float) -> tuple[float, float, float]:
    """Specific force of a point at r (m, body) relative to the reference point: w_dot x r + w x (w x r).

    w (rad/s) and w_dot = (ax, ay, az) (rad/s^2) are body rates and their derivative.
    """
    cx, cy, cz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx  # w x r
    return (
        ay * rz - az * ry + wy * cz - wz * cy,
        az * rx - ax * rz + wz * cx - wx * cz,
        ax * ry - ay * rx + wx * cy - wy * cx,
    )


def predict_step(s, wx: float, wy: float, wz: float, ts: float, q_roll: float, q_pitch: float, q_bx: float,
                 q_by: float, q_bz: float, max_roll: float, max_pitch: float
                 ) -> tuple[float, float, float, float, float, float, float, float]:
    """A priori step of ``s`` over ts (s) with the raw body rates w (rad/s) over the interval.

    Euler forward of eq. (9) (corrected eq. 5) on w - bias, roll and pitch clamped to
    +-max_roll, +-max_pitch; P = F P F^T + diag(q_roll, q_pitch, q_bx, q_by, q_bz) with the
    first-order transition F = I + Fc ts. Returns F's attitude rows (a01, a10, a11, b02, b04, b12, b13, b14):
    F = [[1, a01, b02, 0, b04], [a10, a11, b12, b13, b14], [0, 0, 1, 0, 0], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]].
    """
    phi, theta = s[ROLL], s[PITCH]
    wx, wy, wz = wx - s[BIAS_X], wy - s[BIAS_Y], wz - s[BIAS_Z]
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    tp = sp / cp
    # F's attitude rows: A = [[1, a01], [a10, a11]], B = [[b02, 0, b04], [b12, b13, b14]]
    a01 = (-st * wx + ct * wz) * ts
    a10 = (st * wx - ct * wz) / (cp * cp) * ts
    a11 = 1.0 + tp * (ct * wx + st * wz) * ts
    b02, b04 = -ct * ts, -st * ts
    b12, b13, b14 = -tp * st * ts, -ts, tp * ct * ts
    roll_rate, pitch_rate, _ = euler_rates(phi, theta, wx, wy, wz)
    s[ROLL] = clamp(phi + roll_rate * ts, max_roll)
    s[PITCH] = clamp(theta + pitch_rate * ts, max_pitch)
    p00, p01, p02, p03, p04 = s[P00], s[P01], s[P02], s[P03], s[P04]
    p11, p12, p13, p14 = s[P11], s[P12], s[P13], s[P14]
    p22, p23, p24, p33, p34, p44 = s[P22], s[P23], s[P24], s[P33], s[P34], s[P44]
    # N = A P_ab + B P_bb (the new P_ab)
    n00 = p02 + a01 * p12 + b02 * p22 + b04 * p24
    n01 = p03 + a01 * p13 + b02 * p23 + b04 * p34
    n02 = p04 + a01 * p14 + b02 * p24 + b04 * p44
    n10 = a10 * p02 + a11 * p12 + b12 * p22 + b13 * p23 + b14 * p24
    n11 = a10 * p03 + a11 * p13 + b12 * p23 + b13 * p33 + b14 * p34
    n12 = a10 * p04 + a11 * p14 + b12 * p24 + b13 * p34 + b14 * p44
    # M = A P_aa + B P_ba
    m00 = p00 + a01 * p01 + b02 * p02 + b04 * p04
    m01 = p01 + a01 * p11 + b02 * p12 + b04 * p14
    m10 = a10 * p00 + a11 * p01 + b12 * p02 + b13 * p03 + b14 * p04
    m11 = a10 * p01 + a11 * p11 + b12 * p12 + b13 * p13 + b14 * p14
    # P_aa' = M A^T + N B^T
    s[P00] = m00 + m01 * a01 + n00 * b02 + n02 * b04 + q_roll
    s[P01] = m00 * a10 + m01 * a11 + n00 * b12 + n01 * b13 + n02 * b14
    s[P11] = m10 * a10 + m11 * a11 + n10 * b12 + n11 * b13 + n12 * b14 + q_pitch
    s[P02], s[P03], s[P04] = n00, n01, n02
    s[P12], s[P13], s[P14] = n10, n11, n12
    s[P22] = p22 + q_bx
    s[P33] = p33 + q_by
    s[P44] = p44 + q_bz
    return a01, a10, a11, b02, b04, b12, b13, b14


def rate_error_variance(phi: float, theta: float, wx: float, wy: float, wz: float, scale: float,
                        cross: float) -> tuple[float, float]:
    """Variance ((rad/s)^2) of the roll and pitch rate errors that gyro scale-factor and cross-axis errors
    (sigma^2 scale, cross) make at body rates w (rad/s): axis i's rate error has the variance
    scale w_i^2 + cross (w_j^2 + w_k^2), mapped by eq. (5) (corrected first row)."""
    xx, yy, zz = wx * wx, wy * wy, wz * wz
    vx = scale * xx + cross * (yy + zz)
    vy = scale * yy + cross * (xx + zz)
    vz = scale * zz + cross * (xx + yy)
    st, ct = math.sin(theta), math.cos(theta)
    tp = math.tan(phi)
    return ct * ct * vx + st * st * vz, tp * tp * (st * st * vx + ct * ct * vz) + vy


def accel_error_variance(ax: float, ay: float, az: float, scale: float, cross: float) -> tuple[float, float, float]:
    """The accelerometer's scale-factor and cross-axis errors (sigma^2, 1) at specific force a (m/s^2): (m/s^2)^2."""
    xx, yy, zz = ax * ax, ay * ay, az * az
    return scale * xx + cross * (yy + zz), scale * yy + cross * (xx + zz), scale * zz + cross * (xx + yy)


def lever_arm_variance(wx: float, wy: float, wz: float, ax: float, ay: float, az: float,
                       var_r: float) -> tuple[float, float, float]:
    """Variance (m^2/s^4) per body axis of the lever-arm term w_dot x d + w x (w x d) for a position error d
    (m) of variance var_r on each axis, independent: var_r times the squared row sums of
    M = [w_dot]x + [w]x [w]x (w in rad/s, w_dot = a in rad/s^2)."""
    xx, yy, zz = wx * wx, wy * wy, wz * wz
    m00, m11, m22 = -(yy + zz), -(xx + zz), -(xx + yy)
    m01, m02, m12 = wx * wy - az, wx * wz + ay, wy * wz - ax
    m10, m20, m21 = wx * wy + az, wx * wz - ay, wy * wz + ax
    return (var_r * (m00 * m00 + m01 * m01 + m02 * m02), var_r * (m10 * m10 + m11 * m11 + m12 * m12),
            var_r * (m20 * m20 + m21 * m21 + m22 * m22))


def innovation_variance(s, h0: float, h1: float, h2: float, h3: float, h4: float, r: float) -> float:
    """h P h^T + r for one measurement row h over the five states."""
    return (h0 * (s[P00] * h0 + s[P01] * h1 + s[P02] * h2 + s[P03] * h3 + s[P04] * h4)
            + h1 * (s[P01] * h0 + s[P11] * h1 + s[P12] * h2 + s[P13] * h3 + s[P14] * h4)
            + h2 * (s[P02] * h0 + s[P12] * h1 + s[P22] * h2 + s[P23] * h3 + s[P24] * h4)
            + h3 * (s[P03] * h0 + s[P13] * h1 + s[P23] * h2 + s[P33] * h3 + s[P34] * h4)
            + h4 * (s[P04] * h0 + s[P14] * h1 + s[P24] * h2 + s[P34] * h3 + s[P44] * h4) + r)


def scalar_update(s, h0: float, h1: float, h2: float, h3: float, h4: float, innov: float, r: float) -> float:
    """Kalman update of ``s`` with one scalar measurement: row h, innovation (measured - predicted), variance r.

    Returns the innovation variance h P h^T + r used.
    """
    p00, p01, p02, p03, p04 = s[P00], s[P01], s[P02], s[P03], s[P04]
    p11, p12, p13, p14 = s[P11], s[P12], s[P13], s[P14]
    p22, p23, p24, p33, p34, p44 = s[P22], s[P23], s[P24], s[P33], s[P34], s[P44]
    f0 = p00 * h0 + p01 * h1 + p02 * h2 + p03 * h3 + p04 * h4  # P h^T
    f1 = p01 * h0 + p11 * h1 + p12 * h2 + p13 * h3 + p14 * h4
    f2 = p02 * h0 + p12 * h1 + p22 * h2 + p23 * h3 + p24 * h4
    f3 = p03 * h0 + p13 * h1 + p23 * h2 + p33 * h3 + p34 * h4
    f4 = p04 * h0 + p14 * h1 + p24 * h2 + p34 * h3 + p44 * h4
    var = h0 * f0 + h1 * f1 + h2 * f2 + h3 * f3 + h4 * f4 + r
    g = 1.0 / var
    k0, k1, k2, k3, k4 = f0 * g, f1 * g, f2 * g, f3 * g, f4 * g
    s[ROLL] += k0 * innov
    s[PITCH] += k1 * innov
    s[BIAS_X] += k2 * innov
    s[BIAS_Y] += k3 * innov
    s[BIAS_Z] += k4 * innov
    s[P00], s[P01], s[P02], s[P03], s[P04] = p00 - k0 * f0, p01 - k0 * f1, p02 - k0 * f2, p03 - k0 * f3, p04 - k0 * f4
    s[P11], s[P12], s[P13], s[P14] = p11 - k1 * f1, p12 - k1 * f2, p13 - k1 * f3, p14 - k1 * f4
    s[P22], s[P23], s[P24] = p22 - k2 * f2, p23 - k2 * f3, p24 - k2 * f4
    s[P33], s[P34], s[P44] = p33 - k3 * f3, p34 - k3 * f4, p44 - k4 * f4
    return var


def update_step(
    s, aux, prm, t: float, wx: float, wy: float, wz: float, dwx: float, dwy: float, dwz: float,
    ax: float, ay: float, az: float, v: float, vdot: float, vdot_var: float, r0: float, r1: float, r2: float,
) -> tuple[float, float, float, float, int]:
    """A posteriori step of ``s``: this sample's specific force a (m/s^2), raw rates w (rad/s), their
    derivative dw (rad/s^2), V (m/s), dV/dt (m/s^2) and the variance of dV/dt ((m/s^2)^2).

    The accelerometer is moved to the model's reference point by the lever arm prm[K_RX:K_RZ] (m,
    body). R = diag(r0, r1, r2) + the dV/dt variance where dV/dt enters (cos^2 theta on x,
    sin^2 theta on z). Each axis is gated at prm[K_GATE2] (squared sigmas) of its prior innovation
    variance; ``aux[A_GATE_X + i]`` (inf when not gated, changed in place) holds when axis i
    started being gated: one gated for prm[K_GATE_HOLD] (s) or longer is taken again and the attitude
    covariance opened by the initial variances. Returns (e0, e1, e2, nis, gated): the
    innovation before gating (m/s^2), the normalised innovation squared of the axes used and the
    gated axes as bits (1 x, 2 y, 4 z).
    """
    gate2, gate_hold = prm[K_GATE2], prm[K_GATE_HOLD]
    phi, theta = s[ROLL], s[PITCH]
    x0, x1, x2, x3, x4 = s[ROLL], s[PITCH], s[BIAS_X], s[BIAS_Y], s[BIAS_Z]
    ct, st = math.cos(theta), math.sin(theta)
    wcx, wcy, wcz = wx - x2, wy - x3, wz - x4
    lx, ly, lz = lever_arm_accel(wcx, wcy, wcz, dwx, dwy, dwz, prm[K_RX], prm[K_RY], prm[K_RZ])
    (y0, y1, y2, h00, h01, h02, h04, h10, h11, h12, h14, h20, h21, h22, h24) = measurement(
        phi, theta, wcx, wcz, v, vdot, prm[K_GRAV])
    e0, e1, e2 = ax - lx - y0, ay - ly - y1, az - lz - y2
    r0 = r0 + ct * ct * vdot_var
    r2 = r2 + st * st * vdot_var
    # gate each axis against its own prior innovation variance
    gated = 0
    opened = False
    for i in range(3):
        if i == 0:
            e, var = e0, innovation_variance(s, h00, h01, h02, 0.0, h04, r0)
        elif i == 1:
            e, var = e1, innovation_variance(s, h10, h11, h12, 0.0, h14, r1)
        else:
            e, var = e2, innovation_variance(s, h20, h21, h22, 0.0, h24, r2)
        if e * e > gate2 * var:
            if aux[A_GATE_X + i] == INF:
                aux[A_GATE_X + i] = t
            if t - aux[A_GATE_X + i] < gate_hold:
                gated |= 1 << i
                continue
            opened = True
        aux[A_GATE_X + i] = INF
    if opened:  # an axis off for longer than gate_hold: the model, not the sample, is wrong
        s[P00] += prm[K_ROLL_VAR0]
        s[P11] += prm[K_PITCH_VAR0]
        aux[A_OPENED] = 1.0
    # the axes not gated, one after the other, each with its innovation less what the ones before moved
    nis = 0.0
    if not gated & 1:
        var = scalar_update(s, h00, h01, h02, 0.0, h04, e0, r0)
        nis += e0 * e0 / var
    if not gated & 2:
        d = e1 - (h10 * (s[ROLL] - x0) + h11 * (s[PITCH] - x1) + h12 * (s[BIAS_X] - x2) + h14 * (s[BIAS_Z] - x4))
        var = scalar_update(s, h10, h11, h12, 0.0, h14, d, r1)
        nis += d * d / var
    if not gated & 4:
        d = e2 - (h20 * (s[ROLL] - x0) + h21 * (s[PITCH] - x1) + h22 * (s[BIAS_X] - x2) + h24 * (s[BIAS_Z] - x4))
        var = scalar_update(s, h20, h21, h22, 0.0, h24, d, r2)
        nis += d * d / var
    s[ROLL] = clamp(s[ROLL], prm[K_MAX_ROLL])
    s[PITCH] = clamp(s[PITCH], prm[K_MAX_PITCH])
    return e0, e1, e2, nis, gated


def anchor_step(s, bx: float, by: float, bz: float, var: float) -> None:
    """A measurement of the three bias states (rad/s) with variance var each (a standstill estimate)."""
    scalar_update(s, 0.0, 0.0, 1.0, 0.0, 0.0, bx - s[BIAS_X], var)
    scalar_update(s, 0.0, 0.0, 0.0, 1.0, 0.0, by - s[BIAS_Y], var)
    scalar_update(s, 0.0, 0.0, 0.0, 0.0, 1.0, bz - s[BIAS_Z], var)


def initialise_step(s, phi: float, theta: float, roll_var: float, pitch_var: float) -> None:
    """Roll and pitch set to (phi, theta) (rad) with variances roll_var, pitch_var, uncorrelated; biases kept."""
    s[ROLL], s[PITCH] = phi, theta
    s[P00], s[P01], s[P02], s[P03], s[P04] = roll_var, 0.0, 0.0, 0.0, 0.0
    s[P11], s[P12], s[P13], s[P14] = pitch_var, 0.0, 0.0, 0.0


def solve_attitude(ax: float, ay: float, az: float, wx: float, wz: float, v: float, vdot: float, grav: float,
                   max_roll: float, max_pitch: float, iterations: int) -> tuple[float, float]:
    """Roll and pitch (rad) that best explain one sample's specific force with eq. (6) (Gauss-Newton).

    Starts from the steady-turn roll atan(-wz V / g) and the longitudinal pitch
    asin((dV/dt - ax) / g); w are bias-corrected body rates (rad/s).
    """
    phi = math.atan2(-wz * v, grav)
    theta = math.asin(max(-0.7, min(0.7, (vdot - ax) / grav)))
    for _ in range(iterations):
        (y0, y1, y2, j00, j01, _, _, j10, j11, _, _, j20, j21, _, _) = measurement(phi, theta, wx, wz, v, vdot, grav)
        r0, r1, r2 = ax - y0, ay - y1, az - y2
        a = j00 * j00 + j10 * j10 + j20 * j20  # J^T J = [[a, b], [b, c]]
        b = j00 * j01 + j10 * j11 + j20 * j21
        c = j01 * j01 + j11 * j11 + j21 * j21
        det = a * c - b * b
        if not abs(det) > 1e-9:
            break
        g0, g1 = j00 * r0 + j10 * r1 + j20 * r2, j01 * r0 + j11 * r1 + j21 * r2
        d0, d1 = (c * g0 - b * g1) / det, (a * g1 - b * g0) / det
        phi = clamp(phi + d0, max_roll)
        theta = clamp(theta + d1, max_pitch)
        if abs(d0) + abs(d1) < 1e-7:
            break
    return phi, theta


def output_step(s, wx: float, wy: float, wz: float, lead: float) -> tuple[float, float]:
    """Roll and pitch (rad) predicted over ``lead`` (s) with the raw rates w (rad/s): x + lead * Euler rates."""
    phi, theta = s[ROLL], s[PITCH]
    roll_rate, pitch_rate, _ = euler_rates(phi, theta, wx - s[BIAS_X], wy - s[BIAS_Y], wz - s[BIAS_Z])
    return phi + lead * roll_rate, theta + lead * pitch_rate


def reset_aux(s, aux) -> None:
    """Forget the time, the gating and the outputs (a restart; the counters, the state and P stay)."""
    aux[A_HAS_PREV], aux[A_PREV_T], aux[A_START] = 0.0, NAN, NAN
    aux[A_OPEN_ROLL] = aux[A_OPEN_PITCH] = -INF
    aux[A_GATE_X] = aux[A_GATE_Y] = aux[A_GATE_Z] = INF
    aux[A_E0] = aux[A_E1] = aux[A_E2] = aux[A_NIS] = aux[A_GATED_NOW] = 0.0
    aux[A_CORR_ROLL] = aux[A_CORR_PITCH] = 0.0
    aux[A_DWX] = aux[A_DWY] = aux[A_DWZ] = aux[A_Q_ROLL] = aux[A_Q_PITCH] = 0.0
    aux[A_RATE_ERR_ROLL] = aux[A_RATE_ERR_PITCH] = 0.0
    clear_transition(aux)
    aux[A_OUT_ROLL], aux[A_OUT_PITCH] = s[ROLL], s[PITCH]


def clear_transition(aux) -> None:
    """No prediction and no opened covariance yet in this step (aux A_F*, A_OPENED)."""
    aux[A_F01] = aux[A_F10] = aux[A_F11] = aux[A_F02] = aux[A_F04] = aux[A_F12] = aux[A_F13] = aux[A_F14] = 0.0
    aux[A_OPENED] = 0.0


def rate_derivative(aux, gx: float, gy: float, gz: float, ts: float, tau: float) -> tuple[float, float, float]:
    """The body rates' derivative (rad/s^2): the backward difference of the raw rates over ts (s), low-passed
    over tau (s) in aux[A_DW*] (a first-order filter: the difference alone is mostly the gyro's noise)."""
    a = ts / (tau + ts)
    aux[A_DWX] += a * ((gx - aux[A_PWX]) / ts - aux[A_DWX])
    aux[A_DWY] += a * ((gy - aux[A_PWY]) / ts - aux[A_DWY])
    aux[A_DWZ] += a * ((gz - aux[A_PWZ]) / ts - aux[A_DWZ])
    return aux[A_DWX], aux[A_DWY], aux[A_DWZ]


def prediction(s, aux, prm, t: float, gx: float, gy: float, gz: float, ts: float) -> None:
    """The prediction over ts (s) to time t with the mean of the last and this sample's raw rates g (rad/s):
    the process noise (the gyro's white noise, its scale-factor and cross-axis rate errors over
    prm[K_RATE_ERROR_TIME], the bias walks, opened while aux[A_OPEN_*] says so), then ``predict_step``."""
    wx, wy, wz = 0.5 * (aux[A_PWX] + gx), 0.5 * (aux[A_PWY] + gy), 0.5 * (aux[A_PWZ] + gz)
    q_open = prm[K_Q_OPEN] * ts
    q_bx = q_open if t < aux[A_OPEN_ROLL] else prm[K_Q_BX] * ts
    q_by = q_open if t < aux[A_OPEN_PITCH] else prm[K_Q_B] * ts
    v_roll, v_pitch = rate_error_variance(s[ROLL], s[PITCH], wx - s[BIAS_X], wy - s[BIAS_Y], wz - s[BIAS_Z],
                                          prm[K_GYRO_SCALE2], prm[K_GYRO_CROSS2])
    q_roll = (prm[K_Q_ANG] + prm[K_RATE_ERROR_TIME] * v_roll) * ts
    q_pitch = (prm[K_Q_ANG] + prm[K_RATE_ERROR_TIME] * v_pitch + prm[K_Q_PITCH_UNMEASURED]) * ts
    (aux[A_F01], aux[A_F10], aux[A_F11], aux[A_F02], aux[A_F04], aux[A_F12], aux[A_F13],
     aux[A_F14]) = predict_step(s, wx, wy, wz, ts, q_roll, q_pitch, q_bx, q_by, prm[K_BZ_WALK] * ts, prm[K_MAX_ROLL],
                                prm[K_MAX_PITCH])
    aux[A_Q_ROLL], aux[A_Q_PITCH] = q_roll, q_pitch
    aux[A_RATE_ERR_ROLL], aux[A_RATE_ERR_PITCH] = math.sqrt(v_roll), math.sqrt(v_pitch)


def correction(s, aux, prm, t: float, gx: float, gy: float, gz: float, dwx: float, dwy: float, dwz: float,
               ax: float, ay: float, az: float, v: float, vdot: float, vdot_var: float, ts: float) -> None:
    """The measurement update of one sample (``update_step``) with R per sample: eq. (6)'s misfit (correlated
    over prm[K_MODEL_TIME], so counted once over it) plus the accelerometer's scale and cross-axis errors and
    the lever arm's error at this sample's specific force a (m/s^2), rates g (rad/s) and their derivative dw
    (rad/s^2); the innovations, NIS, gated axes and the correction it made kept in aux."""
    phi_prior, theta_prior = s[ROLL], s[PITCH]
    per_sample = max(1.0, prm[K_MODEL_TIME] / ts)
    ra0, ra1, ra2 = accel_error_variance(ax, ay, az, prm[K_R_ACCEL_SCALE], prm[K_R_ACCEL_CROSS])
    rl0, rl1, rl2 = lever_arm_variance(gx - s[BIAS_X], gy - s[BIAS_Y], gz - s[BIAS_Z], dwx, dwy, dwz,
                                       prm[K_R_LEVER])
    ra0, ra1, ra2 = ra0 + rl0, ra1 + rl1, ra2 + rl2
    e0, e1, e2, nis, gated = update_step(
        s, aux, prm, t, gx, gy, gz, dwx, dwy, dwz, ax, ay, az, v, vdot, vdot_var,
        prm[K_R0] * per_sample + ra0, prm[K_R1] * per_sample + ra1, prm[K_R2] * per_sample + ra2)
    aux[A_E0], aux[A_E1], aux[A_E2], aux[A_NIS], aux[A_GATED_NOW] = e0, e1, e2, nis, float(gated)
    aux[A_CORR_ROLL], aux[A_CORR_PITCH] = s[ROLL] - phi_prior, s[PITCH] - theta_prior
    for i in range(3):
        if gated >> i & 1:
            aux[A_GATED_X + i] += 1.0


def filter_step(s, aux, prm, t: float, gx: float, gy: float, gz: float, ax: float, ay: float, az: float,
                v: float, vdot: float, measure: bool, vdot_var: float) -> bool:
    """One sample at time t (s): raw gyro g (rad/s), specific force a (m/s^2), V (m/s), dV/dt (m/s^2).

    False (counted in aux[A_REJECTED]) for a non-finite input or a time that does not advance
    (``sample_interval``). The first sample after a (re)start, or after a gap longer than
    prm[K_MAX_GAP] (counted in aux[A_RESETS]), initialises roll and pitch from its measurements
    (``solve_attitude``; biases kept), once it has a speed. ``measure`` False: predict only.
    Afterwards aux holds the time, the last innovation, NIS, gated axes, how far this sample's
    measurement update moved roll and pitch (rad; 0 without one) and the output: roll and pitch
    predicted over prm[K_LEAD] (the IMU's delay) with this sample's rates.
    """
    total = gx + gy + gz + ax + ay + az + t + ((v + vdot) if measure else 0.0)
    has_prev = aux[A_HAS_PREV] != 0.0
    ts = sample_interval(aux[A_PREV_T] if has_prev else None, t, total, prm[K_MAX_GAP])
    if ts == REFUSED:
        aux[A_REJECTED] += 1.0
        return False
    aux[A_CORR_ROLL] = aux[A_CORR_PITCH] = aux[A_Q_ROLL] = aux[A_Q_PITCH] = 0.0
    aux[A_RATE_ERR_ROLL] = aux[A_RATE_ERR_PITCH] = 0.0
    clear_transition(aux)
    if ts == 0.0:
        if has_prev:  # a gap: start afresh from the measurements
            aux[A_RESETS] += 1.0
            reset_aux(s, aux)
        if not measure:  # without V the centripetal term is unknown: wait for a sample with a speed
            return True
        phi, theta = solve_attitude(ax, ay, az, gx - s[BIAS_X], gz - s[BIAS_Z], v, vdot, prm[K_GRAV],
                                    prm[K_MAX_ROLL], prm[K_MAX_PITCH], 8)
        initialise_step(s, phi, theta, prm[K_ROLL_VAR0], prm[K_PITCH_VAR0])
        aux[A_START] = t
    else:
        prediction(s, aux, prm, t, gx, gy, gz, ts)
        dwx, dwy, dwz = rate_derivative(aux, gx, gy, gz, ts, prm[K_WDOT_TAU])
        if measure:
            correction(s, aux, prm, t, gx, gy, gz, dwx, dwy, dwz, ax, ay, az, v, vdot, vdot_var, ts)
    aux[A_HAS_PREV], aux[A_PREV_T], aux[A_PWX], aux[A_PWY], aux[A_PWZ] = 1.0, t, gx, gy, gz
    aux[A_OUT_ROLL], aux[A_OUT_PITCH] = output_step(s, gx, gy, gz, prm[K_LEAD])
    return True


# every function of the step, for ``jit_compiler.jit_functions`` (the compiled copies call one another)
KERNEL_FUNCTIONS = (euler_rates, sample_interval, clamp, measurement, lever_arm_accel, predict_step,
                    rate_error_variance, accel_error_variance, lever_arm_variance,
                    rate_derivative, innovation_variance, scalar_update, update_step, anchor_step, initialise_step,
                    solve_attitude, output_step, clear_transition, reset_aux, prediction, correction, filter_step)
