"""The observer's error covariance: the noise part its gain comes from, the parameter part it
cannot see (a consider analysis), so that every node's variance is that of the filter as it runs.

The error e = x_true - x_hat of the filter state x (node temperatures, heat bias) is a part
e_w driven by the initial error and the process and sensor noise, plus a part linear in the
errors dp of the vehicle file's adjustable parameters, whose prior covariance is C = L L'
(model/uncertainty.py; L from its eigen-decomposition, so that a correlated prior works):

    e = e_w + W z,   z ~ N(0, I),   cov(e) = P + W W'

with P = cov(e_w) and W = dx/dp L the filter's sensitivity to the parameters. Per step, with
F = dx1/dx0 and G = dx1/dp (finite differences of Model.step, model/observer.py):

    predict:  P <- F P F' + Q dt                   W <- F W + G L
    update:   k = P h / s,  s = h'P h + r          (h picks the measured node, r its variance)
              P <- P - k h'P                       W <- W - k (h'W)

k is the gain of the filter on P alone, so the estimate is the same with or without the
parameters; W's update is the Joseph form (I - k h') W, exact for any gain, and the prior C is
never updated (the sensor cannot tell a parameter from the state it moves). Without a
measurement only the prediction runs: W grows towards the open-loop sensitivity of the model.
P is symmetrised now and then and scaled back when a std exceeds ``max_std_K`` (it only bounds
the noise part, far beyond any output's limit). Pure numpy, fixed arrays: no allocation of
the n x n or n x m blocks per step.
"""

from __future__ import annotations

import numpy as np

from vtms_ecu.model.linalg import FloatArray

__all__ = ["ErrorCovariance", "prior_factor"]


def prior_factor(covariance: FloatArray, rtol: float = 1e-12) -> FloatArray:
    """L with L L' = ``covariance`` (m x r, the columns of zero variance left out)."""
    c = np.asarray(covariance, dtype=np.float64)
    w, v = np.linalg.eigh(0.5 * (c + c.T))
    keep = w > rtol * max(float(w.max(initial=0.0)), 1e-300)
    factor: FloatArray = v[:, keep] * np.sqrt(w[keep])
    return factor


class ErrorCovariance:
    """P (n x n) and W (n x r) of one filter; ``n_capped`` leading states bounded by max_std_K.

    ``q_rate`` is the process-noise variance per second of each state.
    """

    def __init__(self, q_rate: FloatArray, r_params: int, max_std_K: float, n_capped: int):
        n = len(q_rate)
        self.n = n
        self.q_rate = np.asarray(q_rate, dtype=np.float64)
        self.p: FloatArray = np.eye(n)
        self.w: FloatArray = np.zeros((n, r_params))
        self._tmp = np.empty((n, n))
        self._p_next = np.empty((n, n))
        self._w_tmp = np.empty((n, r_params))
        self._cap = max_std_K**2
        self._n_capped = n_capped

    def reset(self, variance: FloatArray) -> None:
        """P = diag(variance), W = 0: an error independent of the parameters."""
        self.p = np.diag(np.asarray(variance, dtype=np.float64))
        self.w[:] = 0.0

    def predict(self, f: FloatArray, dt_s: float, gl: FloatArray | None) -> None:
        """P <- F P F' + Q dt; W <- F W + ``gl`` (G L; None: W <- F W)."""
        np.matmul(f, self.p, out=self._tmp)
        np.matmul(self._tmp, f.T, out=self._p_next)
        self._p_next.flat[:: self.n + 1] += self.q_rate * dt_s
        self.p, self._p_next = self._p_next, self.p
        if self.w.shape[1]:
            np.matmul(f, self.w, out=self._w_tmp)
            if gl is not None:
                self._w_tmp += gl
            self.w, self._w_tmp = self._w_tmp, self.w

    def update(self, m: int, s: float) -> FloatArray:
        """The gain for node ``m`` with innovation variance ``s``; P and W updated with it."""
        h_p = self.p[m].copy()  # H P (H selects one row)
        gain: FloatArray = h_p / s
        self.p -= gain[:, None] * h_p[None, :]
        if self.w.shape[1]:
            self.w -= gain[:, None] * self.w[m][None, :]
        return gain

    def condition(self) -> None:
        """Symmetrise P (round-off keeps it symmetric only so long) and bound its stds."""
        p = 0.5 * (self.p + self.p.T)
        var = p.diagonal()
        if var[: self._n_capped].max() > self._cap:
            scale = np.sqrt(np.minimum(self._cap / np.maximum(var, 1e-300), 1.0))
            p = p * np.outer(scale, scale)
        self.p = p

    def variance(self, index: list[int]) -> FloatArray:
        """The total variance P_ii + |W_i|^2 of the states ``index``."""
        w = self.w[index]
        w *= w
        total: FloatArray = w.sum(axis=1)
        total += self.p.diagonal()[index]
        return total

    def noise_variance(self, index: list[int]) -> FloatArray:
        """P_ii alone: what the filter itself believes."""
        out: FloatArray = self.p.diagonal()[index].copy()
        return out
