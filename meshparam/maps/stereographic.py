"""Stereographic projection from the north pole and its inverse (eq. 4.5)."""
from __future__ import annotations

import numpy as np


def stereographic(U: np.ndarray) -> np.ndarray:
    """Project sphere points ``U`` (n, 3) to the complex plane: ``(x + i y) / (1 - z)``."""
    den = 1.0 - U[:, 2]
    den = np.where(np.abs(den) < 1e-300, 1e-300, den)
    return (U[:, 0] + 1j * U[:, 1]) / den


def inverse_stereographic(h: np.ndarray) -> np.ndarray:
    """Eq. (4.5): map complex ``h`` (n,) to the unit sphere, shape (n, 3).

    Large ``|h|`` (the north pole) are handled without overflow.
    """
    a2 = np.abs(h) ** 2
    U = np.empty((h.shape[0], 3))
    big = a2 > 1e150
    s = np.where(big, 1.0, a2 + 1.0)
    U[:, 0] = 2 * h.real / s
    U[:, 1] = 2 * h.imag / s
    U[:, 2] = (a2 - 1.0) / s
    if big.any():
        U[big] = [0.0, 0.0, 1.0]
    return U


def outer_set(h: np.ndarray, radius: float) -> np.ndarray:
    """The index set ``B = {i : |h_i| >= r}`` of (4.4) and (4.10), as a mask.

    Never fewer than three points: when everything lies inside the radius, the three outermost
    are kept fixed (an empty ``B`` would leave the closed-surface Laplacian singular).
    """
    fixed = np.abs(h) >= radius
    if fixed.sum() < 3:
        fixed[np.argsort(np.abs(h))[-3:]] = True
    return fixed


def inversion(h: np.ndarray) -> np.ndarray:
    """Inversion ``z -> 1 / conj(z)`` (= ``diag(|h|)^-2 h``), a reflection z -> -z of the sphere."""
    a2 = np.abs(h) ** 2
    return h / np.maximum(a2, 1e-300)
