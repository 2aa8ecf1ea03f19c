"""Small dense solves on the real-time path.

`numpy.linalg.solve` spends about half of its time on a 13 x 13 system in its error-state
context manager. The model step calls the gufunc underneath directly when this numpy has it
(the same LAPACK routine, no numerical difference) and checks the result for finiteness
itself; otherwise it falls back to the public function.
"""

from __future__ import annotations

from collections.abc import Callable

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
