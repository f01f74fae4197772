"""Batched per-sample machinery shared by the fitting, projection and evaluation stages.

Every kernel here walks the samples of a list of lumitexels ``lum`` (indices into a
:class:`~lumitexel.lumitexels.LumitexelSet`) in fixed blocks of :data:`BLOCK`
lumitexels, one ``prange`` iteration per block, so that the floating-point sums do not
depend on the number of threads.  Inside a block the samples are gathered into batches
of :data:`BATCH` (:func:`gather`) so that the Lafortune model (:func:`batch_channel`,
with the vectorizable ``exp``/``log`` of :mod:`lumitexel.kernels.vecmath`) runs in SIMD
lanes.  The Python side walks chunks of :data:`CHUNK` lumitexels (:func:`chunks`), so
memory stays flat in the number of samples.

Normal equations of the Eq. 6 objective (:func:`accumulate`, :class:`Problem`): with
``e = pred - obs`` the RGB residual of a sample, ``ybar = mean(e)``, ``I = 3 ybar^2``
(intensity) and ``D = |e - ybar|^2`` (colour), ``s I + D = e^T M e`` with the fixed
matrix ``M = Id - (1 - s)/3 * 1 1^T``, an ordinary weighted least-squares problem.
``J^T M J`` and ``J^T M e`` are accumulated per block and summed over the chunks in
Python, so partial sums from several machines could simply be added.  Per sample only
the ``P x P`` outer product ``j j^T`` is accumulated: the channel coupling of ``M``
depends on the channel pair alone and is applied once after the loop (:func:`coupling`).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..brdf.lafortune import channel_predict, geometry
from ..constants import tol
from ..errors import InputError
from ..lumitexels import LumitexelSet
from . import FASTMATH
from .vecmath import vexp, vlog

#: Lumitexels per kernel block: fixed so that float sums are independent of threads.
BLOCK = 128
#: Samples per SIMD batch inside a block.
BATCH = 512
#: Lobe bases below this count as zero (keeps ``log`` on normal numbers).
B_MIN = 1e-300
#: Upper clamp of the lobe exponent ``(N - 1) log b`` (no overflow to inf).
EXP_MAX = tol.exp_max
#: Lumitexels per Python-level chunk (memory of the per-block partial sums).
CHUNK = 1 << 16


@nb.njit(cache=True, inline="always")
def batch_buffers():
    """Per-thread batch arrays: uz, dxy, zz, horizon mask, obs, owner, work, pred."""
    return (
        np.empty(BATCH),
        np.empty(BATCH),
        np.empty(BATCH),
        np.empty(BATCH),
        np.empty((3, BATCH)),
        np.empty(BATCH, dtype=np.int64),
        np.empty((6, BATCH)),
        np.empty((3, BATCH)),
    )


@nb.njit(cache=True, inline="always")
def gather(light, view, normal, refl, i, l, t, uz, dxy, zz, hm, obs):
    """Put sample ``i`` of lumitexel ``l`` into batch slot ``t``; returns ``t + 1``."""
    a_z, b_z, ab = geometry(light, view, normal, i, l)
    uz[t] = a_z
    zz[t] = a_z * b_z
    dxy[t] = ab - a_z * b_z
    hm[t] = 1.0 if (a_z > 0.0 and b_z > 0.0) else 0.0
    for c in range(3):
        obs[c, t] = refl[i, c]
    return t + 1


@nb.njit(cache=True, fastmath=FASTMATH, inline="always")
def _run_sum(row, i0, i1):
    """``sum(row[i0:i1])`` (a SIMD reduction)."""
    acc = 0.0
    for i in range(i0, i1):
        acc += row[i]
    return acc


@nb.njit(cache=True, fastmath=FASTMATH)
def batch_channel(params, c, m, uz, dxy, zz, hm, pred, jac, row0, want_j, bb, lb, xx, vob, s1, s2):
    """Predicted samples ``f u_z`` of channel ``c`` for a batch; optionally d/dparams[c].

    Vectorized over the batch: the lobe powers use :mod:`lumitexel.kernels.vecmath`.
    ``b^N`` is computed as ``b^(N-1) b`` so that ``dl/dCx = N b^(N-1) dxy`` needs no
    division.  Rows ``row0 .. row0 + pc - 1`` of ``jac`` receive the derivatives.
    Each loop has no branch on ``want_j`` inside it (a loop-invariant test in the loop
    body cost a third of the time: 3.2 against 2.3 ns per sample and lobe).  ``s2``
    holds the lobe's mask (1 where its base ``b`` is above :data:`B_MIN`, else 0).
    """
    rho = params[c, 0]
    nl = (params.shape[1] - 1) // 3
    for i in range(m):
        pred[i] = rho
    if want_j:
        for i in range(m):
            jac[row0, i] = uz[i] * hm[i]
    for k in range(nl):
        cx = params[c, 1 + 3 * k]
        cz = params[c, 2 + 3 * k]
        ne = params[c, 3 + 3 * k]
        for i in range(m):
            b = cx * dxy[i] + cz * zz[i]
            ok = b > B_MIN
            bb[i] = b if ok else 1.0
            s2[i] = 1.0 if ok else 0.0
        vlog(bb, lb, s1, xx, m)
        nm1 = ne - 1.0
        for i in range(m):
            xx[i] = min(nm1 * lb[i], EXP_MAX)
        vexp(xx, vob, s1, m)
        if want_j:
            jx, jz, jn = jac[row0 + 1 + 3 * k], jac[row0 + 2 + 3 * k], jac[row0 + 3 + 3 * k]
            for i in range(m):
                v1 = vob[i] * s2[i]  # b^(N-1), 0 where the lobe is off
                val = v1 * bb[i]
                pred[i] += val
                t = uz[i] * hm[i]
                jx[i] = ne * v1 * dxy[i] * t
                jz[i] = ne * v1 * zz[i] * t
                jn[i] = val * lb[i] * t
        else:
            for i in range(m):
                pred[i] += vob[i] * s2[i] * bb[i]
    for i in range(m):
        pred[i] *= uz[i] * hm[i]


@nb.njit(cache=True, fastmath=FASTMATH)
def batch_blend(params, blend, owner, m, uz, dxy, zz, hm, pred, predq, tq, jac, want_j, bufs):
    """``pred = sum_q t_q f~_q`` over the basis stack ``params`` (nb, 3, pc).

    ``t_q`` is ``blend[owner, q]`` (one weight per lumitexel and basis BRDF; an empty
    ``blend`` means one BRDF with weight 1); with ``want_j`` the rows
    ``q p .. (q + 1) p - 1`` of ``jac`` get ``t_q d f~_q / d params_q``.
    """
    nbas = params.shape[0]
    p = 3 * params.shape[2]
    pc = params.shape[2]
    bb, lb, xx, vob, s1, s2 = bufs[0], bufs[1], bufs[2], bufs[3], bufs[4], bufs[5]
    if blend.shape[0] == 0:  # a single BRDF with weight 1
        for c in range(3):
            batch_channel(params[0], c, m, uz, dxy, zz, hm, pred[c], jac, c * pc, want_j,
                          bb, lb, xx, vob, s1, s2)  # fmt: skip
        return
    for c in range(3):
        for i in range(m):
            pred[c, i] = 0.0
    for q in range(nbas):
        pq = params[q]
        for c in range(3):
            batch_channel(pq, c, m, uz, dxy, zz, hm, predq[c], jac, q * p + c * pc, want_j,
                          bb, lb, xx, vob, s1, s2)  # fmt: skip
        for i in range(m):
            tq[i] = blend[owner[i], q]
        for c in range(3):
            for i in range(m):
                pred[c, i] += tq[i] * predq[c, i]
        if want_j:
            for r in range(q * p, (q + 1) * p):
                for i in range(m):
                    jac[r, i] *= tq[i]


@nb.njit(cache=True, fastmath=FASTMATH)
def gram_tiled(wjac, jac, rows, n, m, hb):
    """``hb[a, b] += sum_i wjac[a, i] jac[b, i]`` for ``a = rows[x]``, ``b = rows[y]``,
    ``y >= x`` (``rows`` ascending, its first ``n`` entries), over the batch's ``m``
    samples.

    In tiles of 4 x 4 rows: 16 sums per pass over the samples, each row loaded once per
    tile, instead of one dot product (two loads per multiply-add) per entry.  A diagonal
    tile also adds its entries below the diagonal (``y < x``), which no caller reads.
    """
    n4 = n - n % 4
    for x in range(0, n4, 4):
        a0, a1, a2, a3 = rows[x], rows[x + 1], rows[x + 2], rows[x + 3]
        for y in range(x, n4, 4):
            b0, b1, b2, b3 = rows[y], rows[y + 1], rows[y + 2], rows[y + 3]
            s00 = s01 = s02 = s03 = s10 = s11 = s12 = s13 = 0.0
            s20 = s21 = s22 = s23 = s30 = s31 = s32 = s33 = 0.0
            for i in range(m):
                u0, u1, u2, u3 = wjac[a0, i], wjac[a1, i], wjac[a2, i], wjac[a3, i]
                v0, v1, v2, v3 = jac[b0, i], jac[b1, i], jac[b2, i], jac[b3, i]
                s00 += u0 * v0
                s01 += u0 * v1
                s02 += u0 * v2
                s03 += u0 * v3
                s10 += u1 * v0
                s11 += u1 * v1
                s12 += u1 * v2
                s13 += u1 * v3
                s20 += u2 * v0
                s21 += u2 * v1
                s22 += u2 * v2
                s23 += u2 * v3
                s30 += u3 * v0
                s31 += u3 * v1
                s32 += u3 * v2
                s33 += u3 * v3
            hb[a0, b0] += s00
            hb[a0, b1] += s01
            hb[a0, b2] += s02
            hb[a0, b3] += s03
            hb[a1, b0] += s10
            hb[a1, b1] += s11
            hb[a1, b2] += s12
            hb[a1, b3] += s13
            hb[a2, b0] += s20
            hb[a2, b1] += s21
            hb[a2, b2] += s22
            hb[a2, b3] += s23
            hb[a3, b0] += s30
            hb[a3, b1] += s31
            hb[a3, b2] += s32
            hb[a3, b3] += s33
    for x in range(n):  # the pairs with a row past the last whole tile
        a = rows[x]
        for y in range(max(x, n4), n):
            b = rows[y]
            acc = 0.0
            for i in range(m):
                acc += wjac[a, i] * jac[b, i]
            hb[a, b] += acc


@nb.njit(cache=True, fastmath=FASTMATH)
def batch_sums(params, blend, hetero, wparams, floor, alpha, mode, m, uz, dxy, zz, hm, obs, w,
               owner, bufs, jac, wjac, pred, predq, tq, me, hb, gb, glb, rows):  # fmt: skip
    """chi, g, h (and per-lumitexel gradients) of one batch of ``m`` samples."""
    pc = params.shape[2]
    p = 3 * pc
    ptot = params.shape[0] * p
    if hetero:
        batch_blend(wparams, blend, owner, m, uz, dxy, zz, hm, pred, predq, tq, jac, False, bufs)
        for i in range(m):
            ym = max((pred[0, i] + pred[1, i] + pred[2, i]) / 3.0, floor)
            w[i] = w[i] / (ym * ym)
    batch_blend(params, blend, owner, m, uz, dxy, zz, hm, pred, predq, tq, jac, mode > 0, bufs)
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
    if mode == 0:
        return chi
    for a in range(ptot):
        c = (a % p) // pc
        acc = 0.0
        for i in range(m):
            wj = w[i] * jac[a, i]
            wjac[a, i] = wj
            acc += wj * me[c, i]
        gb[a] += acc
    # With s = 1 (alpha = 0) M is the identity: the entries of parameters of different
    # channels are multiplied by M = 0 in Problem.reduce (coupling), so they are skipped
    # (a third of the pairs remain): the Gram matrix of each channel's rows alone.
    nbas = params.shape[0]
    if alpha == 0.0:
        n = nbas * pc
        for c in range(3):
            for q in range(nbas):
                for j in range(pc):
                    rows[q * pc + j] = q * p + c * pc + j
            gram_tiled(wjac, jac, rows, n, m, hb)
    else:
        for a in range(ptot):
            rows[a] = a
        gram_tiled(wjac, jac, rows, ptot, m, hb)
    if mode == 2:
        for a in range(ptot):
            c = (a % p) // pc
            for i in range(m):
                glb[owner[i], a] += wjac[a, i] * me[c, i]
    return chi


@nb.njit(cache=True, parallel=True)
def accumulate(offsets, normal, light, view, refl, lum, lum_w, params, blend, hetero, wparams,
               floor, s, mode, h, g, meat, chi):  # fmt: skip
    """Per-block sums over the lumitexels ``lum`` (see module docstring).

    ``params`` is a stack of basis BRDFs (nb, 3, pc) blended per lumitexel with the
    weights ``blend`` (k, nb) (a single BRDF: nb = 1 and weights 1).
    mode 0: chi only; 1: chi, g, h; 2: also the per-lumitexel gradient outer products
    (``meat``, for the sandwich covariance).  With ``hetero`` each sample is weighted by
    ``1 / max(ybar_pred(wparams), floor)^2``.  Samples are gathered into batches of
    :data:`BATCH` so that the arithmetic runs in SIMD lanes.
    """
    ptot = params.shape[0] * 3 * params.shape[2]
    nblocks = chi.shape[0]
    k = lum.shape[0]
    alpha = (1.0 - s) / 3.0
    for blk in nb.prange(nblocks):
        uz, dxy, zz, hm, obs, owner, bufs, pred = batch_buffers()
        w = np.empty(BATCH)
        predq = np.empty((3, BATCH))
        tq = np.empty(BATCH)
        jac = np.zeros((ptot, BATCH))
        wjac = np.empty((ptot, BATCH))
        me = np.empty((3, BATCH))
        hb = np.zeros((ptot, ptot))
        gb = np.zeros(ptot)
        glb = np.zeros((BLOCK if mode == 2 else 1, ptot))
        rows = np.empty(ptot, dtype=np.int64)
        cb = 0.0
        t = 0
        start = blk * BLOCK
        stop = min(start + BLOCK, k)
        bl = blend[start:stop] if blend.shape[1] > 0 else blend[0:0]
        for ii in range(start, stop):
            l = lum[ii]
            for i in range(offsets[l], offsets[l + 1]):
                w[t] = lum_w[ii]
                owner[t] = ii - start
                t = gather(light, view, normal, refl, i, l, t, uz, dxy, zz, hm, obs)
                if t == BATCH or (i == offsets[l + 1] - 1 and ii == stop - 1):
                    cb += batch_sums(
                        params, bl, hetero, wparams, floor, alpha, mode, t, uz, dxy, zz, hm,
                        obs, w, owner, bufs, jac, wjac, pred, predq, tq, me, hb, gb, glb, rows,
                    )  # fmt: skip
                    t = 0
        chi[blk] = cb
        if mode > 0:
            for a in range(ptot):
                g[blk, a] = gb[a]
                for b in range(a, ptot):
                    h[blk, a, b] = hb[a, b]
        if mode == 2:
            for j in range(stop - start):
                for a in range(ptot):
                    for b in range(a, ptot):
                        meat[blk, a, b] += glb[j, a] * glb[j, b]


@nb.njit(cache=True, fastmath=FASTMATH)
def batch_errors(params, alpha, floor, m, uz, dxy, zz, hm, obs, owner, bufs, pred, acc):
    """Add ``s I + D`` of each batch sample under each BRDF to ``acc[owner, j]``.

    With ``floor > 0`` each sample is divided by ``max(ybar_pred, floor)^2`` (relative).
    """
    bb, lb, xx, vob, s1, s2 = bufs[0], bufs[1], bufs[2], bufs[3], bufs[4], bufs[5]
    for j in range(params.shape[0]):
        pj = params[j]
        for c in range(3):
            batch_channel(pj, c, m, uz, dxy, zz, hm, pred[c], pred, 0, False,
                          bb, lb, xx, vob, s1, s2)  # fmt: skip
        for i in range(m):
            e0 = pred[0, i] - obs[0, i]
            e1 = pred[1, i] - obs[1, i]
            e2 = pred[2, i] - obs[2, i]
            es = e0 + e1 + e2
            q = e0 * e0 + e1 * e1 + e2 * e2 - alpha * es * es
            if floor > 0.0:
                ym = max((pred[0, i] + pred[1, i] + pred[2, i]) / 3.0, floor)
                q /= ym * ym
            acc[owner[i], j] += q


@nb.njit(cache=True, parallel=True)
def lumitexel_errors_kernel(offsets, normal, light, view, refl, lum, params, s, floor, out):
    """``out[ii, j] = E_{f_j}(L_{lum[ii]})`` (Eq. 6) for a stack of BRDFs ``params``."""
    alpha = (1.0 - s) / 3.0
    nbrdf = params.shape[0]
    k = lum.shape[0]
    nblocks = (k + BLOCK - 1) // BLOCK
    for blk in nb.prange(nblocks):
        uz, dxy, zz, hm, obs, owner, bufs, pred = batch_buffers()
        acc = np.zeros((BLOCK, nbrdf))
        t = 0
        start = blk * BLOCK
        stop = min(start + BLOCK, k)
        for ii in range(start, stop):
            l = lum[ii]
            for i in range(offsets[l], offsets[l + 1]):
                t = gather(light, view, normal, refl, i, l, t, uz, dxy, zz, hm, obs)
                owner[t - 1] = ii - start
                if t == BATCH or (i == offsets[l + 1] - 1 and ii == stop - 1):
                    batch_errors(
                        params, alpha, floor, t, uz, dxy, zz, hm, obs, owner, bufs, pred, acc
                    )
                    t = 0
        for ii in range(start, stop):
            l = lum[ii]
            n_s = offsets[l + 1] - offsets[l]
            for j in range(nbrdf):
                out[ii, j] = acc[ii - start, j] / n_s


@nb.njit(cache=True, parallel=True)
def init_gram(offsets, normal, light, view, refl, lum, lum_w, exps, gram, rhs, rr):
    """Weighted Gram matrix of the start basis ``[u_z, phong_N(u, v) u_z for N in exps]``."""
    nbas = exps.shape[0] + 1
    k = lum.shape[0]
    for blk in nb.prange(rr.shape[0]):
        basis = np.empty(nbas)
        start = blk * BLOCK
        stop = min(start + BLOCK, k)
        for ii in range(start, stop):
            l = lum[ii]
            w = lum_w[ii]
            for i in range(offsets[l], offsets[l + 1]):
                uz, vz, uv = geometry(light, view, normal, i, l)
                if uz <= 0.0 or vz <= 0.0:
                    basis[:] = 0.0
                else:
                    basis[0] = uz
                    cr = 2.0 * uz * vz - uv  # cosine to the mirror direction
                    for e in range(exps.shape[0]):
                        ne = exps[e]
                        basis[e + 1] = (
                            (ne + 2.0) / (2.0 * math.pi) * cr**ne * uz if cr > 0.0 else 0.0
                        )
                for a in range(nbas):
                    for b in range(nbas):
                        gram[blk, a, b] += w * basis[a] * basis[b]
                    for c in range(3):
                        rhs[blk, a, c] += w * basis[a] * refl[i, c]
                for c in range(3):
                    rr[blk, c] += w * np.float64(refl[i, c]) * refl[i, c]
                rr[blk, 3] += w
                rr[blk, 4] += w * (np.float64(refl[i, 0]) + refl[i, 1] + refl[i, 2]) / 3.0


@nb.njit(cache=True, fastmath=FASTMATH)
def batch_normal_eqs(basis, alpha, m, uz, dxy, zz, hm, obs, owner, bufs, predall, sums, prod,
                     gacc, hacc, racc):  # fmt: skip
    """Accumulate the per-lumitexel normal equations of one batch (M-weighted).

    Every entry's per-sample products are computed over the whole batch first, one
    SIMD row of ``prod`` ((1 + nb + nb (nb + 1) / 2, BATCH): ``r^T M r``, then per basis
    BRDF ``q`` its ``h`` entry and ``G[q, q:]``); the batch holds the samples of its
    lumitexels in order (``owner`` non-decreasing), so each row is then summed over every
    lumitexel's run of samples, a contiguous SIMD sum added once per run.  (Summing the
    products inside each run's loop instead was 1.5x slower on one thread: the
    DiLiGenT cat, runs of ~90 samples.)
    """
    nbas = basis.shape[0]
    bb, lb, xx, vob, s1, s2 = bufs[0], bufs[1], bufs[2], bufs[3], bufs[4], bufs[5]
    for q in range(nbas):
        for c in range(3):
            batch_channel(basis[q], c, m, uz, dxy, zz, hm, predall[q, c], predall[q], 0, False,
                          bb, lb, xx, vob, s1, s2)  # fmt: skip
        for i in range(m):
            sums[q, i] = predall[q, 0, i] + predall[q, 1, i] + predall[q, 2, i]
    o0, o1, o2, so = obs[0], obs[1], obs[2], sums[nbas]
    for i in range(m):
        so[i] = o0[i] + o1[i] + o2[i]
    pr = prod[0]
    for i in range(m):
        pr[i] = o0[i] * o0[i] + o1[i] * o1[i] + o2[i] * o2[i] - alpha * so[i] * so[i]
    e = 1
    for q in range(nbas):
        p0, p1, p2, sq = predall[q, 0], predall[q, 1], predall[q, 2], sums[q]
        pr = prod[e]
        for i in range(m):
            pr[i] = p0[i] * o0[i] + p1[i] * o1[i] + p2[i] * o2[i] - alpha * sq[i] * so[i]
        e += 1
        for r in range(q, nbas):
            r0, r1, r2, sr = predall[r, 0], predall[r, 1], predall[r, 2], sums[r]
            pr = prod[e]
            for i in range(m):
                pr[i] = p0[i] * r0[i] + p1[i] * r1[i] + p2[i] * r2[i] - alpha * sq[i] * sr[i]
            e += 1
    i0 = 0
    while i0 < m:
        o = owner[i0]
        i1 = i0 + 1
        while i1 < m and owner[i1] == o:
            i1 += 1
        racc[o] += _run_sum(prod[0], i0, i1)
        e = 1
        for q in range(nbas):
            hacc[o, q] += _run_sum(prod[e], i0, i1)
            e += 1
            for r in range(q, nbas):
                gacc[o, q, r] += _run_sum(prod[e], i0, i1)
                e += 1
        i0 = i1


@nb.njit(cache=True, inline="always")
def normal_eq_rows(nbas):
    """Rows of :func:`batch_normal_eqs`'s product buffer for ``nbas`` basis BRDFs."""
    return 1 + nbas + nbas * (nbas + 1) // 2


def prepare(lumitexels: LumitexelSet, indices):
    """Validate an index set of lumitexels; each lumitexel's weight ``1 / |L|`` (Eq. 8).

    Parameters
    ----------
    lumitexels : LumitexelSet
    indices : (k,) int or None
        Lumitexels to use (None: all).

    Returns
    -------
    lum : (k,) int64
        C-contiguous indices.
    lum_w : (k,) float64
        ``1 / counts[lum]``.
    """
    if not isinstance(lumitexels, LumitexelSet):
        raise InputError(f"expected a LumitexelSet, got {type(lumitexels).__name__}")
    if indices is None:
        lum = np.arange(lumitexels.n_lumitexels, dtype=np.int64)
    else:
        lum = np.ascontiguousarray(np.asarray(indices, dtype=np.int64).ravel())
        if lum.size == 0:
            raise InputError("no lumitexels to fit (empty index set)")
        if lum.min() < 0 or lum.max() >= lumitexels.n_lumitexels:
            bad = lum[(lum < 0) | (lum >= lumitexels.n_lumitexels)][0]
            raise InputError(
                f"lumitexel index {int(bad)} out of range [0, {lumitexels.n_lumitexels})"
            )
    lum_w = 1.0 / lumitexels.counts[lum].astype(np.float64)
    return lum, lum_w


def chunks(k, chunk):
    """``(start, stop)`` pairs covering ``range(k)`` in pieces of at most ``chunk``."""
    for start in range(0, k, chunk):
        yield start, min(start + chunk, k)


@nb.njit(cache=True, parallel=True)
def brdf_values_kernel(offsets, light, normal, refl, lum, first, min_uz, out, keep):
    """Per sample of lumitexels ``lum`` (sample ``first[i] + j`` of the output is sample
    ``j`` of lumitexel ``lum[i]``): ``keep`` where ``u_z = l . n >= min_uz`` (float64)
    and there ``out`` the largest channel of ``r`` over ``u_z``."""
    for i in nb.prange(lum.shape[0]):
        l = lum[i]
        nx = np.float64(normal[l, 0])
        ny = np.float64(normal[l, 1])
        nz = np.float64(normal[l, 2])
        o = first[i]
        for k in range(offsets[l], offsets[l + 1]):
            # the order of numpy's einsum "ij,ij->i" over 3 columns (x + z, then + y):
            # the values of the numpy form it replaced, bit for bit
            uz = np.float64(light[k, 0]) * nx + np.float64(light[k, 2]) * nz
            uz += np.float64(light[k, 1]) * ny
            ok = uz >= min_uz
            keep[o] = ok
            if ok:
                r = max(max(np.float64(refl[k, 0]), np.float64(refl[k, 1])),
                        np.float64(refl[k, 2]))  # fmt: skip
                out[o] = r / uz
            else:
                out[o] = 0.0
            o += 1


@nb.njit(cache=True, parallel=True)
def mirror_cosines(offsets, normal, light, view, out):
    """``out[l]``: the largest ``clip(2 (l.n)(v.n) - l.v, 0, 1)`` (the cosine between the
    light and the view mirrored at the normal) over the samples of lumitexel ``l`` (every
    lumitexel has one: :class:`~lumitexel.lumitexels.LumitexelSet`), in float64 from the
    float32 arrays, each dot product in the order of numpy's einsum over 3 columns
    (x + z, then + y): :func:`lumitexel.clustering.highlight_scores`'s numpy form, bit for
    bit."""
    for l in nb.prange(offsets.shape[0] - 1):
        nx = np.float64(normal[l, 0])
        ny = np.float64(normal[l, 1])
        nz = np.float64(normal[l, 2])
        best = 0.0
        for k in range(offsets[l], offsets[l + 1]):
            lx, ly, lz = np.float64(light[k, 0]), np.float64(light[k, 1]), np.float64(light[k, 2])
            vx, vy, wz = np.float64(view[k, 0]), np.float64(view[k, 1]), np.float64(view[k, 2])
            uz = lx * nx + lz * nz
            uz += ly * ny
            vz = vx * nx + wz * nz
            vz += vy * ny
            uv = lx * vx + lz * wz
            uv += ly * vy
            best = max(best, min(max(2.0 * uz * vz - uv, 0.0), 1.0))
        out[l] = best


@nb.njit(cache=True, parallel=True)
def blend_predict_kernel(offsets, light, view, normal, rows, labels, weights, params, active,
                         out):  # fmt: skip
    """``out[i] += t_k f_k u_z`` of every sample ``i`` of lumitexel ``l``, for the basis
    BRDFs ``k`` of its cluster ``c = labels[rows[l]]`` with ``active[c, k]``, in the order
    of ``k`` (``t = weights[rows[l]]``; ``params`` (clusters, bases, 3, pc), ``normal``
    (n, 3) per lumitexel): :func:`lumitexel.robust.predict_samples`'s sums, bit for bit
    (no fast-math: the products and sums of :func:`~lumitexel.brdf.lafortune.predict`)."""
    for l in nb.prange(offsets.shape[0] - 1):
        r = rows[l]
        c = labels[r]
        for i in range(offsets[l], offsets[l + 1]):
            uz, vz, uv = geometry(light, view, normal, i, l)
            for k in range(params.shape[1]):
                if active[c, k]:
                    w = np.float64(weights[r, k])
                    pk = params[c, k]
                    for ch in range(3):
                        out[i, ch] += w * channel_predict(pk, ch, uz, vz, uv)


@nb.njit(cache=True, parallel=True)
def segment_top(offsets, w, k, keep):
    """Set ``keep[i]`` for the ``k`` largest ``w`` of every segment
    ``offsets[l]:offsets[l + 1]`` (ties: the earlier sample first; NaN last), as the
    ranks of one stable sort by (segment, ``-w``) give them."""
    for l in nb.prange(offsets.shape[0] - 1):
        s0, s1 = offsets[l], offsets[l + 1]
        if s1 - s0 <= k:
            for i in range(s0, s1):
                keep[i] = True
            continue
        key = np.empty(s1 - s0)
        for i in range(s0, s1):
            key[i - s0] = -w[i] if w[i] == w[i] else np.inf
        order = np.argsort(key, kind="mergesort")
        for j in range(k):
            keep[s0 + order[j]] = True


def sample_index(lt, lum):
    """Indices of the samples of lumitexels ``lum`` (k,), in order: (sum counts[lum],) int."""
    counts = lt.counts[lum]
    starts = lt.offsets[lum]
    first = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    return first + np.arange(counts.sum())


class Problem:
    """Chunked evaluation of chi^2, gradient and Gauss–Newton matrix for one fit.

    The model of lumitexel ``lum[i]`` is ``sum_q blend[i, q] f_q`` over a stack of basis
    BRDFs (a single BRDF: one basis function with weight 1).

    Parameters
    ----------
    lt : LumitexelSet
    lum : (k,) int64
        Lumitexels of the fit (from :func:`prepare`).
    lum_w : (k,) float64
        Their weights (``1 / |L|``).
    s : float
        Intensity weight of Eq. 6.
    chunk : int
        Lumitexels per kernel call.
    blend : (k, nb) float64, optional
        Per-lumitexel weights of the basis BRDFs (default: one BRDF, weight 1).

    Attributes ``hetero``, ``wparams`` and ``floor`` switch on the relative weighting
    ``1 / max(ybar_pred(wparams), floor)^2``; ``fmax`` is the lobe-peak bound that
    :func:`~lumitexel.kernels.lm.lm_solve` applies to trial points.
    """

    def __init__(self, lt, lum, lum_w, s, chunk, blend=None):
        self.lt, self.lum, self.lum_w, self.s, self.chunk = lt, lum, lum_w, float(s), int(chunk)
        self.blend = np.zeros((lum.size, 0)) if blend is None else blend
        self.hetero = False
        self.fmax = None  # lobe peak bound of clamp_params (None: no bound)
        self.wparams = None
        self.floor = 1.0
        self.n_samples = int(lt.counts[lum].sum())

    def evaluate(self, params, mode):
        """chi^2, g, H (and the sandwich meat in mode 2) for ``params`` (nb, 3, pc).

        Parameters
        ----------
        params : (nb, 3, pc) float
        mode : {0, 1, 2}
            0: chi^2 only; 1: also g and H; 2: also the meat.

        Returns
        -------
        chi : float
        g : (P,) float64 or None
        h : (P, P) float64 or None
            ``J^T M J`` with the channel coupling applied (``P = nb 3 pc``).
        meat : (P, P) float64 or None
            ``sum_L g_L g_L^T`` (mode 2).  A non-finite sum gives ``chi = inf``.
        """
        params, wparams, blend = self.arguments(params)
        lt = self.lt
        sums = (
            chunk_sums(lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, self.lum[a:b],
                       self.lum_w[a:b], params, blend[a:b], self.hetero, wparams, self.floor,
                       self.s, mode)
            for a, b in chunks(self.lum.size, self.chunk)
        )  # fmt: skip
        return self.reduce(sums, params, mode)

    def arguments(self, params):
        """``params`` as a contiguous stack (nb, 3, pc), the reweighting parameters and the
        contiguous blend weights: the per-chunk arguments of :func:`chunk_sums`."""
        params = np.ascontiguousarray(params.reshape(-1, 3, params.shape[-1]))
        wparams = self.wparams if self.hetero else params
        return params, wparams, np.ascontiguousarray(self.blend, dtype=np.float64)

    def reduce(self, sums, params, mode):
        """Add the chunks' ``(chi, h, g, meat)`` (:func:`chunk_sums`) in chunk order and
        finish them: the return value of :meth:`evaluate`."""
        pc = params.shape[2]
        p = params.shape[0] * 3 * pc
        h_tot, g_tot, m_tot, chi_tot = np.zeros((p, p)), np.zeros(p), np.zeros((p, p)), 0.0
        for chi, h, g, meat in sums:
            chi_tot += chi
            if mode:
                h_tot += h
                g_tot += g
            if mode == 2:
                m_tot += meat
        if not mode:
            return chi_tot, None, None, None
        if not (np.isfinite(chi_tot) and np.all(np.isfinite(h_tot)) and np.all(np.isfinite(g_tot))):
            # overflowing lobes (huge N with a base above 1): an unusable trial point
            return np.inf, g_tot, h_tot, None
        h_tot = symmetrize(h_tot) * coupling(params.shape[0], pc, self.s)
        # The per-lumitexel gradients already hold M e: no coupling factor on the meat.
        m_tot = symmetrize(m_tot) if mode == 2 else None
        return chi_tot, g_tot, h_tot, m_tot


def chunk_sums(offsets, normal, light, view, refl, lum, lum_w, params, blend, hetero, wparams,
               floor, s, mode):  # fmt: skip
    """One chunk's :func:`accumulate` call, summed over its blocks: ``(chi, h, g, meat)``
    (``h``, ``g`` None in mode 0; ``meat`` None unless mode 2).  The unit that
    :class:`Problem` runs in a loop and :class:`lumitexel.scaleout.DaskProblem` on
    workers."""
    p = params.shape[0] * 3 * params.shape[2]
    nblk = -(-lum.size // BLOCK)
    h = np.zeros((nblk, p, p)) if mode else np.zeros((1, 1, 1))
    g = np.zeros((nblk, p)) if mode else np.zeros((1, 1))
    meat = np.zeros((nblk, p, p)) if mode == 2 else np.zeros((1, 1, 1))
    chi = np.zeros(nblk)
    accumulate(offsets, normal, light, view, refl, lum, lum_w, params, blend, hetero, wparams,
               floor, s, mode, h, g, meat, chi)  # fmt: skip
    return (chi.sum(), h.sum(axis=0) if mode else None, g.sum(axis=0) if mode else None,
            meat.sum(axis=0) if mode == 2 else None)  # fmt: skip


def symmetrize(upper):
    """The symmetric (P, P) matrix whose upper triangle is that of ``upper`` (P, P)."""
    return np.triu(upper) + np.triu(upper, 1).T


def coupling(nbas, pc, s):
    """``M[c(p), c(q)]`` expanded to parameter pairs: ``delta_cc' - (1 - s)/3``.

    Returns
    -------
    (nbas 3 pc, nbas 3 pc) float64
        For the flat parameter order of a stack (nbas, 3, pc) (channel-major per BRDF).
    """
    ch = np.tile(np.repeat(np.arange(3), pc), nbas)
    return (ch[:, None] == ch[None, :]).astype(np.float64) - (1.0 - s) / 3.0
