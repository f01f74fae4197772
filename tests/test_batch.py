"""lumitexel batch: a collection on a LocalCluster of 2 worker processes, outputs equal to
reconstruct run directly, per-capture failures, resuming, batch.json and index.html."""

import html
import json
import time
from pathlib import Path

import pytest

from lumitexel.batch import _up_to_date, capture_names, index_html, run_batch
from lumitexel.cli import main
from lumitexel.files import check_id
from lumitexel.options import STAGES, BatchOptions, ReconstructConfig
from lumitexel.pipeline import reconstruct

# the held-out stage is off: these tests are of the batch, not of the second fit
#: refine_rounds 0: these tests are of the batch machinery (refinement: test_refine.py,
#: test_pipeline.py), and its first fit would double each capture's time
CFG = dict(materials=2, texture_size=32, report_views=1, normal_iterations=1, heldout=False,
           refine_rounds=0)  # fmt: skip


def _synth(path: Path, seed: int) -> Path:
    assert main(["synth", "sphere", "-o", str(path), "--views", "8", "--resolution", "96", "72",
                 "--materials", "2", "--heldout", "1", "--seed", str(seed), "-q"]) == 0  # fmt: skip
    return path


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("caps")
    good = [_synth(root / "sphere one", 1), _synth(root / "b", 2)]
    broken = root / "broken"
    broken.mkdir()
    (broken / "capture.json").write_text('{"format": "lumitexel-capture", "version": 1}')
    return good, broken


def _children():
    """Live child processes, multiprocessing's resource tracker (one per process) aside."""
    import psutil

    out = []
    for p in psutil.Process().children(recursive=True):
        try:
            if p.is_running() and "resource_tracker" not in " ".join(p.cmdline()):
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


@pytest.fixture(scope="module")
def batched(captures, tmp_path_factory):
    good, broken = captures
    out = tmp_path_factory.mktemp("batch") / "out"
    events = []
    t0 = time.perf_counter()
    doc = run_batch([*good, broken], out, ReconstructConfig(**CFG), BatchOptions(workers=2),
                    progress=events.append)  # fmt: skip
    seconds = time.perf_counter() - t0
    deadline = time.monotonic() + 10
    while _children() and time.monotonic() < deadline:  # the workers exit
        time.sleep(0.2)
    return out, doc, events, seconds


def _data_files(work: Path) -> dict:
    """Every output's bytes (JSON without timings), the report and logs aside."""
    out = {}
    for p in sorted(work.rglob("*")):
        rel = p.relative_to(work).as_posix()
        if not p.is_file() or rel.startswith(("report", "summary.json")) or rel.endswith(".log"):
            continue
        out[rel] = json.dumps(_strip(json.loads(p.read_text())), sort_keys=True) \
            if p.suffix == ".json" else p.read_bytes()  # fmt: skip
    return out


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in ("seconds", "peak_rss_mib")}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def test_capture_names_are_safe_and_unique(tmp_path):
    caps = [tmp_path / "a b", tmp_path / "x" / "A b", tmp_path / "c" / "capture.json",
            tmp_path / ".hidden", tmp_path / "ünï", tmp_path / "p..q",
            tmp_path / "a_b"]  # fmt: skip
    names = capture_names(caps)
    assert names == ["a_b", "A_b-2", "c", "_.hidden", "_n_", "p_q", "a_b-3"]
    assert all(check_id(n, "name") for n in names)


@pytest.mark.slow
def test_batch_equals_reconstruct_and_reports_failures(batched, captures, tmp_path):
    out, doc, events, seconds = batched
    good, broken = captures
    assert not _children(), "the cluster's worker processes outlived the batch"
    assert doc["counts"] == {"pending": 0, "done": 2, "skipped": 0, "failed": 1}
    assert doc["scheduler"] == "2 local worker processes"
    by = {e["name"]: e for e in doc["captures"]}
    assert list(by) == ["sphere_one", "b", "broken"]
    bad = by["broken"]
    assert bad["status"] == "failed" and bad["error_kind"] == "input"
    assert "capture.json" in bad["error"] and bad["error_chain"] is None
    # the good ones: byte for byte what reconstruct writes (timings aside)
    for cap, name in zip(good, ("sphere_one", "b"), strict=True):
        e = by[name]
        direct = tmp_path / name
        summary = reconstruct(cap, direct, ReconstructConfig(**CFG))
        assert e["status"] == "done" and e["error"] is None and 0 < e["seconds"] < seconds
        assert e["error_chain"] == summary["error_chain"]
        assert e["heldout_rms_mean"] == summary["heldout_rms_mean"] is not None
        mine, theirs = _data_files(out / name), _data_files(direct)
        assert set(mine) == set(theirs) and "model/textures/weights.exr" in mine
        assert "normals/svbrdf.json" in mine
        assert [k for k in mine if mine[k] != theirs[k]] == []
        s = json.loads((out / name / "summary.json").read_text())
        assert _strip(s) == _strip(summary)
        assert (out / name / "report.html").is_file()
    assert json.loads((out / "batch.json").read_text()) == json.loads(json.dumps(doc))
    # progress: each capture's stages and end, counted
    kinds = [(ev.capture, ev.kind) for ev in events]
    assert ("broken", "failed") in kinds and ("b", "done") in kinds
    # (stage events travel through the scheduler, not ordered with the results)
    assert {ev.stage for ev in events if ev.kind == "stage"} <= {*STAGES}
    assert events[-1].kind == "finished" and events[-1].finished == 3 == events[-1].total
    # the index links every finished report, with its error chain and held-out error
    page = (out / "index.html").read_text()
    assert 'href="sphere_one/report.html"' in page and 'href="b/report.html"' in page
    assert 'href="broken/report.html"' not in page
    assert f"{by['b']['error_chain']['NF']:.4f}" in page
    assert f"{by['b']['heldout_rms_mean']:.1%}" in page
    assert html.escape(bad["error"]) in page


@pytest.mark.slow
def test_rerun_skips_finished_captures(batched, captures):
    out, doc, _, _ = batched
    good, _ = captures
    before = {p: p.stat().st_mtime_ns for p in out.rglob("manifest.json")}
    again = run_batch(good, out, ReconstructConfig(**CFG), BatchOptions(workers=2))
    assert again["counts"]["skipped"] == 2 and again["counts"]["done"] == 0
    assert again["scheduler"].startswith("none")  # no cluster started
    assert before == {p: p.stat().st_mtime_ns for p in out.rglob("manifest.json")}
    first = {e["name"]: e for e in doc["captures"]}
    for e in again["captures"]:
        assert e["error_chain"] == first[e["name"]]["error_chain"]
    # a changed config or capture is not skipped at the batch level
    entry = next(e for e in again["captures"] if e["name"] == "b")
    work = out / "b"
    cfg = ReconstructConfig(**CFG).to_json()
    assert _up_to_date(work, entry, cfg, entry["fingerprint"]) is not None
    assert _up_to_date(work, entry, {**cfg, "basis": 3}, entry["fingerprint"]) is None
    assert _up_to_date(work, entry, cfg, "other") is None


def test_cli_batch_reports_a_failing_capture(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["batch", str(tmp_path / "missing"), "-o", str(out), "-k", "2", "--workers",
                 "1"])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert "missing: failed:" in err and "1 failed" in err
    doc = json.loads((out / "batch.json").read_text())
    assert doc["captures"][0]["status"] == "failed"
    assert main(["batch", "x", "-o", str(out), "-k", "2", "--workers", "1", "--scheduler",
                 "tcp://localhost:1"]) == 2  # fmt: skip
    assert "not both" in capsys.readouterr().err


def test_index_escapes_names_and_errors():
    doc = {"captures": [{"name": "a", "status": "failed", "error": "<b>&", "report": "a/r",
                         "error_chain": None}], "counts": {"failed": 1},
           "scheduler": "x", "seconds": 1.0, "lumitexel": "0"}  # fmt: skip
    page = index_html(doc)
    assert "&lt;b&gt;&amp;" in page and "<b>&" not in page and "href" not in page
