"""Split–recluster–fit clustering of lumitexels into materials (paper §7, Eq. 8–10).

Algorithm (Fig. 6 and 7 of the paper):

1. *Selection* (§7.1): fit on a subset of a few thousand lumitexels, drawn with
   probability growing with the chance of a highlight (a broad synthetic Phong lobe
   around each sample's mirror direction), see :func:`select_lumitexels`.
2. Fit one BRDF to the whole subset (the average BRDF start of §6.2).
3. *Split* (§7.2): take the cluster with the largest ``E(C) = sum_L E_f(L)`` (Eq. 8)
   and build ``f_1,2 = f(a +- tau lambda e)`` (Eq. 9) from the principal eigenvector
   ``e`` of its parameter covariance, see :func:`split_brdf` for the rule for
   ``tau``; distribute its lumitexels to the BRDF with the lower error, refit both and
   repeat until the assignment no longer changes (*recluster–fit*, §7.3).  The
   ``split_candidates`` leading eigenvectors are tried and the split with the lowest
   error is kept.
4. *Global reclustering* (Eq. 10): distribute all subset lumitexels to their best
   cluster, refit the clusters that changed, repeat until fewer than ``epsilon`` of
   the lumitexels change or ``max_global_rounds`` is reached.
5. Repeat 3–4 until ``materials`` (+ ``extra_clusters``) clusters exist (§7.4).
6. *Growth*: assign all lumitexels, refit every cluster on all of its lumitexels and
   run the global reclustering on the full set.

Deterministic for a given ``seed`` (the only random choice is the subset).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .brdf import from_json
from .brdf.lafortune import Lafortune, predict
from .errors import InputError
from .files import load_npy, read_json, save_npy, write_json
from .fitting import FitResult, fit_brdf, lumitexel_errors, lumitexel_fmax, sample_maxima
from .kernels.lm import clamp_params
from .kernels.samples import mirror_cosines, prepare
from .lumitexels import LumitexelSet
from .options import ClusterOptions

__all__ = [
    "ClusterOps",
    "Clustering",
    "cluster",
    "cluster_with",
    "select_from_scores",
    "select_lumitexels",
    "split_brdf",
    "split_phase",
    "split_set",
]

FORMAT = "lumitexel-clusters"
VERSION = 1


@dataclass
class Clustering:
    """Result of :func:`cluster`.

    Attributes
    ----------
    labels : (n,) int32
        Cluster of every lumitexel, indexing ``brdfs``.
    brdfs : list of Lafortune
        One BRDF per cluster.
    errors : (K,) float64
        ``E(C_j)`` of Eq. 8: sum over the cluster's lumitexels of Eq. 6.
    counts : (K,) int64
        Lumitexels per cluster.
    history : list of dict
        One entry per split / reclustering round (clusters, error, changed, seconds).
    parameters : dict
        The parameters the clustering ran with.
    covariances : list of (P, P) float64
        Covariance ``sigma^2 (J^T J)^-1`` of each cluster's final fit (not serialized).
    """

    labels: np.ndarray
    brdfs: list
    errors: np.ndarray
    counts: np.ndarray
    history: list = field(default_factory=list)
    parameters: dict = field(default_factory=dict)
    covariances: list = field(default_factory=list)

    @property
    def n_clusters(self) -> int:
        return len(self.brdfs)

    def to_json(self) -> dict:
        """``{"clusters": [{"brdf", "count", "error"}], ...}`` (labels go to labels.npy)."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "clusters": [
                {"brdf": b.to_json(), "count": int(c), "error": float(e)}
                for b, c, e in zip(self.brdfs, self.counts, self.errors, strict=True)
            ],
            "parameters": self.parameters,
            "history": self.history,
        }

    def save(self, out_dir) -> Path:
        """Write ``clusters.json`` and ``labels.npy`` (int32) into ``out_dir`` atomically."""
        out = Path(out_dir)
        save_npy(out / "labels.npy", self.labels.astype(np.int32))
        write_json(out / "clusters.json", self.to_json())
        return out

    @classmethod
    def load(cls, out_dir) -> Clustering:
        """Read a directory written by :meth:`save`, validating labels against clusters.

        Errors name the file, the JSON path (``clusters[2].count``) or the first bad label.
        """
        out = Path(out_dir)
        path = out / "clusters.json"
        obj = read_json(path)
        clusters = obj.get("clusters")
        if not isinstance(clusters, list) or not clusters:
            raise InputError(f"{path}: 'clusters' must be a non-empty list")
        brdfs, counts, errors = [], [], []
        for i, c in enumerate(clusters):
            where = f"{path}: clusters[{i}]"
            if not isinstance(c, dict):
                raise InputError(f"{where}: expected an object")
            brdfs.append(from_json(c.get("brdf"), f"{where}.brdf"))
            count, error = c.get("count", 0), c.get("error", float("nan"))
            if isinstance(count, bool) or not isinstance(count, int) or not 0 <= count < 2**63:
                raise InputError(f"{where}.count: expected a non-negative integer, got {count!r}")
            if isinstance(error, bool) or not isinstance(error, int | float):
                raise InputError(f"{where}.error: expected a number, got {error!r}")
            counts.append(count)
            errors.append(float(error))
        history, parameters = obj.get("history", []), obj.get("parameters", {})
        if not isinstance(history, list):
            raise InputError(f"{path}: 'history' must be a list")
        if not isinstance(parameters, dict):
            raise InputError(f"{path}: 'parameters' must be an object")
        lpath = out / "labels.npy"
        labels = load_npy(lpath)
        if labels.ndim != 1 or labels.dtype.kind not in "iu":
            raise InputError(f"{lpath}: expected a 1-D integer array, got {labels.dtype}"
                             f"{labels.shape}")  # fmt: skip
        bad = (labels < 0) | (labels >= len(brdfs))
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"{lpath}: labels[{i}] = {int(labels[i])} indexes no cluster")
        return cls(
            labels.astype(np.int32),
            brdfs,
            np.array(errors),
            np.array(counts, dtype=np.int64),
            history,
            parameters,
        )


# ------------------------------------------------------------------------- selection
def highlight_scores(lumitexels: LumitexelSet, exponent: float = 20.0) -> np.ndarray:
    """Per lumitexel, the largest value of a broad Phong lobe ``cos^p`` over its samples.

    ``cos`` is taken between the light and the view mirrored at the normal, i.e. the
    score is near 1 where some sample lies in a highlight (§7.1).

    Parameters
    ----------
    lumitexels : LumitexelSet
    exponent : float
        The lobe's ``p`` (>= 0).

    Returns
    -------
    scores : (n,) float64 in [0, 1]
    """
    if not exponent >= 0.0:  # the power of the largest cosine is the largest power
        raise InputError(f"highlight_scores: exponent must be >= 0, got {exponent!r}")
    lt = lumitexels
    best = np.empty(lt.n_lumitexels)
    # one pass over the float32 samples, no float64 copies (numba; a 12 M-sample set's
    # would be 1.3 GB): each lumitexel's largest cosine, then its power (monotone on
    # [0, 1], so the largest power of its samples', as the numpy form computed it)
    mirror_cosines(lt.offsets, lt.normal, lt.light, lt.view, best)
    return best**exponent


def select_lumitexels(
    lumitexels: LumitexelSet,
    size: int,
    seed: int = 0,
    exponent: float = 20.0,
    uniform_share: float = 0.1,
) -> np.ndarray:
    """Choose a subset of lumitexels, preferring likely highlights (§7.1).

    Weighted sampling without replacement (Efraimidis–Spirakis keys) with weight
    ``uniform_share + highlight_scores(...)``, so every lumitexel can be chosen but
    those with a sample near their mirror direction are up to ``1 + 1/uniform_share``
    times more likely.

    Returns
    -------
    indices : (min(size, n),) int64, sorted
    """
    n = lumitexels.n_lumitexels
    if size >= n:
        return np.arange(n, dtype=np.int64)
    if size < 1:
        raise InputError(f"subset size must be >= 1, got {size}")
    return select_from_scores(highlight_scores(lumitexels, exponent), size, seed, uniform_share)


def select_from_scores(scores, size: int, seed: int = 0, uniform_share: float = 0.1):
    """The draw of :func:`select_lumitexels` from the lumitexels' highlight scores
    ``scores`` (n,) (e.g. computed block by block: :mod:`lumitexel.scaleout`).

    Returns
    -------
    indices : (min(size, n),) int64, sorted
    """
    n = scores.size
    if size >= n:
        return np.arange(n, dtype=np.int64)
    if size < 1:
        raise InputError(f"subset size must be >= 1, got {size}")
    w = uniform_share + scores
    rng = np.random.default_rng(seed)
    keys = np.log(rng.random(n)) / w
    return np.sort(np.argpartition(-keys, size - 1)[:size]).astype(np.int64)


# --------------------------------------------------------------------------- splitting
def _relative_scale(params):
    """Per-parameter magnitude used to make the covariance unit-free (flat order)."""
    p = np.abs(params)
    kind_mean = p.mean(axis=0, keepdims=True)  # same parameter across the 3 channels
    return (p + 0.01 * kind_mean + 1e-8).ravel()


def split_brdf(fit: FitResult, step: float = 0.2, which: int = 0, covariance: str = "robust"):
    """The two BRDFs of Eq. 9 from a fit's covariance.

    The covariance is first made unit-free by dividing each parameter by its magnitude
    (``C_rel = D^-1 C D^-1``, ``D = diag(|a| + small)``): raw parameter variances mix
    units (``N`` ~ 10^2 against ``rho_d`` ~ 10^-1).  With ``e`` the ``which``-th
    eigenvector of ``C_rel`` (by decreasing eigenvalue ``lambda``), the split is
    ``a +- tau lambda D e`` with ``tau = step / (lambda max|e|)``, i.e. the parameter
    that moves most moves by ``step`` (default 20 %) of its own magnitude.  The
    result is projected back into the physical range.

    Parameters
    ----------
    fit : FitResult
    step : float
        Largest relative parameter change of the split.
    which : int
        Eigenvector index (0 = principal).
    covariance : {"robust", "classic"}
        Use the sandwich covariance (default; it grows along the directions in which
        the cluster's lumitexels disagree) or ``sigma^2 (J^T J)^-1``.

    Returns
    -------
    f1, f2 : Lafortune
    """
    a = fit.brdf.to_params()
    if covariance == "robust" and fit.robust_covariance is not None:
        cov = fit.robust_covariance
    elif covariance in ("robust", "classic"):
        cov = fit.covariance
    else:
        raise InputError(f"covariance must be 'robust' or 'classic', got {covariance!r}")
    scale = _relative_scale(a)
    crel = cov / np.outer(scale, scale)
    crel = 0.5 * (crel + crel.T)
    w, vecs = np.linalg.eigh(crel)
    order = np.argsort(w)[::-1]
    e = vecs[:, order[which]]
    e = e * np.sign(e[np.argmax(np.abs(e))])  # deterministic sign
    d = (step * scale * e / np.max(np.abs(e))).reshape(a.shape)
    return Lafortune.from_params(clamp_params(a + d)), Lafortune.from_params(clamp_params(a - d))


# -------------------------------------------------------------------------- clustering
def cluster(
    lumitexels: LumitexelSet,
    materials: int | None = None,
    *,
    options: ClusterOptions | None = None,
    fit_options: dict | None = None,
    progress: Callable[[str], None] | None = None,
    start=None,
    **overrides,
) -> Clustering:
    """Cluster lumitexels into materials by split–recluster–fit (§7).

    Parameters
    ----------
    lumitexels : LumitexelSet
    materials : int, optional
        Number of materials ``|M|`` (§7.4): splitting stops once this many clusters exist
        (a shorthand for ``materials=`` of the options).
    options : ClusterOptions, optional
        All of the following (defaults and checks: :class:`lumitexel.options.ClusterOptions`);
        keyword arguments of the same names override its fields.
    lobes : int
        Lafortune lobes per BRDF.
    seed : int
        Seed of the subset selection (the only random choice).
    s : float
        Intensity weight of Eq. 6 (``s <= 1`` stresses colour).
    weighting : {"uniform", "relative", "auto"}
        Sample weighting of the fits (see :func:`lumitexel.fitting.fit_brdf`); ``"auto"``:
        cluster uniform, and again relative where :func:`weighting_test` of the
        residuals prefers that noise model (``parameters["weighting"]`` is the choice).
    extra_clusters : int
        Additional splits beyond ``materials`` (§7.4, to absorb noise).
    subset : int
        Lumitexels used while splitting (§7.1); all are used for the final fits.
    subset_samples : int
        With a value > 0, the splitting subset holds at most about this many samples
        (``subset_samples`` over the mean samples per lumitexel, at least twice
        ``materials x min_cluster_size`` lumitexels): dense data then splits on fewer
        lumitexels.
    split_step, split_candidates, covariance
        See :func:`split_brdf`; the ``split_candidates`` leading eigenvectors are tried.
    max_local_iterations : int
        Recluster–fit iterations after a split (§7.3).
    max_global_rounds, epsilon
        Global reclustering (Eq. 10) stops when fewer than ``epsilon`` of the
        lumitexels change cluster or after this many rounds.
    min_cluster_size : int
        Clusters smaller than this are dissolved; splits creating one are rejected.
    fit_iterations : int
        LM iterations of the intermediate (warm-started) fits during splitting and
        reclustering; the final per-cluster fits run to convergence.
    fit_options : dict, optional
        Extra keyword arguments of :func:`~lumitexel.fitting.fit_brdf`.
    progress : callable, optional
        Called with a one-line message after each step.
    start : (labels, brdfs), optional
        A warm start: every lumitexel's cluster ``labels`` (n,) and the clusters' BRDFs
        (a list of Lafortune), e.g. the clustering of an earlier fit of the same
        lumitexels.  No subset is split: the clusters are refitted from ``brdfs`` on
        their lumitexels, then reclustered globally (Eq. 10) and fitted to convergence
        as after the growth phase.  ``weighting="auto"`` is not tested again: pass the
        earlier clustering's choice.

    Returns
    -------
    Clustering
    """
    if not isinstance(lumitexels, LumitexelSet):
        raise InputError(f"expected a LumitexelSet, got {type(lumitexels).__name__}")
    if materials is not None:
        overrides["materials"] = materials
    opts = ClusterOptions.resolve(options, overrides, where="cluster")
    return cluster_with(ClusterOps(lumitexels), opts, fit_options, progress, start=start)


class ClusterOps:
    """The per-lumitexel work of :func:`cluster_with` on a set in memory.

    The same methods over a chunked store, as Dask tasks, are those of
    :class:`lumitexel.scaleout.ChunkedOps` (whose tasks call these on a block of
    lumitexels, or on lumitexels gathered from the store), so that both runs take the
    same steps and compute the same numbers.
    """

    def __init__(self, lumitexels: LumitexelSet):
        self.lumitexels = lumitexels
        self._maxima = None  # per-lumitexel sample maxima of the lobe-peak bound

    @property
    def n_lumitexels(self) -> int:
        return self.lumitexels.n_lumitexels

    @property
    def n_samples(self) -> int:
        return self.lumitexels.n_samples

    def mean_reflectance(self) -> float:
        """Mean observed value over all samples and channels (the relative floor)."""
        return float(np.mean(self.lumitexels.reflectance, dtype=np.float64))

    def subset(self, size: int, seed: int) -> np.ndarray:
        """The splitting subset (§7.1): :func:`select_lumitexels`."""
        return select_lumitexels(self.lumitexels, size, seed)

    def errors(self, idx, brdfs, s, floor) -> np.ndarray:
        """(k, K) Eq. 6 errors of lumitexels ``idx`` under ``brdfs``
        (:func:`~lumitexel.fitting.lumitexel_errors`)."""
        return lumitexel_errors(self.lumitexels, brdfs, idx, s, floor)

    def own_errors(self, idx, labels, brdfs, s, floor) -> np.ndarray:
        """(k,) Eq. 6 error of lumitexel ``idx[i]`` under ``brdfs[labels[i]]`` alone: the
        entries ``errors(idx, brdfs, s, floor)[i, labels[i]]``, bit for bit, at a
        ``1/K`` of the cost (optional: :func:`cluster_with` computes all and picks where
        an ops lacks it)."""
        idx = np.asarray(idx, dtype=np.int64)
        out = np.empty(idx.size)
        for j, b in enumerate(brdfs):
            sel = np.flatnonzero(labels == j)
            if sel.size:
                out[sel] = lumitexel_errors(self.lumitexels, [b], idx[sel], s, floor)[:, 0]
        return out

    def cluster_relative(self, opts, fit_options, progress) -> Clustering:
        """:func:`cluster_with` with ``opts`` (the relative weighting) on this set."""
        return cluster_with(self, opts, fit_options, progress)

    def noise_sums(self, labels, brdfs, relative_floor: float) -> np.ndarray:
        """The sums of :func:`noise_model_sums` over the set."""
        return noise_model_sums(self.lumitexels, labels, brdfs, relative_floor)

    def fit(self, idx, init, lobes, **options) -> FitResult:
        """:func:`~lumitexel.fitting.fit_brdf` of lumitexels ``idx`` from ``init``.

        The lobe-peak bound ``fmax`` of the fit (``observed_fmax`` of its lumitexels) is
        taken from per-lumitexel maxima computed once for the set
        (:func:`~lumitexel.fitting.sample_maxima`): the same number, without a pass over
        the fit's samples in numpy per fit (the clustering fits many subsets of one set).
        """
        if "fmax" not in options:
            idx, _ = prepare(self.lumitexels, idx)  # checked indices (all: None)
            if self._maxima is None:
                self._maxima = sample_maxima(self.lumitexels)
            options["fmax"] = lumitexel_fmax(self._maxima, idx)
        return fit_brdf(self.lumitexels, idx, lobes=lobes, init=init, **options)

    def split_phase(self, run, sub, lobes, target, opts):
        """The splitting on the subset ``sub`` (:func:`split_phase`), in this process."""
        return split_phase(run, sub, lobes, target, opts)


#: Log-likelihood per value by which the relative noise model must beat the uniform one
#: (:func:`weighting_test`); well below the smallest difference measured (0.05 per value).
WEIGHTING_MARGIN = 1e-6


def noise_model_sums(lumitexels: LumitexelSet, labels, brdfs, relative_floor: float,
                     mean_obs: float | None = None) -> np.ndarray:  # fmt: skip
    """The sums of the noise-model test (:func:`weighting_test`) over ``lumitexels``.

    Per sample the residual ``r = y - f u_z`` of its cluster's BRDF (3 channels) and the
    predicted intensity ``p = max(mean_c f u_z, floor)``, ``floor = relative_floor x``
    the set's mean observed value (``mean_obs``; default: this set's), the floor of the
    relative weighting's assignment errors in :func:`cluster_with`.

    Returns
    -------
    sums : (4,) float64
        Values counted (3 per sample), ``sum r^2``, ``sum (r / p)^2``, ``sum log p``
        (over values): sums over blocks of lumitexels add up.
    """
    lt = lumitexels
    labels = np.asarray(labels)
    owner = lt.sample_lumitexel()
    lab = labels[owner]
    obs = lt.reflectance.astype(np.float64)
    if mean_obs is None:
        mean_obs = float(obs.mean()) if obs.size else 0.0
    floor = max(relative_floor * mean_obs, 1e-12)
    r = obs.copy()
    for j, b in enumerate(brdfs):
        sel = np.flatnonzero(lab == j)
        if sel.size:
            r[sel] -= predict(b.to_params(), lt.light[sel], lt.view[sel],
                              lt.normal[owner[sel]].astype(np.float64))  # fmt: skip
    p = np.maximum((obs - r).mean(axis=1), floor)
    q2 = float(np.sum((r / p[:, None]) ** 2))
    return np.array([3.0 * lt.n_samples, float(np.sum(r**2)), q2, 3.0 * float(np.sum(np.log(p)))])


def weighting_test(sums) -> dict:
    """Which noise model the residuals of a clustering follow: a likelihood test.

    Two Gaussian noise models of the residuals, each with one scale parameter fitted by
    maximum likelihood: *uniform* (the paper's Eq. 6), ``r ~ N(0, a^2)``, and *relative*
    (the heteroscedastic weighting), ``r ~ N(0, b^2 p^2)`` with ``p`` the predicted
    intensity (:func:`noise_model_sums`).  Their maximized log-likelihoods per value are
    ``-(log 2 pi a^2 + 1) / 2`` and ``-(log 2 pi b^2 + 1) / 2 - <log p>``; with one
    parameter each, the higher one is also the lower AIC.  Photon noise and lobe misfit
    that grow with the signal favour *relative*; shadows, interreflection and 8-bit
    quantization (large residuals where the model predicts little) favour *uniform*.

    Parameters
    ----------
    sums : (4,) float
        :func:`noise_model_sums` (summed over blocks).

    Returns
    -------
    dict
        ``choice`` ("uniform" or "relative"), ``log_likelihood`` per value of each
        model and their difference ``delta`` (relative minus uniform).
    """
    m, r2, q2, logp = (float(x) for x in sums)
    if not (m > 0 and r2 > 0 and q2 > 0 and all(map(math.isfinite, (m, r2, q2, logp)))):
        return {"choice": "uniform", "delta": 0.0, "log_likelihood": {}}
    base = -0.5 * (math.log(2.0 * math.pi) + 1.0)
    uni = base - 0.5 * math.log(r2 / m)
    rel = base - 0.5 * math.log(q2 / m) - logp / m
    # a tie (every prediction at the floor: the models coincide) keeps the uniform one
    better = rel - uni > WEIGHTING_MARGIN
    return {"choice": "relative" if better else "uniform", "delta": rel - uni,
            "log_likelihood": {"uniform": uni, "relative": rel}}  # fmt: skip


def _cluster_auto(ops, opts, fit_options, progress):
    """``weighting="auto"``: cluster with the uniform weighting, test the residuals'
    noise model (:func:`weighting_test`) and cluster again with the relative weighting
    where that model is the likelier one."""
    say = progress or (lambda msg: None)
    rel_floor = float((fit_options or {}).get("relative_floor", 0.05))
    c = cluster_with(ops, dataclasses.replace(opts, weighting="uniform"), fit_options, progress)
    test = weighting_test(ops.noise_sums(c.labels, c.brdfs, rel_floor))
    ll = test["log_likelihood"]
    say(f"weighting auto: log-likelihood per value uniform {ll.get('uniform', math.nan):.4f}, "
        f"relative {ll.get('relative', math.nan):.4f}: {test['choice']}")  # fmt: skip
    if test["choice"] == "relative":
        rel = dataclasses.replace(opts, weighting="relative")
        c = ops.cluster_relative(rel, fit_options, progress)
    c.parameters["weighting"] = test["choice"]
    c.parameters["weighting_test"] = test
    return c


def cluster_with(
    ops,
    opts: ClusterOptions,
    fit_options: dict | None = None,
    progress: Callable[[str], None] | None = None,
    start=None,
) -> Clustering:
    """The steps of :func:`cluster` with the per-lumitexel work done by ``ops``.

    ``ops`` is a :class:`ClusterOps` (a set in memory: :func:`cluster`) or an object with
    the same methods over another home of the lumitexels
    (:class:`lumitexel.scaleout.ChunkedOps`: a chunked store, the splitting on the subset
    in one task, the assignments of the growth phase per block of lumitexels and the
    refits over all lumitexels as chunked LM), so both run the same sequence of steps.
    ``start``: the warm start of :func:`cluster`.
    """
    if start is not None:
        if opts.weighting == "auto":
            raise InputError("cluster: a warm start takes the earlier clustering's weighting "
                             "(uniform or relative), not 'auto'")  # fmt: skip
        lab = np.asarray(start[0])
        k = len(start[1])
        if k == 0 or lab.shape != (ops.n_lumitexels,):
            raise InputError(f"cluster: a warm start needs {ops.n_lumitexels} labels and "
                             "at least one BRDF")  # fmt: skip
        if not np.array_equal(np.unique(lab), np.arange(k)):
            raise InputError(f"cluster: a warm start's labels must be 0 .. {k - 1}, each "
                             "with a lumitexel (one per BRDF)")  # fmt: skip
    if opts.weighting == "auto":
        return _cluster_auto(ops, opts, fit_options, progress)
    n = ops.n_lumitexels
    materials, lobes, seed, s = opts.materials, opts.lobes, opts.seed, opts.s
    weighting, subset = opts.weighting, opts.subset
    max_global_rounds, epsilon = opts.max_global_rounds, opts.epsilon
    min_cluster_size = opts.min_cluster_size
    target = int(materials) + int(opts.extra_clusters)
    if target * min_cluster_size > n:
        raise InputError(
            f"{n} lumitexels cannot form {target} clusters of at least "
            f"{min_cluster_size} lumitexels (min_cluster_size)"
        )
    fit_options = dict(fit_options or {})
    floor = 0.0  # relative weighting: assignment errors divided by the predicted intensity^2
    if weighting == "relative":
        rel = fit_options.get("relative_floor", 0.05)
        floor = max(rel * ops.mean_reflectance(), 1e-12)
    run = _Run(ops, s, weighting, fit_options, opts.covariance, progress, opts.fit_iterations,
               floor)  # fmt: skip
    t0 = time.perf_counter()
    everything = np.arange(n, dtype=np.int64)
    if start is not None:  # warm start: (labels, BRDFs) of every lumitexel, no splitting
        labels = np.asarray(start[0], dtype=np.int64)
        fits = [run.fit(everything[labels == j], b, lobes) for j, b in enumerate(start[1])]
        run.log(everything, labels, fits, "warm start", t0)
        all_labels, fits = run.recluster(everything, labels, fits, max_global_rounds,
                                         epsilon, min_cluster_size, t0, last_own=True)  # fmt: skip
    else:
        if opts.subset_samples > 0 and ops.n_samples > opts.subset_samples:
            per = ops.n_samples / n
            subset = min(subset, max(2 * target * min_cluster_size,
                                     int(opts.subset_samples / per)))  # fmt: skip
        sub = ops.subset(subset, seed)
        labels, fits = ops.split_phase(run, sub, lobes, target, opts)
        # growth: all lumitexels, refit, global reclustering on the full set
        if sub.size < everything.size:
            all_labels = np.argmin(run.errors(everything, fits), axis=1)
            fits = [run.fit(everything[all_labels == j], f.brdf, lobes)
                    for j, f in enumerate(fits)]  # fmt: skip
            run.log(everything, all_labels, fits, "grown to all lumitexels", t0)
            all_labels, fits = run.recluster(everything, all_labels, fits, max_global_rounds,
                                             epsilon, min_cluster_size, t0,
                                             last_own=True)  # fmt: skip
        else:
            all_labels = labels
    # final fits, run to convergence
    fits = [
        run.fit(everything[all_labels == j], f.brdf, lobes, final=True) for j, f in enumerate(fits)
    ]
    own = run.own_errors(everything, all_labels, fits)
    k = len(fits)
    return Clustering(
        labels=all_labels.astype(np.int32),
        brdfs=[f.brdf for f in fits],
        errors=np.bincount(all_labels, weights=own, minlength=k),
        counts=np.bincount(all_labels, minlength=k).astype(np.int64),
        history=run.history,
        parameters=opts.asdict(),
        covariances=[f.covariance for f in fits],
    )


def split_phase(run, sub, lobes, target, opts):
    """Steps 2–5 of :func:`cluster` on the subset ``sub`` (indices for ``run``'s ops):
    the first fit, then split, recluster–fit and global reclustering until ``target``
    clusters exist.  Returns the subset's labels (``sub.size``,) and the clusters'
    :class:`~lumitexel.fitting.FitResult`."""
    t0 = time.perf_counter()
    min_cluster_size = opts.min_cluster_size
    first = run.fit(sub, None, lobes, robust=run.split_robust)
    fits = [first]
    labels = np.zeros(sub.size, dtype=np.int64)
    run.log(sub, labels, fits, "initial fit", t0)
    unsplittable: set[int] = set()
    guard = 0
    while len(fits) < target and guard < 4 * target:
        guard += 1
        err = run.errors(sub, fits)
        own = err[np.arange(sub.size), labels]
        e_c = np.bincount(labels, weights=own, minlength=len(fits))
        cand = [
            j for j in np.argsort(-e_c)
            if j not in unsplittable and np.sum(labels == j) >= 2 * min_cluster_size
        ]  # fmt: skip
        if not cand:
            run.say(f"no cluster can be split further; stopping at {len(fits)} clusters")
            break
        j = int(cand[0])
        members = np.flatnonzero(labels == j)
        fits[j] = run.splittable(sub[members], fits[j])
        best = None
        for which in range(max(1, opts.split_candidates)):
            res = run.split(sub, members, fits[j], which, opts.split_step,
                            opts.max_local_iterations, min_cluster_size)  # fmt: skip
            if res is not None and (best is None or res[0] < best[0]):
                best = res
        if best is None:
            unsplittable.add(j)
            run.say(f"cluster {j} could not be split (a side fell below {min_cluster_size})")
            continue
        _, assign, f1, f2 = best
        fits[j] = f1
        fits.append(f2)
        labels[members[assign == 1]] = len(fits) - 1
        unsplittable.clear()
        run.log(sub, labels, fits, f"split cluster {j}", t0)
        labels, fits = run.recluster(sub, labels, fits, opts.max_global_rounds, opts.epsilon,
                                     min_cluster_size, t0, robust=run.split_robust)  # fmt: skip
    return labels, fits


def split_set(lumitexels: LumitexelSet, settings: dict, lobes, target, opts):
    """:func:`split_phase` on every lumitexel of ``lumitexels`` (a splitting subset
    gathered from a store, in one task: :mod:`lumitexel.scaleout`) with the choices
    ``settings`` of the run (:meth:`_Run.settings`).  Returns ``(labels, fits, history,
    messages)``: the history entries and progress messages for the caller's run."""
    messages: list[str] = []
    run = _Run(ClusterOps(lumitexels), progress=messages.append, **settings)
    sub = np.arange(lumitexels.n_lumitexels, dtype=np.int64)
    labels, fits = split_phase(run, sub, lobes, target, opts)
    return labels, fits, run.history, messages


class _Run:
    """State shared by the steps of one clustering run; the per-lumitexel work is
    ``ops``'s (:class:`ClusterOps`, or a chunked store's)."""

    def __init__(self, ops, s, weighting, fit_options, covariance, progress, fit_iterations=30,
                 floor=0.0):  # fmt: skip
        self.ops, self.s, self.weighting = ops, s, weighting
        self.fit_iterations = int(fit_iterations)
        self.fit_options = fit_options
        self.covariance = covariance
        self.progress = progress
        self.floor = floor
        self.history: list[dict] = []
        self._last = None  # the last errors computed: (idx, BRDF parameters, errors)

    def settings(self) -> dict:
        """The arguments that make a :class:`_Run` with the same choices elsewhere."""
        return {"s": self.s, "weighting": self.weighting, "fit_options": self.fit_options,
                "covariance": self.covariance, "fit_iterations": self.fit_iterations,
                "floor": self.floor}  # fmt: skip

    def say(self, msg):
        if self.progress is not None:
            self.progress(msg)

    def fit(self, idx, init, lobes=1, final=False, robust=False, max_iter=None, **extra):
        """A fit of lumitexels ``idx`` from ``init``; ``robust``: with its sandwich
        covariance (the direction of a split; an extra pass with the per-lumitexel
        gradients, so a fit gets it only when it is split: :meth:`splittable`)."""
        opts = {**self.fit_options, **extra}
        if max_iter is not None:
            opts["max_iter"] = max_iter
        elif not final:  # intermediate fits are warm-started and need not converge fully
            opts.setdefault("max_iter", self.fit_iterations)
        return self.ops.fit(idx, init, lobes, s=self.s, weighting=self.weighting,
                            robust_covariance=robust, **opts)  # fmt: skip

    @property
    def lazy_robust(self) -> bool:
        """Whether the split phase's fits leave the sandwich covariance to
        :meth:`splittable`: with the uniform weighting a fit evaluated again at its
        parameters gives the same sums (the relative weighting's last reweighting round
        weights by the parameters before it, so those fits compute it as they end)."""
        return self.covariance == "robust" and self.weighting == "uniform"

    def splittable(self, idx, fit):
        """``fit`` (of lumitexels ``idx``) with the covariance :func:`split_brdf` uses:
        the sandwich covariance at its parameters when the fit was made without it."""
        if self.covariance != "robust" or fit.robust_covariance is not None:
            return fit
        # no step, an evaluation at the fit's parameters: no lobe-peak bound, which would
        # clamp them again (where it binds, clamping moves them by rounding)
        at = self.fit(idx, fit.brdf, robust=True, max_iter=0, fmax=np.inf)
        return dataclasses.replace(fit, robust_covariance=at.robust_covariance)

    @property
    def split_robust(self) -> bool:
        """Whether a fit of the split phase (one that may be split) computes its sandwich
        covariance as it ends (else :meth:`splittable` does, for the fit that is split)."""
        return self.covariance == "robust" and not self.lazy_robust

    def errors(self, idx, fits):
        return self.brdf_errors(idx, [f.brdf for f in fits])

    def brdf_errors(self, idx, brdfs):
        """Eq. 6 errors used for assignment (relative when ``weighting="relative"``).  The
        errors of the last call are kept: a log followed by a reclustering round with the
        same BRDFs computes them once (one pass over a chunked store instead of two)."""
        key = b"".join(b.to_params().tobytes() for b in brdfs)
        if self._last is not None and self._last[0] is idx and self._last[1] == key:
            return self._last[2]
        err = self.ops.errors(idx, brdfs, self.s, self.floor)
        self._last = (idx, key, err)
        return err

    def own_errors(self, idx, labels, fits):
        """(k,) Eq. 6 error of every lumitexel ``idx[i]`` under its own cluster's BRDF
        ``fits[labels[i]]``: the entries of :meth:`errors` (the same numbers: a
        lumitexel's error is summed over its samples in order, whatever else the kernel's
        block holds), from the kept errors, else from ``ops.own_errors`` where the ops
        have it (one BRDF per lumitexel instead of all), else from :meth:`errors`."""
        brdfs = [f.brdf for f in fits]
        key = b"".join(b.to_params().tobytes() for b in brdfs)
        if self._last is not None and self._last[0] is idx and self._last[1] == key:
            return self._last[2][np.arange(idx.size), labels]
        own = getattr(self.ops, "own_errors", None)
        if own is not None:
            return own(idx, labels, brdfs, self.s, self.floor)
        return self.errors(idx, fits)[np.arange(idx.size), labels]

    def log(self, idx, labels, fits, step, t0, changed=None, own=False):
        """A history entry (and a progress message) with the total error of ``labels``
        under ``fits``; ``own``: from :meth:`own_errors` (when no later step needs the
        errors of every lumitexel under every BRDF, which :meth:`errors` would keep)."""
        if own:
            total = float(self.own_errors(idx, labels, fits).sum())
        else:
            err = self.errors(idx, fits)
            total = float(err[np.arange(idx.size), labels].sum())
        entry = {
            "step": step, "clusters": len(fits), "lumitexels": int(idx.size),
            "error": total, "seconds": round(time.perf_counter() - t0, 3),
        }  # fmt: skip
        if changed is not None:
            entry["changed"] = float(changed)
        self.history.append(entry)
        extra = f", changed {changed:.2%}" if changed is not None else ""
        self.say(f"{step}: {len(fits)} clusters, E = {total:.6g}{extra}")

    def split(self, sub, members, fit, which, step, max_iter, min_size):
        """Split + recluster–fit of one cluster; (error, assignment, fit1, fit2) or None."""
        try:
            f1, f2 = split_brdf(fit, step, which, self.covariance)
        except np.linalg.LinAlgError:
            return None
        idx = sub[members]
        assign = np.argmin(self.brdf_errors(idx, [f1, f2]), axis=1)
        fit1 = fit2 = None
        for _ in range(max_iter):
            if min(np.sum(assign == 0), np.sum(assign == 1)) < min_size:
                return None
            fit1 = self.fit(idx[assign == 0], f1 if fit1 is None else fit1.brdf,
                            robust=self.split_robust)  # fmt: skip
            fit2 = self.fit(idx[assign == 1], f2 if fit2 is None else fit2.brdf,
                            robust=self.split_robust)  # fmt: skip
            err = self.brdf_errors(idx, [fit1.brdf, fit2.brdf])
            new = np.argmin(err, axis=1)
            if np.array_equal(new, assign):
                break
            assign = new
        if min(np.sum(assign == 0), np.sum(assign == 1)) < min_size:
            return None
        total = float(err[np.arange(idx.size), assign].sum())
        return total, assign, fit1, fit2

    def recluster(self, idx, labels, fits, rounds, epsilon, min_size, t0, robust=False,
                  last_own=False):  # fmt: skip
        """Global reclustering (Eq. 10) with refits of the clusters that changed
        (``robust``: with their sandwich covariances, :meth:`fit`; ``last_own``: the last
        round's history entry from :meth:`own_errors`, for a caller that refits all
        clusters next)."""
        for r in range(rounds):
            err = self.errors(idx, fits)
            new = np.argmin(err, axis=1)
            # dissolve clusters that became too small, smallest first
            while len(fits) > 1:
                counts = np.bincount(new, minlength=len(fits))
                j = int(np.argmin(counts))
                if counts[j] >= min_size:
                    break
                keep = [k for k in range(len(fits)) if k != j]
                fits = [fits[k] for k in keep]
                err = err[:, keep]
                remap = np.full(len(keep) + 1, -1)
                remap[keep] = np.arange(len(keep))
                labels = np.where(labels >= 0, remap[np.maximum(labels, 0)], -1)
                new = np.argmin(err, axis=1)
                self.say(f"dissolved a cluster with {counts[j]} lumitexels")
            changed = float(np.mean(new != labels))
            moved = new != labels
            touched = np.unique(np.concatenate([new[moved], labels[moved & (labels >= 0)]]))
            labels = new
            for j in touched:
                fits[j] = self.fit(idx[labels == j], fits[j].brdf, robust=robust)
            last = changed < epsilon or r == rounds - 1
            self.log(idx, labels, fits, "global reclustering", t0, changed, own=last and last_own)
            if last:
                break
        return labels, fits
