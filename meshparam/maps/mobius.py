"""Möbius normalisation of sphere maps.

A Möbius transformation of the sphere keeps a map conformal, but the *discrete* angle
and area distortion of the chordal image triangles depends on which representative is
chosen: a map that crowds most of the surface into a small cap is discretised badly.
We pick the hyperbolic translation that moves the area-weighted barycentre of the image
to the origin (a discrete conformal barycentre, Douady-Earle style).
"""
from __future__ import annotations

import numpy as np

from ..geometry import corner_angles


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


#: Faces sampled (evenly spaced) by :func:`mobius_minimize_angles`: the mean on them is off the full mean, its
#: minimiser nearly not (docs/decisions.md D6, D14).
ANGLE_SAMPLE = 10000
#: Evaluations of the objective allowed to the Nelder-Mead search.
ANGLE_EVALUATIONS = 150


def mobius_minimize_angles(V: np.ndarray, F: np.ndarray, U: np.ndarray, *, sample: int = ANGLE_SAMPLE,
                           max_evaluations: int = ANGLE_EVALUATIONS) -> np.ndarray:
    """The Möbius map of the sphere map ``U`` whose chordal triangles have the least mean angle distortion.

    Every Möbius transformation keeps a conformal map conformal; the discrete angle distortion of the
    chordal triangles, the measure of Sec. 6, does depend on it. Starting from ``U`` (usually area
    balanced, :func:`mobius_balance`), a Nelder-Mead search over the translation ``c`` of
    :func:`ball_translation` minimises the mean ``|angle in U - angle in V|`` on ``sample`` evenly
    spaced faces; the result is kept only if it lowers the mean over all faces. Rotations change
    nothing, so three parameters suffice. Measured on bulldog_100k: 1.0246 -> 1.0231 deg, on the
    intrinsic Delaunay CEM 1.0205 -> 1.0193 deg, in 0.2-0.5 s.

    Parameters
    ----------
    V : (n, 3) float array
        Source vertices.
    F : (m, 3) int array
    U : (n, 3) float array on the unit sphere

    Returns
    -------
    (n, 3) float array on the unit sphere (``U`` itself when nothing better is found)
    """
    from scipy.optimize import minimize

    step = max(1, F.shape[0] // max(int(sample), 1))
    Fs = F[::step]
    used, Fl = np.unique(Fs, return_inverse=True)
    Fl = Fl.reshape(Fs.shape)
    Us = U[used]
    source = corner_angles(V[used], Fl)

    def objective(c):
        if c @ c >= 0.81:
            return np.inf
        return float(np.abs(corner_angles(ball_translation(Us, c), Fl) - source).mean())

    start = objective(np.zeros(3))
    res = minimize(objective, np.zeros(3), method="Nelder-Mead",
                   options={"maxfev": int(max_evaluations), "xatol": 1e-5, "fatol": 1e-9,
                            "initial_simplex": np.vstack([np.zeros(3), 0.02 * np.eye(3)])})
    if not (res.fun < start) or not res.x.any():
        return U
    Un = ball_translation(U, res.x)
    full = corner_angles(V, F)
    if np.abs(corner_angles(Un, F) - full).mean() < np.abs(corner_angles(U, F) - full).mean():
        return Un
    return U
