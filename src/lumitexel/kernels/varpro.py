"""Variable-projection Gauss–Newton matrix of the PFA objective (§8.1, Eq. 13).

The principal function analysis minimizes a separable objective: with ``A_L(theta)``
the (3 |L|, m) matrix of the basis BRDFs' predictions for lumitexel ``L`` (column ``q``
the RGB samples of ``f_q u_z``) and ``y_L`` its samples,

    phi(theta) = sum_L  min_{t >= 0}  (A_L t - y_L)^T M (A_L t - y_L) / |L|

(Eq. 6 weighting ``M``).  The plain Gauss–Newton matrix of :class:`~lumitexel.kernels.
samples.Problem` treats the weights ``t_L`` as fixed: ``H = sum_L J_L^T M J_L / |L|``,
``J_L = (dA_L / dtheta) t_L``.  Variable projection (Golub & Pereyra 1973) eliminates the
weights; Kaufman's (1975) approximation of its Jacobian is ``J_K = P_perp J`` with
``P_perp = I - A_F G_F^-1 A_F^T M`` the M-orthogonal projector off the columns ``F`` of
the free (positive) weights, ``G_F = A_F^T M A_F``.  Its Gauss–Newton matrix is

    H_K = sum_L ( J_L^T M J_L - B_L^T G_F^-1 B_L ) / |L|,    B_L = A_F^T M J_L (|F|, P),

and the gradient is unchanged (``A_F^T M r = 0`` at the NNLS solution, so
``J_K^T M r = J^T M r``).  ``H_K`` couples the colour channels (the weights are shared
by them) even for ``s = 1``, where ``H`` does not.

:func:`kaufman_accumulate` computes ``chi``, ``g = J^T M e`` and ``H`` exactly as
:func:`~lumitexel.kernels.samples.accumulate` (mode 1) does and, in the same pass over
the samples, ``B_L`` and ``G_L`` as SIMD sums over each lumitexel's run of samples in a
batch (``|F| P`` more products per sample), then per lumitexel of a block the
correction ``(L^-1 B_F)^T (L^-1 B_F)`` (``L`` the Cholesky factor of ``G_F``; the
rows ``sqrt(1/|L|) L^-1 B_F`` of a block's lumitexels are stacked and their Gram matrix
taken once per block, :func:`gram_upper`), all in float64, block-wise
(:data:`~lumitexel.kernels.samples.BLOCK` lumitexels per ``prange`` iteration: the sums
do not depend on the number of threads).
:class:`KaufmanProblem` is a ``Problem`` whose ``evaluate(params, 1)`` returns ``H_K``.

numba's cache keys a kernel on its own file only: a change to the batch functions of
:mod:`lumitexel.kernels.samples` that these kernels inline needs this file touched too
(last: :func:`~lumitexel.kernels.samples.batch_channel` without a branch inside its
loops, 2026-12-24).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import FASTMATH
from .samples import (
    BATCH,
    BLOCK,
    Problem,
    batch_buffers,
    batch_channel,
    chunks,
    coupling,
    gather,
    symmetrize,
)

#: A lumitexel whose ``G_F`` has a Cholesky pivot below this times its largest diagonal
#: entry gets no correction (its free columns are numerically dependent).
PIVOT_MIN = 1e-12


@nb.njit(cache=True, fastmath=FASTMATH)
def batch_kaufman(params, blend, alpha, m, uz, dxy, zz, hm, obs, w, owner, bufs, jac, wjac,
                  predall, sums, mf, pred, me, hb, gb, bacc, gacc):  # fmt: skip
    """chi, ``g``, ``H`` of one batch (as ``samples.batch_sums``, mode 1) and the
    per-lumitexel ``B`` (``bacc`` (BLOCK, nb, P), unweighted) and ``G`` (``gacc``
    (BLOCK, nb, nb), upper triangle, unweighted) of the free basis BRDFs."""
    nbas = params.shape[0]
    pc = params.shape[2]
    p = 3 * pc
    ptot = nbas * p
    bb, lb, xx, vob, s1, s2 = bufs[0], bufs[1], bufs[2], bufs[3], bufs[4], bufs[5]
    for q in range(nbas):
        for c in range(3):
            batch_channel(params[q], c, m, uz, dxy, zz, hm, predall[q, c], jac, q * p + c * pc,
                          True, bb, lb, xx, vob, s1, s2)  # fmt: skip
    for c in range(3):
        for i in range(m):
            pred[c, i] = 0.0
    for q in range(nbas):
        for i in range(m):
            tq = blend[owner[i], q]
            pred[0, i] += tq * predall[q, 0, i]
            pred[1, i] += tq * predall[q, 1, i]
            pred[2, i] += tq * predall[q, 2, i]
        for r in range(q * p, (q + 1) * p):
            for i in range(m):
                jac[r, i] *= blend[owner[i], q]
        for i in range(m):
            sums[q, i] = predall[q, 0, i] + predall[q, 1, i] + predall[q, 2, i]
    chi = 0.0
    for i in range(m):
        e0 = pred[0, i] - obs[0, i]
        e1 = pred[1, i] - obs[1, i]
        e2 = pred[2, i] - obs[2, i]
        t = alpha * (e0 + e1 + e2)
        me[0, i] = e0 - t
        me[1, i] = e1 - t
        me[2, i] = e2 - t
        chi += w[i] * (e0 * me[0, i] + e1 * me[1, i] + e2 * me[2, i])
    for a in range(ptot):
        c = (a % p) // pc
        acc = 0.0
        for i in range(m):
            wj = w[i] * jac[a, i]
            wjac[a, i] = wj
            acc += wj * me[c, i]
        gb[a] += acc
    if alpha == 0.0:  # M = Id: entries of different channels vanish (samples.batch_sums)
        for a in range(ptot):
            ca = (a % p) // pc
            for q in range(a // p, nbas):
                lo = max(a, q * p + ca * pc)
                for b in range(lo, q * p + ca * pc + pc):
                    acc = 0.0
                    for i in range(m):
                        acc += wjac[a, i] * jac[b, i]
                    hb[a, b] += acc
    else:
        for a in range(ptot):
            for b in range(a, ptot):
                acc = 0.0
                for i in range(m):
                    acc += wjac[a, i] * jac[b, i]
                hb[a, b] += acc
    # run-wise per-lumitexel sums: G = A^T M A, B = A^T M J (J's rows of a basis BRDF
    # without weight are zero for that lumitexel: skipped, as are non-free columns)
    if alpha != 0.0:
        for q in range(nbas):
            for c in range(3):
                for i in range(m):
                    mf[q, c, i] = predall[q, c, i] - alpha * sums[q, i]
    mfa = predall if alpha == 0.0 else mf  # M f_q, per channel
    i0 = 0
    while i0 < m:
        o = owner[i0]
        i1 = i0 + 1
        while i1 < m and owner[i1] == o:
            i1 += 1
        if nbas == 4:  # the default basis size: four sums per pass over the run
            for q in range(4):
                if blend[o, q] <= 0.0:
                    continue
                g0 = 0.0
                g1 = 0.0
                g2 = 0.0
                g3 = 0.0
                for i in range(i0, i1):
                    f0 = predall[q, 0, i]
                    f1 = predall[q, 1, i]
                    f2 = predall[q, 2, i]
                    g0 += f0 * mfa[0, 0, i] + f1 * mfa[0, 1, i] + f2 * mfa[0, 2, i]
                    g1 += f0 * mfa[1, 0, i] + f1 * mfa[1, 1, i] + f2 * mfa[1, 2, i]
                    g2 += f0 * mfa[2, 0, i] + f1 * mfa[2, 1, i] + f2 * mfa[2, 2, i]
                    g3 += f0 * mfa[3, 0, i] + f1 * mfa[3, 1, i] + f2 * mfa[3, 2, i]
                gacc[o, q, 0] += g0
                gacc[o, q, 1] += g1
                gacc[o, q, 2] += g2
                gacc[o, q, 3] += g3
        for q in range(nbas):
            if blend[o, q] <= 0.0 or nbas == 4:
                continue
            for r in range(q, nbas):
                if blend[o, r] <= 0.0:
                    continue
                acc = 0.0
                for c in range(3):
                    for i in range(i0, i1):
                        acc += predall[q, c, i] * mfa[r, c, i]
                gacc[o, q, r] += acc
        for qb in range(nbas):
            if blend[o, qb] <= 0.0:
                continue
            for a in range(qb * p, (qb + 1) * p):
                c = (a % p) // pc
                a0 = 0.0
                a1 = 0.0
                a2 = 0.0
                a3 = 0.0
                if nbas == 4:  # (B's rows of non-free columns are never read)
                    for i in range(i0, i1):
                        j = jac[a, i]
                        a0 += mfa[0, c, i] * j
                        a1 += mfa[1, c, i] * j
                        a2 += mfa[2, c, i] * j
                        a3 += mfa[3, c, i] * j
                    bacc[o, 0, a] += a0
                    bacc[o, 1, a] += a1
                    bacc[o, 2, a] += a2
                    bacc[o, 3, a] += a3
                    continue
                for q in range(nbas):
                    if blend[o, q] <= 0.0:
                        continue
                    acc = 0.0
                    for i in range(i0, i1):
                        acc += mfa[q, c, i] * jac[a, i]
                    bacc[o, q, a] += acc
        i0 = i1
    return chi


@nb.njit(cache=True, fastmath=FASTMATH)
def lumitexel_correction(bq, gq, free, kf, wl, chol, y, zt, nz):
    """Write the ``kf`` rows ``sqrt(wl) L^-1 B_F`` of one lumitexel into the columns
    ``nz .. nz + kf - 1`` of ``zt`` (P, BLOCK nb): ``bq`` (nb, P) its ``B``, ``gq``
    (nb, nb) its ``G`` (upper triangle), ``free`` its first ``kf`` free columns, ``L``
    the Cholesky factor of ``G_F``.  Returns False (nothing written) when the
    factorization meets a pivot below :data:`PIVOT_MIN` times ``G_F``'s diagonal."""
    ptot = bq.shape[1]
    gmax = 0.0
    for u in range(kf):
        gmax = max(gmax, gq[free[u], free[u]])
    if not gmax > 0.0:
        return False
    for u in range(kf):  # Cholesky G_F = L L^T (lower triangle of chol)
        for v in range(u + 1):
            qu, qv = free[u], free[v]
            acc = gq[min(qu, qv), max(qu, qv)]
            for k in range(v):
                acc -= chol[u, k] * chol[v, k]
            if u == v:
                if acc <= PIVOT_MIN * gmax:
                    return False
                chol[u, u] = np.sqrt(acc)
            else:
                chol[u, v] = acc / chol[v, v]
    for u in range(kf):  # Y = L^-1 B_F (forward substitution)
        for a in range(ptot):
            acc = bq[free[u], a]
            for k in range(u):
                acc -= chol[u, k] * y[k, a]
            y[u, a] = acc / chol[u, u]
    sw = np.sqrt(wl)
    for u in range(kf):
        for a in range(ptot):
            zt[a, nz + u] = sw * y[u, a]
    return True


@nb.njit(cache=True, fastmath=FASTMATH)
def gram_upper(zt, nz, out):
    """``out[a, b] = sum_r zt[a, r] zt[b, r]`` over the first ``nz`` columns, ``b >= a``."""
    for a in range(zt.shape[0]):
        for b in range(a, zt.shape[0]):
            acc = 0.0
            for r in range(nz):
                acc += zt[a, r] * zt[b, r]
            out[a, b] = acc


@nb.njit(cache=True, parallel=True)
def kaufman_accumulate(offsets, normal, light, view, refl, lum, lum_w, params, blend, s, h, g,
                       hk, chi, skipped):  # fmt: skip
    """Per-block ``chi``, ``g`` (nblk, P), ``H`` (nblk, P, P, upper) and the Kaufman
    correction ``hk`` (nblk, P, P, upper: ``sum_L B_L^T G_F^-1 B_L / |L|``) of the
    lumitexels ``lum`` blended by ``blend`` (k, nb) over the stack ``params``
    (nb, 3, pc); ``skipped`` (nblk,) counts lumitexels without a correction."""
    nbas = params.shape[0]
    ptot = nbas * 3 * params.shape[2]
    nblocks = chi.shape[0]
    k = lum.shape[0]
    alpha = (1.0 - s) / 3.0
    for blk in nb.prange(nblocks):
        uz, dxy, zz, hm, obs, owner, bufs, pred = batch_buffers()
        w = np.empty(BATCH)
        predall = np.empty((nbas, 3, BATCH))
        sums = np.empty((nbas, BATCH))
        mf = np.empty((nbas, 3, BATCH)) if alpha != 0.0 else np.empty((nbas, 3, 1))
        jac = np.zeros((ptot, BATCH))
        wjac = np.empty((ptot, BATCH))
        me = np.empty((3, BATCH))
        hb = np.zeros((ptot, ptot))
        hkb = np.zeros((ptot, ptot))
        gb = np.zeros(ptot)
        bacc = np.zeros((BLOCK, nbas, ptot))
        gacc = np.zeros((BLOCK, nbas, nbas))
        chol = np.zeros((nbas, nbas))
        y = np.empty((nbas, ptot))
        free = np.empty(nbas, dtype=np.int64)
        zt = np.empty((ptot, BLOCK * nbas))
        cb = 0.0
        t = 0
        start = blk * BLOCK
        stop = min(start + BLOCK, k)
        bl = blend[start:stop]
        for ii in range(start, stop):
            l = lum[ii]
            for i in range(offsets[l], offsets[l + 1]):
                w[t] = lum_w[ii]
                owner[t] = ii - start
                t = gather(light, view, normal, refl, i, l, t, uz, dxy, zz, hm, obs)
                if t == BATCH or (i == offsets[l + 1] - 1 and ii == stop - 1):
                    cb += batch_kaufman(params, bl, alpha, t, uz, dxy, zz, hm, obs, w, owner,
                                        bufs, jac, wjac, predall, sums, mf, pred, me, hb, gb,
                                        bacc, gacc)  # fmt: skip
                    t = 0
        nskip = 0
        nz = 0
        for j in range(stop - start):
            kf = 0
            for q in range(nbas):
                if bl[j, q] > 0.0:
                    free[kf] = q
                    kf += 1
            if kf == 0:
                continue
            if lumitexel_correction(bacc[j], gacc[j], free, kf, lum_w[start + j], chol, y,
                                    zt, nz):  # fmt: skip
                nz += kf
            else:
                nskip += 1
        gram_upper(zt, nz, hkb)
        chi[blk] = cb
        skipped[blk] = nskip
        for a in range(ptot):
            g[blk, a] = gb[a]
            for b in range(a, ptot):
                h[blk, a, b] = hb[a, b]
                hk[blk, a, b] = hkb[a, b]


def kaufman_chunk_sums(offsets, normal, light, view, refl, lum, lum_w, params, blend, s):
    """One chunk's :func:`kaufman_accumulate`, summed over its blocks in order:
    ``(chi, h, g, hk, skipped)``."""
    p = params.shape[0] * 3 * params.shape[2]
    nblk = -(-lum.size // BLOCK)
    h, hk = np.zeros((nblk, p, p)), np.zeros((nblk, p, p))
    g, chi, skipped = np.zeros((nblk, p)), np.zeros(nblk), np.zeros(nblk, dtype=np.int64)
    kaufman_accumulate(offsets, normal, light, view, refl, lum, lum_w, params, blend, float(s),
                       h, g, hk, chi, skipped)  # fmt: skip
    return chi.sum(), h.sum(axis=0), g.sum(axis=0), hk.sum(axis=0), int(skipped.sum())


class KaufmanProblem(Problem):
    """A :class:`~lumitexel.kernels.samples.Problem` of a blended basis stack whose
    Gauss–Newton matrix (``evaluate(params, 1)``) is Kaufman's variable-projection
    ``H_K = H - sum_L B_L^T G_F^-1 B_L / |L|`` (module docstring) for the weights
    ``blend`` that must be the NNLS projection at ``params`` (the PFA re-projects every
    trial before it is evaluated).  ``chi`` and ``g`` are those of ``Problem``; modes 0
    and 2 and the relative weighting (``hetero``) are ``Problem``'s own.
    ``skipped`` holds the lumitexels of the last evaluation without a correction."""

    skipped = 0

    def evaluate(self, params, mode):
        if mode != 1 or self.hetero or self.blend.shape[1] == 0:
            return super().evaluate(params, mode)
        params, _, blend = self.arguments(params)
        lt = self.lt
        pc = params.shape[2]
        p = params.shape[0] * 3 * pc
        h_tot, hk_tot, g_tot = np.zeros((p, p)), np.zeros((p, p)), np.zeros(p)
        chi_tot, skipped = 0.0, 0
        for a, b in chunks(self.lum.size, self.chunk):
            chi, h, g, hk, sk = kaufman_chunk_sums(
                lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, self.lum[a:b],
                self.lum_w[a:b], params, blend[a:b], self.s,
            )  # fmt: skip
            chi_tot += chi
            h_tot += h
            g_tot += g
            hk_tot += hk
            skipped += sk
        self.skipped = skipped
        finite = np.isfinite(chi_tot) and np.all(np.isfinite(h_tot)) and np.all(np.isfinite(hk_tot))
        if not (finite and np.all(np.isfinite(g_tot))):
            return np.inf, g_tot, h_tot, None
        h_tot = symmetrize(h_tot) * coupling(params.shape[0], pc, self.s) - symmetrize(hk_tot)
        return chi_tot, g_tot, h_tot, None
