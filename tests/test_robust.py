"""Robust fitting (lumitexel.robust): weights, predictions, per-light scales, and a
synthetic photometric-stereo sphere with injected cast shadows and interreflection."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.stats import median_abs_deviation

from lumitexel.brdf.lafortune import Lafortune, predict, predict_each
from lumitexel.errors import InputError
from lumitexel.photometric import PhotometricStereo, photometric_lumitexels
from lumitexel.robust import (
    ROBUST,
    block_residuals,
    estimate_light_scales,
    fit_photometric,
    light_scales,
    mad_scale,
    predict_samples,
    relative_residuals,
    robust_weights,
    scale_lights,
)

BRDF = Lafortune(
    np.array([0.5, 0.4, 0.3]),
    np.full((1, 3), -0.7),
    np.full((1, 3), 0.7),
    np.full((1, 3), 25.0),
)


def sphere(size=24, k=40, seed=0, corrupt=True, scales=None):
    """A glossy sphere under ``k`` lights (OpenCV frame), 1 % noise; with ``corrupt``
    the pixels with ``n_x < -0.1`` are in cast shadow (3 % of the light) for the lights
    with ``l_x > 0.25`` and those with ``n_y > 0.2`` get interreflected light (+0.06,
    about 10-30 % of their value) from the lights with ``l_y < -0.3``."""
    rng = np.random.default_rng(seed)
    ys, xs = np.indices((size, size))
    x = (xs + 0.5 - size / 2) / (size / 2 * 0.95)
    y = (ys + 0.5 - size / 2) / (size / 2 * 0.95)
    mask = x**2 + y**2 < 0.9
    normals = np.stack([x, y, -np.sqrt(np.clip(1 - x**2 - y**2, 0, 1))], -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    th = np.radians(rng.uniform(10, 50, k))
    ph = rng.uniform(0, 2 * np.pi, k)
    lights = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)], 1)
    imgs = np.zeros((k, size, size, 3))
    r, c = np.nonzero(mask)
    n = normals[r, c]
    for j in range(k):
        val = np.clip(predict(BRDF.to_params(), np.broadcast_to(lights[j], n.shape),
                              np.broadcast_to([0, 0, -1.0], n.shape), n), 0, None)  # fmt: skip
        if corrupt:
            val[(n[:, 0] < -0.1) & (lights[j, 0] > 0.25)] *= 0.03
            val[(n[:, 1] > 0.2) & (lights[j, 1] < -0.3)] += 0.06
        imgs[j, r, c] = val
    imgs *= 0.8 / imgs.max()
    imgs *= np.exp(rng.normal(0, 0.01, imgs.shape))
    if scales is not None:
        imgs *= scales[:, None, None, :]
    imgs = np.clip(imgs, 0, 0.98).astype(np.float32)
    return PhotometricStereo(imgs, mask, lights, np.ones((k, 3)), normals, "sphere", 16)


def lumitexels(ps):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return photometric_lumitexels(ps)


def angles(lt, ps, normals):
    gt = ps.normals[lt.texel[:, 1].astype(int), lt.texel[:, 0].astype(int)]
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(n * gt, axis=1), -1, 1))), gt


def test_weights_closed_form():
    r = np.linspace(-3, 3, 61)
    sigma = 0.5
    u = r / (ROBUST["tukey"] * sigma)
    want = np.where(np.abs(u) < 1, (1 - u**2) ** 2, 0.0)
    np.testing.assert_allclose(robust_weights(r, "tukey", sigma), want, rtol=0, atol=1e-15)
    u = r / (ROBUST["cauchy"] * sigma)
    np.testing.assert_allclose(robust_weights(r, "cauchy", sigma), 1 / (1 + u**2), rtol=1e-15)
    assert robust_weights(np.array([0.0]), "tukey", sigma)[0] == 1.0
    with pytest.raises(InputError, match="robust"):
        robust_weights(r, "huber")


def test_mad_scale_matches_scipy():
    r = np.random.default_rng(1).standard_t(3, 1001)
    want = median_abs_deviation(r, scale="normal")
    assert mad_scale(r) == pytest.approx(want, rel=1e-4)  # 1.4826 vs 1/Phi^-1(3/4)


def test_predict_samples_matches_per_row_evaluation():
    ps = sphere(size=12, k=8, corrupt=False)
    lt = lumitexels(ps)
    sv, _ = fit_photometric(lt, 1)
    pred = predict_samples(lt, sv)
    owner = lt.sample_lumitexel()
    want = np.zeros((lt.n_samples, 3))
    normals = sv.normals.astype(np.float64)[owner]
    for q, b in enumerate(sv.bases[0]):
        params = np.broadcast_to(b.to_params(), (lt.n_samples, *b.to_params().shape))
        want += sv.weights[owner, q, None] * predict_each(params, lt.light, lt.view, normals)
    np.testing.assert_allclose(pred, want, rtol=1e-9, atol=1e-12)
    # a well-fitted clean sphere: small relative residuals
    r = relative_residuals(lt, pred)
    assert np.median(np.abs(r)) < 0.03
    # over blocks of lumitexels (7: blocks that end inside the set), the same numbers
    for block in (7, 1 << 17):
        np.testing.assert_array_equal(block_residuals(lt, sv, block), r)
    # the MAD scale (its second median in place) against scipy's
    assert mad_scale(r) == pytest.approx(median_abs_deviation(r, scale="normal"), rel=1e-3)


def test_predict_samples_kernel_equals_the_numpy_form_bit_for_bit():
    """``predict_samples``'s numba pass (:func:`lumitexel.kernels.samples.blend_predict_kernel`)
    gives the numpy form's numbers bit for bit (clusters of several basis BRDFs, weights
    of 0, a basis BRDF with no weight at all, rows of the SVBRDF mapped), so the robust
    rounds' residuals and kept samples are unchanged."""
    from dataclasses import replace

    from lumitexel.brdf.lafortune import stack_params
    from lumitexel.clustering import cluster
    from lumitexel.projection import project
    from lumitexel.robust import _predict_samples_numpy

    lt = lumitexels(sphere(size=12, k=8, corrupt=False))
    c = cluster(lt, 2)
    sv = project(lt, c)
    w = sv.weights.copy()
    w[::3, 0] = 0.0
    last = len(sv.bases[1]) - 1
    w[sv.labels == 1, last] = 0.0  # cluster 1's last basis BRDF predicts nothing
    sv = replace(sv, weights=w)
    assert np.any(sv.labels == 1) and last > 0 and np.any(w[sv.labels == 0] == 0.0)
    stacks = [stack_params(b) for b in sv.bases]
    normals = sv.normals if sv.normals is not None else lt.normal
    want = _predict_samples_numpy(lt, sv, np.arange(lt.n_lumitexels),
                                  np.asarray(normals, dtype=np.float64), stacks,
                                  np.zeros((lt.n_samples, 3)))  # fmt: skip
    np.testing.assert_array_equal(predict_samples(lt, sv), want)
    rows = np.arange(lt.n_lumitexels)[::-1].copy()  # lumitexel i is the SVBRDF's row n - 1 - i
    got = predict_samples(lt, sv, lumitexels_in_svbrdf=rows)
    normals = sv.normals[rows] if sv.normals is not None else lt.normal
    want = _predict_samples_numpy(lt, sv, rows, np.asarray(normals, dtype=np.float64), stacks,
                                  np.zeros((lt.n_samples, 3)))  # fmt: skip
    np.testing.assert_array_equal(got, want)


def test_keep_mask_equals_the_whole_set_ranks():
    """``_keep_mask`` ranks each lumitexel's samples in its own segment (a numba kernel):
    the mask of one stable numpy sort over the whole set (weights with ties and NaN,
    lumitexels with fewer samples than ``min_keep``)."""
    from lumitexel.robust import LEAVE_OUT, _keep_mask

    lt = lumitexels(sphere(size=12, k=8, corrupt=False))
    rng = np.random.default_rng(4)
    w = np.round(rng.uniform(0.0, 1.0, lt.n_samples), 1)  # ties in every lumitexel
    w[rng.choice(lt.n_samples, 20, replace=False)] = np.nan  # sorted last, as numpy does
    owner = lt.sample_lumitexel()
    order = np.lexsort((-w, owner))
    rank = np.empty(lt.n_samples, dtype=np.int64)
    rank[order] = np.arange(lt.n_samples) - lt.offsets[owner[order]]
    assert lt.counts.min() < 7 < lt.counts.max()
    for min_keep in (1, 3, 7):
        want = (w >= LEAVE_OUT) | (rank < min_keep)
        np.testing.assert_array_equal(_keep_mask(lt, w, min_keep), want)


def test_light_scales_exact_for_a_known_model():
    rng = np.random.default_rng(2)
    ps = sphere(size=12, k=10, corrupt=False)
    lt = lumitexels(ps)
    pred = np.abs(rng.normal(0.3, 0.1, (lt.n_samples, 3)))
    true = rng.uniform(0.6, 1.5, (10, 3))
    true /= true.mean(axis=0)
    # scale_lights divides each sample by its image's scale (float32 storage: 1e-6)
    scaled = scale_lights(lt, 1.0 / true)
    np.testing.assert_allclose(scaled.reflectance, lt.reflectance * true[lt.image], rtol=1e-6)
    # samples exactly pred * scale: the least-squares scales are the true ones
    lt2 = scale_lights(lt, np.ones((10, 3)))
    lt2.reflectance[:] = pred * true[lt.image]
    obs = lt2.reflectance.astype(np.float64)  # float32-rounded: recovery to 1e-6
    assert np.abs(obs / (pred * true[lt.image]) - 1).max() < 1e-6
    np.testing.assert_allclose(light_scales(lt2, pred), true, rtol=1e-6)


def test_light_scales_estimated_jointly():
    rng = np.random.default_rng(3)
    true = rng.uniform(0.7, 1.3, (40, 3))
    true /= true.mean(axis=0)
    ps = sphere(corrupt=False, scales=true)
    lt = lumitexels(ps)
    est, sv, fixed = estimate_light_scales(lt, materials=1, rounds=2)
    err = np.abs(est / true - 1)
    before = np.abs(1 / true - 1)  # the scales vary by +-30 %: 14 % mean, 30 % max
    assert err.mean() < 0.2 * before.mean()
    assert err.max() < 0.1
    ang, _ = angles(fixed, ps, sv.normals.astype(np.float64))
    plain, _ = fit_photometric(lt, 1)
    ang0, _ = angles(lt, ps, plain.normals.astype(np.float64))
    assert ang.mean() < ang0.mean()
    # the fit explains the images far better (1 % noise against 14 % scale errors)
    assert sv.rms["NF"] < 0.5 * plain.rms["NF"]


def test_robust_fit_recovers_normals_under_shadows_and_interreflection():
    ps = sphere()
    lt = lumitexels(ps)
    plain, info0 = fit_photometric(lt, 1, robust="off")
    rob, info = fit_photometric(lt, 1, robust="tukey")
    assert info0 == {}
    a0, gt = angles(lt, ps, plain.normals.astype(np.float64))
    a1, _ = angles(lt, ps, rob.normals.astype(np.float64))
    bad = (gt[:, 0] < -0.1) | (gt[:, 1] > 0.2)
    clean = ~bad
    # the plain fit is pulled 10-20 degrees off where samples are corrupted ...
    assert a0[bad].mean() > 10.0
    # ... the robust fit much less, and the clean part stays as good
    assert a1[bad].mean() < 0.4 * a0[bad].mean()
    assert np.median(a1[bad]) < 2.0
    assert a1[clean].mean() < max(1.5 * a0[clean].mean(), 0.3)
    # the injected samples are the ones left out
    owner = lt.sample_lumitexel()
    assert 0.1 < info["left_out"] < 0.5
    per = info["left_out_per_lumitexel"]
    assert per.shape == (lt.n_lumitexels,)
    assert per[clean].mean() < 0.5 * per[bad].mean()
    assert owner.size == lt.n_samples


def test_robust_off_is_the_plain_normal_fit_and_auto_is_cauchy():
    from lumitexel.clustering import cluster
    from lumitexel.normals import fit_normals
    from lumitexel.options import NormalOptions
    from lumitexel.projection import project
    from lumitexel.robust import fit_normals_robust

    lt = lumitexels(sphere(size=12, k=10))
    c = cluster(lt, 1)
    sv = project(lt, c)
    want = fit_normals(lt, sv, clustering=c.parameters)
    got, info = fit_normals_robust(lt, sv, NormalOptions(robust="off"), clustering=c.parameters)
    assert info == {}
    np.testing.assert_array_equal(got.normals, want.normals)
    np.testing.assert_array_equal(got.weights, want.weights)
    auto, info = fit_normals_robust(lt, sv, NormalOptions(), clustering=c.parameters)
    cauchy, _ = fit_normals_robust(lt, sv, NormalOptions(robust="cauchy"), clustering=c.parameters)
    assert NormalOptions().robust == "auto" and info["robust"] == "cauchy"
    np.testing.assert_array_equal(auto.normals, cauchy.normals)
    with pytest.raises(InputError, match="robust"):
        fit_photometric(lt, 1, robust="huber")


def test_reconstruct_with_the_robust_fit_reports_what_it_left_out(tmp_path):
    """`reconstruct --robust tukey` on a DiLiGenT-layout Lambertian sphere: the normals
    stage writes the per-lumitexel fraction left out and its summary the total."""
    import json

    from test_photometric import _sphere_folder

    from lumitexel.lumitexels import LumitexelSet
    from lumitexel.options import ReconstructConfig
    from lumitexel.pipeline import reconstruct

    (tmp_path / "ps").mkdir()
    _sphere_folder(tmp_path / "ps")
    cfg = ReconstructConfig(materials=1, report_views=1, robust="tukey", robust_rounds=1)
    reconstruct(tmp_path / "ps", tmp_path / "w", cfg)
    n = LumitexelSet.load(tmp_path / "w" / "resample" / "lumitexels.npz").n_lumitexels
    per = np.load(tmp_path / "w" / "normals" / "left_out.npy")
    assert per.shape == (n,) and np.all((per >= 0) & (per <= 1))
    man = json.loads((tmp_path / "w" / "normals" / "manifest.json").read_text())
    # a clean Lambertian sphere: Tukey at 4.685 MAD leaves out few samples
    assert man["summary"]["robust_left_out"] < 0.1
    assert man["parameters"]["robust"] == "tukey"
    rep = json.loads((tmp_path / "w" / "summary.json").read_text())
    assert rep["robust"]["left_out"] == pytest.approx(man["summary"]["robust_left_out"], abs=1e-5)


def test_auto_is_cauchy_on_single_view_data():
    lt = lumitexels(sphere(size=12, k=10))
    _, info = fit_photometric(lt, 1, robust="auto", rounds=1)
    assert info["robust"] == "cauchy"


def test_robust_rounds_skip_the_rushmeier_clustering_and_take_the_same_steps():
    """The robust rounds cluster under the kept set's normals (the fitted ones) without
    the ``cluster_normals="auto"`` test against Rushmeier normals: where that test keeps
    the fitted normals (the demo: F-RMS 0.075 vs 0.140), the result is the one of the
    rounds running the test, bit for bit; ``robust_iterations`` sets each round's
    normal rounds."""
    from dataclasses import replace

    from lumitexel.clustering import cluster
    from lumitexel.options import NormalOptions
    from lumitexel.projection import project
    from lumitexel.robust import Kept, RobustOps, fit_normals_robust_with

    class WithTest(RobustOps):  # the rounds as before: the auto test, no explicit starts
        def fit_normals(self, svbrdf, opts, clustering, progress, sample_weights=None):
            if self.round:
                opts = replace(opts, cluster_normals="auto", starts=None)
            return super().fit_normals(svbrdf, opts, clustering, progress, sample_weights)

        def keep(self, *args):
            k = super().keep(*args)
            ops = WithTest(k.ops.lumitexels)
            ops.round = True
            return Kept(ops, k.sample_weights, k.kept, k.left_out, k.mean_weight)

    WithTest.round = False
    lt = lumitexels(sphere(size=12, k=10))
    c = cluster(lt, 1)
    sv = project(lt, c)
    sv.parameters["clustering"] = c.parameters
    opts = NormalOptions(cluster_normals="auto")
    msgs = []
    new, info = fit_normals_robust_with(RobustOps(lt), sv, opts, progress=msgs.append)
    first = next(i for i, m in enumerate(msgs) if m.startswith("robust round"))
    assert any("Rushmeier" in m for m in msgs[:first])  # the plain fit runs the test
    assert not any("Rushmeier" in m for m in msgs[first:])
    old, info_old = fit_normals_robust_with(WithTest(lt), sv, opts)
    np.testing.assert_array_equal(new.normals, old.normals)
    np.testing.assert_array_equal(new.weights, old.weights)
    assert info["scales"] == info_old["scales"]
    msgs = []
    fit_normals_robust_with(RobustOps(lt), sv, replace(opts, robust_iterations=1),
                            progress=msgs.append)  # fmt: skip
    fits = [m for m in msgs if m.startswith("normal fit")]
    assert len(fits) == opts.iterations + opts.robust_rounds * 1


def test_round_projections_run_pfa_on_fewer_lumitexels_and_the_outputs_on_all(monkeypatch):
    """``round_pfa_lumitexels`` caps the PFA of the projections that only feed the next
    normal fit (every normal round's but the last, a robust round's first); the fit's
    outputs (each fit's last projection) run PFA as the input's projection did.  A cap
    at or above every cluster's size changes nothing, bit for bit."""
    from dataclasses import replace

    import lumitexel.normals as normals_mod
    import lumitexel.robust as robust_mod
    from lumitexel.clustering import cluster
    from lumitexel.normals import round_projection
    from lumitexel.options import NormalOptions
    from lumitexel.projection import project
    from lumitexel.robust import fit_normals_robust

    opts = NormalOptions(robust="cauchy", robust_rounds=2, round_pfa_lumitexels=40)
    assert round_projection({"pfa_lumitexels": 1000}, opts) == {"pfa_lumitexels": 40}
    assert round_projection({"pfa_lumitexels": 30}, opts) == {"pfa_lumitexels": 30}
    assert round_projection({}, opts) == {"pfa_lumitexels": 40}
    off = replace(opts, round_pfa_lumitexels=0)
    assert round_projection({"pfa_lumitexels": 1000}, off) == {"pfa_lumitexels": 1000}

    lt = lumitexels(sphere(size=12, k=10))
    c = cluster(lt, 1)
    sv = project(lt, c)
    assert lt.n_lumitexels > 60
    caps, chains = [], []

    def spy(lumitexels, clustering, **kw):
        caps.append(kw.get("pfa_lumitexels"))
        return project(lumitexels, clustering, **kw)

    def robust_spy(lumitexels, clustering, **kw):
        chains.append(kw.get("error_chain", True))
        return spy(lumitexels, clustering, **kw)

    monkeypatch.setattr(normals_mod, "project", spy)
    monkeypatch.setattr(robust_mod, "project", robust_spy)
    o = replace(opts, cluster_normals="mesh")
    capped, _ = fit_normals_robust(lt, sv, o, clustering=c.parameters)
    full = sv.parameters["pfa_lumitexels"]
    # plain fit: rounds 1, 2 capped, 3 full; each robust round: its first projection and
    # rounds 1, 2 capped, 3 full
    assert caps == [40, 40, full] + [40, 40, 40, full] * 2
    # a robust round's first projection computes the error chain only in the last round
    # (the result's chain is that round's)
    assert chains == [False, True]
    caps.clear()
    wide, _ = fit_normals_robust(lt, sv, replace(o, round_pfa_lumitexels=10**6),
                                 clustering=c.parameters)  # fmt: skip
    ref, _ = fit_normals_robust(lt, sv, replace(o, round_pfa_lumitexels=0),
                                clustering=c.parameters)  # fmt: skip
    np.testing.assert_array_equal(wide.normals, ref.normals)
    np.testing.assert_array_equal(wide.weights, ref.weights)
    assert not np.array_equal(capped.weights, ref.weights)


def test_the_rushmeier_projection_of_the_normal_fit_runs_pfa_on_fewer_lumitexels(monkeypatch):
    """The clustering and projection under Rushmeier normals (``cluster_normals`` auto's
    subset test and full run, or ``rushmeier``) only feed the first normal fit: their PFA
    takes ``round_pfa_lumitexels`` as the rounds' does (there is always a round after
    it); the last round's projection, the output, runs PFA on as many as the input's."""
    from dataclasses import replace

    import lumitexel.normals as normals_mod
    from lumitexel.clustering import cluster
    from lumitexel.normals import fit_normals
    from lumitexel.options import NormalOptions
    from lumitexel.projection import project

    lt = lumitexels(sphere(size=12, k=10))
    c = cluster(lt, 1)
    sv = project(lt, c)
    full = sv.parameters["pfa_lumitexels"]
    caps = []

    def spy(lumitexels, clustering, **kw):
        caps.append(kw.get("pfa_lumitexels"))
        return project(lumitexels, clustering, **kw)

    monkeypatch.setattr(normals_mod, "project", spy)
    opts = NormalOptions(round_pfa_lumitexels=40, iterations=2, cluster_normals="rushmeier")
    fit_normals(lt, sv, opts, clustering=c.parameters)
    assert caps == [40, 40, full]  # Rushmeier projection, round 1 capped, round 2 full
    caps.clear()
    # auto: the subset test (any subset: auto_samples below the set's samples) as well
    auto = replace(opts, cluster_normals="auto", auto_samples=lt.n_samples // 2)
    fit_normals(lt, sv, auto, clustering=c.parameters)
    assert len(caps) in (3, 4) and caps[-1] == full and all(k == 40 for k in caps[:-1])


def test_the_plain_fits_lobe_incidence_choice_holds_for_the_robust_rounds(monkeypatch):
    """lobe_incidence auto: the plain fit chooses once (for its last projection); every
    projection of the robust rounds takes that value, none validates again, and the
    result records the choice."""
    from dataclasses import replace

    import lumitexel.normals as normals_mod
    import lumitexel.robust as robust_mod
    from lumitexel.clustering import cluster
    from lumitexel.options import NormalOptions
    from lumitexel.projection import project
    from lumitexel.robust import fit_normals_robust

    lt = lumitexels(sphere(size=12, k=10))
    assert lt.image is not None
    c = cluster(lt, 1)
    sv = project(lt, c, lobe_incidence="auto")
    assert sv.parameters["lobe_incidence"] == "auto"
    seen, record = [], {"requested": "auto", "candidates": []}

    def choose(ops, clus, opts, say=None):  # the choice made: the bound
        seen.append(opts.lobe_incidence)
        return 10.0, record

    asked = []

    def spy(lumitexels, clustering, **kw):
        asked.append(kw.get("lobe_incidence"))
        return project(lumitexels, clustering, **kw)

    monkeypatch.setattr(normals_mod, "choose_incidence", choose)
    monkeypatch.setattr(normals_mod, "project", spy)
    monkeypatch.setattr(robust_mod, "project", spy)
    opts = replace(NormalOptions(), cluster_normals="mesh", robust_rounds=2)
    out, _ = fit_normals_robust(lt, sv, opts, clustering=c.parameters)
    assert seen == ["auto"]  # once, in the plain fit
    # plain fit: rounds 1, 2 without a bound, the last with the choice; then every
    # projection of the two robust rounds (its first and its three rounds') with it
    assert asked == ["auto", "auto", "10.0"] + ["10.0"] * 8
    assert out.parameters["lobe_incidence"] == "10.0"
    assert out.parameters["incidence_choice"] == {**record, "chosen_on": "plain fit"}
