"""Elementary functions rounded as the C library rounds them, on every CPU.

numpy chooses its loops for ``exp``, ``log``, ``power`` (``a ** b`` with b other than 2) and
other transcendental functions when it is imported, by the CPU it finds: where the CPU has
AVX-512 its own vectorised float64 loops run, which round differently from the C library
(on an AMD EPYC of family 26, ``np.exp`` differed in the last bit from ``math.exp`` on 4.7 %
of arguments, ``a ** 3`` on 2.8 %; with AVX-512 loops disabled, on none). numpy float64
scalars take the same loops. The homotopy paths are sensitive to round-off (bench/HISTORY.md,
ninth session), so those last bits moved the plans: there B.2 took 353 instead of 297
iterations to a plan in which one finger never stepped.

Everything the engine computes with numpy arrays that feeds IPOPT (initial guesses, warm
starts between homotopy stages, resamples onto a finer grid) takes these functions instead
(``**`` on a numpy float64 scalar already calls the C library's ``pow``). They call the C
library through ``math``, as CasADi's numeric evaluation does, so the paths do not depend on
numpy's choice of loops (tested with its dispatch disabled, tests/planning/test_libm.py).
``x ** 2`` is left to numpy: it squares, exactly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def _scalar(c_function: Any, numpy_function: Any) -> Any:
    """``c_function`` on floats, elementwise. Where ``math`` raises (an overflow, a log of
    0 or of a negative number) the element is numpy's: inf, -inf or nan, the same on every
    CPU."""

    def f(*args: float) -> float:
        try:
            return c_function(*args)
        except (OverflowError, ValueError):
            with np.errstate(all="ignore"):
                return float(numpy_function(*args))

    return np.frompyfunc(f, numpy_function.nin, 1)


_exp = _scalar(math.exp, np.exp)
_log = _scalar(math.log, np.log)
_pow = _scalar(math.pow, np.power)


def _float(out: Any) -> Any:
    """An object array (or a Python float, for scalar arguments) as float64 / float."""
    if isinstance(out, np.ndarray):
        return out.astype(float)
    return float(out)


def exp(x: Any) -> Any:
    """e**x elementwise (C library)."""
    return _float(_exp(np.asarray(x, dtype=float)))


def log(x: Any) -> Any:
    """Natural logarithm elementwise (C library)."""
    return _float(_log(np.asarray(x, dtype=float)))


def power(x: Any, y: Any) -> Any:
    """x**y elementwise with broadcasting (C library ``pow``)."""
    return _float(_pow(np.asarray(x, dtype=float), np.asarray(y, dtype=float)))
