"""Normal maps from non-Lambertian reflectance (paper §9, Eq. 14–16).

Per lumitexel with at least ``min_samples`` samples, the normal direction and the blend
weights into the cluster's basis BRDFs are optimized together, starting from the given
(mesh) normal and the projection weights, minimizing the Eq. 6 error between the
measured samples and ``sum_k t_k f_k(u, v) u_z`` evaluated with the trial normal.  The
BRDFs are isotropic, so only the normal matters, not the tangent frame (§9).

Method: the prediction is linear in the weights, so they are eliminated (variable
projection, Golub & Pereyra 1973): at every trial normal the non-negative weights are
the NNLS solution, and Levenberg–Marquardt runs over the two normal parameters only,
with Kaufman's (1975) Jacobian of the reduced residual ``(I - P_A) (dA/dn) t``
(``P_A`` the projector on the passive basis columns).  Joint LM over normal and weights
needs 20–30 iterations on glossy data; the reduced problem converges in 4–8.

Parametrization: instead of the paper's azimuth/zenith (singular at the pole) every
step is taken in the tangent plane of the current normal,
``n' = normalize(n + a t + b b)``, with ``(t, b)`` the frame of :func:`tangent_frame`; the
derivative of the prediction with respect to ``(a, b)`` is ``grad_n . t`` and
``grad_n . b`` with the analytic normal gradient of the Lafortune model,
``d(f u_z)/dn = (f + u_z v_z df/dz) u + u_z^2 df/dz v``.  Steps are at most
:data:`~lumitexel.kernels.normal_fit.MAX_STEP` radians; damping follows Nielsen's gain-ratio rule.

Safeguards (all counted in the result):

- a trial normal more than ``max_angle`` (default 30 degrees) from the mesh normal is
  rejected (the damping grows);
- a step never makes the normal face away from a sample's light or view
  (``u.n <= 0`` or ``v.n <= 0``): ``u.(n + tau d)`` is linear in ``tau``, so the step
  is cut to 90 % of the way to the first sample that would turn away;
- if the final fit is not significantly better than the start (the lower of the mesh
  normal with projection weights and with NNLS weights; Akaike's criterion for the two
  normal parameters, ``penalty``), the mesh normal and the start weights are kept;
- lumitexels with fewer than ``min_samples`` samples keep their normal untouched;
- a lumitexel whose fit does not end in a finite unit normal with finite weights keeps
  its start normal and weights (status ``FAILED``, counted as ``failed``), so the result
  holds finite unit normals whatever the bases (e.g. a PFA that drove rho_d to 2).

Spatial coupling (``normal_smoothness``, issue 15; off by default): the independent fits
are followed by block Gauss–Seidel sweeps over a neighbour graph that couple each normal's
deviation from its mesh normal to its neighbours' in the same cluster
(:mod:`lumitexel.kernels.normal_coupling`, docs/normals.md).

Afterwards (§9) the cluster BRDFs are refitted with the new normals, the bases rebuilt,
every lumitexel projected again (and PFA run again if the input used it); this can be
iterated (``iterations``).  The RMS after the final projection is ``NF`` of Table II.

References
----------
G. H. Golub, V. Pereyra, "The differentiation of pseudo-inverses and nonlinear least
squares problems whose variables separate", SIAM J. Numer. Anal. 10 (1973).
L. Kaufman, "A variable projection method for solving separable nonlinear least
squares problems", BIT 15 (1975).
H. B. Nielsen, "Damping parameter in Marquardt's method", IMM-REP-1999-05, DTU.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from . import baselines
from .brdf.lafortune import stack_params
from .clustering import Clustering, cluster
from .errors import InputError
from .fitting import fit_brdf
from .geometry import filter_normals, lumitexel_spacing, unit_rows
from .kernels.normal_coupling import coupled_sweep, data_curvature
from .kernels.normal_fit import FAILED, FEW, FITTED, KEPT, held_kernel, vp_kernel
from .kernels.samples import CHUNK, chunks
from .kernels.smooth import greedy_colours
from .lumitexels import LumitexelSet
from .options import ClusterOptions, NormalOptions, ProjectOptions, incidence_value
from .projection import (
    SVBRDF,
    SetOps,
    choose_incidence,
    cluster_prior_weights,
    neighbour_graph,
    normal_equations,
    project,
)
from .validation import split_samples

__all__ = [
    "NormalOps",
    "choose_coupling",
    "coupling_strength",
    "fit_normals",
    "fit_normals_with",
    "few_sample_normals",
    "held_normals",
    "held_unit",
    "choose_held_strength",
    "normal_fit",
    "outcome_counts",
    "round_projection",
    "subset_f_rms",
]

#: ``cluster_normals="auto"`` takes the Rushmeier clustering only when its F-RMS is at
#: least this fraction lower.  Measured F ratios (Rushmeier / mesh) and what the
#: Rushmeier clustering did to the fitted normals (3 rounds; psm 1): narrow synthetic
#: lobes 0.36 (6.7 -> 2.4 degrees mean), bumpy studio sphere 0.36 (1.65 -> 1.53), broad
#: synthetic lobes 0.88 (1.52 -> 1.73, worse), psmImages gray sphere 1.00 (4.73 -> 5.17,
#: worse).
AUTO_MARGIN = 0.25
#: Relative strengths of the coupling to the neighbours tried by
#: ``normal_smoothness="auto"`` (:func:`choose_coupling`; the prior stays as given).
SMOOTHNESS_GRID = (0.0, 0.03, 0.3, 3.0)
#: Strengths of the pull towards the mesh normal tried by ``few_sample_normals="auto"``
#: (:func:`choose_held_strength`; relative to the cluster's median data stiffness, as
#: ``normal_smoothness``), besides ``"off"`` (the normals as the rounds left them).
HELD_GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
#: Standard deviations (lumitexel spacings) :func:`choose_normal_filter` tries besides 0.
FILTER_GRID = (0.5, 1.0, 1.5)
#: Relative drop of the validation error below which :func:`choose_normal_filter` keeps the
#: weaker filter (0.1 %; the demo's choice gains 13 %, a rounding-level tie 2.6e-6).
FILTER_MIN_GAIN = 1e-3
#: ``normal_filter auto`` validates on at most this many lumitexels, the first ones of the
#: set (what a chunked run reads from the start of its store).
FILTER_LUMITEXELS = 200_000


def normal_fit(
    lumitexels: LumitexelSet,
    svbrdf: SVBRDF,
    options: NormalOptions | None = None,
    *,
    starts=None,
    sample_weights=None,
    **overrides,
):
    """One pass of per-lumitexel normal fitting (§9, Eq. 16), without refits.

    Parameters
    ----------
    lumitexels : LumitexelSet
        Its ``normal`` array is the start (mesh) normal.
    svbrdf : SVBRDF
        Bases and start weights (from :func:`lumitexel.project`).
    options : NormalOptions, optional
        Of its fields this pass uses the following (defaults and checks:
        :class:`lumitexel.options.NormalOptions`); keyword arguments of the same names
        override them.
    s : float
        Intensity weight of Eq. 6.
    min_samples : int
        Lumitexels with fewer samples keep their normal.
    max_angle : float
        Largest deviation from the start normal, degrees.
    max_iter, ftol, xtol
        LM iterations per lumitexel; stop when an accepted step lowers the error by less
        than ``ftol`` relative or moves the normal less than ``xtol`` radians.
    penalty : float
        Model-selection penalty for keeping a fitted normal: it must lower the error by
        more than ``exp(-4 penalty / (3 ns))`` (``penalty = 1``, the default: Akaike's
        criterion for two extra parameters over ``3 ns`` residuals; 0: any improvement,
        which with few samples lets the normal fit noise).
    starts : (n, 3) float, optional
        Extra start normals (e.g. a photometric-stereo estimate); rows of zeros are
        skipped.  The mesh normal and the half vector of each lumitexel's brightest
        sample are always tried; the lowest error wins.
    sample_weights : (S,) float, optional
        Extra per-sample weights (multiplying those of ``weighting``; the robust fit of
        :mod:`lumitexel.robust`).
    normal_smoothness, normal_prior : float
        Relative strengths of the spatial coupling of the normals' deviations from the
        mesh to their neighbours' and of the pull towards the mesh normal (both 0: the
        independent fits above; else ``normal_sweeps`` block Gauss–Seidel sweeps from
        them over the ``normal_neighbours`` nearest lumitexels of the same cluster,
        :mod:`lumitexel.kernels.normal_coupling`; ``"auto"`` is resolved by
        :func:`fit_normals`).  ``status`` and ``errors`` stay those of the independent
        fit; ``weights`` are the coupled normals' NNLS weights (the input's where the
        independent fit kept the mesh normal).

    Returns
    -------
    normals : (n, 3) float64
        Unit normals.
    weights : (n, m) float64
    status : (n,) int8
        0 fitted, 1 kept (fit not better or start invalid), 2 too few samples, 3 failed
        (no finite unit normal came out: the start normal and weights are kept).
    errors : (n, 2) float64
        Eq. 6 error per sample before (mesh normal, start weights) and after; NaN where
        the mesh normal faces away from one of the lumitexel's lights or views.
    """
    opts = NormalOptions.resolve(options, overrides, where="normal_fit")
    lam, mu = coupling_strength(opts)
    out_n, out_w, status, err, tables = _independent_fit(
        lumitexels, svbrdf, opts, starts, sample_weights
    )
    if lam > 0.0 or mu > 0.0:  # the coupled sweeps start from the independent fit
        prob = _CoupledProblem(lumitexels, tables, opts, status)
        cn, cw = prob.solve(out_n, out_w, lam, mu)
        bad = ~_finite_unit(cn, cw)  # keep the independent fit there
        cn[bad], cw[bad] = out_n[bad], out_w[bad]
        status[bad & (status == FITTED)] = FAILED
        out_n, out_w = cn, cw
    return out_n, out_w, status, err


def _finite_unit(normals, weights):
    """(n,) bool: finite unit ``normals`` (n, 3) with finite ``weights`` (n, m)."""
    with np.errstate(invalid="ignore", over="ignore"):
        norm = np.sqrt(np.sum(normals * normals, axis=1))
        return (np.abs(norm - 1.0) < 1e-6) & np.all(np.isfinite(weights), axis=1)


def _independent_fit(lt, svbrdf, opts, starts, sample_weights):
    """:func:`normal_fit` without coupling; also returns the kernels' tables
    ``(labels, rhos, lobs, sweight)``."""
    n = lt.n_lumitexels
    if svbrdf.labels.shape != (n,):
        raise InputError(f"the SVBRDF has {svbrdf.labels.size} lumitexels, the set {n}")
    s, min_samples, max_angle, max_iter = opts.s, opts.min_samples, opts.max_angle, opts.max_iter
    ftol, xtol, weighting, penalty = opts.ftol, opts.xtol, opts.weighting, opts.penalty
    m = svbrdf.basis_size
    rhos, lobs, sweight = _fit_tables(lt, svbrdf, weighting, sample_weights)
    weights = np.zeros((n, m))
    weights[:] = svbrdf.weights
    # the start (normalized mesh normal, start weights, FAILED) where the kernel writes
    # nothing: an exception inside its parallel loop ends that thread's share of the
    # lumitexels without reaching Python
    mesh = np.asarray(lt.normal, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mesh = mesh / np.linalg.norm(mesh, axis=1, keepdims=True)
    start_w = np.maximum(weights, 0.0)
    out_n = mesh.copy()
    out_w = start_w.copy()
    status = np.full(n, FAILED, dtype=np.int8)
    err = np.full((n, 2), np.nan)
    lum = np.arange(n, dtype=np.int64)
    labels = svbrdf.labels.astype(np.int64)
    if starts is None:
        starts = np.zeros((n, 3))
    starts = np.ascontiguousarray(starts, dtype=np.float64)
    if starts.shape != (n, 3):
        raise InputError(f"starts has shape {starts.shape}, expected ({n}, 3)")
    cos_max = math.cos(math.radians(max_angle))
    for a, b in chunks(n, CHUNK):
        args = (
            lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, sweight, lum[a:b],
            labels[a:b], rhos, lobs, weights[a:b], starts[a:b], float(s), int(min_samples), cos_max,
            int(max_iter), ftol,
        )  # fmt: skip
        outs = (out_n[a:b], out_w[a:b], status[a:b], err[a:b, 0], err[a:b, 1])
        vp_kernel(*args, float(xtol), float(penalty), *outs)
    bad = ~_finite_unit(out_n, out_w) | (status < FITTED) | (status > FAILED)
    if bad.any():  # never hand out a non-finite normal: the start, counted as failed
        out_n[bad], out_w[bad], status[bad] = mesh[bad], start_w[bad], FAILED
        err[bad, 1] = err[bad, 0]
    return out_n, out_w, status, err, (labels, rhos, lobs, sweight)


def coupling_strength(opts: NormalOptions) -> tuple[float, float]:
    """``(smoothness, mesh prior)`` of a resolved ``opts`` (relative strengths; a
    ``normal_smoothness`` of ``"auto"`` must have been replaced by a number first)."""
    if opts.normal_smoothness == "auto":
        raise InputError("normal_smoothness: 'auto' is chosen by fit_normals (validation), "
                         "not by a single normal_fit pass")  # fmt: skip
    return float(opts.normal_smoothness), float(opts.normal_prior)


class _CoupledProblem:
    """The coupled normal fit of :mod:`lumitexel.kernels.normal_coupling` on a set: the
    neighbour graph (``normal_neighbours`` nearest lumitexels in the same cluster,
    :func:`lumitexel.projection.neighbour_graph`), its colouring and the per-cluster unit
    of the strengths.  Every lumitexel with a sample takes part; one the independent fit
    left at its mesh normal (``status`` other than fitted: fewer than ``min_samples``
    samples, or a fit not significantly better) has samples that do not pin a normal down
    with free weights, so its data term is left out and it takes its neighbours' mean
    perturbation (with the mesh-normal prior's pull).  Without ``status``: every
    lumitexel with at least ``min_samples`` samples keeps its data term."""

    def __init__(self, lt, tables, opts, status=None):
        self.labels, self.rhos, self.lobs, self.sweight = tables
        self.lt, self.opts = lt, opts
        self.free = lt.counts >= opts.min_samples if status is None else status == FITTED
        self.mesh_n = np.asarray(lt.normal, dtype=np.float64)
        self.mesh_n = self.mesh_n / np.linalg.norm(self.mesh_n, axis=1, keepdims=True)
        off, idx = neighbour_graph(lt.position, self.labels, opts.normal_neighbours)
        self.off, self.idx = off, idx
        colour = greedy_colours(off, idx)
        self.order = np.argsort(colour, kind="stable").astype(np.int64)
        self.colour_off = np.zeros(int(colour.max(initial=-1)) + 2, dtype=np.int64)
        np.cumsum(np.bincount(colour), out=self.colour_off[1:])
        self.unit = None

    def scale(self, normals):
        """(n,) the unit of the strengths per lumitexel: the median over its cluster (the
        lumitexels whose data term counts) of half the trace of the data
        term's Gauss–Newton matrix at ``normals``."""
        tables = (self.labels, self.rhos, self.lobs, self.sweight)
        return stiffness_unit(self.lt, tables, normals, self.free, self.opts.s)

    def solve(self, normals, weights, lam, mu, sweeps=None):
        """``normal_sweeps`` colour-ordered Gauss–Seidel sweeps from ``normals`` (n, 3),
        ``weights`` (n, m); returns the new ``(normals, weights)``."""
        lt, o = self.lt, self.opts
        if self.unit is None:  # measured at the independent fit, shared by all strengths
            self.unit = self.scale(np.ascontiguousarray(normals, dtype=np.float64))
        nrm = np.array(normals, dtype=np.float64)
        w = np.array(weights, dtype=np.float64)
        lam_i = lam * self.unit
        mu_i = mu * self.unit
        cos_max = math.cos(math.radians(o.max_angle))
        changed = np.zeros(lt.n_lumitexels, dtype=np.int64)
        solved = np.full(lt.n_lumitexels, -1, dtype=np.int64)
        ncol = self.colour_off.size - 1
        for sweep in range(o.normal_sweeps if sweeps is None else sweeps):
            for c in range(ncol):
                coupled_sweep(
                    lt.offsets, self.mesh_n, lt.light, lt.view, lt.reflectance, self.sweight,
                    self.labels, self.rhos, self.lobs, float(o.s), cos_max, int(o.max_iter),
                    float(o.ftol), float(o.xtol), self.free, self.off, self.idx, lam_i,
                    mu_i, self.order,
                    int(self.colour_off[c]), int(self.colour_off[c + 1]), nrm, w, changed,
                    solved, sweep * ncol + c + 1,
                )  # fmt: skip
        return nrm, w


def stiffness_unit(lt, tables, normals, free, s) -> np.ndarray:
    """(n,) per lumitexel the median over its cluster's lumitexels ``free`` (n,) bool of
    half the trace of the data term's Gauss–Newton matrix over the two normal parameters
    at ``normals`` (n, 3): the unit of the relative strengths of the coupling and of the
    held-weight fit's pull (0 for a cluster with none)."""
    labels, rhos, lobs, sweight = tables
    curv = np.empty(lt.n_lumitexels)
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    data_curvature(lt.offsets, normals, lt.light, lt.view, lt.reflectance, sweight, labels,
                   rhos, lobs, float(s), curv)  # fmt: skip
    unit = np.zeros(lt.n_lumitexels)
    for c in np.unique(labels):
        sel = labels == c
        ok = curv[sel & free]
        ok = ok[np.isfinite(ok)]
        unit[sel] = float(np.median(ok)) if ok.size else 0.0
    return unit


def held_lumitexels(counts, basis_size: int) -> np.ndarray:
    """(k,) int64 the lumitexels the held-weight fit is for, of those with ``counts`` (n,)
    samples: at least one sample and fewer than ``basis_size`` (their weights are not
    determined by their samples)."""
    counts = np.asarray(counts)
    return np.flatnonzero((counts >= 1) & (counts < basis_size)).astype(np.int64)


def held_unit(lumitexels, svbrdf, normals, options=None, sample_weights=None) -> np.ndarray:
    """(n,) the unit of :func:`held_normals`' pull per lumitexel: :func:`stiffness_unit`
    at ``normals`` (n, 3) over the lumitexels of each cluster with at least as many samples
    as basis BRDFs (``s``, ``weighting`` of ``options``)."""
    opts = NormalOptions.resolve(options, {}, where="held_unit")
    lt = lumitexels
    tables = (svbrdf.labels.astype(np.int64),
              *_fit_tables(lt, svbrdf, opts.weighting, sample_weights))  # fmt: skip
    return stiffness_unit(lt, tables, normals, lt.counts >= svbrdf.basis_size, opts.s)


def held_normals(lumitexels, svbrdf, lum, strength, unit, options=None, *,
                 sample_weights=None, **overrides):  # fmt: skip
    """Normals of lumitexels with too few samples to determine their weights (§9 with a
    prior; ``few_sample_normals``).

    A lumitexel with fewer samples than basis BRDFs leaves the free fit of
    :func:`normal_fit` under-determined (its weights and normal fit a few samples
    exactly, and noise moves the normal): on the demo the free fit of its 3-sample
    lumitexels was 3.0 degrees off the true normals on average, the mesh normal 2.5.
    Here the weights stay those of ``svbrdf`` (the projection's, for such a lumitexel its
    cluster prior's) and LM fits the normal alone, to the maximum a posteriori estimate
    under the pull ``kappa |n - n_0|^2`` towards the mesh normal ``n_0``:
    ``kappa = strength`` times ``unit``, the median data stiffness of the lumitexel's
    cluster (:func:`held_unit`).  A sample or two pin the normal down along their
    shading gradient; the pull holds the rest.

    Parameters
    ----------
    lumitexels : LumitexelSet
        Its normals are the starts and the prior's centre.
    svbrdf : SVBRDF
        Bases and the held weights.
    lum : (k,) int
        Lumitexels to fit (e.g. :func:`held_lumitexels`).
    strength : float
        Relative strength of the pull (> 0).
    unit : (k,) float
        The strength's unit per lumitexel of ``lum`` (:func:`held_unit`).
    options : NormalOptions, optional
        ``s``, ``weighting``, ``max_angle``, ``max_iter``, ``ftol``, ``xtol`` as for
        :func:`normal_fit` (keyword arguments of the same names override them).
    sample_weights : (S,) float, optional

    Returns
    -------
    normals : (k, 3) float64
        Unit normals of ``lum`` (the mesh normal where the fit did not lower the
        objective or the normal faces away from a sample).
    status : (k,) int8
        ``FITTED`` (moved) or ``KEPT`` (the mesh normal: it faces away from a sample, or
        the maximum a posteriori estimate is within ``xtol`` of it).
    """
    opts = NormalOptions.resolve(options, overrides, where="held_normals")
    lt, lum = lumitexels, np.ascontiguousarray(lum, dtype=np.int64)
    if not strength > 0.0:
        raise InputError(f"few_sample_normals: a strength > 0, got {strength!r}")
    labels = svbrdf.labels.astype(np.int64)
    rhos, lobs, sweight = _fit_tables(lt, svbrdf, opts.weighting, sample_weights)
    kp = np.ascontiguousarray(strength * np.asarray(unit, dtype=np.float64))
    if kp.shape != lum.shape:
        raise InputError(f"unit has shape {kp.shape}, expected {lum.shape}")
    out_n = np.empty((lum.size, 3))
    status = np.full(lum.size, KEPT, dtype=np.int8)
    weights = np.ascontiguousarray(svbrdf.weights[lum], dtype=np.float64)
    cos_max = math.cos(math.radians(opts.max_angle))
    held_kernel(lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, sweight, lum,
                labels[lum], rhos, lobs, weights, kp, float(opts.s), cos_max,
                int(opts.max_iter), float(opts.ftol), float(opts.xtol), out_n,
                status)  # fmt: skip
    mesh = np.asarray(lt.normal[lum], dtype=np.float64)
    mesh = mesh / np.linalg.norm(mesh, axis=1, keepdims=True)
    bad = ~_finite_unit(out_n, weights)
    out_n[bad], status[bad] = mesh[bad], KEPT
    return out_n, status


def choose_held_strength(lumitexels, svbrdf, normals, options=None, sample_weights=None):
    """The strength of :func:`held_normals`' pull chosen by held-out views.

    Everything is fitted to the training samples of
    :func:`lumitexel.validation.split_samples` (``normal_validation_fraction``,
    ``normal_seed``) and scored on the held-out samples of the lumitexels with fewer
    training samples than basis BRDFs (:func:`held_lumitexels`).  Candidates: ``"off"``,
    the rounds' treatment of such a lumitexel (the mesh normal below ``min_samples``,
    else the free fit of :func:`normal_fit`), and :func:`held_normals` with every
    strength of :data:`HELD_GRID`.  Their weights, held by the fit and predicting the
    held-out samples, are the basis blend closest to the cluster BRDF scaled to the
    lumitexel's training samples, as the projection's cluster prior gives a lumitexel
    with too few samples (and as :func:`choose_coupling` predicts).  ``normals`` (n, 3),
    the rounds' result, give the stiffness unit.  Returns ``(strength or "off",
    record)``: the lowest relative RMS (ties: ``"off"``, then the stronger pull), and
    every candidate's error with the split in ``record``.
    """
    opts = NormalOptions.resolve(options, {}, where="choose_held_strength")
    lt = lumitexels
    split = split_samples(lt, opts.normal_validation_fraction, opts.normal_seed)
    tr, idx, vin = split.train, split.train_lumitexels, split.validation_in_train
    m = svbrdf.basis_size
    lum = np.intersect1d(held_lumitexels(tr.counts, m), vin)  # training rows with held-out samples
    record = {"validation": split.summary(), "validation_lumitexels": int(lum.size)}
    if lum.size == 0:
        return "off", {**record, "candidates": []}
    sub = tr.subset(lum)
    labels = svbrdf.labels[idx[lum]]
    sw = None
    if sample_weights is not None:  # the training samples of ``sub``'s lumitexels
        owner = tr.sample_lumitexel()
        sw = np.asarray(sample_weights)[split.train_mask][np.isin(owner, lum)]
    brdfs = svbrdf.cluster_brdfs
    priors = [np.eye(len(b))[0] if brdfs is None else cluster_prior_weights(b, brdfs[c])
              for c, b in enumerate(svbrdf.bases)]  # fmt: skip
    held_w = _scaled_prior_weights(sub, labels, svbrdf, priors, opts.s)
    sv_sub = SVBRDF(labels, svbrdf.bases, held_w)
    vsel = np.isin(vin, lum)
    val, _ = split.validation.select_samples(np.repeat(vsel, split.validation.counts))
    pos = np.searchsorted(lum, vin[vsel])  # row in ``sub`` of each validation lumitexel
    obs = float(np.sum(val.reflectance.astype(np.float64) ** 2))
    # the unit from the whole training set, at the rounds' normals
    sw_tr = None if sample_weights is None else np.asarray(sample_weights)[split.train_mask]
    sv_tr = SVBRDF(svbrdf.labels[idx], svbrdf.bases, svbrdf.weights[idx])
    unit = held_unit(tr, sv_tr, np.asarray(normals, dtype=np.float64)[idx], opts, sw_tr)[lum]
    rows = np.arange(lum.size, dtype=np.int64)

    def score(nrm):
        w = _scaled_prior_weights(replace_normals(sub, nrm), labels, svbrdf, priors, opts.s)
        v = replace_normals(val, nrm[pos])
        sse = SetOps(v).sse(svbrdf.bases, labels[pos], w[pos])
        return math.sqrt(sse / obs) if obs > 0 else 0.0

    off, _, _, _, _ = _independent_fit(sub, sv_sub, opts, None, sw)
    cands = [("off", score(off))]
    for k in HELD_GRID:
        nrm, _ = held_normals(sub, sv_sub, rows, k, unit, opts, sample_weights=sw)
        cands.append((k, score(nrm)))
    # ties: "off" first, then the stronger pull (fewer changes for the same error)
    order = [0] + list(range(len(cands) - 1, 0, -1))
    best = min(order, key=lambda i: cands[i][1])
    record["candidates"] = [{"strength": k, "validation_relative_rms": float(r)}
                            for k, r in cands]  # fmt: skip
    return cands[best][0], record


def choose_normal_filter(lumitexels, svbrdf, options=None, grid=FILTER_GRID):
    """The model's normal filter (:func:`lumitexel.geometry.filter_normals`) chosen by
    held-out views.

    The fitted SVBRDF's weights and bases are held; the normals are fitted again
    (:func:`normal_fit`, one independent pass from the set's mesh normals) to the training
    samples of :func:`lumitexel.validation.split_samples` (``normal_validation_fraction``,
    ``normal_seed``: whole views or lights held out), filtered with every standard
    deviation of ``grid`` (in lumitexel spacings, :func:`lumitexel.geometry.lumitexel_spacing`)
    and without a filter, and each candidate predicts the held-out samples under its
    filtered normals with the training fit's weights (its NNLS weights at the re-fitted
    normals, held across the candidates): what the model does, which renders its
    filtered normal map with the fit's weights.  ``options``: the run's normal-fit
    options (the split, ``s``, ``max_angle`` and the rest of :func:`normal_fit`'s).
    (Weights fitted again at the filtered normals, or the cluster-prior blend of
    :func:`choose_held_strength`, chose
    1-1.5 on the DiLiGenT cat, where a filter of 1 pixel makes the model's held-out
    relighting and its normals worse; these weights choose no filter there and 1.5 on the
    demo, whose true held-out views it improves: docs/normals.md.)

    Returns
    -------
    sigma : float
        The candidate with the lowest held-out relative RMS (0: no filter); a stronger
        filter must lower it by :data:`FILTER_MIN_GAIN` at least.
    record : dict
        The split and every candidate's ``validation_relative_rms``.
    """

    opts = NormalOptions.resolve(options, {}, where="choose_normal_filter")
    split, sv_tr = _validation_split(lumitexels, svbrdf, opts)
    tr, vin, labels = split.train, split.validation_in_train, sv_tr.labels
    nrm, w, _, _ = normal_fit(tr, sv_tr, opts)
    val = split.validation
    obs = float(np.sum(val.reflectance.astype(np.float64) ** 2))
    pos, mesh_n = tr.position, unit_rows(tr.normal)
    spacing = lumitexel_spacing(pos)
    record = {"validation": split.summary(), "train_lumitexels": int(tr.n_lumitexels),
              "spacing": spacing, "candidates": []}  # fmt: skip
    best, best_rms = 0.0, math.inf
    for sigma in (0.0, *grid):
        n = filter_normals(pos, mesh_n, nrm, sigma * spacing)
        sse = SetOps(replace_normals(val, n[vin])).sse(svbrdf.bases, labels[vin], w[vin])
        rms = math.sqrt(sse / obs) if obs > 0 else 0.0
        record["candidates"].append({"sigma": float(sigma), "validation_relative_rms": rms})
        # a stronger filter only for a real gain: rounding-level differences keep the weaker
        if rms < best_rms * (1.0 - FILTER_MIN_GAIN):
            best, best_rms = float(sigma), rms
    return best, record


def _validation_split(lumitexels, svbrdf, opts):
    """The views (lights) split of the validated choices (``normal_validation_fraction``,
    ``normal_seed``) and the SVBRDF's rows of its training lumitexels."""
    split = split_samples(lumitexels, opts.normal_validation_fraction, opts.normal_seed)
    idx = split.train_lumitexels
    return split, SVBRDF(svbrdf.labels[idx], svbrdf.bases, svbrdf.weights[idx])


def normal_filter_setting(value, svbrdf, first, options=None) -> tuple[float, dict]:
    """The model's normal filter for the option ``value`` (a number, or ``"auto"``:
    :func:`choose_normal_filter` on ``first(k)``, a callable giving the first ``k``
    lumitexels of the fit's set with their samples, ``k`` at most
    :data:`FILTER_LUMITEXELS`, with the run's normal-fit ``options``).

    Returns ``(sigma, record)``: the standard deviation in lumitexel spacings and how it
    was set (``chosen_by``: ``option``, ``validation`` with the candidates' errors, ``no
    fitted normals`` (a model of a stage before the normal fit: nothing to filter) or
    ``not validated`` (no split of whole views or lights, e.g. a single image))."""
    if svbrdf.normals is None:
        return 0.0, {"sigma": 0.0, "chosen_by": "no fitted normals"}
    if value != "auto":
        return float(value), {"sigma": float(value), "chosen_by": "option"}
    k = min(int(svbrdf.labels.size), FILTER_LUMITEXELS)
    lt = first(k)
    sub = SVBRDF(svbrdf.labels[:k], svbrdf.bases, svbrdf.weights[:k])
    try:
        sigma, record = choose_normal_filter(lt, sub, options)
    except InputError as exc:
        return 0.0, {"sigma": 0.0, "chosen_by": "not validated", "reason": str(exc)}
    return sigma, {"sigma": sigma, "chosen_by": "validation", "lumitexels": k, **record}


def _fit_tables(lt, svbrdf, weighting, sample_weights):
    """``(rhos, lobs, sweight)``: the bases as the kernels' flat per-cluster tables
    (``rho`` (c, 3 m); lobes ``Cx``, ``Cz``, ``N`` (c, 3, 3 m l)) and the per-sample
    weights of ``weighting`` times ``sample_weights``."""
    m = svbrdf.basis_size
    lobes = {b.lobes for basis in svbrdf.bases for b in basis}
    if len(lobes) != 1:
        raise InputError("all basis BRDFs need the same number of lobes")
    # pad every basis to m BRDFs with the zero BRDF (rho_d = Cx = Cz = 0: value 0)
    pc = 1 + 3 * lobes.pop()
    bases = np.zeros((len(svbrdf.bases), m, 3, pc))
    bases[:, :, :, 3::3] = 1.0
    for c, basis in enumerate(svbrdf.bases):
        bases[c, : len(basis)] = stack_params(basis)
    # the same as flat per-cluster tables: rho (3 m), lobes Cx, Cz, N (3, 3 m l)
    rhos = np.ascontiguousarray(bases[..., 0].reshape(len(bases), -1))
    lobs = np.ascontiguousarray(
        np.stack([bases[..., 1::3], bases[..., 2::3], bases[..., 3::3]], axis=1).reshape(
            len(bases), 3, -1
        )
    )
    if weighting == "uniform":
        sweight = np.ones(lt.n_samples)
    elif weighting == "observed":
        y = lt.reflectance.astype(np.float64).mean(axis=1)
        sweight = 1.0 / np.maximum(y, 0.05 * y.mean()) ** 2
    else:
        raise InputError(f"weighting must be 'uniform' or 'observed', got {weighting!r}")
    if sample_weights is not None:  # robust fit (lumitexel.robust): per-sample weights
        sweight = sweight * _check_weights(sample_weights, lt.n_samples)
    return rhos, lobs, sweight


def _check_weights(w, n):
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InputError(f"sample_weights must be ({n},) finite and >= 0")
    return w


def outcome_counts(status) -> dict:
    """Counts of the per-lumitexel outcomes of :func:`normal_fit`."""
    status = np.asarray(status)
    return {
        "fitted": int(np.sum(status == FITTED)),
        "kept": int(np.sum(status == KEPT)),
        "few_samples": int(np.sum(status == FEW)),
        "failed": int(np.sum(status == FAILED)),
    }


def fit_normals(
    lumitexels: LumitexelSet,
    svbrdf: SVBRDF,
    options: NormalOptions | None = None,
    *,
    starts=None,
    clustering: dict | None = None,
    progress: Callable[[str], None] | None = None,
    sample_weights=None,
    normals_only: bool = False,
    **overrides,
) -> SVBRDF:
    """Fit a normal per lumitexel, refit the clusters and project again (§9).

    Parameters
    ----------
    lumitexels : LumitexelSet
        With the mesh normals.
    svbrdf : SVBRDF
        Result of :func:`lumitexel.project` on the same set.
    options : NormalOptions, optional
        All of the following but ``starts`` arrays, ``clustering`` and ``progress``
        (defaults and checks: :class:`lumitexel.options.NormalOptions`); keyword arguments
        of the same names override its fields.
    iterations : int
        Rounds of normal fit -> cluster refit -> projection (default 3; the paper: 1).
    pfa : bool, optional
        Run PFA in the re-projection (default: as the input SVBRDF did).
    s, min_samples, max_angle, max_iter, ftol, xtol, weighting, penalty, starts
        See :func:`normal_fit`; ``starts="rushmeier"`` (or ``"woodham"``) uses those
        photometric-stereo normals as extra start candidates.
    refit_weighting : str
        Sample weighting of the cluster refits (:func:`lumitexel.fitting.fit_brdf`).
    cluster_normals : {"mesh", "rushmeier", "auto"}
        Under which normals the materials are clustered and projected before the first
        normal fit.  ``"mesh"``: the input ``svbrdf`` as it is (the paper).
        ``"rushmeier"``: cluster again (same parameters) under the Rushmeier et al.
        normals — with narrow lobes and normals far off, clustering under the mesh
        normals fits lobes that are far too broad, and the normal fit inherits them.
        ``"auto"``: both, keeping the Rushmeier clustering where its F-RMS is at least
        :data:`AUTO_MARGIN` (25 %) lower.  The normal fit itself
        always starts from (and is bounded around) the mesh normals.
    recluster : bool
        After each normal fit cluster the materials again under the fitted normals (same
        parameters) instead of refitting each cluster's BRDF with its labels fixed:
        labels found under wrong normals can then change (narrow lobes, 4 rounds: 2.34 ->
        1.98 degrees mean, docs/normals.md); costs one clustering per round.
    pfa_warm_start, warm_pfa_iterations
        With ``pfa_warm_start`` (off), PFA and fixed labels, each round's PFA starts from
        the previous round's bases and runs ``warm_pfa_iterations`` (30) LM iterations
        instead of starting again from the initial bases: a lower fit error, but the
        bases over-fit the input views (demo held-out relighting error 22.8 -> 43.1 %,
        docs/performance.md).
    round_pfa_lumitexels : int
        PFA lumitexels per cluster (at most the projection's ``pfa_lumitexels``) of the
        projections whose result only feeds the next normal fit (every round's but the
        last; :func:`round_projection`); the last round's projection, the fit's output,
        runs PFA as the input's projection did.  0: all as the input's.
    auto_samples : int
        ``cluster_normals="auto"`` runs its F-RMS test on a random subset of about this
        many samples first and on all lumitexels only when the subset picks the
        Rushmeier normals (0: on all at once, as before).
    clustering : dict, optional
        Parameters of :func:`lumitexel.cluster` for the re-clustering (default: those
        recorded in ``svbrdf.parameters["clustering"]``, else the number of clusters).
    sample_weights : (S,) float, optional
        Per-sample weights of the normal fits (:func:`normal_fit`; the robust fit).
    few_sample_normals : str
        After the rounds, the normals of the lumitexels with fewer samples than basis
        BRDFs fitted with their weights held and a pull towards the mesh normal
        (:func:`held_normals`): a strength, ``"auto"`` (:func:`choose_held_strength`, on
        held-out views) or ``"off"``; the choice goes to ``parameters["few_sample_normals"]``.
    normals_only : bool
        The caller needs the fitted normals alone (the geometry refinement's round): the
        last round's cluster refit and projection, the few-sample step and NF are
        skipped, so the result's bases and weights are those the last normal fit started
        from and ``rms`` has no ``"NF"``.  The normals are the same bit for bit.
    normal_smoothness, normal_prior, normal_neighbours, normal_sweeps
        The spatially coupled fit of every round (:func:`normal_fit`); a
        ``normal_smoothness`` of ``"auto"`` is chosen once, before the first round, by
        held-out views (:func:`choose_coupling`, ``normal_validation_fraction``,
        ``normal_seed``); the strengths used and every candidate's validation error go to
        ``parameters["normal_coupling"]``.  On lumitexels not in memory (a chunked run)
        the fits stay independent, and the progress says so.

    Returns
    -------
    SVBRDF
        With ``normals`` (n, 3), ``rms["NF"]`` and ``normal_fit`` counts in
        ``parameters``.
    """
    if isinstance(starts, str):
        overrides["starts"] = starts
        starts = None
    opts = NormalOptions.resolve(options, overrides, where="fit_normals")
    if starts is None:
        starts = opts.starts
    return fit_normals_with(NormalOps(lumitexels), svbrdf, opts, starts=starts,
                            clustering=clustering, progress=progress,
                            sample_weights=sample_weights,
                            normals_only=normals_only)  # fmt: skip


#: ``lobe_incidence`` of an SVBRDF whose parameters do not name it (one saved before it).
INCIDENCE_DEFAULT = ProjectOptions().lobe_incidence


def round_projection(proj: dict, opts: NormalOptions) -> dict:
    """The options ``proj`` of :func:`lumitexel.project` for a projection inside the
    normal rounds whose result only feeds the next normal fit: PFA on at most
    ``opts.round_pfa_lumitexels`` lumitexels per cluster (and at most ``proj``'s
    ``pfa_lumitexels``; 0: ``proj`` as it is)."""
    cap = int(opts.round_pfa_lumitexels)
    if cap <= 0:
        return proj
    full = int(proj.get("pfa_lumitexels", ProjectOptions().pfa_lumitexels))
    return {**proj, "pfa_lumitexels": min(full, cap)}


def fit_normals_with(
    ops,
    svbrdf: SVBRDF,
    opts: NormalOptions,
    *,
    starts=None,
    clustering: dict | None = None,
    progress: Callable[[str], None] | None = None,
    sample_weights=None,
    normals_only: bool = False,
) -> SVBRDF:
    """The rounds of :func:`fit_normals` with the per-lumitexel work done by ``ops``.

    ``ops`` is a :class:`NormalOps` (a set in memory, :func:`fit_normals`) or an object
    with the same methods over another home of the lumitexels
    (:class:`lumitexel.scaleout.ChunkedOps`: a chunked store, the work as Dask tasks), so
    both run the same steps.  ``starts``: an (n, 3) array, a photometric-stereo method's
    name or None.
    """
    iterations, s, refit_weighting = opts.iterations, opts.s, opts.refit_weighting
    pfa, cluster_normals, recluster = opts.pfa, opts.cluster_normals, opts.recluster
    say = progress or (lambda msg: None)
    if svbrdf.cluster_brdfs is None:
        raise InputError("the SVBRDF holds no cluster BRDFs (needed for the refit)")
    use_pfa = bool(svbrdf.parameters.get("pfa", True)) if pfa is None else bool(pfa)
    params = dict(svbrdf.parameters)
    current = svbrdf
    counts = {}
    if isinstance(starts, str):  # only where it faces every light and view (as below)
        est, ok = ops.photometric(starts, True)
        starts = np.where(ok[:, None], est, 0.0)
    cp = ClusterOptions.pick(clustering or svbrdf.parameters.get("clustering") or {})
    cp.setdefault("materials", len(svbrdf.cluster_brdfs))
    cp.setdefault("s", s)
    # the input's projection options (recorded in its parameters), else the defaults
    # the rounds' projections skip the 1-/C-RMS: the result's chain is the input's (+ NF)
    proj = {**ProjectOptions.pick(params), "basis_size": svbrdf.basis_size, "pfa": use_pfa,
            "s": s, "error_chain": False}  # fmt: skip
    if cluster_normals != "mesh":
        # never cluster under a normal a sample is behind
        est, ok = ops.photometric("rushmeier", True)
        if starts is None:  # the Rushmeier normals are start candidates as well
            starts = np.where(ok[:, None], est, 0.0)
        # the Rushmeier projection only feeds the first normal fit (iterations >= 1): its
        # PFA on fewer lumitexels, as the rounds' (round_projection)
        current, chosen, f_rush, decided = _recluster_rushmeier(
            ops, svbrdf, np.where(ok[:, None], est, ops.normals()), cluster_normals, cp,
            round_projection(proj, opts), say, opts.auto_samples,
        )  # fmt: skip
        params["normal_fit_clustering"] = {"normals": chosen, "F_rushmeier": f_rush, **decided}
    opts, params["normal_coupling"] = _coupling(ops, current, opts, starts, sample_weights, say)
    fitted = ops
    for it in range(iterations):
        # every round starts afresh from the mesh normals (and is bounded around them),
        # with the same candidates: starting from the previous round's normals instead
        # keeps errors the earlier, worse BRDFs caused (narrow lobes, recluster: 2.4 vs 2.0)
        normals, status = ops.normal_fit(current, opts, starts, sample_weights)
        counts = outcome_counts(status)
        failed = f", {counts['failed']} failed (start kept)" if counts["failed"] else ""
        say(f"normal fit {it + 1}: {counts['fitted']} fitted, {counts['kept']} kept, "
            f"{counts['few_samples']} with too few samples{failed}")  # fmt: skip
        fitted = ops.with_normals(normals)
        if normals_only and it == iterations - 1:
            break  # the normals are the result: no refit and projection after them
        if recluster:  # materials clustered again under the fitted normals
            clus = fitted.cluster(cp)
        else:  # refit the cluster BRDFs with the new normals (§9)
            brdfs = []
            for c, brdf in enumerate(current.cluster_brdfs):
                idx = np.flatnonzero(current.labels == c)
                brdfs.append(fitted.refit(idx, brdf, s, refit_weighting) if idx.size else brdf)
            clus = Clustering(
                current.labels,
                brdfs,
                np.zeros(len(brdfs)),
                np.bincount(current.labels, minlength=len(brdfs)),
            )
        last = it == iterations - 1
        if last and use_pfa and proj.get("lobe_incidence", INCIDENCE_DEFAULT) == "auto":
            # lobe_incidence auto: chosen under the fitted normals for the fit's output; the
            # projections before took no bound, the later ones (robust rounds) hold it
            value, record = choose_incidence(
                fitted, clus, ProjectOptions.resolve(None, proj, where="project"), progress
            )
            proj = {**proj, "lobe_incidence": incidence_value(value)}
            params["lobe_incidence"] = proj["lobe_incidence"]
            params["incidence_choice"] = {**record, "chosen_on": "normal fit"}
        warm = opts.pfa_warm_start and use_pfa and not recluster
        if warm:  # PFA goes on from the previous round's bases (the same labels)
            kw = {**proj, "pfa_iterations": opts.warm_pfa_iterations}
            current = fitted.project(clus, kw, start_bases=current.bases)
        else:  # only the last round's projection is the fit's output
            current = fitted.project(clus, proj if last else round_projection(proj, opts))
    rms = dict(svbrdf.rms)
    if not normals_only:
        fitted, params["few_sample_normals"] = _few_sample_step(
            ops, fitted, current, opts, sample_weights, say
        )
        rms["NF"] = fitted.rms(current.bases, current.labels, current.weights)
        say(f"NF-RMS {rms['NF']:.5g}")
    params["normal_fit"] = {**opts.asdict(), **counts}
    if "smoothing" in current.parameters:  # the final projection's choice
        params["smoothing"] = current.parameters["smoothing"]
    return replace(
        current,
        rms=rms,
        normals=fitted.normals().astype(np.float32),
        parameters=params,
    )


class NormalOps(SetOps):
    """The per-lumitexel work of :func:`fit_normals_with` on a set in memory (and that of
    :func:`~lumitexel.projection.project_with`); over a chunked store:
    :class:`lumitexel.scaleout.ChunkedOps`, whose tasks call these on blocks."""

    @property
    def n_lumitexels(self) -> int:
        return self.lumitexels.n_lumitexels

    @property
    def n_samples(self) -> int:
        return self.lumitexels.n_samples

    def normals(self) -> np.ndarray:
        """(n, 3) the set's normals."""
        return self.lumitexels.normal

    def photometric(self, which: str, check_faces: bool):
        """``(normals (n, 3), ok (n,) bool)``: the photometric-stereo normals
        ``baselines.<which>``; with ``check_faces`` ok only where the normal faces every
        light and view of the lumitexel."""
        est, _, ok = getattr(baselines, which)(self.lumitexels)
        if check_faces:
            ok &= _faces_all(self.lumitexels, est)
        return est, ok

    def normal_fit(self, svbrdf, opts, starts=None, sample_weights=None):
        """``(normals, status)`` of :func:`normal_fit` from the set's normals."""
        normals, _, status, _ = normal_fit(
            self.lumitexels, svbrdf, opts, starts=starts, sample_weights=sample_weights
        )
        return normals, status

    def rms(self, bases, labels, weights) -> float:
        """Plain RMS of the blended predictions (:meth:`SVBRDF.rms_error`)."""
        return SVBRDF(np.asarray(labels), bases, weights).rms_error(self.lumitexels)

    def with_normals(self, normals) -> NormalOps:
        """The same lumitexels under other normals (:func:`replace_normals`)."""
        return NormalOps(replace_normals(self.lumitexels, normals))

    def cluster(self, params: dict) -> Clustering:
        return cluster(self.lumitexels, **params)

    def refit(self, idx, init, s, weighting="uniform"):
        """The BRDF of :func:`~lumitexel.fitting.fit_brdf` on lumitexels ``idx``."""
        return fit_brdf(self.lumitexels, idx, init=init, s=s, weighting=weighting).brdf

    def project(self, clustering: Clustering, options: dict, start_bases=None) -> SVBRDF:
        return project(self.lumitexels, clustering, **options, start_bases=start_bases)

    def subset_f_rms(self, sub, rush, svbrdf, cp, proj):
        """The ``auto`` test on lumitexels ``sub``: :func:`subset_f_rms`."""
        return subset_f_rms(self.lumitexels.subset(sub), rush, svbrdf, sub, cp, proj)


def _coupling(ops, svbrdf, opts, starts, sample_weights, say):
    """``(options of the rounds, record)``: ``normal_smoothness`` ``"auto"`` replaced by
    the validation's choice (:func:`choose_coupling`); on lumitexels not in memory (a
    chunked store) the independent fit."""
    auto = opts.normal_smoothness == "auto"
    if not auto and coupling_strength(opts) == (0.0, 0.0):
        return opts, {"smoothness": 0.0, "prior": 0.0}
    lt = getattr(ops, "lumitexels", None)
    if not isinstance(lt, LumitexelSet):
        say("coupled normals need the lumitexels in memory: independent normal fits in the "
            "chunked run")  # fmt: skip
        off = NormalOptions.resolve(opts, {"normal_smoothness": "0", "normal_prior": 0.0})
        return off, {"smoothness": 0.0, "prior": 0.0, "note": "chunked: independent fits"}
    if not auto:
        lam, mu = coupling_strength(opts)
        return opts, {"smoothness": lam, "prior": mu}
    try:
        lam, mu, record = choose_coupling(lt, svbrdf, opts, starts, sample_weights)
    except InputError as exc:  # no image ids or a single image: nothing to hold out
        lam, mu, record = 0.0, 0.0, {"validation": str(exc)}
    say(f"normal smoothness {lam:g}, mesh-normal prior {mu:g} (by validation)")
    chosen = NormalOptions.resolve(opts, {"normal_smoothness": lam, "normal_prior": mu})
    return chosen, {"smoothness": lam, "prior": mu, **record}


def few_sample_normals(start: LumitexelSet, fitted: LumitexelSet, svbrdf: SVBRDF,
                       options: NormalOptions | None = None, sample_weights=None,
                       progress=None):  # fmt: skip
    """The last step of :func:`fit_normals`: the normals of the lumitexels with fewer
    samples than basis BRDFs refitted with their weights held and a pull towards the
    ``start`` set's normals (``options.few_sample_normals``: a strength, ``"auto"``
    chosen by held-out views, or ``"off"``; :func:`held_normals`).

    Returns ``(set, record)``: ``fitted`` with those normals, and the choice made."""
    opts = NormalOptions.resolve(options, {}, where="few_sample_normals")
    out, record = _few_sample_step(NormalOps(start), NormalOps(fitted), svbrdf, opts,
                                   sample_weights, progress or (lambda msg: None))  # fmt: skip
    return out.lumitexels, record


def _few_sample_step(ops, fitted, svbrdf, opts, sample_weights, say):
    """``(ops, record)``: ``fitted`` (``ops``' lumitexels under the rounds' normals) with
    the normals of its lumitexels with fewer samples
    than basis BRDFs from :func:`held_normals` (``few_sample_normals``: a strength,
    ``"auto"`` by :func:`choose_held_strength`, or ``"off"``: as they are)."""
    mode = opts.few_sample_normals
    if mode == "off":
        return fitted, {"strength": "off"}
    lt = getattr(fitted, "lumitexels", None)
    base = getattr(ops, "lumitexels", None)  # under the mesh normals: the prior's centre
    counts = base.counts if isinstance(base, LumitexelSet) else ops.counts
    lum = held_lumitexels(counts, svbrdf.basis_size)
    if lum.size == 0:
        return fitted, {"strength": "off", "lumitexels": 0}
    if not isinstance(lt, LumitexelSet) or not isinstance(base, LumitexelSet):
        say("few-sample normals need the lumitexels in memory: left as fitted in the "
            "chunked run")  # fmt: skip
        return fitted, {"strength": "off", "note": "chunked"}
    record = {}
    if mode == "auto":
        try:
            strength, record = choose_held_strength(base, svbrdf, lt.normal, opts,
                                                    sample_weights)  # fmt: skip
        except InputError as exc:  # no image ids or a single image: nothing to hold out
            strength, record = "off", {"validation": str(exc)}
    else:
        strength = float(mode)
    if strength == "off":
        say(f"few-sample normals: {lum.size} lumitexels with fewer samples than basis "
            "BRDFs left as fitted (by validation)")  # fmt: skip
        return fitted, {"strength": "off", **record}
    unit = held_unit(lt, svbrdf, lt.normal, opts, sample_weights)[lum]
    nrm, status = held_normals(base, svbrdf, lum, strength, unit, opts,
                               sample_weights=sample_weights)  # fmt: skip
    out = np.array(lt.normal)  # the other rows exactly as the rounds left them
    out[lum] = nrm
    n_fit = int(np.sum(status == FITTED))  # the others: within xtol of the mesh normal
    say(f"few-sample normals: {n_fit} of {lum.size} lumitexels with fewer samples than basis "
        f"BRDFs moved (weights held, pull {strength:g}"
        + (", by validation)" if mode == "auto" else ")"))  # fmt: skip
    return NormalOps(replace(lt, normal=out)), {"strength": strength, "moved": n_fit,
                                      "lumitexels": int(lum.size), **record}  # fmt: skip


def choose_coupling(lumitexels, svbrdf, options=None, starts=None, sample_weights=None):
    """The coupling strengths of the normal fit chosen by held-out views.

    The independent fit (:func:`normal_fit`) and, from it, the coupled fit of every
    smoothness of :data:`SMOOTHNESS_GRID` (with the given ``normal_prior``) run on the
    training samples of :func:`lumitexel.validation.split_samples`
    (``normal_validation_fraction``, ``normal_seed``).  Each candidate predicts the
    held-out samples with its normals and, per lumitexel, the basis blend closest to the
    cluster BRDF scaled to fit the lumitexel's training samples (free weights fitted to a
    few training samples extrapolate the bases' lobes: 1200-1600 % held-out error on the
    demo, which drowns the normals' effect).  Returns ``(smoothness, prior, record)`` of
    the lowest relative RMS there (ties: the weaker), ``record`` holding every
    candidate's error and the split.
    """
    opts = NormalOptions.resolve(options, {}, where="choose_coupling")
    lt = lumitexels
    split, sv_tr = _validation_split(lt, svbrdf, opts)
    tr, idx, vin = split.train, split.train_lumitexels, split.validation_in_train
    labels = sv_tr.labels
    sw = None if sample_weights is None else np.asarray(sample_weights)[split.train_mask]
    st = None if starts is None else np.asarray(starts, dtype=np.float64)[idx]
    n0, w0, status, _, tables = _independent_fit(tr, sv_tr, opts, st, sw)
    prob = _CoupledProblem(tr, tables, opts, status)
    obs = float(np.sum(split.validation.reflectance.astype(np.float64) ** 2))
    brdfs = svbrdf.cluster_brdfs
    priors = [np.eye(len(b))[0] if brdfs is None else cluster_prior_weights(b, brdfs[c])
              for c, b in enumerate(svbrdf.bases)]  # fmt: skip
    cands, scores = [], []
    mu = float(opts.normal_prior)
    for lam in SMOOTHNESS_GRID:
        nrm = n0 if lam == mu == 0.0 else prob.solve(n0, w0, lam, mu)[0]
        w = _scaled_prior_weights(replace_normals(tr, nrm), labels, svbrdf, priors, opts.s)
        val = replace_normals(split.validation, nrm[vin])
        sse = SetOps(val).sse(svbrdf.bases, labels[vin], w[vin])
        cands.append((lam, mu))
        scores.append(math.sqrt(sse / obs) if obs > 0 else 0.0)
    best = int(np.argmin(scores))
    record = {
        "candidates": [
            {"smoothness": a, "prior": b, "validation_relative_rms": float(r)}
            for (a, b), r in zip(cands, scores, strict=True)
        ],  # fmt: skip
        "validation": split.summary(),
    }
    return cands[best][0], cands[best][1], record


def _scaled_prior_weights(lt, labels, svbrdf, priors, s):
    """(n, m) weights ``a_L p_c``: the basis blend ``p_c`` closest to lumitexel ``L``'s
    cluster BRDF (``priors[c]``), scaled to fit its samples best (least squares,
    ``a_L >= 0``); the predictor of :func:`choose_coupling`."""
    w = np.zeros((lt.n_lumitexels, svbrdf.basis_size))
    for c, basis in enumerate(svbrdf.bases):
        idx = np.flatnonzero(labels == c)
        if idx.size == 0:
            continue
        g, h, _ = normal_equations(lt, basis, idx, s)
        p = priors[c]
        den = np.einsum("i,kij,j->k", p, g, p)
        scale = np.maximum(h @ p, 0.0) / np.where(den > 0.0, den, np.inf)
        w[idx, : len(basis)] = scale[:, None] * p[None, :]
    return w


def subset_f_rms(lts, rush, svbrdf, sub, cp, proj):
    """``(F mesh, F Rushmeier)`` on a subset ``lts`` (lumitexels ``sub`` of a set, under
    its mesh normals): the plain RMS of ``svbrdf`` on them against that of the clustering
    and projection of ``lts`` under the Rushmeier normals ``rush`` (k, 3)."""
    ltr = replace_normals(lts, rush)
    svr = project(ltr, cluster(ltr, **cp), **proj)
    own = SVBRDF(svbrdf.labels[sub], svbrdf.bases, svbrdf.weights[sub])
    return float(own.rms_error(lts)), float(svr.rms_error(ltr))


def _faces_all(lt, normals):
    """(n,) bool: ``normals[i]`` faces every light and view of lumitexel ``i``."""
    owner = lt.sample_lumitexel()
    nrm = np.asarray(normals, dtype=np.float64)[owner]
    lit = np.einsum("ij,ij->i", lt.light, nrm) > 0.0
    seen = np.einsum("ij,ij->i", lt.view, nrm) > 0.0
    return np.logical_and.reduceat(lit & seen, lt.offsets[:-1])


def _recluster_rushmeier(ops, svbrdf, rush, mode, cp, proj, say, auto_samples=0):
    """Cluster and project under the Rushmeier normals ``rush``; pick by F-RMS (``auto``).

    With ``auto_samples > 0`` (mode ``auto``, a set with more samples) the F-RMS test runs
    first on a random subset of lumitexels (seeded by the clustering's seed) holding about
    that many samples: the Rushmeier clustering and projection of the subset against the
    input SVBRDF on the same lumitexels.  Only when the subset picks the Rushmeier normals
    do the clustering and projection of all lumitexels follow (and decide), so a mesh
    choice costs the subset alone and a Rushmeier choice gives the full run's result.
    """
    n = ops.n_lumitexels
    decided = {}
    if mode == "auto" and auto_samples > 0 and ops.n_samples > auto_samples:
        k = max(1, int(auto_samples * n / ops.n_samples))
        sub = np.sort(np.random.default_rng(cp.get("seed", 0)).choice(n, k, replace=False))
        f_mesh, f_rush = ops.subset_f_rms(sub, rush[sub], svbrdf, cp, proj)
        use = f_rush < (1.0 - AUTO_MARGIN) * f_mesh
        decided = {"subset_lumitexels": int(k), "subset_F_mesh": f_mesh,
                   "subset_F_rushmeier": f_rush}  # fmt: skip
        say(f"clustering under Rushmeier normals, {k} of {n} lumitexels: F-RMS {f_rush:.5g} "
            f"(mesh normals {f_mesh:.5g})")  # fmt: skip
        if not use:
            say("using the mesh clustering")
            return svbrdf, "mesh", f_rush, decided
    opr = ops.with_normals(rush)
    svr = opr.project(opr.cluster(cp), proj)
    f_mesh = float(ops.rms(svbrdf.bases, svbrdf.labels, svbrdf.weights))
    f_rush = float(opr.rms(svr.bases, svr.labels, svr.weights))
    use = mode == "rushmeier" or f_rush < (1.0 - AUTO_MARGIN) * f_mesh
    say(f"clustering under Rushmeier normals: F-RMS {f_rush:.5g} (mesh normals {f_mesh:.5g}); "
        f"using the {'Rushmeier' if use else 'mesh'} clustering")  # fmt: skip
    return (svr, "rushmeier", f_rush, decided) if use else (svbrdf, "mesh", f_rush, decided)


def replace_normals(lumitexels: LumitexelSet, normals) -> LumitexelSet:
    """A copy of the set with other normals (validated; the sample arrays are shared)."""
    nrm = unit_rows(normals)
    n = lumitexels.n_lumitexels
    if nrm.shape != (n, 3):
        raise InputError(f"normals of shape {nrm.shape}, expected ({n}, 3)")
    if not np.all(np.isfinite(nrm)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(nrm), axis=1))[0])
        raise InputError(f"normal {bad} is not finite (or of length 0)")
    # the other arrays are the (validated) set's own: only the normals are new
    return LumitexelSet._derived(
        offsets=lumitexels.offsets,
        position=lumitexels.position,
        normal=nrm.astype(np.float32),
        light=lumitexels.light,
        view=lumitexels.view,
        reflectance=lumitexels.reflectance,
        image=lumitexels.image,
        texel=lumitexels.texel,
        origin=lumitexels.origin,
    )
