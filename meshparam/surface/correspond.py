"""Point-to-point correspondence of two genus-0 surfaces through their sphere maps.

With bijective sphere maps ``U_A`` of A and ``U_B`` of B, any bijection ``g`` of the sphere gives a
bijection of the surfaces: the vertex ``v`` of A goes to the point of B at ``g(U_A[v])``
(:func:`meshparam.surface.resample.locate_on_sphere`). Two choices of ``g``:

- a rotation (:func:`align_rotation`): the one that best matches the two surfaces as functions on the
  sphere: ``min_R mean_p |x_A(p) - x_B(R p)|^2`` over icosphere samples ``p``, each surface centred and
  scaled to unit RMS radius first; the best of a quasi-uniform set of rotations, refined by Powell's
  method over the rotation vector;
- a Möbius transformation (:func:`landmark_mobius`) taking A's landmarks to B's on the sphere: exact
  for three pairs, the least-squares one (in the stereographic plane) for more.
"""
from __future__ import annotations

import numpy as np

from ..errors import MeshParamError
from .resample import icosphere, resample_surface

__all__ = ["align_rotation", "landmark_mobius", "correspond", "LandmarkError"]


class LandmarkError(MeshParamError):
    """Landmarks that define no Möbius alignment: too few, repeated, out of range (exit 2)."""

    exit_code = 2


def _rotvec_matrix(w):
    theta = float(np.linalg.norm(w))
    if theta < 1e-300:
        return np.eye(3)
    k = np.asarray(w, dtype=float) / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _normalised(X):
    X = X - X.mean(axis=0)
    return X / max(np.sqrt((X ** 2).sum(axis=1).mean()), 1e-300)


def _random_rotations(count: int, seed: int = 0):
    """``count`` rotations uniform on SO(3) (unit quaternions from a fixed seed), the identity first."""
    q = np.random.default_rng(seed).normal(size=(count, 4))
    q[0] = [1.0, 0.0, 0.0, 0.0]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], axis=1)


#: Starting rotations of :func:`align_rotation` (about 30 degrees apart), and how many are refined.
ROTATION_STARTS = 500
REFINED_STARTS = 2


def align_rotation(VA, FA, UA, VB, FB, UB, *, level: int = 4):
    """The rotation ``R`` of the sphere that best matches B's map to A's (see the module docstring).

    Every rotation of a fixed quasi-uniform set (:data:`ROTATION_STARTS`) is scored on 162 samples; the
    best :data:`REFINED_STARTS` are refined by Powell's method on 642, the best of those on the
    level-``level`` samples. Returns ``(R, rms)``: ``x_B(R p)`` matches ``x_A(p)``, and the RMS distance
    between the two normalised surfaces at the level-``level`` samples.
    """
    from scipy.optimize import minimize

    from .resample import SphereLocator

    locA, locB = SphereLocator(UA, FA), SphereLocator(UB, FB)
    levels = [2, 3, level]
    P = {lv: icosphere(lv)[0] for lv in levels}
    XA = {lv: _normalised(resample_surface(VA, FA, UA, P[lv], locator=locA)[0]) for lv in levels}

    def cost(R, lv):
        XB = _normalised(resample_surface(VB, FB, UB, P[lv] @ R.T, locator=locB)[0])
        return float(((XA[lv] - XB) ** 2).sum(axis=1).mean())

    starts = _random_rotations(ROTATION_STARTS)
    # all starts at once on the coarse samples: one location of every rotated sample
    Q = np.einsum("rij,pj->rpi", starts, P[2]).reshape(-1, 3)
    XB = resample_surface(VB, FB, UB, Q, locator=locB)[0].reshape(len(starts), len(P[2]), 3)
    XB = XB - XB.mean(axis=1, keepdims=True)
    XB /= np.sqrt((XB ** 2).sum(axis=2).mean(axis=1))[:, None, None]
    scores = ((XB - XA[2][None]) ** 2).sum(axis=2).mean(axis=1)

    def refine(R0, lv, xtol):
        res = minimize(lambda w: cost(_rotvec_matrix(w) @ R0, lv), np.zeros(3), method="Powell",
                       options={"xtol": xtol, "ftol": 1e-14, "maxfev": 600})
        return _rotvec_matrix(res.x) @ R0, res.fun

    # the best starts to about a degree on the middle samples, the best of them to 1e-7 on the finest
    refined = [refine(starts[i], 3, 1e-2) for i in np.argsort(scores)[:REFINED_STARTS]]
    R, _ = refine(min(refined, key=lambda r: r[1])[0], level, 1e-7)
    return R, float(np.sqrt(cost(R, level)))


def _stereo(P):
    """Stereographic projection from the north pole: unit vectors -> complex numbers (the pole -> inf)."""
    P = np.asarray(P, dtype=float)
    P = P / np.linalg.norm(P, axis=-1, keepdims=True)
    den = 1.0 - P[..., 2]
    pole = den <= 1e-15
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (P[..., 0] + 1j * P[..., 1]) / np.where(pole, 1.0, den)
    return np.where(pole, complex(np.inf, 0.0), z)


def _inverse_stereo(z):
    z = np.asarray(z, dtype=complex)
    r2 = np.abs(z) ** 2
    out = np.stack([2 * z.real, 2 * z.imag, r2 - 1.0], axis=-1) / (r2 + 1.0)[..., None]
    return np.where(np.isinf(z)[..., None], np.array([0.0, 0.0, 1.0]), out)


def landmark_mobius(sources, targets):
    """The Möbius transformation of the sphere taking the unit vectors ``sources`` (k, 3) to ``targets``.

    Three pairs determine it exactly; more give the least-squares solution of ``(c z + d) w = a z + b``
    in a plane where no landmark is at infinity. Returns ``(g, error)``: ``g`` maps (q, 3) unit vectors,
    ``error`` the largest angle (radians) between ``g(sources)`` and ``targets``.
    """
    S = np.asarray(sources, dtype=float)
    T = np.asarray(targets, dtype=float)
    if S.shape != T.shape or S.ndim != 2 or S.shape[1] != 3 or len(S) < 3:
        raise LandmarkError(f"landmarks: expected at least 3 pairs of points, got {S.shape} and {T.shape}")
    S = S / np.linalg.norm(S, axis=1, keepdims=True)
    T = T / np.linalg.norm(T, axis=1, keepdims=True)
    for X, side in ((S, "the first"), (T, "the second")):
        distinct = len(np.unique(np.round(X, 12), axis=0))
        if distinct != len(X):
            raise LandmarkError(f"landmarks: {len(X) - distinct} repeated points on {side} surface: a Möbius "
                                 "transformation is one-to-one, each landmark needs a point of its own")
    # planes whose poles are away from every landmark: rotate so that the pole is the direction
    # farthest from them
    def pole_rotation(X):
        cand = icosphere(2)[0]
        far = cand[np.argmin((cand @ X.T).max(axis=1))]
        v = np.cross(far, [0.0, 0.0, 1.0])
        s, c = np.linalg.norm(v), float(far[2])
        if s < 1e-12:
            return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
        K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
        ang = np.arctan2(s, c)
        return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K

    RS, RT = pole_rotation(S), pole_rotation(T)
    z, w = _stereo(S @ RS.T), _stereo(T @ RT.T)
    A = np.column_stack([z, np.ones_like(z), -w * z, -w])  # [a, b, c, d] . row = 0
    scale = np.abs(A).max(axis=0)
    _, _, Vh = np.linalg.svd(A / scale)
    a, b, c, d = Vh[-1].conj() / scale
    if abs(a * d - b * c) < 1e-14 * max(abs(a), abs(b), abs(c), abs(d)) ** 2:
        raise LandmarkError("landmarks: no Möbius transformation takes them onto each other (degenerate fit)")

    def g(P):
        zz = _stereo(np.asarray(P, dtype=float) @ RS.T)
        with np.errstate(divide="ignore", invalid="ignore"):
            ww = np.where(np.isinf(zz), a / c if c != 0 else np.inf, (a * zz + b) / (c * zz + d))
        return _inverse_stereo(ww) @ RT

    mapped = g(S)
    error = float(np.arctan2(np.linalg.norm(np.cross(mapped, T), axis=1), (mapped * T).sum(axis=1)).max())
    return g, error


def correspond(VA, FA, UA, VB, FB, UB, *, landmarks=None, level: int = 4) -> dict:
    """For every vertex of A, the point of B the sphere maps put there (see the module docstring).

    Parameters
    ----------
    VA, FA, UA, VB, FB, UB : arrays
        The two surfaces and their bijective sphere maps.
    landmarks : (k, 2) int array, optional
        Vertex pairs ``(i of A, j of B)``, at least 3: the Möbius transformation taking ``UA[i]`` to
        ``UB[j]`` aligns the maps; else the best rotation (:func:`align_rotation`).
    level : int
        Icosphere level of the rotation's samples.

    Returns
    -------
    dict
        ``face``, ``bary`` ((n_A,) and (n_A, 3): where on B each vertex of A lands), ``points`` (its
        position on B), ``alignment`` (``"rotation"`` or ``"mobius"``), ``rotation`` (3 x 3, or None),
        ``rms`` (rotation: the normalised shapes' RMS distance), ``landmark_error`` (Möbius: the largest
        angle on the sphere between a mapped landmark and its partner, and the largest distance on B).
    """
    UA = np.asarray(UA, dtype=float)
    out: dict = {"rotation": None, "rms": None, "landmark_error": None}
    if landmarks is not None:
        L = np.asarray(landmarks, dtype=np.int64)
        if L.ndim != 2 or L.shape[1] != 2 or len(L) < 3:
            raise LandmarkError(f"landmarks: expected (k >= 3, 2) vertex pairs, got shape {L.shape}")
        if L[:, 0].min() < 0 or L[:, 0].max() >= len(VA) or L[:, 1].min() < 0 or L[:, 1].max() >= len(VB):
            raise LandmarkError("landmarks: a vertex index is outside its surface")
        g, angle = landmark_mobius(UA[L[:, 0]], np.asarray(UB)[L[:, 1]])
        target = g(UA)
        out["alignment"] = "mobius"
    else:
        R, rms = align_rotation(VA, FA, UA, VB, FB, UB, level=level)
        target = UA @ R.T
        out.update(alignment="rotation", rotation=R, rms=rms)
    points, face, bary = resample_surface(VB, FB, UB, target)
    out.update(face=face, bary=bary, points=points)
    if landmarks is not None:
        dist = float(np.linalg.norm(points[L[:, 0]] - np.asarray(VB)[L[:, 1]], axis=1).max())
        out["landmark_error"] = {"sphere_angle_max_rad": angle, "distance_max": dist}
    return out
