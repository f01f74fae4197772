"""Validation split, spatially coherent projection weights, smoothness by validation."""

import numpy as np
import pytest
from conftest import imaged_varying
from scipy.optimize import nnls as scipy_nnls

from lumitexel import InputError
from lumitexel.options import ProjectOptions
from lumitexel.projection import (
    PRIOR_AUTO_GRID,
    coupled_weights,
    neighbour_graph,
    normal_equations,
    prior_weights,
    project,
    project_weights,
)
from lumitexel.validation import split_samples


@pytest.fixture(scope="module")
def varying():
    return imaged_varying()


# ------------------------------------------------------------------- split
def test_split_is_deterministic_disjoint_and_by_whole_images(varying):
    lt = varying[0].lumitexels
    a, b = split_samples(lt, 0.25, seed=3), split_samples(lt, 0.25, seed=3)
    np.testing.assert_array_equal(a.train_mask, b.train_mask)
    np.testing.assert_array_equal(a.heldout_images, b.heldout_images)
    assert not np.any(a.train_mask & a.validation_mask)
    assert np.all(a.train_mask | a.validation_mask)
    assert a.heldout_images.size == 2  # round(0.25 * 8)
    # whole images: no image id on both sides
    assert not set(lt.image[a.train_mask]) & set(lt.image[a.validation_mask])
    assert set(lt.image[a.validation_mask]) == set(a.heldout_images)
    # the sets hold exactly the masked samples, in order
    np.testing.assert_array_equal(a.train.reflectance, lt.reflectance[a.train_mask])
    np.testing.assert_array_equal(lt.position[a.train_lumitexels], a.train.position)
    # validation lumitexels all have training samples; the others are counted
    owner = lt.sample_lumitexel()
    no_train = ~np.isin(np.arange(lt.n_lumitexels), a.train_lumitexels)
    assert a.unpredictable_samples == int(np.sum(a.validation_mask & no_train[owner]))
    assert a.validation.n_samples + a.unpredictable_samples == a.validation_mask.sum()
    np.testing.assert_array_equal(
        a.train_lumitexels[a.validation_in_train], a.validation_lumitexels
    )
    other = split_samples(lt, 0.25, seed=4)
    assert not np.array_equal(other.heldout_images, a.heldout_images)
    # at least one image held out, at least one kept
    assert split_samples(lt, 0.01).heldout_images.size == 1
    assert split_samples(lt, 0.99).heldout_images.size == 7


def test_split_needs_image_ids(varying):
    lt = varying[0].lumitexels
    one = lt.subset(np.arange(10))
    one.image = np.zeros(one.n_samples, np.int32)
    with pytest.raises(InputError, match="at least 2"):
        split_samples(one)
    with pytest.raises(InputError, match="fraction"):
        split_samples(lt, 1.0)


# ---------------------------------------------------------- coupled solve
def _random_problem(k=30, m=3, rows=6, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.0, 1.0, size=(k, rows, m))
    t_true = rng.uniform(-0.6, 1.0, size=(k, m))  # negative parts: constraints active
    r = np.einsum("kij,kj->ki", a, t_true) + 0.3 * rng.normal(size=(k, rows))
    pos = rng.uniform(size=(k, 3))
    labels = (pos[:, 0] > 0.5).astype(int)
    return a, r, pos, labels


def test_coupled_solve_equals_dense_scipy_nnls():
    a, r, pos, labels = _random_problem()
    k, rows, m = a.shape
    g, h = np.einsum("kri,krj->kij", a, a), np.einsum("kri,kr->ki", a, r)
    off, idx = neighbour_graph(pos, labels, 4)
    assert np.all(labels[np.repeat(np.arange(k), np.diff(off))] == labels[idx])
    lam, mu = 0.7, 0.2
    prior = np.array([1.0, 0.0, 0.0])
    # the stacked system, built independently: data rows, one row block per edge, prior
    blocks, rhs = [], []
    for i in range(k):
        row = np.zeros((rows, k * m))
        row[:, i * m : (i + 1) * m] = a[i]
        blocks.append(row)
        rhs.append(r[i])
    for i in range(k):
        for j in idx[off[i] : off[i + 1]]:
            if j > i:  # each edge once
                row = np.zeros((m, k * m))
                row[:, i * m : (i + 1) * m] = np.sqrt(lam) * np.eye(m)
                row[:, j * m : (j + 1) * m] = -np.sqrt(lam) * np.eye(m)
                blocks.append(row)
                rhs.append(np.zeros(m))
        row = np.zeros((m, k * m))
        row[:, i * m : (i + 1) * m] = np.sqrt(mu) * np.eye(m)
        blocks.append(row)
        rhs.append(np.sqrt(mu) * prior)
    ref, _ = scipy_nnls(np.vstack(blocks), np.concatenate(rhs), maxiter=10000)
    start = np.zeros((k, m))
    t = coupled_weights(g, h, start, (off, idx), lam, mu, sweeps=2000)
    # block coordinate descent converges linearly to the unique minimizer; 2000 sweeps
    # on 30 blocks leave far less than 1e-8
    np.testing.assert_allclose(t.ravel(), ref, atol=1e-8)
    assert np.all(t >= 0) and np.any(t == 0)  # constraints active somewhere


def test_zero_strength_reproduces_todays_weights(varying):
    vs, c = varying
    lt = vs.lumitexels
    today = project(lt, c, basis_size=3, pfa=False, cluster_prior=0)
    zero = project(lt, c, basis_size=3, pfa=False, smoothness=0, cluster_prior="0")
    np.testing.assert_array_equal(zero.weights, today.weights)
    assert "smoothing" not in today.parameters
    # prior 0 is the paper's NNLS, computed independently per cluster
    for k, basis in enumerate(today.bases):
        sel = np.flatnonzero(c.labels == k)
        w = project_weights(lt, basis, sel)[0].astype(np.float32)
        np.testing.assert_array_equal(today.weights[sel, : len(basis)], w)
    # the coupled solver with lam = mu = 0 returns its start exactly ...
    basis = today.bases[0]
    idx = np.flatnonzero(c.labels == 0)
    w, err, status = project_weights(lt, basis, idx)
    g, h, cc = normal_equations(lt, basis, idx)
    graph = neighbour_graph(lt.position[idx], c.labels[idx])
    np.testing.assert_array_equal(coupled_weights(g, h, w, graph, 0.0, 0.0), w)
    # ... and the normal equations are the projection's: same Eq. 6 error
    e = np.einsum("ki,kij,kj->k", w, g, w) - 2 * np.einsum("ki,ki->k", h, w) + cc
    np.testing.assert_allclose(np.maximum(e, 0) / lt.counts[idx], err, rtol=1e-9, atol=1e-14)
    # an independent construction of h: A^T r from numpy per lumitexel (s = 1)
    from lumitexel.brdf.lafortune import predict, stack_params

    i = int(idx[np.argmax(lt.counts[idx])])
    sl = slice(lt.offsets[i], lt.offsets[i + 1])
    nrm = np.repeat(lt.normal[i : i + 1].astype(np.float64), lt.counts[i], axis=0)
    cols = [predict(p, lt.light[sl], lt.view[sl], nrm).ravel() for p in stack_params(basis)]
    amat = np.stack(cols, axis=1)
    j = int(np.flatnonzero(idx == i)[0])
    np.testing.assert_allclose(g[j], amat.T @ amat, rtol=1e-6)
    np.testing.assert_allclose(h[j], amat.T @ lt.reflectance[sl].ravel(), rtol=1e-6)


def test_a_sharp_material_edge_is_kept():
    """Two materials meet along x = 0 (a label edge); coupling smooths each side's noise
    but does not blur the edge, while a label-blind graph does."""
    rng = np.random.default_rng(7)
    nx, ny, m, rows = 40, 20, 2, 9  # 3 samples x 3 channels per lumitexel
    xs, ys = np.meshgrid(np.arange(nx) - nx / 2 + 0.5, np.arange(ny))
    pos = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    labels = (pos[:, 0] > 0).astype(int)
    truth = np.where(labels[:, None] == 0, [1.0, 0.2], [0.3, 1.0])
    a = rng.uniform(0.2, 1.0, size=(pos.shape[0], rows, m))
    r = np.einsum("kij,kj->ki", a, truth) + 0.15 * rng.normal(size=(pos.shape[0], rows))
    g, h = np.einsum("kri,krj->kij", a, a), np.einsum("kri,kr->ki", a, r)
    start = np.array([scipy_nnls(a[i], r[i])[0] for i in range(pos.shape[0])])
    lam = 1.0 * np.median(np.einsum("kii->k", g) / m)
    kept = coupled_weights(g, h, start, neighbour_graph(pos, labels, 6), lam, 0.0, sweeps=50)
    blind = coupled_weights(g, h, start, neighbour_graph(pos, np.zeros_like(labels), 6), lam,
                            0.0, sweeps=50)  # fmt: skip
    edge = np.abs(pos[:, 0]) < 1.0  # the columns either side of the edge
    err = {n: np.abs(w - truth)[edge].mean() for n, w in
           (("nnls", start), ("kept", kept), ("blind", blind))}  # fmt: skip
    # noise of the independent fits ~0.1; the coupled fit averages ~6 neighbours
    assert err["kept"] < 0.6 * err["nnls"]
    assert err["blind"] > 1.5 * err["kept"]  # the blind graph mixes the two materials
    # the mean weight on either side of the edge is that side's truth within noise
    for side in (0, 1):
        sel = edge & (labels == side)
        np.testing.assert_allclose(kept[sel].mean(axis=0), truth[sel][0], atol=0.05)


def test_prior_only_solve_equals_dense_scipy_nnls():
    """No coupling (smoothness 0), prior mu > 0: each lumitexel's solve is the NNLS of its
    data rows stacked on sqrt(mu) I t = sqrt(mu) p, exact in one sweep."""
    a, r, pos, labels = _random_problem(k=20, seed=3)
    k, rows, m = a.shape
    g, h = np.einsum("kri,krj->kij", a, a), np.einsum("kri,kr->ki", a, r)
    empty = (np.zeros(k + 1, dtype=np.int64), np.zeros(0, dtype=np.int64))
    prior = np.array([0.2, 0.5, 0.3])
    for mu in (0.05, 1.0, 30.0):
        t = coupled_weights(g, h, np.zeros((k, m)), empty, 0.0, mu, prior, sweeps=1)
        for i in range(k):
            stacked = np.vstack([a[i], np.sqrt(mu) * np.eye(m)])
            ref, _ = scipy_nnls(stacked, np.concatenate([r[i], np.sqrt(mu) * prior]))
            np.testing.assert_allclose(t[i], ref, atol=1e-10)
        # the same through prior_weights (the regularized-NNLS kernel), value kind
        np.testing.assert_allclose(prior_weights(g, h, np.zeros((k, m)), mu, prior), t,
                                   atol=1e-10)  # fmt: skip
        # shape kind: the stacked rows sqrt(mu) (I - p p^T / p.p) t = 0
        ts = prior_weights(g, h, np.zeros((k, m)), mu, prior, "shape")
        proj = np.eye(m) - np.outer(prior, prior) / (prior @ prior)
        for i in range(k):
            stacked = np.vstack([a[i], np.sqrt(mu) * proj])
            ref, _ = scipy_nnls(stacked, np.concatenate([r[i], np.zeros(m)]))
            np.testing.assert_allclose(ts[i], ref, atol=1e-9)
    # a strong prior pulls every lumitexel to the prior; the shape prior to its direction,
    # with the scale of the lumitexel's own least-squares fit along it
    t = coupled_weights(g, h, np.zeros((k, m)), empty, 0.0, 1e8, prior, sweeps=1)
    np.testing.assert_allclose(t, np.broadcast_to(prior, t.shape), atol=1e-6)
    ts = prior_weights(g, h, np.zeros((k, m)), 1e8, prior, "shape")
    alpha = np.maximum(h @ prior, 0) / np.einsum("i,kij,j->k", prior, g, prior)
    np.testing.assert_allclose(ts, alpha[:, None] * prior[None, :], atol=1e-5)


def test_prior_auto_is_the_default_and_validated(varying):
    vs, c = varying
    lt = vs.lumitexels
    assert ProjectOptions().cluster_prior == "auto" and ProjectOptions().smoothness == "0"
    sv = project(lt, c, basis_size=3, pfa=False)
    rec = sv.parameters["smoothing"]
    cands = rec["candidates"]
    grid = [b for b in PRIOR_AUTO_GRID if b > 0]
    assert [(x["cluster_prior"], x["prior_kind"]) for x in cands] == [(0.0, "value")] + [
        (b, "value") for b in grid] + [(b, "shape") for b in grid]  # fmt: skip
    assert all(x["smoothness"] == 0.0 for x in cands)
    errs = [x["validation_rms"] for x in cands]
    best = cands[int(np.argmin(errs))]
    assert (rec["cluster_prior"], rec["prior_kind"]) == (best["cluster_prior"], best["prior_kind"])
    # the chosen values, not "auto", are the SVBRDF's parameters (what a later projection of
    # it, the normal fit's rounds, reuses); the request is kept beside the candidates
    assert rec["requested"] == {"cluster_prior": "auto", "prior_kind": "auto"}
    assert ProjectOptions(cluster_prior=sv.parameters["cluster_prior"]).cluster_prior == (
        ProjectOptions(cluster_prior=best["cluster_prior"]).cluster_prior)  # fmt: skip
    assert sv.parameters["prior_kind"] == best["prior_kind"]
    # the chosen prior's weights on all samples: each lumitexel's own regularized NNLS
    # (independently: scipy on G + mu s I, h + mu s p through a Cholesky factor)
    from lumitexel.projection import _scale

    mu, kind = rec["cluster_prior"], rec["prior_kind"]
    for k, basis in enumerate(sv.bases):
        sel = np.flatnonzero(c.labels == k)
        g, h, _ = normal_equations(lt, basis, sel)
        reg = mu * _scale(g)
        m = len(basis)
        p = np.eye(m)[0]
        rmat, rvec = (reg * np.eye(m), reg * p) if kind == "value" else (
            reg * (np.eye(m) - np.outer(p, p)), np.zeros(m))  # fmt: skip
        for j in range(0, sel.size, 97):
            if reg == 0.0:
                break
            low = np.linalg.cholesky(g[j] + rmat)
            ref, _ = scipy_nnls(low.T, np.linalg.solve(low, h[j] + rvec))
            np.testing.assert_allclose(sv.weights[sel[j], : len(basis)], ref, rtol=1e-4,
                                       atol=1e-6)  # fmt: skip
    # few samples (3-6) per lumitexel, 3 basis BRDFs: the prior helps on held-out views
    assert min(errs) < errs[0]
    # a set without image ids keeps the paper's projection (the reason recorded)
    lt2 = vs.lumitexels.subset(np.arange(lt.n_lumitexels))
    lt2.image = None
    sv2 = project(lt2, c, basis_size=3, pfa=False)
    assert "image ids" in sv2.parameters["smoothing"]["validation"]
    ref = project(lt2, c, basis_size=3, pfa=False, cluster_prior=0)
    np.testing.assert_array_equal(sv2.weights, ref.weights)


# ---------------------------------------------------------- by validation
def test_auto_records_candidates_and_picks_the_lowest(varying):
    vs, c = varying
    lt = vs.lumitexels
    sv = project(lt, c, basis_size=3, pfa=False, smoothness="auto")
    rec = sv.parameters["smoothing"]
    errs = [x["validation_rms"] for x in rec["candidates"]]
    assert len(errs) == 16 and rec["candidates"][0]["smoothness"] == 0.0
    best = rec["candidates"][int(np.argmin(errs))]
    assert (rec["smoothness"], rec["cluster_prior"]) == (
        best["smoothness"], best["cluster_prior"])  # fmt: skip
    # few samples (3-6) and smooth drift: coupling must help on held-out views here
    assert min(errs) < 0.95 * errs[0]
    assert rec["validation"]["heldout_images"] and sv.parameters["smoothness"] == "auto"
    # the held-out figure of the zero candidate is today's projection fitted on the split
    split = split_samples(lt, 0.2, 0)
    np.testing.assert_allclose(errs[0], _zero_candidate_rms(split, c.labels, sv.bases), rtol=1e-9)


def _zero_candidate_rms(split, labels, bases):
    """Validation RMS of the prior-free candidate in numpy: each training lumitexel's
    NNLS weights in its cluster's basis, the held-out samples' Eq. 6 error under them."""
    lab = labels[split.train_lumitexels]
    sse = 0.0
    for k, basis in enumerate(bases):
        ti = np.flatnonzero(lab == k)
        w = project_weights(split.train, basis, ti)[0]
        vi = np.flatnonzero(lab[split.validation_in_train] == k)
        g, h, cc = normal_equations(split.validation, basis, vi)
        t = w[np.searchsorted(ti, split.validation_in_train[vi])]
        sse += np.sum(np.einsum("ki,kij,kj->k", t, g, t) - 2 * np.einsum("ki,ki->k", h, t) + cc)
    return np.sqrt(sse / (3 * split.validation.n_samples))


def test_smoothness_option_values():
    assert ProjectOptions(smoothness="auto").smoothness == "auto"
    assert ProjectOptions(smoothness="0.1").smoothness == "0.1"
    assert ProjectOptions(smoothness=1).smoothness == "1.0"
    assert ProjectOptions(smoothness=0.0).smoothness == "0"
    for bad in ("-1", "x", float("nan"), True):
        with pytest.raises(InputError, match="smoothness"):
            ProjectOptions(smoothness=bad)


def test_validation_pfa_bases_never_see_the_held_out_samples(varying):
    """``validation_pfa``: the prior's validation bases are a PFA on the split's training
    samples only.  Scaling the held-out images' samples leaves them bit for bit as they
    were (the bases of the projection, fitted to all samples, change), and the candidates'
    validation errors are the ones of those bases (the zero candidate recomputed in
    numpy from the training-only bases)."""
    import dataclasses

    from lumitexel.projection import SetOps, initial_bases

    vs, c = varying
    lt = vs.lumitexels
    split = split_samples(lt, 0.2, 0)
    held = np.isin(lt.image, split.heldout_images)
    refl = lt.reflectance.copy()
    refl[held] *= 1.7
    other = dataclasses.replace(lt, reflectance=refl)
    opts = ProjectOptions(basis_size=3, pfa_iterations=5)
    start = initial_bases(lt, c, 3, opts.variant, opts.neighbours)
    jobs = [(np.flatnonzero(c.labels == k), start[k]) for k in range(len(start))]
    a = SetOps(lt).validation_bases(jobs, opts)
    b = SetOps(other).validation_bases(jobs, opts)
    for ba, bb in zip(a, b, strict=True):
        for x, y in zip(ba, bb, strict=True):
            np.testing.assert_array_equal(x.to_params(), y.to_params())
    full_a = SetOps(lt).pfa(jobs, opts.s, opts.pfa_iterations)
    full_b = SetOps(other).pfa(jobs, opts.s, opts.pfa_iterations)
    pairs = [(x, y) for ba, bb in zip(full_a, full_b, strict=True)
             for x, y in zip(ba, bb, strict=True)]  # fmt: skip
    assert any(not np.array_equal(x.to_params(), y.to_params()) for x, y in pairs)
    sv = project(lt, c, basis_size=3, pfa_iterations=5, cluster_prior="auto",
                 validation_pfa=True)  # fmt: skip
    errs = [x["validation_rms"] for x in sv.parameters["smoothing"]["candidates"]]
    np.testing.assert_allclose(errs[0], _zero_candidate_rms(split, c.labels, a), rtol=1e-9)


def test_angle_validation_scores_the_widest_light_view_angles(varying):
    """``validation_split="angle"``: the prior's candidates are scored on the samples of
    the widest light-view angles (``split_samples(by="angle")``), recorded as such; the
    prior-free candidate's validation RMS is that split's, recomputed in numpy."""
    vs, c = varying
    lt = vs.lumitexels
    sv = project(lt, c, basis_size=3, pfa=False, cluster_prior="auto", validation_split="angle")
    rec = sv.parameters["smoothing"]
    assert rec["validation"]["by"] == "angle"
    split = split_samples(lt, 0.2, by="angle")
    assert rec["validation"]["validation_samples"] == split.validation.n_samples
    errs = [x["validation_rms"] for x in rec["candidates"]]
    np.testing.assert_allclose(errs[0], _zero_candidate_rms(split, c.labels, sv.bases),
                               rtol=1e-9)  # fmt: skip
    views = project(lt, c, basis_size=3, pfa=False, cluster_prior="auto")
    assert "by" not in views.parameters["smoothing"]["validation"]
    with pytest.raises(InputError, match="validation_split"):
        ProjectOptions(validation_split="light")
