"""L-BFGS on the conformal distortion of a sphere map, kept fold-free by the energy itself and its line search.

CEM's last resort (:func:`meshparam.spherical_conformal_map`): where the harmonic map folds faces that the
repair of App. B.2 cannot unfold (a vertex dragged far out, a needle: valid connectivity, awkward
geometry), the map starts again from the Tutte map (bijective in exact arithmetic) and descends

    E(U) = sum_t w_t MIPS_t,   MIPS_t = sum_i cot(theta_i) |e'_i|^2 / (2 s_t) = |J_t|_F^2 / det J_t >= 2,

with ``w_t`` the source face's area share, ``theta_i`` its angles, ``e'_i`` the image's edge opposite
corner ``i`` and ``s_t`` the image's signed area (projected on its centroid's direction, zero exactly where
the face folds, App. B.1). ``MIPS_t`` is 2 where face ``t`` is mapped conformally (a similarity; a little
more where the image's normal leans off its centroid's direction, 1e-4 on a level-2 icosphere), and it
grows without bound as ``s_t`` falls to zero, so the line search, which refuses any step that folds a
face, keeps the start's bijectivity. Vertices move in R^3 and are projected back onto the sphere; the
directions are preconditioned by a graph Laplacian weighted by ``w_t / |f(t)|`` (the curvature of each
face's term). It stops on measured progress (:data:`PROGRESS_GAIN` over :data:`PROGRESS_WINDOW`).
"""
from __future__ import annotations

import numpy as np

from ..geometry import cross_columns, face_areas
from ..progress import advance
from ..surface.laplacian import cotangents
from .area_lbfgs import _faces, _laplacian, _Preconditioner, corner_incidence
from .lbfgs import preconditioned_lbfgs

__all__ = ["mips_energy", "refine_conformal_lbfgs"]

PROGRESS_WINDOW = 50
PROGRESS_GAIN = 0.002
#: A bound for safety only: the progress stop ends the descent first.
MAX_ITERATIONS = 5000


def mips_energy(U, Ft, cot, w, orientation, incidence=None, *, gradient=True):
    """``(E, grad E (n, 3))`` of the module docstring; ``(inf, None)`` where a face folds.

    ``Ft`` the faces transposed (3, m), ``cot`` (m, 3) the source's cotangents, ``w`` (m,) the area shares.
    """
    p, n, _, c, m, q = _faces(U, Ft, orientation)
    if not np.all(q > 0):
        return np.inf, None
    s = 0.5 * q / m
    edges = []
    stretch = 0.0
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        e = [p[k][x] - p[j][x] for x in range(3)]
        edges.append(e)
        stretch = stretch + cot[:, i] * (e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
    E = float(w @ (stretch / (2.0 * s)))
    if not gradient:
        return E, None
    d_stretch = w / (2.0 * s)
    d_s = 0.5 * (-w * stretch / (2.0 * s * s))  # with the 1/2 of s = q / (2 m)
    coef_q = orientation * d_s / m
    coef_c = d_s * q / m ** 3
    mf = len(w)
    corner = np.zeros((3 * mf, 3))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        e = edges[i]
        cross_ec = cross_columns([-v for v in e], c)
        for x in range(3):
            corner[i * mf:(i + 1) * mf, x] += coef_q * (cross_ec[x] + n[x]) - coef_c * c[x]
            g = 2.0 * d_stretch * cot[:, i] * e[x]  # |e'_i|^2 with e'_i = p_k - p_j
            corner[k * mf:(k + 1) * mf, x] += g
            corner[j * mf:(j + 1) * mf, x] -= g
    if incidence is None:
        incidence = corner_incidence(Ft.T, len(U))
    return E, incidence @ corner


def refine_conformal_lbfgs(V, F, U, *, orientation: float, max_iterations: int = MAX_ITERATIONS):
    """The fold-free sphere map ``U`` of the surface ``(V, F)`` refined by L-BFGS on ``E`` (module docstring).

    Returns
    -------
    (U, info)
        The refined map (fold-free, on the unit sphere) and ``{"iterations", "energy_before",
        "energy_after"}``; ``U`` unchanged where a face of it folds already.
    """
    U = np.array(U, dtype=np.float64)
    F = np.asarray(F)
    Ft = np.ascontiguousarray(F.T)
    nv = len(U)
    areas = face_areas(V, F)
    w = areas / areas.sum()
    cot = cotangents(V, F)
    incidence = corner_incidence(F, nv)

    def fun(x):
        P = x.reshape(nv, 3)
        norm = np.linalg.norm(P, axis=1, keepdims=True)
        X = P / norm
        E, G = mips_energy(X, Ft, cot, w, orientation, incidence)
        if G is None:
            return np.inf, None
        G = (G - (G * X).sum(axis=1, keepdims=True) * X) / norm  # through the projection onto the sphere
        return E, G.ravel()

    image = face_areas(U, F)
    precondition = _Preconditioner()
    precondition.update(_laplacian(F, nv, w / np.maximum(image, 1e-300)))
    energies = []

    def progress(it, x, E):
        advance()
        energies.append(E)
        return len(energies) > PROGRESS_WINDOW and E > (1.0 - PROGRESS_GAIN) * energies[-1 - PROGRESS_WINDOW]

    x, info = preconditioned_lbfgs(fun, U.ravel().copy(), lambda v: precondition(v.reshape(nv, 3)).ravel(),
                                   iterations=max_iterations, rel_tolerance=0.0, callback=progress)
    X = x.reshape(nv, 3)
    X = X / np.linalg.norm(X, axis=1, keepdims=True)
    return X, {"iterations": info["iterations"], "energy_before": info["energy_before"],
               "energy_after": info["energy_after"]}
