"""Normal maps from non-Lambertian reflectance (paper §9, Eq. 14–16).

Per lumitexel with at least ``min_samples`` samples, the normal direction and the blend
weights into the cluster's basis BRDFs are optimized together by Levenberg–Marquardt,
starting from the given (mesh) normal and the projection weights, minimizing the
Eq. 6 error between the measured samples and ``sum_k t_k f_k(u, v) u_z`` evaluated with
the trial normal.  The BRDFs are isotropic, so only the normal matters, not the
tangent frame (§9).

Parametrization: instead of the paper's azimuth/zenith (singular at the pole) every
step is taken in the tangent plane of the current normal,
``n' = normalize(n + a t + b b)``, with ``(t, b)`` the frame of :func:`tangent_frame`;
the derivative of the prediction with respect to ``(a, b)`` is ``grad_n . t`` and
``grad_n . b`` with the analytic normal gradient of the Lafortune model.  Weights are
kept non-negative by projection.

Safeguards (all counted in the result):

- a trial normal more than ``max_angle`` (default 30 degrees) from the mesh normal is
  rejected (the damping grows);
- a trial normal that faces away from any sample's light or view (``u.n <= 0`` or
  ``v.n <= 0``) is rejected;
- if the final fit is not significantly better than the start (mesh normal with
  projection weights; Akaike's criterion for the two normal parameters, ``penalty``),
  the mesh normal and the start weights are kept;
- lumitexels with fewer than ``min_samples`` samples keep their normal untouched.

Afterwards (§9) the cluster BRDFs are refitted with the new normals, the bases rebuilt,
every lumitexel projected again (and PFA run again if the input used it); this can be
iterated (``iterations``).  The RMS after the final projection is ``NF`` of Table II.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numba as nb
import numpy as np

from ._vecmath import vexp, vlog
from .clustering import Clustering
from .errors import InputError
from .fitting import _B_MIN, _EXP_MAX, CHUNK, _chunks, fit_brdf
from .lumitexels import LumitexelSet
from .projection import SVBRDF, _nnls_normal, _nnls_work, _stack, project

__all__ = ["fit_normals", "outcome_counts", "normal_fit"]

#: Status codes per lumitexel.
FITTED, KEPT, FEW = 0, 1, 2
#: Lumitexels per block of the normal-fitting kernel.
NBLOCK = 64


@nb.njit(cache=True, inline="always")
def _frame3(n0, n1, n2):
    sign = 1.0 if n2 >= 0.0 else -1.0
    a = -1.0 / (sign + n2)
    b = n0 * n1 * a
    return (1.0 + sign * n0 * n0 * a, sign * b, -sign * n0, b, sign + n1 * n1 * a, -n1)


@nb.njit(cache=True)
def _evaluate(basis, w, nrm, lt, vw, obs, sw, ns, alpha, want, t1, t2, h, g, jrow, e, geo, vec):
    """Eq. 6 error (sum over samples) of one lumitexel; H and g when ``want``.

    ``geo[0, 0]`` and ``geo[1, 0]`` receive ``p^T M r`` and ``p^T M p`` of the prediction
    ``p`` (for the best global scale of the weights: ``sigma = p^T M r / p^T M p``).

    The lobe powers of all samples, basis BRDFs, channels and lobes go through one
    vectorized ``log``/``exp`` pass.  Returns -1 when the normal faces away from a
    sample's light or view.
    """
    nbas = basis.shape[0]
    nl = (basis.shape[2] - 1) // 3
    npar = 2 + nbas
    uzs, vzs, uvs = geo[0], geo[1], geo[2]
    bb, lb, xx, vob, s1, s2 = vec[0], vec[1], vec[2], vec[3], vec[4], vec[5]
    for i in range(ns):
        uz = lt[i, 0] * nrm[0] + lt[i, 1] * nrm[1] + lt[i, 2] * nrm[2]
        vz = vw[i, 0] * nrm[0] + vw[i, 1] * nrm[1] + vw[i, 2] * nrm[2]
        if uz <= 0.0 or vz <= 0.0:
            return -1.0
        uzs[i] = uz
        vzs[i] = vz
        uvs[i] = lt[i, 0] * vw[i, 0] + lt[i, 1] * vw[i, 1] + lt[i, 2] * vw[i, 2]
    t = 0
    for i in range(ns):
        dxy = uvs[i] - uzs[i] * vzs[i]
        zz = uzs[i] * vzs[i]
        for k in range(nbas):
            for c in range(3):
                for j in range(nl):
                    bv = basis[k, c, 1 + 3 * j] * dxy + basis[k, c, 2 + 3 * j] * zz
                    bb[t] = bv if bv > _B_MIN else 1.0
                    t += 1
    vlog(bb, lb, s1, s2, t)
    t = 0
    for _i in range(ns):
        for k in range(nbas):
            for c in range(3):
                for j in range(nl):
                    xx[t] = min((basis[k, c, 3 + 3 * j] - 1.0) * lb[t], _EXP_MAX)
                    t += 1
    vexp(xx, vob, s1, t)
    if want:
        h[:, :] = 0.0
        g[:] = 0.0
    err = 0.0
    pmr = 0.0
    pmp = 0.0
    # M = W^T W with W = Id - gamma 1 1^T, gamma = (1 - sqrt(1 - 3 alpha)) / 3
    gamma = (1.0 - math.sqrt(1.0 - 3.0 * alpha)) / 3.0
    t = 0
    for i in range(ns):
        uz = uzs[i]
        vz = vzs[i]
        dxy = uvs[i] - uz * vz
        zz = uz * vz
        # d(f u_z)/dn = (f + u_z v_z dfdz) u + u_z^2 dfdz v, projected on t1, t2
        lt1 = lt[i, 0] * t1[0] + lt[i, 1] * t1[1] + lt[i, 2] * t1[2]
        lt2 = lt[i, 0] * t2[0] + lt[i, 1] * t2[1] + lt[i, 2] * t2[2]
        vt1 = vw[i, 0] * t1[0] + vw[i, 1] * t1[1] + vw[i, 2] * t1[2]
        vt2 = vw[i, 0] * t2[0] + vw[i, 1] * t2[1] + vw[i, 2] * t2[2]
        for c in range(3):
            jrow[c, 0] = 0.0
            jrow[c, 1] = 0.0
            e[c] = -obs[i, c]
        for k in range(nbas):
            wk = w[k]
            for c in range(3):
                f = basis[k, c, 0]
                dfdz = 0.0
                for j in range(nl):
                    cx = basis[k, c, 1 + 3 * j]
                    cz = basis[k, c, 2 + 3 * j]
                    if cx * dxy + cz * zz > _B_MIN:
                        v1 = vob[t]  # b^(N-1)
                        f += v1 * bb[t]
                        dfdz += basis[k, c, 3 + 3 * j] * v1 * (cz - cx)
                    t += 1
                val = f * uz
                e[c] += wk * val
                jrow[c, 2 + k] = val
                ca = wk * (f + zz * dfdz)
                cb = wk * uz * uz * dfdz
                jrow[c, 0] += ca * lt1 + cb * vt1
                jrow[c, 1] += ca * lt2 + cb * vt2
        wi = sw[i]
        esum = e[0] + e[1] + e[2]
        err += wi * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2] - alpha * esum * esum)
        p0 = e[0] + obs[i, 0]
        p1 = e[1] + obs[i, 1]
        p2 = e[2] + obs[i, 2]
        ps = p0 + p1 + p2
        os_ = obs[i, 0] + obs[i, 1] + obs[i, 2]
        pmr += wi * (p0 * obs[i, 0] + p1 * obs[i, 1] + p2 * obs[i, 2] - alpha * ps * os_)
        pmp += wi * (p0 * p0 + p1 * p1 + p2 * p2 - alpha * ps * ps)
        if want:
            # whiten rows and residual with W (scaled by sqrt(w_i)): H += (WJ)^T (WJ)
            sq = math.sqrt(wi)
            we0 = sq * (e[0] - gamma * esum)
            we1 = sq * (e[1] - gamma * esum)
            we2 = sq * (e[2] - gamma * esum)
            for p in range(npar):
                js = gamma * (jrow[0, p] + jrow[1, p] + jrow[2, p])
                jrow[0, p] = sq * (jrow[0, p] - js)
                jrow[1, p] = sq * (jrow[1, p] - js)
                jrow[2, p] = sq * (jrow[2, p] - js)
                g[p] += jrow[0, p] * we0 + jrow[1, p] * we1 + jrow[2, p] * we2
            for p in range(npar):
                for q in range(p, npar):
                    h[p, q] += (
                        jrow[0, p] * jrow[0, q] + jrow[1, p] * jrow[1, q] + jrow[2, p] * jrow[2, q]
                    )
    if want:
        for p in range(npar):
            for q in range(p):
                h[p, q] = h[q, p]
    geo[0, 0] = pmr
    geo[1, 0] = pmp
    return err


@nb.njit(cache=True)
def _damped_solve(h, g, lam, a, step, w):
    """Solve ``(H + lam diag(H)) step = -g`` by Cholesky; False if not positive definite.

    Weights at their bound 0 whose gradient pushes them below it are held fixed
    (projected Newton): their rows and columns are removed from the system.
    """
    npar = h.shape[0]
    dmax = 0.0
    for p in range(npar):
        dmax = max(dmax, h[p, p])
    for p in range(npar):
        for q in range(npar):
            a[p, q] = h[p, q]
        a[p, p] += lam * max(h[p, p], 1e-12 * dmax + 1e-300)
    for q in range(npar - 2):
        if w[q] <= 0.0 and g[2 + q] > 0.0:
            p = 2 + q
            for r in range(npar):
                a[p, r] = 0.0
                a[r, p] = 0.0
            a[p, p] = 1.0
    for p in range(npar):
        for q in range(p + 1):
            acc = a[p, q]
            for k in range(q):
                acc -= a[p, k] * a[q, k]
            if p == q:
                if acc <= 0.0:
                    return False
                a[p, p] = math.sqrt(acc)
            else:
                a[p, q] = acc / a[q, q]
    for p in range(npar):
        acc = -g[p]
        if p >= 2 and w[p - 2] <= 0.0 and g[p] > 0.0:
            acc = 0.0
        for k in range(p):
            acc -= a[p, k] * step[k]
        step[p] = acc / a[p, p]
    for p in range(npar - 1, -1, -1):
        acc = step[p]
        for k in range(p + 1, npar):
            acc -= a[k, p] * step[k]
        step[p] = acc / a[p, p]
    return True


@nb.njit(cache=True)
def _lm_from(basis, n, w, n0, lt, vw, obs, sw, ns, alpha, cos_max, max_iter, ftol, wk):
    """LM from normal ``n`` and weights ``w`` (both updated in place); returns the error.

    Returns -1 when the start faces away from a sample.
    """
    h, g, a, step, t1, t2, nt, wt, jrow, ev, geo, vec, h2, g2, u1, u2, gw, hw, nwork = wk
    nbas = w.shape[0]
    npar = 2 + nbas
    t1[0], t1[1], t1[2], t2[0], t2[1], t2[2] = _frame3(n[0], n[1], n[2])
    e_cur = _evaluate(
        basis, w, n, lt, vw, obs, sw, ns, alpha, True, t1, t2, h, g, jrow, ev, geo, vec
    )
    if e_cur < 0.0:
        return -1.0
    # optimal non-negative weights at the start normal: G = H_ww, h = G w - g_w
    for p in range(nbas):
        acc = -g[2 + p]
        for q in range(nbas):
            gw[p, q] = h[2 + p, 2 + q]
            acc += h[2 + p, 2 + q] * w[q]
        hw[p] = acc
    if _nnls_normal(gw, hw, wt, 0.0, nwork):
        e_w = _evaluate(basis, wt, n, lt, vw, obs, sw, ns, alpha, True, t1, t2, h2, g2,
                        jrow, ev, geo, vec)  # fmt: skip
        if 0.0 <= e_w < e_cur:
            e_cur = e_w
            for q in range(nbas):
                w[q] = wt[q]
            for p in range(npar):
                g[p] = g2[p]
                for q in range(npar):
                    h[p, q] = h2[p, q]
    lam = 1e-3
    for _it in range(max_iter):
        if not _damped_solve(h, g, lam, a, step, w):
            lam *= 10.0
            if lam > 1e12:
                break
            continue
        for d in range(3):
            nt[d] = n[d] + step[0] * t1[d] + step[1] * t2[d]
        nn = math.sqrt(nt[0] ** 2 + nt[1] ** 2 + nt[2] ** 2)
        for d in range(3):
            nt[d] /= nn
        for q in range(nbas):
            wt[q] = max(w[q] + step[2 + q], 0.0)
        e_t = -1.0
        if nt[0] * n0[0] + nt[1] * n0[1] + nt[2] * n0[2] >= cos_max:  # max deviation
            # H and g at the trial point come with its error (one pass per iteration)
            u1[0], u1[1], u1[2], u2[0], u2[1], u2[2] = _frame3(nt[0], nt[1], nt[2])
            e_t = _evaluate(basis, wt, nt, lt, vw, obs, sw, ns, alpha, True, u1, u2, h2, g2,
                            jrow, ev, geo, vec)  # fmt: skip
        if e_t >= 0.0 and e_t < e_cur:  # e_t < 0: faces away from a light or view
            small = abs(step[0]) < 1e-9 and abs(step[1]) < 1e-9
            for q in range(nbas):
                small = small and abs(wt[q] - w[q]) <= 1e-9 * (abs(w[q]) + 1e-12)
            done = small or e_cur - e_t <= ftol * e_cur
            e_cur = e_t
            for d in range(3):
                n[d] = nt[d]
                t1[d] = u1[d]
                t2[d] = u2[d]
            for q in range(nbas):
                w[q] = wt[q]
            for p in range(npar):
                g[p] = g2[p]
                for q in range(npar):
                    h[p, q] = h2[p, q]
            lam = max(lam * 0.3, 1e-9)
            if done:
                break
        else:
            # a rejected step that was already tiny: at the (projected) minimum
            tiny = abs(step[0]) < 1e-8 and abs(step[1]) < 1e-8
            for q in range(nbas):
                tiny = tiny and abs(wt[q] - w[q]) <= 1e-8 * (abs(w[q]) + 1e-12)
            lam *= 10.0
            if tiny or lam > 1e12:
                break
    return e_cur


@nb.njit(cache=True, parallel=True)
def _normal_kernel(
    offsets, normal, light, view, refl, sweight, lum, basis_idx, bases, weights, starts, s,
    min_samples, cos_max, max_iter, ftol, penalty, out_n, out_w, status, err0, err1,
):  # fmt: skip
    """Per lumitexel ``lum[ii]``: LM over (tangent offset a, b; weights) — see module doc.

    Start normals: the mesh normal, the half vector of the brightest sample, and
    ``starts[ii]`` when it is non-zero; LM runs from the one with the lowest error
    after scaling the start weights by their best common factor.
    """
    alpha = (1.0 - s) / 3.0
    nbas = bases.shape[1]
    nl = (bases.shape[3] - 1) // 3
    npar = 2 + nbas
    k = lum.shape[0]
    maxs = 0
    for ii in range(k):
        maxs = max(maxs, offsets[lum[ii] + 1] - offsets[lum[ii]])
    nblocks = (k + NBLOCK - 1) // NBLOCK
    for blk in nb.prange(nblocks):
        lt = np.empty((maxs, 3))
        vw = np.empty((maxs, 3))
        obs = np.empty((maxs, 3))
        sw = np.empty(maxs)
        nvec = max(maxs * nbas * 3 * nl, 1)
        wk = (
            np.empty((npar, npar)), np.empty(npar), np.empty((npar, npar)), np.empty(npar),
            np.empty(3), np.empty(3), np.empty(3), np.empty(nbas),
            np.empty((3, npar)), np.empty(3), np.empty((3, maxs)), np.empty((6, nvec)),
            np.empty((npar, npar)), np.empty(npar), np.empty(3), np.empty(3),
            np.empty((nbas, nbas)), np.empty(nbas), _nnls_work(nbas),
        )  # fmt: skip
        n0 = np.empty(3)
        n = np.empty(3)
        w = np.empty(nbas)
        w0 = np.empty(nbas)
        cand = np.empty((3, 3))
        hv = np.empty(3)
        for ii in range(blk * NBLOCK, min((blk + 1) * NBLOCK, k)):
            l = lum[ii]
            basis = bases[basis_idx[ii]]
            ns = offsets[l + 1] - offsets[l]
            for d in range(3):
                n0[d] = np.float64(normal[l, d])
            nn = math.sqrt(n0[0] ** 2 + n0[1] ** 2 + n0[2] ** 2)
            for d in range(3):
                n0[d] /= nn
                out_n[ii, d] = n0[d]
            for q in range(nbas):
                w0[q] = max(weights[ii, q], 0.0)
                out_w[ii, q] = w0[q]
            bright = 0
            ybest = -1.0
            for j in range(ns):
                y = 0.0
                for d in range(3):
                    lt[j, d] = light[offsets[l] + j, d]
                    vw[j, d] = view[offsets[l] + j, d]
                    obs[j, d] = refl[offsets[l] + j, d]
                    y += obs[j, d]
                sw[j] = sweight[offsets[l] + j]
                if y > ybest:
                    ybest = y
                    bright = j
            for d in range(3):
                n[d] = n0[d]
            e_start = _evaluate(basis, w0, n0, lt, vw, obs, sw, ns, alpha, False, wk[4], wk[5],
                                wk[0], wk[1], wk[8], wk[9], wk[10], wk[11])  # fmt: skip
            pmr0 = wk[10][0, 0]
            pmp0 = wk[10][1, 0]
            err0[ii] = e_start / ns
            err1[ii] = e_start / ns
            if ns < min_samples or e_start < 0.0:
                status[ii] = FEW if ns < min_samples else KEPT
                continue
            # candidate starts: mesh normal, half vector of the brightest sample, given
            ncand = 0
            hn = 0.0
            for d in range(3):
                hv[d] = lt[bright, d] + vw[bright, d]
                hn += hv[d] * hv[d]
            hn = math.sqrt(hn)
            for d in range(3):
                cand[0, d] = n0[d]
                cand[1, d] = hv[d] / hn if hn > 0.0 else n0[d]
                cand[2, d] = starts[ii, d]
            ncand = 3 if starts[ii, 0] ** 2 + starts[ii, 1] ** 2 + starts[ii, 2] ** 2 > 0.5 else 2
            # pick the start with the lowest error at the best global weight scale
            best_start = -1
            best_e = 1e300
            sigma_best = 1.0
            for ci in range(ncand):
                if cand[ci, 0] * n0[0] + cand[ci, 1] * n0[1] + cand[ci, 2] * n0[2] < cos_max:
                    continue
                for d in range(3):
                    n[d] = cand[ci, d]
                if ci == 0:  # the mesh normal: already evaluated
                    e1, pmr, pmp = e_start, pmr0, pmp0
                else:
                    e1 = _evaluate(basis, w0, n, lt, vw, obs, sw, ns, alpha, False, wk[4],
                                   wk[5], wk[0], wk[1], wk[8], wk[9], wk[10], wk[11])  # fmt: skip
                    pmr = wk[10][0, 0]
                    pmp = wk[10][1, 0]
                if e1 < 0.0:
                    continue
                sig = pmr / pmp if pmp > 0.0 else 1.0
                if sig <= 0.0:
                    sig = 1.0
                es = e1 - 2.0 * (sig - 1.0) * pmr + (sig * sig - 1.0) * pmp
                if es < best_e:
                    best_e = es
                    best_start = ci
                    sigma_best = sig
            best = e_start
            found = False
            if best_start >= 0:
                for d in range(3):
                    n[d] = cand[best_start, d]
                for q in range(nbas):
                    w[q] = w0[q] * sigma_best
                e = _lm_from(
                    basis, n, w, n0, lt, vw, obs, sw, ns, alpha, cos_max, max_iter, ftol, wk
                )
                if e >= 0.0 and e < best:
                    best = e
                    found = True
                    for d in range(3):
                        out_n[ii, d] = n[d]
                    for q in range(nbas):
                        out_w[ii, q] = w[q]
            # accept only a significant improvement (Akaike: two more parameters)
            if found and best > e_start * math.exp(-2.0 * penalty * 2.0 / (3.0 * ns)):
                found = False
                for d in range(3):
                    out_n[ii, d] = n0[d]
                for q in range(nbas):
                    out_w[ii, q] = w0[q]
            if found:
                status[ii] = FITTED
                err1[ii] = best / ns
            else:
                status[ii] = KEPT


def normal_fit(
    lumitexels: LumitexelSet,
    svbrdf: SVBRDF,
    *,
    s: float = 1.0,
    min_samples: int = 3,
    max_angle: float = 30.0,
    max_iter: int = 30,
    ftol: float = 1e-10,
    starts=None,
    weighting: str = "uniform",
    penalty: float = 1.0,
):
    """One pass of per-lumitexel normal fitting (§9, Eq. 16), without refits.

    Parameters
    ----------
    lumitexels : LumitexelSet
        Its ``normal`` array is the start (mesh) normal.
    svbrdf : SVBRDF
        Bases and start weights (from :func:`lumitexel.project`).
    s : float
        Intensity weight of Eq. 6.
    min_samples : int
        Lumitexels with fewer samples keep their normal.
    max_angle : float
        Largest deviation from the start normal, degrees.
    max_iter, ftol
        LM iterations per lumitexel and relative-decrease stop.
    penalty : float
        Model-selection penalty for keeping a fitted normal: it must lower the error by
        more than ``exp(-4 penalty / (3 ns))`` (``penalty = 1``, the default: Akaike's
        criterion for two extra parameters over ``3 ns`` residuals; 0: any improvement,
        which with few samples lets the normal fit noise).
    starts : (n, 3) float, optional
        Extra start normals (e.g. a photometric-stereo estimate); rows of zeros are
        skipped.  The mesh normal and the half vector of each lumitexel's brightest
        sample are always tried; the lowest error wins.

    Returns
    -------
    normals : (n, 3) float64
        Unit normals.
    weights : (n, m) float64
    status : (n,) int8
        0 fitted, 1 kept (fit not better or start invalid), 2 too few samples.
    errors : (n, 2) float64
        Eq. 6 error before and after.
    """
    lt = lumitexels
    n = lt.n_lumitexels
    if svbrdf.labels.shape != (n,):
        raise InputError(f"the SVBRDF has {svbrdf.labels.size} lumitexels, the set {n}")
    if min_samples < 1:
        raise InputError(f"min_samples must be >= 1, got {min_samples}")
    if not 0.0 < max_angle <= 90.0:
        raise InputError(f"max_angle must be in (0, 90] degrees, got {max_angle}")
    m = svbrdf.basis_size
    lobes = {b.lobes for basis in svbrdf.bases for b in basis}
    if len(lobes) != 1:
        raise InputError("all basis BRDFs need the same number of lobes")
    # pad every basis to m BRDFs with the zero BRDF (rho_d = Cx = Cz = 0: value 0)
    pc = 1 + 3 * lobes.pop()
    bases = np.zeros((len(svbrdf.bases), m, 3, pc))
    bases[:, :, :, 3::3] = 1.0
    for c, basis in enumerate(svbrdf.bases):
        bases[c, : len(basis)] = _stack(basis)
    weights = np.zeros((n, m))
    weights[:] = svbrdf.weights
    out_n = np.empty((n, 3))
    out_w = np.empty((n, m))
    status = np.empty(n, dtype=np.int8)
    err = np.empty((n, 2))
    lum = np.arange(n, dtype=np.int64)
    labels = svbrdf.labels.astype(np.int64)
    if weighting == "uniform":
        sweight = np.ones(lt.n_samples)
    elif weighting == "observed":
        y = lt.reflectance.astype(np.float64).mean(axis=1)
        sweight = 1.0 / np.maximum(y, 0.05 * y.mean()) ** 2
    else:
        raise InputError(f"weighting must be 'uniform' or 'observed', got {weighting!r}")
    if starts is None:
        starts = np.zeros((n, 3))
    starts = np.ascontiguousarray(starts, dtype=np.float64)
    if starts.shape != (n, 3):
        raise InputError(f"starts has shape {starts.shape}, expected ({n}, 3)")
    cos_max = math.cos(math.radians(max_angle))
    for a, b in _chunks(n, CHUNK):
        _normal_kernel(
            lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, sweight, lum[a:b],
            labels[a:b], bases, weights[a:b], starts[a:b], float(s), int(min_samples), cos_max,
            int(max_iter), ftol, float(penalty),
            out_n[a:b], out_w[a:b], status[a:b], err[a:b, 0], err[a:b, 1],
        )  # fmt: skip
    return out_n, out_w, status, err


def outcome_counts(status) -> dict:
    """Counts of the per-lumitexel outcomes of :func:`normal_fit`."""
    status = np.asarray(status)
    return {
        "fitted": int(np.sum(status == FITTED)),
        "kept": int(np.sum(status == KEPT)),
        "few_samples": int(np.sum(status == FEW)),
    }


def fit_normals(
    lumitexels: LumitexelSet,
    svbrdf: SVBRDF,
    iterations: int = 1,
    *,
    s: float = 1.0,
    weighting: str = "uniform",
    refit_weighting: str = "uniform",
    penalty: float = 1.0,
    min_samples: int = 3,
    max_angle: float = 30.0,
    max_iter: int = 30,
    pfa: bool | None = None,
    starts=None,
    progress: Callable[[str], None] | None = None,
) -> SVBRDF:
    """Fit a normal per lumitexel, refit the clusters and project again (§9).

    Parameters
    ----------
    lumitexels : LumitexelSet
        With the mesh normals.
    svbrdf : SVBRDF
        Result of :func:`lumitexel.project` on the same set.
    iterations : int
        Rounds of normal fit -> cluster refit -> projection.
    pfa : bool, optional
        Run PFA in the re-projection (default: as the input SVBRDF did).
    s, min_samples, max_angle, max_iter, starts
        See :func:`normal_fit`; ``starts="rushmeier"`` uses the Rushmeier et al.
        photometric-stereo normals as extra start candidates.

    Returns
    -------
    SVBRDF
        With ``normals`` (n, 3), ``rms["NF"]`` and ``normal_fit`` counts in
        ``parameters``.
    """
    if iterations < 1:
        raise InputError(f"iterations must be >= 1, got {iterations}")
    say = progress or (lambda msg: None)
    if svbrdf.cluster_brdfs is None:
        raise InputError("the SVBRDF holds no cluster BRDFs (needed for the refit)")
    use_pfa = bool(svbrdf.parameters.get("pfa", True)) if pfa is None else bool(pfa)
    params = dict(svbrdf.parameters)
    current = svbrdf
    lt = lumitexels
    counts = {}
    if isinstance(starts, str):
        from . import baselines

        if starts not in ("rushmeier", "woodham"):
            raise InputError(f"starts must be 'rushmeier', 'woodham' or an array, got {starts!r}")
        est, _, ok = getattr(baselines, starts)(lumitexels)
        starts = np.where(ok[:, None], est, 0.0)
    for it in range(iterations):
        normals, _, status, _ = normal_fit(
            lt, current, s=s, min_samples=min_samples, max_angle=max_angle, max_iter=max_iter,
            starts=starts, weighting=weighting, penalty=penalty,
        )  # fmt: skip
        counts = outcome_counts(status)
        say(f"normal fit {it + 1}: {counts['fitted']} fitted, {counts['kept']} kept, "
            f"{counts['few_samples']} with too few samples")  # fmt: skip
        lt = replace_normals(lt, normals)
        # refit the cluster BRDFs with the new normals (§9), then project again
        brdfs = []
        for c, brdf in enumerate(current.cluster_brdfs):
            idx = np.flatnonzero(current.labels == c)
            fit = fit_brdf(lt, idx, init=brdf, s=s, weighting=refit_weighting) if idx.size else None
            brdfs.append(fit.brdf if fit is not None else brdf)
        clustering = Clustering(
            current.labels,
            brdfs,
            np.zeros(len(brdfs)),
            np.bincount(current.labels, minlength=len(brdfs)),
        )
        current = project(
            lt, clustering, basis_size=svbrdf.basis_size, pfa=use_pfa, s=s,
            variant=params.get("variant", 0.2), neighbours=params.get("neighbours", 6),
            pfa_iterations=params.get("pfa_iterations", 30),
            pfa_lumitexels=params.get("pfa_lumitexels", 20000), seed=params.get("seed", 0),
        )  # fmt: skip
    rms = dict(svbrdf.rms)
    rms["NF"] = current.rms_error(lt)
    say(f"NF-RMS {rms['NF']:.5g}")
    params["normal_fit"] = {
        "iterations": int(iterations), "min_samples": int(min_samples),
        "max_angle": float(max_angle), **counts,
    }  # fmt: skip
    return replace(
        current,
        rms=rms,
        normals=lt.normal.astype(np.float32),
        parameters=params,
    )


def replace_normals(lumitexels: LumitexelSet, normals) -> LumitexelSet:
    """A copy of the set with other normals (validated; the sample arrays are shared)."""
    nrm = np.asarray(normals, dtype=np.float64)
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    return LumitexelSet(
        offsets=lumitexels.offsets,
        position=lumitexels.position,
        normal=nrm,
        light=lumitexels.light,
        view=lumitexels.view,
        reflectance=lumitexels.reflectance,
        image=lumitexels.image,
        texel=lumitexels.texel,
        origin=lumitexels.origin,
    )
