"""Variable-projection kernels of the per-lumitexel normal fit (§9, :mod:`lumitexel.normals`)."""

from __future__ import annotations

import math
from collections import namedtuple

import numba as nb
import numpy as np

from . import FASTMATH
from .nnls import NEGLIGIBLE, PIVOT_RTOL, chol_append, drop_negligible, nnls_normal, nnls_work
from .samples import B_MIN, EXP_MAX
from .vecmath import vexp, vlog

#: Status codes per lumitexel (``FAILED``: the fit gave no finite unit normal, or the
#: kernel never reached the lumitexel; its start normal and weights are kept: set by
#: ``normals._independent_fit``, which checks every row the kernel hands back).
FITTED, KEPT, FEW, FAILED = 0, 1, 2, 3
#: Lumitexels per block of the normal-fitting kernel.
NBLOCK = 64
#: Largest normal step of one LM iteration, radians.
MAX_STEP = 0.1

#: Work arrays of :func:`vp_eval` (from :func:`eval_work`): the whitened design ``A``
#: and its tangent derivatives ``Da``, ``Db`` (m, 3 ns); ``geo`` (6, 3 ns) with the rows
#: :data:`UZ`, :data:`VZ`, :data:`DXY` (per sample) and :data:`RES`, :data:`JA`,
#: :data:`JB` (per residual row); ``vec`` (7, ns 3 m l) with the rows :data:`BB` (lobe
#: bases), :data:`LB` (their logs), :data:`XX` (exponents), :data:`VOB` (powers),
#: :data:`S1`, :data:`S2` (vecmath scratch) and :data:`MK` (cut-off mask) per (sample,
#: lobe term); the NNLS system ``gm`` (m, m), ``hv`` (m,), its work ``nnls`` and ``yb``
#: (m,).  Few fields, because numba passes the tuple by value on every call.
EvalWork = namedtuple("EvalWork", ["A", "Da", "Db", "geo", "vec", "gm", "hv", "nnls", "yb"])
#: Rows of ``EvalWork.geo``.
UZ, VZ, DXY, RES, JA, JB = range(6)
#: Rows of ``EvalWork.vec``.
BB, LB, XX, VOB, S1, S2, MK = range(7)
#: LM state of :func:`vp_lm` (from :func:`step_state`): the Gauss–Newton matrix ``hh``
#: (2, 2), gradient ``gg`` (2,) and tangent frame ``t1``, ``t2`` (3,) at the current
#: normal, and the same of a trial (``h2``, ``g2``, ``u1``, ``u2``) with its normal
#: ``nt`` (3,) and weights ``wt`` (m,).
StepState = namedtuple("StepState", ["hh", "gg", "h2", "g2", "t1", "t2", "u1", "u2", "nt", "wt"])


@nb.njit(cache=True)
def eval_work(nbas, ns, nvec):
    """:class:`EvalWork` for ``nbas`` basis BRDFs, ``ns`` samples, ``nvec`` lobe terms.

    ``nvec`` is at least ``ns`` times the number of (BRDF, channel, lobe) terms.
    """
    nr = 3 * ns
    return EvalWork(
        np.empty((nbas, nr)), np.empty((nbas, nr)), np.empty((nbas, nr)), np.empty((6, nr)),
        np.empty((7, nvec)), np.empty((nbas, nbas)), np.empty(nbas), nnls_work(nbas),
        np.empty(nbas),
    )  # fmt: skip


@nb.njit(cache=True)
def step_state(nbas):
    """:class:`StepState` for ``nbas`` basis BRDFs."""
    return StepState(
        np.empty((2, 2)), np.empty(2), np.empty((2, 2)), np.empty(2), np.empty(3),
        np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(nbas),
    )  # fmt: skip


@nb.njit(cache=True)
def whitening(s):
    """``gamma`` of the whitening ``W = I - gamma 1 1^T`` (``W^T W = M``, the Eq. 6 metric
    with intensity weight ``s``) that :func:`load_samples` applies per sample."""
    alpha = (1.0 - s) / 3.0
    return (1.0 - math.sqrt(1.0 - 3.0 * alpha)) / 3.0


@nb.njit(cache=True)
def most_samples(offsets, lum, least):
    """The largest sample count of the lumitexels ``lum`` (at least ``least``): the size
    of the kernels' per-block buffers (:func:`fit_buffers`)."""
    maxs = least
    for ii in range(lum.shape[0]):
        maxs = max(maxs, offsets[lum[ii] + 1] - offsets[lum[ii]])
    return maxs


@nb.njit(cache=True)
def fit_buffers(maxs, nbas, nlob):
    """Per-block work arrays of the normal-fitting kernels for up to ``maxs`` samples of
    ``nbas`` basis BRDFs with ``nlob`` lobe terms each: ``(lt, vw, yw, sq, wk, st)``, the
    samples' light and view directions (maxs, 3), whitened observations (3 maxs,) and
    weight roots (maxs,) of :func:`load_samples`, an :class:`EvalWork` and a
    :class:`StepState`."""
    return (np.empty((maxs, 3)), np.empty((maxs, 3)), np.empty(3 * maxs), np.empty(maxs),
            eval_work(nbas, maxs, max(maxs * nlob, 1)), step_state(nbas))  # fmt: skip


@nb.njit(cache=True, inline="always")
def frame3(n0, n1, n2):
    sign = 1.0 if n2 >= 0.0 else -1.0
    a = -1.0 / (sign + n2)
    b = n0 * n1 * a
    return (1.0 + sign * n0 * n0 * a, sign * b, -sign * n0, b, sign + n1 * n1 * a, -n1)


@nb.njit(cache=True, fastmath=FASTMATH, inline="always")
def design(rho, lob, nl, ns, nbas, nt, uzs, vzs, lt, vw, t1, t2, mk, vob, bb, sq, gamma, A,
           Da, Db):  # fmt: skip
    """Rows of the whitened design ``A`` and its tangent derivatives (see :func:`vp_eval`)."""
    for i in range(ns):
        uz = uzs[i]
        zz = uz * vzs[i]
        lt1 = lt[i, 0] * t1[0] + lt[i, 1] * t1[1] + lt[i, 2] * t1[2]
        lt2 = lt[i, 0] * t2[0] + lt[i, 1] * t2[1] + lt[i, 2] * t2[2]
        vt1 = vw[i, 0] * t1[0] + vw[i, 1] * t1[1] + vw[i, 2] * t1[2]
        vt2 = vw[i, 0] * t2[0] + vw[i, 1] * t2[1] + vw[i, 2] * t2[2]
        o = i * nt
        for k in range(nbas):
            for c in range(3):
                kc = 3 * k + c
                f = rho[kc]
                dfdz = 0.0
                for j in range(nl):
                    t = kc * nl + j
                    v1 = mk[o + t] * vob[o + t]  # b^(N-1), 0 where the lobe is cut off
                    f += v1 * bb[o + t]
                    dfdz += lob[2, t] * v1 * (lob[1, t] - lob[0, t])
                # d(f u_z)/dn = (f + u_z v_z dfdz) u + u_z^2 dfdz v
                ca = f + zz * dfdz
                cb = uz * uz * dfdz
                r = 3 * i + c
                A[k, r] = f * uz
                Da[k, r] = ca * lt1 + cb * vt1
                Db[k, r] = ca * lt2 + cb * vt2
        if gamma != 0.0 or sq[i] != 1.0:  # whiten the sample's three rows
            for k in range(nbas):
                for X in (A, Da, Db):
                    js = gamma * (X[k, 3 * i] + X[k, 3 * i + 1] + X[k, 3 * i + 2])
                    for c in range(3):
                        X[k, 3 * i + c] = sq[i] * (X[k, 3 * i + c] - js)


@nb.njit(cache=True, fastmath=FASTMATH)
def sample_design(rho, lob, nrm, t1, t2, lt, vw, sq, ns, gamma, wk):
    """The whitened design ``wk.A`` of the ``ns`` samples at normal ``nrm`` and its
    derivatives ``wk.Da``, ``wk.Db`` along ``t1``, ``t2`` (:func:`design`); False (nothing
    written) when the normal faces away from a sample's light or view."""
    A, Da, Db = wk.A, wk.Da, wk.Db
    nkc = rho.shape[0]
    nbas = nkc // 3
    nt = lob.shape[1]
    nl = nt // nkc
    geo, vec = wk.geo, wk.vec
    uzs, vzs, dxys = geo[UZ], geo[VZ], geo[DXY]
    bb, lb, xx, vob, s1, s2, mk = vec[BB], vec[LB], vec[XX], vec[VOB], vec[S1], vec[S2], vec[MK]
    for i in range(ns):
        uz = lt[i, 0] * nrm[0] + lt[i, 1] * nrm[1] + lt[i, 2] * nrm[2]
        vz = vw[i, 0] * nrm[0] + vw[i, 1] * nrm[1] + vw[i, 2] * nrm[2]
        if uz <= 0.0 or vz <= 0.0:
            return False
        uzs[i] = uz
        vzs[i] = vz
        dxys[i] = lt[i, 0] * vw[i, 0] + lt[i, 1] * vw[i, 1] + lt[i, 2] * vw[i, 2] - uz * vz
    # lobe bases b = Cx (u.v - u_z v_z) + Cz u_z v_z of every sample, BRDF, channel, lobe
    for i in range(ns):
        dxy = dxys[i]
        zz = uzs[i] * vzs[i]
        o = i * nt
        for t in range(nt):
            bv = lob[0, t] * dxy + lob[1, t] * zz
            ok = bv > B_MIN
            bb[o + t] = bv if ok else 1.0
            mk[o + t] = 1.0 if ok else 0.0
    m = ns * nt
    vlog(bb, lb, s1, s2, m)
    for i in range(ns):
        o = i * nt
        for t in range(nt):
            xx[o + t] = min((lob[2, t] - 1.0) * lb[o + t], EXP_MAX)
    vexp(xx, vob, s1, m)
    if nl == 1:  # constant lobe count: the lobe loop folds away (-14 % per evaluation)
        design(rho, lob, 1, ns, nbas, nt, uzs, vzs, lt, vw, t1, t2, mk, vob, bb, sq, gamma,
               A, Da, Db)  # fmt: skip
    else:
        design(rho, lob, nl, ns, nbas, nt, uzs, vzs, lt, vw, t1, t2, mk, vob, bb, sq, gamma,
               A, Da, Db)  # fmt: skip
    return True


@nb.njit(cache=True, fastmath=FASTMATH)
def residual_sums(A, Da, Db, yw, w, nbas, nr, res, ja, jb):
    """The residual ``res = A^T w - y`` and its tangent derivatives ``ja = Da^T w``,
    ``jb = Db^T w`` (nr,), and their sums ``(|res|^2, ja.ja, ja.jb, jb.jb, ja.res,
    jb.res)``: the error, the Gauss–Newton matrix and the gradient at weights ``w``."""
    for r in range(nr):
        res[r] = -yw[r]
        ja[r] = 0.0
        jb[r] = 0.0
    for k in range(nbas):
        wk_ = w[k]
        if wk_ == 0.0:
            continue
        for r in range(nr):
            res[r] += A[k, r] * wk_
            ja[r] += Da[k, r] * wk_
            jb[r] += Db[k, r] * wk_
    err = 0.0
    j00 = 0.0
    j01 = 0.0
    j11 = 0.0
    g0 = 0.0
    g1 = 0.0
    for r in range(nr):
        err += res[r] * res[r]
        j00 += ja[r] * ja[r]
        j01 += ja[r] * jb[r]
        j11 += jb[r] * jb[r]
        g0 += ja[r] * res[r]
        g1 += jb[r] * res[r]
    return err, j00, j01, j11, g0, g1


@nb.njit(cache=True, fastmath=FASTMATH)
def vp_eval(rho, lob, nrm, t1, t2, lt, vw, yw, sq, ns, gamma, w, hh, gg, wk):
    """Variable-projection evaluation at one normal (weights eliminated by NNLS).

    ``rho`` (3 m,) holds the basis BRDFs' diffuse terms per (BRDF, channel), ``lob``
    (3, 3 m l) their lobes' ``Cx``, ``Cz``, ``N`` per (BRDF, channel, lobe).  Builds
    the whitened design ``A`` (rows: basis BRDFs, columns: sample x channel,
    ``A[k] = f_k u_z``) and its derivatives along ``t1``, ``t2``; solves the
    non-negative weights ``w`` by NNLS; returns the Eq. 6 error ``|A^T w - y|^2`` and
    the Gauss–Newton matrix ``hh`` (2, 2) and gradient ``gg`` (2,) of the reduced
    problem in Kaufman's form: ``J = (I - P_A) dA w`` with ``P_A`` the projector on the
    passive weights' rows.  Returns -1 when the normal faces away from a sample's light
    or view.
    """
    A, gm, hv, nwork, yb = wk.A, wk.gm, wk.hv, wk.nnls, wk.yb
    nbas = rho.shape[0] // 3
    res, ja, jb = wk.geo[RES], wk.geo[JA], wk.geo[JB]
    if not sample_design(rho, lob, nrm, t1, t2, lt, vw, sq, ns, gamma, wk):
        return -1.0
    Da, Db = wk.Da, wk.Db
    nr = 3 * ns
    # NNLS for the weights: G = A A^T, h = A y
    yy = 0.0
    for r in range(nr):
        yy += yw[r] * yw[r]
    for p in range(nbas):
        acc = 0.0
        for r in range(nr):
            acc += A[p, r] * yw[r]
        hv[p] = acc
        for q in range(p, nbas):
            acc = 0.0
            for r in range(nr):
                acc += A[p, r] * A[q, r]
            gm[p, q] = acc
            gm[q, p] = acc
    drop_negligible(gm, hv, NEGLIGIBLE * yy)  # basis BRDFs predicting nothing here
    nnls_normal(gm, hv, w, 0.0, nwork)
    err, j00, j01, j11, g0, g1 = residual_sums(A, Da, Db, yw, w, nbas, nr, res, ja, jb)
    # Kaufman: subtract the part of J in the span of the passive rows of A,
    # J^T P J = |L^-1 B|^2 with B = A_P J and L the Cholesky factor of G_PP (NNLS's own
    # factor routine and pivot test; its work arrays are free again here)
    _, _, _, chol, idx, ya, invd = nwork
    gmax = 0.0
    for k in range(nbas):
        gmax = max(gmax, gm[k, k])
    npas = 0
    for p in range(nbas):
        if w[p] > 0.0:
            idx[npas] = p
            if not chol_append(gm, idx, npas, chol, invd, PIVOT_RTOL * gmax):
                npas = 0  # (nearly) dependent passive set: keep the plain J^T J
                break
            npas += 1
    for a in range(npas):
        p = idx[a]
        za = 0.0
        zb = 0.0
        for r in range(nr):
            za += A[p, r] * ja[r]
            zb += A[p, r] * jb[r]
        for k in range(a):
            za -= chol[a, k] * ya[k]
            zb -= chol[a, k] * yb[k]
        ya[a] = za * invd[a]
        yb[a] = zb * invd[a]
        j00 -= ya[a] * ya[a]
        j01 -= ya[a] * yb[a]
        j11 -= yb[a] * yb[a]
    hh[0, 0] = max(j00, 0.0)
    hh[0, 1] = j01
    hh[1, 0] = j01
    hh[1, 1] = max(j11, 0.0)
    gg[0] = g0
    gg[1] = g1
    return err


@nb.njit(cache=True, fastmath=FASTMATH)
def held_eval(rho, lob, nrm, t1, t2, lt, vw, yw, sq, ns, gamma, w, hh, gg, wk, held):
    """Evaluation at one normal with the weights held at ``held`` (m,) (copied to ``w``):
    the Eq. 6 error ``|A^T w - y|^2``, the Gauss–Newton matrix ``hh`` (2, 2) and gradient
    ``gg`` (2,) of ``J = dA w`` (no weight to eliminate); -1 when the normal faces away
    from a sample's light or view.  The fit of a lumitexel with fewer samples than basis
    BRDFs, whose weights its samples do not determine (:func:`held_kernel`)."""
    if not sample_design(rho, lob, nrm, t1, t2, lt, vw, sq, ns, gamma, wk):
        return -1.0
    A, Da, Db = wk.A, wk.Da, wk.Db
    res, ja, jb = wk.geo[RES], wk.geo[JA], wk.geo[JB]
    nr = 3 * ns
    for k in range(held.shape[0]):
        w[k] = held[k]
    err, j00, j01, j11, g0, g1 = residual_sums(A, Da, Db, yw, w, w.shape[0], nr, res, ja, jb)
    hh[0, 0] = j00
    hh[0, 1] = j01
    hh[1, 0] = j01
    hh[1, 1] = j11
    gg[0] = g0
    gg[1] = g1
    return err


@nb.njit(cache=True)
def accept_trial(n, w, n_trial, st):
    """Take a trial as the current state: ``n = n_trial`` (3,), ``w = st.wt`` (m,), and
    ``st``'s frame ``t1, t2 = u1, u2``, gradient ``gg = g2`` and matrix ``hh = h2``.

    Not ``inline="always"``: numba's IR inlining of this helper changed the normal fit's
    results (for about 0.5 % of the lumitexels of a test set; numba 0.68); as a plain
    call the results are bit-identical to the copies it replaces.
    """
    for d in range(3):
        n[d] = n_trial[d]
        st.t1[d] = st.u1[d]
        st.t2[d] = st.u2[d]
    for q in range(w.shape[0]):
        w[q] = st.wt[q]
    for p in range(2):
        st.gg[p] = st.g2[p]
        for q in range(2):
            st.hh[p, q] = st.h2[p, q]


@nb.njit(cache=True)
def add_prior(kp, pt, nrm, t1, t2, hh, gg):
    """Add the quadratic pull ``kp |n - pt|^2`` of a coupled fit to an evaluation.

    Its residual ``sqrt(kp) (n - pt)`` has the tangent Jacobian ``sqrt(kp) [t1 t2]``
    (``t1``, ``t2`` orthonormal and orthogonal to ``n``), so ``hh`` (2, 2) gains ``kp I``
    and ``gg`` (2,) ``kp [t1.(n - pt), t2.(n - pt)]``; returns ``kp |n - pt|^2``.
    """
    d0 = nrm[0] - pt[0]
    d1 = nrm[1] - pt[1]
    d2 = nrm[2] - pt[2]
    gg[0] += kp * (t1[0] * d0 + t1[1] * d1 + t1[2] * d2)
    gg[1] += kp * (t2[0] * d0 + t2[1] * d1 + t2[2] * d2)
    hh[0, 0] += kp
    hh[1, 1] += kp
    return kp * (d0 * d0 + d1 * d1 + d2 * d2)


@nb.njit(cache=True)
def vp_lm(rho, lob, n, w, e_cur, n0, lt, vw, yw, sq, ns, gamma, cos_max, max_iter, ftol, xtol,
          wk, st, kp, pt, held=False):  # fmt: skip
    """LM over the normal's two tangent-plane parameters (weights by NNLS); in place.

    On entry ``n``, ``w``, ``e_cur`` and ``st``'s ``hh``, ``gg``, ``t1``, ``t2`` hold the
    evaluated start (:func:`vp_eval`); ``n`` and ``w`` receive the result.  Returns
    the error.  With ``kp > 0`` the objective has the pull ``kp |n - pt|^2`` of
    :func:`add_prior` added (the coupled fit, :mod:`lumitexel.kernels.normal_coupling`;
    ``e_cur``, ``hh``, ``gg`` must then include it); ``kp = 0`` is the independent fit.
    With ``held`` the weights stay ``w`` (:func:`held_eval`) instead of NNLS's.
    """
    hh, gg, h2, g2, t1, t2 = st.hh, st.gg, st.h2, st.g2, st.t1, st.t2
    u1, u2, nt, wt = st.u1, st.u2, st.nt, st.wt
    lam = 1e-4
    nu = 2.0
    radius = MAX_STEP
    for _it in range(max_iter):
        scale = 0.5 * (hh[0, 0] + hh[1, 1]) + 1e-300
        a00 = hh[0, 0] + lam * scale
        a11 = hh[1, 1] + lam * scale
        det = a00 * a11 - hh[0, 1] * hh[0, 1]
        if not det > 0.0:  # no curvature (e.g. all weights zero): nothing to step on
            break
        da = -(a11 * gg[0] - hh[0, 1] * gg[1]) / det
        db = -(a00 * gg[1] - hh[0, 1] * gg[0]) / det
        size = math.sqrt(da * da + db * db)
        if size < xtol:  # the next step would be negligible: converged
            break
        capped = size > radius
        if capped:  # a trust bound on the step
            da *= radius / size
            db *= radius / size
            size = radius
        # stay in front of every light and view: u.(n + tau d) > 0 is linear in tau, so
        # go at most 90 % of the way to the first sample that would turn away
        for d in range(3):
            nt[d] = da * t1[d] + db * t2[d]
        tau = 1.0
        for i in range(ns):
            for src in (lt, vw):
                c = src[i, 0] * n[0] + src[i, 1] * n[1] + src[i, 2] * n[2]
                sl = src[i, 0] * nt[0] + src[i, 1] * nt[1] + src[i, 2] * nt[2]
                if sl < 0.0 and c < -sl * tau:
                    tau = c / -sl
        if tau < 1.0:
            tau *= 0.9
            size *= tau
            da *= tau
            db *= tau
        for d in range(3):
            nt[d] = n[d] + tau * nt[d]
        nn = math.sqrt(nt[0] ** 2 + nt[1] ** 2 + nt[2] ** 2)
        for d in range(3):
            nt[d] /= nn
        e_t = -1.0
        if nt[0] * n0[0] + nt[1] * n0[1] + nt[2] * n0[2] >= cos_max:  # max deviation
            u1[0], u1[1], u1[2], u2[0], u2[1], u2[2] = frame3(nt[0], nt[1], nt[2])
            if held:
                e_t = held_eval(rho, lob, nt, u1, u2, lt, vw, yw, sq, ns, gamma, wt, h2, g2,
                                wk, w)  # fmt: skip
            else:
                e_t = vp_eval(rho, lob, nt, u1, u2, lt, vw, yw, sq, ns, gamma, wt, h2, g2, wk)
            if kp > 0.0 and e_t >= 0.0:
                e_t += add_prior(kp, pt, nt, u1, u2, h2, g2)
        # gain ratio: actual over predicted decrease, -2 d.g - d^T H d (Gauss-Newton model)
        pred = -2.0 * (da * gg[0] + db * gg[1]) - (
            da * da * hh[0, 0] + 2.0 * da * db * hh[0, 1] + db * db * hh[1, 1]
        )
        if e_t >= 0.0 and e_t < e_cur:  # e_t < 0: faces away from a light or view
            gain = (e_cur - e_t) / pred if pred > 0.0 else 1.0
            done = size < xtol or e_cur - e_t <= ftol * e_cur
            e_cur = e_t
            accept_trial(n, w, nt, st)
            # Nielsen's damping update: shrink by up to 3 where the model predicted well
            lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3), 1e-9)
            nu = 2.0
            if capped and gain > 0.75:
                radius = min(2.0 * radius, 4.0 * MAX_STEP)
            if done:
                break
        else:
            lam *= nu
            nu *= 2.0
            radius = max(0.5 * size, 1e-6)
            if size < xtol or lam > 1e12:
                break
    return e_cur


@nb.njit(cache=True)
def load_samples(o, ns, light, view, refl, sweight, gamma, lt, vw, yw, sq):
    """Copy samples ``o .. o + ns`` into ``lt``, ``vw`` (ns, 3), the whitened
    observations ``yw`` (3 ns,) and the roots of their weights ``sq`` (ns,); returns the
    index of the brightest sample."""
    bright = 0
    ybest = -1.0
    for j in range(ns):
        ysum = 0.0
        for d in range(3):
            lt[j, d] = light[o + j, d]
            vw[j, d] = view[o + j, d]
            ysum += np.float64(refl[o + j, d])
        sq[j] = math.sqrt(sweight[o + j])
        for d in range(3):
            yw[3 * j + d] = sq[j] * (np.float64(refl[o + j, d]) - gamma * ysum)
        if ysum > ybest:
            ybest = ysum
            bright = j
    return bright


@nb.njit(cache=True, parallel=True)
def vp_kernel(
    offsets, normal, light, view, refl, sweight, lum, basis_idx, rhos, lobs, weights, starts, s,
    min_samples, cos_max, max_iter, ftol, xtol, penalty, out_n, out_w, status, err0, err1,
):  # fmt: skip
    """Per lumitexel ``lum[ii]``: variable-projection LM over the normal — see module doc.

    Start normals: the mesh normal, the half vector of the brightest sample, and
    ``starts[ii]`` when it is non-zero; LM runs from the one with the lowest error
    (each with its NNLS weights).
    """
    gamma = whitening(s)
    nbas = rhos.shape[1] // 3
    k = lum.shape[0]
    maxs = most_samples(offsets, lum, 0)
    nblocks = (k + NBLOCK - 1) // NBLOCK
    for blk in nb.prange(nblocks):
        lt, vw, yw, sq, wk, st = fit_buffers(maxs, nbas, lobs.shape[2])
        hh, gg, t1, t2 = st.hh, st.gg, st.t1, st.t2
        u1, u2, h2, g2, wt = st.u1, st.u2, st.h2, st.g2, st.wt
        n0 = np.empty(3)
        n = np.empty(3)
        w = np.empty(nbas)
        w0 = np.empty(nbas)
        cand = np.empty((2, 3))
        for ii in range(blk * NBLOCK, min((blk + 1) * NBLOCK, k)):
            l = lum[ii]
            rho = rhos[basis_idx[ii]]
            lob = lobs[basis_idx[ii]]
            o = offsets[l]
            ns = offsets[l + 1] - o
            for d in range(3):
                n0[d] = np.float64(normal[l, d])
            nn = math.sqrt(n0[0] ** 2 + n0[1] ** 2 + n0[2] ** 2)
            for d in range(3):
                n0[d] /= nn
                out_n[ii, d] = n0[d]
            for q in range(nbas):
                w0[q] = max(weights[ii, q], 0.0)
                out_w[ii, q] = w0[q]
            bright = load_samples(o, ns, light, view, refl, sweight, gamma, lt, vw, yw, sq)
            # the start: mesh normal with the projection weights (and with NNLS weights)
            t1[0], t1[1], t1[2], t2[0], t2[1], t2[2] = frame3(n0[0], n0[1], n0[2])
            e_nnls = vp_eval(rho, lob, n0, t1, t2, lt, vw, yw, sq, ns, gamma, w, hh, gg, wk)
            if e_nnls < 0.0:
                status[ii] = FEW if ns < min_samples else KEPT
                err0[ii] = math.nan
                err1[ii] = math.nan
                continue
            A = wk.A
            e_start = 0.0
            for r in range(3 * ns):
                res = -yw[r]
                for q in range(nbas):
                    res += A[q, r] * w0[q]
                e_start += res * res
            err0[ii] = e_start / ns
            err1[ii] = e_start / ns
            if ns < min_samples:
                status[ii] = FEW
                continue
            e_base = min(e_start, e_nnls)
            for d in range(3):
                n[d] = n0[d]
            e_cur = e_nnls
            # other starts: half vector of the brightest sample, the given start; the one
            # with the lowest error (its state evaluated with derivatives) goes to LM
            hn = 0.0
            for d in range(3):
                cand[0, d] = lt[bright, d] + vw[bright, d]
                hn += cand[0, d] ** 2
                cand[1, d] = starts[ii, d]
            hn = math.sqrt(hn)
            for d in range(3):
                cand[0, d] = cand[0, d] / hn if hn > 0.0 else n0[d]
            ncand = 2 if starts[ii, 0] ** 2 + starts[ii, 1] ** 2 + starts[ii, 2] ** 2 > 0.5 else 1
            for ci in range(ncand):
                if cand[ci, 0] * n0[0] + cand[ci, 1] * n0[1] + cand[ci, 2] * n0[2] < cos_max:
                    continue
                u1[0], u1[1], u1[2], u2[0], u2[1], u2[2] = frame3(
                    cand[ci, 0], cand[ci, 1], cand[ci, 2]
                )
                e1 = vp_eval(rho, lob, cand[ci], u1, u2, lt, vw, yw, sq, ns, gamma, wt, h2,
                             g2, wk)  # fmt: skip
                if 0.0 <= e1 < e_cur:
                    e_cur = e1
                    accept_trial(n, w, cand[ci], st)
            e = vp_lm(rho, lob, n, w, e_cur, n0, lt, vw, yw, sq, ns, gamma, cos_max, max_iter,
                      ftol, xtol, wk, st, 0.0, n0)  # fmt: skip
            # accept only a significant improvement (Akaike: two more parameters)
            if 0.0 <= e <= e_base * math.exp(-2.0 * penalty * 2.0 / (3.0 * ns)) and e < e_start:
                status[ii] = FITTED
                err1[ii] = e / ns
                for d in range(3):
                    out_n[ii, d] = n[d]
                for q in range(nbas):
                    out_w[ii, q] = w[q]
            else:
                status[ii] = KEPT


@nb.njit(cache=True, parallel=True)
def held_kernel(offsets, normal, light, view, refl, sweight, lum, basis_idx, rhos, lobs,
                weights, kp, s, cos_max, max_iter, ftol, xtol, out_n, status):  # fmt: skip
    """Per lumitexel ``lum[ii]``: LM over the normal with the weights held at
    ``weights[ii]`` and the pull ``kp[ii] |n - n_0|^2`` towards the mesh normal ``n_0``
    (a MAP estimate: a lumitexel with fewer samples than basis BRDFs has too few to
    determine its weights, and one or two samples pin the normal down along their
    shading gradient only).  ``status``: ``FITTED``, or ``KEPT`` (mesh normal: it faces
    away from a sample, or no step lowered the objective: the first step under ``xtol``
    ends the LM, so a pull that keeps the estimate within ``xtol`` of ``n_0`` keeps it)."""
    gamma = whitening(s)
    nbas = rhos.shape[1] // 3
    k = lum.shape[0]
    maxs = most_samples(offsets, lum, 1)
    nblocks = (k + NBLOCK - 1) // NBLOCK
    for blk in nb.prange(nblocks):
        lt, vw, yw, sq, wk, st = fit_buffers(maxs, nbas, lobs.shape[2])
        n0 = np.empty(3)
        n = np.empty(3)
        w = np.empty(nbas)
        for ii in range(blk * NBLOCK, min((blk + 1) * NBLOCK, k)):
            l = lum[ii]
            o = offsets[l]
            ns = offsets[l + 1] - o
            for d in range(3):
                n0[d] = np.float64(normal[l, d])
            nn = math.sqrt(n0[0] ** 2 + n0[1] ** 2 + n0[2] ** 2)
            for d in range(3):
                n0[d] /= nn
                n[d] = n0[d]
                out_n[ii, d] = n0[d]
            status[ii] = KEPT
            if ns == 0:
                continue
            for q in range(nbas):
                w[q] = max(weights[ii, q], 0.0)
            load_samples(o, ns, light, view, refl, sweight, gamma, lt, vw, yw, sq)
            rho = rhos[basis_idx[ii]]
            lob = lobs[basis_idx[ii]]
            st.t1[0], st.t1[1], st.t1[2], st.t2[0], st.t2[1], st.t2[2] = frame3(n0[0], n0[1], n0[2])
            e0 = held_eval(rho, lob, n0, st.t1, st.t2, lt, vw, yw, sq, ns, gamma, st.wt, st.hh,
                           st.gg, wk, w)  # fmt: skip
            if e0 < 0.0:
                continue
            if kp[ii] > 0.0:  # zero at the start, but its curvature enters the first step
                add_prior(kp[ii], n0, n0, st.t1, st.t2, st.hh, st.gg)
            e = vp_lm(rho, lob, n, w, e0, n0, lt, vw, yw, sq, ns, gamma, cos_max, max_iter,
                      ftol, xtol, wk, st, kp[ii], n0, True)  # fmt: skip
            if e < e0:
                status[ii] = FITTED
                for d in range(3):
                    out_n[ii, d] = n[d]
