"""On a LocalCluster of 2 worker processes: the LM normal equations accumulated per chunk
and reduced in chunk order (bit-identical to the single-process Problem, in memory and
over a Zarr store, with a chunk's blocks split over several tasks); the chunked
clustering (growth phase per block, refits as StoreProblems) and the one-BRDF fit
bit-identical to the in-memory ones; the chunked held-out chain (the split written block
by block) equal to the in-memory one (the same fits; its measures, sums over blocks, to
1e-12 relative); a studio capture reconstructed on the workers with blocks of 64
lumitexels equal to the single-process run (labels, weights, bases, normals, model
textures bit for bit; RMS sums in another order, 1e-12 relative); a worker killed in a
task (Dask reruns it); a whole run killed after a stage and resumed, its workers under
the memory limit of --memory-budget."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import make_set

from lumitexel.brdf.lafortune import Lafortune
from lumitexel.cli import main
from lumitexel.clustering import Clustering, select_lumitexels
from lumitexel.fitting import fit_brdf
from lumitexel.kernels.lm import clamp_params, lm_solve, observed_fmax
from lumitexel.kernels.samples import CHUNK, Problem, prepare
from lumitexel.options import ReconstructConfig, ScaleOutOptions
from lumitexel.pipeline import reconstruct
from lumitexel.projection import SVBRDF
from lumitexel.scaleout import Chunked, DaskProblem, StoreProblem, _select, project_chunked
from lumitexel.store import write_store
from lumitexel.validation import split_samples


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cluster, Client(cluster) as c:  # fmt: skip
        yield c


def _problems(client, chunk=256):
    truth = Lafortune.modified_phong([0.15, 0.3, 0.1], [20.0])
    lt = make_set(truth, n=1500, k=10, seed=3, noise=0.01)
    lum, lum_w = prepare(lt, None)
    one, many = Problem(lt, lum, lum_w, 0.7, chunk), DaskProblem(client, lt, lum, lum_w, 0.7, chunk)
    one.fmax = many.fmax = observed_fmax(lt, lum)
    start = Lafortune.modified_phong([0.3, 0.3, 0.3], [8.0])
    return one, many, clamp_params(start.to_params()[None], one.fmax)


def test_chunk_sums_reduced_on_workers_equal_the_single_process_sums(client):
    one, many, params = _problems(client)
    for mode in (0, 1, 2):
        a, b = one.evaluate(params, mode), many.evaluate(params, mode)
        assert a[0] == b[0]
        for x, y in zip(a[1:], b[1:], strict=True):
            assert (x is None and y is None) or np.array_equal(x, y)


def test_lm_fit_on_workers_is_bit_identical(client):
    one, many, params = _problems(client)
    t0 = time.perf_counter()
    r1 = lm_solve(one, params.copy(), 30, 1e-10, 1e-10, [])
    t1 = time.perf_counter()
    r2 = lm_solve(many, params.copy(), 30, 1e-10, 1e-10, [])
    t2 = time.perf_counter()
    assert np.array_equal(r1[0], r2[0]) and r1[1] == r2[1] and r1[4] == r2[4]
    assert np.array_equal(r1[3], r2[3])
    print(f"LM {r1[4]} iterations: one process {t1 - t0:.3f} s, 2 workers {t2 - t1:.3f} s")


# ------------------------------------------------------------- the chunked capture
# the held-out stage is off: these tests are of the chunked path, not of the second fit
#: cluster_prior 0: the validated cluster prior (the single-process default) needs the set in
#: memory; a chunked run keeps the paper's projection (docs/projection.md), so the two are
#: compared with the prior off; robust off: the chunked robust rounds are
#: tests/test_scaleout_robust.py's (here they would only triple the normals stages)
CFG = dict(materials=2, texture_size=48, report_views=1, normal_iterations=1, heldout=False,
           cluster_prior="0", robust="off")  # fmt: skip
#: blocks of 64 lumitexels (the capture has ~700: 11 blocks); a budget so small that every
#: cluster refit runs as a StoreProblem, chunk by chunk on the workers
SCALE = dict(block=64, memory_budget=1e-3)


def test_select_is_select_lumitexels():
    from lumitexel.clustering import highlight_scores

    lt = make_set(Lafortune.modified_phong([0.2, 0.2, 0.2], [30.0]), n=900, k=8, seed=5)
    for size, seed in ((100, 0), (450, 7), (2000, 1)):
        ref = select_lumitexels(lt, size, seed)
        assert np.array_equal(_select(highlight_scores(lt), size, seed), ref)


def test_store_problem_sums_and_refit_equal_the_in_memory_ones(client, tmp_path):
    truth = Lafortune.modified_phong([0.15, 0.3, 0.1], [20.0])
    lt = make_set(truth, n=1200, k=10, seed=3, noise=0.01)
    ch = Chunked(client, write_store(lt, tmp_path / "s.zarr", block=100), 100,
                 memory_budget=1e-3, lm_chunk=256)  # fmt: skip
    idx = np.flatnonzero(np.arange(lt.n_lumitexels) % 3 != 1)  # a scattered "cluster"
    lum, lum_w = prepare(lt, idx)
    one, many = Problem(lt, lum, lum_w, 0.8, 256), StoreProblem(ch, idx, 0.8, 256)
    one.fmax = observed_fmax(lt, lum)
    assert many.fmax == one.fmax and np.array_equal(many.lum_w, lum_w)
    params = clamp_params(Lafortune.modified_phong([0.3, 0.3, 0.3], [8.0]).to_params()[None])
    for mode in (0, 1, 2):
        a, b = one.evaluate(params, mode), many.evaluate(params, mode)
        assert a[0] == b[0]
        for x, y in zip(a[1:], b[1:], strict=True):
            assert (x is None and y is None) or np.array_equal(x, y)
    # a refit too large for the budget: LM over the store, as fit_brdf on the set
    init = Lafortune.modified_phong([0.2, 0.25, 0.1], [12.0])
    ch.lm_chunk = CHUNK
    got = ch.refit(idx, init, 1.0)
    ref = fit_brdf(lt, idx, init=init, s=1.0).brdf
    assert np.array_equal(got.to_params(), ref.to_params())


def _same_fit(a, b):
    """Two FitResults: the BRDF and both covariances bit for bit."""
    assert np.array_equal(a.brdf.to_params(), b.brdf.to_params())
    assert np.array_equal(a.covariance, b.covariance)
    assert (a.robust_covariance is None) == (b.robust_covariance is None)
    assert a.robust_covariance is None or np.array_equal(a.robust_covariance, b.robust_covariance)


def test_chunked_clustering_and_one_brdf_fit_are_bit_identical(client, tmp_path):
    """cluster_chunked against cluster() on a set whose splitting subset is a fifth of it
    (so the growth phase assigns per block and refits every cluster over all lumitexels)
    with every refit a StoreProblem (tasks of 128 lumitexels); the one-BRDF fit of the
    1-RMS with and without its subset start, and a fit from the average start BRDF with
    chunks of 256 lumitexels cut into two tasks each: all bit for bit."""
    from lumitexel import cluster
    from lumitexel.projection import _one_rms
    from lumitexel.scaleout import ChunkedOps, cluster_chunked
    from lumitexel.synthetic import synthetic_lumitexels

    brdfs = [Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0]),
             Lafortune.modified_phong([0.1, 0.5, 0.1], [50.0]),
             Lafortune.modified_phong([0.1, 0.1, 0.5], [100.0])]  # fmt: skip
    lt = synthetic_lumitexels(brdfs, n_lumitexels=1500, noise=0.03, seed=3,
                              layout="random").lumitexels  # fmt: skip
    ch = Chunked(client, write_store(lt, tmp_path / "s.zarr", block=100), 100, memory_budget=1e-3)
    assert ch.part == 128
    opts = dict(materials=3, seed=4, subset=300)
    ref, got = cluster(lt, **opts), cluster_chunked(ch, **opts)
    assert any(h["step"] == "grown to all lumitexels" for h in ref.history)
    assert np.array_equal(ref.labels, got.labels)
    assert [b.to_json() for b in ref.brdfs] == [b.to_json() for b in got.brdfs]
    assert np.array_equal(ref.errors, got.errors) and np.array_equal(ref.counts, got.counts)
    assert [(h["step"], h["error"]) for h in ref.history] == \
           [(h["step"], h["error"]) for h in got.history]  # fmt: skip
    for a, b in zip(ref.covariances, got.covariances, strict=True):
        assert np.array_equal(a, b)
    # weighting "auto": the test's sums per block (to rounding), the same choice (this
    # set's multiplicative noise: relative, clustered in one task) and the same labels
    auto, auto_ch = cluster(lt, weighting="auto", **opts), cluster_chunked(ch, weighting="auto",
                                                                           **opts)  # fmt: skip
    t, t_ch = auto.parameters["weighting_test"], auto_ch.parameters["weighting_test"]
    assert t["choice"] == t_ch["choice"] == auto_ch.parameters["weighting"] == "relative"
    assert t_ch["delta"] == pytest.approx(t["delta"], rel=1e-12)
    assert np.array_equal(auto.labels, auto_ch.labels)
    # additive noise: the test keeps the uniform clustering, chunked (every step per block)
    rng = np.random.default_rng(1)
    sd = 0.03 * float(lt.reflectance.mean())
    noisy = lt.reflectance + rng.normal(0.0, sd, lt.reflectance.shape)
    add = dataclasses.replace(lt, reflectance=noisy.astype(np.float32))
    ch2 = Chunked(client, write_store(add, tmp_path / "a.zarr", block=100), 100,
                  memory_budget=1e-3)  # fmt: skip
    auto, auto_ch = cluster(add, weighting="auto", **opts), cluster_chunked(ch2, weighting="auto",
                                                                            **opts)  # fmt: skip
    assert auto.parameters["weighting"] == auto_ch.parameters["weighting"] == "uniform"
    assert np.array_equal(auto.labels, auto_ch.labels)
    assert [b.to_json() for b in auto.brdfs] == [b.to_json() for b in auto_ch.brdfs]
    ops = ChunkedOps(ch)
    for samples in (3000, 10**9):  # a subset start (the set has 2 x 3000 < S samples) or not
        assert lt.n_samples > 2 * 3000
        # the same BRDF bit for bit (projection._one_rms's steps in memory); its RMS is a
        # sum over blocks instead of over the set: equal to rounding (1e-12 relative)
        init = None
        if lt.n_samples > 2 * samples:
            k = max(1, int(samples * lt.n_lumitexels / lt.n_samples))
            init = fit_brdf(lt, select_lumitexels(lt, k, 0)).brdf
        one = fit_brdf(lt, init=init).brdf
        assert ops.one_brdf(samples, 0).to_json() == one.to_json()
        assert ops.one_rms(samples) == pytest.approx(_one_rms(lt, samples), rel=1e-12, abs=0)
    idx = np.flatnonzero(np.arange(lt.n_lumitexels) % 3 != 1)
    _same_fit(
        fit_brdf(lt, idx, chunk=256, robust_covariance=True),
        ch.fit(idx, None, 1, chunk=256, robust_covariance=True),
    )
    # the relative weighting is not chunked: one task over the whole set, the same result
    ref, got = (f(x, materials=2, seed=4, subset=300, weighting="relative")
                for f, x in ((cluster, lt), (cluster_chunked, ch)))  # fmt: skip
    assert np.array_equal(ref.labels, got.labels)
    assert [b.to_json() for b in ref.brdfs] == [b.to_json() for b in got.brdfs]


def test_chunked_heldout_chain_equals_the_in_memory_one(client, capture, tmp_path):
    """The held-out chain on the workers: the split written block by block (the same
    images, sets and rows as split_samples), the stages chunked over the training store:
    the same fits, so the same predictions; the measures are sums over blocks (1e-12)."""
    from lumitexel.capture import load_capture
    from lumitexel.heldout import heldout_chain
    from lumitexel.resample import resample
    from lumitexel.scaleout import ChunkedSplit, heldout_chunked

    st, _ = resample(load_capture(capture), texture_size=CFG["texture_size"],
                     store=tmp_path / "s.zarr")  # fmt: skip
    lt = st.load()
    cfg = ReconstructConfig(**CFG)
    ch = Chunked(client, st.path, 128, memory_budget=1e-3)
    split = ChunkedSplit(ch, 0.2, 0, tmp_path / "split")
    ref = split_samples(lt, 0.2, 0)
    assert split.summary() == ref.summary()
    assert np.array_equal(split.rows, ref.validation_in_train)
    for mine, theirs in ((split.train.store.load(), ref.train),
                         (split.validation.load(), ref.validation)):  # fmt: skip
        for name, x in theirs.arrays().items():
            assert np.array_equal(getattr(mine, name), x), name
    args = (cfg.cluster, cfg.project, cfg.normal_fit)
    want = heldout_chain(lt, *args, normals=True)
    got = heldout_chunked(ch, *args, normals=True, directory=tmp_path / "split2")
    assert not (tmp_path / "split2").exists()  # the split stores are removed
    assert got["split"] == want["split"]
    assert [s["stage"] for s in got["stages"]] == [s["stage"] for s in want["stages"]]
    for a, b in zip(want["stages"], got["stages"], strict=True):
        for side in ("train", "heldout"):
            for k, v in a[side].items():
                assert b[side][k] == pytest.approx(v, rel=1e-12, abs=0.0), (a["stage"], side, k)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    cap = tmp_path_factory.mktemp("cap") / "sphere"
    assert main(["synth", "sphere", "-o", str(cap), "--views", "10", "--resolution", "128", "96",
                 "--materials", "2", "--heldout", "1", "--seed", "1", "-q"]) == 0  # fmt: skip
    return cap


@pytest.fixture(scope="module")
def single(capture, tmp_path_factory):
    work = tmp_path_factory.mktemp("single") / "work"
    reconstruct(capture, work, ReconstructConfig(**CFG))
    return work


def _same_outputs(a: Path, b: Path):
    """The chunked run's outputs against the single-process run's: labels, weights,
    bases, normals and the model's textures bit for bit, the RMS figures to 1e-12."""
    ca, cb = Clustering.load(a / "cluster"), Clustering.load(b / "cluster")
    assert np.array_equal(ca.labels, cb.labels)
    assert [x.to_json() for x in ca.brdfs] == [x.to_json() for x in cb.brdfs]
    for stage in ("project", "normals"):
        sa, sb = SVBRDF.load(a / stage), SVBRDF.load(b / stage)
        assert np.array_equal(sa.labels, sb.labels) and np.array_equal(sa.weights, sb.weights)
        assert (sa.normals is None) == (sb.normals is None)
        assert sa.normals is None or np.array_equal(sa.normals, sb.normals)
        assert [[x.to_json() for x in basis] for basis in sa.bases] == \
               [[x.to_json() for x in basis] for basis in sb.bases]  # fmt: skip
        assert sa.fallback == sb.fallback and sa.rms.keys() == sb.rms.keys()
        for k in sa.rms:
            assert sb.rms[k] == pytest.approx(sa.rms[k], rel=1e-12, abs=0.0), (stage, k)
    files = sorted(p.relative_to(a / "model") for p in (a / "model").rglob("*") if p.is_file())
    assert files and files == sorted(p.relative_to(b / "model") for p in (b / "model").rglob("*")
                                     if p.is_file())  # fmt: skip
    for f in files:
        if f.suffix == ".exr" or f.suffix == ".npy":
            assert (a / "model" / f).read_bytes() == (b / "model" / f).read_bytes(), f


def test_reconstruct_on_the_scheduler_equals_the_single_process_run(client, capture, single,
                                                                    tmp_path):  # fmt: skip
    work = tmp_path / "work"
    scale = ScaleOutOptions(scheduler=client.scheduler.address, **SCALE)
    summary = reconstruct(capture, work, ReconstructConfig(**CFG), scale=scale)
    assert (work / "resample" / "lumitexels.zarr").is_dir()
    assert not (work / "resample" / "lumitexels.npz").exists()
    man = json.loads((work / "normals" / "manifest.json").read_text())
    assert man["summary"]["worker_peak_rss_mib"] > 0
    _same_outputs(single, work)
    ref = json.loads((single / "summary.json").read_text())
    assert summary["lumitexels"] == ref["lumitexels"] and summary["samples"] == ref["samples"]


def test_a_worker_killed_mid_run_is_replaced_and_the_result_is_unchanged(client, capture, single,
                                                                         tmp_path):  # fmt: skip
    from lumitexel.capture import load_capture
    from lumitexel.resample import resample

    st, _ = resample(load_capture(capture), texture_size=CFG["texture_size"],
                     store=tmp_path / "s.zarr")  # fmt: skip
    clus = Clustering.load(single / "cluster")
    marker = tmp_path / "killed"
    before = set(client.scheduler_info()["workers"])
    key, value = "LUMITEXEL_KILL_WORKER_ONCE", str(marker)
    client.run(lambda: os.environ.__setitem__(key, value))  # a lambda: sent by value
    try:
        sv = project_chunked(Chunked(client, st.path, 64), clus, ReconstructConfig(**CFG).project)
    finally:
        client.run(lambda: os.environ.pop(key, None))
    assert marker.exists()  # a worker did die in a task
    client.wait_for_workers(2, timeout=60)
    assert set(client.scheduler_info()["workers"]) != before  # and was replaced
    ref = SVBRDF.load(single / "project")
    assert np.array_equal(sv.weights, ref.weights) and np.array_equal(sv.labels, ref.labels)
    assert [[x.to_json() for x in b] for b in sv.bases] == \
           [[x.to_json() for x in b] for b in ref.bases]  # fmt: skip


def test_a_stopped_run_resumes_and_ends_equal(capture, single, tmp_path):
    work = tmp_path / "work"
    cmd = [sys.executable, "-m", "lumitexel", "reconstruct", str(capture), "-o", str(work),
           "--materials", "2", "--texture-size", "48", "--report-views", "1",
           "--normal-iterations", "1", "--cluster-prior", "0", "--robust", "off", "--workers", "2",
           "--memory-budget", "64", "-q"]  # fmt: skip
    env = {**os.environ, "LUMITEXEL_KILL_AFTER": "project"}
    proc = subprocess.Popen(cmd, env=env, start_new_session=True)
    try:
        assert proc.wait(timeout=600) == -signal.SIGKILL  # the whole run stops after project
    finally:
        try:  # its worker processes (same process group) go too
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert (work / "project" / "manifest.json").is_file()
    assert not (work / "normals").exists()
    # the local workers ran under Dask's memory limit from --memory-budget (64 + 768 MiB)
    man = json.loads((work / "project" / "manifest.json").read_text())["summary"]
    assert man["worker_memory_limit_mib"] == 64 + 768
    assert 0 < man["worker_peak_rss_mib"] < 64 + 768
    events = []
    reconstruct(capture, work, ReconstructConfig(**CFG), progress=events.append,
                scale=ScaleOutOptions(workers=2))  # fmt: skip
    skipped = {e.stage for e in events if e.kind == "skipped"}
    assert {"resample", "cluster", "project"} <= skipped and "normals" not in skipped
    _same_outputs(single, work)


def test_a_scheduler_whose_workers_have_less_memory_than_the_budget_is_named(client):
    from lumitexel.scaleout import open_client

    limits = [w["memory_limit"] for w in client.scheduler_info()["workers"].values()]
    budget = max(limits) / 2**20  # MiB: the workers' limits are below budget + 768 MiB
    c, local, where = open_client(scheduler=client.scheduler.address, memory_budget=budget)
    try:
        assert local is None and "2 worker(s) with a memory limit below" in where
    finally:
        c.close()
    c, _, where = open_client(scheduler=client.scheduler.address, memory_budget=1.0)
    c.close()
    assert where == f"scheduler {client.scheduler.address}"  # theirs are large enough


def test_scale_out_options_and_block_size():
    from lumitexel.errors import InputError
    from lumitexel.scaleout import BYTES_PER_SAMPLE, block_size

    assert not ScaleOutOptions().active  # the default: the single-process run
    assert ScaleOutOptions(workers=2).active and ScaleOutOptions(scheduler="tcp://h:1").active
    with pytest.raises(InputError, match="either a scheduler address or a number"):
        ScaleOutOptions(workers=2, scheduler="tcp://h:1").validate()
    with pytest.raises(InputError, match="memory_budget"):
        ScaleOutOptions.from_public({"memory_budget": -1.0}, "scale-out")
    # a block of b lumitexels with m samples each holds b m BYTES_PER_SAMPLE bytes
    assert block_size(100.0, 10.0) == int(100 * 2**20 / (BYTES_PER_SAMPLE * 10))
    assert block_size(1e-6, 10.0) == 64  # never below 64 lumitexels
    from lumitexel.scaleout import WORKER_BASE_MIB, worker_memory_limit

    assert worker_memory_limit(None) == "auto"  # Dask's default without a budget
    assert worker_memory_limit(100.0) == (100 + WORKER_BASE_MIB) * 2**20


def test_a_photometric_stereo_folder_on_the_workers_equals_the_single_run(client, tmp_path):
    from test_photometric import _sphere_folder

    (tmp_path / "ps").mkdir()
    _sphere_folder(tmp_path / "ps")
    cfg = dict(materials=1, report_views=1, normal_iterations=1, robust="off")  # (as CFG)
    reconstruct(tmp_path / "ps", tmp_path / "one", ReconstructConfig(**cfg))
    scale = ScaleOutOptions(scheduler=client.scheduler.address, block=500)
    reconstruct(tmp_path / "ps", tmp_path / "many", ReconstructConfig(**cfg), scale=scale)
    assert (tmp_path / "many" / "resample" / "lumitexels.zarr").is_dir()
    _same_outputs(tmp_path / "one", tmp_path / "many")
    # the held-out stage ran chunked (the split written block by block) and measured the same
    ha, hb = (json.loads((tmp_path / w / "heldout" / "heldout.json").read_text())
              for w in ("one", "many"))  # fmt: skip
    # 1, C, P, F, NF
    assert ha["split"] == hb["split"] and len(ha["stages"]) == len(hb["stages"]) == 5
    for a, b in zip(ha["stages"], hb["stages"], strict=True):
        for side in ("train", "heldout"):
            for k, v in a[side].items():
                assert b[side][k] == pytest.approx(v, rel=1e-12, abs=0.0), (a["stage"], side, k)
    assert not (tmp_path / "many" / "heldout" / "split").exists()


def test_resample_per_view_on_the_workers_writes_the_in_memory_set(client, capture, tmp_path):
    from lumitexel.capture import load_capture
    from lumitexel.resample import resample
    from lumitexel.scaleout import task_map

    cap = load_capture(capture)
    lt, s1 = resample(cap, texture_size=CFG["texture_size"])
    st, s2 = resample(cap, texture_size=CFG["texture_size"], store=tmp_path / "v.zarr",
                      block=100, map_views=task_map(client))  # fmt: skip
    got = st.load()
    for name, x in lt.arrays().items():
        assert np.array_equal(getattr(got, name), x), name
    assert s1.to_json() == s2.to_json()


def test_chunked_stages_take_the_single_process_steps(client, tmp_path):
    """project_chunked / fit_normals_chunked against project / fit_normals on a set whose
    PFA sample bound binds and whose ``cluster_normals="auto"`` test runs on a subset:
    labels, weights, bases and normals bit for bit, RMS to 1e-12 relative."""
    from lumitexel import cluster, fit_normals, project
    from lumitexel.scaleout import fit_normals_chunked

    lt = make_set(Lafortune.modified_phong([0.15, 0.3, 0.1], [20.0]), n=500, k=8, seed=3,
                  noise=0.01)  # fmt: skip
    ch = Chunked(client, write_store(lt, tmp_path / "s.zarr", block=64), 64)
    clus = cluster(lt, 2, seed=1)
    popts = dict(
        basis_size=3,
        pfa_iterations=5,
        pfa_samples=1200,
        few_sample_prior=True,
        pfa_active_set=True,
        cluster_prior="0",  # (as CFG)
    )
    nopts = dict(
        iterations=2,
        cluster_normals="auto",
        auto_samples=1500,
        starts="rushmeier",
        pfa_warm_start=True,
    )
    ref = project(lt, clus, **popts)
    got = project_chunked(ch, clus, **popts)
    ref_n, got_n = fit_normals(lt, ref, **nopts), fit_normals_chunked(ch, got, **nopts)
    assert "subset_lumitexels" in ref_n.parameters["normal_fit_clustering"]
    assert ref_n.parameters == got_n.parameters
    for a, b in ((ref, got), (ref_n, got_n)):
        assert np.array_equal(a.labels, b.labels) and np.array_equal(a.weights, b.weights)
        assert [[x.to_json() for x in basis] for basis in a.bases] == \
               [[x.to_json() for x in basis] for basis in b.bases]  # fmt: skip
        assert a.fallback == b.fallback and a.rms.keys() == b.rms.keys()
        for k in a.rms:
            assert b.rms[k] == pytest.approx(a.rms[k], rel=1e-12, abs=0.0), k
    assert np.array_equal(ref_n.normals, got_n.normals)


def test_chunked_lobe_incidence_auto_takes_the_single_process_steps(client, tmp_path):
    """choose_incidence over the store: the same held-out images, the same candidates'
    errors and the same choice as in memory; the normal fit that makes it, bit for bit."""
    from lumitexel import cluster, fit_normals, project
    from lumitexel.options import ProjectOptions
    from lumitexel.projection import SetOps, choose_incidence
    from lumitexel.scaleout import ChunkedOps, fit_normals_chunked

    lt = make_set(Lafortune.modified_phong([0.15, 0.3, 0.1], [20.0]), n=500, k=8, seed=3,
                  noise=0.01)  # fmt: skip
    lt.image = np.random.default_rng(4).integers(0, 6, lt.n_samples).astype(np.int32)
    ch = Chunked(client, write_store(lt, tmp_path / "s.zarr", block=64), 64)
    clus = cluster(lt, 2, seed=1)
    popts = dict(basis_size=3, pfa_iterations=5, pfa_lumitexels=150, cluster_prior="0",
                 lobe_incidence="auto")  # fmt: skip
    opts = ProjectOptions(**popts)
    ref, got = (
        choose_incidence(SetOps(lt), clus, opts),
        choose_incidence(ChunkedOps(ch), clus, opts),
    )
    assert len(ref[1]["candidates"]) == 2 and ref[1]["validation"]["validation_samples"] > 0
    assert ref == got
    a = fit_normals(lt, project(lt, clus, **popts), iterations=1)
    b = fit_normals_chunked(ch, project_chunked(ch, clus, **popts), iterations=1)
    assert a.parameters == b.parameters and "incidence_choice" in a.parameters
    assert np.array_equal(a.weights, b.weights) and np.array_equal(a.normals, b.normals)


def test_options_the_chunked_normal_fit_cannot_honour_are_refused():
    from lumitexel.errors import InputError
    from lumitexel.options import NormalOptions
    from lumitexel.scaleout import fit_normals_chunked

    sv = SVBRDF(np.zeros(1, np.int32), [[Lafortune.modified_phong([0.2] * 3, [9.0])]],
                np.ones((1, 1), np.float32))  # fmt: skip
    for field, value in (("weighting", "observed"), ("refit_weighting", "relative")):
        opts = NormalOptions(**{field: value})
        with pytest.raises(InputError, match=f"normal_fit.{field}: only"):
            fit_normals_chunked(None, sv, opts)
    with pytest.raises(InputError, match="normal_fit.robust_shadows: not with"):
        fit_normals_chunked(None, sv, NormalOptions(robust_shadows=True))


def test_the_angle_validation_split_is_refused_in_a_chunked_projection(client, tmp_path):
    """``validation_split="angle"`` needs every sample's angle at once (a global
    quantile): a chunked projection refuses it instead of validating on views."""
    from lumitexel import cluster
    from lumitexel.errors import InputError

    lt = make_set(Lafortune.modified_phong([0.15, 0.3, 0.1], [20.0]), n=200, k=8, seed=3,
                  noise=0.01)  # fmt: skip
    lt.image = np.random.default_rng(4).integers(0, 6, lt.n_samples).astype(np.int32)
    ch = Chunked(client, write_store(lt, tmp_path / "s.zarr", block=64), 64)
    clus = cluster(lt, 2, seed=1)
    with pytest.raises(InputError, match="validation_split"):
        project_chunked(ch, clus, basis_size=3, pfa=False, validation_split="angle")
