"""Preconditioned L-BFGS with a line search that refuses non-finite energies, and the radial chart of
the unit sphere that lets boundary vertices glide on it: the optimizer of the ball map's refinement
(:mod:`.volume_lbfgs`), its untangling (:mod:`.untangle`) and CEM's fallback (:mod:`.angle_lbfgs`).
"""
from __future__ import annotations

import numpy as np

from ..progress import advance

__all__ = ["preconditioned_lbfgs", "two_loop", "retract", "pull_back", "ARMIJO"]

#: Sufficient-decrease constant of the backtracking line search.
ARMIJO = 1e-4


def retract(P: np.ndarray, on_sphere: np.ndarray):
    """``P`` with the rows ``on_sphere`` (a mask, row indices or a slice) put on the unit sphere
    (``x = p / |p|``), and their lengths."""
    Pb = P[on_sphere]
    norm = np.linalg.norm(Pb, axis=1, keepdims=True)
    X = P.copy()
    X[on_sphere] = Pb / norm
    return X, norm


def pull_back(G: np.ndarray, X: np.ndarray, on_sphere: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """A gradient in ``x`` as one in ``p`` on the retracted rows (``dx/dp = (I - x x^T) / |p|``), in place."""
    q, gb = X[on_sphere], G[on_sphere]
    G[on_sphere] = (gb - (gb * q).sum(axis=1, keepdims=True) * q) / norm
    return G


def two_loop(g, Kg, S, Y, KY, gamma: float):
    """``H g`` of the L-BFGS pairs ``(S, Y)`` (oldest first) with ``H0 = gamma K^-1``: the two-loop recursion with
    ``K^-1 g`` given and ``K^-1 y`` kept with each pair (``KY``), so no metric solve (arrays of any shape)."""
    q = g.copy()
    r = Kg.copy()
    alphas = []
    for s, y, ky in zip(reversed(S), reversed(Y), reversed(KY)):
        a = np.vdot(s, q) / np.vdot(y, s)
        alphas.append(a)
        q -= a * y
        r -= a * ky
    r *= gamma
    for (s, y), a in zip(zip(S, Y), reversed(alphas)):
        r += s * (a - np.vdot(y, r) / np.vdot(y, s))
    return r


def preconditioned_lbfgs(fun, x: np.ndarray, precond, *, iterations: int, memory: int = 10,
                         rel_tolerance: float = 1e-6, first_step: float = 1e-2, damp=None, callback=None,
                         refresh=None):
    """Minimise ``fun`` from the admissible ``x`` by L-BFGS in the metric ``precond`` (an SPD inverse).

    Parameters
    ----------
    fun : callable
        ``fun(x) -> (E, gradient)``, or ``(inf, None)`` where ``x`` is not admissible.
    x : (N,) float array
        Admissible start.
    precond : callable
        ``precond(v) -> K^-1 v`` for the flat (N,) vectors.
    iterations, memory : int
        Iteration cap and the number of kept pairs.
    rel_tolerance : float
        Stop when an iteration lowers ``E`` by less than this share of it.
    first_step : float
        Largest coordinate move of the first (unscaled) step.
    damp : callable, optional
        ``damp(x, step) -> step``: shortens a trial step locally, where ``x + step`` would not be
        admissible, before the line search tests it (the pair then holds the damped step).
    callback : callable, optional
        ``callback(iteration, x, E)`` after each iteration; a true return value stops the iterations.
    refresh : callable, optional
        ``refresh(iteration, x) -> precond or None``: a new metric for the iterations from ``x`` on (the
        kept ``K^-1 y`` are recomputed in it).

    Returns
    -------
    x : (N,) float array
    info : dict
        ``iterations``, ``energy_before``, ``energy_after``, ``stopped`` (why).

    Notes
    -----
    The two-loop recursion with ``H0 = gamma K^-1`` needs ``K^-1 q`` of the first loop's result
    ``q = g - sum a_i y_i``; with ``K^-1 g`` computed once per iteration and ``K^-1 y_i`` kept with
    each pair it is ``K^-1 g - sum a_i K^-1 y_i``: one metric solve per iteration.
    ``gamma = s^T y / y^T K^-1 y`` of the newest pair. A backtracking line search (Armijo) halves the
    step until it is admissible and decreases ``E``.
    """
    E, g = fun(x)
    info = {"iterations": 0, "energy_before": E, "energy_after": E, "stopped": "iterations"}
    if not np.isfinite(E):
        info["stopped"] = "inadmissible start"
        return x, info
    Kg = precond(g)
    S, Y, KY = [], [], []
    gamma = None
    for it in range(iterations):
        d = -two_loop(g, Kg, S, Y, KY, gamma if gamma is not None else first_step / max(np.abs(Kg).max(), 1e-300))
        slope = d @ g
        if not slope < 0:  # lost descent (rounding): restart from the preconditioned gradient
            S, Y, KY = [], [], []
            d = -Kg * (first_step / max(np.abs(Kg).max(), 1e-300))
            slope = d @ g
        t = 1.0
        while t > 1e-10:
            step = t * d
            decrease = t * slope
            if damp is not None:
                step = damp(x, step)
                decrease = step @ g
                if not decrease < 0:
                    t *= 0.5
                    continue
            xn = x + step
            En, gn = fun(xn)
            if np.isfinite(En) and En <= E + ARMIJO * decrease:
                break
            t *= 0.5
        else:
            info["stopped"] = "no admissible decrease"
            break
        Kgn = precond(gn)
        s, y = xn - x, gn - g
        sy = s @ y
        if sy > 0:
            ky = Kgn - Kg
            S.append(s)
            Y.append(y)
            KY.append(ky)
            gamma = sy / (y @ ky)
            if len(S) > memory:
                S.pop(0)
                Y.pop(0)
                KY.pop(0)
        gain = (E - En) / max(abs(E), 1e-300)
        x, E, g, Kg = xn, En, gn, Kgn
        info["iterations"] = it + 1
        advance()
        if refresh is not None:
            fresh = refresh(it + 1, x)
            if fresh is not None:
                precond = fresh
                Kg = precond(g)
                KY = [precond(y) for y in Y]
                if Y:
                    gamma = (S[-1] @ Y[-1]) / (Y[-1] @ KY[-1])
        if callback is not None and callback(it + 1, x, E):
            info["stopped"] = "callback"
            break
        if gain < rel_tolerance:
            info["stopped"] = "converged"
            break
    info["energy_after"] = E
    return x, info
