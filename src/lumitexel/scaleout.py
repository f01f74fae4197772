"""One capture larger than a machine: the per-lumitexel stages as Dask tasks over a
chunked lumitexel store (issue 21, part 2; docs/scale-out.md).

The set lives in a :mod:`lumitexel.store` (``resample/lumitexels.zarr``); the client
holds only per-lumitexel arrays (labels, weights, normals: ~150 bytes a lumitexel)
and every task reads its own block of lumitexels from the store:

- *resampling* (§5): one task per view (:func:`task_map` as ``map_views`` of
  :func:`lumitexel.resample.resample`) ray casts, samples and spools the view.

The stages take the steps of the single-process ones: :func:`cluster_chunked`,
:func:`project_chunked`, :func:`fit_normals_chunked` and :func:`heldout_chunked` run
:func:`lumitexel.clustering.cluster_with`, :func:`lumitexel.projection.project_with`,
:func:`lumitexel.normals.fit_normals_with` and :func:`lumitexel.heldout.heldout_with`
(the drivers of ``cluster``, ``project``, ``fit_normals`` and ``heldout_chain``) with
:class:`ChunkedOps` / :class:`ChunkedSplit`, whose work is:

- *clustering* (§7): the splitting on its subset (§7.1, a few thousand lumitexels) in one
  task on the subset gathered from the store; the growth phase's assignments (Eq. 6
  errors of every lumitexel under every cluster BRDF, Eq. 10) per block, the refits of
  the cluster BRDFs over all their lumitexels as :class:`StoreProblem` LM fits
  (:meth:`Chunked.fit`: :func:`lumitexel.fitting.fit_problem`, covariances included);
- *projection* (§8): per block of lumitexels the NNLS weights in each cluster's basis
  and the error sums of the error chain (:class:`lumitexel.projection.SetOps` on the
  block); PFA (Eq. 13) once per cluster on its selection, gathered from the store into
  one task (the clusters in parallel); the one-BRDF fit of the 1-RMS as a
  :class:`StoreProblem` fit; the cluster prior (``cluster_prior`` auto or a number):
  per block the validation split's traces and every candidate's held-out error sums
  (:func:`lumitexel.projection.validation_sse`), reduced on the client in block order,
  the clusters' units (medians of the traces) and the choice on the client, then per
  block the chosen prior's weights (:func:`lumitexel.projection.prior_refit`);
- *normal fitting* (§9): per block :func:`lumitexel.normals.normal_fit` (and the
  Rushmeier normals of ``cluster_normals``; its ``auto`` test on a subset: one task),
  then the cluster refits as Levenberg–Marquardt with the normal
  equations (``J^T M J``, ``J^T M r``, chi²) accumulated per chunk on the workers and
  reduced on the client (:class:`StoreProblem`; :class:`DaskProblem` for a set in
  memory), or, where a cluster's samples fit the memory budget, one task per cluster;
- *the robust rounds* (:func:`fit_normals_robust_chunked`, the steps of
  :func:`lumitexel.robust.fit_normals_robust_with` with :class:`ChunkedRobust`): per
  block the relative residuals, their exact MAD scale over blocks
  (:func:`lumitexel.robust.mad_scale_of_blocks`), per block the weights, keep mask and
  kept samples, written into a store of the kept samples (their normal-fit weights
  beside it) on which the stages above run;
- *the held-out chain*: the split of :func:`lumitexel.validation.split_samples` written
  block by block into two stores (:class:`ChunkedSplit`), the stages above on the
  training store, the measures summed per block.

A :class:`StoreProblem` task holds whole kernel blocks of about one block of the memory
budget (``Chunked.part`` lumitexels), not a whole chunk of ``CHUNK``: the client sums a
chunk's per-block sums as ``chunk_sums`` does, so the cut changes no bit.

Equality with the single-process run (``tests/test_scaleout.py``): every per-lumitexel
result (labels, weights, fallbacks, normals, outcomes) is computed by the same kernels on
the same samples and is bit-identical; so are the cluster BRDFs, the PFA bases and the
cluster refits (the same chunks of ``CHUNK`` lumitexels, reduced in chunk order, or the
same fit in one task); the RMS figures of the error chain and the held-out measures sum
per block instead of per cluster or over the whole set and agree to rounding (1e-12
relative), as do the cluster prior's candidates' validation RMS and fit RMS (its choice
and weights are the same: ``tests/test_scaleout_prior.py``).

The robust fit is the single-process one bit for bit (the same residuals per block, the
same scale, so the same kept samples and fits); its ``mean_weight`` is a mean of block
sums (1e-12 relative).

Options not supported here (they couple lumitexels across blocks or use a global mean)
are refused with an :class:`~lumitexel.errors.InputError`: ``smoothness`` other than 0,
``weighting="observed"``, ``refit_weighting="relative"``, ``robust_shadows`` (a height
field integrated over the whole image).  The clustering's ``weighting="relative"`` runs
as one task over the whole set (its per-sample floors use set-wide means).
"""

from __future__ import annotations

import math
import os
import resource
import shutil
import signal
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .brdf.lafortune import Lafortune
from .clustering import (
    Clustering,
    ClusterOps,
    cluster,
    cluster_with,
    highlight_scores,
    noise_model_sums,
    select_from_scores,
    split_set,
)
from .errors import InputError
from .fitting import INIT_EXPONENTS, FitResult, fit_problem, initial_from_sums
from .geometry import unit_rows
from .heldout import heldout_with, stage_sums
from .kernels.lm import clamp_params, lm_solve, observed_fmax
from .kernels.samples import BLOCK, CHUNK, Problem, accumulate, chunk_sums, chunks, init_gram
from .lumitexels import LumitexelSet
from .normals import NormalOps, fit_normals_with, subset_f_rms
from .options import ClusterOptions, NormalOptions, ProjectOptions
from .projection import (
    SVBRDF,
    SetOps,
    cluster_scales,
    incidence_sse,
    prior_refit,
    prior_traces,
    project_with,
    validation_sse,
)
from .robust import (
    LEAVE_OUT,
    Kept,
    first_queries,
    fit_normals_robust_with,
    fit_tint_with,
    keep_samples,
    mad_scale_of_blocks,
    predict_samples,
    rank_pass,
    relative_residuals,
    single_view,
    tint_block,
)
from .store import SetAppender, open_store
from .validation import heldout_images

__all__ = [
    "Chunked",
    "ChunkedOps",
    "ChunkedRobust",
    "DaskProblem",
    "ChunkedSplit",
    "cluster_chunked",
    "heldout_chunked",
    "StoreProblem",
    "block_size",
    "fit_normals_chunked",
    "fit_normals_robust_chunked",
    "open_client",
    "project_chunked",
    "task_map",
    "worker_memory_limit",
    "worker_peak_rss",
]

#: Samples of the subset fit that starts the 1-RMS's fit of a large set
#: (``projection._one_rms``, ``heldout.ONE_START_SAMPLES``).
ONE_START_SAMPLES = 200_000

#: Bytes of working memory per reflectance sample of a block task (the stored 40 bytes,
#: their float64 copies in the kernels' gathers and the decompressed Zarr chunks);
#: measured peak per-task growth on the studio captures was below this
#: (benchmarks/scaleout.py).
BYTES_PER_SAMPLE = 400


#: MiB of a worker process besides its task's lumitexel data: Python, NumPy, distributed,
#: the package, the compiled numba kernels and their per-thread buffers (measured 290–313
#: MiB with the kernels loaded, benchmarks/scaleout.py), with room for Dask's thresholds
#: (it pauses a worker at 80 % of its memory limit and restarts it at 95 %).
WORKER_BASE_MIB = 768


def worker_memory_limit(memory_budget_mib: float | None) -> int | str:
    """Dask's ``memory_limit`` of a local worker under ``--memory-budget``: the budget of
    one task (one thread a worker) plus :data:`WORKER_BASE_MIB`, in bytes; without a
    budget ``"auto"`` (Dask's default: the machine's memory shared by the workers)."""
    if memory_budget_mib is None:
        return "auto"
    return int((float(memory_budget_mib) + WORKER_BASE_MIB) * 2**20)


def block_size(memory_budget_mib: float, mean_samples: float) -> int:
    """Lumitexels per block task so that a task stays within ``memory_budget_mib``."""
    per = BYTES_PER_SAMPLE * max(mean_samples, 1.0)
    return max(64, int(memory_budget_mib * 2**20 / per))


# ---------------------------------------------------------------------- the client
def open_client(workers: int = 0, scheduler: str = "", n_tasks: int | None = None,
                memory_budget: float | None = None):  # fmt: skip
    """``(client, cluster or None, description)``: a client of the scheduler at
    ``scheduler``, else of a new :class:`~distributed.LocalCluster` of ``workers``
    processes with one thread each (0: one per CPU core, at most ``n_tasks``), each with
    Dask's memory limit :func:`worker_memory_limit` of ``memory_budget`` (MiB).  The
    workers of a scheduler keep their own limits (``dask worker --memory-limit``); one
    below that of the budget is named in the description."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="30s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        where = f"scheduler {scheduler}"
        want = worker_memory_limit(memory_budget)
        if isinstance(want, int):
            limits = [w.get("memory_limit") or 0 for w in
                      client.scheduler_info()["workers"].values()]  # fmt: skip
            low = [x for x in limits if 0 < x < want]
            if low:
                mib = want / 2**20
                where += (f" ({len(low)} worker(s) with a memory limit below the {mib:.0f} "
                          f"MiB of --memory-budget {memory_budget:g})")  # fmt: skip
        return client, None, where
    cores = os.cpu_count() or 1
    n = workers or min(cores, cores if n_tasks is None else max(n_tasks, 1))
    limit = worker_memory_limit(memory_budget)
    cluster_ = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                            dashboard_address=":0", memory_limit=limit)  # fmt: skip
    try:
        client = Client(cluster_)
    except BaseException:
        cluster_.close()
        raise
    where = f"{n} local worker process{'es' if n > 1 else ''}"
    if isinstance(limit, int):
        where += f", memory limit {limit / 2**20:.0f} MiB each"
    return client, cluster_, where


def task_map(client):
    """``map_views`` of :func:`lumitexel.resample.resample` on ``client``'s workers:
    ``run(fn, shared, items)`` scatters the array arguments of ``shared`` to every worker
    once, submits ``fn(*shared, *item)`` per item and yields ``(index, result)`` as the
    tasks finish (each result released once yielded)."""
    from distributed import as_completed

    def run(fn, shared, items):
        args = [client.scatter(a, broadcast=True) if isinstance(a, np.ndarray) else a
                for a in shared]  # fmt: skip
        futures = {client.submit(fn, *args, *item, pure=False): k for k, item in enumerate(items)}
        for fut in as_completed(list(futures)):
            yield futures[fut], fut.result()
            fut.release()

    return run


def _peak_rss_mib():
    """This process's peak resident memory (MiB) since it started: ``VmHWM`` of
    ``/proc/self/status`` on Linux (``ru_maxrss`` there also counts the peak of the process
    that spawned a worker, kept across ``exec``), else ``ru_maxrss``."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def worker_peak_rss(client) -> dict:
    """Peak resident memory (MiB) of every worker process so far, by worker address."""
    return {k: round(v, 1) for k, v in client.run(_peak_rss_mib).items()}


# ---------------------------------------------------------------- in-memory LM (DaskProblem)
class DaskProblem(Problem):
    """:class:`~lumitexel.kernels.samples.Problem` evaluated chunk by chunk on Dask
    workers: each chunk's :func:`~lumitexel.kernels.samples.chunk_sums` is one task, the
    sums are reduced on the client *in chunk order* (the additions of ``Problem``, so
    bit-identical).  The set's arrays are scattered to every worker once."""

    def __init__(self, client, lt, lum, lum_w, s, chunk, blend=None):
        super().__init__(lt, lum, lum_w, s, chunk, blend)
        self.client = client
        arrays = (lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance)
        self.arrays = [client.scatter(a, broadcast=True) for a in arrays]

    def evaluate(self, params, mode):
        params, wparams, blend = self.arguments(params)
        futures = [
            self.client.submit(
                chunk_sums,
                *self.arrays,
                self.lum[a:b],
                self.lum_w[a:b],
                params,
                blend[a:b],
                self.hetero,
                wparams,
                self.floor,
                self.s,
                mode,
                pure=False,
            )  # fmt: skip
            for a, b in chunks(self.lum.size, self.chunk)
        ]
        return self.reduce(self.client.gather(futures), params, mode)  # in chunk order


# ----------------------------------------------------------------------- worker side
_STORES: dict = {}


def _zarr():
    import zarr

    return zarr


def _store(path):
    """The store at ``path``, opened once per worker process (keyed by its metadata's
    modification time, so a rewritten store is opened again)."""
    p = Path(path)
    key = (str(p), (p / "zarr.json").stat().st_mtime_ns)
    st = _STORES.get(key)
    if st is None:
        _STORES.clear()
        st = _STORES[key] = open_store(p)
    return st


def _test_kill_worker():
    """Testing hook: with ``LUMITEXEL_KILL_WORKER_ONCE`` = a path that does not exist yet,
    the worker running this task creates it and SIGKILLs itself (Dask reruns the task)."""
    marker = os.environ.get("LUMITEXEL_KILL_WORKER_ONCE")
    if marker:
        try:
            fd = os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return
        os.close(fd)
        os.kill(os.getpid(), signal.SIGKILL)


def _block(path, a, b, normals):
    _test_kill_worker()
    return _store(path).read(a, b, normals)


def _t_cluster_whole(path, normals, opts, start=None):
    st = _store(path)
    return cluster(_block(path, 0, st.n_lumitexels, normals), options=opts, start=start)


def _t_single_view(path, a, b, normals):
    """:func:`lumitexel.robust.single_view` of the block."""
    return single_view(_block(path, a, b, normals))


def _t_obs_sum(path, a, b, normals):
    """``(values, sum)`` of the block's observed sample values (all channels)."""
    refl = _block(path, a, b, normals).reflectance
    return np.array([float(refl.size), float(np.sum(refl, dtype=np.float64))])


def _t_noise_sums(path, a, b, normals, labels, brdfs, relative_floor, mean_obs):
    """The block's :func:`lumitexel.clustering.noise_model_sums` (the set-wide mean)."""
    return noise_model_sums(_block(path, a, b, normals), labels, brdfs, relative_floor,
                            mean_obs)  # fmt: skip


def _t_highlight(path, a, b, normals):
    return highlight_scores(_block(path, a, b, normals))


def _t_project(path, a, b, normals, labels, bases, basis_size, s, brdfs):
    """Weights of lumitexels ``a:b`` in their clusters' bases and the fallback counts
    (:meth:`lumitexel.projection.SetOps.weights` of the block)."""
    return SetOps(_block(path, a, b, normals)).weights(labels, bases, basis_size, s, brdfs)


def _t_sse(path, a, b, normals, labels, bases, weights):
    """Sum over the block's samples and channels of squared blended-prediction errors."""
    return SetOps(_block(path, a, b, normals)).sse(bases, labels, weights)


def _t_images(path, a, b):
    """The distinct image ids of the samples of lumitexels ``a:b`` (None: the store has
    none), read alone."""
    st = _store(path)
    if "image" not in st.names:
        return None
    return np.unique(np.asarray(st.arrays["image"][int(st.offsets[a]) : int(st.offsets[b])]))


def _split_block(blk, held):
    """:func:`lumitexel.validation.split_samples` of one block with the held-out images
    ``held``: ``(train set, its lumitexels' rows in the block, held-out set, its
    lumitexels' rows in the train set, (train samples, held-out samples, unpredictable
    samples))``; the sets are None where the block has no such sample."""
    val_mask = np.isin(blk.image, held)
    train_mask = ~val_mask
    if not train_mask.any():
        return None, None, None, None, (0, 0, int(val_mask.sum()))
    tr, tkeep = blk.select_samples(train_mask)
    has_train = np.zeros(blk.n_lumitexels, dtype=bool)
    has_train[tkeep] = True
    predictable = val_mask & has_train[blk.sample_lumitexel()]
    counts = (int(train_mask.sum()), int(predictable.sum()),
              int(val_mask.sum() - predictable.sum()))  # fmt: skip
    if not predictable.any():
        return tr, tkeep, None, None, counts
    val, vkeep = blk.select_samples(predictable)
    position = np.full(blk.n_lumitexels, -1, dtype=np.int64)
    position[tkeep] = np.arange(tkeep.size)
    return tr, tkeep, val, position[vkeep], counts


def _t_prior_train(path, a, b, normals, labels, bases, s, held):
    """The split of lumitexels ``a:b``: its training lumitexels' rows in the block, their
    :func:`~lumitexel.projection.prior_traces`, the split's sample counts, and the traces
    of the block's lumitexels on all their samples (the refit's, from the same read)."""
    blk = _block(path, a, b, normals)
    full = prior_traces(blk, labels, bases, s)
    tr, tkeep, _, _, counts = _split_block(blk, held)
    if tr is None:
        return np.zeros(0, dtype=np.int64), np.zeros(0), counts, full
    return tkeep, prior_traces(tr, labels[tkeep], bases, s), counts, full


def _t_prior_sse(path, a, b, normals, labels, bases, held, priors, cands, scales, opts):
    """Every candidate's held-out squared errors over the split of lumitexels ``a:b``
    (:func:`~lumitexel.projection.validation_sse` with the clusters' units ``scales``)."""
    tr, tkeep, val, vin, _ = _split_block(_block(path, a, b, normals), held)
    if val is None:
        return np.zeros(len(cands))
    return validation_sse(tr, val, labels[tkeep], vin, bases, priors, cands, opts, scales)


def _t_prior_traces(path, a, b, normals, labels, bases, s):
    """:func:`~lumitexel.projection.prior_traces` of lumitexels ``a:b``."""
    return prior_traces(_block(path, a, b, normals), labels, bases, s)


def _t_prior_refit(path, a, b, normals, labels, bases, start, mu, kind, priors, scales, opts):
    """The prior's weights of lumitexels ``a:b`` (:func:`~lumitexel.projection.prior_refit`
    without coupling, with the clusters' units ``scales``)."""
    return prior_refit(_block(path, a, b, normals), labels, bases, start, 0.0, mu, kind,
                       priors, opts, scales)  # fmt: skip


def _t_pfa(path, idx, normals, basis, s, max_iter, active, step="fixed", shape="channel",
           incidence=0.0):  # fmt: skip
    """PFA of one cluster on its selected lumitexels, gathered from the store
    (:meth:`lumitexel.projection.SetOps.pfa` on the same lumitexels, in the same order)."""
    _test_kill_worker()
    lt = _store(path).take(idx, normals)
    return SetOps(lt).pfa([(None, basis)], s, max_iter, active, step=step, shape=shape,
                          incidence=incidence)[0]  # fmt: skip


def _t_incidence(path, idx, normals, basis, held, cands, opts):
    """:func:`lumitexel.projection.incidence_sse` of one PFA job, its lumitexels gathered
    from the store (:meth:`lumitexel.projection.SetOps.incidence_validation` on the same
    lumitexels, in the same order)."""
    _test_kill_worker()
    return incidence_sse(_store(path).take(idx, normals), basis, held, cands, opts)


def _t_normal_fit(path, a, b, labels, bases, weights, starts, opts, sample_weights=None):
    """:meth:`lumitexel.normals.NormalOps.normal_fit` of lumitexels ``a:b``; per-sample
    weights ``sample_weights``: the block's (an array), or the path of a per-sample Zarr
    array beside the store whose rows of the block are read (the robust rounds)."""
    lt = _block(path, a, b, None)  # the stored (mesh) normals are the start
    if isinstance(sample_weights, str):
        st = _store(path)
        s0, s1 = int(st.offsets[a]), int(st.offsets[b])
        sample_weights = np.asarray(_zarr().open_array(sample_weights, mode="r")[s0:s1])
    return NormalOps(lt).normal_fit(SVBRDF(labels, bases, weights), opts, starts, sample_weights)


def _t_residuals(path, a, b, labels, bases, weights, normals, out, first):
    """The relative residuals (:func:`lumitexel.robust.relative_residuals`) of lumitexels
    ``a:b``'s samples against a fit (their labels, weights and fitted normals), written to
    ``out`` (a ``.npy`` file) for the passes of the exact scale and the keep mask; returns
    their :func:`~lumitexel.robust.rank_pass` of the queries ``first`` (the first pass)."""
    lt = _block(path, a, b, None)
    r = relative_residuals(lt, predict_samples(lt, SVBRDF(labels, bases, weights,
                                                          normals=normals)))  # fmt: skip
    tmp = f"{out}.{os.getpid()}.partial.npy"
    np.save(tmp, r)
    os.replace(tmp, out)
    return rank_pass(r, None, first)


def _t_tint(path, a, b, labels, weights, normals, bases, mode, prior, kind, sigma, unit):
    """The chosen tint of lumitexels ``a:b`` (:func:`lumitexel.robust.tint_block`)."""
    return tint_block(_block(path, a, b, None), labels, bases, weights, normals, mode, prior,
                      kind, sigma, unit)  # fmt: skip


def _t_rank_pass(file, center, queries):
    """:func:`lumitexel.robust.rank_pass` of the residuals in ``file``."""
    _test_kill_worker()
    return rank_pass(np.load(file), center, queries)


def _t_keep(path, a, b, file, robust, sigma, min_keep, restart, normals):
    """:func:`lumitexel.robust.keep_samples` of lumitexels ``a:b`` with the residuals in
    ``file``: the kept samples (under the round's start normals), their robust weights
    and the samples kept per lumitexel."""
    lt = _block(path, a, b, None)
    return keep_samples(lt, np.load(file), robust, sigma, min_keep, restart, normals)


def _t_photometric(path, a, b, normals, which, check_faces):
    """Per-lumitexel photometric-stereo normals of the block
    (:meth:`lumitexel.normals.NormalOps.photometric`)."""
    return NormalOps(_block(path, a, b, normals)).photometric(which, check_faces)


def _t_subset_f_rms(path, sub, rush, svbrdf, cp, proj):
    """The ``cluster_normals="auto"`` test on lumitexels ``sub`` gathered from the store
    (:func:`lumitexel.normals.subset_f_rms`)."""
    _test_kill_worker()
    return subset_f_rms(_store(path).take(sub), rush, svbrdf, sub, cp, proj)


def _t_split(path, sub, normals, settings, lobes, target, opts):
    """The clustering's splitting (§7.2–7.4) on its subset ``sub``, gathered from the store
    (:func:`lumitexel.clustering.split_set`: the steps of the single-process run)."""
    _test_kill_worker()
    return split_set(_store(path).take(sub, normals), settings, lobes, target, opts)


def _t_errors(path, a, b, normals, brdfs, s, floor):
    """(b - a, K) Eq. 6 errors of the block's lumitexels under ``brdfs``
    (:meth:`lumitexel.clustering.ClusterOps.errors`)."""
    return ClusterOps(_block(path, a, b, normals)).errors(None, brdfs, s, floor)


def _t_take_errors(path, idx, normals, brdfs, s, floor):
    """Eq. 6 errors of lumitexels ``idx`` gathered from the store."""
    return ClusterOps(_store(path).take(idx, normals)).errors(None, brdfs, s, floor)


def _t_fit(path, idx, normals, init, lobes, options):
    """:func:`~lumitexel.fitting.fit_brdf` of lumitexels ``idx`` gathered from the store
    (:meth:`lumitexel.clustering.ClusterOps.fit` on the same lumitexels, in order)."""
    _test_kill_worker()
    return ClusterOps(_store(path).take(idx, normals)).fit(None, init, lobes, **options)


def _t_refit(path, idx, normals, init, s):
    """The refit of one cluster gathered from the store
    (:meth:`lumitexel.normals.NormalOps.refit`: :func:`~lumitexel.fitting.fit_brdf`)."""
    _test_kill_worker()
    return NormalOps(_store(path).take(idx, normals)).refit(None, init, s)


def _t_block_sums(path, lum, normals, lum_w, params, blend, hetero, wparams, floor, s, mode):
    """A part of one chunk of a :class:`StoreProblem` (whole kernel blocks of ``BLOCK``
    lumitexels from the chunk's start): its lumitexels gathered from the store and the
    per-block arrays ``(chi, h, g, meat)`` that
    :func:`~lumitexel.kernels.samples.chunk_sums` fills (``accumulate``) before it sums
    them over the chunk's blocks (:func:`_chunk_from_blocks`)."""
    _test_kill_worker()
    lt = _store(path).take(lum, normals)
    local = np.arange(lum.size, dtype=np.int64)
    p = params.shape[0] * 3 * params.shape[2]
    nblk = -(-lum.size // BLOCK)  # the arrays of chunk_sums
    h = np.zeros((nblk, p, p)) if mode else np.zeros((1, 1, 1))
    g = np.zeros((nblk, p)) if mode else np.zeros((1, 1))
    meat = np.zeros((nblk, p, p)) if mode == 2 else np.zeros((1, 1, 1))
    chi = np.zeros(nblk)
    accumulate(lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, local, lum_w, params,
               blend, hetero, wparams, floor, s, mode, h, g, meat, chi)  # fmt: skip
    return chi, h if mode else None, g if mode else None, meat if mode == 2 else None


def _chunk_from_blocks(parts, mode):
    """The return value of :func:`~lumitexel.kernels.samples.chunk_sums` for a chunk from
    the per-block arrays of its parts (:func:`_t_block_sums`, in order): the same sums of
    the same arrays, so bit-identical however the chunk was cut into parts."""
    chi = np.concatenate([q[0] for q in parts])
    if not mode:
        return chi.sum(), None, None, None
    h = np.concatenate([q[1] for q in parts])
    g = np.concatenate([q[2] for q in parts])
    meat = np.concatenate([q[3] for q in parts]).sum(axis=0) if mode == 2 else None
    return chi.sum(), h.sum(axis=0), g.sum(axis=0), meat


def _t_initial_blocks(path, lum, normals):
    """A part of one chunk of the start-BRDF sums (:func:`~lumitexel.fitting.initial_sums`,
    whole kernel blocks): the per-block Gram arrays of its lumitexels gathered from the
    store."""
    _test_kill_worker()
    lt = _store(path).take(lum, normals)
    exps = np.asarray(INIT_EXPONENTS, dtype=np.float64)
    nbas, nblk = exps.size + 1, -(-lum.size // BLOCK)
    gb, rb, qb = np.zeros((nblk, nbas, nbas)), np.zeros((nblk, nbas, 3)), np.zeros((nblk, 5))
    init_gram(lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance,
              np.arange(lum.size, dtype=np.int64), 1.0 / lt.counts, exps, gb, rb, qb)  # fmt: skip
    return gb, rb, qb


def _t_fmax(path, lum, normals):
    """:func:`~lumitexel.kernels.lm.observed_fmax` of one chunk (inf: no sample with
    ``u_z >= 0.1``); over all chunks it is the largest finite one (``peak_factor`` times
    the largest ``r / u_z``: the same product)."""
    lt = _store(path).take(lum, normals)
    return observed_fmax(lt, np.arange(lum.size, dtype=np.int64))


# ----------------------------------------------------------------------- client side
class StoreProblem(Problem):
    """A :class:`~lumitexel.kernels.samples.Problem` over lumitexels of a store, evaluated
    on the workers: each chunk of ``chunk`` lumitexels is cut into parts of whole kernel
    blocks that fit a task's memory budget (``Chunked.part`` lumitexels); a task reads
    its part from the store and returns its per-block normal-equation sums, and the
    client sums each chunk's blocks as ``chunk_sums`` does and reduces the chunks in
    chunk order (the same sums, in the same order, as ``Problem`` on the set in memory:
    bit-identical for the same ``chunk``).  Only ``lum``, ``lum_w``, the blend weights
    and one chunk's block sums at a time live on the client."""

    def __init__(self, chunked, lum, s, chunk=CHUNK, normals=None, blend=None):
        self.ch, self.normals = chunked, normals
        self.lum = np.ascontiguousarray(lum, dtype=np.int64)
        counts = chunked.store.counts[self.lum]
        self.lum_w = 1.0 / counts.astype(np.float64)  # as kernels.samples.prepare
        self.s, self.chunk = float(s), int(chunk)
        self.blend = np.zeros((self.lum.size, 0)) if blend is None else blend
        self.hetero, self.wparams, self.floor = False, None, 1.0
        self.n_samples = int(counts.sum())
        parts = chunked.map(_t_fmax, [(chunked.path, self.lum[a:b], self._normals(a, b))
                                      for _, (a, b) in self.parts()])  # fmt: skip
        finite = [f for f in parts if math.isfinite(f)]
        self.fmax = max(finite) if finite else math.inf

    def parts(self):
        """``(chunk number, (a, b))`` of every part, in order."""
        return _parts(self.lum.size, self.chunk, self.ch.part)

    def _normals(self, a, b):
        return None if self.normals is None else self.normals[self.lum[a:b]]

    def evaluate(self, params, mode):
        params, wparams, blend = self.arguments(params)
        client, futures = self.ch.client, {}
        for c, (a, b) in self.parts():
            futures.setdefault(c, []).append(client.submit(
                _t_block_sums, self.ch.path, self.lum[a:b], self._normals(a, b),
                self.lum_w[a:b], params, blend[a:b], self.hetero, wparams, self.floor, self.s,
                mode, pure=False))  # fmt: skip

        def sums():  # chunk by chunk, in order: one chunk's block sums held at a time
            for c in sorted(futures):
                yield _chunk_from_blocks(client.gather(futures.pop(c)), mode)

        return self.reduce(sums(), params, mode)


def _parts(n, chunk, part):
    """``(chunk number, (a, b))``: the chunks of :func:`~lumitexel.kernels.samples.chunks`
    cut into runs of ``part`` lumitexels (a multiple of ``BLOCK``) from each chunk's start."""
    out = []
    for c, (a, b) in enumerate(chunks(n, chunk)):
        out += [(c, (x, min(x + part, b))) for x in range(a, b, part)]
    return out


@dataclass
class Chunked:
    """A lumitexel store and the Dask client whose workers read it.

    Attributes
    ----------
    client : distributed.Client
    path : str
        The ``.zarr`` store; the workers must reach it at this path (a shared file
        system, docs/scale-out.md).
    block : int
        Lumitexels per block task.
    memory_budget : float or None
        MiB a task may use: a cluster refit whose samples exceed it runs as a
        :class:`StoreProblem` (chunk by chunk) instead of one task.
    lm_chunk : int
        Lumitexels per chunk of a :class:`StoreProblem` (``CHUNK``: bit-identical sums).
    progress : callable, optional
    """

    client: object
    path: str
    block: int
    memory_budget: float | None = None
    lm_chunk: int = CHUNK
    progress: Callable[[str], None] | None = None

    def __post_init__(self):
        self.path = str(self.path)
        self.store = open_store(self.path)
        self.ranges = self.store.blocks(self.block)
        self._positions = None
        #: lumitexels per task of a StoreProblem: whole kernel blocks, about one block
        self.part = max(BLOCK, self.block // BLOCK * BLOCK)

    def say(self, msg):
        if self.progress is not None:
            self.progress(msg)

    def map(self, fn, args: list) -> list:
        """``fn(*a)`` for each ``a`` of ``args`` as Dask tasks; the results in order."""
        futures = [self.client.submit(fn, *a, pure=False) for a in args]
        return self.client.gather(futures)

    def _norm(self, normals, a, b):
        return None if normals is None else normals[a:b]

    def per_block(self, fn, normals, *per_lumitexel, extra=()) -> list:
        """``fn(path, a, b, normals[a:b], x[a:b] for x in per_lumitexel, *extra)`` for
        every block, in block order."""
        return self.map(fn, [(self.path, a, b, self._norm(normals, a, b),
                              *(x[a:b] for x in per_lumitexel), *extra)
                             for a, b in self.ranges])  # fmt: skip

    def positions(self) -> LumitexelSet:
        """A set with the stored positions and normals and one dummy sample each (for
        :func:`~lumitexel.projection.initial_bases`, which reads positions only)."""
        if self._positions is None:
            st = self.store
            nrm = st.per_lumitexel("normal")
            n = st.n_lumitexels
            self._positions = LumitexelSet(
                offsets=np.arange(n + 1), position=st.per_lumitexel("position"), normal=nrm,
                light=nrm, view=nrm, reflectance=np.zeros((n, 3), np.float32))  # fmt: skip
        return self._positions

    def rms(self, bases, labels, weights, normals=None) -> float:
        """Plain RMS of the blended predictions (:meth:`SVBRDF.rms_error`), summed per
        block."""
        args = [(self.path, a, b, self._norm(normals, a, b), np.asarray(labels)[a:b], bases,
                 np.asarray(weights)[a:b]) for a, b in self.ranges]  # fmt: skip
        total = sum(self.map(_t_sse, args))
        return math.sqrt(total / (3.0 * self.store.n_samples))

    def fits_budget(self, idx) -> bool:
        """Whether the samples of lumitexels ``idx`` fit one task's memory budget."""
        samples = int(self.store.counts[idx].sum())
        return (
            self.memory_budget is None or samples * BYTES_PER_SAMPLE <= self.memory_budget * 2**20
        )

    def fit(self, idx, init, lobes=1, normals=None, **options) -> FitResult:
        """``fit_brdf(set, idx, lobes=lobes, init=init, **options)``: one task when the
        lumitexels' samples fit the memory budget, else :func:`~lumitexel.fitting.fit_problem`
        over a :class:`StoreProblem` (the same iterations and sums as ``fit_brdf``: the
        same result, covariances included), from the start BRDF of §6.2 summed per chunk
        when ``init`` is None.  Uniform weighting only."""
        idx = np.asarray(idx, dtype=np.int64)
        if options.get("weighting", "uniform") != "uniform":
            raise InputError("cluster.weighting: only 'uniform' with --workers/--scheduler")
        if self.fits_budget(idx):
            nrm = None if normals is None else normals[idx]
            return self.map(_t_fit, [(self.path, idx, nrm, init, lobes, options)])[0]
        opts = {k: v for k, v in options.items() if k not in ("s", "chunk", "weighting")}
        chunk = int(options.get("chunk", self.lm_chunk))
        if init is None:  # the start BRDF of §6.2: initial_brdf's chunk sums, in parts
            cut = _parts(idx.size, chunk, self.part)
            parts = self.map(_t_initial_blocks, [(self.path, idx[a:b], None if normals is None
                                                  else normals[idx[a:b]])
                                                 for _, (a, b) in cut])  # fmt: skip
            per_chunk = [[q for (c, _), q in zip(cut, parts, strict=True) if c == k]
                         for k in range(cut[-1][0] + 1)]  # fmt: skip
            init = initial_from_sums([tuple(np.concatenate(arrays).sum(0) for arrays
                                            in zip(*qs, strict=True)) for qs in per_chunk],
                                     lobes)  # fmt: skip
        prob = StoreProblem(self, idx, options.get("s", 1.0), chunk, normals)
        return fit_problem(prob, init, **opts)

    def highlight(self, normals=None) -> np.ndarray:
        return np.concatenate(self.per_block(_t_highlight, normals))

    def refit(self, idx, init, s, normals=None) -> Lafortune:
        """``fit_brdf(set, idx, init=init, s=s).brdf`` (uniform weighting): one task when
        the lumitexels' samples fit the memory budget, else LM over a
        :class:`StoreProblem` (the same iterations and sums as ``fit_brdf``)."""
        idx = np.asarray(idx, dtype=np.int64)
        if self.fits_budget(idx):
            nrm = None if normals is None else normals[idx]
            return self.map(_t_refit, [(self.path, idx, nrm, init, s)])[0]
        prob = StoreProblem(self, idx, s, self.lm_chunk, normals)
        params = clamp_params(init.to_params()[None], prob.fmax)
        params, *_ = lm_solve(prob, params, 200, 1e-9, 1e-9, [])
        return Lafortune.from_params(params[0])


#: the weighted draw of :func:`lumitexel.clustering.select_lumitexels` from the scores
_select = select_from_scores


class ChunkedOps:
    """The per-lumitexel work of :func:`lumitexel.projection.project_with` and
    :func:`lumitexel.normals.fit_normals_with` over the store of ``ch``, as Dask tasks:
    the methods of :class:`lumitexel.normals.NormalOps` (whose tasks call those on a
    block, or on lumitexels gathered from the store), so that the single-process and the
    chunked run take the same steps.  ``normals`` (n, 3), when given, replace the stored
    ones (normalized where read)."""

    def __init__(self, ch: Chunked, normals=None):
        self.ch, self._nrm = ch, normals
        self.n_lumitexels, self.n_samples = ch.store.n_lumitexels, ch.store.n_samples
        self._scores = None
        self._units = None  # ((labels, bases, s), the clusters' units) of prior_validation

    @property
    def counts(self):
        return self.ch.store.counts

    def normals(self) -> np.ndarray:
        if self._nrm is None:
            return self.ch.store.per_lumitexel("normal")
        return unit_rows(self._nrm)

    def positions(self) -> LumitexelSet:
        return self.ch.positions()

    def one_rms(self, samples: int = ONE_START_SAMPLES, seed: int = 0) -> float:
        """The 1-RMS of the error chain: the steps of ``projection._one_rms`` (a set of more
        than ``2 samples`` samples is fitted first on a highlight-preferring subset of
        about ``samples``, whose BRDF starts the fit of all), the fit of all lumitexels
        chunked (:meth:`Chunked.fit`), the RMS summed per block."""
        one = self.one_brdf(samples, seed)
        n = self.n_lumitexels
        return self.rms([[one]], np.zeros(n, dtype=np.int64), np.ones((n, 1)))

    def one_brdf(self, samples: int = ONE_START_SAMPLES, seed: int = 0) -> Lafortune:
        """One BRDF fitted to all lumitexels (uniform weighting, ``s = 1``)."""
        init = None
        if samples > 0 and self.n_samples > 2 * samples:
            k = max(1, int(samples * self.n_lumitexels / self.n_samples))
            init = self.fit(self.subset(k, seed), None, 1).brdf
        everything = np.arange(self.n_lumitexels, dtype=np.int64)
        return self.fit(everything, init, 1).brdf

    # the clustering's work (lumitexel.clustering.cluster_with)
    def mean_reflectance(self) -> float:
        raise InputError("cluster.weighting: only 'uniform' with --workers/--scheduler")

    def noise_sums(self, labels, brdfs, relative_floor: float) -> np.ndarray:
        """The weighting test's sums (:func:`lumitexel.clustering.noise_model_sums`), per
        block, with the set-wide mean observed value (summed per block first)."""
        values, total = sum(self.ch.per_block(_t_obs_sum, self._nrm))
        mean = total / values if values else 0.0
        labels = np.asarray(labels)
        return sum(self.ch.per_block(_t_noise_sums, self._nrm, labels,
                                     extra=(brdfs, relative_floor, mean)))  # fmt: skip

    def cluster_relative(self, opts, fit_options, progress, start=None) -> Clustering:
        """The clustering with the relative weighting (an explicit one, or
        ``weighting="auto"``'s choice): its per-sample floors use set-wide means, so it is
        not chunked but runs in one task over the whole set (``start``: a warm start,
        :func:`lumitexel.cluster`)."""
        self.ch.say("cluster: weighting relative is not chunked: one task over the whole set")
        return self.ch.map(_t_cluster_whole, [(self.ch.path, self._nrm, opts, start)])[0]

    def subset(self, size: int, seed: int) -> np.ndarray:
        """:func:`~lumitexel.clustering.select_lumitexels` from highlight scores computed
        per block."""
        if self._scores is None:
            self._scores = self.ch.highlight(self._nrm)
        return select_from_scores(self._scores, size, seed)

    def errors(self, idx, brdfs, s, floor) -> np.ndarray:
        """Eq. 6 errors of lumitexels ``idx`` under ``brdfs``: per block when ``idx`` is
        every lumitexel (the growth phase), else in one task on the gathered lumitexels."""
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size == self.n_lumitexels:  # sorted and unique: every lumitexel, in order
            return np.concatenate(self.ch.per_block(_t_errors, self._nrm, extra=(brdfs, s, floor)))
        nrm = None if self._nrm is None else self._nrm[idx]
        return self.ch.map(_t_take_errors, [(self.ch.path, idx, nrm, brdfs, s, floor)])[0]

    def fit(self, idx, init, lobes, **options) -> FitResult:
        return self.ch.fit(idx, init, lobes, self._nrm, **options)

    def split_phase(self, run, sub, lobes, target, opts):
        """The splitting on the subset ``sub``, in one task on the lumitexels gathered
        from the store; its history and messages join ``run``'s."""
        nrm = None if self._nrm is None else self._nrm[sub]
        args = (self.ch.path, sub, nrm, run.settings(), lobes, target, opts)
        labels, fits, history, messages = self.ch.map(_t_split, [args])[0]
        run.history.extend(history)
        for msg in messages:
            run.say(msg)
        return labels, fits

    def cluster_rms(self, clustering: Clustering) -> float:
        n = self.n_lumitexels
        return self.rms([[b] for b in clustering.brdfs], clustering.labels, np.ones((n, 1)))

    def rms(self, bases, labels, weights) -> float:
        return self.ch.rms(bases, labels, weights, self._nrm)

    def weights(self, labels, bases, basis_size, s, brdfs=None):
        ch = self.ch
        args = [(ch.path, a, b, ch._norm(self._nrm, a, b), labels[a:b], bases, basis_size, s,
                 brdfs) for a, b in ch.ranges]  # fmt: skip
        parts = ch.map(_t_project, args)
        weights = np.concatenate([p[0] for p in parts])
        fallback = {k: sum(p[1][k] for p in parts) for k in parts[0][1]}
        return weights, fallback

    def select(self, idx, size, seed) -> np.ndarray:
        if self._scores is None:
            self._scores = self.ch.highlight(self._nrm)
        return select_from_scores(self._scores[idx], size, seed)

    # the cluster prior (projection._smoothing): block-local but for the units and sums
    def _block_args(self, labels, *extra):
        ch = self.ch
        return [(ch.path, a, b, ch._norm(self._nrm, a, b), labels[a:b], *extra)
                for a, b in ch.ranges]  # fmt: skip

    def prior_validation(self, labels, bases, priors, cands, opts):
        """:meth:`lumitexel.projection.SetOps.prior_validation` over the store: the held-out
        images drawn from the blocks' image ids as ``split_samples`` draws them, per block
        its split's training traces (the clusters' units: their median on the client),
        then per block every candidate's held-out errors (summed on the client in block
        order)."""
        if any(a > 0.0 for a, _, _ in cands):
            raise InputError("project.smoothness: only 0 with --workers/--scheduler (the "
                             "coupled weights need neighbours across blocks)")  # fmt: skip
        key = (labels, bases, opts.s)
        ch, labels = self.ch, np.asarray(labels)
        images = ch.map(_t_images, [(ch.path, a, b) for a, b in ch.ranges])
        if any(x is None for x in images):
            raise InputError("split_samples: the lumitexel set has no per-sample image ids")
        held = heldout_images(np.unique(np.concatenate(images)), opts.validation_fraction,
                              opts.seed)  # fmt: skip
        parts = ch.map(_t_prior_train, self._block_args(labels, bases, opts.s, held))
        train_samples, val_samples, unpredictable = (sum(p[2][i] for p in parts)
                                                     for i in range(3))  # fmt: skip
        if val_samples == 0:
            raise InputError("split_samples: no held-out sample belongs to a training lumitexel")
        lab_tr = np.concatenate(
            [labels[a:b][p[0]] for (a, b), p in zip(ch.ranges, parts, strict=True)]
        )
        scales = cluster_scales(np.concatenate([p[1] for p in parts]), lab_tr, len(bases))
        # the units of the refit on all samples (prior_refit with the same labels and bases)
        full = cluster_scales(np.concatenate([p[3] for p in parts]), labels, len(bases))
        self._units = (key, full)
        sse = np.zeros(len(cands))
        for part in ch.map(_t_prior_sse, self._block_args(labels, bases, held, priors, cands,
                                                          scales, opts)):  # fmt: skip
            sse += part  # in block order
        summary = {"heldout_images": [int(i) for i in held], "train_samples": train_samples,
                   "validation_samples": val_samples,
                   "unpredictable_samples": unpredictable}  # fmt: skip
        return sse, val_samples, summary

    def prior_refit(self, labels, bases, start, lam, mu, kind, priors, opts):
        """:meth:`lumitexel.projection.SetOps.prior_refit` over the store (no coupling): the
        clusters' units from the lumitexels' traces (read by :meth:`prior_validation` for
        the same labels and bases, else per block; their median on the client), then per
        block the regularized weights; ``mu = 0`` keeps ``start``."""
        if lam > 0.0:
            raise InputError("project.smoothness: only 0 with --workers/--scheduler (the "
                             "coupled weights need neighbours across blocks)")  # fmt: skip
        units, self._units = self._units, None
        start = np.asarray(start)
        if mu <= 0.0:
            return start.copy()
        if units is not None and units[0][0] is labels and units[0][1] is bases \
                and units[0][2] == opts.s:  # fmt: skip
            scales = units[1]
        else:
            traces = self.ch.map(_t_prior_traces, self._block_args(np.asarray(labels), bases,
                                                                   opts.s))  # fmt: skip
            scales = cluster_scales(np.concatenate(traces), np.asarray(labels), len(bases))
        ch, labels = self.ch, np.asarray(labels)
        args = [(*x, start[a:b], mu, kind, priors, scales, opts)
                for x, (a, b) in zip(self._block_args(labels, bases), ch.ranges,
                                     strict=True)]  # fmt: skip
        return np.concatenate(ch.map(_t_prior_refit, args))

    def incidence_validation(self, jobs, cands, opts):
        """:meth:`lumitexel.projection.SetOps.incidence_validation` over the store: the
        held-out images drawn from the blocks' image ids as ``split_samples`` draws them,
        then one task per job on its lumitexels gathered from the store."""
        ch = self.ch
        images = ch.map(_t_images, [(ch.path, a, b) for a, b in ch.ranges])
        if any(x is None for x in images):
            raise InputError("split_samples: the lumitexel set has no per-sample image ids")
        held = heldout_images(np.unique(np.concatenate(images)), opts.validation_fraction,
                              opts.seed)  # fmt: skip
        nrm = self._nrm
        args = [(ch.path, idx, None if nrm is None else nrm[idx], start, held, cands, opts)
                for idx, start in jobs]  # fmt: skip
        rows = ch.map(_t_incidence, args)
        sse = np.array([r[0] for r in rows]).reshape(len(jobs), len(cands))
        summary = {"heldout_images": [int(i) for i in held],
                   "validation_samples": int(sum(r[1] for r in rows))}  # fmt: skip
        return sse, summary["validation_samples"], summary

    def pfa(self, jobs, s, max_iter, active=False, step="fixed", shape="channel",
            incidence=0.0) -> list:  # fmt: skip
        nrm = self._nrm
        args = [(self.ch.path, idx, None if nrm is None else nrm[idx], start, s, max_iter,
                 active, step, shape, incidence) for idx, start in jobs]  # fmt: skip
        return self.ch.map(_t_pfa, args)  # one task per cluster, in parallel

    def photometric(self, which, check_faces):
        parts = self.ch.per_block(_t_photometric, self._nrm, extra=(which, check_faces))
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def normal_fit(self, svbrdf, opts, starts=None, sample_weights=None):
        """Per block :func:`lumitexel.normals.normal_fit`; ``sample_weights``: (S,) or
        the path of a per-sample Zarr array (the robust rounds' weights,
        :class:`ChunkedRobust`), read per block by the tasks."""
        if self._nrm is not None:
            raise InputError("normal_fit: the chunked fit starts from the stored normals")
        ch, labels, off = self.ch, svbrdf.labels, self.ch.store.offsets
        if sample_weights is not None and not isinstance(sample_weights, (str, Path)):
            sample_weights = np.asarray(sample_weights, dtype=np.float64)
            if sample_weights.shape != (self.n_samples,):
                raise InputError(f"sample_weights must be ({self.n_samples},)")

        def sw(a, b):
            if sample_weights is None or isinstance(sample_weights, (str, Path)):
                return None if sample_weights is None else str(sample_weights)
            return sample_weights[int(off[a]) : int(off[b])]

        parts = ch.map(_t_normal_fit, [(ch.path, a, b, labels[a:b], svbrdf.bases,
                                        svbrdf.weights[a:b],
                                        None if starts is None else starts[a:b], opts,
                                        sw(a, b))
                                       for a, b in ch.ranges])  # fmt: skip
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def with_normals(self, normals) -> ChunkedOps:
        return ChunkedOps(self.ch, np.asarray(normals, dtype=np.float64))

    def cluster(self, params: dict) -> Clustering:
        return cluster_chunked(self.ch, normals=self._nrm, **params)

    def refit(self, idx, init, s, weighting="uniform"):
        if weighting != "uniform":
            raise InputError("normal_fit.refit_weighting: only 'uniform' with "
                             "--workers/--scheduler")  # fmt: skip
        return self.ch.refit(idx, init, s, self._nrm)

    def project(self, clustering: Clustering, options: dict, start_bases=None) -> SVBRDF:
        return project_chunked(self.ch, clustering, normals=self._nrm, start_bases=start_bases,
                               **options)  # fmt: skip

    def subset_f_rms(self, sub, rush, svbrdf, cp, proj):
        if self._nrm is not None:
            raise InputError("the auto test runs under the stored normals")
        own = SVBRDF(svbrdf.labels, svbrdf.bases, svbrdf.weights)
        return self.ch.map(_t_subset_f_rms, [(self.ch.path, sub, rush, own, cp, proj)])[0]


def project_chunked(
    ch: Chunked,
    clustering: Clustering,
    options: ProjectOptions | None = None,
    normals=None,
    start_bases: list | None = None,
    **overrides,
) -> SVBRDF:
    """:func:`lumitexel.project` over the store of ``ch``: the steps of
    :func:`lumitexel.projection.project_with` with :class:`ChunkedOps`; ``normals``
    (n, 3), when given, replace the stored ones."""
    opts = ProjectOptions.resolve(options, overrides, where="project")
    if opts.smoothness != "0":
        raise InputError("project.smoothness: only 0 with --workers/--scheduler (the coupled "
                         "weights need neighbours across blocks)")  # fmt: skip
    labels = np.asarray(clustering.labels)
    n = ch.store.n_lumitexels
    if labels.shape != (n,):
        raise InputError(f"clustering has {labels.size} labels, the store {n} lumitexels")
    ops = ChunkedOps(ch, None if normals is None else np.asarray(normals, dtype=np.float64))
    return project_with(ops, clustering, opts, ch.say, start_bases)


def cluster_chunked(
    ch: Chunked,
    options: ClusterOptions | None = None,
    normals=None,
    start=None,
    **overrides,
) -> Clustering:
    """:func:`lumitexel.cluster` over the store of ``ch``: the steps of
    :func:`lumitexel.clustering.cluster_with` with :class:`ChunkedOps` (the splitting on
    its subset in one task, the growth phase's assignments per block, its refits over
    all lumitexels as chunked LM); ``normals`` (n, 3), when given, replace the stored
    ones; ``start``: a warm start (:func:`lumitexel.cluster`)."""
    opts = ClusterOptions.resolve(options, overrides, where="cluster")
    ops = ChunkedOps(ch, None if normals is None else np.asarray(normals, dtype=np.float64))
    if opts.weighting == "relative":  # set-wide floors: one task (ChunkedOps.cluster_relative)
        return ops.cluster_relative(opts, None, ch.say, start)
    return cluster_with(ops, opts, None, ch.say, start=start)


def _t_stage_sums(path, a, b, labels, bases, weights, normals):
    """:func:`lumitexel.heldout.stage_sums` of lumitexels ``a:b`` of a store."""
    return stage_sums(_block(path, a, b, None), labels, bases, weights, normals)


class ChunkedSplit:
    """The work of :func:`lumitexel.heldout.heldout_with` on the split of the store of
    ``ch`` that :func:`lumitexel.validation.split_samples` makes in memory (the same
    held-out images, the same training and held-out sets), written block by block into
    two stores under ``directory`` (the client holds one block at a time); the stages
    run chunked over the training store (:func:`cluster_chunked`,
    :func:`project_chunked`, :func:`fit_normals_robust_chunked`, the one-BRDF fit of
    :meth:`ChunkedOps.one_brdf`) and the measures are sums over blocks."""

    def __init__(self, ch: Chunked, fraction: float, seed: int, directory):
        st, directory = ch.store, Path(directory)
        if "image" not in st.names:
            raise InputError("split_samples: the lumitexel set has no per-sample image ids")
        ranges = st.blocks(ch.block)
        images = np.unique(np.concatenate([
            np.unique(np.asarray(st.arrays["image"][int(st.offsets[a]):int(st.offsets[b])]))
            for a, b in ranges]))  # fmt: skip
        self.held = heldout_images(images, fraction, seed)
        directory.mkdir(parents=True, exist_ok=True)
        names = [k for k in st.names if k != "offsets"]
        n, s = st.n_lumitexels, st.n_samples
        train = SetAppender(directory / "train.zarr", names, n, s, st.block)
        val = SetAppender(directory / "validation.zarr", names, n, s, st.block)
        rows, base, unpredictable, train_samples = [], 0, 0, 0
        for a, b in ranges:  # split_samples, block by block
            blk = st.read(a, b)
            val_mask = np.isin(blk.image, self.held)
            train_mask = ~val_mask
            if not train_mask.any():
                unpredictable += int(val_mask.sum())
                continue
            tr_blk, tkeep = blk.select_samples(train_mask)
            has_train = np.zeros(b - a, dtype=bool)
            has_train[tkeep] = True
            predictable = val_mask & has_train[blk.sample_lumitexel()]
            unpredictable += int(val_mask.sum() - predictable.sum())
            if predictable.any():
                val_blk, vkeep = blk.select_samples(predictable)
                position = np.full(b - a, -1, dtype=np.int64)
                position[tkeep] = base + np.arange(tkeep.size)
                rows.append(position[vkeep])
                val.add(val_blk)
            train.add(tr_blk)
            base += tkeep.size
            train_samples += int(train_mask.sum())
        if val.n == 0:
            raise InputError("split_samples: no held-out sample belongs to a training lumitexel")
        self.directory = directory
        self.plain = None  # the last robust normal fit's plain first step
        self.train = Chunked(ch.client, train.close(), ch.block, ch.memory_budget, ch.lm_chunk)
        self.validation = open_store(val.close())
        self.rows = np.concatenate(rows)
        self.n_train = self.train.store.n_lumitexels
        self._summary = {
            "heldout_images": [int(i) for i in self.held],
            "train_samples": train_samples,
            "validation_samples": int(self.validation.n_samples),
            "unpredictable_samples": unpredictable,
        }

    def summary(self) -> dict:
        return dict(self._summary)

    def one_brdf(self) -> Lafortune:
        return ChunkedOps(self.train).one_brdf(ONE_START_SAMPLES, 0)

    def cluster(self, options) -> Clustering:
        return cluster_chunked(self.train, options)

    def project(self, clustering, options) -> SVBRDF:
        return project_chunked(self.train, clustering, options)

    def fit_normals(self, svbrdf, options, clustering) -> SVBRDF:
        # as SplitOps: the normals stage's fit, robust outer loop included when the options
        # ask for it (chunked, its scratch under the split's directory); its first step,
        # the plain fit, is kept for the NF0 stage
        sv, info = fit_normals_robust_chunked(self.train, svbrdf, options,
                                              clustering=clustering,
                                              directory=self.directory / "robust")  # fmt: skip
        self.plain = info.get("plain")
        return sv

    def plain_normals(self):
        """The plain normal fit of the last :meth:`fit_normals` that ran the robust loss
        (its step 1), else None."""
        return self.plain

    def _sums(self, path, ranges, labels, bases, weights, normals):
        args = [(path, a, b, labels[a:b], bases, weights[a:b],
                 None if normals is None else normals[a:b]) for a, b in ranges]  # fmt: skip
        total = np.zeros(5)
        for part in self.train.map(_t_stage_sums, args):  # in block order
            total += part
        return total

    def measure(self, labels, bases, weights, normals=None):
        """``(train sums, held-out sums)`` of :func:`lumitexel.heldout.stage_sums`, per
        block of the two stores."""
        labels, weights, rows = np.asarray(labels), np.asarray(weights), self.rows
        tr = self._sums(self.train.path, self.train.ranges, labels, bases, weights, normals)
        val = self._sums(str(self.validation.path), self.validation.blocks(self.train.block),
                         labels[rows], bases, weights[rows],
                         None if normals is None else np.asarray(normals)[rows])  # fmt: skip
        return tr, val


def heldout_chunked(ch: Chunked, cluster_options=None, project_options=None,
                    normal_options=None, *, normals: bool = True, fraction: float = 0.2,
                    seed: int = 0, directory, progress=None) -> dict:  # fmt: skip
    """:func:`lumitexel.heldout.heldout_chain` over the store of ``ch``: the split
    written into stores under ``directory`` (removed afterwards) and the steps of
    :func:`lumitexel.heldout.heldout_with` with :class:`ChunkedSplit`."""
    t0 = time.perf_counter()
    directory = Path(directory)
    try:
        ops = ChunkedSplit(ch, fraction, seed, directory)
        return heldout_with(ops, cluster_options, project_options, normal_options,
                            normals=normals, fraction=fraction, seed=seed, progress=progress,
                            t0=t0)  # fmt: skip
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def _refuse_normal_options(opts: NormalOptions):
    if opts.weighting != "uniform":
        raise InputError("normal_fit.weighting: only 'uniform' with --workers/--scheduler")
    if opts.refit_weighting != "uniform":
        raise InputError("normal_fit.refit_weighting: only 'uniform' with --workers/--scheduler")
    if opts.robust_shadows:
        raise InputError("normal_fit.robust_shadows: not with --workers/--scheduler (the "
                         "height field is integrated over the whole image)")  # fmt: skip
    if opts.final_pass:
        raise InputError("normal_fit.final_pass: not with --workers/--scheduler (the pass "
                         "over every lumitexel runs in memory)")  # fmt: skip


def fit_normals_chunked(
    ch: Chunked,
    svbrdf: SVBRDF,
    options: NormalOptions | None = None,
    *,
    clustering: dict | None = None,
    sample_weights=None,
    **overrides,
) -> SVBRDF:
    """:func:`lumitexel.fit_normals` over the store of ``ch``: the rounds of
    :func:`lumitexel.normals.fit_normals_with` with :class:`ChunkedOps` (as
    ``fit_normals``, without the robust loop: :func:`fit_normals_robust_chunked`).
    ``sample_weights``: (S,) per-sample weights of the normal fits, or the path of a
    per-sample Zarr array the tasks read per block."""
    opts = NormalOptions.resolve(options, overrides, where="fit_normals")
    _refuse_normal_options(opts)
    return fit_normals_with(ChunkedOps(ch), svbrdf, opts, starts=opts.starts,
                            clustering=clustering, progress=ch.say,
                            sample_weights=sample_weights)  # fmt: skip


class ChunkedRobust:
    """The work of :func:`lumitexel.robust.fit_normals_robust_with` over the store of
    ``ch`` (the methods of :class:`lumitexel.robust.RobustOps`), in the scratch
    ``directory`` (reached by the workers, as the store):

    - the relative residuals per block against the current fit (``residuals/<a>.npy``,
      one task a block);
    - their MAD scale exactly (:func:`lumitexel.robust.mad_scale_of_blocks`: per-block
      histograms of the order keys, then the few bracketing values gathered; the passes
      read the residual files);
    - the keep mask, the kept samples under the round's start normals and their weights
      per block (:func:`lumitexel.robust.keep_samples`), written in block order by the
      client (a bounded number of blocks in flight) into a store ``kept<i>.zarr`` and the
      per-sample weights beside it (``weights<i>.zarr``, read per block by the normal
      fit's tasks);
    - the stages on the kept samples: :func:`cluster_chunked`, :func:`project_chunked`,
      :func:`fit_normals_chunked` over that store.
    """

    def __init__(self, ch: Chunked, directory):
        self.ch, self.dir = ch, Path(directory)
        self._files = None
        self._round = 0

    @property
    def counts(self) -> np.ndarray:
        return self.ch.store.counts

    def single_view(self) -> bool:
        """Every sample viewed along ``(0, 0, -1)`` (the choice of ``robust_clustering``
        ``"auto"``; ``robust_shadows`` is refused before, fit_normals_robust_chunked)."""
        return all(self.ch.per_block(_t_single_view, None))

    def fit_normals(self, svbrdf, opts, clustering, progress, sample_weights=None) -> SVBRDF:
        return fit_normals_chunked(self.ch, svbrdf, opts, clustering=clustering,
                                   sample_weights=sample_weights)  # fmt: skip

    def cluster(self, params: dict, start=None) -> Clustering:
        return cluster_chunked(self.ch, start=start, **params)

    def project(self, clustering, options: dict) -> SVBRDF:
        return project_chunked(self.ch, clustering, **options)

    def fit_tint(self, svbrdf, tint, robust, fraction, seed, say) -> SVBRDF:
        """The fit's per-lumitexel tint (:func:`lumitexel.robust.fit_tint`): the choice
        on the drawn lumitexels read from the store on the client, the chosen tint solved
        per block on the workers (bit for bit the in-memory fit's)."""
        ch = self.ch

        def solve(args):
            return ch.map(_t_tint, [(ch.path, a, b, lab, wt, nm, svbrdf.bases, *rest)
                                    for a, b, lab, wt, nm, *rest in args])  # fmt: skip

        return fit_tint_with(ch.store.n_lumitexels, ch.store.take, None, ch.ranges, svbrdf,
                             tint, robust, fraction, seed, say, solve)  # fmt: skip

    def residual_scale(self, svbrdf: SVBRDF) -> float:
        ch = self.ch
        rdir = self.dir / "residuals"
        rdir.mkdir(parents=True, exist_ok=True)
        nrm = svbrdf.normals
        self._files = files = [str(rdir / f"{a}.npy") for a, _ in ch.ranges]
        total = ch.store.n_samples
        queries = first_queries(total)
        first = ch.map(_t_residuals, [(ch.path, a, b, svbrdf.labels[a:b], svbrdf.bases,
                                       svbrdf.weights[a:b], None if nrm is None else nrm[a:b],
                                       str(rdir / f"{a}.npy"), queries)
                                      for a, b in ch.ranges])  # fmt: skip

        def each(center, queries):
            return ch.map(_t_rank_pass, [(f, center, queries) for f in files])

        return mad_scale_of_blocks(each, total, first=first)

    def _stream(self, fn, args):
        """``fn(*a)`` for each ``a`` of ``args`` as tasks, the results in order, at most
        twice the workers' threads in flight (the client takes one result at a time)."""
        client = self.ch.client
        ahead = max(2, 2 * sum(client.nthreads().values()))
        pending = deque()
        todo = iter(args)
        for a in todo:
            pending.append(client.submit(fn, *a, pure=False))
            if len(pending) >= ahead:
                break
        while pending:
            fut = pending.popleft()
            result = fut.result()
            fut.release()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append(client.submit(fn, *nxt, pure=False))
            yield result

    def keep(self, svbrdf, robust, sigma, min_keep, restart, shadows) -> Kept:
        if shadows:
            raise InputError("normal_fit.robust_shadows: not with --workers/--scheduler")
        ch, st = self.ch, self.ch.store
        self._round += 1
        for old in self.dir.glob("kept*.zarr"):  # the previous round's (its fit is done)
            shutil.rmtree(old, ignore_errors=True)
        for old in self.dir.glob("weights*.zarr"):
            shutil.rmtree(old, ignore_errors=True)
        kpath = self.dir / f"kept{self._round}.zarr"
        wpath = self.dir / f"weights{self._round}.zarr"
        n, total = st.n_lumitexels, st.n_samples
        names = [k for k in st.names if k != "offsets"]
        out = SetAppender(kpath, names, n, total, st.block)
        chunk = int(max(1, min(total, round(st.block * total / max(n, 1)))))
        warr = _zarr().create_array(str(wpath), shape=(total,), chunks=(chunk,),
                                    dtype=np.float64, overwrite=True)  # fmt: skip
        nrm = svbrdf.normals
        args = [(ch.path, a, b, f, robust, sigma, min_keep, restart,
                 None if nrm is None else nrm[a:b])
                for (a, b), f in zip(ch.ranges, self._files, strict=True)]  # fmt: skip
        kept = np.zeros(n)
        at, w_sum = 0, 0.0
        for (a, b), (sub, w_kept, k) in zip(ch.ranges, self._stream(_t_keep, args),
                                            strict=True):  # fmt: skip
            out.add(sub)
            warr[at : at + w_kept.size] = np.maximum(w_kept, LEAVE_OUT)
            at += w_kept.size
            w_sum += float(w_kept.sum())
            kept[a:b] = k
        out.close()
        warr.resize((at,))
        sub = Chunked(ch.client, kpath, ch.block, ch.memory_budget, ch.lm_chunk, ch.progress)
        return Kept(ChunkedRobust(sub, self.dir), str(wpath), kept,
                    float(1.0 - at / total), w_sum / at)  # fmt: skip


def fit_normals_robust_chunked(
    ch: Chunked,
    svbrdf: SVBRDF,
    options: NormalOptions | None = None,
    *,
    clustering: dict | None = None,
    directory=None,
    progress=None,
    restart: str = "fitted",
    min_keep: int = 6,
    **overrides,
) -> tuple[SVBRDF, dict]:
    """:func:`lumitexel.robust.fit_normals_robust` over the store of ``ch``: the steps of
    :func:`lumitexel.robust.fit_normals_robust_with` with :class:`ChunkedRobust` (the
    plain fit, then per round the residuals, the exact MAD scale, the kept samples
    written block by block into a store and the chunked stages on it).  ``directory``:
    the scratch of the rounds (default ``<store>.robust`` beside the store; the workers
    must reach it), created empty and removed afterwards.  Returns ``(svbrdf, info)``
    as ``fit_normals_robust``: the same fit, bit for bit, and the same ``info`` but for
    ``mean_weight`` (a mean of block sums, 1e-12 relative)."""
    opts = NormalOptions.resolve(options, overrides, where="fit_normals_robust")
    _refuse_normal_options(opts)
    path = Path(ch.path)
    directory = path.with_name(path.name + ".robust") if directory is None else Path(directory)
    shutil.rmtree(directory, ignore_errors=True)
    try:
        return fit_normals_robust_with(ChunkedRobust(ch, directory), svbrdf, opts,
                                       clustering=clustering, progress=progress or ch.say,
                                       restart=restart, min_keep=min_keep)  # fmt: skip
    finally:
        shutil.rmtree(directory, ignore_errors=True)
