"""The best any twin can do: steady-state Kalman error for the identified model and the paper's noise.

From the DARE solution P (a-priori covariance) of the model in its physical basis with Q = G q G^T,
G = [0, 1]^T, and R = r: the filtered covariance P_f = P - P C^T (C P C^T + r)^-1 C P, and the covariance of
the prediction across an uplink delay of D samples (inputs known) P_D = A^D P_f A^D^T + sum_i A^i Q A^i^T.
For Gaussian errors E|e| = sqrt(2/pi) sigma. Against the measured position, r is added to the variance.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from twinsync.sysid import IdentifiedModel


@dataclass(frozen=True)
class KalmanBound:
    delay_samples: int
    sigma_filtered: float  # m, error of the filtered estimate vs the true position
    mean_abs_filtered: float  # m
    sigma_predicted: float  # m, error of the D-step prediction vs the true position
    mean_abs_predicted: float  # m
    mean_abs_predicted_measured: float  # m, the same against the measured position

    def as_dict(self) -> dict:
        return asdict(self)


def kalman_bound(model: IdentifiedModel, process_var: float, measurement_var: float,
                 delay_samples: int) -> KalmanBound:
    A, _, C = model.physical()
    Q = np.diag([0.0, process_var])
    R = np.array([[measurement_var]])
    # DARE for the filter: solve with (A^T, C^T); a tiny regularisation keeps a marginal model solvable
    P = solve_discrete_are(A.T, C.T, Q + 1e-15 * np.eye(2), R)
    S = C @ P @ C.T + R
    Pf = P - P @ C.T @ np.linalg.solve(S, C @ P)
    Pd = Pf.copy()
    for _ in range(delay_samples):
        Pd = A @ Pd @ A.T + Q
    sf = math.sqrt(float((C @ Pf @ C.T)[0, 0]))
    sd = math.sqrt(float((C @ Pd @ C.T)[0, 0]))
    k = math.sqrt(2.0 / math.pi)
    return KalmanBound(
        delay_samples=delay_samples,
        sigma_filtered=sf,
        mean_abs_filtered=k * sf,
        sigma_predicted=sd,
        mean_abs_predicted=k * sd,
        mean_abs_predicted_measured=k * math.sqrt(sd * sd + measurement_var),
    )
