"""The per-lumitexel projection kernel (§8, Eq. 11–12): normal equations, then NNLS.

For every lumitexel the ``m x m`` normal equations ``G = A^T M A``, ``h = A^T M r`` of
its samples against the basis BRDFs are accumulated batch-wise
(:func:`~lumitexel.kernels.samples.batch_normal_eqs`: a SIMD sum over each lumitexel's
run of samples in the batch) and solved by the exact NNLS of
:mod:`lumitexel.kernels.nnls`, with the fallbacks described in
:mod:`lumitexel.projection`.  The Eq. 6 error it returns, ``t^T G t - 2 h^T t + r^T M r``
over the lumitexel's samples, is also the principal function analysis's objective term
(its trials are scored by it).

numba's cache keys a kernel on its own file only: a change to the batch functions of
:mod:`lumitexel.kernels.samples` that these kernels inline needs this file touched too
(or the ``__pycache__`` index files removed), or a stale compiled kernel is loaded.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .nnls import NEGLIGIBLE, drop_negligible, full_rank, nnls_work, solve_nonnegative
from .samples import BATCH, batch_buffers, batch_normal_eqs, gather, normal_eq_rows

#: Lumitexels per block of the projection kernel.
PBLOCK = 128
#: Status codes of the projection kernel.
OK, FEW_SAMPLES, RANK_DEFICIENT = 0, 1, 2


@nb.njit(cache=True)
def block_normal_eqs(offsets, normal, light, view, refl, lum, basis, alpha, start, stop):
    """Normal equations of the lumitexels ``lum[start:stop]`` (one block, at most
    :data:`PBLOCK`): ``G`` (PBLOCK, nb, nb, upper triangle) ``= A^T M A``, ``h``
    (PBLOCK, nb) ``= A^T M r`` and ``r^T M r`` (PBLOCK,), accumulated in SIMD batches
    (:func:`~lumitexel.kernels.samples.batch_normal_eqs`) in sample order."""
    nbas = basis.shape[0]
    uz, dxy, zz, hm, obs, owner, bufs, _pred = batch_buffers()
    predall = np.empty((nbas, 3, BATCH))
    sums = np.empty((nbas + 1, BATCH))
    prod = np.empty((normal_eq_rows(nbas), BATCH))
    gacc = np.zeros((PBLOCK, nbas, nbas))
    hacc = np.zeros((PBLOCK, nbas))
    racc = np.zeros(PBLOCK)
    t = 0
    for ii in range(start, stop):
        l = lum[ii]
        for i in range(offsets[l], offsets[l + 1]):
            owner[t] = ii - start
            t = gather(light, view, normal, refl, i, l, t, uz, dxy, zz, hm, obs)
            if t == BATCH or (i == offsets[l + 1] - 1 and ii == stop - 1):
                batch_normal_eqs(basis, alpha, t, uz, dxy, zz, hm, obs, owner, bufs, predall,
                                 sums, prod, gacc, hacc, racc)  # fmt: skip
                t = 0
    return gacc, hacc, racc


@nb.njit(cache=True, parallel=True)
def project_kernel(offsets, normal, light, view, refl, lum, basis, s, weights, err, status):
    """NNLS weights (k, nb), Eq. 6 error (k,) and status (k,) of lumitexels ``lum``."""
    alpha = (1.0 - s) / 3.0
    nbas = basis.shape[0]
    k = lum.shape[0]
    nblocks = (k + PBLOCK - 1) // PBLOCK
    for blk in nb.prange(nblocks):
        start = blk * PBLOCK
        stop = min(start + PBLOCK, k)
        gacc, hacc, racc = block_normal_eqs(offsets, normal, light, view, refl, lum, basis,
                                            alpha, start, stop)  # fmt: skip
        g = np.empty((nbas, nbas))
        chol = np.empty((nbas, nbas))
        invd = np.empty(nbas)
        ident = np.empty(nbas, dtype=np.int64)
        yv = np.empty(nbas)
        x = np.empty(nbas)
        work = nnls_work(nbas)
        for ii in range(start, stop):
            o = ii - start
            l = lum[ii]
            n_s = offsets[l + 1] - offsets[l]
            gmax = 0.0
            for q in range(nbas):
                for r in range(q, nbas):
                    g[q, r] = gacc[o, q, r]
                    g[r, q] = gacc[o, q, r]
                gmax = max(gmax, g[q, q])
            hv = hacc[o]
            st = OK
            tiny = drop_negligible(g, hv, NEGLIGIBLE * max(racc[o], 0.0))
            if n_s < nbas:
                st = FEW_SAMPLES
            elif tiny or not full_rank(g, chol, invd, ident):
                st = RANK_DEFICIENT
            elif not solve_nonnegative(g, hv, x, 1e-13 * math.sqrt(gmax * max(racc[o], 0.0)),
                                       chol, invd, ident, yv, work):  # fmt: skip
                st = RANK_DEFICIENT
            if st != OK:
                for q in range(nbas):
                    x[q] = 0.0
                if g[0, 0] > 0.0:
                    x[0] = max(hv[0] / g[0, 0], 0.0)
            e = racc[o]
            for q in range(nbas):
                e -= 2.0 * hv[q] * x[q]
                for r in range(nbas):
                    e += x[q] * g[q, r] * x[r]
            for q in range(nbas):
                weights[ii, q] = x[q]
            err[ii] = max(e, 0.0) / n_s
            status[ii] = st


@nb.njit(cache=True, parallel=True)
def normal_eqs_kernel(offsets, normal, light, view, refl, lum, basis, s, gout, hout, rout):
    """The projection's normal equations of lumitexels ``lum``, without solving them.

    ``gout`` (k, nb, nb) ``= A^T M A``, ``hout`` (k, nb) ``= A^T M r`` and ``rout`` (k,)
    ``= r^T M r``, accumulated exactly as :func:`project_kernel` does (same batches,
    same order), so ``E(t) = t^T G t - 2 h^T t + r^T M r`` is its Eq. 6 error.
    """
    alpha = (1.0 - s) / 3.0
    nbas = basis.shape[0]
    k = lum.shape[0]
    nblocks = (k + PBLOCK - 1) // PBLOCK
    for blk in nb.prange(nblocks):
        start = blk * PBLOCK
        stop = min(start + PBLOCK, k)
        gacc, hacc, racc = block_normal_eqs(offsets, normal, light, view, refl, lum, basis,
                                            alpha, start, stop)  # fmt: skip
        for ii in range(start, stop):
            o = ii - start
            for q in range(nbas):
                for r in range(q, nbas):
                    gout[ii, q, r] = gacc[o, q, r]
                    gout[ii, r, q] = gacc[o, q, r]
                hout[ii, q] = hacc[o, q]
            rout[ii] = racc[o]


@nb.njit(cache=True, parallel=True)
def spacing_kernel(offsets, normal, light, view, lum):
    """Per lumitexel ``lum[j]``: the median over its samples with light and view above
    the horizon of twice the angle from the sample's half vector to the nearest other
    one's (:func:`lumitexel.projection.sampling_spacing`); NaN with fewer than two such
    samples.  Returns (m,) float64."""
    m = lum.size
    out = np.full(m, np.nan)
    for j in nb.prange(m):
        l = lum[j]
        a, b = offsets[l], offsets[l + 1]
        if b - a < 2:
            continue
        nx, ny, nz = float(normal[l, 0]), float(normal[l, 1]), float(normal[l, 2])
        h = np.empty((b - a, 3))
        k = 0
        for i in range(a, b):
            ux, uy, uz = float(light[i, 0]), float(light[i, 1]), float(light[i, 2])
            vx, vy, vz = float(view[i, 0]), float(view[i, 1]), float(view[i, 2])
            if ux * nx + uy * ny + uz * nz > 0.0 and vx * nx + vy * ny + vz * nz > 0.0:
                hx, hy, hz = ux + vx, uy + vy, uz + vz
                r = max(math.sqrt(hx * hx + hy * hy + hz * hz), 1e-300)
                h[k, 0], h[k, 1], h[k, 2] = hx / r, hy / r, hz / r
                k += 1
        if k < 2:
            continue
        ang = np.empty(k)
        for p in range(k):
            best = -2.0
            for q in range(k):
                if q != p:
                    c = h[p, 0] * h[q, 0] + h[p, 1] * h[q, 1] + h[p, 2] * h[q, 2]
                    best = max(best, c)
            ang[p] = 2.0 * math.acos(min(max(best, -1.0), 1.0))
        ang.sort()
        mid = k // 2
        out[j] = ang[mid] if k % 2 else 0.5 * (ang[mid - 1] + ang[mid])
    return out
