"""Per-lumitexel diffuse tint (lumitexel.tint): closed form, equivalence, fit, choice, IO."""

import numpy as np
import pytest
from conftest import random_hemisphere

from lumitexel import Lafortune
from lumitexel.errors import InputError
from lumitexel.lumitexels import LumitexelSet
from lumitexel.projection import SVBRDF
from lumitexel.robust import fit_tint, predict_samples
from lumitexel.tint import diffuse_part, expand_tint, solve_tint, stiffness

A = Lafortune.modified_phong([0.30, 0.20, 0.10], [25.0])
B = Lafortune.modified_phong([0.10, 0.25, 0.30], [8.0], ks=0.5)
C = Lafortune.modified_phong([0.20, 0.20, 0.20], [60.0])


def tinted_set(n=300, k=12, seed=0, tint=True, noise=0.0):
    """Lumitexels of two clusters (bases [A, B] and [C]) under random weights; the
    observations are the model's with a per-lumitexel diffuse tint (or none); per-sample
    image ids 0..9."""
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    nrm[:, 2] = np.abs(nrm[:, 2]) + 1.0
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    per = np.repeat(nrm, k, axis=0)
    light = random_hemisphere(per, rng).astype(np.float32)
    view = random_hemisphere(per, rng).astype(np.float32)
    image = np.tile(np.arange(10), n * k // 10 + 1)[: n * k].astype(np.int32)
    lt = LumitexelSet(offsets=np.arange(0, n * k + 1, k), position=nrm, normal=nrm,
                      light=light, view=view, reflectance=np.zeros((n * k, 3), np.float32),
                      image=image)  # fmt: skip
    labels = (np.arange(n) % 2).astype(np.int32)
    w = rng.uniform(0.3, 1.2, (n, 2)).astype(np.float32)
    w[labels == 1, 1] = 0.0
    sv = SVBRDF(labels, [[A, B], [C]], w, normals=nrm.astype(np.float32))
    tau = rng.uniform(0.6, 1.5, (n, 3)) if tint else None
    obs = predict_samples(lt, SVBRDF(labels, sv.bases, w, normals=sv.normals, tint=tau))
    if noise:
        obs = obs * (1.0 + noise * rng.standard_normal(obs.shape))
    lt.reflectance = obs.astype(np.float32)
    return lt, sv, tau


def _random_sums(seed, fewest, n, low):
    """Random lumitexels of ``fewest``..8 samples: counts, offsets, observed, predicted and
    diffuse samples (uniform in [low, 1)) and sample weights (in [0, 2))."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(fewest, 9, n)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    obs, pred, d = rng.uniform(low, 1, (3, offsets[-1], 3))
    return counts, offsets, obs, pred, d, rng.uniform(0, 2, offsets[-1])


def test_solve_tint_is_the_ridge_least_squares_of_each_lumitexel_and_channel():
    counts, offsets, obs, pred, d, w = _random_sums(1, 1, 40, 0.0)
    # the prior's unit: the median over lumitexels of the channels' mean sum w d^2
    unit = np.median([np.mean([np.sum(w[a:b] * d[a:b, c] ** 2) for c in range(3)])
                      for a, b in zip(offsets[:-1], offsets[1:], strict=True)])  # fmt: skip
    for mu in (0.0, 0.7):
        tau = solve_tint(offsets, obs, pred, d, "diffuse", mu, w)
        np.testing.assert_allclose(tau, solve_tint(offsets, obs, pred, d, "diffuse", mu, w,
                                                   unit), rtol=1e-13)  # fmt: skip
        for i in range(counts.size):
            sl = slice(offsets[i], offsets[i + 1])
            lam = mu * unit
            for c in range(3):
                a = np.concatenate([np.sqrt(w[sl]) * d[sl, c], [np.sqrt(lam)]])[:, None]
                b = np.concatenate([np.sqrt(w[sl]) * (obs[sl, c] - pred[sl, c]), [0.0]])
                delta = np.linalg.lstsq(a, b, rcond=None)[0][0]
                assert tau[i, c] == pytest.approx(max(1.0 + delta, 0.0), rel=1e-10, abs=1e-12)


def test_chroma_tint_solves_the_constrained_least_squares():
    """``chroma``: the same objective under ``sum_c D_c delta_c = 0``, against the KKT
    system solved by numpy per lumitexel."""
    counts, offsets, obs, pred, d, w = _random_sums(2, 2, 30, 0.2)
    unit = stiffness(offsets, d, w)
    for mu in (0.0, 0.5):
        tau = solve_tint(offsets, obs, pred, d, "chroma", mu, w)
        for i in range(counts.size):
            sl = slice(offsets[i], offsets[i + 1])
            dd = np.array([np.sum(w[sl] * d[sl, c] ** 2) for c in range(3)])
            dr = np.array([np.sum(w[sl] * d[sl, c] * (obs[sl, c] - pred[sl, c])) for c in range(3)])
            lam = mu * unit
            kkt = np.zeros((4, 4))
            kkt[:3, :3] = 2 * np.diag(dd + lam)
            kkt[:3, 3] = kkt[3, :3] = dd
            delta = np.linalg.solve(kkt, np.concatenate([2 * dr, [0.0]]))[:3]
            np.testing.assert_allclose(tau[i], np.maximum(1.0 + delta, 0.0), rtol=1e-9)
            assert np.dot(dd, tau[i] - 1.0) == pytest.approx(0.0, abs=1e-9 * dd.sum())


def test_expanded_svbrdf_predicts_the_tinted_blend():
    """``expand_tint``: lobes alone plus three colour BRDFs, all weights >= 0, equal to
    ``sum_k t_k (lobes_k + tau rho_d,k) u_z`` evaluated sample by sample here."""
    lt, sv, _ = tinted_set(n=60, k=6, tint=False)
    tau = np.random.default_rng(3).uniform(0.5, 1.5, (60, 3))
    tinted = SVBRDF(sv.labels, sv.bases, sv.weights, normals=sv.normals, tint=tau)
    ex = expand_tint(tinted)
    assert ex.tint is None and np.all(ex.weights >= 0)
    assert [len(b) for b in ex.bases] == [7, 5]
    got = predict_samples(lt, tinted)
    np.testing.assert_allclose(predict_samples(lt, ex), got, rtol=0, atol=0)
    owner = lt.sample_lumitexel()
    n = sv.normals[owner].astype(np.float64)
    light, view = lt.light.astype(np.float64), lt.view.astype(np.float64)
    uz = np.einsum("ij,ij->i", light, n)
    vz = np.einsum("ij,ij->i", view, n)
    lit = (uz > 0) & (vz > 0)
    want = np.zeros_like(got)
    for i in range(lt.n_samples):
        lum = owner[i]
        basis, t = sv.lumitexel_brdfs(lum)
        for b, tk in zip(basis, t, strict=True):
            f = b.predict(light[i : i + 1], view[i : i + 1], n[i : i + 1])[0]
            f = f - b.rho_d * uz[i] * lit[i] + tau[lum] * b.rho_d * uz[i] * lit[i]
            want[i] += tk * f
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    # the diffuse part alone: the untinted blend without its lobes
    d = predict_samples(lt, diffuse_part(sv))
    rho = np.stack([np.stack([b.rho_d for b in basis]) for basis in [[A, B], [C, C]]])
    alb = np.einsum("ik,ikc->ic", sv.weights.astype(np.float64), rho[sv.labels])
    np.testing.assert_allclose(d, alb[owner] * (uz * lit)[:, None], rtol=1e-5, atol=1e-7)


def test_fit_recovers_a_diffuse_tint_from_exact_samples():
    lt, sv, tau = tinted_set(seed=4)
    out = fit_tint(lt, sv, "diffuse", robust="off")
    rec = out.parameters["tint"]
    assert (rec["mode"], rec["prior"]) == ("diffuse", 0.0)
    np.testing.assert_allclose(out.tint, tau, rtol=2e-4)
    # the prior chosen by the held-out images (scored under weights solved again without
    # them, which take up part of the tint: not exact there): 0 fits exact data best
    rms = {c["prior"]: c["validation_rms"] for c in rec["candidates"]}
    assert rms[0.0] < rms[1.0]


def test_auto_chooses_a_tint_where_colour_varies_and_off_where_it_does_not():
    lt, sv, _ = tinted_set(seed=5, noise=0.01)
    on = fit_tint(lt, sv, "auto")
    rec = on.parameters["tint"]
    assert rec["mode"] in ("chroma", "diffuse") and on.tint is not None
    cands = {(c["mode"], c["prior"]): c["validation_rms"] for c in rec["candidates"]}
    assert cands[(rec["mode"], rec["prior"])] == min(cands.values()) < 0.99 * cands[("off", 0.0)]
    # the same set without colour variation (1 % noise): nothing to gain, no tint
    plain, sv0, _ = tinted_set(seed=5, noise=0.01, tint=False)
    off = fit_tint(plain, sv0, "auto")
    assert off.tint is None and off.parameters["tint"]["mode"] == "off"


def test_off_leaves_the_svbrdf_untinted_and_a_single_image_chooses_off():
    lt, sv, _ = tinted_set(n=40, seed=6)
    assert fit_tint(lt, sv, "off").tint is None
    lt.image = np.zeros(lt.n_samples, np.int32)
    out = fit_tint(lt, sv, "auto")
    assert out.tint is None and "single image" in out.parameters["tint"]["note"]
    with pytest.raises(InputError, match="tint: 'auto', 'off'"):
        fit_tint(lt, sv, "blue")


def test_svbrdf_round_trip_keeps_the_tint_and_names_a_bad_one(tmp_path):
    lt, sv, tau = tinted_set(n=20, k=2, seed=7)
    tinted = SVBRDF(sv.labels, sv.bases, sv.weights, normals=sv.normals, tint=tau)
    tinted.save(tmp_path)
    back = SVBRDF.load(tmp_path)
    np.testing.assert_array_equal(back.tint, tau.astype(np.float32))
    bad = tau.astype(np.float32)
    bad[4, 2] = -0.5
    np.save(tmp_path / "tint.npy", bad)
    with pytest.raises(InputError, match=r"tint\.npy: tint\[4, 2\]"):
        SVBRDF.load(tmp_path)
    np.save(tmp_path / "tint.npy", bad[:5])
    with pytest.raises(InputError, match=r"tint\.npy: shape \(5, 3\), expected \(20, 3\)"):
        SVBRDF.load(tmp_path)
    sv.save(tmp_path)  # an untinted fit in the same directory: no stale tint
    assert SVBRDF.load(tmp_path).tint is None


def test_choice_scores_each_candidate_on_the_held_out_images_of_the_refit_model():
    """``choose_tint``: a candidate's validation RMS is that of the held-out images'
    samples of the lumitexels the refit determined, under the refitted model's prediction
    plus the tint fitted on the other images (recomputed here with ``solve_tint`` and the
    same split)."""
    from lumitexel.tint import CANDIDATES, choose_tint
    from lumitexel.validation import heldout_images

    lt, sv, _ = tinted_set(n=80, seed=8, noise=0.02)
    pred = predict_samples(lt, sv)
    diff = predict_samples(lt, diffuse_part(sv))
    rng = np.random.default_rng(9)
    vp, vd = pred * rng.uniform(0.9, 1.1, pred.shape), diff * 1.05
    scored = rng.random(lt.n_lumitexels) < 0.7  # the lumitexels the refit determined
    seen = {}

    def refit(held):
        seen["held"] = held
        return vp, vd, scored

    w = rng.uniform(0.5, 1.0, lt.n_samples)
    tau, rec = choose_tint(lt, pred, diff, w, "auto", 0.2, 3, refit)
    held = np.isin(lt.image, heldout_images(np.arange(10), 0.2, 3))
    np.testing.assert_array_equal(seen["held"], held)
    obs = lt.reflectance.astype(np.float64)
    owner = lt.sample_lumitexel()
    sel = held & scored[owner]
    assert rec["validation_samples"] == sel.sum() < held.sum()
    for (mode, mu), c in zip(CANDIDATES, rec["candidates"], strict=True):
        p = vp.copy()
        if mode != "off":
            t = solve_tint(lt.offsets, obs, vp, vd, mode, mu, np.where(held, 0.0, w))
            p = p + (t[owner] - 1.0) * vd
        want = np.sqrt(np.mean((p[sel] - obs[sel]) ** 2))
        assert c["validation_rms"] == pytest.approx(want, rel=1e-12)
    # the chosen tint is fitted on every sample with the model's own prediction
    best = min(rec["candidates"], key=lambda c: c["validation_rms"])
    assert (rec["mode"], rec["prior"]) == (best["mode"], best["prior"])
    np.testing.assert_array_equal(tau, solve_tint(lt.offsets, obs, pred, diff, rec["mode"],
                                                  rec["prior"], w))  # fmt: skip


def test_a_large_set_is_validated_on_a_draw_and_solved_block_by_block(monkeypatch):
    """Above ``TINT_LUMITEXELS`` the choice is made on a seeded draw of lumitexels and the
    chosen tint solved block by block: equal to one solve over the whole set."""
    from lumitexel import robust

    monkeypatch.setattr(robust, "TINT_LUMITEXELS", 120)
    monkeypatch.setattr(robust, "TINT_BLOCK", 64)
    lt, sv, _ = tinted_set(n=300, seed=10, noise=0.01)
    out = fit_tint(lt, sv, "diffuse", robust="off")
    rec = out.parameters["tint"]
    assert rec["lumitexels"] == 120 and rec["mode"] == "diffuse"
    # the prior's unit of the drawn lumitexels (the seed's draw; robust off: weights 1)
    few = np.sort(np.random.default_rng(0).choice(300, 120, replace=False))
    sub = lt.subset(few)
    sub_sv = SVBRDF(sv.labels[few], sv.bases, sv.weights[few], normals=sv.normals[few])
    unit = stiffness(sub.offsets, predict_samples(sub, diffuse_part(sub_sv)))
    whole = solve_tint(lt.offsets, lt.reflectance, predict_samples(lt, sv),
                       predict_samples(lt, diffuse_part(sv)), "diffuse", rec["prior"],
                       scale=unit)  # fmt: skip
    np.testing.assert_allclose(out.tint, whole, rtol=1e-6)
    assert rec["spread"] == pytest.approx(np.std(whole, axis=0).tolist(), rel=1e-5)


def test_the_svbrdf_renderer_shades_the_tinted_blend():
    """``SVBRDFRenderer.shade`` of a tinted SVBRDF: the tinted blend of the nearest
    lumitexel, as ``predict_samples`` gives it for the same directions."""
    import trimesh

    from lumitexel.geometry import Mesh
    from lumitexel.render import SVBRDFRenderer

    lt, sv, _ = tinted_set(n=50, k=4, seed=11, tint=False)
    tau = np.random.default_rng(12).uniform(0.5, 1.5, (50, 3))
    tinted = SVBRDF(sv.labels, sv.bases, sv.weights, normals=sv.normals, tint=tau)
    tm = trimesh.creation.icosphere(subdivisions=1)
    rend = SVBRDFRenderer(Mesh(tm.vertices, tm.faces, tm.vertices), lt, tinted)
    owner = lt.sample_lumitexel()
    got = rend.shade(lt.position[owner], lt.normal[owner], None, lt.light.astype(np.float64),
                     lt.view.astype(np.float64))  # fmt: skip
    np.testing.assert_allclose(got, predict_samples(lt, tinted), rtol=1e-6, atol=1e-9)
