"""Spatially coupled normals (issue 15): the coupled solve, strength 0, edges."""

import numpy as np
import pytest
from conftest import random_hemisphere
from scipy.optimize import least_squares

from lumitexel import InputError, Lafortune, LumitexelSet
from lumitexel.brdf.lafortune import predict
from lumitexel.clustering import cluster
from lumitexel.normals import _CoupledProblem, _independent_fit, fit_normals, normal_fit
from lumitexel.options import NormalOptions
from lumitexel.projection import SVBRDF, neighbour_graph, project
from lumitexel.synthetic import varying_lumitexels


def _unit(a):
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _angle(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(_unit(a) * _unit(b), axis=1), -1.0, 1.0)))


def _render(brdfs, labels, position, mesh, true, k, seed, noise=0.02, image=False):
    """Samples of lumitexels at ``position`` with mesh normals ``mesh`` rendered under
    ``true`` normals with ``brdfs[labels]``; one sample per lumitexel near the mirror
    direction, so the lobe is seen."""
    rng = np.random.default_rng(seed)
    n = position.shape[0]
    mid = np.repeat(_unit(mesh + true), k, axis=0)
    light = random_hemisphere(mid, rng, 0.45)
    view = random_hemisphere(mid, rng, 0.45)
    nt = np.repeat(true, k, axis=0)
    mirror = 2 * np.einsum("ij,ij->i", view, nt)[:, None] * nt - view
    hl = (np.arange(n * k) % k == 0) & (np.einsum("ij,ij->i", mirror, np.repeat(mesh, k, 0)) > 0.1)
    light[hl] = mirror[hl]
    refl = np.empty((n * k, 3))
    lab = np.repeat(labels, k)
    for c, b in enumerate(brdfs):
        sel = lab == c
        refl[sel] = b.predict(light[sel], view[sel], nt[sel])
    refl *= 1 + rng.uniform(-noise, noise, refl.shape)
    return LumitexelSet(
        offsets=np.arange(0, n * k + 1, k), position=position, normal=mesh, light=light,
        view=view, reflectance=refl,
        image=np.tile(np.arange(k), n).astype(np.int32) if image else None,
    )  # fmt: skip


def _patch(nx=6, ny=5):
    """A grid of lumitexels on a gently curved patch; true normals tilted smoothly."""
    x, y = np.meshgrid(np.linspace(-0.3, 0.3, nx), np.linspace(-0.25, 0.25, ny))
    x, y = x.ravel(), y.ravel()
    pos = np.stack([x, y, 1.0 - 0.5 * (x**2 + y**2)], axis=1)
    mesh = _unit(np.stack([x, y, np.ones_like(x)], axis=1))
    tilt = np.radians(6.0 + 4.0 * x)
    true = _unit(mesh + np.stack([np.tan(tilt), 0.5 * np.tan(tilt) * y, 0 * x], axis=1))
    return pos, mesh, true


def test_coupled_solve_matches_a_dense_scipy_solution():
    """Gauss–Seidel sweeps of the coupled fit against scipy's least_squares over all
    normals and (non-negative) weights at once, on the same objective."""
    brdfs = [Lafortune.modified_phong([0.3, 0.2, 0.1], [8.0]),
             Lafortune.modified_phong([0.1, 0.2, 0.3], [4.0])]  # fmt: skip
    pos, mesh, true = _patch()
    n = pos.shape[0]
    labels = np.zeros(n, np.int32)
    lt = _render([brdfs[0]], labels, pos, mesh, true, k=6, seed=5)
    sv = SVBRDF(labels, [brdfs], np.full((n, 2), 0.5, np.float32))
    strengths = {"normal_smoothness": 0.5, "normal_prior": 0.05}
    opts = NormalOptions.resolve(None, {**strengths, "normal_sweeps": 400, "xtol": 1e-10,
                                        "ftol": 1e-15})  # fmt: skip
    n_ind, w_ind, _, _, tables = _independent_fit(lt, sv, opts, None, None)
    prob = _CoupledProblem(lt, tables, opts)
    got, w_got = prob.solve(n_ind, w_ind, 0.5, 0.05)
    lam, mu = 0.5 * prob.unit, 0.05 * prob.unit  # the absolute strengths used
    assert np.all(prob.unit > 0)
    off, idx = neighbour_graph(lt.position, labels, opts.normal_neighbours)
    src = np.repeat(np.arange(n), np.diff(off))
    edges = src < idx
    ei, ej = src[edges], idx[edges]
    t1 = _unit(np.cross(mesh, [0.3, 0.5, 0.8]))
    t2 = np.cross(mesh, t1)
    y = lt.reflectance.reshape(n, 6, 3)

    def normals_of(ab):
        return _unit(mesh + ab[:, :1] * t1 + ab[:, 1:] * t2)

    def residuals(x):
        nrm = normals_of(x[: 2 * n].reshape(n, 2))
        w = x[2 * n :].reshape(n, 2)
        per = np.repeat(nrm, 6, axis=0)
        pred = sum(w[:, k : k + 1, None] * predict(brdfs[k].to_params(), lt.light, lt.view,
                                                     per).reshape(n, 6, 3)
                   for k in range(2))  # fmt: skip
        d = nrm - mesh
        return np.concatenate([(pred - y).ravel(),
                               (np.sqrt(lam[ei])[:, None] * (d[ei] - d[ej])).ravel(),
                               (np.sqrt(mu)[:, None] * d).ravel()])  # fmt: skip

    def ab_of(nrm):  # tangent coordinates of a normal in the frame above
        p = nrm / np.einsum("ij,ij->i", nrm, mesh)[:, None]
        return np.stack([np.einsum("ij,ij->i", p, t1), np.einsum("ij,ij->i", p, t2)], axis=1)

    x0 = np.concatenate([ab_of(n_ind).ravel(), w_ind.ravel()])
    lo = np.concatenate([np.full(2 * n, -np.inf), np.zeros(2 * n)])
    ref = least_squares(residuals, x0, bounds=(lo, np.inf), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    n_ref = normals_of(ref.x[: 2 * n].reshape(n, 2))
    x_got = np.concatenate([ab_of(got).ravel(), w_got.ravel()])
    e_got, e_ref = np.sum(residuals(x_got) ** 2), np.sum(residuals(ref.x) ** 2)
    # the same minimum: objective to 1e-7 relative, normals to 0.01 degrees
    assert abs(e_got - e_ref) <= 1e-7 * e_ref
    assert _angle(got, n_ref).max() < 0.01
    # and the coupling moved the normals (the independent fit is not that minimum)
    assert _angle(n_ind, n_ref).max() > 0.1
    np.testing.assert_allclose(w_got, ref.x[2 * n :].reshape(n, 2), atol=1e-4, rtol=1e-3)


def _today_set():
    vs = varying_lumitexels(n_lumitexels=400, materials=2, bumps=(5, 20), seed=3)
    lt = vs.lumitexels
    cl = cluster(lt, 2, seed=0)
    return lt, cl, project(lt, cl, basis_size=3)


def test_strength_zero_is_the_independent_fit():
    """``normal_smoothness = 0`` (the default) is the independent fit of before the
    coupling; and the coupled sweeps with both strengths 0 change nothing."""
    lt, cl, sv = _today_set()
    n0, w0, st0, e0 = normal_fit(lt, sv)
    n1, w1, st1, e1 = normal_fit(lt, sv, normal_smoothness=0, normal_prior=0.0)
    for a, b in ((n0, n1), (w0, w1), (st0, st1), (e0, e1)):
        np.testing.assert_array_equal(a, b)
    _, _, _, _, tables = _independent_fit(lt, sv, NormalOptions(), None, None)
    same, w_same = _CoupledProblem(lt, tables, NormalOptions()).solve(n0, w0, 0.0, 0.0)
    np.testing.assert_array_equal(same, n0)
    np.testing.assert_array_equal(w_same, w0)
    out = fit_normals(lt, sv, iterations=2, cluster_normals="auto", clustering=cl.parameters)
    assert out.parameters["normal_coupling"] == {"smoothness": 0.0, "prior": 0.0}
    # a coupled fit does differ
    n2, _, _, _ = normal_fit(lt, sv, normal_smoothness=1.0)
    assert _angle(n2, n0).max() > 0.1


def test_coupling_stops_at_a_material_edge():
    """A crease (true normals tilted +-10 degrees about the y axis on either side of
    x = 0) that is also a material boundary: coupling stays within a cluster, so the
    rows beside the crease keep their side's normal, where coupling across the edge
    (one label for both) pulls them towards the average."""
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 20), np.linspace(-0.3, 0.3, 12))
    x, y = x.ravel(), y.ravel()
    n = x.size
    pos = np.stack([x, y, np.zeros(n)], axis=1)
    mesh = np.tile([0.0, 0.0, 1.0], (n, 1))
    side = (x > 0).astype(np.int32)
    t = np.radians(np.where(side == 1, 10.0, -10.0))
    true = np.stack([np.sin(t), np.zeros(n), np.cos(t)], axis=1)
    brdfs = [Lafortune.modified_phong([0.3, 0.2, 0.1], [10.0]),
             Lafortune.modified_phong([0.1, 0.2, 0.3], [10.0])]  # fmt: skip
    lt = _render(brdfs, side, pos, mesh, true, k=8, seed=2)
    edge = np.abs(x) < 0.06  # the columns either side of the crease
    errs = {}
    for name, labels in (("two materials", side), ("one label", np.zeros(n, np.int32))):
        bases = [[brdfs[0]], [brdfs[1]]] if name == "two materials" else [[brdfs[0], brdfs[1]]]
        m = 1 if name == "two materials" else 2
        sv = SVBRDF(labels, bases, np.ones((n, m), np.float32))
        nrm, _, _, _ = normal_fit(lt, sv, normal_smoothness=3.0, normal_sweeps=30)
        errs[name] = _angle(nrm, true)[edge]
    # 2 % noise, 8 samples: the independent fit's errors are ~0.3 degrees; the edge keeps
    # them below 1 degree with the clusters apart, and is smeared by several across them
    assert np.median(errs["two materials"]) < 1.0
    assert np.median(errs["one label"]) > 2.0


def test_auto_choice_by_held_out_views():
    """``normal_smoothness="auto"`` records every candidate's held-out error and takes
    the lowest; without image ids it falls back to the independent fit."""
    lt, cl, sv = _today_set()
    out = fit_normals(lt, sv, iterations=1, cluster_normals="mesh", normal_smoothness="auto")
    rec = out.parameters["normal_coupling"]
    assert rec["smoothness"] == 0.0 and "validation" in rec  # no image ids
    pos, mesh, true = _patch(12, 10)
    brdf = Lafortune.modified_phong([0.3, 0.2, 0.1], [8.0])
    labels = np.zeros(pos.shape[0], np.int32)
    lt2 = _render([brdf], labels, pos, mesh, true, k=6, seed=9, noise=0.08, image=True)
    sv2 = project(lt2, cluster(lt2, 1), basis_size=2)
    out2 = fit_normals(lt2, sv2, iterations=1, cluster_normals="mesh",
                       normal_smoothness="auto")  # fmt: skip
    rec2 = out2.parameters["normal_coupling"]
    scores = [c["validation_relative_rms"] for c in rec2["candidates"]]
    best = rec2["candidates"][int(np.argmin(scores))]
    assert (rec2["smoothness"], rec2["prior"]) == (best["smoothness"], best["prior"])
    assert len(scores) > 1 and np.all(np.isfinite(scores))
    with pytest.raises(InputError, match="normal_smoothness"):
        normal_fit(lt, sv, normal_smoothness="auto")
    with pytest.raises(InputError, match="normal_smoothness"):
        NormalOptions.resolve(None, {"normal_smoothness": -1})


class _Opaque:
    """The ops of a set whose lumitexels are not in memory (as a chunked store's)."""

    def __init__(self, ops):
        self._ops = ops

    def __getattr__(self, name):
        if name == "lumitexels":
            raise AttributeError(name)
        return getattr(self._ops, name)


def test_lumitexels_not_in_memory_fit_independently_and_say_so():
    from lumitexel.normals import NormalOps, fit_normals_with

    lt, cl, sv = _today_set()
    said = []
    opts = NormalOptions(iterations=1, cluster_normals="mesh", normal_smoothness="0.03")
    got = fit_normals_with(_Opaque(NormalOps(lt)), sv, opts, progress=said.append)
    ref = fit_normals(lt, sv, opts, normal_smoothness="0")
    np.testing.assert_array_equal(got.normals, ref.normals)
    assert any("independent normal fits" in m for m in said)
    assert got.parameters["normal_coupling"]["smoothness"] == 0.0


def test_coupled_fit_does_not_depend_on_the_thread_count():
    import numba

    lt, _, sv = _today_set()
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = normal_fit(lt, sv, normal_smoothness=0.3)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = normal_fit(lt, sv, normal_smoothness=0.3)
    finally:
        numba.set_num_threads(before)
    for a, b in zip(one, many, strict=True):
        np.testing.assert_array_equal(a, b)
