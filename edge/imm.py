"""The interacting multiple model's arithmetic, over many tracks at once (``edge.tracking``).

Three linear models on one state (north, east, v_north, v_east): constant velocity and
coordinated turns to starboard and to port at a fixed rate. A fixed-rate pair, not an
estimated turn rate, keeps every model linear and the state shared, so the mixing is exact;
a turn between the rates is a mix of a turn model and the straight one. Each scan: mix each
model's start from its predecessors by the model transition probabilities (:func:`predict`,
Blom and Bar-Shalom), predict each, update each with the same measurement and weigh them by
their likelihoods (:func:`update`); :func:`mix` is the moment-matched estimate the rest of
the tracker reads. filterpy's ``IMMEstimator`` is the tests' oracle.
"""

from __future__ import annotations

import math

import numpy as np

N_MODELS = 3  # constant velocity, a turn to starboard, a turn to port
_EYE4 = np.eye(4)


def cv_model(dt: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant velocity over ``dt``: the transition and the white-acceleration noise."""
    q = accel_sigma ** 2
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    Q = np.zeros((4, 4))
    Q[[0, 1], [0, 1]] = q * dt ** 3 / 3
    Q[[0, 1, 2, 3], [2, 3, 0, 1]] = q * dt ** 2 / 2
    Q[[2, 3], [2, 3]] = q * dt
    return F, Q


def ct_transition(dt: float, rate: float) -> np.ndarray:
    """A coordinated turn at ``rate`` rad/s (positive to starboard: the course grows) over
    ``dt``: the velocity turns by rate * dt, the position follows the arc."""
    a = rate * dt
    s, c = math.sin(a), math.cos(a)
    F = np.eye(4)
    F[0, 2], F[0, 3] = s / rate, -(1.0 - c) / rate
    F[1, 2], F[1, 3] = (1.0 - c) / rate, s / rate
    F[2, 2], F[2, 3], F[3, 2], F[3, 3] = c, -s, s, c
    return F


def models(dt: float, cv_accel: float, turn_rate_rad: float, turn_accel: float,
           mode_time_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Transitions and process noises (M, 4, 4) and the model transition probabilities
    [i, j] (from i to j) over ``dt``: a motion kept ``mode_time_s`` on average."""
    F = np.empty((N_MODELS, 4, 4))
    Q = np.empty((N_MODELS, 4, 4))
    F[0], Q[0] = cv_model(dt, cv_accel)
    for m, rate in ((1, turn_rate_rad), (2, -turn_rate_rad)):
        F[m] = ct_transition(dt, rate)
        Q[m] = cv_model(dt, turn_accel)[1]
    leave = 1.0 - math.exp(-dt / mode_time_s)
    pi = np.full((N_MODELS, N_MODELS), leave / (N_MODELS - 1))
    np.fill_diagonal(pi, 1.0 - leave)
    return F, Q, pi


def predict(mu: np.ndarray, xm: np.ndarray, Pm: np.ndarray, F: np.ndarray, Q: np.ndarray,
            pi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(predicted model probabilities (n, M), states (n, M, 4), covariances (n, M, 4, 4)):
    each model starts from the mix of all of them it is reached from, then moves."""
    c = mu @ pi
    w = mu[:, :, None] * pi[None] / np.maximum(c[:, None, :], 1e-300)  # [n, from i, to j]
    x0 = np.einsum("nij,nik->njk", w, xm)
    d = xm[:, :, None, :] - x0[:, None, :, :]
    P0 = np.einsum("nij,nikl->njkl", w, Pm) + np.einsum("nij,nijk,nijl->njkl", w, d, d)
    return c, np.einsum("jkl,njl->njk", F, x0), F @ P0 @ F.transpose(0, 2, 1) + Q


def mix(mu: np.ndarray, xm: np.ndarray, Pm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The models' moment-matched mixture: state (n, 4) and covariance (n, 4, 4)."""
    x = np.einsum("nj,njk->nk", mu, xm)
    d = xm - x[:, None, :]
    return x, np.einsum("nj,njkl->nkl", mu, Pm + d[..., :, None] * d[..., None, :])


def update(mu: np.ndarray, xm: np.ndarray, Pm: np.ndarray, z: np.ndarray, R: np.ndarray,
           scale: np.ndarray, across: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each model's Kalman update (Joseph form) with the position measurement ``z`` (K, 2)
    of covariance ``R`` (K, 2, 2), its innovation scaled by ``scale`` (K,) (bounded
    influence), then the model probabilities from the likelihoods. ``across`` (K, 2, 2),
    where given and finite, projects the velocity gain (a measurement that moves the
    velocity only across a line of sight)."""
    ym = z[:, None, :] - xm[:, :, :2]
    S = Pm[:, :, :2, :2] + R[:, None]
    a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    det = a * d - b * b
    Sinv = np.empty_like(S)
    Sinv[..., 0, 0], Sinv[..., 1, 1] = d / det, a / det
    Sinv[..., 0, 1] = Sinv[..., 1, 0] = -b / det
    K = Pm[:, :, :, :2] @ Sinv
    if across is not None:
        rows = np.flatnonzero(np.isfinite(across[:, 0, 0]))
        K[rows, :, 2:, :] = across[rows][:, None] @ K[rows, :, 2:, :]
    xm = xm + np.einsum("kmij,kmj->kmi", K, ym * scale[:, None, None])
    IKH = np.empty_like(Pm)
    IKH[..., 2:] = _EYE4[:, 2:]
    np.subtract(_EYE4[:, :2], K, out=IKH[..., :2])
    Pm = IKH @ Pm @ IKH.swapaxes(-1, -2) + K @ R[:, None] @ K.swapaxes(-1, -2)
    q = np.einsum("kmi,kmij,kmj->km", ym, Sinv, ym)
    like = np.exp(-0.5 * (q - q.min(axis=1, keepdims=True))) / np.sqrt(det)
    post = mu * like
    total = post.sum(axis=1, keepdims=True)
    post = np.where(total > 0, post / np.where(total > 0, total, 1.0), mu)
    return post, xm, Pm
