"""The linear algebra of the model step: small dense solves and the step operator.

`numpy.linalg.solve` spends about half of its time on a 13 x 13 system in its error-state
context manager. The step calls the gufunc underneath directly when this numpy has it (the
same LAPACK routine, no numerical difference); a singular matrix then gives NaN instead of an
exception, which propagates to the state (the service checks the state's bounds).

`StepOperator` advances dx/dt = -A x for the augmented x = [T; 1] by the trapezoidal rule.
A is a weighted sum of fixed patterns (rows already divided by the capacities):

    A = sum_k g_k G_k + sum_j s_j S_j

with the *conductance* patterns G_k acting on the temperatures (the 12 x 12 block) and the
*source* patterns S_j in the column of the constant (heat flows and boundary temperatures
times conductances). Writing K = (2/h) I + sum_k g_k G_k, one trapezoidal step is

    y = K^-1 (T0 - (h/2) sum_j s_j sigma_j),   T1 = (4/h) y - T0,   integral of T = 2 y,

linear in z = [T0; 1; s]. The operator builds one matrix Q(g, h) with out = Q z = [T1; 1;
F integral; c.T1; c.T0] (F: the caller's rows of boundary conductances, c: capacities), so a
step is one matrix-vector product once Q is known. Q depends on the conductance weights and
h only; it is kept for the last (dt, g) and reused when the next step has exactly the same
ones (engine off with the pumps standing, a steady operating point with the thermostat
still): the same floating-point values give the same Q, so a step's result never depends on
what was cached before it (bit for bit, see tests/model/test_step_operator.py).

When h * max_i A_ii > 1 the step is split into 2**s sub-steps composed by repeated squaring
of the one-sub-step propagator (Pade(1,1) scaling and squaring); every sub-step then keeps the
propagator non-negative with row sums at most one. This path builds its matrices each time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def _public_solve(a: FloatArray, b: FloatArray) -> FloatArray:
    try:
        return np.asarray(np.linalg.solve(a, b), dtype=np.float64)
    except np.linalg.LinAlgError:
        return np.full_like(b, np.nan)


def _find_fast_solve(name: str) -> Callable[[FloatArray, FloatArray], FloatArray]:
    try:
        from numpy.linalg import _umath_linalg

        gufunc = getattr(_umath_linalg, name)
        a = np.array([[2.0, 1.0], [1.0, 3.0]])
        b = np.eye(2) if name == "solve" else np.array([1.0, 2.0])
        with np.errstate(all="ignore"):
            ok = np.allclose(a @ gufunc(a, b), b)
    except (ImportError, AttributeError, TypeError, ValueError):
        return _public_solve
    if not ok:
        return _public_solve

    def fast(a: FloatArray, b: FloatArray) -> FloatArray:
        # A singular matrix gives NaN here instead of an exception; callers check.
        return gufunc(a, b)  # type: ignore[no-any-return]

    return fast


solve: Callable[[FloatArray, FloatArray], FloatArray] = _find_fast_solve("solve")
"""Solve A X = B for a matrix B."""
solve1: Callable[[FloatArray, FloatArray], FloatArray] = _find_fast_solve("solve1")
"""Solve A x = b for a vector b."""


class StepOperator:
    """Trapezoidal steps of dx/dt = -A x, x = [T; 1], A from weighted patterns (see module).

    conductance: (Pc, n+1, n+1) patterns, of which only the n x n block is used;
    source: (Ps, n+1, n+1) patterns, of which only rows :n of the last column are used;
    integral_rows: (R, n) functionals of the step's integral of T (e.g. boundary conductances);
    capacity: (n,) the stored energy is capacity . T.
    """

    def __init__(
        self,
        conductance: FloatArray,
        source: FloatArray,
        integral_rows: FloatArray,
        capacity: FloatArray,
    ) -> None:
        n = capacity.shape[0]
        n1 = n + 1
        if conductance.shape[1:] != (n1, n1) or source.shape[1:] != (n1, n1):
            raise ValueError(f"patterns must be ({n1}, {n1}) matrices")
        if np.any(conductance[:, n, :]) or np.any(source[:, n, :]):
            raise ValueError("patterns must leave the constant row of [T; 1] at zero")
        self._n = n
        self.n_conductance = conductance.shape[0]
        self.n_source = source.shape[0]
        self._rows = integral_rows.shape[0]
        g_block = conductance[:, :n, :n]
        diag = np.arange(n)
        # Per conductance weight: its pattern's n x n block flattened, then an upper bound of
        # its contribution to max_i A_ii; one extra leading pattern carries 2/h * I.
        stack = np.zeros((self.n_conductance + 1, n * n + 1))
        stack[0, : n * n] = np.eye(n).ravel()
        stack[1:, : n * n] = g_block.reshape(self.n_conductance, n * n)
        stack[1:, n * n] = np.abs(g_block[:, diag, diag]).max(axis=1, initial=0.0)
        self._stack = stack
        self._sigma = source[:, :n, n].T.copy()  # (n, Ps): the source columns
        self._aug_conductance = conductance.copy()
        self._aug_conductance[:, :, n] = 0.0
        self._aug_source = np.zeros_like(source)
        self._aug_source[:, :n, n] = source[:, :n, n]
        self._integral_rows = integral_rows.astype(np.float64)
        self._capacity = capacity.astype(np.float64)
        # out = Q z with z = [T0; 1; s]: rows [T1 (n); 1; integrals (R); c.T1; c.T0].
        m, cols = n1 + self._rows + 2, n1 + self.n_source
        d = np.zeros((m, cols))
        d[:n, :n] = -np.eye(n)
        d[n, n] = 1.0
        d[n1 + self._rows, :n] = -capacity
        d[n1 + self._rows + 1, :n] = capacity
        self._d = d
        self._per_h: dict[float, tuple[FloatArray, FloatArray]] = {}
        # The last Q with its key (dt, conductance weights), replaced as one tuple.
        self._last: tuple[float, list[float], FloatArray] = (math.nan, [], d)
        self.rebuilds = 0  # how often Q was built: a figure for the benchmark, not a result

    def _h_terms(self, h: float) -> tuple[FloatArray, FloatArray]:
        """G_h = [I | 0 | -(h/2) sigma] and the left factor L_h of Q = L_h K^-1 G_h + D."""
        terms = self._per_h.get(h)
        if terms is None:
            n, r = self._n, self._rows
            g = np.zeros((n, n + 1 + self.n_source))
            g[:, :n] = np.eye(n)
            g[:, n + 1 :] = -0.5 * h * self._sigma
            left = np.zeros((n + 1 + r + 2, n))
            left[:n] = (4.0 / h) * np.eye(n)
            left[n + 1 : n + 1 + r] = 2.0 * self._integral_rows
            left[n + 1 + r] = (4.0 / h) * self._capacity
            if len(self._per_h) >= 8:  # a live service's dt may jitter: keep a few
                self._per_h.clear()
            terms = self._per_h[h] = (g, left)
        return terms

    def step(
        self, temps: list[float], conductance_w: list[float], source_w: list[float], dt_s: float
    ) -> tuple[FloatArray, list[float], float, float, int]:
        """One step from the node temperatures `temps` (a list of n floats).

        Returns (x1 = [T1; 1], the integral rows' values [unit of F times K s], c.T1, c.T0,
        sub-steps). `conductance_w` must not be changed by the caller afterwards (it may be
        kept as the key of the reused Q).
        """
        last_dt, last_w, q = self._last
        if not (last_dt == dt_s and last_w == conductance_w):
            stack = np.dot(np.array([2.0 / dt_s, *conductance_w]), self._stack)
            nn = self._n * self._n
            rate = float(stack[nn])
            if rate * dt_s > 1.0:
                return self._squared(temps, conductance_w, source_w, dt_s, rate)
            k = stack[:nn].reshape(self._n, self._n)
            g, left = self._h_terms(dt_s)
            q = np.dot(left, solve(k, g))
            q += self._d
            self._last = (dt_s, conductance_w, q)
            self.rebuilds += 1
        out = np.dot(q, np.array([*temps, 1.0, *source_w]))
        n1 = self._n + 1
        tail = out[n1:].tolist()
        return out[:n1], tail[: self._rows], tail[-2], tail[-1], 1

    def _squared(
        self,
        temps: list[float],
        conductance_w: list[float],
        source_w: list[float],
        dt_s: float,
        rate: float,
    ) -> tuple[FloatArray, list[float], float, float, int]:
        n, n1 = self._n, self._n + 1
        g = np.asarray(conductance_w, dtype=np.float64)
        s = np.asarray(source_w, dtype=np.float64)
        a = np.tensordot(g, self._aug_conductance, 1) + np.tensordot(s, self._aug_source, 1)
        squarings = math.ceil(math.log2(rate * dt_s))  # rate: the bound of max_i A_ii
        h = dt_s / (1 << squarings)
        x0 = np.array([*temps, 1.0])
        mat = a + (2.0 / h) * np.eye(n1)
        eye = np.eye(n1)
        prop = (4.0 / h) * solve(mat, eye) - eye
        sums = eye
        for _ in range(squarings):
            sums = sums + prop @ sums
            prop = prop @ prop
        x1 = prop @ x0
        integral = h * (sums @ x0) + (0.5 * h) * (x1 - x0)
        values = (self._integral_rows @ integral[:n]).tolist()
        energy_1 = float(self._capacity @ x1[:n])
        return x1, values, energy_1, float(self._capacity @ x0[:n]), 1 << squarings


def as_pattern_stack(patterns: Sequence[FloatArray], n1: int) -> FloatArray:
    """Stack a list of (n1, n1) patterns into one array (an empty list gives (0, n1, n1))."""
    if not patterns:
        return np.zeros((0, n1, n1))
    return np.array(patterns, dtype=np.float64)
