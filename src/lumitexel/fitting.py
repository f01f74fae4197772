"""Levenberg–Marquardt fit of one Lafortune BRDF to a set of lumitexels (paper §6.2, Eq. 6).

The objective is Eq. 8 with Eq. 6 per lumitexel,

.. math::  \\Phi(a) = \\sum_L \\frac{1}{|L|} \\sum_{i \\in L} w_i \\,[\\, s\\, I_i + D_i \\,],

with ``e = pred - obs`` the RGB residual of a sample, ``ybar = mean(e)``,
``I = 3 ybar^2`` (intensity) and ``D = |e - ybar|^2`` (colour).  Since
``s I + D = e^T M e`` with the fixed matrix ``M = Id - (1 - s)/3 * 1 1^T``, this is an
ordinary weighted least-squares problem and Levenberg–Marquardt applies directly.

``J^T M J`` and ``J^T M e`` are accumulated in fixed blocks of lumitexels by the kernel
layer (:mod:`lumitexel.kernels.samples`, which explains the accumulation); the
Levenberg–Marquardt iteration is :func:`lumitexel.kernels.lm.lm_solve`.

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

import numpy as np
from scipy.optimize import nnls

from .brdf.lafortune import Lafortune
from .constants import tol
from .errors import InputError
from .kernels.lm import clamp_params, lm_solve, observed_fmax
from .kernels.samples import (
    BLOCK,
    CHUNK,
    Problem,
    brdf_values_kernel,
    chunks,
    init_gram,
    lumitexel_errors_kernel,
    prepare,
    sample_index,
)
from .lumitexels import LumitexelSet

__all__ = [
    "FitResult",
    "fit_brdf",
    "fit_problem",
    "initial_brdf",
    "initial_from_sums",
    "initial_sums",
    "lumitexel_errors",
    "lumitexel_fmax",
    "rms_error",
    "sample_maxima",
]

#: Exponents of the synthetic lobes tried when building the average start BRDF.
INIT_EXPONENTS = (2.0, 5.0, 12.0, 30.0, 75.0, 190.0, 480.0)
#: Smallest specular factor of a start lobe (a lobe at 0 would have no gradient).
INIT_KS_MIN = 1e-3


# ---------------------------------------------------------------------------- driver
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
    :data:`INIT_EXPONENTS`, to give the lowest error.  One pass over the samples, a chunk
    of ``chunk`` lumitexels at a time (:func:`initial_sums`, reduced in chunk order by
    :func:`initial_from_sums`: a chunked store does the same per task,
    :mod:`lumitexel.scaleout`).

    Returns
    -------
    brdf : Lafortune
    """
    lobes = _check_lobes(lobes)
    lum, lum_w = prepare(lumitexels, indices)
    sums = (initial_sums(lumitexels, lum[a:b], lum_w[a:b]) for a, b in chunks(lum.size, chunk))
    return initial_from_sums(sums, lobes)


def initial_sums(lt: LumitexelSet, lum, lum_w):
    """One chunk's Gram sums of :func:`initial_brdf`: ``(gram, rhs, rr)`` over the samples
    of lumitexels ``lum`` (weights ``lum_w``)."""
    exps = np.asarray(INIT_EXPONENTS, dtype=np.float64)
    nbas = exps.size + 1
    nblk = -(-lum.size // BLOCK)
    gb = np.zeros((nblk, nbas, nbas))
    rb = np.zeros((nblk, nbas, 3))
    qb = np.zeros((nblk, 5))
    init_gram(lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, lum, lum_w, exps, gb,
              rb, qb)  # fmt: skip
    return gb.sum(0), rb.sum(0), qb.sum(0)


def initial_from_sums(sums, lobes: int = 1):
    """The start BRDF of :func:`initial_brdf` from its chunks' :func:`initial_sums`
    (added in the order given)."""
    lobes = _check_lobes(lobes)
    exps = np.asarray(INIT_EXPONENTS, dtype=np.float64)
    nbas = exps.size + 1
    gram = np.zeros((nbas, nbas))
    rhs = np.zeros((nbas, 3))
    rr = np.zeros(5)
    for g, r, q in sums:
        gram += g
        rhs += r
        rr += q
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
    active_set: bool = True,
    fmax: float | None = None,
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
    active_set : bool
        Hold parameters at a bound out of the LM step while the gradient pushes them
        outwards (:func:`~lumitexel.kernels.lm.lm_solve`; e.g. a lobe exponent at
        ``N = 1``: DiLiGenT cat one-BRDF fit 99 -> 64 iterations, objective 79.2318 ->
        79.2273); False: the step is clamped afterwards (before).
    fmax : float, optional
        The lobe-peak bound of every trial point
        (:func:`~lumitexel.kernels.lm.clamp_params`); default
        :func:`~lumitexel.kernels.lm.observed_fmax` of the fitted lumitexels (a caller
        that fits many subsets of one set passes the same number from per-lumitexel
        maxima: :func:`lumitexel_fmax`).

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
    lum, lum_w = prepare(lumitexels, indices)
    brdf = init.copy() if init is not None else initial_brdf(lumitexels, lum, lobes, chunk)
    prob = Problem(lumitexels, lum, lum_w, s, chunk)
    prob.fmax = observed_fmax(lumitexels, lum) if fmax is None else float(fmax)
    mean_obs = None
    if weighting == "relative":
        mean_obs = float(
            np.einsum(
                "ij->", lumitexels.reflectance[sample_index(lumitexels, lum)], dtype=np.float64
            )
        ) / (3.0 * prob.n_samples)
    return fit_problem(prob, brdf, weighting=weighting, reweight_rounds=reweight_rounds,
                       relative_floor=relative_floor, max_iter=max_iter, ftol=ftol, xtol=xtol,
                       robust_covariance=robust_covariance, active_set=active_set,
                       mean_obs=mean_obs)  # fmt: skip


def fit_problem(
    prob: Problem,
    brdf: Lafortune,
    *,
    weighting: str = "uniform",
    reweight_rounds: int = 3,
    relative_floor: float = 0.05,
    max_iter: int = 200,
    ftol: float = 1e-9,
    xtol: float = 1e-9,
    robust_covariance: bool = False,
    active_set: bool = True,
    mean_obs: float | None = None,
) -> FitResult:
    """The LM fit of :func:`fit_brdf` on a prepared objective ``prob`` (a
    :class:`~lumitexel.kernels.samples.Problem` with its ``fmax``, or one evaluated
    elsewhere: :class:`lumitexel.scaleout.StoreProblem`) from ``brdf``; the options as
    :func:`fit_brdf`'s (``mean_obs``: the mean observed value of the fit's samples, for
    ``weighting="relative"``)."""
    lum = prob.lum
    params = clamp_params(brdf.to_params()[None], prob.fmax)
    total_iter = 0
    history = []
    params, chi, g, h, it, conv = lm_solve(prob, params, max_iter, ftol, xtol, history,
                                           active=active_set)  # fmt: skip
    total_iter += it
    if weighting == "relative":
        if mean_obs is None:
            raise InputError("fit_problem: weighting='relative' needs mean_obs")
        prob.floor = max(relative_floor * mean_obs, 1e-12)
        prob.hetero = True
        for _ in range(reweight_rounds):
            prob.wparams = params.copy()
            params, chi, g, h, it, conv = lm_solve(prob, params, max_iter, ftol, xtol, history,
                                                   active=active_set)  # fmt: skip
            total_iter += it
    meat = None
    if robust_covariance:  # the same chi, g, h as lm_solve's at params, and the meat
        chi, g, h, meat = prob.evaluate(params, 2)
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


def sample_maxima(lumitexels: LumitexelSet, chunk: int = CHUNK) -> np.ndarray:
    """Per lumitexel the largest BRDF value ``r / u_z`` (the largest channel) of its
    samples lit at ``u_z >= 0.1``, the values of
    :func:`~lumitexel.kernels.lm.sample_brdf_values` (-inf: none is), computed ``chunk``
    lumitexels at a time.

    Returns
    -------
    (n,) float64
        :func:`lumitexel_fmax` of these for a set of lumitexels equals
        :func:`~lumitexel.kernels.lm.observed_fmax` of that set (a maximum: the same
        number in any order).
    """
    lt = lumitexels
    n = lt.n_lumitexels
    out = np.full(n, -np.inf)
    for a, b in chunks(n, chunk):
        s0, s1 = int(lt.offsets[a]), int(lt.offsets[b])
        if s1 == s0:
            continue
        counts = np.diff(lt.offsets[a : b + 1])
        vals, keep = np.empty(s1 - s0), np.empty(s1 - s0, dtype=np.bool_)
        brdf_values_kernel(lt.offsets, lt.light, lt.normal, lt.reflectance,
                           np.arange(a, b, dtype=np.int64), lt.offsets[a:b] - s0, 0.1,
                           vals, keep)  # fmt: skip
        vals[~keep] = -np.inf
        has = counts > 0
        starts = (lt.offsets[a:b] - s0)[has]
        out[a:b][has] = np.maximum.reduceat(vals, starts)
    return out


def lumitexel_fmax(maxima: np.ndarray, indices) -> float:
    """The lobe-peak bound :func:`~lumitexel.kernels.lm.observed_fmax` of lumitexels
    ``indices`` from their :func:`sample_maxima` ``maxima`` (n,): ``tol.peak_factor``
    times their largest value (inf: no sample lit at ``u_z >= 0.1``)."""
    m = float(np.max(maxima[indices]))
    if m == -np.inf:
        return float("inf")
    return float(tol.peak_factor * max(m, 1e-300))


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
    lum, _ = prepare(lumitexels, indices)
    brdfs = list(brdfs)
    if not brdfs:
        raise InputError("lumitexel_errors: no BRDFs given")
    shapes = {b.lobes for b in brdfs}
    if len(shapes) != 1:
        raise InputError("lumitexel_errors: all BRDFs need the same number of lobes")
    params = np.ascontiguousarray(np.stack([b.to_params() for b in brdfs]))
    out = np.empty((lum.size, len(brdfs)))
    lt = lumitexels
    lumitexel_errors_kernel(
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
