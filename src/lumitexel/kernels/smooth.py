"""Spatially coherent projection weights: block Gauss–Seidel over a neighbour graph.

Minimizes, over non-negative weights ``t_L`` (one ``m``-vector per lumitexel),

    sum_L (t_L^T G_L t_L - 2 h_L^T t_L) + lam sum_{L~L'} |t_L - t_L'|^2
                                        + mu sum_L |t_L - p|^2

(each edge once; ``G_L``, ``h_L`` the projection's normal equations, ``p`` the prior
weight vector) by block coordinate descent: every lumitexel's block is the exact NNLS of
``(G_L + (lam deg_L + mu) I) t = h_L + lam sum_{L'~L} t_L' + mu p``.  The blocks are
swept colour by colour of a greedy graph colouring (:func:`greedy_colours`): no two
neighbours share a colour, so the blocks of one colour are independent.  The sweep runs
on one thread (a parallel region per colour and sweep cost more than the ~0.3 µs block
solves it would share out, 5 µs per block on a loaded machine), so the result is
deterministic and does not depend on the number of threads.  Each block step lowers
the (strictly convex where ``lam deg + mu > 0``) objective, so the sweeps converge to its
minimizer.  A lumitexel with
``lam deg_L + mu = 0`` keeps its start weights (the unregularized projection with its
fallbacks).

:func:`regularized_weights` is the uncoupled case with a general quadratic prior: every
lumitexel independently the exact NNLS of ``(G_L + R) t = h_L + b`` (``R`` an ``m x m``
positive semi-definite matrix, ``b`` an ``m``-vector shared by all lumitexels); with
``R = mu I``, ``b = mu p`` it equals one sweep of :func:`smooth_weights` without
neighbours.  Lumitexels are independent, so it runs in parallel and its result does not
depend on the thread count.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .nnls import full_rank, nnls_work, solve_nonnegative

__all__ = ["greedy_colours", "regularized_weights", "smooth_weights"]


@nb.njit(cache=True)
def greedy_colours(nbr_off, nbr_idx):
    """(n,) int64 colour of every node: the smallest not used by an earlier neighbour."""
    n = nbr_off.size - 1
    colour = np.full(n, -1, dtype=np.int64)
    mark = np.full(n + 1, -1, dtype=np.int64)
    for i in range(n):
        for e in range(nbr_off[i], nbr_off[i + 1]):
            c = colour[nbr_idx[e]]
            if c >= 0:
                mark[c] = i
        c = 0
        while mark[c] == i:
            c += 1
        colour[i] = c
    return colour


@nb.njit(cache=True)
def smooth_weights(g, h, t0, nbr_off, nbr_idx, order, colour_off, lam, mu, prior, sweeps, t):
    """``sweeps`` colour-ordered block Gauss–Seidel sweeps from ``t0``; result in ``t``.

    ``g`` (k, m, m), ``h`` (k, m): normal equations; ``nbr_off``/``nbr_idx``: symmetric
    CSR neighbour lists; ``order`` the nodes sorted by colour, ``colour_off`` the CSR
    offsets of the colours in ``order``; ``prior`` (m,).
    """
    k, m = h.shape
    for i in range(k):
        for q in range(m):
            t[i, q] = t0[i, q]
    ncol = colour_off.size - 1
    amat = np.empty((m, m))
    rhs = np.empty(m)
    chol = np.empty((m, m))
    invd = np.empty(m)
    ident = np.empty(m, dtype=np.int64)
    yv = np.empty(m)
    x = np.empty(m)
    work = nnls_work(m)
    if lam <= 0.0:
        sweeps = min(sweeps, 1)  # uncoupled blocks: one sweep is exact
    for _sweep in range(sweeps):
        for c in range(ncol):
            a, b = colour_off[c], colour_off[c + 1]
            for jj in range(a, b):
                i = order[jj]
                deg = nbr_off[i + 1] - nbr_off[i]
                reg = lam * deg + mu
                if reg <= 0.0:
                    continue
                for q in range(m):
                    acc = h[i, q] + mu * prior[q]
                    for e in range(nbr_off[i], nbr_off[i + 1]):
                        acc += lam * t[nbr_idx[e], q]
                    rhs[q] = acc
                    for r in range(m):
                        amat[q, r] = g[i, q, r]
                    amat[q, q] += reg
                rmax = 0.0
                for q in range(m):
                    rmax = max(rmax, abs(rhs[q]))
                ok = full_rank(amat, chol, invd, ident) and solve_nonnegative(
                    amat, rhs, x, 1e-14 * rmax, chol, invd, ident, yv, work
                )
                if ok:
                    for q in range(m):
                        t[i, q] = x[q]


@nb.njit(cache=True, parallel=True)
def regularized_weights(g, h, reg, rhs, t0, t):
    """Per lumitexel the NNLS of ``(g[i] + reg) t = h[i] + rhs`` into ``t[i]`` (``t0[i]``
    where that system is singular, as the unregularized projection's fallback).

    ``g`` (k, m, m), ``h`` (k, m), ``reg`` (m, m), ``rhs`` (m,), ``t0`` and ``t`` (k, m).
    """
    k, m = h.shape
    for i in nb.prange(k):
        amat = np.empty((m, m))
        b = np.empty(m)
        chol = np.empty((m, m))
        invd = np.empty(m)
        ident = np.empty(m, dtype=np.int64)
        yv = np.empty(m)
        x = np.empty(m)
        work = nnls_work(m)
        for q in range(m):
            b[q] = h[i, q] + rhs[q]
            for r in range(m):
                amat[q, r] = g[i, q, r] + reg[q, r]
        bmax = 0.0
        for q in range(m):
            bmax = max(bmax, abs(b[q]))
        ok = full_rank(amat, chol, invd, ident) and solve_nonnegative(
            amat, b, x, 1e-14 * bmax, chol, invd, ident, yv, work
        )
        for q in range(m):
            t[i, q] = x[q] if ok else t0[i, q]
