"""End to end: capture -> lumitexels -> clusters -> SVBRDF -> normals -> model -> report.

``reconstruct(capture, work_dir, config)`` runs the stages of the paper in order, each
into its own directory of ``work_dir``:

=========  ======================================  =====================================
stage      what (paper)                            output
=========  ======================================  =====================================
calibrate  raw fields -> calibrated capture (§4)   ``calibrate/capture.json`` (only when
                                                   the capture has raw fields)
refine     fitted normals -> a displaced,          ``refine/mesh.obj`` (only with
           subdivided mesh (docs/refine.md)        ``refine_rounds`` > 0)
resample   images -> lumitexels (§5)               ``resample/lumitexels.npz``, atlas,
                                                   ``summary.json``
cluster    split-recluster-fit (§7)                ``cluster/clusters.json``, labels
project    basis BRDFs, NNLS, PFA (§8)             ``project/svbrdf.json``, weights
normals    normal fit, refit, re-project (§9)      ``normals/svbrdf.json``, normals
heldout    the same fit without some views         ``heldout/heldout.json``: every stage's
           (lights); every stage measured on them  error on them (``--no-heldout``: off)
model      textures over the atlas (§10)           ``model/`` (docs/model-format.md)
report     error chain, figures (§11)              ``report/``; ``report.html`` and
                                                   ``summary.json`` in ``work_dir``
=========  ======================================  =====================================

Resumability.  A stage is computed in ``work_dir/.<stage>.partial`` and renamed into
place when complete, together with ``manifest.json`` (its key, inputs' hashes,
parameters, software version, seconds, peak memory).  The key hashes the stage's
parameters, its input files (the capture's documents and images for the first stage)
and the keys of the stages it reads, so a rerun skips every stage whose key is
unchanged and redoes everything downstream of a change.  A run killed at any point
leaves at most a ``.partial`` directory, which the next run discards.  ``force`` redoes
a stage and all that follow.

Options.  :class:`ReconstructConfig` is composed of the stages' dataclasses
(:mod:`lumitexel.options`); each stage's parameters (``config.cluster.asdict()``, ...)
are what it passes to its library function, records in its manifest and hashes into its
key.  The effective configuration is written to ``work_dir/config.json``.

Concurrency.  A run holds ``work_dir/.lock`` (its process id, created atomically) from
start to end; a second run into the same directory is refused while the first is alive,
and the lock of a run that died (killed) is taken over, with a note in the log.

Progress.  :func:`plan` lists the stages a run will go through; every message goes to
``work_dir/reconstruct.log`` and to the ``progress`` callback as an :class:`Event` (a
``str`` with the stage, the kind -- start, done, skipped, message, finished -- and the
stage's place in the plan).
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import shutil
import signal
import time
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from ._version import __version__
from .calibrate import calibrate_capture
from .capture import load_capture
from .clustering import Clustering, cluster
from .errors import InputError
from .files import atomic_write, read_json, replace_dir, save_npy, write_json
from .geometry import atlas_uvs, load_mesh, read_obj, write_obj
from .heldout import STAGE_NAMES, cluster_svbrdf, heldout_chain, select_stage
from .lumitexels import LumitexelSet
from .model import build_model
from .normals import fit_normals, normal_filter_setting
from .options import (
    STAGES,
    PhotometricReadOptions,
    ReconstructConfig,
    ScaleOutOptions,
    load_config,
)
from .photometric import (
    load_photometric_stereo,
    photometric_capture,
    photometric_lumitexels,
    photometric_mesh,
)
from .projection import SVBRDF, project
from .refine import (
    MIN_COHERENCE,
    MIN_COHERENCE_PAIRS,
    coherence,
    refine_mesh,
    subdivision_levels,
    texel_spacing,
)
from .report import write_report
from .resample import resample, write_resampled
from .robust import fit_normals_robust
from .store import open_store, write_store

__all__ = ["STAGES", "Event", "ReconstructConfig", "load_config", "plan", "reconstruct"]


# --------------------------------------------------------------------------- hashing
def _hash_file(path: Path, h) -> None:
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)


def _capture_hash(capture_path: Path) -> str:
    """Hash of capture.json and every file it references (mesh, images, masks, raw)."""
    doc = capture_path / "capture.json" if capture_path.is_dir() else capture_path
    root = doc.parent
    h = hashlib.sha256()
    _hash_file(doc, h)
    obj = read_json(doc)
    refs = set()

    def walk(x):
        if isinstance(x, dict):
            for v in x.values():
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
        elif isinstance(x, str) and (root / x).is_file():
            refs.add(x)

    walk(obj)
    for r in sorted(refs):
        h.update(r.encode())
        _hash_file(root / r, h)
    return h.hexdigest()


def _photometric_hash(path: Path) -> str:
    """Hash of a photometric-stereo data set: its index file(s) and every image."""
    h = hashlib.sha256()
    if path.is_dir():
        root, files = path, sorted(p for p in path.rglob("*") if p.is_file())
    else:
        root, obj_dir = path.parent, path.with_suffix("")
        files = [path, *(sorted(p for p in obj_dir.rglob("*") if p.is_file())
                         if obj_dir.is_dir() else [])]  # fmt: skip
        if (root / "lights.txt").is_file():
            files.append(root / "lights.txt")
    for f in files:
        h.update(str(f.relative_to(root)).encode())
        _hash_file(f, h)
    return h.hexdigest()


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


# ---------------------------------------------------------------------------- stages
class Event(str):
    """A progress message with its place in the run.

    An ``Event`` is the message itself (a ``str``: a ``Callable[[str], None]`` progress
    callback takes it as it is), with ``stage`` (the stage it belongs to, or None),
    ``kind`` (``"start"``, ``"done"``, ``"skipped"``, ``"message"`` or ``"finished"``),
    ``index`` (1-based place of ``stage`` in the :func:`plan`; 0 outside a stage) and
    ``total`` (stages in the plan).
    """

    KINDS = ("start", "done", "skipped", "message", "finished")

    def __new__(cls, message: str, stage: str | None = None, kind: str = "message",
                index: int = 0, total: int = 0):  # fmt: skip
        if kind not in cls.KINDS:
            raise ValueError(f"kind must be one of {cls.KINDS}, got {kind!r}")
        ev = super().__new__(cls, message)
        ev.stage, ev.kind, ev.index, ev.total = stage, kind, index, total
        return ev

    @property
    def message(self) -> str:
        return str(self)

    def __repr__(self) -> str:
        return (f"Event({str(self)!r}, stage={self.stage!r}, kind={self.kind!r}, "
                f"index={self.index}, total={self.total})")  # fmt: skip


class _Runner:
    def __init__(self, work: Path, force: str | None, emit: Callable[[Event], None],
                 stages: list[str]):  # fmt: skip
        self.work = work
        self.force_from = STAGES.index(force) if force else len(STAGES)
        self.emit = emit
        self.stages = stages
        self.current = None
        self.manifests = {}

    def event(self, kind: str, msg: str, stage: str | None = None) -> None:
        index = self.stages.index(stage) + 1 if stage in self.stages else 0
        if kind == "finished":
            index = len(self.stages)
        self.emit(Event(msg, stage, kind, index, len(self.stages)))

    def say(self, msg: str) -> None:
        """A message of the stage running now (the stage functions' ``progress``)."""
        self.event("message", str(msg), self.current)

    def run(self, name: str, key: str, params: dict, inputs: dict, fn) -> Path:
        final = self.work / name
        man_path = final / "manifest.json"
        forced = STAGES.index(name) >= self.force_from
        if not forced and man_path.is_file():
            try:
                man = read_json(man_path)
            except InputError:
                man = {}
            if man.get("key") == key:
                self.manifests[name] = man
                self.event("skipped", f"{name}: up to date, skipped", name)
                return final
        partial = self.work / f".{name}.partial"
        if partial.exists():
            shutil.rmtree(partial)
        partial.mkdir(parents=True)
        self.event("start", f"{name}: running", name)
        self.current = name
        t0 = time.perf_counter()
        try:
            summary = fn(partial) or {}
        finally:
            self.current = None
        _test_kill("during", name)
        man = {
            "stage": name,
            "key": key,
            "software": f"lumitexel {__version__}",
            "parameters": params,
            "inputs": inputs,
            "seconds": round(time.perf_counter() - t0, 3),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "summary": summary,
        }
        write_json(partial / "manifest.json", man, default=str)
        replace_dir(partial, final, old=self.work / f".{name}.old")
        self.manifests[name] = man
        line = ", ".join(f"{k} {v}" for k, v in summary.items() if not isinstance(v, dict | list))
        self.event("done", f"{name}: done in {man['seconds']:.1f} s" + (f" ({line})" if line
                   else ""), name)  # fmt: skip
        _test_kill("after", name)
        return final


def _test_kill(when: str, stage: str) -> None:
    """Testing hook: ``LUMITEXEL_KILL_AFTER`` / ``LUMITEXEL_KILL_DURING`` = a stage name
    make the process SIGKILL itself after that stage is committed / before it is."""
    if os.environ.get(f"LUMITEXEL_KILL_{when.upper()}") == stage:
        os.kill(os.getpid(), signal.SIGKILL)


def _capture_doc(capture) -> tuple[Path, bool]:
    """The capture document (or photometric-stereo data set) and whether it is one."""
    capture = Path(capture)
    doc = capture / "capture.json" if capture.is_dir() else capture
    ps_dir = capture.is_dir() and (capture / "light_directions.txt").is_file()
    photometric = (capture.is_file() and capture.suffix == ".txt") or (ps_dir and not doc.is_file())
    if photometric:
        return capture, True
    if not doc.is_file() or doc.suffix != ".json":
        raise InputError(f"{doc}: capture document (capture.json) not found")
    return doc, False


def _needs_calibration(doc: Path, photometric: bool) -> list[str]:
    return [] if photometric else load_capture(doc, allow_uncalibrated=True).needs_calibration


def _plan(config: ReconstructConfig, calibrate: bool, photometric: bool = False) -> list[str]:
    skip = {"calibrate"} if not calibrate else set()
    if photometric or config.refine.rounds == 0 or config.resample.sampling != "texels":
        skip.add("refine")
    if not config.normals:
        skip.add("normals")
    if not config.heldout_chain.enabled:
        skip.add("heldout")
    return [s for s in STAGES if s not in skip]


def plan(capture, config: ReconstructConfig | None = None) -> list[str]:
    """The stages :func:`reconstruct` runs (skipped as up to date or not) for ``capture``
    and ``config``, in order: ``calibrate`` only for a capture with raw fields, ``refine``
    only with ``refine_rounds > 0`` on a multi-view capture, ``normals`` only with
    ``config.normals``."""
    doc, photometric = _capture_doc(capture)
    return _plan(
        config or ReconstructConfig(), bool(_needs_calibration(doc, photometric)), photometric
    )


def reconstruct(
    capture,
    work_dir,
    config: ReconstructConfig | None = None,
    *,
    force: str | None = None,
    progress: Callable[[str], None] | None = None,
    scale: ScaleOutOptions | None = None,
) -> dict:
    """Run every stage from a capture to a model and its report (see the module doc).

    Parameters
    ----------
    capture : str or Path
        Capture directory or ``capture.json``.
    work_dir : str or Path
    config : ReconstructConfig
    force : str, optional
        Redo this stage and all later ones even if up to date.
    progress : callable, optional
        Called with every progress message, an :class:`Event` (a ``str`` with the
        stage, the kind of message and the place in the :func:`plan`).
    scale : ScaleOutOptions, optional
        With ``workers`` or ``scheduler``: resample into a chunked store
        (``resample/lumitexels.zarr``) and run clustering, projection, the normal fit
        and the held-out chain as Dask tasks over it (:mod:`lumitexel.scaleout`,
        docs/scale-out.md); the outputs equal the single-process run's (per-lumitexel
        results and cluster BRDFs bit for bit).
        Without: the single-process run.

    Returns
    -------
    dict
        The report's summary (error chain, counts, held-out figures when known, stage
        times), also written to ``work_dir/summary.json``.
    """
    cfg = config or ReconstructConfig()
    if force is not None and force not in STAGES:
        raise InputError(f"force: unknown stage {force!r} (stages: {', '.join(STAGES)})")
    doc, photometric = _capture_doc(capture)
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    lock, note = _lock(work)
    try:
        log = open(work / "reconstruct.log", "a", encoding="utf-8")  # noqa: SIM115
    except BaseException:
        _unlock(lock)
        raise

    def emit(ev: Event):
        log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {ev}\n")
        log.flush()
        if progress is not None:
            progress(ev)

    dist = _Distributed(scale, work) if scale is not None and scale.active else None
    try:
        if note:
            emit(Event(note))
        write_json(work / "config.json", cfg.to_json())
        needs = _needs_calibration(doc, photometric)
        run = _Runner(work, force, emit, _plan(cfg, bool(needs), photometric))
        say = run.say
        say(f"lumitexel {__version__}: reconstruct {doc} -> {work}")
        cap_hash = _photometric_hash(doc) if photometric else _capture_hash(doc)
        if needs:
            k_cal = _key("calibrate", cap_hash, __version__)
            run.run("calibrate", k_cal, {}, {"capture": cap_hash},
                    lambda out: calibrate_capture(doc, out, progress=say))  # fmt: skip
            doc_cal, up = work / "calibrate" / "capture.json", k_cal
        else:
            doc_cal, up = doc, cap_hash
        # a photometric set is read by its own options (quantization, min_code,
        # min_samples), a multi-view capture resampled by the resample stage's
        unused = _unused_options(cfg, photometric)
        if unused:
            say(f"options for {'multi-view captures' if photometric else 'photometric-stereo data'}"
                f" not used here: {', '.join(unused)}")  # fmt: skip
        p_res = (cfg.photometric if photometric else cfg.resample).asdict()
        # the chunked run keeps the set in a Zarr store: its own key (outputs in another form;
        # "2": its project and normals stages run the cluster prior and the robust rounds
        # now, so a work directory of a chunked run before them redoes its stages)
        # the refine stage (multi-view, one process): the mesh everything after it samples
        refined, up_res = None, up
        if cfg.refine.rounds > 0 and not photometric:
            if dist:
                say("refine: not available in a chunked run (--workers / --scheduler); "
                    "the capture's mesh is used")  # fmt: skip
            elif cfg.resample.sampling != "texels":  # the displacement needs the atlas
                say(f"refine: needs texel sampling (sampling {cfg.resample.sampling}); the "
                    "capture's mesh is used")  # fmt: skip
            else:
                p_ref = {"refine": cfg.refine.asdict(), "resample": p_res,
                         "cluster": cfg.cluster.asdict(), "project": cfg.project.asdict(),
                         "normals": cfg.normal_fit.asdict()}  # fmt: skip
                k_ref = _key("refine", p_ref, up, __version__)
                run.run("refine", k_ref, p_ref, {"capture": up},
                        lambda out: _refine(doc_cal, out, cfg, say))  # fmt: skip
                # no mesh.obj: the first round found no coherent relief, and the scan is
                # resampled as without the stage (the same key: its outputs are reused)
                mesh = work / "refine" / "mesh.obj"
                if mesh.is_file():
                    refined, up_res = mesh, k_ref
        k_res = _key("resample", p_res, up_res, __version__, *(["zarr", 2] if dist else []),
                     *(["photometric"] if photometric else []))  # fmt: skip
        if photometric:
            run.run("resample", k_res, p_res, {"capture": up},
                    lambda out: _resample_photometric(doc, out, say, dist,
                                                      cfg.photometric))  # fmt: skip
            doc_cal = work / "resample" / "capture" / "capture.json"
        elif dist:
            run.run("resample", k_res, p_res, {"capture": up},
                    lambda out: dist.resample(doc_cal, out, cfg.resample, say))  # fmt: skip
        else:
            run.run("resample", k_res, p_res, {"capture": up_res},
                    lambda out: _resample(doc_cal, out, cfg.resample, say, refined))  # fmt: skip
        lt_path = work / "resample" / ("lumitexels.zarr" if dist else "lumitexels.npz")
        p_cl = cfg.cluster.asdict()
        k_cl = _key("cluster", p_cl, k_res)
        cl = dist.cluster if dist else _cluster
        run.run("cluster", k_cl, p_cl, {"resample": k_res},
                lambda out: cl(lt_path, out, cfg.cluster, say))  # fmt: skip
        p_pr = cfg.project.asdict()
        k_pr = _key("project", p_pr, k_cl)
        pr = dist.project if dist else _project
        run.run("project", k_pr, p_pr, {"cluster": k_cl},
                lambda out: pr(lt_path, work / "cluster", out, cfg.project, say))  # fmt: skip
        fit_dir, k_fit = work / "project", k_pr
        if cfg.normals:
            p_nf = cfg.normal_fit.asdict()
            k_nf = _key("normals", p_nf, k_pr)
            nf = dist.normals if dist else _normals
            run.run("normals", k_nf, p_nf, {"project": k_pr},
                    lambda out: nf(lt_path, work / "project", work / "cluster", out,
                                   cfg.normal_fit, say))  # fmt: skip
            fit_dir, k_fit = work / "normals", k_nf
        heldout = None
        if cfg.heldout_chain.enabled:
            # whether the model uses the result is the model stage's business, not a key here
            p_ho = {k: v for k, v in cfg.heldout_chain.asdict().items() if k != "select"}
            k_ho = _key("heldout", p_ho, p_cl, p_pr, cfg.normal_fit.asdict() if cfg.normals
                        else None, k_res)  # fmt: skip
            ho = dist.heldout if dist else _heldout
            run.run("heldout", k_ho, p_ho, {"resample": k_res},
                    lambda out: ho(lt_path, out, cfg, say))  # fmt: skip
            heldout = work / "heldout" / "heldout.json"
        choice = None
        if heldout is not None and cfg.heldout_chain.select:
            choice = _choose_stage(heldout, say)
            if choice is not None:
                k_fit = _key("choice", choice, k_cl, k_pr, k_fit, k_ho)
        p_mo = cfg.model.asdict()
        k_mo = _key("model", p_mo, k_fit, k_res)
        run.run("model", k_mo, p_mo, {"fit": k_fit, "resample": k_res},
                lambda out: _model(work / "resample",
                                   _fit_svbrdf(work, fit_dir, choice, build=(out, lambda d: pr(
                                       lt_path, work / "cluster", d,
                                       replace(cfg.project, pfa=False), say))),
                                   out, cfg, doc_cal))  # fmt: skip
        p_rep = cfg.report.asdict()
        k_rep = _key("report", p_rep, k_mo, up, k_ho if heldout else None)
        truth = None if photometric else doc.parent / "truth"
        run.run("report", k_rep, p_rep, {"model": k_mo},
                lambda out: _report(work, doc_cal, out, cfg, run.manifests, say, truth,
                                    heldout, _fit_svbrdf(work, fit_dir, choice)))  # fmt: skip
        rep = work / "report"
        for name in ("report.html", "summary.json"):
            data = (rep / name).read_bytes()
            atomic_write(work / name, lambda fh, d=data: fh.write(d))
        summary = read_json(work / "summary.json")
        run.event("finished", f"finished: model in {work / 'model'}, report {work / 'report.html'}")
        return summary
    finally:
        if dist is not None:
            dist.close()
        log.close()
        _unlock(lock)


class _Distributed:
    """The stages of a run on Dask workers (:mod:`lumitexel.scaleout`); the client (a
    LocalCluster of ``workers`` processes, or the scheduler's) starts with the first
    stage that runs."""

    def __init__(self, scale: ScaleOutOptions, work: Path):
        self.scale, self.work = scale, work
        self.client = self.local = None

    def _client(self, say):
        if self.client is None:
            from .scaleout import open_client

            self.client, self.local, where = open_client(
                self.scale.workers, self.scale.scheduler, memory_budget=self.scale.memory_budget
            )
            say(f"Dask: {where}")
        return self.client

    def close(self):
        if self.client is not None:
            self.client.close()
        if self.local is not None:
            self.local.close()

    def chunked(self, store, say):
        from .scaleout import Chunked, block_size

        client = self._client(say)
        st = open_store(store)
        budget = self.scale.memory_budget
        block = self.scale.block or block_size(budget or 1024.0, st.n_samples / st.n_lumitexels)
        return Chunked(client, store, block, budget, progress=say)

    def _summary(self, extra):
        from .scaleout import worker_peak_rss

        peaks = worker_peak_rss(self.client) if self.client is not None else {}
        workers = self.client.scheduler_info()["workers"] if self.client is not None else {}
        limits = [w.get("memory_limit") or 0 for w in workers.values()]
        return {**extra, "worker_peak_rss_mib": max(peaks.values(), default=0.0),
                "worker_memory_limit_mib": round(max(limits, default=0) / 2**20, 1)}  # fmt: skip

    def resample(self, doc, out, opts, say):
        from .scaleout import task_map

        cap = load_capture(doc)
        st, summary = resample(cap, options=opts, progress=say, store=out / "lumitexels.zarr",
                               map_views=task_map(self._client(say)))  # fmt: skip
        write_resampled(out / "lumitexels.zarr", st, summary)
        return {"lumitexels": st.n_lumitexels, "samples": st.n_samples,
                "texture_size": summary.texture_size}  # fmt: skip

    def cluster(self, store, out, opts, say):
        from .scaleout import cluster_chunked

        ch = self.chunked(store, say)
        c = cluster_chunked(ch, opts)
        c.save(out)
        return self._summary({"clusters": c.n_clusters, "sizes": [int(x) for x in c.counts]})

    def project(self, store, cl_dir, out, opts, say):
        from .scaleout import project_chunked

        ch = self.chunked(store, say)
        sv = project_chunked(ch, Clustering.load(cl_dir), opts)
        sv.save(out)
        return self._summary({f"{k}-RMS": round(float(v), 6) for k, v in sv.rms.items()})

    def heldout(self, store, out, cfg, say):
        """The held-out chain chunked (:func:`lumitexel.scaleout.heldout_chunked`: the
        split written into ``out/split`` block by block, removed afterwards)."""
        from functools import partial

        from .scaleout import heldout_chunked

        ch = self.chunked(store, say)
        chain = partial(heldout_chunked, ch, directory=out / "split")
        return {**_heldout(store, out, cfg, say, chain), **self._summary({})}

    def normals(self, store, pr_dir, cl_dir, out, opts, say):
        """The normals stage chunked (:func:`lumitexel.scaleout.fit_normals_robust_chunked`:
        the robust rounds' scratch in ``out/robust``, removed afterwards), its outputs
        those of :func:`_normals`."""
        from .scaleout import fit_normals_robust_chunked

        ch = self.chunked(store, say)
        sv, info = fit_normals_robust_chunked(ch, SVBRDF.load(pr_dir), opts,
                                              clustering=Clustering.load(cl_dir).parameters,
                                              directory=out / "robust")  # fmt: skip
        sv.save(out)
        extra = _robust_outputs(out, info)
        return self._summary({**{f"{k}-RMS": round(float(v), 6) for k, v in sv.rms.items()},
                              **extra})  # fmt: skip


# ---------------------------------------------------------------------------- lock
#: The lock file of a work directory: the process id of the run holding it.
LOCK = ".lock"
#: The normals stage's subdirectory holding the robust fit's first step, the plain fit
#: (the held-out stage's NF0; the model is built from it where it predicts best).
PLAIN = "plain"
#: The model stage's projection on the initial bases (stage P after a projection with PFA).
INITIAL = "initial"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    except (OverflowError, ValueError):
        return False
    return True


def _lock(work: Path) -> tuple[Path, str | None]:
    """Take ``work/.lock`` (atomic create, holding this process's id); a lock of a dead
    process is taken over.  Returns the lock path and a note on a taken-over lock;
    :class:`InputError` while another live run holds it."""
    path = work / LOCK
    note = None
    for _ in range(3):
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            try:
                text = path.read_text().strip()
            except FileNotFoundError:  # released meanwhile
                continue
            pid = int(text) if text.isdigit() else None
            if pid is not None and pid != os.getpid() and _pid_alive(pid):
                raise InputError(
                    f"{work}: another `lumitexel reconstruct` (pid {pid}) is running in this "
                    f"work directory (lock {path}); wait for it, or remove the lock if it is "
                    "not running"
                ) from None
            if pid == os.getpid():
                raise InputError(f"{work}: this process already runs a reconstruction here "
                                 f"(lock {path})") from None  # fmt: skip
            note = f"lock {path} of a process no longer running ({text or 'no pid'}) taken over"
            path.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(f"{os.getpid()}\n")
        return path, note
    raise InputError(f"{work}: cannot take the lock {path}")


def _unlock(path: Path) -> None:
    try:
        if path.read_text().strip() == str(os.getpid()):
            path.unlink()
    except FileNotFoundError:
        pass


# ------------------------------------------------------------------ stage functions
def _resample_set(doc, out, opts, say, mesh=None):
    """The capture resampled (on ``mesh`` in place of its own, when given) and written to
    ``out/lumitexels.npz``: the set and its :class:`ResampleSummary`."""
    cap = load_capture(doc)
    if mesh is not None:  # the refine stage's mesh in place of the capture's
        cap.mesh = Path(mesh)
    lt, summary = resample(cap, options=opts, progress=say)
    write_resampled(out / "lumitexels.npz", lt, summary)
    return lt, summary


def _resample(doc, out, opts, say, mesh=None):
    lt, summary = _resample_set(doc, out, opts, say, mesh)
    return {"lumitexels": lt.n_lumitexels, "samples": lt.n_samples,
            "texture_size": summary.texture_size}  # fmt: skip


def sampled_refined_mesh(work) -> bool:
    """Whether the resample stage in ``work`` sampled the refine stage's mesh (its input
    key is the refine stage's) rather than the capture's: a ``refine/`` left by an earlier
    run with other options does not count."""
    work = Path(work)
    if not (work / "refine" / "mesh.obj").is_file():
        return False
    try:
        res = read_json(work / "resample" / "manifest.json")
        ref = read_json(work / "refine" / "manifest.json")
    except (OSError, ValueError, InputError):
        return False
    return res.get("inputs", {}).get("capture") == ref.get("key")


def _refine(doc, out, cfg, say):
    """The refine stage: ``cfg.refine.rounds`` rounds, each resampling the capture on the
    current mesh, clustering, projecting and fitting normals with the run's options
    (outputs in ``round<k>/``), then displacing a subdivided copy of the sampled atlas
    mesh to the fitted normals (:func:`lumitexel.refine.refine_mesh`); the last round's
    mesh is ``mesh.obj`` (with the atlas, so the texel grid stays the same).  A round
    whose fitted normals deviate from the mesh incoherently (:func:`lumitexel.refine.
    coherence` below ``MIN_COHERENCE``: noise, not relief) displaces nothing and ends the
    stage; after the first round that leaves no ``mesh.obj`` and the scan is used."""
    opts = cfg.refine
    mesh_path, rounds = None, []
    for r in range(opts.rounds):
        rd = out / f"round{r}"
        for sub in ("resample", "cluster", "project", "normals"):
            (rd / sub).mkdir(parents=True)
        say(f"refine round {r + 1} of {opts.rounds}: resample"
            + (f" on {mesh_path.name}" if mesh_path else " on the capture's mesh"))  # fmt: skip
        lt, summary = _resample_set(doc, rd / "resample", cfg.resample, say, mesh_path)
        lt_path = rd / "resample" / "lumitexels.npz"
        _cluster(lt_path, rd / "cluster", cfg.cluster, say)
        # the plain fit reads the projection's bases and weights, not its error chain
        # (the one-BRDF fit, the initial projection and RMS passes: 0.5-1.5 s of the
        # demo's refine stage, docs/performance.md; the normals the same bit for bit)
        pr = cfg.project if opts.first_fit == "full" else replace(cfg.project, error_chain=False)
        _project(lt_path, rd / "cluster", rd / "project", pr, say)
        if opts.first_fit == "full":
            _normals(lt_path, rd / "project", rd / "cluster", rd / "normals", cfg.normal_fit,
                     say)  # fmt: skip
            sv = SVBRDF.load(rd / "normals")
        else:  # the plain fit (no robust rounds, no few-sample step): its normals alone
            nf = replace(cfg.normal_fit, robust="off", few_sample_normals="off")
            sv = fit_normals(lt, SVBRDF.load(rd / "project"), nf, progress=say,
                             clustering=Clustering.load(rd / "cluster").parameters,
                             normals_only=True)  # fmt: skip
            sv.save(rd / "normals")
        atlas, size = summary.atlas, int(summary.texture_size)
        grid = np.zeros((size, size, 3))
        ok = np.diff(lt.offsets) >= opts.min_samples
        tx = np.rint(lt.texel[ok]).astype(np.int64)
        grid[tx[:, 1], tx[:, 0]] = sv.normals[ok]
        # relief is coherent over neighbouring texels, the fit's noise is not
        dev = np.full((size, size, 3), np.nan)
        dev[tx[:, 1], tx[:, 0]] = sv.normals[ok] - lt.normal[ok]
        rho, pairs = coherence(dev)
        if not (rho >= MIN_COHERENCE and pairs >= MIN_COHERENCE_PAIRS):
            say(f"refine round {r + 1}: the fitted normals' deviation from the "
                f"{'scan' if mesh_path is None else 'mesh'} is not coherent (rho {rho:.3g} "
                f"over {pairs} texel pairs, below {MIN_COHERENCE}): not displaced, the "
                f"{'scan' if mesh_path is None else 'mesh'} is kept")  # fmt: skip
            rounds.append({"coherence": None if rho != rho else rho, "pairs": pairs,
                           "displaced": False})  # fmt: skip
            break
        levels = opts.subdivisions
        if levels < 0:
            levels = subdivision_levels(atlas, texel_spacing(atlas, size))
        elif r > 0:
            levels = 0  # the first round's mesh is subdivided already
        mesh, info = refine_mesh(atlas, grid, size, levels=levels, wavelength=opts.wavelength)
        del lt, sv, grid
        mesh_path = out / f"mesh{r}.obj"
        write_obj(mesh_path, mesh, comments=(f"lumitexel refine round {r + 1}",))
        say(f"refine round {r + 1}: {levels} subdivision(s), {info['vertices']} vertices, "
            f"{info['targets']:.0%} with a fitted normal; heights RMS {info['height_rms']:.3g}, "
            f"max {info['height_max']:.3g}; edge residual {info['residual_before']:.3g} -> "
            f"{info['residual_after']:.3g}")  # fmt: skip
        rounds.append({**info, "coherence": rho, "pairs": pairs, "displaced": True})
    if mesh_path is not None:  # else the scan stays: no mesh.obj
        shutil.copyfile(mesh_path, out / "mesh.obj")
    write_json(out / "rounds.json", {"rounds": rounds, "refined": mesh_path is not None})
    shown = [i for i in rounds if i["displaced"]]
    rho = rounds[-1]["coherence"]
    return {"rounds": len(shown), "coherence": None if rho is None else round(rho, 4),
            **({k: shown[-1][k] for k in ("vertices", "faces", "height_rms")}
               if shown else {})}  # fmt: skip


def _unused_options(cfg: ReconstructConfig, photometric: bool) -> list:
    """Public names of the options ``cfg`` sets away from their defaults that the input's
    kind does not use (``resample``'s for a photometric set, ``photometric``'s for a
    multi-view capture; ``refine``'s for a photometric set: it has no mesh to refine)."""
    stages = [cfg.resample, cfg.refine] if photometric else [cfg.photometric]
    out = []
    for stage in stages:
        default = type(stage)()
        out += [key for key, f in type(stage).public_fields().items()
                if getattr(stage, f.name) != getattr(default, f.name)]  # fmt: skip
    return out


def _resample_photometric(src, out, say, dist=None, opts=None):
    """Photometric-stereo data: lumitexels per mask pixel (Woodham start normals), the
    image plane as mesh and atlas, and the data set as a native capture for the model
    and the report (:func:`lumitexel.photometric.photometric_capture`).  ``opts``: a
    :class:`~lumitexel.options.PhotometricReadOptions` (default: its defaults)."""

    opts = opts or PhotometricReadOptions()
    ps = load_photometric_stereo(src, quantization=opts.quantization)
    if ps.quantization != "round":
        say(f"{ps.name}: {ps.bit_depth}-bit codes read as truncated from a deeper original "
            f"((c + 1/2) / 2^b; quantization {opts.quantization})")  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lt = photometric_lumitexels(ps, normals="woodham", min_samples=opts.min_samples,
                                    min_code=opts.min_code)  # fmt: skip
    for wmsg in caught:
        say(str(wmsg.message))
    size = int(max(ps.mask.shape))
    hist = np.bincount(lt.counts).tolist()
    summary = {"lumitexels": lt.n_lumitexels, "samples": lt.n_samples, "dropped": {},
               "samples_per_lumitexel_histogram": hist, "texture_size": size,
               "quantization": ps.quantization, "min_code": float(opts.min_code),
               "min_samples": int(opts.min_samples)}  # fmt: skip
    if dist is not None:  # the chunked run: the set as a store
        lt = write_store(lt, out / "lumitexels.zarr")
        lt = open_store(lt)
    write_resampled(out / ("lumitexels.zarr" if dist else "lumitexels.npz"), lt, summary,
                    atlas=photometric_mesh(ps.mask))  # fmt: skip
    photometric_capture(ps, out / "capture")
    say(f"{ps.name}: {ps.images.shape[0]} images, {lt!r}")
    return {"lumitexels": lt.n_lumitexels, "samples": lt.n_samples, "texture_size": size}


def _cluster(lt_path, out, opts, say):
    c = cluster(LumitexelSet.load(lt_path), options=opts, progress=say)
    c.save(out)
    return {"clusters": c.n_clusters, "sizes": [int(x) for x in c.counts]}


def _project(lt_path, cl_dir, out, opts, say):
    sv = project(LumitexelSet.load(lt_path), Clustering.load(cl_dir), options=opts, progress=say)
    sv.save(out)
    return {f"{k}-RMS": round(float(v), 6) for k, v in sv.rms.items()}


def _normals(lt_path, pr_dir, cl_dir, out, opts, say):
    lt = LumitexelSet.load(lt_path)
    sv, info = fit_normals_robust(
        lt,
        SVBRDF.load(pr_dir),
        opts,  # robust: off = fit_normals
        clustering=Clustering.load(cl_dir).parameters,
        progress=say,
    )
    sv.save(out)
    extra = _robust_outputs(out, info)
    return {**{f"{k}-RMS": round(float(v), 6) for k, v in sv.rms.items()}, **extra}


def _robust_outputs(out, info) -> dict:
    """The robust fit's outputs of the normals stage (in memory and chunked alike)."""
    if not info:
        return {}
    # the robust fit: fraction of samples left out, per lumitexel as well
    save_npy(out / "left_out.npy", info["left_out_per_lumitexel"].astype(np.float32))
    # its first step, the plain fit: a model the held-out stage may choose (NF0)
    info["plain"].save(out / PLAIN)
    return {"robust_left_out": round(info["left_out"], 5)}


def _heldout(lt_path, out, cfg, say, chain=None):
    """The held-out chain (:func:`lumitexel.heldout.heldout_chain`, or ``chain`` with its
    arguments: the chunked one) with the fit's options; a capture with a single view
    (light) is recorded as not measured."""
    ho = cfg.heldout_chain
    try:
        if chain is None:
            result = heldout_chain(_load_set(lt_path), cfg.cluster, cfg.project,
                                   cfg.normal_fit, normals=cfg.normals, fraction=ho.fraction,
                                   seed=ho.seed, progress=say)  # fmt: skip
        else:
            result = chain(cfg.cluster, cfg.project, cfg.normal_fit, normals=cfg.normals,
                           fraction=ho.fraction, seed=ho.seed, progress=say)  # fmt: skip
    except InputError as exc:  # nothing to hold out (a single view or light)
        say(f"held-out chain not measured: {exc}")
        result = {"skipped": str(exc)}
    write_json(out / "heldout.json", {"format": "lumitexel-heldout", "version": 1, **result})
    return {s["stage"] + "-RMS held out": round(s["heldout"]["rms"], 6)
            for s in result.get("stages", [])}  # fmt: skip


def _choose_stage(heldout, say):
    """The stage the held-out chain prefers (None where it was not measured)."""
    doc = read_json(heldout)
    if "stages" not in doc:
        return None
    if not (Path(heldout).parents[1] / "normals" / PLAIN / "svbrdf.json").is_file():
        # a normals stage written before it kept its plain fit: NF0 cannot be built
        doc["stages"] = [s for s in doc["stages"] if s["stage"] != "NF0"]
    stage, errors = select_stage(doc)
    say(f"model from stage {stage} ({STAGE_NAMES[stage]}): held-out relative RMS "
        + ", ".join(f"{k} {v:.2%}" for k, v in errors.items()))  # fmt: skip
    return stage


def _fit_svbrdf(work, fit_dir, choice, build=None):
    """The SVBRDF the model is built from: the last stage's (``fit_dir``), or the stage
    ``choice`` of :func:`lumitexel.heldout.select_stage` (recorded in its parameters).

    ``P`` where the project stage ran PFA (its bases are PFA's): the projection of every
    lumitexel on the initial bases, which the model stage computes and keeps in
    ``model/initial/`` (``build``: that stage's ``(output directory, projection into a
    directory)``; without it, the kept one is read)."""
    last = SVBRDF.load(fit_dir)
    if choice is None:
        return last
    if choice == "C":
        sv = cluster_svbrdf(Clustering.load(work / "cluster"))
    elif choice in ("NF", "NF0"):
        sv = SVBRDF.load(work / "normals" / ("" if choice == "NF" else PLAIN))
    else:  # P or F: the project stage's, unless P is the initial bases of a PFA run
        sv = SVBRDF.load(work / "project")
        if choice == "P" and sv.parameters.get("pfa", True):
            if build is not None:
                out, project_into = build
                project_into(out / INITIAL)
                sv = SVBRDF.load(out / INITIAL)
            else:
                sv = SVBRDF.load(work / "model" / INITIAL)
    # the error chain stays that of every stage run (Table II), whichever the model uses
    sv.rms = dict(last.rms)
    sv.parameters = {**sv.parameters, "model_stage": choice}
    return sv


def _load_set(path):
    """The lumitexel set at ``path``: a ``.npz`` file or a chunked run's Zarr store (read
    whole)."""
    path = Path(path)
    return open_store(path).load() if path.is_dir() else LumitexelSet.load(path)


def _model(res_dir, sv, out, cfg, doc):
    store = res_dir / "lumitexels.zarr"  # a chunked run's set: its per-lumitexel arrays only
    if store.is_dir():
        lt = open_store(store).points()
    else:
        lt = LumitexelSet.load(res_dir / "lumitexels.npz")
    atlas = res_dir / "lumitexels.atlas.obj"
    if atlas.is_file():
        mesh = read_obj(atlas)
        size = int(read_json(res_dir / "lumitexels.summary.json")["texture_size"])
    else:  # pixel sampling: an atlas for the capture's mesh now
        mesh = load_mesh(load_capture(doc).mesh)
        mesh.face_uvs = atlas_uvs(mesh)
        size = cfg.resample.texture_size
    sigma, how = normal_filter_setting(
        cfg.model.normal_filter, sv,
        lambda k: open_store(store).read(0, k) if store.is_dir() else lt.subset(np.arange(k)),
        cfg.normal_fit,
    )  # fmt: skip
    model = build_model(lt, sv, mesh, size, normal_filter=sigma,
                        provenance={"capture": str(doc), "normal_filter": how})  # fmt: skip
    model.save(out)
    stage = sv.parameters.get("model_stage")
    return {"texture_size": size, **model.to_json()["coverage"], "normal_filter": sigma,
            **({"model_stage": stage} if stage else {})}  # fmt: skip


def _report(work, doc, out, cfg, manifests, say, truth, heldout=None, svbrdf=None):
    return write_report(work, doc, out, views=cfg.report.views, manifests=manifests,
                        truth_dir=truth, heldout=heldout, svbrdf=svbrdf, progress=say,
                        embed_viewer=cfg.report.embed_viewer)  # fmt: skip
