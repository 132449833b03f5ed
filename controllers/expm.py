"""Matrix exponential, numpy only: scaling and squaring with the [13/13] Padé approximant.

Higham, "The scaling and squaring method for the matrix exponential revisited", SIAM J.
Matrix Anal. Appl. 26(4), 2005, Algorithm 2.3 with m = 13 always. The lower degrees of the
full algorithm only save flops; the discretisations here are computed once per time step
and cached, so the simpler fixed degree costs nothing that matters.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray

# Padé [13/13] coefficients b_0..b_13 (Higham 2005, Table 2.3 and eq. 2.9).
_B13 = (
    64764752532480000.0,
    32382376266240000.0,
    7771770303897600.0,
    1187353796428800.0,
    129060195264000.0,
    10559470521600.0,
    670442572800.0,
    33522128640.0,
    1323241920.0,
    40840800.0,
    960960.0,
    16380.0,
    182.0,
    1.0,
)
# Largest 1-norm for which the [13/13] approximant is accurate to double precision.
_THETA13 = 5.371920351148152


@functools.lru_cache(maxsize=16)
def _identity(n: int) -> NDArray[np.float64]:
    ident = np.eye(n)
    ident.setflags(write=False)
    return ident


def expm(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """exp(a) of a real square matrix.

    Raises ``ValueError`` for a matrix that is not square or not finite, and
    ``numpy.linalg.LinAlgError`` if the Padé denominator is singular (it is not for a finite matrix).
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"expm needs a square matrix, got shape {a.shape}")
    # The 1-norm (largest absolute column sum, np.linalg.norm(a, 1)'s own arithmetic); NaN or inf
    # anywhere makes it non-finite.
    norm1 = float(np.add.reduce(np.abs(a), axis=0).max())
    if not math.isfinite(norm1):
        raise ValueError("expm needs a finite matrix")
    n = a.shape[0]
    ident = _identity(n)
    squarings = max(0, math.ceil(math.log2(norm1 / _THETA13))) if norm1 > _THETA13 else 0
    x = a / (2.0**squarings)
    b = _B13
    x2 = x @ x
    x4 = x2 @ x2
    x6 = x4 @ x2
    u = x @ (x6 @ (b[13] * x6 + b[11] * x4 + b[9] * x2) + b[7] * x6 + b[5] * x4 + b[3] * x2 + b[1] * ident)
    v = x6 @ (b[12] * x6 + b[10] * x4 + b[8] * x2) + b[6] * x6 + b[4] * x4 + b[2] * x2 + b[0] * ident
    # (V - U)^-1 (V + U); V - U is well conditioned by construction (Higham 2005).
    r = np.asarray(np.linalg.solve(v - u, v + u), dtype=np.float64)
    for _ in range(squarings):
        r = np.asarray(r @ r, dtype=np.float64)
    return r
