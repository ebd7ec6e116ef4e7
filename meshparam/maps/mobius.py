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


def _barycentre(U: np.ndarray, c: np.ndarray, wv: np.ndarray, jacobian: bool = False):
    """``wv @ ball_translation(U, c)`` and, optionally, its 3 x 3 Jacobian in ``c``.

    With ``d = x - c``, ``q = |d|^2``, ``s = 1 - |c|^2`` and ``M = s d / q - c``:
    ``dM/dc = -2 (d / q) c^T + s (2 d d^T / q - I) / q - I``.
    """
    d = U - c
    q = np.einsum("ij,ij->i", d, d)
    s = 1.0 - c @ c
    X = s * d / q[:, None] - c
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    b = wv @ X
    if not jacobian:
        return b, None
    wq = wv / q
    A = wq @ d
    B = (d * (wq / q)[:, None]).T @ d
    J = -2.0 * np.outer(A, c) + s * (2.0 * B - wq.sum() * np.eye(3)) - wv.sum() * np.eye(3)
    return b, J


def mobius_balance(U: np.ndarray, F: np.ndarray, weights: np.ndarray, *, tol: float = 1e-9,
                   max_iterations: int = 30) -> np.ndarray:
    """Move the ``weights``-weighted barycentre of the face centroids of ``U`` to the origin.

    Solves ``c(t) = 0`` for the translation ``t`` of :func:`ball_translation` by Newton's
    method with the analytic 3 x 3 Jacobian (:func:`_barycentre`), damped to stay inside the ball.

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

    t = np.zeros(3)
    c, J = _barycentre(U, t, wv, jacobian=True)
    for _ in range(max_iterations):
        if np.linalg.norm(c) < tol:
            break
        try:
            step = -np.linalg.solve(J, c)
        except np.linalg.LinAlgError:
            step = 0.5 * c
        lam = 1.0
        while lam > 1e-4:
            tn = t + lam * step
            if np.linalg.norm(tn) < 0.999:
                cn, Jn = _barycentre(U, tn, wv, jacobian=True)
                if np.linalg.norm(cn) < np.linalg.norm(c):
                    break
            lam *= 0.5
        else:
            break
        t, c, J = tn, cn, Jn
    return ball_translation(U, t) if t.any() else U
