"""The paper's EKF written on filterpy's ExtendedKalmanFilter (benchmark and cross-check only)."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from motoekf.estimation.attitude_ekf import EkfParams, output_jacobian, output_model, state_derivative, state_jacobian


class FilterpyAttitudeEKF(ExtendedKalmanFilter):
    """Same model, same discretisation (eq. 11-15), filterpy's generic matrix code."""

    def __init__(self, params: EkfParams, gravity: float) -> None:
        super().__init__(dim_x=2, dim_z=3)
        self.params = params
        self.gravity = gravity
        self.x = np.array([params.initial_roll, params.initial_pitch])
        self.P = np.diag([params.initial_roll_std**2, params.initial_pitch_std**2])
        self.Q = params.q * np.diag([1.0, params.kq])
        self.R = params.r * np.diag([1.0, params.kr, 1.0])
        self._u_prev = None

    def predict_x(self, u=0):
        self.x = self.x + state_derivative(self.x, u) * self._ts

    def step(self, ts, u_prev, u, z):
        if u_prev is not None:
            self._ts = ts
            ac = state_jacobian(self.x, u_prev)
            m = ac * ts
            self.F = np.eye(2) + m + 0.5 * m @ m
            self.predict(u=u_prev)
        self.update(z, output_jacobian, output_model, args=(u,), hx_args=(u,))
