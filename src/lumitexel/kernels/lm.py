"""Projected Levenberg–Marquardt over stacks of Lafortune parameters (§6.2, §8.1).

:func:`lm_solve` drives a :class:`~lumitexel.kernels.samples.Problem` (the
chunked ``chi^2``, ``J^T M e``, ``J^T M J`` of Eq. 6); every trial point is kept
physical by :func:`clamp_params`, with the lobe-peak bound of :func:`observed_fmax`.
"""

from __future__ import annotations

import math

import numpy as np

from ..constants import tol
from .samples import CHUNK, brdf_values_kernel, chunks


def clamp_params(params, fmax=None):
    """Keep parameters physical: rho_d >= 0, Cz >= cz_min, N in [n_min, n_max], and,
    with ``fmax``, every lobe's peak ``max(|Cx|, Cz)^N <= fmax`` (Cx and Cz scaled
    together, which keeps the lobe's shape).

    Parameters
    ----------
    params : (..., 3, 1 + 3L) float
        One BRDF or a stack of them (not modified).
    fmax : float, optional
        Bound on every lobe's peak value (:func:`observed_fmax`); None: no bound.

    Returns
    -------
    (..., 3, 1 + 3L) float64
        The clamped copy.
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


class SharedShape:
    """Lafortune lobes with one shape in the three channels: the parameters ``theta`` of
    :func:`lm_solve` for a stack ``(nb, 3, 1 + 3L)``.

    Per basis BRDF ``rho_d`` per channel, and per lobe the exponent ``N`` and the
    direction ``phi`` of ``(Cx, Cz)`` shared by the channels, with a magnitude ``a_c``
    per channel: ``Cx_c = a_c cos phi``, ``Cz_c = a_c sin phi``, ``N_c = N``.  The lobe's
    angular shape is a property of the surface's microgeometry, the same at every
    wavelength (microfacet theory: one distribution of facet normals); only its
    magnitude (the Fresnel term, the albedo) has a colour.  ``theta`` per basis:
    ``[rho_r, rho_g, rho_b, (a_r, a_g, a_b, phi, N) per lobe]``.
    """

    def __init__(self, pshape):
        self.pshape = tuple(pshape)
        self.lobes = (self.pshape[2] - 1) // 3
        self.q = 3 + 5 * self.lobes

    def theta(self, params) -> np.ndarray:
        """(nb q,) the shared-shape parameters nearest ``params``: each channel's
        magnitude ``|(Cx_c, Cz_c)|``, the direction of their sum, the mean exponent."""
        p = np.asarray(params, dtype=np.float64).reshape(self.pshape)
        nb = p.shape[0]
        t = np.empty((nb, self.q))
        t[:, :3] = p[:, :, 0]
        for j in range(self.lobes):
            cx, cz, n = p[:, :, 1 + 3 * j], p[:, :, 2 + 3 * j], p[:, :, 3 + 3 * j]
            o = 3 + 5 * j
            t[:, o : o + 3] = np.hypot(cx, cz)
            t[:, o + 3] = np.arctan2(cz.sum(axis=1), cx.sum(axis=1))
            t[:, o + 4] = n.mean(axis=1)
        return t.ravel()

    def params(self, theta) -> np.ndarray:
        """(nb, 3, 1 + 3L) the Lafortune parameters of ``theta``."""
        t = np.asarray(theta, dtype=np.float64).reshape(-1, self.q)
        p = np.empty((t.shape[0], 3, 1 + 3 * self.lobes))
        p[:, :, 0] = t[:, :3]
        for j in range(self.lobes):
            o = 3 + 5 * j
            a, phi = t[:, o : o + 3], t[:, o + 3 : o + 4]
            p[:, :, 1 + 3 * j] = a * np.cos(phi)
            p[:, :, 2 + 3 * j] = a * np.sin(phi)
            p[:, :, 3 + 3 * j] = t[:, o + 4 : o + 5]
        return p

    def jacobian(self, theta) -> np.ndarray:
        """(P, nb q) ``dp / dtheta`` (``P`` the flat size of the parameter stack)."""
        t = np.asarray(theta, dtype=np.float64).reshape(-1, self.q)
        nb, pc = t.shape[0], 1 + 3 * self.lobes
        d = np.zeros((nb, 3, pc, nb, self.q))
        for b in range(nb):
            for c in range(3):
                d[b, c, 0, b, c] = 1.0
                for j in range(self.lobes):
                    o = 3 + 5 * j
                    a, phi = t[b, o + c], t[b, o + 3]
                    d[b, c, 1 + 3 * j, b, o + c] = math.cos(phi)
                    d[b, c, 1 + 3 * j, b, o + 3] = -a * math.sin(phi)
                    d[b, c, 2 + 3 * j, b, o + c] = math.sin(phi)
                    d[b, c, 2 + 3 * j, b, o + 3] = a * math.cos(phi)
                    d[b, c, 3 + 3 * j, b, o + 4] = 1.0
        return d.reshape(nb * 3 * pc, nb * self.q)

    def bounds(self, theta):
        """``lo, hi`` of ``theta``: ``rho_d >= 0``, ``a_c >= 0``, ``0 <= phi <= pi`` (``Cz >=
        0``), ``n_min <= N <= n_max``."""
        t = np.asarray(theta).reshape(-1, self.q)
        lo = np.full(t.shape, -np.inf)
        hi = np.full(t.shape, np.inf)
        lo[:, :3] = 0.0
        for j in range(self.lobes):
            o = 3 + 5 * j
            lo[:, o : o + 3] = 0.0
            lo[:, o + 3], hi[:, o + 3] = 0.0, math.pi
            lo[:, o + 4] = tol.n_min
            hi[:, o + 4] = tol.n_max
        return lo.ravel(), hi.ravel()


def sample_brdf_values(lt, lum) -> np.ndarray:
    """BRDF values ``r / u_z`` (the largest channel) of the samples of lumitexels ``lum``
    lit at ``u_z >= 0.1``: (k,) float64, empty when none is."""
    lum = np.ascontiguousarray(lum, dtype=np.int64)
    counts = lt.offsets[lum + 1] - lt.offsets[lum]
    first = np.zeros(lum.size, dtype=np.int64)
    np.cumsum(counts[:-1], out=first[1:])
    total = int(counts.sum())
    out, keep = np.empty(total), np.empty(total, dtype=np.bool_)
    # one pass over the samples (numba), no gathered copies: 5x the numpy form's speed
    brdf_values_kernel(lt.offsets, lt.light, lt.normal, lt.reflectance, lum, first, 0.1,
                       out, keep)  # fmt: skip
    return out[keep]


def observed_fmax(lt, lum, values=None, chunk: int = CHUNK) -> float:
    """``tol.peak_factor`` times the largest BRDF value ``r / u_z`` (``u_z >= 0.1``) of the
    samples of lumitexels ``lum``: the bound of :func:`clamp_params` for their fits
    (``values``: their :func:`sample_brdf_values`, when already computed; else the
    maxima of ``chunk`` lumitexels at a time: the same maximum, with memory flat in the
    samples instead of ~1 GB of temporaries for a 12 M-sample set)."""
    if values is None:
        lum = np.asarray(lum, dtype=np.int64)
        parts = (sample_brdf_values(lt, lum[a:b]) for a, b in chunks(lum.size, chunk))
        values = np.array([f.max() for f in parts if f.size])
    if not values.size:
        return float("inf")
    return float(tol.peak_factor * max(float(values.max()), 1e-300))


def bounds(params):
    """Lower and upper bounds of every parameter of :func:`clamp_params` (without the
    lobe-peak bound): ``rho_d >= 0``, ``Cz >= cz_min``, ``n_min <= N <= n_max``, ``Cx``
    free.  Returns ``lo, hi`` shaped like ``params``."""
    lo = np.full(params.shape, -np.inf)
    hi = np.full(params.shape, np.inf)
    lo[..., 0] = 0.0
    lo[..., 2::3] = tol.cz_min
    lo[..., 3::3] = tol.n_min
    hi[..., 3::3] = tol.n_max
    return lo, hi


def active_set(params, g, lo, hi):
    """(P,) bool: parameters held at a bound that the descent direction ``-g`` pushes
    outwards (the KKT test: at the lower bound with ``g > 0``, at the upper with ``g < 0``)."""
    p = params.ravel()
    return ((p <= lo.ravel()) & (g > 0.0)) | ((p >= hi.ravel()) & (g < 0.0))


def lm_solve(prob, params, max_iter, ftol, xtol, history, reproject=None, active=True, shape=None):
    """Projected Levenberg–Marquardt with Marquardt scaling and Nielsen's damping update.

    ``reproject(params)``, if given, recomputes ``prob.blend`` for trial parameters
    before they are scored (principal function analysis, §8.1); a rejected trial
    restores the previous blend.  When it returns a number, that is the objective
    ``chi`` of the re-projected trial (the projection's per-lumitexel normal equations
    give it as ``t^T G t - 2 h^T t + c``, the same sum of Eq. 6 errors): the trial is
    scored by it, without a pass of its own, and the normal equations are accumulated
    only for an accepted trial.

    Parameters
    ----------
    prob : Problem
        The objective (its ``fmax`` bounds the lobe peaks of every trial).
    params : (nb, 3, pc) float64
        Start parameters (already clamped).
    max_iter : int
    ftol, xtol : float
        Relative decrease of the objective, relative parameter change that stop it.
    history : list
        Receives the objective after every accepted step.
    reproject : callable, optional
    active : bool
        Hold parameters at their bounds out of the step while the gradient pushes them
        outwards (an active-set projected LM: the step of the free parameters is solved
        alone instead of being clamped afterwards, which crawls along a bound with many
        rejected trials); False: the plain clamped step.
    shape : SharedShape, optional
        Run the LM over ``shape``'s parameters ``theta`` instead (the PFA's
        ``lobe_shape = shared``): the system ``D^T H D``, ``D^T g`` with ``D = dp / dtheta``,
        each trial projected onto ``theta``'s bounds before :func:`clamp_params`, and
        ``theta`` of an accepted point read back from the point scored; the start is mapped
        to the nearest such point unless it is one already (to 1e-12).

    For a stack of several BRDFs (PFA) without a ``chi`` from ``reproject`` every trial
    is scored by ``chi`` alone (mode 0) and the normal equations are accumulated only for
    an accepted one: the same iterates (``chi`` is the same sum in both modes), a
    rejected trial at a fraction of the cost.

    Returns
    -------
    params : (nb, 3, pc) float64
    chi : float
    g : (P,) float64
    h : (P, P) float64
        Objective, gradient and Gauss–Newton matrix at ``params`` (``P = nb 3 pc``).
    iterations : int
    converged : bool
    """
    if shape is not None:  # the LM runs over shape's parameters theta, p = shape.params(theta)
        tied = shape.params(shape.theta(params))
        if not np.allclose(tied, params, rtol=1e-12, atol=0.0):  # else: already of that form
            params = clamp_params(tied, prob.fmax)
        theta = shape.theta(params)
    chi_r = reproject(params) if reproject is not None else None
    chi, g, h, _ = prob.evaluate(params, 1)
    if chi_r is not None and np.isfinite(chi):
        chi = float(chi_r)
    lam = 1e-3
    nu = 2.0
    converged = False
    it = 0
    pshape = params.shape
    lo, hi = bounds(params) if shape is None else shape.bounds(theta)
    # a stack of basis BRDFs (PFA): the normal equations cost many times chi and about
    # half of the trials are rejected, so a trial is scored by chi alone first
    chi_first = params.shape[0] > 1
    while it < max_iter:
        it += 1
        if shape is None:
            hq, gq, at = h, g, params
        else:  # the chain rule: J_theta = J D, D = dp / dtheta
            dmat = shape.jacobian(theta)
            hq, gq, at = dmat.T @ h @ dmat, dmat.T @ g, theta
        d = np.maximum(np.diag(hq), 1e-12 * max(np.max(np.diag(hq)), 1e-300))
        a = hq + lam * np.diag(d)
        free = ~active_set(at, gq, lo, hi) if active else np.ones(gq.size, dtype=bool)
        step = np.zeros(gq.size)
        af, gf = a[np.ix_(free, free)], gq[free]
        try:
            step[free] = -np.linalg.solve(af, gf)
        except np.linalg.LinAlgError:
            step[free] = -np.linalg.lstsq(af, gf, rcond=None)[0]
        if shape is None:
            trial = clamp_params(params + step.reshape(pshape), prob.fmax)
        else:
            # projected onto theta's own bounds first: a negative magnitude would turn
            # the channel's lobe around (Cx and Cz both change sign)
            tt = np.clip(theta + step, lo, hi)
            trial = clamp_params(shape.params(tt), prob.fmax)
        delta = (trial - params).ravel()
        if not np.all(np.isfinite(delta)):
            lam *= nu
            nu *= 2.0
            continue
        saved = prob.blend
        chi_r = reproject(trial) if reproject is not None else None
        if chi_r is not None:  # scored by the re-projection; normal equations if accepted
            chi_t = float(chi_r)
            if chi - chi_t > 0.0 and np.isfinite(chi_t):
                chi_e, g_t, h_t, _ = prob.evaluate(trial, 1)
                if not np.isfinite(chi_e):
                    chi_t = chi_e  # an unusable trial point (overflowing lobes)
        elif chi_first:  # score the trial alone; the normal equations only once accepted
            chi_t, g_t, h_t, _ = prob.evaluate(trial, 0)
            if chi - chi_t > 0.0 and np.isfinite(chi_t):
                chi_t, g_t, h_t, _ = prob.evaluate(trial, 1)  # the same chi (same sums)
        else:
            chi_t, g_t, h_t, _ = prob.evaluate(trial, 1)
        predicted = -(2.0 * delta @ g + delta @ h @ delta)
        actual = chi - chi_t
        if actual > 0.0 and np.isfinite(chi_t):
            rel_change = np.max(np.abs(delta) / (np.abs(params.ravel()) + 1e-12))
            rho = actual / predicted if predicted > 0 else 1.0
            params, chi, g, h = trial, chi_t, g_t, h_t
            if shape is not None:  # from the point scored (reproject may bound it further)
                theta = shape.theta(params)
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
