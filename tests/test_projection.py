import math

import numpy as np
import pytest
from conftest import imaged_varying
from scipy.optimize import nnls as scipy_nnls

from lumitexel import InputError, Lafortune
from lumitexel.clustering import Clustering, cluster
from lumitexel.kernels.nnls import nnls
from lumitexel.kernels.projection import FEW_SAMPLES, OK, RANK_DEFICIENT
from lumitexel.projection import (
    SVBRDF,
    _pfa,
    brdf_distance,
    cluster_adjacency,
    initial_bases,
    lobe_bounds,
    project,
    project_weights,
    sampling_spacing,
)
from lumitexel.synthetic import heldout_directions, synthetic_lumitexels, varying_lumitexels


def test_nnls_matches_scipy():
    rng = np.random.default_rng(0)
    for rows, m in ((30, 4), (12, 6), (8, 8), (50, 3)):
        a = rng.normal(size=(300, rows, m))
        b = rng.normal(size=(300, rows)) + a @ rng.uniform(-1, 1, m)
        x, ok = nnls(a, b)
        assert ok.all() and np.all(x >= 0)
        ref = np.array([scipy_nnls(a[i], b[i])[0] for i in range(300)])
        np.testing.assert_allclose(x, ref, atol=1e-9)
    # single system form
    x1, ok1 = nnls(a[0], b[0])
    np.testing.assert_allclose(x1, ref[0], atol=1e-9)
    assert ok1


def test_nnls_with_dependent_columns_is_still_optimal():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(20, 3))
    a = np.column_stack([a, a[:, 0] + a[:, 1]])  # 4th column dependent
    b = a @ np.array([1.0, 1.0, 0.5, 1.0]) + 0.1 * rng.normal(size=20)
    x, _ = nnls(a, b)
    ref, res = scipy_nnls(a, b)
    assert np.all(x >= 0)
    np.testing.assert_allclose(np.linalg.norm(a @ x - b), res, rtol=1e-9)


def _materials():
    return [
        Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0]),
        Lafortune.modified_phong([0.1, 0.4, 0.1], [60.0]),
        Lafortune.modified_phong([0.1, 0.1, 0.5], [8.0]),
    ]


def test_recovers_known_weights_of_noise_free_blends():
    basis = _materials()
    syn = synthetic_lumitexels([basis[0]], n_lumitexels=500, noise=0.0, seed=3)
    lt = syn.lumitexels
    rng = np.random.default_rng(4)
    true_w = rng.uniform(0.0, 1.0, (500, 3))
    true_w[rng.random((500, 3)) < 0.3] = 0.0  # some weights exactly zero
    nrm = np.repeat(lt.normal, lt.counts, axis=0)
    owner = lt.sample_lumitexel()
    refl = sum(
        true_w[owner, k : k + 1] * b.predict(lt.light, lt.view, nrm) for k, b in enumerate(basis)
    )
    lt.reflectance = refl.astype(np.float32)
    w, err, status = project_weights(lt, basis)
    assert np.all(status == OK)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w, true_w, atol=2e-5)
    assert err.max() < 1e-9


def test_projection_equals_scipy_on_the_stacked_system():
    basis = _materials()
    syn = synthetic_lumitexels([basis[1]], n_lumitexels=200, noise=0.1, seed=5)
    lt = syn.lumitexels
    nrm = np.repeat(lt.normal, lt.counts, axis=0)
    cols = np.stack([b.predict(lt.light, lt.view, nrm) for b in basis], axis=-1)  # (S, 3, m)
    for s in (1.0, 0.3):
        w, err, status = project_weights(lt, basis, s=s)
        wmat = np.eye(3) - (1 - math.sqrt(s)) / 3 * np.ones((3, 3))  # W^T W = M
        for i in range(0, 200, 17):
            a, b = lt.offsets[i], lt.offsets[i + 1]
            am = np.einsum("cd,sdk->sck", wmat, cols[a:b]).reshape(-1, 3)
            bm = (lt.reflectance[a:b].astype(np.float64) @ wmat.T).ravel()
            ref, res = scipy_nnls(am, bm)
            np.testing.assert_allclose(w[i], ref, atol=1e-8)
            np.testing.assert_allclose(err[i], res**2 / (b - a), rtol=1e-6, atol=1e-12)


def test_fallback_for_few_samples_and_rank_deficiency():
    basis = _materials()
    syn = synthetic_lumitexels([basis[0]], n_lumitexels=100, samples=(2, 5), noise=0.02, seed=6)
    lt = syn.lumitexels
    w, _, status = project_weights(lt, basis)
    few = lt.counts < 3
    assert few.any() and np.all(status[few] == FEW_SAMPLES)
    # the fallback is the cluster BRDF alone with its least-squares weight
    for i in np.flatnonzero(few)[:5]:
        a, b = lt.offsets[i], lt.offsets[i + 1]
        col = basis[0].predict(lt.light[a:b], lt.view[a:b], lt.normal[i]).ravel()
        obs = lt.reflectance[a:b].astype(np.float64).ravel()
        np.testing.assert_allclose(w[i, 0], max(col @ obs / (col @ col), 0.0), rtol=1e-6)
        assert np.all(w[i, 1:] == 0)
    # duplicated basis BRDFs make every system rank deficient once both are needed
    dup = [basis[0], basis[1], basis[1].copy()]
    lt2 = synthetic_lumitexels([basis[0]], n_lumitexels=50, noise=0.0, seed=7).lumitexels
    nrm = np.repeat(lt2.normal, lt2.counts, axis=0)
    lt2.reflectance = (
        0.5 * basis[0].predict(lt2.light, lt2.view, nrm)
        + basis[1].predict(lt2.light, lt2.view, nrm)
    ).astype(np.float32)
    w2, _, st2 = project_weights(lt2, dup)
    assert np.all(st2 == RANK_DEFICIENT)
    nrm2 = np.repeat(lt2.normal, lt2.counts, axis=0)
    col = basis[0].predict(lt2.light, lt2.view, nrm2)
    owner = lt2.sample_lumitexel()
    ref = np.bincount(owner, np.sum(col * lt2.reflectance, 1)) / np.bincount(
        owner, np.sum(col**2, 1)
    )
    np.testing.assert_allclose(w2[:, 0], ref, rtol=1e-6)
    assert np.all(w2[:, 1:] == 0)


def test_a_basis_brdf_predicting_nothing_gets_no_weight():
    """A lobe whose far tail is all a lumitexel sees (values ~1e-100) must not get a weight
    of 1e100 (float32 storage overflowed, seen in PFA bases): it takes no part, and the
    other weights are scipy's NNLS without it."""
    basis = _materials()[:2]
    # rho_d = 0 and a weak lobe (b = 0.2 u_z v_z <= 0.2) with a large exponent
    tail = Lafortune.from_params(np.tile([0.0, 0.0, 0.2, 60.0], (3, 1)))
    syn = synthetic_lumitexels([basis[0]], n_lumitexels=60, noise=0.05, seed=9)
    lt = syn.lumitexels
    nrm = np.repeat(lt.normal, lt.counts, axis=0)
    tail_pred = tail.predict(lt.light, lt.view, nrm)
    assert 0 < tail_pred.max() < 1e-30  # there, but negligible
    w, err, status = project_weights(lt, basis + [tail])
    assert np.all(np.isfinite(w)) and np.all(w[:, 2] == 0)
    cols = np.stack([b.predict(lt.light, lt.view, nrm) for b in basis], axis=-1)
    for i in range(0, 60, 7):
        a, b = lt.offsets[i], lt.offsets[i + 1]
        ref, _ = scipy_nnls(cols[a:b].reshape(-1, 2), lt.reflectance[a:b].astype(float).ravel())
        np.testing.assert_allclose(w[i, :2], ref, rtol=1e-6, atol=1e-9)


def test_initial_bases_order_and_contents():
    mats = _materials()
    syn = synthetic_lumitexels(mats, n_lumitexels=900, noise=0.02, seed=8)
    c = cluster(syn.lumitexels, 3)
    bases = initial_bases(syn.lumitexels, c, basis_size=5, variant=0.2)
    assert len(bases) == 3
    adj = cluster_adjacency(syn.lumitexels, c.labels)
    assert np.all(adj == adj.T) and np.all(np.diag(adj) == 0)
    for j, basis in enumerate(bases):
        assert len(basis) == 5
        f = c.brdfs[j]
        np.testing.assert_array_equal(basis[0].to_params(), f.to_params())
        np.testing.assert_allclose(basis[1].rho_d, 1.2 * f.rho_d)
        np.testing.assert_allclose(basis[1].n, 1.2 * f.n)
        np.testing.assert_allclose(basis[2].rho_d, 0.8 * f.rho_d)
        np.testing.assert_array_equal(basis[2].cz, f.cz)
        others = {tuple(b.to_params().ravel()) for b in basis[3:]}
        expected = {tuple(c.brdfs[k].to_params().ravel()) for k in range(3) if k != j}
        assert others == expected  # the two other clusters: neighbours / similar
    assert len(initial_bases(syn.lumitexels, c, basis_size=2)[0]) == 2
    d = brdf_distance(c.brdfs)
    assert np.allclose(np.diag(d), 0) and np.all(d[~np.eye(3, dtype=bool)] > 0)


@pytest.fixture(scope="module")
def varying():
    vs = varying_lumitexels(n_lumitexels=2500, seed=1)
    c = cluster(vs.lumitexels, 4)
    return vs, c


def test_error_chain_and_heldout(varying):
    vs, c = varying
    lt = vs.lumitexels
    sv = project(lt, c, basis_size=4, pfa=True)
    r = sv.rms
    assert r["1"] > r["C"] > r["P"] >= r["F"]
    assert r["P"] < 0.6 * r["C"]  # projection explains within-material variation
    assert sv.weights.shape == (2500, 4) and sv.weights.dtype == np.float32
    assert np.all(sv.weights >= 0)
    # held-out directions: the blended BRDFs approach the true ones better than clusters
    ho = heldout_directions(lt)
    ho.reflectance = vs.true_reflectance(ho).astype(np.float32)
    c_only = SVBRDF(c.labels, [[b] for b in c.brdfs], np.ones((2500, 1), np.float32))
    assert sv.rms_error(ho) < 0.6 * c_only.rms_error(ho)
    # rms_error reproduces the chain's P/F figure on the measured samples
    np.testing.assert_allclose(sv.rms_error(lt), r["F"], rtol=1e-10)


def test_pfa_repairs_a_poor_basis(varying):
    vs, c = varying
    lt = vs.lumitexels
    # deliberately poor cluster BRDFs: wrong exponent and colour
    poor = Clustering(
        c.labels,
        [Lafortune.modified_phong(0.6 * b.rho_d[::-1], b.n.mean() * 0.4) for b in c.brdfs],
        c.errors,
        c.counts,
    )
    # (the PFA alone: no cluster prior, which would pull the weights back to the poor BRDFs)
    sv = project(lt, poor, basis_size=3, pfa=True, pfa_iterations=40, cluster_prior=0)
    assert sv.rms["F"] < 0.5 * sv.rms["P"]


def test_pfa_objective_is_the_direct_sum_of_its_samples(varying):
    """PFA scores its trials by the re-projection's normal equations (t'Gt - 2h't + c);
    the objective it reports must be Eq. 6 summed over the samples (weight 1/|L|) of the
    returned bases and the weights re-projected into them, here summed in numpy."""
    vs, c = varying
    lt = vs.lumitexels
    bases = initial_bases(lt, c, basis_size=4)
    idx = np.flatnonzero(c.labels == 0)
    new, history, iterations = _pfa(lt, idx, bases[0], 1.0, 8)
    assert iterations == 8 and 0 < len(history) <= 8
    assert all(a > b for a, b in zip(history, history[1:], strict=False))  # accepted steps
    w, _, status = project_weights(lt, new, idx)
    chi = 0.0
    for i, t in zip(idx, w, strict=True):
        sl = slice(lt.offsets[i], lt.offsets[i + 1])
        n = np.repeat(lt.normal[i][None].astype(np.float64), sl.stop - sl.start, axis=0)
        pred = sum(
            tk * b.predict(lt.light[sl], lt.view[sl], n) for tk, b in zip(t, new, strict=True)
        )
        chi += np.sum((pred - lt.reflectance[sl]) ** 2) / (sl.stop - sl.start)
    np.testing.assert_allclose(history[-1], chi, rtol=1e-9)


def test_deterministic_and_roundtrip(tmp_path, varying):
    vs, c = varying
    a = project(vs.lumitexels, c, basis_size=4, pfa=True, pfa_lumitexels=300, seed=3)
    b = project(vs.lumitexels, c, basis_size=4, pfa=True, pfa_lumitexels=300, seed=3)
    np.testing.assert_array_equal(a.weights, b.weights)
    a.save(tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {"svbrdf.json", "labels.npy", "weights.npy"}
    d = SVBRDF.load(tmp_path)
    np.testing.assert_array_equal(d.weights, a.weights)
    np.testing.assert_array_equal(d.labels, a.labels)
    assert d.rms == pytest.approx(a.rms)
    for x, y in zip(a.bases, d.bases, strict=True):
        for f, g in zip(x, y, strict=True):
            np.testing.assert_array_equal(f.to_params(), g.to_params())
    np.save(tmp_path / "weights.npy", np.zeros((10, 4), np.float32))
    with pytest.raises(InputError, match="weights.npy"):
        SVBRDF.load(tmp_path)


def test_bad_arguments(varying):
    vs, c = varying
    with pytest.raises(InputError, match="labels"):
        project(vs.lumitexels.subset(np.arange(10)), c)
    with pytest.raises(InputError, match="basis_size"):
        project(vs.lumitexels, c, basis_size=0)


def test_few_sample_fallback_after_pfa_is_the_scaled_cluster_brdf(varying):
    """After PFA a lumitexel with fewer samples than basis BRDFs gets the basis blend
    closest to its cluster BRDF (scipy NNLS over the direction pairs here), scaled by the
    least-squares fit to its own samples (numpy here)."""
    from lumitexel.brdf.lafortune import predict
    from lumitexel.lumitexels import hemisphere_pairs
    from lumitexel.validation import sample_subset

    vs, c = varying
    lt0 = vs.lumitexels
    keep = np.ones(lt0.n_samples, bool)
    owner = lt0.sample_lumitexel()
    rank = np.arange(lt0.n_samples) - lt0.offsets[owner]
    keep[(owner % 3 == 0) & (rank >= 2)] = False  # every third lumitexel: 2 samples
    lt, kept = sample_subset(lt0, keep)
    assert kept.size == lt0.n_lumitexels
    clus = Clustering(c.labels, c.brdfs, c.errors, c.counts)
    sv = project(lt, clus, basis_size=4, pfa=True, few_sample_prior=True)
    u, v = hemisphere_pairs(24, 0.1)
    z = np.tile([0.0, 0.0, 1.0], (u.shape[0], 1))
    few = np.flatnonzero(lt.counts < 4)
    assert few.size > 500
    for cl, basis in enumerate(sv.bases):
        cols = np.stack([predict(b.to_params(), u, v, z).ravel() for b in basis], axis=1)
        p = scipy_nnls(cols, predict(c.brdfs[cl].to_params(), u, v, z).ravel())[0]
        assert not np.allclose(p, np.eye(len(basis))[0])  # PFA moved the basis
        for i in few[sv.labels[few] == cl][:20]:
            a, b = lt.offsets[i], lt.offsets[i + 1]
            blend = sum(pk * bk.predict(lt.light[a:b], lt.view[a:b], lt.normal[i])
                        for pk, bk in zip(p, basis, strict=True)).ravel()  # fmt: skip
            obs = lt.reflectance[a:b].astype(np.float64).ravel()
            scale = max(blend @ obs / (blend @ blend), 0.0)
            np.testing.assert_allclose(sv.weights[i, : len(basis)], scale * p, rtol=1e-4,
                                       atol=1e-6 * scale)  # fmt: skip


def test_pfa_sample_bound_and_warm_start(varying):
    """``pfa_samples`` bounds the PFA's lumitexels by samples (``samples / mean count``);
    ``start_bases`` starts the PFA there (no iterations: the start comes back unchanged)."""
    vs, c = varying
    lt = vs.lumitexels
    msgs = []
    sv = project(lt, c, basis_size=3, pfa_samples=600, pfa_iterations=2, progress=msgs.append)
    for j in range(c.n_clusters):
        counts = lt.counts[c.labels == j]
        want = min(counts.size, int(600 / counts.mean()))
        assert any(m.startswith(f"PFA cluster {j}:") and m.endswith(f"on {want} lumitexels")
                   for m in msgs), msgs  # fmt: skip
    same = project(lt, c, basis_size=3, pfa_iterations=0, start_bases=sv.bases)
    for x, y in zip(same.bases, sv.bases, strict=True):
        for f, g in zip(x, y, strict=True):
            np.testing.assert_array_equal(f.to_params(), g.to_params())
    assert same.rms["P"] == sv.rms["P"]  # P is always the initial bases'
    with pytest.raises(InputError, match="start_bases"):
        project(lt, c, basis_size=3, start_bases=[b[:2] for b in sv.bases])


def test_sampling_spacing_and_adjacency_equal_a_numpy_computation():
    """The numba spacing kernel against a per-lumitexel numpy evaluation of the same
    definition (horizon test, nearest half vector by a dense cosine matrix, medians), and
    the cluster adjacency against a pair count over scipy's neighbour lists.  Tolerance:
    ``acos`` near 1 turns the dot products' last-bit rounding (BLAS vs a loop) into
    ~1e-8 relative on degree-sized angles."""
    from scipy.spatial import cKDTree

    lt = varying_lumitexels(n_lumitexels=300, seed=4).lumitexels
    lum = np.arange(0, 300, 2)

    def one(i):
        a, b = int(lt.offsets[i]), int(lt.offsets[i + 1])
        n = lt.normal[i].astype(np.float64)
        u, v = lt.light[a:b].astype(np.float64), lt.view[a:b].astype(np.float64)
        keep = (u @ n > 0.0) & (v @ n > 0.0)
        if keep.sum() < 2:
            return np.nan
        h = u[keep] + v[keep]
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        cos = h @ h.T
        np.fill_diagonal(cos, -2.0)
        return np.median(2.0 * np.arccos(np.clip(cos.max(axis=1), -1.0, 1.0)))

    each = np.array([one(i) for i in lum])
    assert np.isfinite(each).sum() > 100
    expect = np.median(each[np.isfinite(each)])
    assert sampling_spacing(lt, lum) == pytest.approx(expect, rel=1e-6)
    labels = np.arange(300) % 3
    _, nb = cKDTree(lt.position.astype(np.float64)).query(lt.position.astype(np.float64), k=7)

    def counts(lab):  # the pairs of each lumitexel and its 6 nearest, by a plain loop
        ref = np.zeros((3, 3), np.int64)
        for i in range(300):
            for j in nb[i, 1:]:
                ref[lab[i], lab[j]] += 1
        ref = ref + ref.T
        np.fill_diagonal(ref, 0)
        return ref

    ref = counts(labels)
    np.testing.assert_array_equal(cluster_adjacency(lt, labels), ref)
    # a repeated call is served from the cache (a copy: mutating it changes nothing);
    # other labels are computed afresh
    first = cluster_adjacency(lt, labels)
    first[0, 1] += 100
    np.testing.assert_array_equal(cluster_adjacency(lt, labels), ref)
    other = labels.copy()
    other[:10] = (other[:10] + 1) % 3
    ref2 = counts(other)
    assert not np.array_equal(ref2, ref)
    np.testing.assert_array_equal(cluster_adjacency(lt, other), ref2)


def test_sampling_spacing_of_a_single_view_is_the_light_spacing():
    """One view along the normal, lights on a ring 8 degrees apart (and the pole): the
    lobe variable's spacing is the angle between neighbouring lights (closed form)."""
    from lumitexel.lumitexels import LumitexelSet

    step = math.radians(8.0)
    az = np.arange(12) * 2 * math.pi / 12
    tilt = 12 * step / (2 * math.pi)  # ring radius so neighbours are `step` apart (small)
    ring = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az),
                     np.full(12, np.cos(tilt))], axis=1)  # fmt: skip
    chord = 2 * math.asin(np.sin(tilt) * math.sin(math.pi / 12))  # neighbour angle on ring
    lights = np.vstack([ring, [[0.0, 0.0, 1.0]]])
    k = lights.shape[0]
    lt = LumitexelSet(
        offsets=np.array([0, k]), position=np.zeros((1, 3)), normal=np.array([[0.0, 0.0, 1.0]]),
        light=lights.astype(np.float32), view=np.tile([0.0, 0.0, 1.0], (k, 1)).astype(np.float32),
        reflectance=np.full((k, 3), 0.1, np.float32),
    )  # fmt: skip
    # ring lights: nearest neighbour min(chord, tilt); the pole: tilt; median of those
    # (twice the half-vector angle is the light angle to first order: 1 % at 8 degrees)
    expect = np.median([min(chord, tilt)] * 12 + [tilt])
    got = sampling_spacing(lt, np.array([0]))
    assert got == pytest.approx(expect, rel=1.5e-2)
    # the exponent bound: a lobe of that full width at half maximum
    lim = lobe_bounds(lt, np.array([0]), [Lafortune.modified_phong([0.1] * 3, [5.0])])
    assert math.cos(got / 2) ** lim["n_max"] == pytest.approx(0.5, rel=1e-9)
    # two samples whose half vectors are 100 degrees apart (spacing 200 > 180 degrees, as
    # a flash capture with ~1 sample per lumitexel gives): no lobe is resolved, the bound
    # is the start basis's (BASIS_N_FACTOR x its N), not a math domain error
    from lumitexel.projection import BASIS_N_FACTOR

    d = [[math.sin(math.radians(50)), 0.0, math.cos(math.radians(50))],
         [-math.sin(math.radians(50)), 0.0, math.cos(math.radians(50))]]  # fmt: skip
    far = LumitexelSet(
        offsets=np.array([0, 2]), position=np.zeros((1, 3)), normal=np.array([[0.0, 0.0, 1.0]]),
        light=np.array(d, np.float32), view=np.array(d, np.float32),
        reflectance=np.full((2, 3), 0.1, np.float32),
    )  # fmt: skip
    assert math.degrees(sampling_spacing(far, np.array([0]))) == pytest.approx(200.0, rel=1e-4)
    lim = lobe_bounds(far, np.array([0]), [Lafortune.modified_phong([0.1] * 3, [5.0])])
    assert lim["n_sampling"] == 0.0 and lim["n_max"] == pytest.approx(BASIS_N_FACTOR * 5.0)


def test_pfa_bases_respect_the_lobe_bounds(varying):
    """Every PFA basis lobe within lobe_bounds: N <= n_max, directional albedo <= the unit
    (closed-form bound, and by integrating the lobe numerically)."""
    from lumitexel.brdf.lafortune import directional_albedo, lobe_albedo_bound, stack_params

    vs, c = varying
    lt = vs.lumitexels
    sv = project(lt, c, basis_size=4, pfa=True, pfa_iterations=15)
    assert sv.parameters["lobe_bounds"] == "on"
    start = initial_bases(lt, c, 4)
    for k, basis in enumerate(sv.bases):
        lim = lobe_bounds(lt, np.flatnonzero(c.labels == k), start[k])
        p = stack_params(basis)
        assert np.all(p[..., 3::3] <= lim["n_max"] * (1 + 1e-12))
        assert np.all(lobe_albedo_bound(p) <= lim["albedo_max"] * (1 + 1e-9))
        for b in basis:
            lobe = Lafortune(np.zeros(3), b.cx, b.cz, b.n)
            worst = max(directional_albedo(lobe, t, 256, 512).max()
                        for t in np.radians([0.0, 30.0, 60.0]))  # fmt: skip
            assert worst <= lim["albedo_max"] * (1 + 1e-2)
    # off: the LM's own clamp only (a different result, the same chain keys)
    off = project(lt, c, basis_size=4, pfa=True, pfa_iterations=15, lobe_bounds="off")
    assert off.rms.keys() == sv.rms.keys() and off.parameters["lobe_bounds"] == "off"


def test_pfa_shared_lobe_shape(varying):
    """lobe_shape="shared": every PFA basis lobe has one exponent and one direction of
    (Cx, Cz) in the three channels (so no channel's lobe is turned around); "channel", the
    default, leaves them free per channel; both are recorded."""
    vs, c = varying
    lt = vs.lumitexels
    shared = project(lt, c, basis_size=4, pfa=True, pfa_iterations=10, lobe_shape="shared")
    assert shared.parameters["lobe_shape"] == "shared"
    for basis in shared.bases:
        for b in basis:
            np.testing.assert_array_equal(b.n, b.n[:, :1].repeat(3, axis=1))
            ang = np.arctan2(b.cz, b.cx)
            np.testing.assert_allclose(ang, ang[:, :1].repeat(3, axis=1), atol=1e-12)
    free = project(lt, c, basis_size=4, pfa=True, pfa_iterations=10)
    assert free.parameters["lobe_shape"] == "channel"
    n = np.concatenate([b.n for basis in free.bases for b in basis])
    assert np.any(np.ptp(n, axis=1) > 1e-6)  # some lobe's channels went apart
    with pytest.raises(InputError, match="lobe_shape"):
        project(lt, c, basis_size=4, pfa=True, lobe_shape="grey")


@pytest.mark.parametrize("shape", ["channel", "shared"])
def test_pfa_lobe_incidence_bound(varying, shape):
    """lobe_incidence R > 0: every PFA basis lobe's peak at normal incidence is at most R
    times its grazing one, (Cz / |Cx|)^N <= R, with either lobe shape; 0 is the PFA without
    it (which here exceeds both R tried, so the bound binds); a value in (0, 1) is
    refused."""
    from lumitexel.brdf.lafortune import stack_params

    def worst(sv):  # the largest N log(Cz / |Cx|) of any lobe
        logs = []
        for basis in sv.bases:
            p = stack_params(basis)
            cx, cz, n = np.abs(p[..., 1::3]), p[..., 2::3], p[..., 3::3]
            logs.append(np.max(n * np.log(cz / cx)))
        return max(logs)

    vs, c = varying
    lt = vs.lumitexels
    kw = {"basis_size": 4, "pfa": True, "pfa_iterations": 10, "lobe_shape": shape}
    free = worst(project(lt, c, **kw))
    for r in (1.0, 1.1):
        assert free > math.log(r)  # without the bound some lobe is above it
        sv = project(lt, c, lobe_incidence=r, **kw)
        assert float(sv.parameters["lobe_incidence"]) == r
        assert worst(sv) <= math.log(r) + 1e-9
    with pytest.raises(InputError, match="lobe_incidence"):
        project(lt, c, lobe_incidence=0.5, **kw)


@pytest.fixture(scope="module")
def imaged():
    """The varying set with 8 "views" (conftest.imaged_varying) and its clustering."""
    vs, c = imaged_varying()
    return vs.lumitexels, c


def test_lobe_incidence_auto_is_chosen_by_held_out_images(imaged):
    """choose_incidence: every candidate's per-cluster error is that of a PFA fitted
    without the held-out images, predicting them (recomputed here through another
    predictor, robust.predict_samples); the chosen value is the lowest (a bound only with
    INCIDENCE_MIN_GAIN).  A projection with auto alone takes no bound (the normal fit
    chooses)."""
    from lumitexel.brdf.lafortune import stack_params
    from lumitexel.options import ProjectOptions
    from lumitexel.projection import (
        INCIDENCE_GRID,
        INCIDENCE_MIN_GAIN,
        SetOps,
        choose_incidence,
    )
    from lumitexel.robust import predict_samples
    from lumitexel.validation import heldout_images

    lt, c = imaged
    kw = {"basis_size": 4, "pfa": True, "pfa_iterations": 8, "pfa_lumitexels": 300}
    opts = ProjectOptions(**kw)
    ops = SetOps(lt)
    value, rec = choose_incidence(ops, c, opts)
    held = heldout_images(np.unique(lt.image), 0.2, 0)
    assert rec["validation"]["heldout_images"] == [int(i) for i in held]
    # the PFA jobs: the lumitexels project() selects per cluster (pfa_lumitexels)
    errors = np.zeros((len(c.brdfs), len(INCIDENCE_GRID)))
    initial = initial_bases(lt, c, 4, opts.variant, opts.neighbours)
    for k, basis in enumerate(initial):
        idx = np.flatnonzero(c.labels == k)
        if idx.size > opts.pfa_lumitexels:
            idx = idx[ops.select(idx, opts.pfa_lumitexels, opts.seed)]
        sub = lt.subset(idx)
        val_mask = np.isin(sub.image, held)
        train, tr_idx = sub.select_samples(~val_mask)
        pos = np.full(sub.n_lumitexels, -1)
        pos[tr_idx] = np.arange(tr_idx.size)
        val, val_idx = sub.select_samples(val_mask & (pos >= 0)[sub.sample_lumitexel()])
        for j, inc in enumerate(INCIDENCE_GRID):
            bases = _pfa(train, None, basis, opts.s, 8, opts.pfa_active_set, "on", "fixed",
                         "channel", inc)[0]  # fmt: skip
            w, _, _ = project_weights(train, bases, None, opts.s)
            model = SVBRDF(np.zeros(tr_idx.size, np.int32), [bases], w.astype(np.float32))
            pred = predict_samples(val, model, lumitexels_in_svbrdf=pos[val_idx])
            errors[k, j] = np.sum((pred - val.reflectance.astype(np.float64)) ** 2)
    got = np.array([cand["cluster_sse"] for cand in rec["candidates"]]).T
    np.testing.assert_allclose(got, errors, rtol=1e-4)  # float32 weights in predict_samples
    total = errors.sum(axis=0)
    assert value == INCIDENCE_GRID[int(total[1] < total[0] * (1.0 - INCIDENCE_MIN_GAIN))]
    auto, off = project(lt, c, lobe_incidence="auto", **kw), project(lt, c, **kw)
    assert auto.parameters["lobe_incidence"] == "auto"
    for a, b in zip(auto.bases, off.bases, strict=True):
        np.testing.assert_array_equal(stack_params(a), stack_params(b))


def test_lobe_incidence_auto_without_image_ids(varying):
    """No image ids: nothing to hold out, so auto keeps the PFA without the bound (0) and
    says why."""
    from lumitexel.options import ProjectOptions
    from lumitexel.projection import SetOps, choose_incidence

    vs, c = varying
    value, rec = choose_incidence(SetOps(vs.lumitexels), c, ProjectOptions(pfa_iterations=3))
    assert value == 0.0 and "image ids" in rec["validation"]


def test_lobe_incidence_auto_is_chosen_by_the_normal_fit_and_held(imaged, monkeypatch):
    """The normal fit chooses once, for its last projection (under the fitted normals), and
    records the choice; a later fit of its result holds it and does not validate again."""
    import lumitexel.normals as normals
    from lumitexel import fit_normals

    lt, c = imaged
    kw = {"basis_size": 3, "pfa_iterations": 4, "pfa_lumitexels": 200}
    seen = []
    choose = normals.choose_incidence

    def spy(ops, clus, opts, say=None):
        seen.append(choose(ops, clus, opts, say))
        return seen[-1]

    monkeypatch.setattr(normals, "choose_incidence", spy)
    out = fit_normals(lt, project(lt, c, lobe_incidence="auto", **kw), iterations=2)
    assert len(seen) == 1
    value, rec = seen[0]
    assert float(out.parameters["lobe_incidence"]) == value
    assert out.parameters["incidence_choice"] == {**rec, "chosen_on": "normal fit"}
    monkeypatch.setattr(normals, "choose_incidence",
                        lambda *a: pytest.fail("validated again"))  # fmt: skip
    held = fit_normals(lt, out, iterations=1)
    assert held.parameters["lobe_incidence"] == out.parameters["lobe_incidence"]
