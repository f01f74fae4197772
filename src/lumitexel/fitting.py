"""Levenberg–Marquardt fit of one Lafortune BRDF to a set of lumitexels (paper §6.2, Eq. 6).

The objective is Eq. 8 with Eq. 6 per lumitexel,

.. math::  \\Phi(a) = \\sum_L \\frac{1}{|L|} \\sum_{i \\in L} w_i \\,[\\, s\\, I_i + D_i \\,],

with ``e = pred - obs`` the RGB residual of a sample, ``ybar = mean(e)``,
``I = 3 ybar^2`` (intensity) and ``D = |e - ybar|^2`` (colour).  Since
``s I + D = e^T M e`` with the fixed matrix ``M = Id - (1 - s)/3 * 1 1^T``, this is an
ordinary weighted least-squares problem and Levenberg–Marquardt applies directly.

``J^T M J`` and ``J^T M e`` are accumulated inside a numba kernel over blocks of
lumitexels (fixed block size, so the sums do not depend on the thread count) and
over chunks of lumitexels in Python, so memory stays flat in the number of samples
and partial sums from several machines could simply be added.  Per sample only the
``P x P`` outer product ``j j^T`` is accumulated: the channel coupling of ``M``
depends on the channel pair alone and is applied once after the loop.

Heteroscedastic weighting (``weighting="relative"``): photon and quantization noise
in HDR photographs grow with the signal, so each sample's residual is divided by the
model's own predicted intensity ``max(ybar_pred, floor)`` (iteratively reweighted:
the weights use the previous round's parameters), never by the noisy observation,
which would bias the fit towards dark samples.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from scipy.optimize import nnls

from ._vecmath import vexp, vlog
from .brdf.lafortune import Lafortune, geometry
from .constants import tol
from .errors import InputError
from .lumitexels import LumitexelSet

__all__ = ["FitResult", "fit_brdf", "initial_brdf", "lumitexel_errors", "rms_error"]

#: Lumitexels per kernel block: fixed so that float sums are independent of threads.
BLOCK = 128
#: Samples per SIMD batch inside a block.
BATCH = 512
#: Lobe bases below this count as zero (keeps ``log`` on normal numbers).
_B_MIN = 1e-300
_EXP_MAX = tol.exp_max
#: Lumitexels per Python-level chunk (memory of the per-block partial sums).
CHUNK = 1 << 16
#: Exponents of the synthetic lobes tried when building the average start BRDF.
INIT_EXPONENTS = (2.0, 5.0, 12.0, 30.0, 75.0, 190.0, 480.0)
#: Smallest specular factor of a start lobe (a lobe at 0 would have no gradient).
INIT_KS_MIN = 1e-3


# ----------------------------------------------------------------------------- kernels
@nb.njit(cache=True, inline="always")
def _batch_buffers():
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
def _gather(light, view, normal, refl, i, l, t, uz, dxy, zz, hm, obs):
    """Put sample ``i`` of lumitexel ``l`` into batch slot ``t``; returns ``t + 1``."""
    a_z, b_z, ab = geometry(light, view, normal, i, l)
    uz[t] = a_z
    zz[t] = a_z * b_z
    dxy[t] = ab - a_z * b_z
    hm[t] = 1.0 if (a_z > 0.0 and b_z > 0.0) else 0.0
    for c in range(3):
        obs[c, t] = refl[i, c]
    return t + 1


@nb.njit(cache=True, fastmath=True)
def _batch_channel(params, c, m, uz, dxy, zz, hm, pred, jac, row0, want_j, bb, lb, xx, vob, s1, s2):
    """Predicted samples ``f u_z`` of channel ``c`` for a batch; optionally d/dparams[c].

    Vectorized over the batch: the lobe powers use :mod:`lumitexel._vecmath`.
    ``b^N`` is computed as ``b^(N-1) b`` so that ``dl/dCx = N b^(N-1) dxy`` needs no
    division.  Rows ``row0 .. row0 + pc - 1`` of ``jac`` receive the derivatives.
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
            bb[i] = b if b > _B_MIN else 1.0
        vlog(bb, lb, s1, s2, m)
        for i in range(m):
            xx[i] = min((ne - 1.0) * lb[i], _EXP_MAX)
        vexp(xx, vob, s1, m)
        for i in range(m):
            b = cx * dxy[i] + cz * zz[i]
            v1 = vob[i] if b > _B_MIN else 0.0  # b^(N-1)
            val = v1 * bb[i]
            pred[i] += val
            if want_j:
                t = uz[i] * hm[i]
                jac[row0 + 1 + 3 * k, i] = ne * v1 * dxy[i] * t
                jac[row0 + 2 + 3 * k, i] = ne * v1 * zz[i] * t
                jac[row0 + 3 + 3 * k, i] = val * lb[i] * t
    for i in range(m):
        pred[i] *= uz[i] * hm[i]


@nb.njit(cache=True, fastmath=True)
def _batch_blend(params, blend, owner, m, uz, dxy, zz, hm, pred, predq, tq, jac, want_j, bufs):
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
            _batch_channel(params[0], c, m, uz, dxy, zz, hm, pred[c], jac, c * pc, want_j,
                           bb, lb, xx, vob, s1, s2)  # fmt: skip
        return
    for c in range(3):
        for i in range(m):
            pred[c, i] = 0.0
    for q in range(nbas):
        pq = params[q]
        for c in range(3):
            _batch_channel(pq, c, m, uz, dxy, zz, hm, predq[c], jac, q * p + c * pc, want_j,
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


@nb.njit(cache=True, fastmath=True)
def _batch_sums(params, blend, hetero, wparams, floor, alpha, mode, m, uz, dxy, zz, hm, obs, w,
                owner, bufs, jac, wjac, pred, predq, tq, me, hb, gb, glb):  # fmt: skip
    """chi, g, h (and per-lumitexel gradients) of one batch of ``m`` samples."""
    pc = params.shape[2]
    p = 3 * pc
    ptot = params.shape[0] * p
    if hetero:
        _batch_blend(wparams, blend, owner, m, uz, dxy, zz, hm, pred, predq, tq, jac, False, bufs)
        for i in range(m):
            ym = max((pred[0, i] + pred[1, i] + pred[2, i]) / 3.0, floor)
            w[i] = w[i] / (ym * ym)
    _batch_blend(params, blend, owner, m, uz, dxy, zz, hm, pred, predq, tq, jac, mode > 0, bufs)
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
    for a in range(ptot):
        for b in range(a, ptot):
            acc = 0.0
            for i in range(m):
                acc += wjac[a, i] * jac[b, i]
            hb[a, b] += acc
    if mode == 2:
        for a in range(ptot):
            c = (a % p) // pc
            for i in range(m):
                glb[owner[i], a] += wjac[a, i] * me[c, i]
    return chi


@nb.njit(cache=True, parallel=True)
def _accumulate(offsets, normal, light, view, refl, lum, lum_w, params, blend, hetero, wparams,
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
        uz, dxy, zz, hm, obs, owner, bufs, pred = _batch_buffers()
        w = np.empty(BATCH)
        predq = np.empty((3, BATCH))
        tq = np.empty(BATCH)
        jac = np.zeros((ptot, BATCH))
        wjac = np.empty((ptot, BATCH))
        me = np.empty((3, BATCH))
        hb = np.zeros((ptot, ptot))
        gb = np.zeros(ptot)
        glb = np.zeros((BLOCK if mode == 2 else 1, ptot))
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
                t = _gather(light, view, normal, refl, i, l, t, uz, dxy, zz, hm, obs)
                if t == BATCH or (i == offsets[l + 1] - 1 and ii == stop - 1):
                    cb += _batch_sums(
                        params, bl, hetero, wparams, floor, alpha, mode, t, uz, dxy, zz, hm,
                        obs, w, owner, bufs, jac, wjac, pred, predq, tq, me, hb, gb, glb,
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


@nb.njit(cache=True, fastmath=True)
def _batch_errors(params, alpha, floor, m, uz, dxy, zz, hm, obs, owner, bufs, pred, acc):
    """Add ``s I + D`` of each batch sample under each BRDF to ``acc[owner, j]``.

    With ``floor > 0`` each sample is divided by ``max(ybar_pred, floor)^2`` (relative).
    """
    bb, lb, xx, vob, s1, s2 = bufs[0], bufs[1], bufs[2], bufs[3], bufs[4], bufs[5]
    for j in range(params.shape[0]):
        pj = params[j]
        for c in range(3):
            _batch_channel(pj, c, m, uz, dxy, zz, hm, pred[c], pred, 0, False,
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
def _lumitexel_errors(offsets, normal, light, view, refl, lum, params, s, floor, out):
    """``out[ii, j] = E_{f_j}(L_{lum[ii]})`` (Eq. 6) for a stack of BRDFs ``params``."""
    alpha = (1.0 - s) / 3.0
    nbrdf = params.shape[0]
    k = lum.shape[0]
    nblocks = (k + BLOCK - 1) // BLOCK
    for blk in nb.prange(nblocks):
        uz, dxy, zz, hm, obs, owner, bufs, pred = _batch_buffers()
        acc = np.zeros((BLOCK, nbrdf))
        t = 0
        start = blk * BLOCK
        stop = min(start + BLOCK, k)
        for ii in range(start, stop):
            l = lum[ii]
            for i in range(offsets[l], offsets[l + 1]):
                t = _gather(light, view, normal, refl, i, l, t, uz, dxy, zz, hm, obs)
                owner[t - 1] = ii - start
                if t == BATCH or (i == offsets[l + 1] - 1 and ii == stop - 1):
                    _batch_errors(
                        params, alpha, floor, t, uz, dxy, zz, hm, obs, owner, bufs, pred, acc
                    )
                    t = 0
        for ii in range(start, stop):
            l = lum[ii]
            n_s = offsets[l + 1] - offsets[l]
            for j in range(nbrdf):
                out[ii, j] = acc[ii - start, j] / n_s


@nb.njit(cache=True, parallel=True)
def _init_gram(offsets, normal, light, view, refl, lum, lum_w, exps, gram, rhs, rr):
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


# ---------------------------------------------------------------------------- driver
def _prepare(lumitexels: LumitexelSet, indices):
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


def _chunks(k, chunk):
    for start in range(0, k, chunk):
        yield start, min(start + chunk, k)


class _Problem:
    """Chunked evaluation of chi^2, gradient and Gauss–Newton matrix for one fit.

    The model of lumitexel ``lum[i]`` is ``sum_q blend[i, q] f_q`` over a stack of basis
    BRDFs (a single BRDF: one basis function with weight 1).
    """

    def __init__(self, lt, lum, lum_w, s, chunk, blend=None):
        self.lt, self.lum, self.lum_w, self.s, self.chunk = lt, lum, lum_w, float(s), int(chunk)
        self.blend = np.zeros((lum.size, 0)) if blend is None else blend
        self.hetero = False
        self.fmax = None  # lobe peak bound of _project (None: no bound)
        self.wparams = None
        self.floor = 1.0
        self.n_samples = int(lt.counts[lum].sum())

    def evaluate(self, params, mode):
        """chi^2, g, H (and the sandwich meat in mode 2) for ``params`` (nb, 3, pc)."""
        lt = self.lt
        params = np.ascontiguousarray(params.reshape(-1, 3, params.shape[-1]))
        pc = params.shape[2]
        p = params.shape[0] * 3 * pc
        h_tot = np.zeros((p, p))
        g_tot = np.zeros(p)
        m_tot = np.zeros((p, p))
        chi_tot = 0.0
        wparams = self.wparams if self.hetero else params
        blend = np.ascontiguousarray(self.blend, dtype=np.float64)
        for a, b in _chunks(self.lum.size, self.chunk):
            nblk = -(-(b - a) // BLOCK)
            h = np.zeros((nblk, p, p)) if mode else np.zeros((1, 1, 1))
            g = np.zeros((nblk, p)) if mode else np.zeros((1, 1))
            meat = np.zeros((nblk, p, p)) if mode == 2 else np.zeros((1, 1, 1))
            chi = np.zeros(nblk)
            _accumulate(
                lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance,
                self.lum[a:b], self.lum_w[a:b], params, blend[a:b], self.hetero, wparams,
                self.floor, self.s, mode, h, g, meat, chi,
            )  # fmt: skip
            chi_tot += chi.sum()
            if mode:
                h_tot += h.sum(axis=0)
                g_tot += g.sum(axis=0)
            if mode == 2:
                m_tot += meat.sum(axis=0)
        if not mode:
            return chi_tot, None, None, None
        if not (np.isfinite(chi_tot) and np.all(np.isfinite(h_tot)) and np.all(np.isfinite(g_tot))):
            # overflowing lobes (huge N with a base above 1): an unusable trial point
            return np.inf, g_tot, h_tot, None
        h_tot = _symmetrize(h_tot) * _coupling(params.shape[0], pc, self.s)
        # The per-lumitexel gradients already hold M e: no coupling factor on the meat.
        m_tot = _symmetrize(m_tot) if mode == 2 else None
        return chi_tot, g_tot, h_tot, m_tot


def _symmetrize(upper):
    return np.triu(upper) + np.triu(upper, 1).T


def _coupling(nbas, pc, s):
    """``M[c(p), c(q)]`` expanded to parameter pairs: ``delta_cc' - (1 - s)/3``."""
    ch = np.tile(np.repeat(np.arange(3), pc), nbas)
    return (ch[:, None] == ch[None, :]).astype(np.float64) - (1.0 - s) / 3.0


def _project(params, fmax=None):
    """Keep parameters physical: rho_d >= 0, Cz >= cz_min, N in [n_min, n_max], and,
    with ``fmax``, every lobe's peak ``max(|Cx|, Cz)^N <= fmax`` (Cx and Cz scaled
    together, which keeps the lobe's shape).

    ``params`` is (..., 3, 1 + 3L): one BRDF or a stack of them.
    """
    p = params.copy()
    np.maximum(p[..., 0], 0.0, out=p[..., 0])
    np.maximum(p[..., 2::3], tol.cz_min, out=p[..., 2::3])
    np.clip(p[..., 3::3], tol.n_min, tol.n_max, out=p[..., 3::3])
    if fmax is not None and fmax > 0:
        cx, cz, n = p[..., 1::3], p[..., 2::3], p[..., 3::3]
        excess = n * np.log(np.maximum(np.abs(cx), cz)) - math.log(fmax)
        scale = np.where(excess > 0, np.exp(-np.maximum(excess, 0.0) / n), 1.0)
        p[..., 1::3] = cx * scale
        p[..., 2::3] = np.maximum(cz * scale, tol.cz_min)
    return p


def observed_fmax(lt, lum) -> float:
    """``tol.peak_factor`` times the largest BRDF value ``r / u_z`` (``u_z >= 0.1``) of the
    samples of lumitexels ``lum``: the bound of :func:`_project` for their fits."""
    lum = np.asarray(lum, dtype=np.int64)
    idx = _sample_index(lt, lum)
    own = np.repeat(lum, lt.offsets[lum + 1] - lt.offsets[lum])
    uz = np.einsum("ij,ij->i", lt.light[idx].astype(np.float64), lt.normal[own])
    keep = uz >= 0.1
    if not keep.any():
        return float("inf")
    f = lt.reflectance[idx[keep]].max(axis=1) / uz[keep]
    return float(tol.peak_factor * max(float(f.max()), 1e-300))


@dataclass
class FitResult:
    """Result of :func:`fit_brdf`.

    Attributes
    ----------
    brdf : Lafortune
    covariance : (P, P) float64
        ``sigma^2 (J^T W J)^-1`` in the flat channel-major parameter order, with
        ``sigma^2 = chi^2 / (3 S - P)``.
    robust_covariance : (P, P) float64 or None
        Sandwich covariance ``H^-1 (sum_L g_L g_L^T) H^-1`` (per-lumitexel gradients
        ``g_L``), computed with ``robust_covariance=True``; it grows along parameter
        directions in which lumitexels disagree (used to split clusters, §7.2).
    error : float
        Final objective: sum over lumitexels of Eq. 6 (Eq. 8), with the fit's weights.
    mean_error : float
        ``error`` divided by the number of lumitexels.
    iterations : int
        LM iterations (trial steps) over all reweighting rounds.
    converged : bool
    n_lumitexels, n_samples : int
    """

    brdf: Lafortune
    covariance: np.ndarray
    error: float
    mean_error: float
    iterations: int
    converged: bool
    n_lumitexels: int
    n_samples: int
    robust_covariance: np.ndarray | None = None
    history: list = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "brdf": self.brdf.to_json(),
            "error": self.error,
            "mean_error": self.mean_error,
            "iterations": self.iterations,
            "converged": self.converged,
            "n_lumitexels": self.n_lumitexels,
            "n_samples": self.n_samples,
        }


def initial_brdf(lumitexels: LumitexelSet, indices=None, lobes: int = 1, chunk: int = CHUNK):
    """The average start BRDF of §6.2.

    Per channel, non-negative least squares of the samples on ``rho_d u_z`` and ``L``
    normalized modified-Phong lobes whose exponents are chosen, among
    :data:`INIT_EXPONENTS`, to give the lowest error.  One pass over the samples.

    Returns
    -------
    brdf : Lafortune
    """
    lobes = _check_lobes(lobes)
    lt = lumitexels
    lum, lum_w = _prepare(lt, indices)
    exps = np.asarray(INIT_EXPONENTS, dtype=np.float64)
    nbas = exps.size + 1
    gram = np.zeros((nbas, nbas))
    rhs = np.zeros((nbas, 3))
    rr = np.zeros(5)
    for a, b in _chunks(lum.size, chunk):
        nblk = -(-(b - a) // BLOCK)
        gb = np.zeros((nblk, nbas, nbas))
        rb = np.zeros((nblk, nbas, 3))
        qb = np.zeros((nblk, 5))
        _init_gram(
            lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, lum[a:b], lum_w[a:b],
            exps, gb, rb, qb,
        )  # fmt: skip
        gram += gb.sum(0)
        rhs += rb.sum(0)
        rr += qb.sum(0)
    best = None
    for combo in itertools.combinations(range(exps.size), lobes):
        sel = [0] + [c + 1 for c in combo]
        gs = gram[np.ix_(sel, sel)] + 1e-12 * np.trace(gram) * np.eye(len(sel))
        try:
            r = np.linalg.cholesky(gs)
        except np.linalg.LinAlgError:
            continue
        coef = np.zeros((len(sel), 3))
        err = 0.0
        for c in range(3):
            # min |A x - b| with A^T A = gs = r r^T:  |r^T x - r^-1 A^T b|^2 + const
            y = np.linalg.solve(r, rhs[sel, c])
            x, _ = nnls(r.T, y)
            coef[:, c] = x
            err += rr[c] - 2.0 * x @ rhs[sel, c] + x @ gram[np.ix_(sel, sel)] @ x
        if best is None or err < best[0]:
            best = (err, combo, coef)
    if best is None:
        raise InputError("cannot build a start BRDF: the samples' Gram matrix is singular")
    _, combo, coef = best
    n = np.array([[exps[c]] * 3 for c in combo])
    scale = max(rr[4] / max(rr[3], 1e-300), 1e-12)
    ks = np.maximum(coef[1:], INIT_KS_MIN * scale)
    brdf = Lafortune.modified_phong(coef[0], n, ks)
    return brdf


def _check_lobes(lobes):
    if int(lobes) != lobes or lobes < 1 or lobes > len(INIT_EXPONENTS):
        raise InputError(f"lobes must be an integer in [1, {len(INIT_EXPONENTS)}], got {lobes!r}")
    return int(lobes)


def fit_brdf(
    lumitexels: LumitexelSet,
    indices=None,
    *,
    lobes: int = 1,
    init: Lafortune | None = None,
    s: float = 1.0,
    weighting: str = "uniform",
    reweight_rounds: int = 3,
    relative_floor: float = 0.05,
    max_iter: int = 200,
    ftol: float = 1e-9,
    xtol: float = 1e-9,
    robust_covariance: bool = False,
    chunk: int = CHUNK,
) -> FitResult:
    """Fit one Lafortune BRDF to all samples of a set of lumitexels (§6.2).

    Parameters
    ----------
    lumitexels : LumitexelSet
    indices : (k,) int, optional
        Lumitexels to fit (default: all).
    lobes : int
        Number of lobes (ignored when ``init`` is given).
    init : Lafortune, optional
        Start parameters; default :func:`initial_brdf` (the average BRDF of §6.2).
    s : float
        Weight of the intensity term of Eq. 6 (``s <= 1`` stresses colour).
    weighting : {"uniform", "relative"}
        ``"relative"`` divides each residual by the model's predicted intensity
        (floored at ``relative_floor`` times the mean observed intensity), iteratively
        reweighted over ``reweight_rounds`` rounds after a uniform fit.
    max_iter : int
        Maximum LM iterations per round.
    ftol, xtol : float
        Stop when an accepted step lowers the objective by less than ``ftol``
        (relative) or changes no parameter by more than ``xtol`` (relative).
    robust_covariance : bool
        Also compute the sandwich covariance (one extra pass).
    chunk : int
        Lumitexels per kernel call (memory stays O(chunk)).

    Returns
    -------
    FitResult

    References
    ----------
    Lensch et al. 2003, §6.2; Eq. 6 and 8.  W. Press et al., Numerical Recipes, §15.5.
    """
    if weighting not in ("uniform", "relative"):
        raise InputError(f"weighting must be 'uniform' or 'relative', got {weighting!r}")
    if not (0.0 < s <= 1.0):
        raise InputError(f"s must be in (0, 1], got {s!r}")
    lum, lum_w = _prepare(lumitexels, indices)
    brdf = init.copy() if init is not None else initial_brdf(lumitexels, lum, lobes, chunk)
    prob = _Problem(lumitexels, lum, lum_w, s, chunk)
    prob.fmax = observed_fmax(lumitexels, lum)
    params = _project(brdf.to_params()[None], prob.fmax)
    total_iter = 0
    history = []
    params, chi, g, h, it, conv = _lm(prob, params, max_iter, ftol, xtol, history)
    total_iter += it
    if weighting == "relative":
        mean_obs = float(
            np.einsum(
                "ij->", lumitexels.reflectance[_sample_index(lumitexels, lum)], dtype=np.float64
            )
        ) / (3.0 * prob.n_samples)
        prob.floor = max(relative_floor * mean_obs, 1e-12)
        prob.hetero = True
        for _ in range(reweight_rounds):
            prob.wparams = params.copy()
            params, chi, g, h, it, conv = _lm(prob, params, max_iter, ftol, xtol, history)
            total_iter += it
    mode = 2 if robust_covariance else 1
    chi, g, h, meat = prob.evaluate(params, mode)
    p = h.shape[0]
    dof = max(3 * prob.n_samples - p, 1)
    hinv = np.linalg.pinv(h, rcond=1e-13, hermitian=True)
    cov = chi / dof * hinv
    robust = hinv @ meat @ hinv if robust_covariance else None
    return FitResult(
        brdf=Lafortune.from_params(params[0]),
        covariance=cov,
        error=float(chi),
        mean_error=float(chi) / lum.size,
        iterations=total_iter,
        converged=conv,
        n_lumitexels=int(lum.size),
        n_samples=prob.n_samples,
        robust_covariance=robust,
        history=history,
    )


def _sample_index(lt, lum):
    counts = lt.counts[lum]
    starts = lt.offsets[lum]
    first = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    return first + np.arange(counts.sum())


def _lm(prob, params, max_iter, ftol, xtol, history, reproject=None):
    """Projected Levenberg–Marquardt with Marquardt scaling and Nielsen's damping update.

    ``reproject(params)``, if given, recomputes ``prob.blend`` for trial parameters
    before they are scored (principal function analysis, §8.1); a rejected trial
    restores the previous blend.
    """
    if reproject is not None:
        reproject(params)
    chi, g, h, _ = prob.evaluate(params, 1)
    lam = 1e-3
    nu = 2.0
    converged = False
    it = 0
    pshape = params.shape
    while it < max_iter:
        it += 1
        d = np.maximum(np.diag(h), 1e-12 * max(np.max(np.diag(h)), 1e-300))
        a = h + lam * np.diag(d)
        try:
            step = -np.linalg.solve(a, g)
        except np.linalg.LinAlgError:
            step = -np.linalg.lstsq(a, g, rcond=None)[0]
        trial = _project(params + step.reshape(pshape), prob.fmax)
        delta = (trial - params).ravel()
        if not np.all(np.isfinite(delta)):
            lam *= nu
            nu *= 2.0
            continue
        saved = prob.blend
        if reproject is not None:
            reproject(trial)
        chi_t, g_t, h_t, _ = prob.evaluate(trial, 1)
        predicted = -(2.0 * delta @ g + delta @ h @ delta)
        actual = chi - chi_t
        if actual > 0.0 and np.isfinite(chi_t):
            rel_change = np.max(np.abs(delta) / (np.abs(params.ravel()) + 1e-12))
            rho = actual / predicted if predicted > 0 else 1.0
            params, chi, g, h = trial, chi_t, g_t, h_t
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            history.append(chi)
            if actual <= ftol * chi or rel_change <= xtol:
                converged = True
                break
        else:
            prob.blend = saved
            lam *= nu
            nu *= 2.0
            if lam > 1e16:
                converged = True  # no descent direction left: at a (projected) minimum
                break
    return params, chi, g, h, it, converged


# ------------------------------------------------------------------------ evaluation
def lumitexel_errors(
    lumitexels: LumitexelSet, brdfs, indices=None, s: float = 1.0, relative_floor: float = 0.0
) -> np.ndarray:
    """Eq. 6 error of every lumitexel under every BRDF.

    With ``relative_floor > 0`` every sample's error is divided by the square of the
    BRDF's predicted intensity, floored at ``relative_floor`` (the heteroscedastic
    weighting of :func:`fit_brdf`, in absolute units).

    Parameters
    ----------
    lumitexels : LumitexelSet
    brdfs : list of Lafortune (same lobe count)
    indices : (k,) int, optional
    s : float

    Returns
    -------
    errors : (k, len(brdfs)) float64
        ``errors[i, j] = E_{f_j}(L_{indices[i]})``.
    """
    lum, _ = _prepare(lumitexels, indices)
    brdfs = list(brdfs)
    if not brdfs:
        raise InputError("lumitexel_errors: no BRDFs given")
    shapes = {b.lobes for b in brdfs}
    if len(shapes) != 1:
        raise InputError("lumitexel_errors: all BRDFs need the same number of lobes")
    params = np.ascontiguousarray(np.stack([b.to_params() for b in brdfs]))
    out = np.empty((lum.size, len(brdfs)))
    lt = lumitexels
    _lumitexel_errors(
        lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, lum, params, float(s),
        float(relative_floor), out,
    )  # fmt: skip
    return out


def rms_error(lumitexels: LumitexelSet, brdfs, labels=None) -> float:
    """Plain RMS over all samples and channels of ``pred - obs`` (Table II's measure).

    ``labels[i]`` picks the BRDF of lumitexel ``i`` (default: the single BRDF).
    """
    brdfs = [brdfs] if isinstance(brdfs, Lafortune) else list(brdfs)
    n = lumitexels.n_lumitexels
    labels = np.zeros(n, dtype=np.int64) if labels is None else np.asarray(labels)
    if labels.shape != (n,):
        raise InputError(f"labels has shape {labels.shape}, expected ({n},)")
    if labels.min() < 0 or labels.max() >= len(brdfs):
        raise InputError(f"labels must index the {len(brdfs)} BRDFs")
    total = 0.0
    for j, b in enumerate(brdfs):
        idx = np.flatnonzero(labels == j)
        if idx.size == 0:
            continue
        e = lumitexel_errors(lumitexels, [b], idx)[:, 0]
        total += float(e @ lumitexels.counts[idx])
    return math.sqrt(total / (3.0 * lumitexels.n_samples))
