"""The last stage of CEM: the corner angles of the map brought to the mesh's own, fold-free.

The iteration (4.4) minimises the Dirichlet energy of a discrete harmonic map, which is conformal only
in the limit of fine meshes; the figure a conformal map is judged by is the corner-angle difference
(Sec. 6). This stage descends

    E(U) = 1 / (3 m) sum_corners (theta'_i - theta_i)^2,

``theta_i`` the angles of the mesh and ``theta'_i`` those of the image's flat triangles, by the
preconditioned L-BFGS of :mod:`meshparam.maps.lbfgs` in the sphere's radial chart. A trial step that
would fold a face (App. B.1) is first shortened at that face's vertices only
(:func:`meshparam.maps.gauss_newton.damp_until_valid`: faces at the edge of folding would otherwise bound every
step), and a step that still folds one is refused by the line search, so the map stays fold-free. The metric is the
graph Laplacian weighted by each face's inverse image area (the scale of its angles' curvature). The
descent stops on measured progress: once :data:`PROGRESS_WINDOW` iterations lower ``E`` by less than
:data:`PROGRESS_GAIN` of it.
"""
from __future__ import annotations

import numpy as np

from ..geometry import corner_angles, corner_edges, cross_columns, dot_columns, element_columns, face_areas
from ..progress import advance
from ..surface.bijectivity import face_dets
from .area_lbfgs import _laplacian, _Preconditioner, corner_incidence
from .gauss_newton import damp_until_valid, vertex_element_incidence
from .lbfgs import preconditioned_lbfgs, pull_back, retract

__all__ = ["angle_energy", "polish_angles"]

PROGRESS_WINDOW = 5
PROGRESS_GAIN = 0.01
#: Curvature pairs kept: the descent runs 5-35 iterations, and 10 pairs gave the same angles (bulldog_100k
#: 0.9569° against 0.9565°) for twice the memory (3n doubles a vector; 0.3 GB at 1.6M faces).
MEMORY = 5
#: Rounds of the local damping of one trial step (then the line search halves it): 30 and 400 gave the same angles
#: (cow_6k, knight_1k, max_planck_dec_11k), and a map whose every trial step folds (octopus_16k) costs half as much.
DAMP_ROUNDS = 30
#: A bound for safety only: the progress stop ends the descent first.
MAX_ITERATIONS = 2000


def angle_energy(U, Ft, theta, orientation, incidence, *, gradient=True):
    """``(E, grad E (n, 3))`` of the module docstring at ``U`` (on the sphere); ``(inf, None)`` where a face folds.

    ``Ft`` the faces transposed (3, m), ``theta`` (m, 3) the mesh's corner angles, ``incidence`` the
    :func:`~meshparam.maps.area_lbfgs.corner_incidence` of the faces.
    """
    p = element_columns(U, Ft)
    N = cross_columns(*corner_edges(p))
    if not np.all(orientation * dot_columns(N, p[0]) > 0):  # det(p0, p1, p2) from the edges (App. B.1)
        return np.inf, None
    twice_area = np.sqrt(dot_columns(N, N))
    # a[i] = p[i+1] - p[i]: the angle at corner i lies between a[i] and -a[i+2]
    a = [[p[(i + 1) % 3][x] - p[i][x] for x in range(3)] for i in range(3)]
    m = twice_area.size
    t0, t1 = (np.arctan2(twice_area, -dot_columns(a[i], a[(i + 2) % 3])) for i in range(2))
    d = [t0 - theta[:, 0], t1 - theta[:, 1], (np.pi - t0 - t1) - theta[:, 2]]  # the angles sum to pi
    E = float(sum(di @ di for di in d)) / (3 * m)
    if not gradient:
        return E, None
    # d theta_i / d p_{i+1} = -u_i, d theta_i / d p_{i+2} = -u_{i+2}, u_i = (nu x a_i) / |a_i|^2
    nu = [N[x] / twice_area for x in range(3)]
    u = []
    for i in range(3):
        c = cross_columns(nu, a[i])
        s = 1.0 / dot_columns(a[i], a[i])
        u.append([c[x] * s for x in range(3)])
    coef = [2.0 * di / (3 * m) for di in d]
    corner = np.empty((3 * m, 3))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        cj, ck = coef[i] - coef[j], coef[i] - coef[k]
        for x in range(3):
            corner[i * m:(i + 1) * m, x] = u[i][x] * cj + u[k][x] * ck
    return E, incidence @ corner


def polish_angles(V, F, U, *, orientation: float, max_iterations: int = MAX_ITERATIONS):
    """The fold-free sphere map ``U`` of the mesh ``(V, F)`` with its corner angles brought towards the mesh's.

    Returns
    -------
    (U, info)
        The map (fold-free, on the unit sphere) and ``{"iterations", "energy_before", "energy_after",
        "stopped"}``; ``U`` unchanged where a face of it folds already.
    """
    U = np.array(U, dtype=np.float64)
    F = np.asarray(F)
    Ft = np.ascontiguousarray(F.T)
    n = len(U)
    theta = corner_angles(V, F)
    incidence = corner_incidence(F, n)

    on_sphere = np.ones(n, dtype=bool)

    def fun(x):
        X, norm = retract(x.reshape(n, 3), on_sphere)
        E, G = angle_energy(X, Ft, theta, orientation, incidence)
        if G is None:
            return np.inf, None
        return E, pull_back(G, X, on_sphere, norm).ravel()

    precondition = _Preconditioner("supernodal")  # factored once
    precondition.update(_laplacian(F, n, 1.0 / np.maximum(face_areas(U, F), 1e-300) / len(F)))
    energies = []

    def progress(it, x, E):
        advance()
        energies.append(E)
        return len(energies) > PROGRESS_WINDOW and E > (1.0 - PROGRESS_GAIN) * energies[-1 - PROGRESS_WINDOW]

    checks = [(F, lambda P, E: orientation * face_dets(P, E), vertex_element_incidence(F, n))]

    def damp(x, step):
        # a step that folds a face is shortened at that face's vertices only (the sign of det(p0, p1, p2)
        # does not change as the rows are put back on the sphere)
        if np.all(orientation * face_dets((x + step).reshape(n, 3), F) > 0):
            return step
        D, _, _ = damp_until_valid(x.reshape(n, 3), step.reshape(n, 3), checks, max_rounds=DAMP_ROUNDS)
        return D.ravel()

    x, info = preconditioned_lbfgs(fun, U.ravel(), lambda v: precondition(v.reshape(n, 3)).ravel(), damp=damp,
                                   iterations=max_iterations, memory=MEMORY, rel_tolerance=0.0, callback=progress)
    info = {k: info[k] for k in ("iterations", "energy_before", "energy_after", "stopped")}
    if info["iterations"] == 0:
        return U, info
    return retract(x.reshape(n, 3), on_sphere)[0], info
