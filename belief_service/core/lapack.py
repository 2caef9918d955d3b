"""LAPACK's triangular solve on a factor that lives inside a larger buffer.

scipy's `solve_triangular` takes only a contiguous matrix (it copies any other), so a
factor grown in place in a buffer with room to spare (GrowingGP) would be copied at every
solve, or moved to a contiguous stride at every update. Here the same LAPACK routine scipy
calls (`dtrtrs` of scipy's own LAPACK, through scipy.linalg.cython_lapack) is called with
the buffer's leading dimension: the same arithmetic on the same numbers, so the same bits
(tests/test_crowd.py holds it against GP, which solves with scipy).
"""

from __future__ import annotations

import ctypes

import numpy as np
from scipy.linalg import cython_lapack

_INT_P = ctypes.POINTER(ctypes.c_int)
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)


# Prototypes of our own (setting argtypes on ctypes.pythonapi's would change them for all)
_capsule_name = ctypes.PYFUNCTYPE(ctypes.c_char_p, ctypes.py_object)(
    ("PyCapsule_GetName", ctypes.pythonapi))
_capsule_pointer = ctypes.PYFUNCTYPE(ctypes.c_void_p, ctypes.py_object, ctypes.c_char_p)(
    ("PyCapsule_GetPointer", ctypes.pythonapi))


def _lapack_function(name: str, *argtypes):
    """A function of scipy's LAPACK, from the capsule cython_lapack exports for it."""
    capsule = cython_lapack.__pyx_capi__[name]
    return ctypes.CFUNCTYPE(None, *argtypes)(_capsule_pointer(capsule, _capsule_name(capsule)))


# dtrtrs(uplo, trans, diag, n, nrhs, a, lda, b, ldb, info), Fortran conventions
_dtrtrs = _lapack_function("dtrtrs", ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p,
                           _INT_P, _INT_P, _DOUBLE_P, _INT_P, _DOUBLE_P, _INT_P, _INT_P)


def solve_lower_rows(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """L^-1 B for L square and lower triangular, its rows laid out with unit stride along a
    row and any stride between rows (a view into a larger buffer): what
    `solve_triangular(L, B, lower=True)` gives, without the copy.

    As scipy does for a row-major matrix, it solves with the transpose: LAPACK reads the
    rows as the columns of an upper triangle U = L^T and solves U^T x = B."""
    n = L.shape[0]
    if L.dtype != np.float64 or L.ndim != 2 or L.shape[1] != n or L.strides[1] != 8 \
            or L.strides[0] % 8:
        raise ValueError("L must be a square float64 matrix with row-major rows")
    B = np.asarray(B, dtype=np.float64)
    if B.shape[0] != n:
        raise ValueError(f"B has {B.shape[0]} rows, the factor {n}")
    x = np.array(B.reshape(n, -1), dtype=np.float64, order="F")  # overwritten by x
    if n == 0 or x.shape[1] == 0:
        return x.reshape(B.shape)
    info = ctypes.c_int(0)
    _dtrtrs(b"U", b"T", b"N", ctypes.byref(ctypes.c_int(n)), ctypes.byref(ctypes.c_int(x.shape[1])),
            L.ctypes.data_as(_DOUBLE_P), ctypes.byref(ctypes.c_int(L.strides[0] // 8)),
            x.ctypes.data_as(_DOUBLE_P), ctypes.byref(ctypes.c_int(n)), ctypes.byref(info))
    if info.value:
        raise np.linalg.LinAlgError(f"dtrtrs failed: info {info.value} (a zero on the "
                                    "factor's diagonal?)")
    return x.reshape(B.shape)
