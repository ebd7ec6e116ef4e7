"""Möbius normalisation of sphere maps.

A Möbius transformation of the sphere keeps a map conformal, but the *discrete* angle
and area distortion of the chordal image triangles depends on which representative is
chosen: a map that crowds most of the surface into a small cap is discretised badly.
We pick the hyperbolic translation that moves the area-weighted barycentre of the image
to the origin (a discrete conformal barycentre, Douady-Earle style).
"""
from __future__ import annotations

import numpy as np


def ball_translation(U: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Möbius map of the unit sphere moving the point ``c`` of the open ball to the origin.

    On ``|x| = 1`` it reads ``(1 - |c|^2)(x - c) / |x - c|^2 - c``; it is orientation-preserving.
    """
    d = U - c
    out = (1.0 - c @ c) * d / np.einsum("ij,ij->i", d, d)[:, None] - c
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def mobius_balance(U: np.ndarray, F: np.ndarray, weights: np.ndarray, *, tol: float = 1e-9,
                   max_iterations: int = 30) -> np.ndarray:
    """Move the ``weights``-weighted barycentre of the face centroids of ``U`` to the origin.

    Solves ``c(t) = 0`` for the translation ``t`` of :func:`ball_translation` by Newton's
    method with a finite-difference Jacobian (3 x 3), damped to stay inside the ball.

    Parameters
    ----------
    U : (n, 3) float array on the unit sphere
    F : (m, 3) int array
    weights : (m,) float array
        Usually the source face areas.

    Returns
    -------
    (n, 3) float array on the unit sphere
    """
    w = weights / weights.sum()
    wv = np.bincount(F.reshape(-1), weights=np.repeat(w / 3.0, 3), minlength=U.shape[0])

    def bary(t):
        X = ball_translation(U, t) if t.any() else U
        return wv @ X

    t = np.zeros(3)
    c = bary(t)
    for _ in range(max_iterations):
        if np.linalg.norm(c) < tol:
            break
        eps = 1e-6
        J = np.column_stack([(bary(t + eps * e) - c) / eps for e in np.eye(3)])
        try:
            step = -np.linalg.solve(J, c)
        except np.linalg.LinAlgError:
            step = 0.5 * c
        lam = 1.0
        while lam > 1e-4:
            tn = t + lam * step
            if np.linalg.norm(tn) < 0.999:
                cn = bary(tn)
                if np.linalg.norm(cn) < np.linalg.norm(c):
                    break
            lam *= 0.5
        else:
            break
        t, c = tn, cn
    return ball_translation(U, t) if t.any() else U
