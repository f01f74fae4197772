"""The robust normal fit chunked (lumitexel.scaleout.fit_normals_robust_chunked) against
the single-process one (lumitexel.robust.fit_normals_robust): the exact median / MAD of
values in blocks equal to NumPy's bit for bit; on a LocalCluster of 2 worker processes
and blocks of 150 lumitexels, the held-out chain's robust fit on its training split: the
robust SVBRDF and its plain first step (labels, weights, bases, normals), the scales,
the samples left out (in all and per lumitexel) bit for bit, the kept samples' mean
weight (a mean of block sums) and the RMS figures (sums per block) to 1e-12 relative;
the chain's measures (NF and NF0) to 1e-12 relative; the scratch stores removed."""

import numpy as np
import pytest
from conftest import make_set

from lumitexel import Lafortune, LumitexelSet
from lumitexel.options import ClusterOptions, NormalOptions, ProjectOptions
from lumitexel.robust import (
    mad_scale,
    mad_scale_of_blocks,
    median_of_blocks,
    rank_pass,
    select_ranks,
)


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cluster, Client(cluster) as c:  # fmt: skip
        yield c


def test_median_and_mad_of_blocks_are_numpys_bit_for_bit():
    """Random data (Cauchy, Gaussian, rounded to many ties, half zeros of both signs) cut
    into blocks (some empty) at random; brackets gathered at 1, 7, 100 and 65536 values
    (from four radix passes down to none): the medians, MAD scales and order statistics
    equal NumPy's exactly."""
    rng = np.random.default_rng(0)
    for trial in range(60):
        n = int(rng.integers(1, 3000))
        x = rng.standard_cauchy(n) * 0.05 if trial % 4 == 0 else rng.normal(size=n)
        if trial % 4 == 2:
            x = np.round(x, 1)
        if trial % 4 == 3:
            x[: n // 2] = 0.0
            x[: n // 4] = -0.0
        blocks = np.split(x, np.sort(rng.integers(0, n, int(rng.integers(0, 6)))))

        def each(center, queries, blocks=blocks):
            return [rank_pass(b, center, queries) for b in blocks]

        gather = int(rng.choice([1, 7, 100, 1 << 16]))
        assert median_of_blocks(each, n, None, gather) == np.median(x)
        assert mad_scale_of_blocks(each, n, gather) == mad_scale(x)
        ranks = rng.integers(0, n, 3)
        assert select_ranks(each, n, ranks, None, gather) == [float(v) for v in np.sort(x)[ranks]]


def _set():
    """300 glossy lumitexels of 12 samples (one per image), 8 % of the samples made
    outliers (x0.05: cast shadow, x3: interreflection)."""
    lt = make_set(Lafortune.modified_phong([0.15, 0.3, 0.1], [20.0]), n=300, k=12, seed=3,
                  noise=0.01)  # fmt: skip
    rng = np.random.default_rng(0)
    refl = lt.reflectance.copy()
    bad = rng.random(lt.n_samples) < 0.08
    refl[bad] *= rng.choice(np.float32([0.05, 3.0]), bad.sum())[:, None]
    image = np.tile(np.arange(12, dtype=np.int32), lt.n_lumitexels)
    return LumitexelSet(**{**lt.arrays(), "reflectance": refl, "image": image})


def _same_svbrdf(a, b):
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.weights, b.weights)
    assert np.array_equal(a.normals, b.normals)
    assert [[x.to_json() for x in basis] for basis in a.bases] == \
           [[x.to_json() for x in basis] for basis in b.bases]  # fmt: skip
    assert a.fallback == b.fallback and a.rms.keys() == b.rms.keys()
    for k in a.rms:
        assert b.rms[k] == pytest.approx(a.rms[k], rel=1e-12, abs=0.0), k


@pytest.mark.parametrize("clustering", ["auto", "warm"])
def test_the_chunked_heldout_chain_runs_the_robust_fit_of_the_single_process(
    client, tmp_path, monkeypatch, clustering
):
    from lumitexel import heldout, scaleout
    from lumitexel.heldout import heldout_chain
    from lumitexel.scaleout import Chunked, heldout_chunked
    from lumitexel.store import write_store

    lt = _set()
    ch = Chunked(client, write_store(lt, tmp_path / "s.zarr", block=150), 150)
    args = (ClusterOptions(materials=2, seed=1),
            ProjectOptions(basis_size=2, pfa_iterations=2, cluster_prior="0"),
            NormalOptions(iterations=1, cluster_normals="mesh", robust="auto",
                          robust_rounds=2, robust_clustering=clustering))  # fmt: skip
    fits = {}

    def recording(name, fit):
        def run(*a, **k):
            fits[name] = fit(*a, **k)
            return fits[name]

        return run

    monkeypatch.setattr(heldout, "fit_normals_robust",
                        recording("one", heldout.fit_normals_robust))  # fmt: skip
    monkeypatch.setattr(scaleout, "fit_normals_robust_chunked",
                        recording("chunked", scaleout.fit_normals_robust_chunked))  # fmt: skip
    want = heldout_chain(lt, *args)
    got = heldout_chunked(ch, *args, directory=tmp_path / "split")
    assert not (tmp_path / "split").exists()  # the split and the robust rounds' stores
    (sv0, info0), (sv1, info1) = fits["one"], fits["chunked"]
    assert info0["robust"] == "cauchy" and 0.05 < info0["left_out"] < 0.3
    _same_svbrdf(sv0, sv1)
    _same_svbrdf(info0["plain"], info1["plain"])
    assert info1.keys() == info0.keys()
    for k in ("left_out", "left_out_per_lumitexel", "left_out_per_lumitexel_quantiles",
              "scales", "rounds", "cast_shadow"):  # fmt: skip
        assert np.array_equal(info1[k], info0[k]) if k == "left_out_per_lumitexel" else \
               info1[k] == info0[k], k  # fmt: skip
    assert info1["mean_weight"] == pytest.approx(info0["mean_weight"], rel=1e-12, abs=0.0)
    assert [s["stage"] for s in got["stages"]] == [s["stage"] for s in want["stages"]]
    assert [s["stage"] for s in got["stages"]][-2:] == ["NF", "NF0"]
    for a, b in zip(want["stages"], got["stages"], strict=True):
        for side in ("train", "heldout"):
            for k, v in a[side].items():
                assert b[side][k] == pytest.approx(v, rel=1e-12, abs=0.0), (a["stage"], side, k)


def test_single_view_of_a_store_is_the_sets(client, tmp_path):
    """``robust_clustering="auto"`` warm-starts on single-view sets: the chunked test (per
    block) answers as the in-memory one, for a multi-view set and a photometric one."""
    from lumitexel.robust import RobustOps
    from lumitexel.scaleout import Chunked, ChunkedRobust
    from lumitexel.store import write_store

    multi = _set()
    flat = LumitexelSet(**{**multi.arrays(), "view": np.tile(
        np.array([0.0, 0.0, -1.0], np.float32), (multi.n_samples, 1))})  # fmt: skip
    for name, lt, want in (("multi", multi, False), ("flat", flat, True)):
        ch = Chunked(client, write_store(lt, tmp_path / f"{name}.zarr", block=150), 150)
        assert RobustOps(lt).single_view() is want
        assert ChunkedRobust(ch, tmp_path / name).single_view() is want


def test_a_chunked_fit_fits_the_tint_of_the_single_process(client, tmp_path, monkeypatch):
    """The per-lumitexel tint (lumitexel.tint) of a chunked robust fit: the choice on the
    drawn lumitexels (120 of 300 here) read from the store, the chosen tint solved per
    block of 150 on the workers: bit for bit the in-memory fit's (its blocks of 64)."""
    from lumitexel import cluster, project, robust
    from lumitexel.robust import fit_normals_robust
    from lumitexel.scaleout import Chunked, fit_normals_robust_chunked
    from lumitexel.store import write_store

    monkeypatch.setattr(robust, "TINT_LUMITEXELS", 120)
    monkeypatch.setattr(robust, "TINT_BLOCK", 64)
    lt = _set()
    ch = Chunked(client, write_store(lt, tmp_path / "s.zarr", block=150), 150)
    c = cluster(lt, 2, seed=1)
    sv = project(lt, c, basis_size=2, pfa_iterations=2, cluster_prior="0")
    for tint in ("diffuse", "auto"):
        opts = NormalOptions(iterations=1, cluster_normals="mesh", robust="auto",
                             robust_rounds=1, tint=tint)  # fmt: skip
        one, _ = fit_normals_robust(lt, sv, opts, clustering=c.parameters)
        got, _ = fit_normals_robust_chunked(ch, sv, opts, clustering=c.parameters,
                                            directory=tmp_path / tint)  # fmt: skip
        _same_svbrdf(one, got)
        assert got.parameters["tint"] == one.parameters["tint"]
        assert (got.tint is None) == (one.tint is None)
        if tint == "diffuse":
            assert one.parameters["tint"]["lumitexels"] == 120 and one.tint is not None
        if one.tint is not None:
            np.testing.assert_array_equal(got.tint, one.tint)
