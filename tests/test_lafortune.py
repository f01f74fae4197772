"""The same checks apply to every BRDF model: closed form, derivatives, reciprocity, energy."""

import math

import numpy as np
import pytest

from lumitexel import InputError, Lafortune, tangent_frame
from lumitexel.brdf import from_json
from lumitexel.brdf.lafortune import (
    bound_params,
    directional_albedo,
    evaluate_local,
    lobe_albedo_bound,
    normal_gradient,
    param_jacobian,
    predict,
)


def _hemi(rng, m, min_z=0.05):
    d = rng.normal(size=(m, 3))
    d[:, 2] = np.abs(d[:, 2]) + min_z
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.fixture
def general():
    """Two lobes per channel: an off-specular forward lobe and a retro-reflective one."""
    return Lafortune(
        rho_d=[0.2, 0.1, 0.05],
        cx=[[-0.9, -0.95, -1.0], [0.5, 0.4, 0.6]],
        cz=[[0.8, 0.85, 0.9], [0.7, 0.6, 0.5]],
        n=[[12.0, 20.0, 30.0], [3.0, 4.0, 5.0]],
    )


def test_modified_phong_closed_form():
    rng = np.random.default_rng(0)
    u, v = _hemi(rng, 2000), _hemi(rng, 2000)
    rho = np.array([0.15, 0.3, 0.1])
    for n_exp in (1.0, 36.2, 60.2, 500.0):
        f = Lafortune.modified_phong(rho, [n_exp]).evaluate_local(u, v)
        mirror_v = v * np.array([-1.0, -1.0, 1.0])
        cos_a = np.maximum(np.einsum("ij,ij->i", u, mirror_v), 0.0)
        ref = rho + ((n_exp + 2.0) / (2.0 * math.pi) * cos_a**n_exp)[:, None]
        np.testing.assert_allclose(f, ref, rtol=1e-12, atol=1e-300)


def test_frame_free_form_matches_local_frame(general):
    """predict() uses u.v and u.n only; compare with Eq. 7 in an explicit local frame."""
    rng = np.random.default_rng(1)
    m = 500
    nrm = rng.normal(size=(m, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    ul, vl = _hemi(rng, m), _hemi(rng, m)
    t, b = tangent_frame(nrm)
    to_world = np.stack([t, b, nrm], axis=2)  # columns t, b, n
    uw = np.einsum("mij,mj->mi", to_world, ul)
    vw = np.einsum("mij,mj->mi", to_world, vl)
    pred = predict(general.to_params(), uw, vw, nrm)
    params = general.to_params()
    ref = np.empty((m, 3))
    for c in range(3):
        f = np.full(m, params[c, 0])
        for k in range(general.lobes):
            cx, cz, ne = params[c, 1 + 3 * k : 4 + 3 * k]
            base = cx * (ul[:, 0] * vl[:, 0] + ul[:, 1] * vl[:, 1]) + cz * ul[:, 2] * vl[:, 2]
            f += np.where(base > 0, np.maximum(base, 0) ** ne, 0.0)
        ref[:, c] = f * ul[:, 2]
    np.testing.assert_allclose(pred, ref, rtol=1e-10)


def test_below_horizon_is_zero(general):
    u = np.array([[0.0, 0.6, -0.8], [0.0, 0.6, 0.8]])
    v = np.array([[0.0, -0.6, 0.8], [0.0, -0.6, -0.8]])
    np.testing.assert_array_equal(predict(general.to_params(), u, v, [0, 0, 1]), 0.0)


def test_reciprocity(general):
    rng = np.random.default_rng(2)
    u, v = _hemi(rng, 1000), _hemi(rng, 1000)
    np.testing.assert_allclose(
        evaluate_local(general.to_params(), u, v),
        evaluate_local(general.to_params(), v, u),
        rtol=1e-13,
    )


def test_param_jacobian_finite_differences(general):
    rng = np.random.default_rng(3)
    m = 300
    nrm = np.tile([0.0, 0.0, 1.0], (m, 1))
    u = _hemi(rng, m, 0.2)
    v = u * [-1, -1, 1] + 0.3 * rng.normal(size=(m, 3))  # near the specular lobe
    v[:, 2] = np.abs(v[:, 2]) + 0.2
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    p = general.to_params()
    jac = param_jacobian(p, u, v, nrm)
    for c in range(3):
        for k in range(p.shape[1]):
            h = 1e-6 * max(abs(p[c, k]), 1.0)
            lo, hi = p.copy(), p.copy()
            lo[c, k] -= h
            hi[c, k] += h
            fd = (predict(hi, u, v, nrm) - predict(lo, u, v, nrm)) / (2 * h)
            np.testing.assert_allclose(jac[:, c, k], fd[:, c], rtol=2e-5, atol=1e-7)
            others = [d for d in range(3) if d != c]
            np.testing.assert_allclose(fd[:, others], 0.0, atol=1e-12)


def test_normal_gradient_finite_differences(general):
    rng = np.random.default_rng(4)
    m = 300
    nrm = _hemi(rng, m, 1.5)
    u = _hemi(rng, m, 0.6)
    v = 2 * np.einsum("ij,ij->i", u, nrm)[:, None] * nrm - u + 0.3 * rng.normal(size=(m, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.6
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    p = general.to_params()
    value, grad = normal_gradient(p, u, v, nrm)
    np.testing.assert_allclose(value, predict(p, u, v, nrm), rtol=1e-13)
    h = 1e-7
    for d in range(3):
        lo, hi = nrm.copy(), nrm.copy()
        lo[:, d] -= h
        hi[:, d] += h
        fd = (predict(p, u, v, hi) - predict(p, u, v, lo)) / (2 * h)
        np.testing.assert_allclose(grad[:, :, d], fd, rtol=1e-5, atol=1e-6)


def test_energy_normalized_phong():
    # modified Phong is energy-normalized: albedo 1 at normal incidence (closed form)
    b = Lafortune.modified_phong([0.0, 0.0, 0.0], [20.0])
    np.testing.assert_allclose(directional_albedo(b, 0.0), 1.0, atol=2e-3)
    # away from the normal the lobe is cut by the horizon: albedo below 1
    assert np.all(directional_albedo(b, math.radians(70.0)) < 0.95)
    # the diffuse term alone has albedo pi rho_d at every incidence (closed form)
    d = Lafortune([0.1, 0.2, 0.3], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    for theta in (0.0, 1.0):
        np.testing.assert_allclose(directional_albedo(d, theta), np.pi * d.rho_d, rtol=1e-3)


def test_params_layout_roundtrip(general):
    p = general.to_params()
    assert p.shape == (3, 7)
    np.testing.assert_array_equal(p[:, 0], general.rho_d)
    np.testing.assert_array_equal(p[:, 4], general.cx[1])
    np.testing.assert_array_equal(p[:, 6], general.n[1])
    back = Lafortune.from_params(p.ravel())
    np.testing.assert_array_equal(back.to_params(), p)


def test_json_roundtrip_and_errors(general):
    obj = general.to_json()
    assert obj["model"] == "lafortune" and len(obj["lobes"]) == 2
    back = from_json(obj)
    np.testing.assert_array_equal(back.to_params(), general.to_params())
    bad = general.to_json()
    bad["lobes"][1]["N"] = [1.0, 2.0]
    with pytest.raises(InputError, match=r"brdf\.lobes\[1\]\.N"):
        from_json(bad)
    bad = general.to_json()
    del bad["lobes"][0]["Cz"]
    with pytest.raises(InputError, match=r"brdf\.lobes\[0\]\.Cz: missing"):
        from_json(bad)
    with pytest.raises(InputError, match="unknown BRDF model"):
        from_json({"model": "ward"})
    bad = general.to_json()
    bad["rho_d"] = [0.1, "x", 0.2]
    with pytest.raises(InputError, match=r"brdf\.rho_d"):
        from_json(bad)


THETAS = np.radians([0, 10, 20, 30, 45, 60, 75, 85])


def _max_albedo(brdf, thetas=THETAS):
    """Largest directional albedo over incidence angles, by numerical integration (the
    Lafortune lobe is isotropic, so the azimuth of the light does not matter)."""
    return np.max([directional_albedo(brdf, t, 384, 768) for t in thetas], axis=0)


def test_lobe_albedo_bound_holds_and_is_tight_for_normalized_phong():
    rng = np.random.default_rng(4)
    for _ in range(12):
        n = rng.uniform(1.0, 60.0)
        cz = rng.uniform(0.6, 1.1)
        cx = -cz * rng.uniform(0.5, 1.5) * rng.choice([-1.0, 1.0])
        b = Lafortune(np.zeros(3), [[cx] * 3], [[cz] * 3], [[n] * 3])
        bound = lobe_albedo_bound(b.to_params())[:, 0]
        # the integral over the hemisphere never exceeds the closed-form bound (midpoint
        # rule error on a lobe of N <= 60 at this resolution: well below 1 %)
        assert np.all(_max_albedo(b) <= bound * 1.01)
    # nearly tight for the energy-normalized modified Phong lobe (albedo 1 at normal
    # incidence, numerically and in closed form), within 1.5 % for N >= 5
    for n in (5.0, 12.0, 40.0):
        b = Lafortune.modified_phong(np.zeros(3), [n])
        bound = lobe_albedo_bound(b.to_params())[:, 0]
        assert np.all(bound >= 1.0 - 1e-12) and np.all(bound <= 1.015)
        np.testing.assert_allclose(directional_albedo(b, 0.0, 384, 768), 1.0, atol=3e-3)
    # a lobe tilted to the horizon (Cz << |Cx|): much of it is cut off, and the bound
    # says so (the naive max(|Cx|, Cz)^N 2 pi / (N + 2) is 10x too high)
    b = Lafortune(np.zeros(3), [[-1.19] * 3], [[1e-3] * 3], [[18.0] * 3])
    bound = lobe_albedo_bound(b.to_params())[:, 0]
    naive = 1.19**18 * 2 * math.pi / 20
    assert np.all(_max_albedo(b) <= bound) and np.all(bound < 0.2 * naive)
    # scaling Cx and Cz by c scales the bound by c^N (bound_params relies on it)
    q = b.to_params()
    q[:, 1:3] *= 0.9
    np.testing.assert_allclose(lobe_albedo_bound(q)[:, 0], bound * 0.9**18, rtol=1e-12)


def test_bound_params_respects_bounds_numerically():
    rng = np.random.default_rng(5)
    lobes = 2
    p = np.empty((20, 3, 1 + 3 * lobes))
    p[..., 0] = rng.uniform(-0.1, 0.5, size=(20, 3))
    p[..., 1::3] = rng.uniform(-6.5, 2.0, size=(20, 3, lobes))
    p[..., 2::3] = rng.uniform(0.2, 5.9, size=(20, 3, lobes))
    p[..., 3::3] = rng.uniform(1.0, 4373.0, size=(20, 3, lobes))
    q = bound_params(p, n_max=80.0, albedo_max=1.0)
    assert q.shape == p.shape and np.all(q[..., 0] >= 0)
    assert np.all(q[..., 3::3] <= 80.0) and np.all(q[..., 3::3] >= 1.0)
    assert np.all(lobe_albedo_bound(q) <= 1.0 + 1e-9)
    # Cz <= ((N + 2) / (2 pi))^(1 / N) <= 1.07 for any N >= 1 (normal incidence), and
    # |Cx| is bounded by the grazing incidences
    assert np.all(q[..., 2::3] <= 1.07) and np.all(np.abs(q[..., 1::3]) <= 6.5)
    # the lobes' shape (Cx / Cz) is kept; a plausible lobe is left as it is
    np.testing.assert_allclose(q[..., 1::3] / q[..., 2::3], p[..., 1::3] / p[..., 2::3],
                               rtol=1e-12)  # fmt: skip
    ok = Lafortune.modified_phong([0.1, 0.2, 0.3], [20.0], ks=0.5).to_params()
    np.testing.assert_array_equal(bound_params(ok, 80.0, 1.0), ok)
    # numerically: no bounded BRDF's lobe reflects more than it receives
    for j in range(0, 20, 4):
        for lobe in range(lobes):
            one = q[j][:, [0, 1 + 3 * lobe, 2 + 3 * lobe, 3 + 3 * lobe]].copy()
            one[:, 0] = 0.0  # the lobe alone
            assert np.all(_max_albedo(Lafortune.from_params(one)) <= 1.0 + 5e-3)
    # an albedo unit > 1 (uncalibrated data) scales the bound
    q3 = bound_params(p, n_max=80.0, albedo_max=3.0)
    assert np.all(lobe_albedo_bound(q3) <= 3.0 + 1e-9)
    assert np.any(lobe_albedo_bound(q3) > 1.0 + 1e-6)


def test_bound_params_incidence_bound_against_the_lobes_values():
    """incidence_max: a lobe's value with light and view along the normal (its peak at
    normal incidence, Cz^N) is at most incidence_max times its value at the mirror
    configuration 89 degrees from the normal (about |Cx|^N), evaluated with predict; lobes
    already within it (e.g. modified Phong, Cz = |Cx|) are left as they are."""
    rng = np.random.default_rng(11)
    p = np.empty((30, 3, 4))
    p[..., 0] = 0.0
    p[..., 1] = -rng.uniform(0.5, 1.0, size=(30, 3))
    p[..., 2] = rng.uniform(0.5, 1.1, size=(30, 3))
    p[..., 3] = rng.uniform(1.0, 900.0, size=(30, 3))
    r = 10.0
    q = bound_params(p, incidence_max=r)
    n = np.array([[0.0, 0.0, 1.0]])
    t = np.radians(89.0)
    u = np.array([[np.sin(t), 0.0, np.cos(t)]])
    v = np.array([[-np.sin(t), 0.0, np.cos(t)]])
    for j in range(30):
        b = Lafortune.from_params(q[j])
        head_on = b.predict(n, n, n)[0]  # f u_z, u_z = 1
        grazing = b.predict(u, v, n)[0] / np.cos(t)
        assert np.all(head_on <= r * grazing * (1 + 1e-6) + 1e-300)
    within = (p[..., 2] / np.abs(p[..., 1])) ** p[..., 3] <= r
    np.testing.assert_array_equal(q[within], p[within])  # untouched where within
    assert np.any(~within) and np.all(q[..., 1] == p[..., 1])  # Cx is never changed
    ok = Lafortune.modified_phong([0.1, 0.2, 0.3], [300.0], ks=0.5).to_params()
    np.testing.assert_array_equal(bound_params(ok, incidence_max=1.0), ok)
