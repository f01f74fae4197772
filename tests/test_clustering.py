import dataclasses

import numpy as np
import pytest

from lumitexel import InputError, Lafortune
from lumitexel.clustering import (
    Clustering,
    cluster,
    highlight_scores,
    select_lumitexels,
    split_brdf,
)
from lumitexel.fitting import fit_brdf
from lumitexel.synthetic import synthetic_lumitexels


def _match(labels, truth, k):
    """Fraction of lumitexels whose cluster's majority material is their own."""
    conf = np.zeros((labels.max() + 1, k), dtype=int)
    np.add.at(conf, (labels, truth), 1)
    return conf.max(axis=1).sum() / labels.size, conf.argmax(axis=1)


def test_two_distinct_colours():
    brdfs = [
        Lafortune.modified_phong([0.6, 0.1, 0.1], [30.0]),
        Lafortune.modified_phong([0.1, 0.1, 0.6], [30.0]),
    ]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=1000, noise=0.03, seed=1)
    c = cluster(syn.lumitexels, 2, seed=0)
    assert c.n_clusters == 2
    acc, owner = _match(c.labels, syn.labels, 2)
    assert acc == 1.0 and sorted(owner) == [0, 1]
    for j, b in enumerate(c.brdfs):
        np.testing.assert_allclose(b.rho_d, brdfs[owner[j]].rho_d, rtol=0.01)
        np.testing.assert_allclose(b.n, brdfs[owner[j]].n, rtol=0.03)
    assert np.sum(c.counts) == 1000
    np.testing.assert_array_equal(c.counts, np.bincount(c.labels, minlength=2))


def test_three_materials_same_colour_different_exponents():
    exps = [10.0, 40.0, 160.0]
    brdfs = [Lafortune.modified_phong([0.2, 0.2, 0.2], [n]) for n in exps]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=1500, noise=0.02, seed=2)
    c = cluster(syn.lumitexels, 3, seed=0)
    acc, owner = _match(c.labels, syn.labels, 3)
    assert acc >= 0.99 and sorted(owner) == [0, 1, 2]
    for j, b in enumerate(c.brdfs):
        np.testing.assert_allclose(b.n.mean(), exps[owner[j]], rtol=0.03)


def test_three_colours_on_a_subset_then_grown():
    brdfs = [
        Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0]),
        Lafortune.modified_phong([0.1, 0.5, 0.1], [50.0]),
        Lafortune.modified_phong([0.1, 0.1, 0.5], [100.0]),
    ]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=3000, noise=0.03, seed=3, layout="random")
    c = cluster(syn.lumitexels, 3, seed=4, subset=600)
    acc, owner = _match(c.labels, syn.labels, 3)
    assert acc >= 0.995 and sorted(owner) == [0, 1, 2]
    assert any(h["step"] == "grown to all lumitexels" for h in c.history)


def test_deterministic_for_a_seed():
    brdfs = [Lafortune.modified_phong([0.3, 0.2, 0.1], [n]) for n in (15.0, 60.0)]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=800, noise=0.05, seed=5)
    a = cluster(syn.lumitexels, 2, seed=9, subset=300)
    b = cluster(syn.lumitexels, 2, seed=9, subset=300)
    np.testing.assert_array_equal(a.labels, b.labels)
    for x, y in zip(a.brdfs, b.brdfs, strict=True):
        np.testing.assert_array_equal(x.to_params(), y.to_params())


def test_extra_clusters():
    brdfs = [Lafortune.modified_phong([0.3, 0.2, 0.1], [n]) for n in (15.0, 60.0)]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=800, noise=0.05, seed=5)
    c = cluster(syn.lumitexels, 2, extra_clusters=1)
    assert c.n_clusters == 3


def test_selection_prefers_highlights():
    brdfs = [Lafortune.modified_phong([0.3, 0.2, 0.1], [30.0])]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=2000, highlight_samples=0, seed=6)
    lt = syn.lumitexels
    scores = highlight_scores(lt)
    # independent check of the score of one lumitexel
    i = 17
    a, b = lt.offsets[i], lt.offsets[i + 1]
    n = lt.normal[i].astype(np.float64)
    mirror = 2 * (lt.view[a:b] @ n)[:, None] * n - lt.view[a:b]
    ref = np.max(np.clip(np.einsum("ij,ij->i", lt.light[a:b], mirror), 0, 1) ** 20)
    np.testing.assert_allclose(scores[i], ref, rtol=1e-5)
    # every lumitexel's score bit for bit as numpy computes it from float64 copies
    # (einsum's dot products, the power of every sample, the largest per lumitexel)
    nrm = np.repeat(lt.normal.astype(np.float64), lt.counts, axis=0)
    light, view = lt.light.astype(np.float64), lt.view.astype(np.float64)
    uz, vz = np.einsum("ij,ij->i", light, nrm), np.einsum("ij,ij->i", view, nrm)
    cr = np.clip(2.0 * uz * vz - np.einsum("ij,ij->i", light, view), 0.0, 1.0)
    np.testing.assert_array_equal(scores, np.maximum.reduceat(cr**20.0, lt.offsets[:-1]))
    with pytest.raises(InputError, match="exponent"):
        highlight_scores(lt, -1.0)
    sel = select_lumitexels(lt, 300, seed=1)
    assert sel.size == 300 and np.unique(sel).size == 300 and np.all(np.diff(sel) > 0)
    assert scores[sel].mean() > 1.3 * scores.mean()
    assert np.mean(scores[sel] > np.median(scores)) > 0.65
    np.testing.assert_array_equal(sel, select_lumitexels(lt, 300, seed=1))
    assert not np.array_equal(sel, select_lumitexels(lt, 300, seed=2))
    np.testing.assert_array_equal(select_lumitexels(lt, 5000), np.arange(2000))


def test_split_step_rule():
    brdfs = [Lafortune.modified_phong([0.3, 0.2, 0.1], [n]) for n in (15.0, 60.0)]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=500, noise=0.05, seed=7)
    fit = fit_brdf(syn.lumitexels, robust_covariance=True)
    a = fit.brdf.to_params()
    for cov in ("robust", "classic"):
        f1, f2 = split_brdf(fit, step=0.1, covariance=cov)
        d1, d2 = f1.to_params() - a, f2.to_params() - a
        np.testing.assert_allclose(d1, -d2, atol=1e-12)  # symmetric (nothing hit a bound)
        rel = np.abs(d1) / (np.abs(a) + 0.01 * np.abs(a).mean(0, keepdims=True) + 1e-8)
        np.testing.assert_allclose(rel.max(), 0.1, rtol=1e-9)
    with pytest.raises(InputError, match="covariance"):
        split_brdf(fit, covariance="magic")


def test_save_load_roundtrip(tmp_path):
    brdfs = [
        Lafortune.modified_phong([0.6, 0.1, 0.1], [20.0]),
        Lafortune.modified_phong([0.1, 0.1, 0.6], [20.0]),
    ]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=400, noise=0.02, seed=8)
    c = cluster(syn.lumitexels, 2)
    c.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clusters.json", "labels.npy"]
    d = Clustering.load(tmp_path)
    np.testing.assert_array_equal(d.labels, c.labels)
    assert np.load(tmp_path / "labels.npy").dtype == np.int32
    for x, y in zip(c.brdfs, d.brdfs, strict=True):
        np.testing.assert_array_equal(x.to_params(), y.to_params())
    np.save(tmp_path / "labels.npy", np.full(400, 5, dtype=np.int32))
    with pytest.raises(InputError, match=r"labels\[0\] = 5 indexes no cluster"):
        Clustering.load(tmp_path)


def test_bad_arguments():
    brdfs = [Lafortune.modified_phong([0.3, 0.2, 0.1], [30.0])]
    lt = synthetic_lumitexels(brdfs, n_lumitexels=50, seed=0).lumitexels
    with pytest.raises(InputError, match=r"cluster\.materials: must be >= 1"):
        cluster(lt, 0)
    with pytest.raises(InputError, match="cannot form 6 clusters"):
        cluster(lt, 6)
    with pytest.raises(InputError, match="LumitexelSet"):
        cluster(np.zeros(3), 2)


@pytest.mark.slow
def test_paper_five_materials():
    """§11: five materials of the same colour, N = 36.2 ... 60.2, 5 % noise."""
    from scipy.optimize import linear_sum_assignment

    from lumitexel.fitting import lumitexel_errors
    from lumitexel.synthetic import paper_five_materials

    syn = paper_five_materials(seed=0)
    lt = syn.lumitexels
    assert 45000 < lt.n_samples < 47000
    c = cluster(lt, 5, weighting="relative")
    conf = np.zeros((5, 5), dtype=int)
    np.add.at(conf, (c.labels, syn.labels), 1)
    rows, cols = linear_sum_assignment(-conf)
    correct = conf[rows, cols].sum() / lt.n_lumitexels
    oracle = np.mean(np.argmin(lumitexel_errors(lt, syn.brdfs), axis=1) == syn.labels)
    assert correct >= oracle - 0.002  # as good as the true BRDFs, up to 8 lumitexels
    for r, k in zip(rows, cols, strict=True):
        # the paper reports < 0.2 % error; the 1-sigma uncertainty here is ~0.07 %
        np.testing.assert_allclose(c.brdfs[r].rho_d, syn.brdfs[k].rho_d, rtol=2e-3)
        np.testing.assert_allclose(c.brdfs[r].n.mean(), syn.brdfs[k].n.mean(), rtol=2e-3)


def test_subset_bound_by_samples():
    """``subset_samples`` bounds the splitting subset by samples (``subset_samples`` over the
    mean samples per lumitexel, at least twice ``materials x min_cluster_size``)."""
    brdfs = [Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0]),
             Lafortune.modified_phong([0.1, 0.5, 0.1], [50.0])]  # fmt: skip
    syn = synthetic_lumitexels(brdfs, n_lumitexels=2000, noise=0.02, seed=3, layout="random")
    lt = syn.lumitexels
    per = lt.n_samples / lt.n_lumitexels
    c = cluster(lt, 2, seed=1, subset=1500, subset_samples=3000)
    assert c.history[0]["lumitexels"] == int(3000 / per)
    acc, _ = _match(c.labels, syn.labels, 2)
    assert acc >= 0.99
    tiny = cluster(lt, 2, seed=1, subset=1500, subset_samples=10)
    assert tiny.history[0]["lumitexels"] == 2 * 2 * 10


def _lit_at_grazing(lt, k):
    """The set with every sample of its first ``k`` lumitexels lit at ``u_z = 0.05``."""
    a, b = lt.offsets[0], lt.offsets[k]
    n = lt.normal[lt.sample_lumitexel()[a:b]].astype(np.float64)
    t = np.cross(n, [0.0, 0.0, 1.0] if abs(n[0, 2]) < 0.9 else [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    light = lt.light.copy()
    light[a:b] = 0.05 * n + np.sqrt(1 - 0.05**2) * t
    return dataclasses.replace(lt, light=light)


def test_peak_bound_from_per_lumitexel_maxima_is_observed_fmax():
    """``lumitexel_fmax`` of :func:`sample_maxima` (computed once per set, in chunks) is
    ``observed_fmax`` of the lumitexels (its numpy pass over their samples) for any subset,
    also one without a sample lit at ``u_z >= 0.1`` (inf)."""
    from lumitexel.fitting import lumitexel_fmax, sample_maxima
    from lumitexel.kernels.lm import observed_fmax

    brdfs = [Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0]),
             Lafortune.modified_phong([0.1, 0.5, 0.1], [50.0])]  # fmt: skip
    lt = synthetic_lumitexels(brdfs, n_lumitexels=1200, noise=0.02, seed=5).lumitexels
    m = sample_maxima(lt, chunk=97)  # chunks that cut the set at odd places
    rng = np.random.default_rng(0)
    for k in (1, 3, 50, 1200):
        idx = np.sort(rng.choice(lt.n_lumitexels, k, replace=False))
        assert lumitexel_fmax(m, idx) == observed_fmax(lt, idx)
    # lumitexels 0 and 1 lit at grazing angles only (u_z = 0.05): no sample bounds them
    lt = _lit_at_grazing(lt, 2)
    m = sample_maxima(lt, chunk=97)
    for idx in ([0], [0, 1], [0, 1, 7], np.arange(1200)):
        assert lumitexel_fmax(m, idx) == observed_fmax(lt, np.asarray(idx))
    assert lumitexel_fmax(m, [0, 1]) == np.inf


def test_sample_brdf_values_by_their_definition():
    """The kernel's ``r / u_z`` (largest channel, samples lit at ``u_z >= 0.1``) equals the
    numpy form of its definition over gathered copies, for lumitexels in any order (the
    values follow ``lum``'s order), some of them lit only at grazing angles."""
    import lumitexel.kernels.lm as lm

    brdfs = [Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0])]
    lt = synthetic_lumitexels(brdfs, n_lumitexels=400, noise=0.02, seed=7).lumitexels
    lt = _lit_at_grazing(lt, 5)  # lumitexels 0-4 lit at u_z = 0.05 only
    rng = np.random.default_rng(2)
    lum = np.r_[3, 0, rng.permutation(np.arange(5, lt.n_lumitexels))[:150]]
    own = np.repeat(lum, lt.counts[lum])
    idx = np.concatenate([np.arange(lt.offsets[i], lt.offsets[i + 1]) for i in lum])
    uz = np.sum(lt.light[idx].astype(np.float64) * lt.normal[own].astype(np.float64), axis=1)
    keep = uz >= 0.1
    want = lt.reflectance[idx[keep]].astype(np.float64).max(axis=1) / uz[keep]
    assert 0 < keep.sum() < keep.size  # both sides of the cut occur
    got = lm.sample_brdf_values(lt, lum)
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=0)
    assert lm.sample_brdf_values(lt, lum[:0]).shape == (0,)


def test_observed_fmax_over_blocks_is_the_one_pass_maximum():
    """``observed_fmax`` walks the lumitexels in chunks (memory flat in the samples): the
    same number as the one pass over all their values; no lumitexel at all: inf."""
    import lumitexel.kernels.lm as lm

    brdfs = [Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0])]
    lt = synthetic_lumitexels(brdfs, n_lumitexels=300, noise=0.02, seed=6).lumitexels
    idx = np.arange(lt.n_lumitexels)
    want = lm.observed_fmax(lt, idx, lm.sample_brdf_values(lt, idx))
    assert lm.observed_fmax(lt, idx, chunk=7) == want
    assert lm.observed_fmax(lt, idx[:0]) == np.inf


def test_clustering_equals_the_run_with_every_sandwich_covariance_and_peak_pass(monkeypatch):
    """The fits of the splitting get the sandwich covariance only when they are split, the
    growth phase none, the lobe-peak bound comes from per-lumitexel maxima and a fit
    without the sandwich covariance reuses the LM's last sums: labels, BRDFs, errors,
    covariances and history bit for bit those of the run in which every fit computes the
    sandwich covariance and its own peak bound (the steps before, by monkeypatching)."""
    from lumitexel import clustering, fitting

    brdfs = [Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0]),
             Lafortune.modified_phong([0.1, 0.5, 0.1], [50.0]),
             Lafortune.modified_phong([0.1, 0.1, 0.5], [100.0])]  # fmt: skip
    lt = synthetic_lumitexels(brdfs, n_lumitexels=2000, noise=0.03, seed=3,
                              layout="random").lumitexels  # fmt: skip
    opts = dict(materials=3, seed=4, subset=500)
    new = cluster(lt, **opts)
    assert any(h["step"] == "grown to all lumitexels" for h in new.history)

    def every_fit(self, idx, init, lobes, **options):  # observed_fmax per fit, sandwich always
        options["robust_covariance"] = True
        return fitting.fit_brdf(self.lumitexels, idx, lobes=lobes, init=init, **options)

    monkeypatch.setattr(clustering.ClusterOps, "fit", every_fit)
    old = cluster(lt, **opts)
    assert np.array_equal(new.labels, old.labels)
    assert [b.to_json() for b in new.brdfs] == [b.to_json() for b in old.brdfs]
    assert np.array_equal(new.errors, old.errors)
    assert new.history == [{**h, "seconds": n["seconds"]} for h, n in
                           zip(old.history, new.history, strict=True)]  # fmt: skip
    for a, b in zip(new.covariances, old.covariances, strict=True):
        assert np.array_equal(a, b)


def test_sandwich_covariance_of_a_split_fit_is_the_fits_own():
    """:meth:`_Run.splittable` gives a fit made without the sandwich covariance the one
    the fit would have computed as it ended, bit for bit, also where the lobe-peak bound
    binds (a bound of 0.05 x the observed maximum: clamping the parameters again would move
    them by rounding)."""
    from lumitexel.clustering import ClusterOps, _Run
    from lumitexel.kernels.lm import observed_fmax

    brdfs = [Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0])]
    lt = synthetic_lumitexels(brdfs, n_lumitexels=400, noise=0.03, seed=0).lumitexels
    idx = np.arange(0, 400, 2)
    for fmax in (None, 0.05 * observed_fmax(lt, idx)):
        ref = fit_brdf(lt, idx, max_iter=30, robust_covariance=True, fmax=fmax)
        run = _Run(ClusterOps(lt), 1.0, "uniform", {} if fmax is None else {"fmax": fmax},
                   "robust", None)  # fmt: skip
        plain = run.fit(idx, None)
        assert plain.robust_covariance is None
        got = run.splittable(idx, plain)
        assert got.brdf.to_json() == ref.brdf.to_json()
        assert np.array_equal(got.robust_covariance, ref.robust_covariance)
        assert np.array_equal(got.covariance, ref.covariance)


# ------------------------------------------------------- weighting "auto" (noise model)
def test_weighting_test_is_the_gaussian_likelihood_of_each_noise_model():
    """The test's log-likelihoods per value against scipy's normal log-density summed
    over the residuals with each model's maximum-likelihood scale; multiplicative noise
    picks "relative", additive noise "uniform"."""
    from scipy.stats import norm

    from lumitexel.clustering import weighting_test

    rng = np.random.default_rng(3)
    p = rng.uniform(0.05, 2.0, 4000)
    for kind, r in (("relative", 0.05 * p * rng.normal(size=p.size)),
                    ("uniform", 0.05 * rng.normal(size=p.size))):  # fmt: skip
        m = float(p.size)
        sums = [m, float(np.sum(r**2)), float(np.sum((r / p) ** 2)), float(np.sum(np.log(p)))]
        got = weighting_test(sums)
        a = np.sqrt(np.mean(r**2))
        b = np.sqrt(np.mean((r / p) ** 2))
        uni = norm.logpdf(r, scale=a).mean()
        rel = norm.logpdf(r, scale=b * p).mean()
        assert got["log_likelihood"]["uniform"] == pytest.approx(uni, rel=1e-12)
        assert got["log_likelihood"]["relative"] == pytest.approx(rel, rel=1e-12)
        assert got["choice"] == kind and got["delta"] == pytest.approx(rel - uni, abs=1e-12)


def test_weighting_auto_picks_relative_on_multiplicative_noise_and_equals_it():
    """The §11 set (multiplicative noise): ``auto`` clusters uniform, its test prefers the
    relative model, and the result is the relative clustering's bit for bit; the same
    set with additive noise keeps the uniform clustering."""
    from lumitexel.clustering import noise_model_sums, weighting_test
    from lumitexel.synthetic import paper_five_materials

    lt = paper_five_materials(seed=1, n_lumitexels=1200).lumitexels
    auto = cluster(lt, 5, weighting="auto")
    rel = cluster(lt, 5, weighting="relative")
    assert auto.parameters["weighting"] == "relative"
    assert auto.parameters["weighting_test"]["delta"] > 1.0
    np.testing.assert_array_equal(auto.labels, rel.labels)
    for a, b in zip(auto.brdfs, rel.brdfs, strict=True):
        np.testing.assert_array_equal(a.to_params(), b.to_params())
    # additive noise of the same size: uniform is the likelier model
    clean = paper_five_materials(seed=1, n_lumitexels=1200, noise=0.0).lumitexels
    rng = np.random.default_rng(0)
    sd = 0.03 * float(np.mean(clean.reflectance))
    noisy = dataclasses.replace(clean, reflectance=(clean.reflectance + rng.normal(
        0.0, sd, clean.reflectance.shape)).astype(np.float32))  # fmt: skip
    auto = cluster(noisy, 5, weighting="auto")
    uni = cluster(noisy, 5)
    assert auto.parameters["weighting"] == "uniform"
    np.testing.assert_array_equal(auto.labels, uni.labels)
    test = weighting_test(noise_model_sums(noisy, uni.labels, uni.brdfs, 0.05))
    assert test == auto.parameters["weighting_test"] and test["delta"] < 0


def test_warm_start_recovers_materials_from_perturbed_labels_and_brdfs():
    """A warm start (an earlier fit's labels and BRDFs, no splitting) refits, reclusters
    globally (Eq. 10) and fits to convergence: from 15 % wrong labels and BRDFs off by
    30 % it reaches the materials and the fit of a clustering from scratch."""
    exps = [10.0, 40.0, 160.0]
    brdfs = [Lafortune.modified_phong([0.2, 0.2, 0.2], [n]) for n in exps]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=1500, noise=0.02, seed=2)
    rng = np.random.default_rng(0)
    labels = syn.labels.copy()
    wrong = rng.random(labels.size) < 0.15
    labels[wrong] = (labels[wrong] + rng.integers(1, 3, wrong.sum())) % 3
    off = [Lafortune.modified_phong([0.26, 0.14, 0.2], [1.3 * n]) for n in exps]
    warm = cluster(syn.lumitexels, 3, start=(labels, off))
    acc, owner = _match(warm.labels, syn.labels, 3)
    assert acc >= 0.99 and list(owner) == [0, 1, 2]  # the start's cluster order is kept
    for j, b in enumerate(warm.brdfs):
        np.testing.assert_allclose(b.n.mean(), exps[j], rtol=0.03)
    assert warm.history[0]["step"] == "warm start"
    assert not any("split" in h["step"] for h in warm.history)
    fresh = cluster(syn.lumitexels, 3, seed=0)
    assert warm.errors.sum() <= fresh.errors.sum() * 1.001  # the same optimum, or lower


def test_warm_start_checks():
    brdfs = [Lafortune.modified_phong([0.2, 0.2, 0.2], [n]) for n in (10.0, 40.0)]
    syn = synthetic_lumitexels(brdfs, n_lumitexels=200, noise=0.02, seed=2)
    with pytest.raises(InputError, match="warm start needs 200 labels"):
        cluster(syn.lumitexels, 2, start=(syn.labels[:10], brdfs))
    with pytest.raises(InputError, match="not 'auto'"):
        cluster(syn.lumitexels, 2, weighting="auto", start=(syn.labels, brdfs))
    # a label without a BRDF, or a BRDF without lumitexels, is named (before: "no
    # lumitexels to fit" from the first refit)
    with pytest.raises(InputError, match=r"labels must be 0 \.\. 1"):
        cluster(syn.lumitexels, 2, start=(np.where(syn.labels == 1, 5, syn.labels), brdfs))
    with pytest.raises(InputError, match="each with a lumitexel"):
        cluster(syn.lumitexels, 2, start=(np.zeros(200, int), brdfs))
