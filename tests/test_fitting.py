import numpy as np
import pytest
from conftest import make_set
from scipy.optimize import least_squares

from lumitexel import InputError, Lafortune
from lumitexel.brdf.lafortune import param_jacobian, predict
from lumitexel.fitting import fit_brdf, initial_brdf, lumitexel_errors, rms_error
from lumitexel.kernels.lm import lm_solve
from lumitexel.kernels.samples import Problem, prepare


def _dense(lt):
    nrm = np.repeat(lt.normal.astype(np.float64), lt.counts, axis=0)
    w = np.repeat(1.0 / lt.counts, lt.counts)
    return nrm, w


def test_error_splits_into_intensity_and_colour(small_set, phong20):
    """Eq. 6 with I = 3 (ybar_p - ybar_o)^2 and D = |colour difference|^2 (closed form)."""
    lt = small_set
    other = Lafortune.modified_phong([0.2, 0.1, 0.3], [8.0])
    nrm, _ = _dense(lt)
    pred = other.predict(lt.light, lt.view, nrm)
    obs = lt.reflectance.astype(np.float64)
    yp, yo = pred.mean(1), obs.mean(1)
    i_term = 3 * (yp - yo) ** 2
    d_term = np.sum(((pred - yp[:, None]) - (obs - yo[:, None])) ** 2, axis=1)
    owner = lt.sample_lumitexel()
    for s in (1.0, 0.25):
        ref = np.bincount(owner, s * i_term + d_term) / lt.counts
        got = lumitexel_errors(lt, [other, phong20], s=s)
        np.testing.assert_allclose(got[:, 0], ref, rtol=1e-10)
        np.testing.assert_allclose(got[:, 1], 0.0, atol=1e-10)  # exact BRDF: float32 rounding only
    np.testing.assert_allclose(
        np.bincount(owner, i_term + d_term) / lt.counts,
        np.bincount(owner, np.sum((pred - obs) ** 2, axis=1)) / lt.counts,
        rtol=1e-12,
    )


@pytest.mark.parametrize("s", [1.0, 0.3])
def test_accumulated_normal_equations_match_dense(small_set, s):
    """J^T M J and J^T M e summed in the kernel equal the dense numpy computation."""
    lt = small_set
    brdf = Lafortune.modified_phong([0.2, 0.25, 0.15], [15.0, 60.0], [0.8, 0.5])
    p = brdf.to_params()
    nrm, w = _dense(lt)
    jac = param_jacobian(p, lt.light, lt.view, nrm)  # (S, 3, pc)
    pc = p.shape[1]
    big = np.zeros((lt.n_samples, 3, 3 * pc))
    for c in range(3):
        big[:, c, c * pc : (c + 1) * pc] = jac[:, c]
    m = np.eye(3) - (1 - s) / 3 * np.ones((3, 3))
    e = predict(p, lt.light, lt.view, nrm) - lt.reflectance
    h_ref = np.einsum("s,sci,cd,sdj->ij", w, big, m, big)
    g_ref = np.einsum("s,sci,cd,sd->i", w, big, m, e)
    chi_ref = np.einsum("s,sc,cd,sd->", w, e, m, e)
    # per-lumitexel gradients g_L and the sandwich "meat" sum_L g_L g_L^T
    per_sample = np.einsum("s,sci,cd,sd->si", w, big, m, e)
    g_l = np.zeros((lt.n_lumitexels, 3 * pc))
    np.add.at(g_l, lt.sample_lumitexel(), per_sample)
    meat_ref = g_l.T @ g_l
    lum, lum_w = prepare(lt, None)
    for chunk in (7, 1 << 16):
        chi, g, h, meat = Problem(lt, lum, lum_w, s, chunk).evaluate(p, 2)
        np.testing.assert_allclose(chi, chi_ref, rtol=1e-10)
        np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-12 * np.abs(g_ref).max())
        np.testing.assert_allclose(h, h_ref, rtol=1e-9, atol=1e-12 * np.abs(h_ref).max())
        np.testing.assert_allclose(meat, meat_ref, rtol=1e-9, atol=1e-12 * np.abs(meat_ref).max())
        chi0, *_ = Problem(lt, lum, lum_w, s, chunk).evaluate(p, 0)
        np.testing.assert_allclose(chi0, chi_ref, rtol=1e-10)


def test_recovers_single_brdf_noise_free(small_set, phong20):
    res = fit_brdf(small_set)
    assert res.converged
    np.testing.assert_allclose(res.brdf.to_params(), phong20.to_params(), rtol=1e-6)
    assert res.n_samples == small_set.n_samples and res.n_lumitexels == 300


def test_recovers_two_lobes_noise_free():
    true = Lafortune(
        rho_d=[0.1, 0.2, 0.3],
        cx=[[-1.02, -1.03, -1.01], [-0.6, -0.6, -0.6]],
        cz=[[1.02, 1.03, 1.01], [0.7, 0.7, 0.7]],
        n=[[80.0, 60.0, 70.0], [4.0, 4.0, 4.0]],
    )
    lt = make_set(true, n=500, k=12, seed=5)
    res = fit_brdf(lt, lobes=2, init=initial_brdf(lt, lobes=2))
    pred = res.brdf.predict(lt.light, lt.view, np.repeat(lt.normal, lt.counts, axis=0))
    ref = true.predict(lt.light, lt.view, np.repeat(lt.normal, lt.counts, axis=0))
    # the reflectance is reproduced to float32 precision; lobes may come out in either order
    np.testing.assert_allclose(pred, ref, rtol=1e-5, atol=1e-6)
    order = np.argsort(res.brdf.n[:, 0])[::-1]
    np.testing.assert_allclose(res.brdf.n[order], true.n, rtol=1e-4)
    np.testing.assert_allclose(res.brdf.rho_d, true.rho_d, rtol=1e-5)


def test_matches_scipy_least_squares_on_noisy_data(phong20):
    lt = make_set(phong20, n=200, k=10, seed=7, noise=0.05)
    s = 0.5
    res = fit_brdf(lt, s=s)
    nrm, w = _dense(lt)
    msqrt = np.eye(3) - (1 - np.sqrt(s)) / 3 * np.ones((3, 3))  # W with W^T W = M
    sw = np.sqrt(w)[:, None]

    def resid(x):
        e = predict(x.reshape(3, -1), lt.light, lt.view, nrm) - lt.reflectance
        return ((e @ msqrt.T) * sw).ravel()

    def jac(x):
        p = x.reshape(3, -1)
        j = param_jacobian(p, lt.light, lt.view, nrm)
        pc = p.shape[1]
        big = np.zeros((lt.n_samples, 3, 3 * pc))
        for c in range(3):
            big[:, c, c * pc : (c + 1) * pc] = j[:, c]
        return (np.einsum("cd,sdj->scj", msqrt, big) * sw[:, :, None]).reshape(-1, 3 * pc)

    x0 = initial_brdf(lt).to_params().ravel()
    ref = least_squares(resid, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    chi_ref = float(ref.fun @ ref.fun)
    np.testing.assert_allclose(res.error, chi_ref, rtol=1e-9)
    np.testing.assert_allclose(res.brdf.to_params().ravel(), ref.x, rtol=1e-5)
    # covariance sigma^2 (J^T J)^-1 from scipy's Jacobian at its optimum
    jr = jac(ref.x)
    cov_ref = chi_ref / (resid(ref.x).size - ref.x.size) * np.linalg.inv(jr.T @ jr)
    np.testing.assert_allclose(
        res.covariance, cov_ref, rtol=1e-3, atol=1e-9 * np.abs(cov_ref).max()
    )


def test_chunking_does_not_change_result(phong20):
    lt = make_set(phong20, n=300, k=8, seed=3, noise=0.03)
    a = fit_brdf(lt)
    b = fit_brdf(lt, chunk=33)
    np.testing.assert_allclose(a.brdf.to_params(), b.brdf.to_params(), rtol=1e-10)
    np.testing.assert_allclose(a.error, b.error, rtol=1e-12)


def test_relative_weighting_is_a_fixed_point_of_the_weighted_problem(phong20):
    """After reweighting, the result minimizes the problem weighted by its own prediction."""
    lt = make_set(phong20, n=300, k=10, seed=11, noise=0.05)
    res = fit_brdf(lt, weighting="relative", reweight_rounds=8)
    p = res.brdf.to_params()
    nrm, w = _dense(lt)
    obs_mean = lt.reflectance.astype(np.float64).mean()
    sigma = np.maximum(predict(p, lt.light, lt.view, nrm).mean(1), 0.05 * obs_mean)
    weights = w / sigma**2
    jac = param_jacobian(p, lt.light, lt.view, nrm)
    e = predict(p, lt.light, lt.view, nrm) - lt.reflectance
    grad = np.einsum("s,sck,sc->ck", weights, jac, e)
    scale = np.einsum("s,sck,sck->ck", weights, jac, jac) ** 0.5 * np.sqrt(
        np.einsum("s,sc,sc->", weights, e, e)
    )
    assert np.all(np.abs(grad) <= 1e-4 * scale)
    # and it still recovers noise-free data exactly
    clean = fit_brdf(make_set(phong20, n=200, k=10, seed=2), weighting="relative")
    np.testing.assert_allclose(clean.brdf.to_params(), phong20.to_params(), rtol=1e-6)


def test_parameters_stay_physical():
    # a dark, purely diffuse material: the lobe must shrink without leaving the bounds
    true = Lafortune([0.05, 0.05, 0.05], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    lt = make_set(true, n=200, k=8, seed=4)
    res = fit_brdf(lt)
    assert np.all(res.brdf.rho_d >= 0) and np.all(res.brdf.cz > 0)
    assert np.all((res.brdf.n >= 1) & (res.brdf.n <= 1e4))
    assert rms_error(lt, res.brdf) < 1e-3 * 0.05


def test_rms_error(small_set, phong20):
    other = Lafortune.modified_phong([0.2, 0.1, 0.3], [8.0])
    nrm, _ = _dense(small_set)
    e = other.predict(small_set.light, small_set.view, nrm) - small_set.reflectance
    np.testing.assert_allclose(rms_error(small_set, other), np.sqrt(np.mean(e**2)), rtol=1e-10)
    labels = np.arange(small_set.n_lumitexels) % 2
    owner = small_set.sample_lumitexel()
    e2 = np.where((labels[owner] == 0)[:, None], 0.0, e)
    np.testing.assert_allclose(
        rms_error(small_set, [phong20, other], labels), np.sqrt(np.mean(e2**2)), atol=1e-7
    )


def test_bad_arguments(small_set):
    with pytest.raises(InputError, match="out of range"):
        fit_brdf(small_set, [0, 1, 300])
    with pytest.raises(InputError, match="empty index set"):
        fit_brdf(small_set, np.array([], dtype=int))
    with pytest.raises(InputError, match="weighting"):
        fit_brdf(small_set, weighting="poisson")
    with pytest.raises(InputError, match="s must be"):
        fit_brdf(small_set, s=0.0)
    with pytest.raises(InputError, match="lobes"):
        fit_brdf(small_set, lobes=0)


def test_lobe_peak_bound_scales_only_overshooting_lobes():
    from lumitexel.kernels.lm import clamp_params

    p = Lafortune.modified_phong([0.2, 0.2, 0.2], [50.0, 5.0]).to_params()
    p[0, 1], p[0, 2] = -3.0, 0.5  # red first lobe: peak 3^50
    fmax = 100.0
    q = clamp_params(p[None], fmax)[0]
    peak = np.maximum(np.abs(q[:, 1::3]), q[:, 2::3]) ** q[:, 3::3]
    np.testing.assert_allclose(peak[0, 0], fmax, rtol=1e-9)
    np.testing.assert_allclose(q[0, 1] / q[0, 2], -6.0, rtol=1e-12)  # shape kept
    untouched = np.ones_like(peak, dtype=bool)
    untouched[0, 0] = False
    np.testing.assert_array_equal(q[:, 1:][np.repeat(untouched, 3, axis=1)],
                                  p[:, 1:][np.repeat(untouched, 3, axis=1)])  # fmt: skip


def test_bound_constrained_optimum_matches_scipy_trf():
    """The exponent of the blue lobe wants to go below ``n_min = 1``: the active-set LM
    holds it at the bound and reaches scipy's bounded least-squares optimum (trf), the
    plain clamped step (``active_set=False``) no lower objective."""
    true = Lafortune([0.10, 0.12, 0.08], [[-0.7, -0.7, -0.6]], [[0.7, 0.7, 0.6]],
                     [[6.0, 3.0, 0.6]])  # fmt: skip
    lt = make_set(true, n=300, k=12, seed=5, noise=0.02)
    res = fit_brdf(lt, init=Lafortune.modified_phong([0.1, 0.1, 0.1], [4.0]))
    nrm, w = _dense(lt)
    sw = np.sqrt(w)[:, None]

    def resid(x):
        return ((predict(x.reshape(3, -1), lt.light, lt.view, nrm) - lt.reflectance) * sw).ravel()

    lo = np.tile([0.0, -np.inf, 1e-6, 1.0], 3)
    hi = np.tile([np.inf, np.inf, np.inf, 1e4], 3)
    x0 = np.clip(Lafortune.modified_phong([0.1, 0.1, 0.1], [4.0]).to_params().ravel(), lo, hi)
    ref = least_squares(resid, x0, bounds=(lo, hi), method="trf", xtol=1e-15, ftol=1e-15,
                        gtol=1e-15)  # fmt: skip
    chi_ref = float(ref.fun @ ref.fun)
    assert res.brdf.n[0, 2] == 1.0 and abs(ref.x[11] - 1.0) < 1e-9  # the bound is active
    np.testing.assert_allclose(res.error, chi_ref, rtol=1e-8)
    np.testing.assert_allclose(res.brdf.to_params().ravel(), ref.x, rtol=1e-4, atol=1e-7)
    plain = fit_brdf(lt, init=Lafortune.modified_phong([0.1, 0.1, 0.1], [4.0]), active_set=False)
    assert plain.error >= res.error * (1.0 - 1e-12)


def test_shared_shape_parameters_and_their_jacobian():
    """SharedShape: theta -> params -> theta is the identity; the params of any theta share
    N and the direction of (Cx, Cz) across channels; the Jacobian equals central finite
    differences."""
    from lumitexel.kernels.lm import SharedShape

    rng = np.random.default_rng(3)
    sh = SharedShape((3, 3, 7))  # 3 BRDFs, 2 lobes
    p = rng.normal(size=(3, 3, 7))
    p[:, :, 2::3] = np.abs(p[:, :, 2::3]) + 0.1  # Cz > 0
    p[:, :, 3::3] = rng.uniform(2.0, 80.0, size=(3, 3, 2))
    th = sh.theta(p)
    q = sh.params(th)
    np.testing.assert_allclose(sh.theta(q), th, rtol=1e-13, atol=1e-14)
    for j in range(2):
        cx, cz, n = q[:, :, 1 + 3 * j], q[:, :, 2 + 3 * j], q[:, :, 3 + 3 * j]
        np.testing.assert_array_equal(n, n[:, :1].repeat(3, axis=1))
        ang = np.arctan2(cz, cx)
        np.testing.assert_allclose(ang, ang[:, :1].repeat(3, axis=1), rtol=0, atol=1e-14)
        # the magnitudes are the input's own
        np.testing.assert_allclose(np.hypot(cx, cz), np.hypot(p[:, :, 1 + 3 * j],
                                   p[:, :, 2 + 3 * j]), rtol=1e-14)  # fmt: skip
    np.testing.assert_array_equal(q[:, :, 0], p[:, :, 0])
    d = sh.jacobian(th)
    eps = 1e-6
    fd = np.stack([(sh.params(th + eps * e) - sh.params(th - eps * e)).ravel() / (2 * eps)
                   for e in np.eye(th.size)], axis=1)  # fmt: skip
    # central differences: O(eps^2 |p'''|) error, the parameters are O(1)
    np.testing.assert_allclose(d, fd, rtol=0, atol=1e-8)


def test_lm_over_a_shared_shape_recovers_a_shared_shape_brdf(small_set, phong20):
    """A modified Phong BRDF has one lobe shape in every channel; LM over SharedShape's
    parameters from a start with a channel-dependent shape finds it on its noise-free
    samples, as the per-channel LM does."""
    from lumitexel.kernels.lm import SharedShape

    lum, lum_w = prepare(small_set, None)
    prob = Problem(small_set, lum, lum_w, 1.0, 1 << 16)
    prob.fmax = float("inf")
    start = phong20.to_params()[None].copy()
    start[0, :, 3] = [14.0, 25.0, 31.0]  # N per channel
    start[0, :, 1] *= [0.9, 1.0, 1.1]
    start[0, :, 0] *= 1.3
    p, chi, *_ = lm_solve(prob, start, 200, 1e-14, 1e-12, [], shape=SharedShape(start.shape))
    np.testing.assert_allclose(p[0], phong20.to_params(), rtol=1e-6, atol=1e-9)
    assert chi < 1e-12
