"""The normal stage of a large set on a draw (lumitexel.robust: NormalOptions.fit_lumitexels
and fit_samples)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lumitexel import robust
from lumitexel.clustering import cluster
from lumitexel.fitting import lumitexel_errors
from lumitexel.normals import few_sample_normals, fit_normals, replace_normals
from lumitexel.options import NormalOptions
from lumitexel.projection import project, weights_in_bases
from lumitexel.robust import assign_clusters, draw_lumitexels, fit_normals_robust
from lumitexel.synthetic import varying_lumitexels


def angles(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


@pytest.fixture(scope="module")
def bumpy():
    """2400 glossy lumitexels of two materials, true normals 5-15 deg off the stored
    ones; ~11 samples each."""
    vs = varying_lumitexels(n_lumitexels=2400, materials=2, drift=0.1, transition=0.0,
                            dust=0.0, bumps=(5.0, 15.0), seed=3)  # fmt: skip
    lt = vs.lumitexels
    cl = cluster(lt, 2, seed=0)
    sv = project(lt, cl, basis_size=3)
    return vs, lt, cl, sv


@pytest.fixture(scope="module")
def fits(bumpy):
    vs, lt, cl, sv = bumpy
    full = fit_normals_robust(lt, sv, NormalOptions(fit_lumitexels=0), clustering=cl.parameters)
    drawn = fit_normals_robust(lt, sv, NormalOptions(fit_lumitexels=1000),
                               clustering=cl.parameters)  # fmt: skip
    return full, drawn


def test_draw_is_seeded_sorted_and_distinct():
    a = draw_lumitexels(1000, 300, 5)
    assert a.shape == (300,) and np.all(np.diff(a) > 0) and a.min() >= 0 and a.max() < 1000
    assert np.array_equal(a, draw_lumitexels(1000, 300, 5))
    assert not np.array_equal(a, draw_lumitexels(1000, 300, 6))


def test_draw_size_by_lumitexels_and_by_samples():
    """Each bound draws only past DRAW_FACTOR times itself; the smaller draw wins; 0: off."""
    f = robust.DRAW_FACTOR
    assert robust.draw_size(1000, 5000, 0, 0) == 1000
    assert robust.draw_size(f * 400, 10**6, 400, 0) == f * 400  # not past the bound
    assert robust.draw_size(f * 400 + 1, 10**6, 400, 0) == 400
    # 1000 lumitexels of 100 samples, 20 000 samples wanted: the 200 that hold them
    assert robust.draw_size(1000, 100_000, 0, 20_000) == 200
    assert robust.draw_size(1000, 100_000, 0, 50_000) == 1000  # 100 000 = 2 x 50 000
    assert robust.draw_size(1000, 100_000, 300, 20_000) == 200  # the smaller draw
    assert robust.draw_size(1000, 100_000, 150, 20_000) == 150
    assert robust.draw_size(10, 10**9, 0, 1) == 1  # at least one lumitexel


def test_a_dense_set_is_drawn_by_its_samples(bumpy, fits):
    """fit_samples alone: the draw of the lumitexels holding that many samples, the same
    seeded draw (and so the same fit, bit for bit) as fit_lumitexels of that size."""
    _, lt, cl, sv = bumpy
    _, (drawn, _) = fits
    n, samples = lt.n_lumitexels, lt.n_samples
    fs = -(-1000 * samples // n)  # the fewest samples that 1000 lumitexels hold
    assert robust.draw_size(n, samples, 0, fs) == 1000
    dense, _ = fit_normals_robust(lt, sv, NormalOptions(fit_lumitexels=0, fit_samples=fs),
                                  clustering=cl.parameters)  # fmt: skip
    assert dense.parameters["final_pass"]["drawn"] == 1000
    assert np.array_equal(dense.normals, drawn.normals)
    assert np.array_equal(dense.labels, drawn.labels)


def test_assignment_is_the_lowest_eq6_error_block_by_block(bumpy, monkeypatch):
    _, lt, cl, _ = bumpy
    direct = np.argmin(lumitexel_errors(lt, cl.brdfs, None, 1.0), axis=1)
    monkeypatch.setattr(robust, "ASSIGN_BLOCK", 333)  # blocks that end mid-set
    assert np.array_equal(assign_clusters(lt, cl.brdfs), direct)
    floor = 0.05 * float(lt.reflectance.mean())
    rel = np.argmin(lumitexel_errors(lt, cl.brdfs, None, 1.0, floor), axis=1)
    assert np.array_equal(assign_clusters(lt, cl.brdfs, 1.0, floor), rel)


def test_a_set_within_twice_the_bound_takes_the_full_path_bit_for_bit(bumpy, fits):
    """2400 lumitexels and a bound of 1200: no draw (it would save little)."""
    vs, lt, cl, sv = bumpy
    full, _ = fits
    assert robust.DRAW_FACTOR * 1200 >= lt.n_lumitexels
    same, _ = fit_normals_robust(lt, sv, NormalOptions(fit_lumitexels=1200),
                                 clustering=cl.parameters)  # fmt: skip
    assert "final_pass" not in same.parameters
    assert np.array_equal(same.normals, full[0].normals)
    assert np.array_equal(same.weights, full[0].weights)


def test_every_lumitexel_gets_a_fit_as_good_as_the_full_rounds(bumpy, fits):
    """The draw's bases and one pass over all lumitexels: normals as close to the truth
    as the full rounds' (measured 2.15 against 2.22 deg mean, the mesh 10.05; on a second
    set, seed 4, 1.79 against 1.69: hence the 15 % margin), NF-RMS within 15 % as well
    (0.0269 / 0.0313; seed 4 0.0261 / 0.0235), the materials as well separated."""
    vs, lt, _, _ = bumpy
    (full, finfo), (drawn, dinfo) = fits
    n = lt.n_lumitexels
    assert drawn.labels.shape == (n,) and drawn.weights.shape == full.weights.shape
    assert drawn.normals.shape == (n, 3)
    assert np.allclose(np.linalg.norm(drawn.normals, axis=1), 1.0, atol=1e-5)
    rec = drawn.parameters["final_pass"]
    assert rec["drawn"] == 1000 and rec["lumitexels"] == n
    e_full = angles(full.normals.astype(np.float64), vs.true_normals).mean()
    e_draw = angles(drawn.normals.astype(np.float64), vs.true_normals).mean()
    e_mesh = angles(lt.normal.astype(np.float64), vs.true_normals).mean()
    assert e_draw < 0.25 * e_mesh
    assert e_draw < 1.15 * e_full
    assert drawn.rms["NF"] < 1.15 * full.rms["NF"]
    # the robust outputs the pipeline saves, for every lumitexel
    assert dinfo["left_out_per_lumitexel"].shape == (n,)
    assert 0.0 <= dinfo["left_out"] < 0.2
    assert dinfo["plain"].labels.shape == (n,) and dinfo["plain"].normals.shape == (n, 3)
    # the labels: the true materials as often as the full fit's (measured 97.6 % against
    # 93.3 %), mostly the same as its (93.2 %; clusters may be numbered apart)

    def agree(a, b):
        m = np.zeros((2, 2))
        np.add.at(m, (a, b), 1)
        return max(np.trace(m), m[0, 1] + m[1, 0]) / n

    assert agree(vs.labels, drawn.labels) > agree(vs.labels, full.labels) - 0.02
    assert agree(full.labels, drawn.labels) > 0.9


def test_the_draw_is_deterministic(bumpy, fits):
    _, lt, cl, sv = bumpy
    _, (drawn, _) = fits
    again, _ = fit_normals_robust(lt, sv, NormalOptions(fit_lumitexels=1000),
                                  clustering=cl.parameters)  # fmt: skip
    assert np.array_equal(again.normals, drawn.normals)
    assert np.array_equal(again.labels, drawn.labels)


@pytest.mark.parametrize("prior", ["0", "3", "auto"])
def test_weights_in_given_bases_are_the_projections_bit_for_bit(bumpy, prior):
    """The projection's own weights (NNLS, few-sample prior, the cluster prior it chose),
    recomputed from its bases and recorded choice alone."""
    vs, lt, cl, _ = bumpy
    sv = project(lt, cl, basis_size=3, cluster_prior=prior)
    w, fallback = weights_in_bases(lt, sv.labels, sv)
    assert np.array_equal(w, sv.weights)
    assert fallback == sv.fallback


def test_few_sample_normals_is_the_normal_fits_last_step(bumpy):
    """The public step gives the normals that fit_normals' last step gave (a fixed pull;
    the moved normals differ from the rounds' by far more than the tolerance)."""
    _, lt, _, _ = bumpy
    owner = lt.sample_lumitexel()
    rank = np.arange(lt.n_samples) - lt.offsets[owner]
    few, _ = lt.select_samples((owner % 4 != 0) | (rank < 2))  # a quarter with 2 samples
    opts = NormalOptions(iterations=1, few_sample_normals="1", robust="off", tint="off",
                         cluster_normals="mesh", fit_lumitexels=0)  # fmt: skip
    svf = project(few, cluster(few, 2, seed=0), basis_size=3)
    out = fit_normals(few, svf, opts)
    rounds = fit_normals(few, svf, replace(opts, few_sample_normals="off"))
    assert np.max(np.abs(out.normals - rounds.normals)) > 1e-3
    mine, record = few_sample_normals(few, replace_normals(few, rounds.normals), rounds, opts)
    assert record["strength"] == 1.0 and record["lumitexels"] == np.sum(few.counts < 3)
    # to float32's resolution: the rounds' normals were normalized again on the way in
    np.testing.assert_allclose(mine.normal, out.normals, rtol=0, atol=5e-7)


def test_the_draw_without_the_robust_loss(bumpy, fits):
    """robust off: the plain fit's rounds on the draw, then the plain pass alone (measured
    2.21 deg against 2.57 for the plain rounds on every lumitexel and 2.22 for the full
    robust fit, the margin's reference)."""
    vs, lt, cl, sv = bumpy
    (full, _), _ = fits
    out, info = fit_normals_robust(lt, sv, NormalOptions(robust="off", fit_lumitexels=1000),
                                   clustering=cl.parameters)  # fmt: skip
    assert info == {}
    assert out.normals.shape == (lt.n_lumitexels, 3) and "robust" not in out.parameters
    e = angles(out.normals.astype(np.float64), vs.true_normals).mean()
    assert e < 1.5 * angles(full.normals.astype(np.float64), vs.true_normals).mean()


def test_the_drawn_fit_saves_as_the_normals_stage_does(bumpy, fits, tmp_path):
    """svbrdf.json (the draw's record, the robust summary) and the plain fit for NF0."""
    from lumitexel.projection import SVBRDF

    _, lt, _, _ = bumpy
    _, (drawn, info) = fits
    drawn.save(tmp_path / "fit")
    info["plain"].save(tmp_path / "plain")
    back = SVBRDF.load(tmp_path / "fit")
    assert back.parameters["final_pass"]["drawn"] == 1000
    assert back.parameters["normal_fit"]["fit_lumitexels"] == 1000  # the user's option
    assert np.array_equal(back.normals, drawn.normals)
    assert np.array_equal(SVBRDF.load(tmp_path / "plain").labels, info["plain"].labels)


def test_final_pass_after_the_rounds_on_every_lumitexel(bumpy, fits):
    """final_pass: the rounds on every lumitexel (no draw), then the pass (measured 2.21 /
    1.50 deg mean / median against the rounds' 2.22 / 1.54, NF 0.0304 against 0.0313)."""
    vs, lt, cl, sv = bumpy
    (full, _), _ = fits
    out, info = fit_normals_robust(lt, sv, NormalOptions(final_pass=True),
                                   clustering=cl.parameters)  # fmt: skip
    assert out.parameters["final_pass"]["drawn"] == lt.n_lumitexels
    assert info["plain"].normals.shape == (lt.n_lumitexels, 3)
    e_pass = angles(out.normals.astype(np.float64), vs.true_normals).mean()
    e_full = angles(full.normals.astype(np.float64), vs.true_normals).mean()
    assert e_pass < 1.15 * e_full
    assert not np.array_equal(out.normals, full.normals)


def test_a_chunked_run_refuses_the_final_pass():
    from lumitexel.errors import InputError
    from lumitexel.scaleout import _refuse_normal_options

    with pytest.raises(InputError, match="final_pass"):
        _refuse_normal_options(NormalOptions(final_pass=True))
