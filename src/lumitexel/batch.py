"""``lumitexel batch``: a collection of captures, one resumable reconstruction per capture
as a Dask task (issue 21, part 1; docs/batch.md).

:func:`run_batch` submits one :func:`lumitexel.pipeline.reconstruct` per capture to a
``dask.distributed`` scheduler — a :class:`~distributed.LocalCluster` of worker
processes with one thread each, or a running scheduler at an address — each writing
into ``OUT_DIR/<name>/`` exactly what ``lumitexel reconstruct`` writes there.  A capture
that fails is reported with its error; the others go on.  ``OUT_DIR/batch.json`` (the
collection summary) and ``OUT_DIR/index.html`` (a page linking every report) are
rewritten after every capture.  A rerun skips a capture whose ``summary.json`` exists,
whose ``config.json`` equals the configuration and whose files (names, sizes, mtimes)
are those the last batch recorded; any other capture is reconstructed again, and
reconstruct's stage manifests skip its finished stages.
"""

from __future__ import annotations

import hashlib
import html
import re
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from ._version import __version__
from .errors import InputError
from .files import SAFE_ID, atomic_write, output_path, read_json, write_json
from .options import BatchOptions, ReconstructConfig
from .pipeline import reconstruct

__all__ = ["BATCH_VERSION", "BatchEvent", "capture_names", "run_batch"]

#: Version of ``batch.json``.
BATCH_VERSION = 1
#: The statuses of a capture in ``batch.json``.
STATUSES = ("pending", "done", "skipped", "failed")


class BatchEvent(str):
    """A progress message of :func:`run_batch`: a ``str`` with ``capture`` (its name, or
    None for the collection), ``kind`` (``stage``: a stage of that capture's
    reconstruction, with ``stage``; ``start``, ``done``, ``skipped``, ``failed``: the
    capture's; ``message``, ``finished``: the collection's), ``finished`` (captures
    finished so far, failed ones included) and ``total`` (captures)."""

    capture: str | None
    kind: str
    stage: str | None
    finished: int
    total: int

    def __new__(cls, message: str, capture: str | None = None, kind: str = "message",
                stage: str | None = None, finished: int = 0, total: int = 0):  # fmt: skip
        ev = super().__new__(cls, message)
        ev.capture, ev.kind, ev.stage, ev.finished, ev.total = (
            capture, kind, stage, finished, total)  # fmt: skip
        return ev


# ------------------------------------------------------------------------------ names
def _stem(capture: Path) -> str:
    """The folder name of a capture (``capture.json``: its folder; another file, a
    photometric data set's ``OBJ.txt``: its stem)."""
    if capture.is_file() or capture.suffix in (".json", ".txt"):
        return capture.parent.resolve().name if capture.name == "capture.json" else capture.stem
    return capture.resolve().name


def _safe(name: str) -> str:
    """``name`` with every character outside :data:`lumitexel.files.SAFE_ID` replaced by
    ``_`` (and no ``..``), at most 120 characters."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", name)
    name = re.sub(r"\.\.+", "_", name)
    if not name or not re.match(r"[A-Za-z0-9_]", name):
        name = "_" + name
    return name[:120]


def capture_names(captures) -> list[str]:
    """One output folder name per capture: its folder name made safe (``check_id``
    characters) and unique (``-2``, ``-3``, ... in the order given; compared without
    case, for case-insensitive filesystems)."""
    names, seen = [], set()
    for cap in captures:
        base = _safe(_stem(Path(cap)))
        name, i = base, 1
        while name.lower() in seen:
            i += 1
            name = f"{base}-{i}"
        seen.add(name.lower())
        assert SAFE_ID.fullmatch(name)
        names.append(name)
    return names


def _fingerprint(capture: Path) -> str:
    """A hash of the names, sizes and modification times of the files of a capture's
    folder (cheap: no file is read)."""
    root = capture if capture.is_dir() else capture.parent
    h = hashlib.sha256(str(capture.resolve()).encode())
    try:
        for p in sorted(root.rglob("*")):
            if p.is_file():
                st = p.stat()
                h.update(f"{p.relative_to(root).as_posix()}\0{st.st_size}\0"
                         f"{st.st_mtime_ns}\n".encode())  # fmt: skip
    except OSError:
        return ""
    return h.hexdigest()


# ---------------------------------------------------------------------------- workers
def _figures(summary: dict) -> dict:
    return {
        "error_chain": summary.get("error_chain"),
        "heldout_rms_mean": summary.get("heldout_rms_mean"),
        "heldout_mae_mean": summary.get("heldout_mae_mean"),
        "lumitexels": summary.get("lumitexels"),
    }


def _error_text(exc: BaseException) -> tuple[str, str]:
    """(kind, one-line message) of a failure: ``input`` for an :class:`InputError` (its
    message, as the command line prints it), else ``internal``."""
    if isinstance(exc, InputError):
        return "input", " ".join(str(exc).split())
    if isinstance(exc, MemoryError):
        return "internal", "out of memory"
    return "internal", " ".join(f"{type(exc).__name__}: {exc}".split())


def _reconstruct_task(name: str, capture: str, work: str, config: dict, force, topic):
    """Run on a worker: one reconstruction; never raises (the failure is the result).
    Stage events go to the client as Dask events under ``topic``."""
    log = None
    if topic:
        try:
            from distributed import get_worker

            worker = get_worker()

            def log(ev):
                worker.log_event(topic, {"capture": name, "message": str(ev),
                                         "kind": getattr(ev, "kind", "message"),
                                         "stage": getattr(ev, "stage", None)})  # fmt: skip
        except (ImportError, ValueError):  # not on a worker
            log = None
    t0 = time.perf_counter()
    try:
        cfg = ReconstructConfig.from_json(config)
        summary = reconstruct(capture, work, cfg, force=force, progress=log)
    except Exception as exc:  # reported per capture; the batch goes on
        kind, msg = _error_text(exc)
        return {"status": "failed", "error": msg, "error_kind": kind,
                "seconds": time.perf_counter() - t0}  # fmt: skip
    return {"status": "done", "error": None, "error_kind": None,
            "seconds": time.perf_counter() - t0, **_figures(summary)}  # fmt: skip


# ------------------------------------------------------------------------------ batch
def _previous(out: Path) -> dict:
    """name -> entry of the last ``batch.json`` (empty if none or unreadable)."""
    try:
        doc = read_json(out / "batch.json")
    except InputError:
        return {}
    return {e.get("name"): e for e in doc.get("captures", []) if isinstance(e, dict)}


def _up_to_date(work: Path, entry: dict | None, cfg_json: dict, fingerprint: str) -> dict | None:
    """The summary of a finished reconstruction in ``work`` that a rerun would not
    change, else None."""
    if entry is None or entry.get("status") not in ("done", "skipped"):
        return None
    if not fingerprint or entry.get("fingerprint") != fingerprint:
        return None
    if (work / ".lock").exists():
        return None
    try:
        if read_json(work / "config.json") != cfg_json:
            return None
        return read_json(work / "summary.json")
    except InputError:
        return None


def _client(options: BatchOptions, n_tasks: int):
    """(client, cluster or None, description) for ``options``: at most one local worker
    per capture to run (:func:`lumitexel.scaleout.open_client`)."""
    from .scaleout import open_client

    return open_client(options.workers, options.scheduler, n_tasks)


def run_batch(
    captures,
    out_dir,
    config: ReconstructConfig | None = None,
    options: BatchOptions | None = None,
    *,
    force: str | None = None,
    progress: Callable[[BatchEvent], None] | None = None,
) -> dict:
    """Reconstruct every capture of a collection into ``out_dir/<name>/`` (one Dask task
    per capture; :func:`capture_names`), resumably.

    Parameters
    ----------
    captures : sequence of str or Path
        Capture directories or ``capture.json`` files (what ``reconstruct`` takes).
    out_dir : str or Path
    config : ReconstructConfig
        The reconstruction's options, the same for every capture.
    options : BatchOptions
        Local workers or a scheduler address.
    force : str, optional
        Passed to every reconstruction (redo this stage and the later ones); no capture
        is skipped at the batch level.
    progress : callable, optional
        Called with every :class:`BatchEvent` (on the calling thread or the Dask
        client's).

    Returns
    -------
    dict
        The collection summary, also written to ``out_dir/batch.json`` (and
        ``out_dir/index.html``).
    """
    cfg = config or ReconstructConfig()
    opts = options or BatchOptions()
    captures = [Path(c) for c in captures]
    if not captures:
        raise InputError("batch: give at least one capture")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = capture_names(captures)
    cfg_json = cfg.to_json()
    previous = _previous(out)
    t_start = time.perf_counter()
    doc = {"version": BATCH_VERSION, "lumitexel": __version__, "scheduler": None,
           "config": cfg_json, "seconds": 0.0, "counts": {}, "captures": []}  # fmt: skip
    entries = {}
    for name, cap in zip(names, captures, strict=True):
        entries[name] = {
            "name": name,
            "capture": str(cap),
            "status": "pending",
            "error": None,
            "error_kind": None,
            "seconds": None,
            "error_chain": None,
            "heldout_rms_mean": None,
            "heldout_mae_mean": None,
            "lumitexels": None,
            "report": f"{name}/report.html",
            "fingerprint": _fingerprint(cap),
        }
    doc["captures"] = list(entries.values())
    total, state = len(captures), {"finished": 0}

    def emit(msg, capture=None, kind="message", stage=None):
        if progress is not None:
            progress(BatchEvent(msg, capture, kind, stage, state["finished"], total))

    def save():
        doc["seconds"] = time.perf_counter() - t_start
        doc["counts"] = {s: sum(e["status"] == s for e in doc["captures"]) for s in STATUSES}
        write_json(out / "batch.json", doc)
        page = index_html(doc).encode()
        atomic_write(out / "index.html", lambda fh: fh.write(page))

    todo = []
    for name, cap in zip(names, captures, strict=True):
        work = output_path(out, name)
        e = entries[name]
        summary = None if force else _up_to_date(work, previous.get(name), cfg_json,
                                                  e["fingerprint"])  # fmt: skip
        if summary is not None:
            e.update(status="skipped", seconds=0.0, **_figures(summary))
            state["finished"] += 1
            emit(f"{name}: up to date, skipped", name, "skipped")
        else:
            todo.append((name, cap, work))
    save()
    if todo:
        _run(todo, cfg_json, opts, force, entries, doc, emit, save, state)
    else:
        doc["scheduler"] = "none (every capture up to date)"
    save()
    c = doc["counts"]
    emit(f"batch: {c['done']} reconstructed, {c['skipped']} up to date, {c['failed']} failed "
         f"in {doc['seconds']:.0f} s; index {out / 'index.html'}", kind="finished")  # fmt: skip
    return doc


def _run(todo, cfg_json, opts, force, entries, doc, emit, save, state):
    """Submit the reconstructions of ``todo`` and collect them as they finish (``state``:
    the count of finished captures)."""
    from distributed import as_completed

    client, cluster, where = _client(opts, len(todo))
    doc["scheduler"] = where
    topic = f"lumitexel-batch-{uuid.uuid4().hex}"
    try:
        emit(f"batch: {len(todo)} of {len(entries)} captures on {where}")

        def on_event(event):
            _, msg = event
            if msg.get("kind") in ("done", "skipped"):
                emit(f"{msg['capture']}: {msg['message']}", msg["capture"], "stage",
                       msg.get("stage"))  # fmt: skip

        client.subscribe_topic(topic, on_event)
        futures = {}
        for name, cap, work in todo:
            fut = client.submit(_reconstruct_task, name, str(cap.absolute()),
                                str(work.absolute()), cfg_json, force,
                                topic, key=f"reconstruct-{name}-{uuid.uuid4().hex[:8]}",
                                pure=False)  # fmt: skip
            futures[fut] = name
            emit(f"{name}: submitted", name, "start")
        for fut in as_completed(futures):
            name = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # the worker died (Dask gave up retrying), cancelled
                kind, msg = _error_text(exc)
                res = {"status": "failed", "error": f"worker failure: {msg}",
                       "error_kind": "internal", "seconds": None}  # fmt: skip
            entries[name].update(res)
            state["finished"] += 1
            save()
            if res["status"] == "done":
                chain = res.get("error_chain") or {}
                text = " / ".join(f"{v:.4f}" for v in chain.values())
                emit(f"{name}: done in {res['seconds']:.0f} s (error chain {text})", name,
                       "done")  # fmt: skip
            else:
                emit(f"{name}: failed: {res['error']}", name, "failed")
        try:
            client.unsubscribe_topic(topic)
        except Exception:  # noqa: S110 (a closing scheduler)
            pass
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ------------------------------------------------------------------------------ index
def _fmt(x, pct: bool = False) -> str:
    if x is None:
        return "–"
    return f"{x:.1%}" if pct else f"{x:.4f}"


def index_html(doc: dict) -> str:
    """``index.html`` of a collection summary: one row per capture, linking its report,
    with its status, error chain, held-out error, time and error message."""
    keys = []
    for e in doc["captures"]:
        for k in e.get("error_chain") or {}:
            if k not in keys:
                keys.append(k)
    esc = html.escape
    head = "".join(f"<th>{esc(k)}-RMS</th>" for k in keys)
    rows = []
    for e in doc["captures"]:
        chain = e.get("error_chain") or {}
        cells = "".join(f"<td>{_fmt(chain.get(k))}</td>" for k in keys)
        if e["status"] in ("done", "skipped"):
            link = f'<a href="{esc(e["report"], quote=True)}">{esc(e["name"])}</a>'
        else:
            link = esc(e["name"])
        secs = "–" if e.get("seconds") is None else f"{e['seconds']:.0f}"
        rows.append(
            f'<tr class="{esc(e["status"])}"><td>{link}</td><td>{esc(e["status"])}</td>'
            f"{cells}<td>{_fmt(e.get('heldout_rms_mean'), True)}</td>"
            f"<td>{_fmt(e.get('heldout_mae_mean'), True)}</td><td>{secs}</td>"
            f"<td>{esc(e.get('error') or '')}</td></tr>"
        )
    c = doc.get("counts", {})
    counts = ", ".join(f"{c.get(s, 0)} {s}" for s in STATUSES if c.get(s))
    return (
        '<!DOCTYPE html>\n<html><head><meta charset="utf-8"><title>lumitexel batch</title>'
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:.3em .6em;text-align:right}"
        "td:first-child,td:nth-child(2),td:last-child{text-align:left}"
        "tr.failed{background:#fdd}tr.pending{color:#888}</style></head><body>\n"
        f"<h1>lumitexel batch: {len(doc['captures'])} captures</h1>\n"
        f"<p>{esc(counts)}; {esc(str(doc.get('scheduler')))}; "
        f"{doc.get('seconds', 0):.0f} s; lumitexel {esc(doc.get('lumitexel', ''))}</p>\n"
        f"<table><tr><th>capture</th><th>status</th>{head}<th>held-out rel. RMS</th>"
        "<th>held-out rel. MAE</th><th>seconds</th><th>error</th></tr>\n"
        + "\n".join(rows)
        + "\n</table></body></html>\n"
    )
