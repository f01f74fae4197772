"""Robust fitting: samples the reflection model cannot explain, found and left out.

Real photographs hold samples that are not direct reflection of the light: cast
shadows (much darker than the model predicts), interreflection in concave regions
(brighter), and on single-view data there is no mesh whose shadow rays would find
them (§5).  They enter a least-squares fit as if they were reflectance and pull the
BRDFs and, most, the normals.  This module detects them by iteratively reweighted
fitting (IRLS) on the relative residual of each sample against the current model,

.. math::  r_i = (\\bar y_i - \\bar p_i) / \\max(\\bar p_i, \\phi \\langle \\bar p \\rangle_L),

(``ybar`` / ``pbar``: the mean over the colour channels of the observed / predicted
sample, ``<pbar>_L`` the mean prediction of the sample's lumitexel, ``phi`` =
:data:`FLOOR`), scaled by a robust global scale ``sigma = 1.4826 MAD(r)`` and weighted
by Tukey's biweight (``c = 4.685``) or the Cauchy weight (``c = 2.385``) of
``r / sigma`` (:func:`robust_weights`).

The fits take the weights as follows: a sample whose weight is below
:data:`LEAVE_OUT` is left out of every fit (the LM cluster fits, the NNLS
projection and the normal fit, which have no per-sample weight input, see
docs/robust-fitting.md); the normal fit (whose kernel takes per-sample weights) weights
the remaining samples by ``w``.  Every lumitexel keeps at least ``min_keep`` samples
(its best-fitting ones), so no pixel loses its estimate.  :func:`fit_photometric` runs
the outer loop: fit, weights, refit on the kept samples, ``rounds`` times.

The loop is one driver, :func:`fit_normals_robust_with`, run with :class:`RobustOps` (a
set in memory, :func:`fit_normals_robust`) or with
:class:`lumitexel.scaleout.ChunkedRobust` (a chunked store on Dask workers): residuals,
weights and keep masks are per lumitexel and run per block; the scale ``sigma`` is a
global median, computed over blocks exactly (:func:`mad_scale_of_blocks`: a radix
selection on the float64 order keys, per-block histograms narrowing the bracket of the
middle values until few enough are gathered), so both runs leave out the same samples.
A set in memory with more than twice ``NormalOptions.fit_lumitexels`` lumitexels, or more
than twice ``NormalOptions.fit_samples`` samples (dense photometric data: DiLiGenT's 90
samples per pixel), runs the loop on a seeded draw (:func:`draw_size`) and then gives
every lumitexel its cluster, weights and normal under the draw's bases in one pass
(:func:`assign_clusters`, the comment before ``_fit_on_draw``; the bird-size set's normal
stage in a fraction of the time).

Per-light scales (:func:`light_scales`): data without calibrated light intensities
(psmImages) are fitted, then each light's RGB scale is the least-squares ratio of the
observed to the predicted samples of that light over all pixels, normalized to mean 1
per channel; dividing the samples by it and refitting is one round of the joint
estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .baselines import woodham
from .brdf.lafortune import predict, stack_params
from .clustering import cluster
from .depth import cast_shadows
from .errors import InputError
from .fitting import lumitexel_errors
from .kernels.samples import CHUNK, blend_predict_kernel, chunks, segment_top
from .lumitexels import LumitexelSet
from .normals import (
    NormalOps,
    few_sample_normals,
    fit_normals,
    fit_normals_with,
    replace_normals,
    round_projection,
)
from .options import ClusterOptions, NormalOptions, ProjectOptions, smoothness_value
from .projection import SVBRDF, project, project_weights, weights_in_bases
from .tint import choose_tint, diffuse_part, expand_tint, solve_tint, stiffness

__all__ = [
    "FLOOR",
    "LEAVE_OUT",
    "ROBUST",
    "Kept",
    "RobustOps",
    "assign_clusters",
    "block_residuals",
    "estimate_light_scales",
    "fit_normals_robust",
    "fit_normals_robust_with",
    "draw_lumitexels",
    "first_queries",
    "fit_photometric",
    "keep_samples",
    "light_scales",
    "mad_scale",
    "mad_scale_of_blocks",
    "median_of_blocks",
    "predict_samples",
    "relative_residuals",
    "robust_weights",
    "scale_lights",
    "select_ranks",
    "single_view",
]

#: Robust loss functions and their tuning constants (95 % efficiency under Gaussian noise).
ROBUST = {"tukey": 4.685, "cauchy": 2.385}
#: The loss of ``robust="auto"`` (the default): Cauchy lowered the held-out error on the
#: multi-view studio captures (bumpy 0.64x, bust 0.92x, the demo 0.96x of the plain fit)
#: and on DiLiGenT (mean 0.75x of Lambertian's against 0.86x plain, Tukey 0.80x);
#: ``benchmarks/robust_multiview.py``, ``benchmarks/diligent.py --robust cauchy``.
AUTO = "cauchy"
#: The prediction floor of the relative residual, relative to the lumitexel's mean.
FLOOR = 0.1
#: Samples with a robust weight below this are left out of every fit.
LEAVE_OUT = 0.25


def predict_samples(
    lumitexels: LumitexelSet, svbrdf: SVBRDF, lumitexels_in_svbrdf=None, normals=None
) -> np.ndarray:
    """The SVBRDF's prediction ``f u_z`` of every sample (reflectance-sample units).

    Parameters
    ----------
    lumitexels : LumitexelSet
    svbrdf : SVBRDF
    lumitexels_in_svbrdf : (n,) int, optional
        Row of the SVBRDF of each lumitexel (default: the same index).
    normals : (n, 3) float, optional
        Normals per lumitexel (default: the SVBRDF's fitted normals, else the set's).

    Returns
    -------
    pred : (S, 3) float64
    """
    lt = lumitexels
    n = lt.n_lumitexels
    svbrdf = expand_tint(svbrdf)  # a tint as its untinted equivalent (lumitexel.tint)
    rows = np.arange(n) if lumitexels_in_svbrdf is None else np.asarray(lumitexels_in_svbrdf)
    if rows.shape != (n,) or rows.min() < 0 or rows.max() >= svbrdf.labels.size:
        raise InputError(f"lumitexels_in_svbrdf must be ({n},) rows of the SVBRDF")
    if normals is None:
        normals = svbrdf.normals[rows] if svbrdf.normals is not None else lt.normal
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    pred = np.zeros((lt.n_samples, 3))
    stacks = [stack_params(basis) for basis in svbrdf.bases]
    if len({p.shape[2] for p in stacks}) > 1:  # lobe counts differ between clusters
        return _predict_samples_numpy(lt, svbrdf, rows, normals, stacks, pred)
    # one numba pass: per cluster and basis BRDF the same products and sums in the same
    # order as the numpy form below (a basis BRDF left out where every weight of its
    # cluster's lumitexels is 0, as there), without its gathered copies
    nb_max = max(p.shape[0] for p in stacks)
    params = np.zeros((len(stacks), nb_max, 3, stacks[0].shape[2]))
    active = np.zeros((len(stacks), nb_max), dtype=np.bool_)
    lab = svbrdf.labels[rows]
    for c, p in enumerate(stacks):
        params[c, : p.shape[0]] = p
        mine = rows[lab == c]
        if mine.size:
            active[c, : p.shape[0]] = np.any(svbrdf.weights[mine, : p.shape[0]] != 0, axis=0)
    blend_predict_kernel(lt.offsets, lt.light, lt.view, normals, np.ascontiguousarray(rows),
                         np.ascontiguousarray(svbrdf.labels), svbrdf.weights, params, active,
                         pred)  # fmt: skip
    return pred


def _predict_samples_numpy(lt, svbrdf, rows, normals, stacks, pred):
    """:func:`predict_samples` cluster by cluster in numpy (clusters with different lobe
    counts)."""
    owner = lt.sample_lumitexel()
    srow = rows[owner]
    lab = svbrdf.labels[srow]
    for c, basis in enumerate(svbrdf.bases):
        sel = np.flatnonzero(lab == c)
        if sel.size == 0:
            continue
        params = stacks[c]
        for k in range(len(basis)):
            w = svbrdf.weights[srow[sel], k].astype(np.float64)
            if not np.any(w):
                continue
            p = predict(params[k], lt.light[sel], lt.view[sel], normals[owner[sel]])
            pred[sel] += w[:, None] * p
    return pred


def relative_residuals(lumitexels: LumitexelSet, pred, floor: float = FLOOR) -> np.ndarray:
    """``r = (ybar - pbar) / max(pbar, floor <pbar>_L)`` per sample (module docstring).

    Returns
    -------
    r : (S,) float64
    """
    lt = lumitexels
    y = lt.reflectance.astype(np.float64).mean(axis=1)
    p = np.asarray(pred, dtype=np.float64).mean(axis=1)
    owner = lt.sample_lumitexel()
    mean_p = np.bincount(owner, weights=p, minlength=lt.n_lumitexels) / np.maximum(lt.counts, 1)
    den = np.maximum(p, floor * mean_p[owner])
    den = np.maximum(den, 1e-12)
    return (y - p) / den


def block_residuals(lumitexels: LumitexelSet, svbrdf: SVBRDF, chunk: int = CHUNK):
    """``relative_residuals(lumitexels, predict_samples(lumitexels, svbrdf))`` (S,) float64,
    computed ``chunk`` lumitexels at a time: the same numbers (every sample's
    prediction and every lumitexel's mean are its own), without the (S, 3) predictions and
    the per-sample temporaries of the whole set at once (on 12 M samples about 1 GB at the
    peak of the robust rounds)."""
    lt = lumitexels
    r = np.empty(lt.n_samples)
    for a, b in chunks(lt.n_lumitexels, chunk):
        rows = np.arange(a, b)
        sub = lt.subset(rows)
        r[lt.offsets[a] : lt.offsets[b]] = relative_residuals(
            sub, predict_samples(sub, svbrdf, lumitexels_in_svbrdf=rows)
        )
    return r


def single_view(lumitexels: LumitexelSet) -> bool:
    """Every sample viewed along ``(0, 0, -1)``: a single-view photometric-stereo set
    (:mod:`lumitexel.photometric`'s orthographic camera)."""
    return bool(np.allclose(lumitexels.view, [0.0, 0.0, -1.0], atol=1e-6))


def mad_scale(r) -> float:
    """Robust scale ``1.4826 median |r - median r|`` (consistent for Gaussian noise)."""
    r = np.asarray(r, dtype=np.float64)
    med = np.median(r)
    dev = np.abs(r - med)
    return float(1.4826 * np.median(dev, overwrite_input=True))


def robust_weights(r, kind: str = "tukey", scale: float | None = None) -> np.ndarray:
    """Tukey biweight ``(1 - (r / c sigma)^2)^2`` (0 beyond ``c sigma``) or Cauchy weight
    ``1 / (1 + (r / c sigma)^2)`` of residuals ``r``; ``sigma`` defaults to
    :func:`mad_scale`.

    Returns
    -------
    w : (S,) float64 in [0, 1]
    """
    if kind not in ROBUST:
        raise InputError(f"robust must be one of {', '.join(ROBUST)}, got {kind!r}")
    r = np.asarray(r, dtype=np.float64)
    sigma = mad_scale(r) if scale is None else float(scale)
    if not sigma > 0.0:
        return np.ones_like(r)
    u = r / (ROBUST[kind] * sigma)
    if kind == "tukey":
        return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
    return 1.0 / (1.0 + u * u)


def _keep_mask(lt: LumitexelSet, w, min_keep: int) -> np.ndarray:
    """``w >= LEAVE_OUT``, plus each lumitexel's ``min_keep`` highest-weight samples (ties:
    the earlier sample; the ranks of a stable sort within each lumitexel, by a numba
    kernel over the CSR segments: no temporaries of the set's size)."""
    w = np.ascontiguousarray(w, dtype=np.float64)
    keep = w >= LEAVE_OUT
    segment_top(lt.offsets, w, int(min_keep), keep)
    return keep


# ------------------------------------------------------ the exact median of blocks
#: Bits of the order key of a float64 that one pass of :func:`select_ranks` resolves
#: (a histogram of ``2**RADIX`` bins per block).
RADIX = 16
#: A bracket holding at most this many values is gathered and sorted, not refined.
GATHER = 1 << 16


def order_keys(x) -> np.ndarray:
    """(k,) uint64 keys that sort as the float64 values ``x`` do (the sign bit flipped for
    positive values, every bit for negative ones; ``-0.0`` sorts just below ``+0.0``)."""
    b = np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)
    return np.where(b >> np.uint64(63), ~b, b | np.uint64(1 << 63))


def from_keys(k) -> np.ndarray:
    """The float64 values of :func:`order_keys`' keys ``k``."""
    k = np.asarray(k, dtype=np.uint64)
    b = np.where(k >> np.uint64(63), k & np.uint64((1 << 63) - 1), ~k)
    return np.ascontiguousarray(b).view(np.float64)


def rank_pass(values, center, queries) -> list:
    """One block's part of a pass of :func:`select_ranks`: for every ``(prefix, bits,
    gather)`` of ``queries``, among the block's values (``|values - center|`` when
    ``center`` is given) whose keys' top ``bits`` bits are ``prefix``: their keys
    (``gather``), else the counts of their next :data:`RADIX` key bits as ``(bins,
    counts)`` of the non-empty bins."""
    v = np.asarray(values, dtype=np.float64)
    if center is not None:
        v = np.abs(v - center)
    keys = order_keys(v)
    out = []
    for prefix, bits, gather in queries:
        sel = keys if bits == 0 else keys[(keys >> np.uint64(64 - bits)) == np.uint64(prefix)]
        if gather:
            out.append(sel)
            continue
        digit = (sel >> np.uint64(64 - bits - RADIX)) & np.uint64((1 << RADIX) - 1)
        hist = np.bincount(digit.astype(np.int64), minlength=1 << RADIX)
        bins = np.flatnonzero(hist)
        out.append((bins, hist[bins]))
    return out


def first_queries(n: int, gather: int = GATHER) -> list:
    """The queries of the first pass of :func:`select_ranks` over ``n`` values (a block's
    :func:`rank_pass` of them may be computed with the values, ``first=``)."""
    return [(0, 0, n <= gather)]


def select_ranks(each, n: int, ranks, center=None, gather: int = GATHER,
                 first=None) -> list[float]:  # fmt: skip
    """The values of 0-based ``ranks`` among ``n`` values held in blocks, exactly
    (radix selection on :func:`order_keys`): every pass asks each block for a
    :func:`rank_pass` (``each(center, queries)`` returns them in block order) and
    narrows the bracket of every rank by :data:`RADIX` key bits, until a bracket holds
    at most ``gather`` values (they are gathered and sorted) or one key.

    Parameters
    ----------
    each : callable
        ``each(center, queries) -> [rank_pass(block, center, queries) for each block]``
        (in memory a list comprehension; over a chunked store Dask tasks,
        :mod:`lumitexel.scaleout`).
    n : int
        Values in all blocks.
    ranks : sequence of int
        In ``[0, n)``.
    center : float, optional
        Select among ``|v - center|`` instead of the values ``v``.
    first : list, optional
        The blocks' :func:`rank_pass` of :func:`first_queries` (the first pass, done).

    Returns
    -------
    list of float
        The value of each rank, in the order of ``ranks``.
    """
    state = {int(k): (0, 0, int(k), int(n)) for k in ranks}  # prefix, bits, rank in, size
    if any(not 0 <= k < n for k in state):
        raise InputError(f"select_ranks: ranks must lie in [0, {n})")
    found: dict[int, float] = {}
    while len(found) < len(state):
        todo = {k: v for k, v in state.items() if k not in found}
        for k, (p, b, _, _) in todo.items():
            if b == 64:  # one key left: the value itself
                found[k] = float(from_keys(np.array([p], dtype=np.uint64))[0])
        todo = {k: v for k, v in todo.items() if k not in found}
        if not todo:
            break
        queries = sorted({(p, b, size <= gather) for p, b, _, size in todo.values()})
        if first is not None and queries == first_queries(n, gather):
            parts, first = first, None
        else:
            parts = each(center, queries)
        for q, (p, b, gathered) in enumerate(queries):
            if gathered:
                keys = np.sort(np.concatenate([part[q] for part in parts]))
            else:
                hist = np.zeros(1 << RADIX, dtype=np.int64)
                for part in parts:
                    hist[part[q][0]] += part[q][1]
                cum = np.cumsum(hist)
            for k, (p2, b2, rank, _) in todo.items():
                if (p2, b2) != (p, b):
                    continue
                if gathered:
                    found[k] = float(from_keys(keys[rank : rank + 1])[0])
                else:
                    j = int(np.searchsorted(cum, rank, side="right"))
                    below = int(cum[j - 1]) if j else 0
                    state[k] = ((p << RADIX) | j, b + RADIX, rank - below, int(hist[j]))
    return [found[int(k)] for k in ranks]


def median_of_blocks(each, n: int, center=None, gather: int = GATHER, first=None) -> float:
    """``np.median`` of ``n`` values held in blocks (of ``|v - center|`` with ``center``),
    bit for bit: the middle value, or the mean of the middle two as NumPy takes it
    (:func:`select_ranks`)."""
    ranks = [n // 2] if n % 2 else [n // 2 - 1, n // 2]
    values = select_ranks(each, n, ranks, center, gather, first)
    return float(np.mean(np.array(values, dtype=np.float64)))


def mad_scale_of_blocks(each, n: int, gather: int = GATHER, first=None) -> float:
    """:func:`mad_scale` of ``n`` residuals held in blocks, bit for bit (two exact
    medians, :func:`median_of_blocks`; ``first``: the blocks' first pass of the first)."""
    med = median_of_blocks(each, n, None, gather, first)
    return float(1.4826 * median_of_blocks(each, n, med, gather))


# -------------------------------------------------------------- the robust rounds
def restart_normals(sub: LumitexelSet, restart: str, normals=None) -> LumitexelSet:
    """The kept samples ``sub`` of a round under the start normals of its normal fit
    (:func:`fit_normals_robust`'s ``restart``; ``normals`` (n, 3): the previous fit's)."""
    if restart == "fitted":
        return replace_normals(sub, np.asarray(normals).astype(np.float64))
    if restart == "lambert":
        est, _, ok = woodham(sub)
        ok &= est[:, 2] < -0.05
        return replace_normals(sub, np.where(ok[:, None], est, sub.normal))
    return sub


def keep_samples(lt: LumitexelSet, r, robust: str, sigma: float, min_keep: int,
                 restart: str, normals=None, shadowed=None):  # fmt: skip
    """One round's kept samples of ``lt`` (a set or a block of whole lumitexels): the
    weights of the residuals ``r`` (S,), the keep mask (:data:`LEAVE_OUT`, ``min_keep``
    per lumitexel), the kept samples under the round's start normals.

    Returns
    -------
    sub : LumitexelSet
        The kept samples (every lumitexel of ``lt``, in order).
    w_kept : (S_kept,) float64
        Their robust weights (the normal fit takes ``max(w, LEAVE_OUT)``).
    kept : (n,) float64
        Samples kept per lumitexel.
    """
    w = robust_weights(r, robust, sigma) if robust != "off" else np.ones(lt.n_samples)
    if shadowed is not None:
        w = np.where(shadowed, 0.0, w)
    keep = _keep_mask(lt, w, min_keep)
    sub, idx = lt.select_samples(keep)
    if idx.size != lt.n_lumitexels:  # cannot happen with min_keep >= 1
        raise InputError("robust fit: a lumitexel lost every sample")
    sub = restart_normals(sub, restart, normals)
    kept = np.bincount(lt.sample_lumitexel(), weights=keep, minlength=lt.n_lumitexels)
    return sub, w[keep], kept


@dataclass
class Kept:
    """A round's kept samples as :meth:`RobustOps.keep` returns them.

    Attributes
    ----------
    ops : object
        The work on the kept samples (a :class:`RobustOps`, or its chunked counterpart).
    sample_weights : (S_kept,) float64 or str
        The normal fit's per-sample weights (an array, or where the chunked fit reads them).
    kept : (n,) float64
        Samples kept per lumitexel.
    left_out, mean_weight, cast_shadow : float
        Fraction of the samples left out, mean robust weight of the kept ones, fraction
        in cast shadow.
    """

    ops: object
    sample_weights: object
    kept: np.ndarray
    left_out: float
    mean_weight: float
    cast_shadow: float = 0.0


class RobustOps:
    """The work of :func:`fit_normals_robust_with` on a set in memory; over a chunked
    store: :class:`lumitexel.scaleout.ChunkedRobust` (per block as Dask tasks)."""

    def __init__(self, lumitexels: LumitexelSet):
        self.lumitexels = lumitexels
        self._r = None

    @property
    def counts(self) -> np.ndarray:
        return self.lumitexels.counts

    def single_view(self) -> bool:
        return single_view(self.lumitexels)

    def fit_normals(self, svbrdf, opts, clustering, progress, sample_weights=None) -> SVBRDF:
        return fit_normals(self.lumitexels, svbrdf, opts, clustering=clustering,
                           progress=progress, sample_weights=sample_weights)  # fmt: skip

    def cluster(self, params: dict, start=None):
        return cluster(self.lumitexels, start=start, **params)

    def project(self, clustering, options: dict) -> SVBRDF:
        return project(self.lumitexels, clustering, **options)

    def residual_scale(self, svbrdf: SVBRDF) -> float:
        """The relative residuals against ``svbrdf`` (kept for :meth:`keep`) and their
        :func:`mad_scale`."""
        self._r = block_residuals(self.lumitexels, svbrdf)
        return mad_scale(self._r)

    def keep(self, svbrdf, robust, sigma, min_keep, restart, shadows) -> Kept:
        """The kept samples of the residuals of the last :meth:`residual_scale`
        (:func:`keep_samples`; with ``shadows`` the cast shadows of the height field of
        ``svbrdf``'s normals are left out too)."""
        lt = self.lumitexels
        shadowed = None
        if shadows:  # cast shadows of the height field of the current normals
            shadowed = cast_shadows(lt, svbrdf.normals.astype(np.float64))[0]
        sub, w_kept, kept = keep_samples(lt, self._r, robust, sigma, min_keep, restart,
                                         svbrdf.normals, shadowed)  # fmt: skip
        return Kept(RobustOps(sub), np.maximum(w_kept, LEAVE_OUT), kept,
                    float(1.0 - sub.n_samples / lt.n_samples), float(w_kept.mean()),
                    0.0 if shadowed is None else float(shadowed.mean()))  # fmt: skip


def fit_normals_robust(
    lumitexels: LumitexelSet,
    svbrdf: SVBRDF,
    options: NormalOptions | None = None,
    *,
    clustering: dict | None = None,
    progress=None,
    restart: str = "fitted",
    min_keep: int = 6,
) -> tuple[SVBRDF, dict]:
    """:func:`lumitexel.normals.fit_normals`, then ``options.robust_rounds`` rounds of the
    robust outer loop (module docstring) when ``options.robust`` is not ``"off"``: the
    weights from the current fit, then clustering (the parameters ``clustering``, as
    ``fit_normals`` re-clusters), projection and normal fit on the kept samples, with
    the kept samples' weights in the normal fit.

    Parameters
    ----------
    lumitexels : LumitexelSet
    svbrdf : SVBRDF
        The projection of ``lumitexels`` (:func:`lumitexel.project`).
    options : NormalOptions
        ``robust`` (``"auto"``: :data:`AUTO`, Cauchy, on single- and multi-view sets alike:
        it lowered the held-out error on both, docs/robust-fitting.md), ``robust_rounds``
        and ``robust_shadows`` (cast shadows of the height field integrated from the
        current normals, :func:`lumitexel.depth.cast_shadows`, left out as well) select
        the loop; the rest go to ``fit_normals``.
    clustering : dict, optional
        Parameters of :func:`lumitexel.cluster` (default: ``svbrdf.parameters``'s).
    restart : {"fitted", "input", "lambert"}
        Start (and bound centre) of the normal fits of the robust rounds: the previous
        round's fitted normals (default: the first fit is bounded around Lambertian
        normals that the outliers pulled off), the input normals, or Woodham's normals
        from the kept samples.
    min_keep : int
        Samples every lumitexel keeps (its best-fitting ones).

    Returns
    -------
    svbrdf : SVBRDF
        On all lumitexels of the input (fitted to the kept samples); its
        ``parameters["robust"]`` holds the summary of ``info``.
    info : dict
        Empty for ``"off"``; else the fraction of samples left out (``left_out``), the
        mean weight of the kept ones (``mean_weight``), quantiles of the per-lumitexel
        fraction left out, the per-lumitexel fraction (``left_out_per_lumitexel``, (n,)
        array), the scale of each round, and ``plain``: the SVBRDF of step 1 (the plain
        fit, which :mod:`lumitexel.heldout` scores beside the robust one).
    """
    opts = NormalOptions.resolve(options, {}, where="fit_normals_robust")
    size = draw_size(lumitexels.n_lumitexels, lumitexels.n_samples, opts.fit_lumitexels,
                     opts.fit_samples)  # fmt: skip
    drawn = size < lumitexels.n_lumitexels
    if (drawn or opts.final_pass) and not opts.robust_shadows:
        return _fit_on_draw(lumitexels, svbrdf, opts, size, clustering=clustering,
                            progress=progress, restart=restart, min_keep=min_keep)  # fmt: skip
    return fit_normals_robust_with(RobustOps(lumitexels), svbrdf, opts, clustering=clustering,
                                   progress=progress, restart=restart,
                                   min_keep=min_keep)  # fmt: skip


def fit_normals_robust_with(
    ops,
    svbrdf: SVBRDF,
    opts: NormalOptions,
    *,
    clustering: dict | None = None,
    progress=None,
    restart: str = "fitted",
    min_keep: int = 6,
) -> tuple[SVBRDF, dict]:
    """The steps of :func:`fit_normals_robust` with the work done by ``ops``: a
    :class:`RobustOps` (a set in memory) or :class:`lumitexel.scaleout.ChunkedRobust`
    (a chunked store: residuals, the exact MAD scale (:func:`mad_scale_of_blocks`), the
    kept samples and the stages on them as Dask tasks), so both take the same steps."""
    robust, rounds = opts.robust, opts.robust_rounds
    if robust == "auto":  # held-out error, docs/robust-fitting.md: cauchy on both kinds
        robust = AUTO
    if robust not in ("off", *ROBUST):
        raise InputError(f"robust must be 'off' or one of {', '.join(ROBUST)}, got {robust!r}")
    if restart not in ("fitted", "input", "lambert"):
        raise InputError(f"restart must be 'fitted', 'input' or 'lambert', got {restart!r}")
    say = progress or (lambda msg: None)
    cp = ClusterOptions.pick(clustering or svbrdf.parameters.get("clustering") or {})
    cp.setdefault("materials", len(svbrdf.bases))
    proj = {**ProjectOptions.pick(svbrdf.parameters), "basis_size": svbrdf.basis_size,
            "pfa": bool(svbrdf.parameters.get("pfa", True))}  # fmt: skip
    sv = ops.fit_normals(replace(svbrdf, tint=None), opts, cp, progress)
    plain = sv
    shadows = bool(opts.robust_shadows)
    if (robust == "off" and not shadows) or rounds == 0:
        return _tinted(ops, sv, opts, "off", say), {}
    if shadows and not ops.single_view():
        raise InputError("robust_shadows needs a single-view photometric-stereo set "
                         "(every view direction (0, 0, -1))")  # fmt: skip
    scales = []
    kept = None
    warm = opts.robust_clustering == "warm"
    if opts.robust_clustering == "auto":  # held-out error, docs/robust-fitting.md
        warm = ops.single_view()
    weighting = cp.get("weighting", "uniform")
    if weighting == "auto":  # the first clustering's choice
        weighting = sv.parameters.get("clustering", {}).get("weighting", "uniform")
        weighting = "uniform" if weighting == "auto" else weighting
    # each round's normal fit: its own rounds (0: normal_iterations) and, with restart
    # "fitted" and cluster_normals "auto", no clustering under Rushmeier normals (the kept
    # set's normals are the fitted ones, which that test has kept every time measured);
    # the Rushmeier normals stay start candidates (face-checked, as the auto path's)
    ropts = replace(opts, iterations=int(opts.robust_iterations or opts.iterations))
    few = plain.parameters.get("few_sample_normals", {})
    if opts.few_sample_normals == "auto" and "candidates" in few:
        # the plain fit's choice of the few-sample normals' pull holds for the rounds: the
        # same lumitexels and split (each round choosing again went 0.1 -> 3 -> 0.3 on the
        # demo and "off" -> 10 -> 10 on the bust, docs/normals.md)
        chosen = few["strength"]
        ropts = replace(ropts, few_sample_normals="off" if chosen == "off" else repr(chosen))
    if "incidence_choice" in plain.parameters:
        # the plain fit's choice of the lobes' normal-incidence bound holds for the rounds
        # (their projections and normal fits take it): on the DiLiGenT ball, choosing again
        # in each round's fit gave held-out 0.734 / 0.713 x Lambertian at clustering seeds
        # 0 / 1, holding it 0.733 / 0.728, and 0.665 / 0.699 at seeds 2 / 3, at a third of
        # the validations (docs/projection.md)
        proj = {**proj, "lobe_incidence": plain.parameters["lobe_incidence"]}
    if restart == "fitted" and opts.cluster_normals == "auto":
        ropts = replace(ropts, cluster_normals="mesh", starts=opts.starts or "rushmeier")
    for it in range(int(rounds)):
        kept = sub = None  # the previous round's kept set: freed before the next is built
        sigma = ops.residual_scale(sv)
        scales.append(sigma)
        kept = ops.keep(sv, robust, sigma, min_keep, restart, shadows)
        say(f"robust round {it + 1}: scale {sigma:.4g}, {kept.left_out:.1%} of the "
            "samples left out")  # fmt: skip
        sub = kept.ops
        # "warm": from the previous fit's labels and cluster BRDFs (refitted under its
        # normals), no splitting; the weighting is the first clustering's choice
        start = None
        if warm and sv.cluster_brdfs:
            start = (sv.labels, sv.cluster_brdfs)
        c = sub.cluster({**cp, "weighting": weighting} if start else cp, start)
        # feeds the round's first fit; only the last round's error chain is the result's
        popts = round_projection(proj, opts)
        if it < int(rounds) - 1:
            popts = {**popts, "error_chain": False}
        sv = sub.project(c, popts)
        sv.parameters["clustering"] = c.parameters
        # the round's own projections read their options here: the input's, not the cap
        sv.parameters["pfa_lumitexels"] = proj.get(
            "pfa_lumitexels", sv.parameters.get("pfa_lumitexels")
        )
        sv = sub.fit_normals(sv, ropts, cp, progress, kept.sample_weights)
    per = 1.0 - kept.kept / ops.counts
    info = {
        "robust": robust,
        "rounds": int(rounds),
        "left_out": kept.left_out,
        "mean_weight": kept.mean_weight,
        "left_out_per_lumitexel_quantiles": {
            q: float(np.quantile(per, float(q))) for q in ("0.1", "0.5", "0.9", "0.99")
        },
        "scales": [round(float(x), 5) for x in scales],
        "cast_shadow": kept.cast_shadow,
    }
    sv.parameters["robust"] = dict(info)
    # the user's normal-fit options (not the rounds' own), the outcome counts of the last
    # round; the clustering normals: the first fit's choice, then the fitted normals
    sv.parameters["normal_fit"] = {**sv.parameters.get("normal_fit", {}), **opts.asdict()}
    first = plain.parameters.get("normal_fit_clustering")
    if first is not None and "normal_fit_clustering" not in sv.parameters:
        sv.parameters["normal_fit_clustering"] = {"normals": "fitted",
                                                  "first_fit": first["normals"]}  # fmt: skip
    if ropts.few_sample_normals != opts.few_sample_normals:  # chosen on the plain fit
        sv.parameters["few_sample_normals"] = {
            **few, **sv.parameters.get("few_sample_normals", {}), "chosen_on": "plain fit"
        }  # fmt: skip
    if "incidence_choice" in plain.parameters:  # lobe_incidence auto: the plain fit's choice
        sv.parameters["incidence_choice"] = {**plain.parameters["incidence_choice"],
                                             "chosen_on": "plain fit"}  # fmt: skip
    info["left_out_per_lumitexel"] = per
    info["plain"] = plain  # step 1, the plain fit: the held-out stage scores it too
    return _tinted(ops, sv, opts, robust, say), info


# The normal stage of a large set: its rounds on a draw, then every lumitexel (issue 18).
#
# The rounds of :func:`fit_normals_robust` (the plain fit's normal fits,
# cluster refits and projections with PFA, then each robust round's clustering, projection
# and normal fits) estimate a few shared parameters: the cluster BRDFs, the basis BRDFs,
# the robust scale and the choices made by validation.  A few hundred thousand lumitexels
# determine those as well as two million do (the paper's bird, Table I, has 1.9 M), while
# the rounds' cost grows with the set.  So with ``NormalOptions.fit_lumitexels`` below half
# the set's size, or ``NormalOptions.fit_samples`` below half its samples (dense
# photometric data, where the rounds' LM and PFA work grows with the samples; the
# DiLiGenT cat holds 4.1 M in 45 200 pixels), :func:`_fit_on_draw`
#
# 1. draws that many lumitexels (:func:`draw_size`, ``normal_seed``) and runs the whole
#    robust fit on them;
# 2. then gives every lumitexel of the set, drawn or not, its label, weights and normal
#    under the draw's shared parameters, in one pass:
#
#    a. its cluster: the lowest Eq. 6 error of the cluster BRDFs (the clustering's
#       growth step, §7) under the input normals or the start candidates (Rushmeier et
#       al.'s), whichever fits each cluster better (under the input normals alone, a
#       bumpy set's labels were right on 57 % of the lumitexels, 94 % with the candidates);
#       its weights in that cluster's basis (Eq. 12, the projection's prior as the draw's
#       fit chose it: :func:`lumitexel.projection.weights_in_bases`);
#    b. a normal fit from the input normals (§9, the rounds' starts and bounds), the
#       cluster again under the fitted normals, the weights again, the few-sample normals
#       (as the draw's fit chose their pull; every fit of the rounds ends so): this is the
#       pass's plain fit (``info["plain"]``, the held-out stage's NF0);
#    c. as many robust rounds as the draw's fit ran, each: the robust weights of the
#       current fit's residuals (the draw's loss, the pass's own MAD scale, the rounds'
#       kept samples), the normal fit on the kept samples from (and bounded around) the
#       current normals, the weights under the new normals, the few-sample normals;
#
#    and finally the tint (``NormalOptions.tint``) on the whole set.
#
# The error chain's 1-/C-/P-/F-RMS are the draw's (its last projection, on its kept
# samples); NF is the pass's, on the kept samples of every lumitexel.
# ``svbrdf.parameters["final_pass"]`` records the draw.  ``NormalOptions.final_pass`` runs
# the same pass after the rounds on every lumitexel (no draw): on the demo it lowered the
# held-out error of every seed (docs/performance.md), on the DiLiGenT ball it raised the
# angular error, so it is an option, off by default.

#: Lumitexels per block of the Eq. 6 assignment (its (block, k) float64 errors).
ASSIGN_BLOCK = 1 << 18
#: A set is fitted on a draw of ``fit_lumitexels`` only when it holds more than this many
#: times as many: on the bird-size set the pass over all 1.9 M lumitexels took 82 s (the
#: draw's rounds 78 s) against 455 s for the rounds on all of them, about 0.18 of their cost
#: per lumitexel, so a draw of half the set saves about 30 % and a draw of most of it
#: nothing, while it still moves the fit.
DRAW_FACTOR = 2


def draw_size(n: int, samples: int, fit_lumitexels: int, fit_samples: int) -> int:
    """Lumitexels the normal stage's rounds run on (``n``: all, no draw).

    A set of ``n`` lumitexels holding ``samples`` samples is drawn when it has more than
    :data:`DRAW_FACTOR` times ``fit_lumitexels`` lumitexels (a draw of that many) or more
    than :data:`DRAW_FACTOR` times ``fit_samples`` samples (a draw of the lumitexels that
    hold about that many: ``n * fit_samples / samples``); the smaller draw where both
    hold, and 0 turns either bound off.

    Examples
    --------
    >>> draw_size(1_900_000, 12_400_000, 250_000, 1_700_000)  # the paper's bird
    250000
    >>> draw_size(45_200, 4_091_650, 250_000, 1_700_000)  # DiLiGenT cat, 96 lights
    18779
    >>> draw_size(135_000, 580_000, 250_000, 1_700_000)  # the demo: every lumitexel
    135000
    """
    size = int(n)
    if 0 < DRAW_FACTOR * fit_lumitexels < n:
        size = int(fit_lumitexels)
    if 0 < DRAW_FACTOR * fit_samples < samples:
        size = min(size, max(1, int(n * float(fit_samples) / float(samples))))
    return size


def draw_lumitexels(n: int, size: int, seed: int) -> np.ndarray:
    """(size,) int64 sorted indices of ``size`` of ``n`` lumitexels drawn with ``seed``."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size, replace=False)).astype(np.int64)


def assign_clusters(lumitexels: LumitexelSet, brdfs, s: float = 1.0,
                    relative_floor: float = 0.0, normals=()) -> np.ndarray:  # fmt: skip
    """(n,) int32: each lumitexel's cluster, the BRDF of ``brdfs`` with the lowest Eq. 6
    error (:func:`lumitexel.fitting.lumitexel_errors`; the growth step of
    :func:`lumitexel.cluster`), in blocks of :data:`ASSIGN_BLOCK`.

    The error of a BRDF is the lowest under the set's normals and each (n, 3) array of
    ``normals`` (candidates such as photometric-stereo normals: a cluster is judged by
    the best normal it is offered)."""
    n = lumitexels.n_lumitexels
    sets = [lumitexels] + [replace_normals(lumitexels, nrm) for nrm in normals]
    out = np.empty(n, dtype=np.int32)
    for a in range(0, n, ASSIGN_BLOCK):
        idx = np.arange(a, min(n, a + ASSIGN_BLOCK), dtype=np.int64)
        err = lumitexel_errors(sets[0], brdfs, idx, s, relative_floor)
        for other in sets[1:]:
            np.minimum(err, lumitexel_errors(other, brdfs, idx, s, relative_floor), out=err)
        out[idx] = np.argmin(err, axis=1)
    return out


def _fit_on_draw(lumitexels: LumitexelSet, svbrdf: SVBRDF, opts: NormalOptions, size: int,
                 *, clustering=None, progress=None, restart: str = "fitted",
                 min_keep: int = 6):  # fmt: skip
    """:func:`fit_normals_robust` of a set that :func:`draw_size` draws (the rounds on
    ``size`` of its lumitexels) or with ``opts.final_pass`` (``size``: all), then
    every lumitexel in one pass (the comment above).  Same arguments and returns."""
    say = progress or (lambda msg: None)
    lt = lumitexels
    n = lt.n_lumitexels
    inner = replace(opts, fit_lumitexels=0, fit_samples=0, final_pass=False, tint="off")
    if size < n:
        draw = draw_lumitexels(n, size, opts.normal_seed)
        say(f"normal stage on a draw: the rounds on {size} of {n} lumitexels (seed "
            f"{opts.normal_seed}), then every lumitexel under their bases")  # fmt: skip
        sub, sub_sv = lt.subset(draw), _rows(svbrdf, draw)
    else:  # final_pass: the rounds on every lumitexel, then the pass
        sub, sub_sv = lt, replace(svbrdf, tint=None)
    fit, info = fit_normals_robust_with(RobustOps(sub), sub_sv, inner, clustering=clustering,
                                        progress=progress, restart=restart,
                                        min_keep=min_keep)  # fmt: skip
    robust = AUTO if opts.robust == "auto" else opts.robust
    cp = ClusterOptions.pick(clustering or svbrdf.parameters.get("clustering") or {})
    weighting = cp.get("weighting", "uniform")
    if weighting == "auto":  # the clustering records its choice (uniform or relative)
        weighting = (svbrdf.parameters.get("clustering") or {}).get("weighting", "uniform")
    floor = 0.0
    if weighting == "relative":  # the clustering's relative floor (lumitexel.cluster)
        floor = max(0.05 * float(np.mean(lt.reflectance, dtype=np.float64)), 1e-12)
    popts = ProjectOptions.resolve(None, ProjectOptions.pick(fit.parameters), where="project")
    s = float(opts.s)
    # the rounds' normal-fit options: their few-sample pull and coupling as the draw's fit
    # chose them, one normal fit (no refit, no projection: the bases are the draw's)
    few = fit.parameters.get("few_sample_normals", {})
    strength = few.get("strength", "off")
    coupling = fit.parameters.get("normal_coupling", {})
    nopts = replace(opts, iterations=1, cluster_normals="mesh", fit_lumitexels=0, fit_samples=0,
                    final_pass=False,
                    starts=opts.starts or "rushmeier",
                    few_sample_normals="off" if strength == "off" else repr(float(strength)),
                    normal_smoothness=smoothness_value(coupling.get("smoothness", 0.0)),
                    normal_prior=float(coupling.get("prior", 0.0)))  # fmt: skip

    def normals_pass(ops, sv, sample_weights=None):
        out = fit_normals_with(ops, sv, nopts, progress=progress, sample_weights=sample_weights,
                               normals_only=True)  # fmt: skip
        done = out.parameters.get("normal_fit", {})
        outcome = {k: done[k] for k in ("fitted", "kept", "few_samples", "failed") if k in done}
        return np.asarray(out.normals, dtype=np.float64), outcome

    def model(lab, w, normals, fallback):
        sv = SVBRDF(lab, fit.bases, w, dict(fit.rms), fallback, normals=normals)
        sv.cluster_brdfs = list(fit.cluster_brdfs)
        sv.parameters = dict(fit.parameters)
        return sv

    # a. clusters under the input normals or the start candidates (Rushmeier et al.'s,
    # where they face every light and view), whichever fits a cluster better; weights
    starts, ok = NormalOps(lt).photometric(nopts.starts, True)
    cands = [np.where(ok[:, None], starts, lt.normal)]
    labels0 = assign_clusters(lt, fit.cluster_brdfs, s, floor, cands)
    w, fb = weights_in_bases(lt, labels0, fit, popts, say)
    # b. the plain pass: normal fit, clusters and weights again under the fitted normals,
    # the few-sample normals (as every fit of the rounds ends)
    n1, counts = normals_pass(NormalOps(lt), model(labels0, w, None, fb))
    lt1 = replace_normals(lt, n1)
    labels = assign_clusters(lt1, fit.cluster_brdfs, s, floor, cands)
    w, fb = weights_in_bases(lt1, labels, fit, popts, say)
    plain = model(labels, w, None, fb)
    lt1, few_rec = few_sample_normals(lt, lt1, plain, nopts, None, say)
    plain.normals = lt1.normal
    plain.rms["NF"] = SVBRDF(labels, fit.bases, w).rms_error(lt1)
    changed = float(np.mean(labels != labels0))
    record = {"drawn": size, "lumitexels": n, "seed": int(opts.normal_seed),
              "clusters_changed_by_normals": round(changed, 5)}  # fmt: skip
    if robust not in ROBUST or not info:
        sv = plain
        info_out = {}
        final_lt = lt1
    else:
        # c. as many robust rounds as the fit's: the weights of the current fit's
        # residuals, the kept samples' normal fit from (and bounded around) its normals,
        # the weights under the new normals
        ops = RobustOps(lt)
        sv, sigmas = plain, []
        for it in range(int(info.get("rounds", opts.robust_rounds))):
            # the previous round's kept set (a copy of most samples) is freed before the
            # next is built, as the rounds' (the bird-size command peaked 2.68 GB without)
            kept = klt = final_lt = None
            sigma = ops.residual_scale(sv)
            sigmas.append(round(float(sigma), 5))
            kept = ops.keep(sv, robust, sigma, min_keep, restart, False)
            say(f"final pass, robust round {it + 1}: scale {sigma:.4g}, "
                f"{kept.left_out:.1%} of the samples left out")  # fmt: skip
            klt = kept.ops.lumitexels
            n2, counts = normals_pass(NormalOps(klt), sv, kept.sample_weights)
            final_lt = replace_normals(klt, n2)
            w, fb = weights_in_bases(final_lt, labels, fit, popts, say)
            sv = model(labels, w, None, fb)
            final_lt, few_rec = few_sample_normals(klt, final_lt, sv, nopts,
                                                   kept.sample_weights, say)  # fmt: skip
            sv.normals = final_lt.normal
        per = 1.0 - kept.kept / ops.counts
        info_out = {k: v for k, v in info.items() if k not in ("plain", "left_out_per_lumitexel")}
        info_out.update({
            "left_out": kept.left_out, "mean_weight": kept.mean_weight,
            "left_out_per_lumitexel_quantiles": {
                q: float(np.quantile(per, float(q))) for q in ("0.1", "0.5", "0.9", "0.99")},
            "scales": info.get("scales", []), "pass_scales": sigmas})  # fmt: skip
        sv.parameters["robust"] = dict(info_out)
        info_out["left_out_per_lumitexel"] = per
        info_out["plain"] = plain
    if few_rec.get("strength", "off") != "off":
        sv.parameters["few_sample_normals"] = {**few, **few_rec}
    # the user's options (not the draw's or the pass's own), the pass's last outcome counts
    sv.parameters["normal_fit"] = {**fit.parameters.get("normal_fit", {}), **opts.asdict(),
                                   **counts}  # fmt: skip
    sv.normals = np.asarray(final_lt.normal, dtype=np.float32)
    sv.rms["NF"] = SVBRDF(sv.labels, sv.bases, sv.weights).rms_error(final_lt)
    say(f"final pass: NF-RMS {sv.rms['NF']:.5g} on all {n} lumitexels "
        f"({changed:.1%} changed cluster under the fitted normals)")  # fmt: skip
    sv.parameters["final_pass"] = record
    return _tinted(RobustOps(lt), sv, opts, robust, say), info_out


def _tinted(ops, sv: SVBRDF, opts: NormalOptions, robust: str, say) -> SVBRDF:
    """The fit's result with its per-lumitexel tint (:func:`lumitexel.tint.fit_tint`,
    ``opts.tint``) fitted under the final normals and weights, on the whole set (a chunked
    run's ``ops.fit_tint``: the same steps over its store)."""
    if opts.tint == "off":
        return sv
    if hasattr(ops, "fit_tint"):  # a chunked run: its store's blocks on the workers
        return ops.fit_tint(sv, opts.tint, robust, opts.normal_validation_fraction,
                            opts.normal_seed, say)  # fmt: skip
    return fit_tint(ops.lumitexels, sv, opts.tint, robust, opts.normal_validation_fraction,
                    opts.normal_seed, say)  # fmt: skip


#: Samples every lumitexel keeps in the tint fit's robust weights (as the robust rounds').
TINT_MIN_KEEP = 6
#: Lumitexels (a seeded draw) the tint's choice is validated on; the chosen tint is then
#: solved for every lumitexel, :data:`TINT_BLOCK` at a time (memory flat in the set's size).
TINT_LUMITEXELS = 20000
TINT_BLOCK = 1 << 15


def _rows(sv: SVBRDF, rows) -> SVBRDF:
    """The SVBRDF of the lumitexels ``rows`` (labels, weights, normals; no tint)."""
    return replace(sv, labels=sv.labels[rows], weights=sv.weights[rows],
                   normals=None if sv.normals is None else sv.normals[rows],
                   tint=None)  # fmt: skip


def _tint_weights(lt: LumitexelSet, pred, kind: str, sigma: float) -> np.ndarray:
    """The tint fit's sample weights: ``kind``'s robust weight of the relative residuals at
    scale ``sigma``, below :data:`LEAVE_OUT` left out (0), at least
    :data:`TINT_MIN_KEEP` kept per lumitexel; 1 everywhere without a robust loss."""
    if kind not in ROBUST:
        return np.ones(lt.n_samples)
    w = robust_weights(relative_residuals(lt, pred), kind, sigma)
    return np.where(_keep_mask(lt, w, TINT_MIN_KEEP), w, 0.0)


def fit_tint(lumitexels: LumitexelSet, svbrdf: SVBRDF, tint: str = "auto",
             robust: str = "auto", fraction: float = 0.2, seed: int = 0,
             progress=None) -> SVBRDF:  # fmt: skip
    """Fit the per-lumitexel diffuse tint of ``svbrdf`` with its normals and weights held
    (:mod:`lumitexel.tint`; the normal fit's last step with ``NormalOptions.tint``).

    The choice (:func:`lumitexel.tint.choose_tint`) is made on at most
    :data:`TINT_LUMITEXELS` lumitexels drawn with ``seed``, each candidate scored under
    the fit's weights solved again without the validation images (plain NNLS of Eq. 12
    per cluster under the fitted normals: the fit's own weights had fitted those images);
    the chosen tint is then solved for every lumitexel, block by block.

    Parameters
    ----------
    lumitexels : LumitexelSet
        The samples ``svbrdf`` was fitted to (per-sample image ids for the validated
        choice).
    svbrdf : SVBRDF
        A tint it carries is replaced.
    tint : {"auto", "off", "chroma", "diffuse"}
    robust : str
        The fit's robust loss: the samples' weights are its weight (``auto``: Cauchy) of
        the relative residuals under ``svbrdf`` (the MAD scale of the drawn lumitexels'),
        those below :data:`LEAVE_OUT` left out (at least :data:`TINT_MIN_KEEP` kept per
        lumitexel); ``off``: every sample weight 1.
    fraction, seed : float, int
        The validation split of the images, and the draw of the lumitexels.
    progress : callable, optional

    Returns
    -------
    SVBRDF
        With ``tint`` (n, 3) float32 (None where ``off`` is asked for or chosen) and
        ``parameters["tint"]``: the choice and every candidate's validation RMS.
    """
    lt = lumitexels

    def take(idx):  # the drawn lumitexels: the set itself where the draw is all of them
        return lt if idx.size == lt.n_lumitexels else lt.subset(idx)

    return fit_tint_with(lt.n_lumitexels, take, lambda a, b: lt.subset(np.arange(a, b)),
                         chunks(lt.n_lumitexels, TINT_BLOCK), svbrdf, tint, robust, fraction,
                         seed, progress)  # fmt: skip


def tint_draw(n: int, seed: int) -> np.ndarray:
    """The lumitexels (sorted) the tint's choice is made on: all of ``n``, or
    :data:`TINT_LUMITEXELS` of them drawn with ``seed``."""
    if n <= TINT_LUMITEXELS:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, TINT_LUMITEXELS, replace=False))


def tint_block(blk: LumitexelSet, labels, bases, weights, normals, mode: str, prior: float,
               kind: str, sigma: float, unit: float) -> np.ndarray:  # fmt: skip
    """The chosen tint (:func:`lumitexel.tint.solve_tint`) of a block of lumitexels
    under their fit (labels, bases, weights, normals), the robust weights at the drawn
    lumitexels' scale ``sigma``, the prior in the drawn lumitexels' unit ``unit``: (k, 3)."""
    sv = SVBRDF(labels, bases, weights, normals=normals)
    p = predict_samples(blk, sv)
    return solve_tint(blk.offsets, blk.reflectance, p, predict_samples(blk, diffuse_part(sv)),
                      mode, prior, _tint_weights(blk, p, kind, sigma), unit)  # fmt: skip


def fit_tint_with(n: int, take, block, ranges, svbrdf: SVBRDF, tint: str, robust: str,
                  fraction: float, seed: int, progress=None,
                  solve_blocks=None) -> SVBRDF:  # fmt: skip
    """The steps of :func:`fit_tint` over ``n`` lumitexels read by ``take(indices)`` (the
    drawn ones) and ``block(a, b)`` (lumitexels ``a:b``, for ``ranges``); a chunked run
    gives ``solve_blocks(args) -> [tau per range]`` instead (its workers run
    :func:`tint_block` on the store's blocks: the same per-lumitexel sums, bit for bit).
    Where the draw is every lumitexel, the choice's own solve is the tint."""
    say = progress or (lambda msg: None)
    sv = replace(svbrdf, tint=None)
    if tint == "off":
        return sv
    base = replace(sv, parameters={})
    kind = AUTO if robust == "auto" else robust
    pick = tint_draw(n, seed)
    few = take(pick)
    few_sv = _rows(base, pick)
    pred = predict_samples(few, few_sv)
    sigma = mad_scale(relative_residuals(few, pred)) if kind in ROBUST else 1.0
    w = _tint_weights(few, pred, kind, sigma)

    def refit(held):
        """The drawn lumitexels' weights solved again without the held-out images' samples
        (and the robust fit's left-out ones); the predictions of all their samples, and
        the lumitexels the plain NNLS determines there: one it cannot (fewer samples than
        basis BRDFs, or rank deficient: the projection's fallback, whose weights went up
        to 2e4 times the fit's on the demo) is not scored."""
        sub, idx = few.select_samples(~held & (w > 0.0))
        sub = replace_normals(sub, few_sv.normals[idx] if few_sv.normals is not None
                              else sub.normal)  # fmt: skip
        wt = few_sv.weights.copy()
        lab = few_sv.labels[idx]
        scored = np.zeros(few.n_lumitexels, dtype=bool)
        for c, basis in enumerate(few_sv.bases):
            mine = np.flatnonzero(lab == c)
            if mine.size:
                again, _, status = project_weights(sub, basis, mine)
                wt[idx[mine], : len(basis)] = again
                scored[idx[mine]] = status == 0
        again = replace(few_sv, weights=wt.astype(np.float32))
        return (predict_samples(few, again), predict_samples(few, diffuse_part(again)),
                scored)  # fmt: skip

    diff = predict_samples(few, diffuse_part(few_sv))
    tau, record = choose_tint(few, pred, diff, w, tint, fraction, seed, refit)
    record["lumitexels"] = int(pick.size)
    cands = ", ".join(f"{c['mode']} {c['prior']:g}: {c['validation_rms']:.4g}"
                      for c in record.get("candidates", []))  # fmt: skip
    say(f"tint: {record['mode']}" + (f", prior {record['prior']:g}" if tau is not None else "")
        + (f" (validation RMS {cands})" if cands else ""))  # fmt: skip
    if tau is not None and pick.size < n:
        # every lumitexel, block by block (where the draw is every lumitexel, the choice's
        # own solve is the tint); the prior's unit of the drawn lumitexels, as their own
        # solve took it
        unit = stiffness(few.offsets, diff, w)
        nrm = base.normals
        args = [(a, b, base.labels[a:b], base.weights[a:b],
                 None if nrm is None else nrm[a:b]) for a, b in ranges]  # fmt: skip
        extra = (record["mode"], record["prior"], kind, sigma, unit)
        if solve_blocks is not None:
            parts = solve_blocks([(*x, *extra) for x in args])
        else:
            parts = [tint_block(block(a, b), lab, base.bases, wt, nm, *extra)
                     for a, b, lab, wt, nm in args]  # fmt: skip
        tau = np.concatenate(parts)
        record["spread"] = [float(x) for x in np.std(tau, axis=0)]
    sv.parameters = {**sv.parameters, "tint": record}
    if tau is not None:
        sv.tint = tau.astype(np.float32)
    return sv


def fit_photometric(
    lumitexels: LumitexelSet,
    materials: int = 3,
    robust: str = "off",
    normal_options: NormalOptions | None = None,
    rounds: int | None = None,
    shadows: bool = False,
    cluster_options: dict | None = None,
    project_options: dict | None = None,
    **kwargs,
) -> tuple[SVBRDF, dict]:
    """The ``lumitexel fit --materials M --normals`` chain (cluster, project, normal fit)
    with the robust loop of :func:`fit_normals_robust` (``robust``, ``rounds``; keyword
    arguments go to it; ``cluster_options``, ``project_options``: keyword arguments of
    :func:`lumitexel.cluster` and :func:`lumitexel.project`).

    Returns
    -------
    svbrdf : SVBRDF
    info : dict
        See :func:`fit_normals_robust`.
    """
    over = {"robust": robust, "robust_shadows": shadows}
    if rounds is not None:  # else normal_options' (the library's default: 3)
        over["robust_rounds"] = rounds
    opts = NormalOptions.resolve(normal_options, over, where="fit_photometric")
    c = cluster(lumitexels, materials, **(cluster_options or {}))
    sv = project(lumitexels, c, **(project_options or {}))
    sv.parameters["clustering"] = c.parameters
    return fit_normals_robust(lumitexels, sv, opts, clustering=c.parameters, **kwargs)


def light_scales(lumitexels: LumitexelSet, pred, weights=None) -> np.ndarray:
    """Per-image RGB scale: the least-squares ``k_jc`` of ``obs ~ k_jc pred`` over the
    samples of image ``j``, normalized to mean 1 per channel over the images.

    Parameters
    ----------
    lumitexels : LumitexelSet
        With per-sample image ids.
    pred : (S, 3) float
    weights : (S,) float, optional

    Returns
    -------
    scales : (k, 3) float64
        ``k`` = largest image id + 1; images without samples get 1.
    """
    lt = lumitexels
    if lt.image is None:
        raise InputError("light_scales: the lumitexel set has no per-sample image ids")
    img = lt.image.astype(np.int64)
    k = int(img.max()) + 1
    w = np.ones(lt.n_samples) if weights is None else np.asarray(weights, dtype=np.float64)
    obs = lt.reflectance.astype(np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    out = np.ones((k, 3))
    for c in range(3):
        num = np.bincount(img, weights=w * obs[:, c] * pred[:, c], minlength=k)
        den = np.bincount(img, weights=w * pred[:, c] ** 2, minlength=k)
        has = den > 0
        out[has, c] = num[has] / den[has]
        out[:, c] /= out[has, c].mean() if has.any() else 1.0
    if not np.all(np.isfinite(out)) or np.any(out <= 0):
        raise InputError("light_scales: a light's scale is not positive")
    return out


def estimate_light_scales(
    lumitexels: LumitexelSet,
    materials: int = 3,
    rounds: int = 2,
    robust: str = "off",
    normal_options: NormalOptions | None = None,
) -> tuple[np.ndarray, SVBRDF, LumitexelSet]:
    """Per-light RGB scales estimated jointly with the model (uncalibrated intensities).

    Alternates ``rounds`` times: fit (:func:`fit_photometric`), the scales of
    :func:`light_scales` from the fit's predictions, the samples divided by the product
    of the scales so far.

    Returns
    -------
    scales : (k, 3) float64
        Mean 1 per channel; the samples of image ``j`` were ``scales[j]`` too bright.
    svbrdf : SVBRDF
        The fit to the rescaled samples.
    lumitexels : LumitexelSet
        The rescaled set.
    """
    lt = lumitexels
    total = None
    for _ in range(int(rounds)):
        sv, _ = fit_photometric(lt, materials, robust=robust, normal_options=normal_options)
        sc = light_scales(lt, predict_samples(lt, sv))
        total = sc if total is None else total * sc
        total /= total.mean(axis=0)
        lt = scale_lights(lumitexels, total)
    sv, _ = fit_photometric(lt, materials, robust=robust, normal_options=normal_options)
    return total, sv, lt


def scale_lights(lumitexels: LumitexelSet, scales) -> LumitexelSet:
    """The set with every sample divided by its image's RGB scale."""
    lt = lumitexels
    s = np.asarray(scales, dtype=np.float64)[lt.image.astype(np.int64)]
    return LumitexelSet(
        offsets=lt.offsets, position=lt.position, normal=lt.normal, light=lt.light,
        view=lt.view, reflectance=(lt.reflectance / s).astype(lt.reflectance.dtype),
        texel=lt.texel, image=lt.image,
    )  # fmt: skip
