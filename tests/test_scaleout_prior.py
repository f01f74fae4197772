"""The validated cluster prior on a LocalCluster of 2 worker processes (issue 21): a
chunked projection (``project_chunked``: the prior's split per block of the store, the
clusters' units from per-lumitexel traces, every candidate's held-out error summed per
block and reduced on the client in block order, the refit per block) against
``project`` in memory on a small set with per-sample view ids stored in blocks of 64
lumitexels.

Bit for bit: the weights (float32), the chosen strength and kind, the split's summary,
the parameters.  To rounding (1e-12 relative): the candidates' validation RMS and the
fit RMS, sums over blocks instead of per cluster (and normal equations accumulated in
other sample batches: the kernels batch a cluster's samples, so a lumitexel's sums may
round differently in a block; measured 1.5e-16 relative on this set).  The normal fit's
rounds re-project with the chosen prior (a number), chunked as well."""

import numpy as np
import pytest

from lumitexel.clustering import cluster
from lumitexel.projection import project
from lumitexel.scaleout import Chunked, project_chunked
from lumitexel.store import write_store
from lumitexel.synthetic import varying_lumitexels

#: blocks of 64 lumitexels (the set has 384: 6 blocks)
BLOCK = 64
#: a small basis, no PFA: the prior's steps are what is compared (PFA per cluster is
#: tested in test_scaleout.py)
POPTS = dict(basis_size=3, pfa=False)


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cluster_, Client(cluster_) as c:  # fmt: skip
        yield c


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """A spatially varying set with few samples a lumitexel (3-6: where the prior helps),
    every sample the id of one of 8 views (the images the split holds out), in a store
    of blocks of 64 lumitexels, and a clustering of it.  (Not a rendered capture: its UV
    atlas alone takes ~12 s on this machine.)"""
    tmp = tmp_path_factory.mktemp("prior")
    lt = varying_lumitexels(n_lumitexels=384, samples=(3, 6), seed=2).lumitexels
    lt.image = np.random.default_rng(5).integers(0, 8, lt.n_samples).astype(np.int32)
    return write_store(lt, tmp / "s.zarr", block=BLOCK), lt, cluster(lt, 2, seed=1)


def _same(ref, got):
    """The chunked SVBRDF against the in-memory one (module docstring's tolerances)."""
    assert np.array_equal(ref.labels, got.labels)
    assert np.array_equal(ref.weights, got.weights)  # float32, bit for bit
    sa, sb = ref.parameters["smoothing"], got.parameters["smoothing"]
    for k in ("smoothness", "cluster_prior", "prior_kind", "validation", "requested"):
        assert sa.get(k) == sb.get(k), k
    assert ("fit_rms" in sa) == ("fit_rms" in sb)
    if "fit_rms" in sa:  # with the error chain
        assert sb["fit_rms"] == pytest.approx(sa["fit_rms"], rel=1e-12, abs=0.0)
    ca, cb = sa.get("candidates", []), sb.get("candidates", [])
    assert [(x["cluster_prior"], x["prior_kind"]) for x in ca] == \
           [(x["cluster_prior"], x["prior_kind"]) for x in cb]  # fmt: skip
    for x, y in zip(ca, cb, strict=True):
        assert y["validation_rms"] == pytest.approx(x["validation_rms"], rel=1e-12, abs=0.0)
    rest = {k: v for k, v in ref.parameters.items() if k != "smoothing"}
    assert rest == {k: v for k, v in got.parameters.items() if k != "smoothing"}
    assert ref.rms.keys() == got.rms.keys()
    for k in ref.rms:
        assert got.rms[k] == pytest.approx(ref.rms[k], rel=1e-12, abs=0.0), k


def test_the_validated_prior_runs_chunked_with_the_single_process_result(client, stored):
    """cluster_prior auto (the default: 21 candidates, value and shape) chunked: the same
    choice, weights and candidates' errors as in memory; and the prior does something
    here (a strength > 0 chosen, the weights differ from the paper's projection)."""
    path, lt, clus = stored
    ch = Chunked(client, path, BLOCK)
    assert len(ch.ranges) == 6
    ref = project(lt, clus, **POPTS)
    got = project_chunked(ch, clus, **POPTS)
    rec = ref.parameters["smoothing"]
    assert len(rec["candidates"]) == 21 and rec["validation"]["heldout_images"]
    assert rec["cluster_prior"] > 0.0
    _same(ref, got)
    plain = project(lt, clus, **POPTS, cluster_prior=0)
    assert not np.array_equal(plain.weights, got.weights)
    # the chunked choice is its own candidates' lowest validation RMS
    cands = got.parameters["smoothing"]["candidates"]
    best = cands[int(np.argmin([x["validation_rms"] for x in cands]))]
    assert got.parameters["smoothing"]["cluster_prior"] == best["cluster_prior"]


def test_a_numeric_shape_prior_and_the_normal_rounds_run_chunked(client, stored):
    """A given strength (prior_kind shape, no validation) chunked equals the in-memory
    projection; the normal fit's round re-projects with the prior the projection chose
    (auto: a number after it), chunked the same as in memory; a chunked smoothness
    stays refused with its error."""
    from lumitexel import fit_normals
    from lumitexel.errors import InputError
    from lumitexel.scaleout import fit_normals_chunked

    path, lt, clus = stored
    ch = Chunked(client, path, BLOCK)
    opts = dict(**POPTS, cluster_prior=30.0, prior_kind="shape", error_chain=False)
    ref, got = project(lt, clus, **opts), project_chunked(ch, clus, **opts)
    assert ref.parameters["smoothing"]["prior_kind"] == "shape"
    assert "candidates" not in ref.parameters["smoothing"]
    _same(ref, got)
    # the rounds: the auto choice's SVBRDF (its parameters hold the chosen number)
    sv = project(lt, clus, **POPTS)
    nopts = dict(iterations=1, cluster_normals="mesh", robust="off")
    ref_n, got_n = fit_normals(lt, sv, **nopts), fit_normals_chunked(ch, sv, **nopts)
    assert ref_n.parameters["smoothing"]["cluster_prior"] == sv.parameters["smoothing"][
        "cluster_prior"] > 0.0  # fmt: skip
    assert np.array_equal(ref_n.normals, got_n.normals)
    assert np.array_equal(ref_n.weights, got_n.weights)
    assert ref_n.parameters["smoothing"] == got_n.parameters["smoothing"]  # no validation
    assert got_n.rms["NF"] == pytest.approx(ref_n.rms["NF"], rel=1e-12, abs=0.0)
    with pytest.raises(InputError, match="project.smoothness: only 0"):
        project_chunked(ch, clus, **POPTS, smoothness="0.3")
