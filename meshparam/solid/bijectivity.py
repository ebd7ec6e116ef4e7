"""Bijectivity check (App. B.3) and volume-distortion figures (eqs. 6.1, 6.2) of a ball map.

A map ``f`` is given, as everywhere in meshparam, by the image ``U`` of the vertices ``V`` (same rows),
piecewise affine on the tets ``T``.
"""
from __future__ import annotations

import numpy as np

from .laplacian import tet_volumes
from .validation import boundary_faces as _boundary_faces

__all__ = ["INVERTED_VOLUME_RTOL", "inverted_tet_mask", "inverted_tets", "tet_volume_metrics"]

#: A tet image counts as inverted when its signed volume is at most this fraction of the mean
#: ``|image volume|`` (so a vanishing image volume counts too).
INVERTED_VOLUME_RTOL = 1e-12

#: Percentiles of the normalised stretch factors reported by :func:`tet_volume_metrics`.
SIGMA_PERCENTILES = (1, 5, 50, 95, 99)


def inverted_tet_mask(U, T, *, V=None, rtol: float = INVERTED_VOLUME_RTOL) -> np.ndarray:
    """Boolean mask of the tets whose image is inverted or flat, shape (k,).

    Parameters
    ----------
    U : (n, 3) float array
        Image of the vertices.
    T : (k, 4) int array
        Tets, positively oriented (as :func:`meshparam.solid.validation.validate_tet_mesh` returns them).
    V : (n, 3) float array, optional
        Source vertices: when given, the orientation of each image is compared with that of its
        source tet instead of with +1.
    rtol : float
        Relative tolerance, see :data:`INVERTED_VOLUME_RTOL`.

    Notes
    -----
    App. B.3 counts a tet as overlapped when ``n_k . (c_k - t) <= 0`` for one of its four faces
    (outward normal ``n_k``, face centre ``c_k``, tet centre ``t``). For the unnormalised outward
    normal each of the four products equals ``3/2`` times the signed volume, so the test is the sign
    of the image's signed volume; non-finite image volumes count as inverted.
    """
    T = np.asarray(T, dtype=np.int64)
    vol = tet_volumes(U, T)
    if V is not None:
        vol = vol * np.sign(tet_volumes(V, T))
    finite = np.isfinite(vol)
    scale = np.abs(vol[finite]).mean() if finite.any() else 0.0
    return ~finite | (vol <= rtol * scale)


def inverted_tets(U, T, *, V=None, rtol: float = INVERTED_VOLUME_RTOL) -> int:
    """Number of tets whose image orientation flips or whose image volume vanishes (App. B.3).

    See :func:`inverted_tet_mask` for the parameters. Zero for a bijective (orientation-preserving)
    piecewise affine map.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]); T = np.array([[0, 1, 2, 3]])
    >>> inverted_tets(V, T), inverted_tets(V * [1, 1, -1], T)
    (0, 1)
    """
    return int(inverted_tet_mask(U, T, V=V, rtol=rtol).sum())


def tet_volume_metrics(V, T, U, *, rtol: float = INVERTED_VOLUME_RTOL, boundary_faces=None) -> dict:
    """Volume-distortion figures of the map ``V -> U`` (DESIGN.md section 4), as a JSON-ready dict.

    Parameters
    ----------
    V : (n, 3) float array
        Source vertices.
    T : (k, 4) int array
        Positively oriented tets.
    U : (n, 3) float array
        Image of the vertices (e.g. in the unit ball).
    rtol : float
        See :data:`INVERTED_VOLUME_RTOL`.
    boundary_faces : (kb, 3) int array, optional
        The boundary triangles, if already known (else computed from ``T``).

    Returns
    -------
    dict
        ``n_tets``; ``volume`` and ``image_volume`` (sums of ``|tau|`` and ``|f(tau)|``);
        ``total_volume_distortion`` (6.1); ``volume_ratio_mean``, ``volume_ratio_sd`` of the local
        volume ratio (6.2) over the vertices used by a tet; ``sigma_min``, ``sigma_max``,
        ``sigma_mean``, ``sigma_sd`` and ``sigma_p1``, ``sigma_p5``, ``sigma_p50``, ``sigma_p95``,
        ``sigma_p99`` of the normalised stretch factors
        ``sigma(tau) = (|tau| / |M|) / (|f(tau)| / |f(M)|)`` (4.16; ``inf`` for a flat image);
        ``inverted_tets`` (App. B.3), ``bijective_percent`` (``100 (k - inverted) / k``);
        ``boundary_radius_error_max`` (``max | |U_v| - 1 |`` over the boundary vertices).

    Notes
    -----
    The volumes in (6.1), (6.2) and ``sigma`` are unsigned (``|f(tau)|``), as in the paper; an
    inverted tet is counted by ``inverted_tets``, not hidden. For the identity every distortion is
    0, every ratio and ``sigma`` is 1.
    """
    V = np.asarray(V, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    T = np.asarray(T, dtype=np.int64)
    k = len(T)
    n = len(V)
    vs = np.abs(tet_volumes(V, T))
    vf = np.abs(tet_volumes(U, T))
    M, fM = float(vs.sum()), float(vf.sum())
    # vertex sums over the neighbouring tets N(v)
    Ns = np.bincount(T.ravel(), weights=np.repeat(vs, 4), minlength=n)
    Nf = np.bincount(T.ravel(), weights=np.repeat(vf, 4), minlength=n)
    used = np.bincount(T.ravel(), minlength=n) > 0
    a, b = Ns[used] / M, Nf[used] / fM
    distortion = 0.25 * float(np.abs(a - b).sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = a / b
        sigma = (vs / M) / (vf / fM)
    sigma = np.where(np.isnan(sigma), np.inf, sigma)
    fin = np.isfinite(ratio)
    inv = inverted_tets(U, T, V=V, rtol=rtol)
    bv = np.unique(_boundary_faces(T) if boundary_faces is None else boundary_faces)
    radius_err = float(np.abs(np.linalg.norm(U[bv], axis=1) - 1.0).max()) if bv.size else 0.0
    out = {
        "n_tets": k,
        "volume": M,
        "image_volume": fM,
        "total_volume_distortion": distortion,
        "volume_ratio_mean": float(ratio[fin].mean()) if fin.any() else float("nan"),
        "volume_ratio_sd": float(ratio[fin].std()) if fin.any() else float("nan"),
        "sigma_min": float(sigma.min()),
        "sigma_max": float(sigma.max()),
        "sigma_mean": float(sigma.mean()),
        "sigma_sd": float(sigma.std()) if np.isfinite(sigma).all() else float("inf"),
    }
    for p, q in zip(SIGMA_PERCENTILES, np.percentile(sigma, SIGMA_PERCENTILES)):
        out[f"sigma_p{p}"] = float(q)
    out["inverted_tets"] = inv
    out["bijective_percent"] = 100.0 * (k - inv) / k if k else 100.0
    out["boundary_radius_error_max"] = radius_err
    return out
