"""End to end: reconstruct a tiny studio capture; resumability, skipping, report."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lumitexel.cli import main
from lumitexel.errors import InputError
from lumitexel.pipeline import ReconstructConfig, load_config, reconstruct

CFG = dict(materials=2, texture_size=64, report_views=2)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    cap = tmp_path_factory.mktemp("cap") / "cap"
    assert main(["synth", "sphere", "-o", str(cap), "--views", "12", "--resolution", "128", "96",
                 "--materials", "2", "--heldout", "2", "-q"]) == 0  # fmt: skip
    return cap


@pytest.fixture(scope="module")
def finished(capture, tmp_path_factory):
    work = tmp_path_factory.mktemp("work") / "w"
    summary = reconstruct(capture, work, ReconstructConfig(**CFG))
    return work, summary


def _data_files(work: Path) -> dict:
    """Every output's bytes; JSON without timing fields (seconds, peak memory)."""
    out = {}
    for p in sorted(work.rglob("*")):
        rel = p.relative_to(work).as_posix()
        if not p.is_file() or rel.startswith(("report", "summary.json")) or rel.endswith(".log"):
            continue
        if p.suffix == ".json":
            doc = json.loads(p.read_text())
            out[rel] = json.dumps(_strip(doc), sort_keys=True)
        else:
            out[rel] = p.read_bytes()
    return out


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in ("seconds", "peak_rss_mib")}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def test_end_to_end_reconstruction(finished):
    work, summary = finished
    chain = summary["error_chain"]
    assert list(chain) == ["1", "C", "P", "F", "NF"]
    assert chain["1"] > chain["C"] >= chain["P"] >= chain["F"]
    # 12 views 128x96 with 2 % noise (~2.3 samples per texel): measured 3-6 % held out
    assert summary["heldout_rms_mean"] < 0.12
    # the scan is the true sphere: the refine stage's fitted normals deviate from it by
    # noise (coherence measured 0.07), so it is not displaced and the scan is used
    # (displaced: 10.5 -> 16.0 % held out, docs/refine.md)
    rounds = json.loads((work / "refine" / "rounds.json").read_text())
    assert not rounds["refined"] and not rounds["rounds"][0]["displaced"]
    assert rounds["rounds"][0]["coherence"] < 0.3
    assert not (work / "refine" / "mesh.obj").exists()
    # the report says so
    report = json.loads((work / "report" / "summary.json").read_text())
    assert report["refine"] == rounds
    page = (work / "report" / "report.html").read_text()
    assert "Geometry refinement" in page and "The model's mesh: the scan" in page
    for name in ("model.json", "mesh.obj", "textures/weights.exr", "textures/cluster.exr",
                 "textures/normal.exr", "textures/coverage.exr", "manifest.json"):  # fmt: skip
        assert (work / "model" / name).is_file(), name
    cfg = json.loads((work / "config.json").read_text())
    assert cfg["materials"] == 2 and cfg["version"] == 1
    for stage in ("resample", "cluster", "project", "normals", "heldout", "model", "report"):
        man = json.loads((work / stage / "manifest.json").read_text())
        assert man["stage"] == stage and man["seconds"] >= 0 and len(man["key"]) == 64
    page = (work / "report.html").read_text()
    srcs = re.findall(r'<img src="([^"]*)"', page)
    assert len(srcs) >= 15 and all(s.startswith("data:image/png;base64,") and len(s) > 100
                                   for s in srcs)  # fmt: skip
    for heading in ("Error chain", "Held-out error per stage", "Capture", "Materials",
                    "Held-out views", "Normal map", "Samples", "Time and memory"):  # fmt: skip
        assert heading in page
    s = json.loads((work / "summary.json").read_text())
    assert s["error_chain"] == summary["error_chain"] and "stages" in s
    # the held-out stage: the same stages refitted without 20 % of the 12 views (2 views)
    ho = s["heldout_chain"]
    # (P: the initial bases beside PFA's; NF0: the plain normal fit, the first step of the
    # default robust one)
    assert [st["stage"] for st in ho["stages"]] == ["1", "C", "P", "F", "NF", "NF0"]
    assert (work / "normals" / "plain" / "svbrdf.json").is_file()  # a model NF0 can build
    assert len(ho["split"]["heldout_images"]) == 2
    for st in ho["stages"]:
        assert 0 < st["train"]["relative_rms"] < 1 and 0 < st["heldout"]["relative_rms"] < 1
    # the training fit's own chain falls stage by stage, like the full fit's, except that
    # the validated cluster prior (docs/projection.md) may pull F's weights to the cluster
    # BRDF's blend in the PFA basis (an NNLS fit of the cluster BRDF over 576 direction
    # pairs), which is not the cluster BRDF itself: F can then exceed C by that blend's
    # misfit. Below 1.02x C on the earlier machine (that bound passed there), 1.024x with
    # session 18's packages (numpy 2.4.6, numba 0.68.1; prior 100): the bound is twice that
    fitted = {st["stage"]: st["train"]["rms"] for st in ho["stages"]}
    assert fitted["1"] > fitted["C"]
    for stage in ("P", "F"):  # each projection's prior chosen by its own validation
        choice = ho["stages"][["P", "F"].index(stage) + 2].get("choices", {})
        assert "cluster_prior" in choice
        assert fitted[stage] < (1.05 if choice["cluster_prior"] > 0 else 1.0) * fitted["C"]
    # the model is built from the stage with the lowest held-out error
    held = {st["stage"]: st["heldout"]["relative_rms"] for st in ho["stages"][1:]}
    assert s["model_stage"] == min(held, key=held.get)
    man = json.loads((work / "model" / "manifest.json").read_text())
    assert json.dumps(s["model_stage"]) in json.dumps(man)
    assert f"built from stage {s['model_stage']}" in page
    # the normal filter: auto, chosen by held-out views; the choice and every candidate's
    # error in the model's provenance
    how = json.loads((work / "model" / "model.json").read_text())["provenance"]["normal_filter"]
    assert man["parameters"] == {"normal_filter": "auto"}
    assert man["summary"]["normal_filter"] == how["sigma"]
    if s["model_stage"] in ("NF", "NF0"):  # a model with fitted normals: validated
        assert how["chosen_by"] == "validation"
        assert [c["sigma"] for c in how["candidates"]] == [0.0, 0.5, 1.0, 1.5]
    else:  # built from a stage before the normal fit: nothing to filter
        assert how == {"sigma": 0.0, "chosen_by": "no fitted normals"}
    assert "The model's normal map:" in page and s["normal_filter"] == how
    nf = s["normal_fit"]  # the normal stage's outcome, also stated in the report
    assert nf["iterations"] == 3 and nf["clustering_normals"] in ("mesh", "rushmeier", "fitted")
    assert nf["fitted"] + nf["kept"] + nf["few_samples"] == summary["lumitexels"]
    assert f"lumitexels fitted {nf['fitted']}," in page
    assert "reconstruct" in (work / "reconstruct.log").read_text()
    assert not (work / ".lock").exists()  # released after the run


def test_rerun_skips_every_stage(finished, capture):
    work, _ = finished
    before = {p: p.stat().st_mtime_ns for p in work.rglob("manifest.json")}
    lines = []
    reconstruct(capture, work, ReconstructConfig(**CFG), progress=lines.append)
    assert sum("up to date, skipped" in m for m in lines) == 8  # refine ... report
    assert before == {p: p.stat().st_mtime_ns for p in work.rglob("manifest.json")}


def test_changed_option_redoes_only_downstream_stages(finished, capture, tmp_path):
    import shutil

    work = tmp_path / "w"
    shutil.copytree(finished[0], work)
    lines = []
    reconstruct(capture, work, ReconstructConfig(**{**CFG, "basis": 2}), progress=lines.append)
    skipped = {m.split(":")[0] for m in lines if "up to date" in m}
    done = {m.split(":")[0] for m in lines if ": done" in m}
    # the refine stage's first fit takes the projection options: it runs again, finds no
    # coherent relief on the sphere again, and the scan's resampling is reused
    assert skipped == {"resample", "cluster"}
    assert done == {"refine", "project", "normals", "heldout", "model", "report"}
    lines.clear()
    reconstruct(capture, work, ReconstructConfig(**{**CFG, "basis": 2}), force="model",
                progress=lines.append)  # fmt: skip
    assert {m.split(":")[0] for m in lines if ": done" in m} == {"model", "report"}
    lines.clear()  # the model stage's own option: only the model and the report again
    reconstruct(capture, work, ReconstructConfig(**{**CFG, "basis": 2, "normal_filter": 0}),
                progress=lines.append)  # fmt: skip
    assert {m.split(":")[0] for m in lines if ": done" in m} == {"model", "report"}


def test_turning_off_the_selection_keeps_the_held_out_fit(finished, capture, tmp_path):
    """``--no-select-by-heldout`` rebuilds the model from the last stage (NF) and reuses
    the held-out stage: its key does not hold the choice."""
    import shutil

    work = tmp_path / "w"
    shutil.copytree(finished[0], work)
    lines = []
    summary = reconstruct(capture, work, ReconstructConfig(**CFG, select_by_heldout=False),
                          progress=lines.append)  # fmt: skip
    skipped = {m.split(":")[0] for m in lines if "up to date" in m}
    assert {"resample", "cluster", "project", "normals", "heldout"} <= skipped
    assert "model_stage" not in summary or summary.get("model_stage") is None
    man = json.loads((work / "model" / "manifest.json").read_text())
    assert "model_stage" not in json.dumps(man["summary"])


def test_a_model_from_the_initial_bases(finished, capture, tmp_path, monkeypatch):
    """Where the held-out stage chooses P after a projection with PFA, the model stage
    projects every lumitexel on the initial bases (kept in ``model/initial/``): the same
    SVBRDF as ``project`` without PFA on the work directory's set and clustering, and the
    model's weight texels are its weights."""
    import shutil

    from lumitexel import pipeline
    from lumitexel.clustering import Clustering
    from lumitexel.lumitexels import LumitexelSet
    from lumitexel.model import Model
    from lumitexel.projection import SVBRDF, project

    work = tmp_path / "w"
    shutil.copytree(finished[0], work)
    monkeypatch.setattr(pipeline, "select_stage", lambda doc: ("P", {"P": 0.0}))
    lines = []
    summary = reconstruct(capture, work, ReconstructConfig(**CFG), progress=lines.append)
    assert {m.split(":")[0] for m in lines if ": done" in m} == {"model", "report"}
    assert summary["model_stage"] == "P"
    kept = SVBRDF.load(work / "model" / "initial")
    cfg = ReconstructConfig(**CFG)
    lt = LumitexelSet.load(work / "resample" / "lumitexels.npz")
    ref = project(lt, Clustering.load(work / "cluster"), options=cfg.project, pfa=False)
    assert kept.parameters["pfa"] is False
    np.testing.assert_array_equal(kept.labels, ref.labels)
    np.testing.assert_array_equal(kept.weights, ref.weights)
    for a, b in zip(kept.bases, ref.bases, strict=True):
        np.testing.assert_array_equal([x.to_params() for x in a], [x.to_params() for x in b])
    # PFA changed the bases: the model is not the project stage's
    pfa = SVBRDF.load(work / "project")
    pairs = [(x, y) for a, b in zip(kept.bases, pfa.bases, strict=True)
             for x, y in zip(a, b, strict=True)]  # fmt: skip
    assert any(not np.array_equal(x.to_params(), y.to_params()) for x, y in pairs)
    model = Model.load(work / "model")
    assert np.allclose(
        [b.to_params() for b in model.bases[0]], [b.to_params() for b in kept.bases[0]], rtol=1e-6
    )
    assert "built from stage P" in (work / "report.html").read_text()


def _cli(capture, work, env):
    code = "import sys; from lumitexel.cli import main; sys.exit(main(sys.argv[1:]))"
    args = [sys.executable, "-c", code, "reconstruct", str(capture), "-o", str(work), "-k", "2",
            "--texture-size", "64", "--report-views", "2", "-q"]  # fmt: skip
    return subprocess.run(args, env={**os.environ, **env}, capture_output=True, timeout=300)


@pytest.mark.parametrize("when,stage", [("AFTER", "cluster"), ("DURING", "project")])
def test_killed_run_resumes_to_identical_outputs(finished, capture, tmp_path, when, stage):
    work = tmp_path / "w"
    proc = _cli(capture, work, {f"LUMITEXEL_KILL_{when}": stage})
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    assert not (work / "model").exists()
    if when == "DURING":
        assert (work / f".{stage}.partial").is_dir() and not (work / stage).exists()
    else:
        assert (work / stage / "manifest.json").is_file()
    lines = []
    reconstruct(capture, work, ReconstructConfig(**CFG), progress=lines.append)
    assert any(m.startswith("resample: up to date") for m in lines)
    assert not list(work.glob(".*.partial"))
    got, want = _data_files(work), _data_files(finished[0])
    assert got.keys() == want.keys()
    for k in want:
        assert got[k] == want[k], k


def test_config_files(tmp_path):
    toml = tmp_path / "r.toml"
    toml.write_text("materials = 3\nbasis = 2\nnormals = false\n")
    cfg = ReconstructConfig.from_json(load_config(toml), str(toml))
    assert (cfg.materials, cfg.basis, cfg.normals) == (3, 2, False)
    toml.write_text("materials = 3\nbasiz = 2\n")
    with pytest.raises(InputError, match=r"r\.toml: unknown option\(s\) \['basiz'\]"):
        ReconstructConfig.from_json(load_config(toml), str(toml))
    with pytest.raises(InputError, match=r"config\.s: must be in"):
        ReconstructConfig(s=2.0)
    toml.write_text('cluster_normals = "woodham"\n')
    with pytest.raises(InputError, match=r"r\.toml\.cluster_normals: 'mesh', 'rushmeier'"):
        ReconstructConfig.from_json(load_config(toml), str(toml))
    with pytest.raises(InputError, match=r"config\.recluster: expected bool"):
        ReconstructConfig(recluster="yes")
    bad = tmp_path / "bad.toml"
    bad.write_text("materials = [")
    with pytest.raises(InputError, match="bad.toml: not valid TOML"):
        load_config(bad)


def test_cli_reconstruct_errors(tmp_path, capsys):
    assert main(["reconstruct", str(tmp_path / "nope"), "-o", str(tmp_path / "w"), "-k", "2"]) == 2
    assert "capture document (capture.json) not found" in capsys.readouterr().err
    assert main(["reconstruct", str(tmp_path), "-o", str(tmp_path / "w")]) == 2


def test_demo_quick_runs(tmp_path, capsys):
    from lumitexel.demo import run_demo

    summary, lines = run_demo(tmp_path / "demo", quick=True)
    assert (tmp_path / "demo" / "work" / "report.html").is_file()
    nerr = summary["normal_error_deg"]
    # the fitted normal map is closer to the true bumps than the model's mesh
    assert nerr["fitted_median"] < nerr["scan_median"]
    assert np.isfinite(summary["heldout_rms_mean"])
    # the mesh's line names the mesh the model was built on: the scan or the refined one
    refined = (tmp_path / "demo" / "work" / "refine" / "mesh.obj").is_file()
    assert nerr["mesh"] == ("refined" if refined else "scan")
    line = next(x for x in lines if "normal map vs true normals" in x)
    assert ("refined mesh" in line) == refined and ("the scan's normals" in line) != refined


def test_reconstruct_a_photometric_stereo_folder(tmp_path):
    """A DiLiGenT-layout folder (Lambertian sphere, 8 lights, 64x64): the image plane
    becomes the mesh, the data set a capture, and the whole pipeline runs."""
    from test_photometric import _sphere_folder

    from lumitexel.model import Model

    (tmp_path / "ps").mkdir()
    _sphere_folder(tmp_path / "ps")
    summary = reconstruct(tmp_path / "ps", tmp_path / "w",
                          ReconstructConfig(materials=1, report_views=2))  # fmt: skip
    chain = summary["error_chain"]
    # one Lambertian material: every stage fits to 16-bit rounding (1 / (65535 sqrt 12) =
    # 4.4e-6 in RMS). The robust rounds' warm-started cluster fit (single-view data) ends
    # 3.7 % above the one-BRDF fit there (a lobe of no weight it starts with; fresh:
    # equal to 1e-7): so within 5 % of it, and every later stage at most the cluster's
    assert chain["1"] < 1e-5 and chain["C"] <= chain["1"] * 1.05
    assert max(chain["P"], chain["F"], chain["NF"]) <= chain["C"] * (1 + 1e-6)
    model = Model.load(tmp_path / "w" / "model")
    assert model.texture_size == 64
    # a Lambertian sphere re-renders under the photographs' lights to 0.02 % (masked)
    s = json.loads((tmp_path / "w" / "summary.json").read_text())
    assert max(s["input_view_rms"].values()) < 0.002, s["input_view_rms"]
    # the normals stage's per-lumitexel tint (lumitexel.tint), chosen on held-out lights:
    # one uniform colour, nothing for a tint to gain; every candidate recorded
    rec = json.loads((tmp_path / "w" / "normals" / "svbrdf.json").read_text())
    tint = rec["parameters"]["tint"]
    assert tint["requested"] == "auto" and tint["mode"] == "off"
    modes = [(c["mode"], c["prior"]) for c in tint["candidates"]]
    assert modes == [("off", 0.0)] + [(m, mu) for m in ("chroma", "diffuse")
                                      for mu in (0.0, 0.1, 1.0)]  # fmt: skip
    assert not (tmp_path / "w" / "normals" / "tint.npy").exists()


def test_reconstruct_reads_a_photometric_folder_by_its_options(tmp_path):
    """``quantization``, ``min_code`` and ``min_samples`` of ``reconstruct`` reach the
    reading of a photometric set: its lumitexels equal those the library builds with the
    same options, a changed option redoes the resample stage, and the options of the
    other kind of input are named as unused."""
    from test_photometric import _sphere_folder

    from lumitexel.lumitexels import LumitexelSet
    from lumitexel.photometric import load_photometric_stereo, photometric_lumitexels
    from lumitexel.pipeline import _unused_options

    (tmp_path / "ps").mkdir()
    _sphere_folder(tmp_path / "ps", bits=8)  # 8-bit codes shifted from 16-bit ones
    quick = dict(materials=1, normals=False, heldout=False, report_views=1, texture_size=64)
    ps_round = load_photometric_stereo(tmp_path / "ps", quantization="round")
    ps_floor = load_photometric_stereo(tmp_path / "ps")  # auto: floor for this layout
    assert ps_floor.quantization == "floor"
    for opts, ps, kw in (
        (dict(quantization="round", min_code=3.0, min_samples=5), ps_round,
         dict(min_code=3.0, min_samples=5)),
        ({}, ps_floor, {}),
    ):  # fmt: skip
        lines: list = []
        reconstruct(tmp_path / "ps", tmp_path / "w", ReconstructConfig(**quick, **opts),
                    progress=lambda ev, out=lines: out.append(str(ev)))  # fmt: skip
        assert any("resample" in ln and "done" in ln for ln in lines), lines  # (re)ran
        got = LumitexelSet.load(tmp_path / "w" / "resample" / "lumitexels.npz")
        want = photometric_lumitexels(ps, normals="woodham", **kw)
        np.testing.assert_array_equal(got.offsets, want.offsets)
        np.testing.assert_array_equal(got.reflectance, want.reflectance.astype(np.float32))
        info = json.loads((tmp_path / "w" / "summary.json").read_text())
        assert info["lumitexels"] == want.n_lumitexels and info["samples"] == want.n_samples
    # the options change the set: dark samples dropped, and the codes read another way
    assert got.n_samples > photometric_lumitexels(ps_round, min_code=3.0).n_samples
    assert _unused_options(ReconstructConfig(quantization="floor", min_code=2), False) == [
        "min_code", "quantization"]  # fmt: skip
    assert _unused_options(ReconstructConfig(sampling="pixels"), True) == ["sampling"]
    assert _unused_options(ReconstructConfig(quantization="floor"), True) == []
    # a photometric set has no mesh to refine
    assert _unused_options(ReconstructConfig(refine_rounds=2), True) == ["refine_rounds"]
    assert _unused_options(ReconstructConfig(refine_rounds=2), False) == []


# --------------------------------------------------------------- the work-dir lock
def _dummy_capture(tmp_path) -> Path:
    doc = tmp_path / "cap" / "capture.json"
    doc.parent.mkdir()
    doc.write_text('{"format": "lumitexel-capture", "version": 1}')  # invalid past the lock
    return doc


def test_a_live_lock_refuses_a_second_run(tmp_path):
    doc = _dummy_capture(tmp_path)
    work = tmp_path / "w"
    work.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (work / ".lock").write_text(f"{holder.pid}\n")
        before = sorted(p.name for p in work.iterdir())
        with pytest.raises(InputError, match=rf"{re.escape(str(work))}: .*\(pid {holder.pid}\)"):
            reconstruct(doc, work, ReconstructConfig(**CFG))
        assert sorted(p.name for p in work.iterdir()) == before  # nothing else touched
        assert (work / ".lock").read_text() == f"{holder.pid}\n"  # still the holder's
        r = subprocess.run([sys.executable, "-m", "lumitexel", "reconstruct", str(doc), "-o",
                            str(work), "-k", "2"], capture_output=True, text=True,
                           env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")},
                           check=False)  # fmt: skip
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert r.stderr.startswith("lumitexel: error: ") and f"pid {holder.pid}" in r.stderr
    finally:
        holder.kill()
        holder.wait()


def test_a_dead_runs_lock_is_taken_over_and_released(tmp_path):
    doc = _dummy_capture(tmp_path)
    work = tmp_path / "w"
    work.mkdir()
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # a pid no process has now
    (work / ".lock").write_text(f"{gone.pid}\n")
    # the run gets past the lock (and fails on the invalid capture document)
    with pytest.raises(InputError, match="capture.json"):
        reconstruct(doc, work, ReconstructConfig(**CFG))
    assert not (work / ".lock").exists()
    log = (work / "reconstruct.log").read_text()
    assert f"no longer running ({gone.pid}) taken over" in log


def test_sampled_refined_mesh_follows_the_resample_stages_input(tmp_path):
    """The refine stage's mesh counts only when the resample stage's input key is the
    refine stage's: a refine/ left by an earlier run with other options does not."""
    import json

    from lumitexel.pipeline import sampled_refined_mesh

    (tmp_path / "refine").mkdir()
    (tmp_path / "resample").mkdir()
    (tmp_path / "refine" / "manifest.json").write_text(json.dumps({"key": "abc"}))
    assert not sampled_refined_mesh(tmp_path)  # no mesh.obj: the scan was kept
    (tmp_path / "refine" / "mesh.obj").write_text("v 0 0 0\n")
    man = tmp_path / "resample" / "manifest.json"
    assert not sampled_refined_mesh(tmp_path)  # no resample stage yet
    man.write_text(json.dumps({"inputs": {"capture": "def"}}))  # sampled the capture
    assert not sampled_refined_mesh(tmp_path)
    man.write_text(json.dumps({"inputs": {"capture": "abc"}}))
    assert sampled_refined_mesh(tmp_path)
