import numpy as np
import pytest
from conftest import random_hemisphere

from lumitexel import InputError, Lafortune, LumitexelSet
from lumitexel.baselines import rushmeier, woodham
from lumitexel.clustering import cluster
from lumitexel.kernels.nnls import nnls_normal, nnls_work
from lumitexel.normals import FAILED, FEW, FITTED, KEPT, fit_normals, normal_fit, outcome_counts
from lumitexel.projection import SVBRDF, project
from lumitexel.synthetic import varying_lumitexels


def _unit(a):
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _tilted_set(brdf, n=300, k=10, tilt_deg=12.0, seed=0, noise=0.0):
    """Samples rendered with normals tilted from the stored ones; all see both normals."""
    rng = np.random.default_rng(seed)
    mesh = rng.normal(size=(n, 3))
    mesh[:, 2] = np.abs(mesh[:, 2]) + 1.5
    mesh = _unit(mesh)
    axis = _unit(np.cross(mesh, rng.normal(size=(n, 3))))
    t = np.radians(tilt_deg)
    true = np.cos(t) * mesh + np.sin(t) * axis
    mid = np.repeat(_unit(mesh + true), k, axis=0)
    light = random_hemisphere(mid, rng, 0.45)
    view = random_hemisphere(mid, rng, 0.45)
    nt = np.repeat(true, k, axis=0)
    mirror = 2 * np.einsum("ij,ij->i", view, nt)[:, None] * nt - view
    hl = (np.arange(n * k) % k == 0) & (np.einsum("ij,ij->i", mirror, np.repeat(mesh, k, 0)) > 0.1)
    light[hl] = mirror[hl]
    refl = brdf.predict(light, view, nt)
    if noise:
        refl *= 1 + rng.uniform(-noise, noise, refl.shape)
    lt = LumitexelSet(
        offsets=np.arange(0, n * k + 1, k), position=mesh, normal=mesh, light=light,
        view=view, reflectance=refl,
    )  # fmt: skip
    return lt, true


def _angle(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arccos(np.clip(np.sum(_unit(a) * _unit(b), axis=1), -1, 1)))


def test_recovers_a_known_tilted_normal_exactly():
    brdf = Lafortune.modified_phong([0.2, 0.3, 0.1], [20.0])
    lt, true = _tilted_set(brdf, tilt_deg=10.0)
    sv = SVBRDF(np.zeros(300, np.int32), [[brdf]], np.ones((300, 1), np.float32))
    # the defaults stop once a step would move the normal < 1e-3 rad (far below the noise
    # of real data); run to full convergence to check that the optimum is the exact normal
    normals, weights, status, err = normal_fit(lt, sv, xtol=1e-10, ftol=1e-14)
    assert np.all(status == FITTED)
    ang = _angle(normals, true)
    assert np.median(ang) < 1e-5 and np.percentile(ang, 95) < 1e-3
    np.testing.assert_allclose(np.median(weights[:, 0]), 1.0, rtol=1e-6)
    assert np.all(err[:, 1] <= err[:, 0])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)


def test_max_angle_safeguard():
    brdf = Lafortune.modified_phong([0.2, 0.3, 0.1], [20.0])
    lt, true = _tilted_set(brdf, n=100, tilt_deg=15.0, seed=1)
    sv = SVBRDF(np.zeros(100, np.int32), [[brdf]], np.ones((100, 1), np.float32))
    normals, _, status, _ = normal_fit(lt, sv, max_angle=5.0)
    dev = _angle(normals, lt.normal)
    assert dev.max() <= 5.0 + 1e-6  # never further than allowed from the mesh normal
    assert np.all(status != FEW)


def test_faces_away_and_not_better_keep_the_mesh_normal():
    brdf = Lafortune.modified_phong([0.2, 0.3, 0.1], [20.0])
    lt, _ = _tilted_set(brdf, n=50, tilt_deg=0.0, seed=2)  # the mesh normal is exact
    sv = SVBRDF(np.zeros(50, np.int32), [[brdf]], np.ones((50, 1), np.float32))
    normals, _, status, err = normal_fit(lt, sv)
    # nothing to gain beyond float32 rounding of the stored data: stays within 0.05 deg
    assert _angle(normals, lt.normal).max() < 0.05
    assert np.all(err[status == FITTED, 1] < err[status == FITTED, 0])
    mesh = lt.normal.astype(np.float64)
    mesh /= np.linalg.norm(mesh, axis=1, keepdims=True)
    np.testing.assert_array_equal(normals[status == KEPT], mesh[status == KEPT])
    # a sample behind the mesh normal: the start is invalid, the normal is kept
    light = lt.light.copy()
    light[0] = -lt.normal[0]
    bad = LumitexelSet(offsets=lt.offsets, position=lt.position, normal=lt.normal, light=light,
                       view=lt.view, reflectance=lt.reflectance)  # fmt: skip
    n2, _, st2, _ = normal_fit(bad, sv)
    assert st2[0] == KEPT
    np.testing.assert_array_equal(n2[0], mesh[0])
    # noisy data with a poor basis: wherever the fit is not better, the mesh normal stays
    lt3, _ = _tilted_set(brdf, n=200, tilt_deg=8.0, seed=6, noise=0.3)
    wrong = Lafortune.modified_phong([0.4, 0.1, 0.3], [3.0])
    sv3 = SVBRDF(np.zeros(200, np.int32), [[wrong]], np.ones((200, 1), np.float32))
    n3, _, st3, e3 = normal_fit(lt3, sv3)
    kept = st3 == KEPT
    m3 = lt3.normal.astype(np.float64)
    m3 /= np.linalg.norm(m3, axis=1, keepdims=True)
    np.testing.assert_array_equal(n3[kept], m3[kept])
    assert np.all(e3[~kept, 1] < e3[~kept, 0])


def test_one_or_two_samples_leave_the_normal_untouched():
    brdf = Lafortune.modified_phong([0.2, 0.3, 0.1], [20.0])
    lt, _ = _tilted_set(brdf, n=40, k=2, tilt_deg=10.0, seed=3)
    sv = SVBRDF(np.zeros(40, np.int32), [[brdf]], np.ones((40, 1), np.float32))
    normals, _, status, _ = normal_fit(lt, sv)
    assert np.all(status == FEW)
    np.testing.assert_allclose(normals, lt.normal, atol=1e-7)
    _, _, status1, _ = normal_fit(lt, sv, min_samples=2)
    assert np.all(status1 != FEW)


def test_fit_normals_pipeline_lowers_error_and_angles():
    mats = [((0.30, 0.08, 0.05), 4.0), ((0.06, 0.20, 0.08), 6.0), ((0.08, 0.10, 0.30), 10.0)]
    vs = varying_lumitexels(n_lumitexels=1500, materials=3, base_materials=mats, drift=0.1,
                            transition=0, dust=0, bumps=(5, 20), seed=4)  # fmt: skip
    lt = vs.lumitexels
    sv = project(lt, cluster(lt, 3), basis_size=4)
    out = fit_normals(lt, sv, iterations=2, cluster_normals="mesh")
    assert out.normals.shape == (1500, 3) and out.normals.dtype == np.float32
    assert out.rms["NF"] < 0.5 * out.rms["F"]
    mesh_err = _angle(lt.normal, vs.true_normals).mean()
    ours = _angle(out.normals, vs.true_normals).mean()
    assert ours < 0.5 * mesh_err
    # glossy: the Lambertian baselines do worse than the BRDF-based fit
    assert ours < _angle(rushmeier(lt)[0], vs.true_normals).mean()
    assert ours < _angle(woodham(lt)[0], vs.true_normals).mean()
    assert out.parameters["normal_fit"]["fitted"] > 0


def test_woodham_exact_on_lambertian_and_rushmeier_discards_highlights():
    rng = np.random.default_rng(5)
    n, k = 200, 8
    nrm = rng.normal(size=(n, 3))
    nrm[:, 2] = np.abs(nrm[:, 2]) + 1
    nrm = _unit(nrm)
    per = np.repeat(nrm, k, axis=0)
    light = random_hemisphere(per, rng, 0.2)
    view = random_hemisphere(per, rng, 0.2)
    albedo = rng.uniform(0.1, 0.6, (n, 3))
    refl = albedo[np.repeat(np.arange(n), k)] * np.einsum("ij,ij->i", light, per)[:, None]
    up = np.tile([0, 0, 1.0], (n, 1))
    lt = LumitexelSet(offsets=np.arange(0, n * k + 1, k), position=nrm, normal=up,
                      light=light, view=view, reflectance=refl)  # fmt: skip
    normals, alb, ok = woodham(lt)
    assert ok.all()
    assert _angle(normals, nrm).max() < 1e-3
    np.testing.assert_allclose(alb, albedo, rtol=1e-4)
    # add one strong highlight per lumitexel: Rushmeier drops it, Woodham does not
    hi = refl.copy()
    hi[::k] += 5.0
    lt2 = LumitexelSet(offsets=lt.offsets, position=nrm, normal=lt.normal, light=light, view=view,
                       reflectance=hi)  # fmt: skip
    assert _angle(rushmeier(lt2, discard=0.125)[0], nrm).max() < 1e-3
    assert _angle(woodham(lt2)[0], nrm).mean() > 5.0


def test_baseline_degenerate_cases():
    # coplanar lights (all in the x-z plane) cannot determine a normal
    k = 5
    ang = np.linspace(-0.5, 0.5, k)
    light = np.stack([np.sin(ang), np.zeros(k), np.cos(ang)], axis=1)
    up = np.tile([0, 0, 1.0], (k, 1))
    lt = LumitexelSet(offsets=[0, k], position=[[0, 0, 0]], normal=[[0, 0, 1.0]], light=light,
                      view=up, reflectance=np.full((k, 3), 0.2))  # fmt: skip
    normals, _, ok = woodham(lt)
    assert not ok[0]
    np.testing.assert_array_equal(normals[0], [0, 0, 1])
    with pytest.raises(InputError, match="discard"):
        rushmeier(lt, discard=1.0)
    with pytest.raises(InputError, match="min_samples"):
        woodham(lt, min_samples=2)


def _vp_setup(ns=7, seed=11):
    """One lumitexel, a 3-BRDF basis, and the kernel's work arrays."""
    from lumitexel.brdf.lafortune import stack_params
    from lumitexel.kernels.normal_fit import eval_work

    rng = np.random.default_rng(seed)
    basis = [
        Lafortune.modified_phong([0.3, 0.1, 0.05], [8.0]),
        Lafortune.modified_phong([0.05, 0.25, 0.1], [30.0]),
        Lafortune.modified_phong([0.2, 0.2, 0.2], [2.0]),
    ]
    stack = stack_params(basis)
    rho = np.ascontiguousarray(stack[..., 0].reshape(-1))
    lob = np.ascontiguousarray(
        np.stack([stack[..., 1::3], stack[..., 2::3], stack[..., 3::3]]).reshape(3, -1)
    )
    n0 = _unit(np.array([[0.2, -0.1, 1.0]]))[0]
    light = random_hemisphere(np.tile(n0, (ns, 1)), rng, 0.5)
    view = random_hemisphere(np.tile(n0, (ns, 1)), rng, 0.5)
    true = _unit(np.array([[0.35, 0.0, 1.0]]))[0]
    obs = 0.7 * basis[0].predict(light, view, true) + 0.4 * basis[1].predict(light, view, true)
    obs *= 1 + rng.uniform(-0.05, 0.05, obs.shape)  # not exactly representable: r != 0
    m = len(basis)
    wk = eval_work(m, ns, ns * 3 * m)
    return basis, rho, lob, n0, light, view, obs, wk


@pytest.mark.parametrize("s, weighted", [(1.0, False), (0.4, True)])
def test_variable_projection_gradient_and_kaufman_matrix(s, weighted):
    """The reduced problem's gradient and Gauss-Newton matrix, checked independently.

    Gradient: central finite differences of the returned error (the true gradient of
    the reduced objective is J^T r, since A_P^T r = 0 at the NNLS solution).  Matrix:
    Kaufman's J^T (I - P) J built with numpy from scipy's NNLS weights and a
    finite-difference Jacobian of the design.  Both with the plain Eq. 6 metric and with
    an intensity weight s < 1 and per-sample weights (the whitened rows).
    """
    from scipy.optimize import nnls

    from lumitexel.kernels.normal_fit import frame3, vp_eval

    basis, rho, lob, n0, light, view, obs, wk = _vp_setup()
    ns = len(light)
    gamma = (1.0 - np.sqrt(1.0 - (1.0 - s))) / 3.0  # W = I - gamma 1 1^T, W^T W = M
    sq = np.random.default_rng(3).uniform(0.5, 2.0, ns) if weighted else np.ones(ns)

    def whiten(x):  # rows (sample, channel) of a design or of the observations
        x = x.reshape(ns, 3, -1)
        return (sq[:, None, None] * (x - gamma * x.sum(axis=1, keepdims=True))).reshape(3 * ns, -1)

    y = np.ascontiguousarray(whiten(obs).ravel())
    fr = np.array(frame3(*n0))
    t1, t2 = fr[:3], fr[3:]
    w = np.empty(3)
    hh, gg = np.empty((2, 2)), np.empty(2)

    def reduced(a, b):
        n = n0 + a * t1 + b * t2
        n = n / np.linalg.norm(n)
        f = np.array(frame3(*n))
        return vp_eval(rho, lob, n, f[:3], f[3:], light, view, y, sq, ns, gamma,
                       np.empty(3), np.empty((2, 2)), np.empty(2), wk)  # fmt: skip

    e = vp_eval(rho, lob, n0, t1, t2, light, view, y, sq, ns, gamma, w, hh, gg, wk)

    def design_at(a, b):
        n = _unit((n0 + a * t1 + b * t2)[None])[0]
        return whiten(np.stack([b_.predict(light, view, n).ravel() for b_ in basis], axis=1))

    # error and weights against scipy's NNLS on an independently built design
    design = design_at(0.0, 0.0)
    w_ref, res = nnls(design, y)
    np.testing.assert_allclose(w, w_ref, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(e, res**2, rtol=1e-9)
    h = 1e-6
    fd = [(reduced(h, 0) - reduced(-h, 0)) / (2 * h), (reduced(0, h) - reduced(0, -h)) / (2 * h)]
    np.testing.assert_allclose(2 * gg, fd, rtol=1e-5, atol=1e-9 * abs(e))
    jac = np.stack(
        [(design_at(h, 0) - design_at(-h, 0)) @ w / (2 * h),
         (design_at(0, h) - design_at(0, -h)) @ w / (2 * h)], axis=1,
    )  # fmt: skip
    ap = design[:, w > 0]
    proj = ap @ np.linalg.solve(ap.T @ ap, ap.T)
    kaufman = jac.T @ (np.eye(len(proj)) - proj) @ jac
    np.testing.assert_allclose(hh, kaufman, rtol=1e-5, atol=1e-8 * np.abs(kaufman).max())


def test_steps_never_turn_a_sample_away():
    """The data pull the normal past a grazing light: the fit stops in front of it.

    Eight samples are rendered with a normal tilted 12 degrees towards +x; a ninth light
    82 degrees from the mesh normal towards -x reads black (it is behind the true
    normal).  Any normal tilted more than 8 degrees turns that light away, so the fit
    must stop short of the boundary (fraction-to-boundary cut), still facing it.
    """
    brdf = Lafortune.modified_phong([0.2, 0.3, 0.1], [20.0])
    rng = np.random.default_rng(8)
    t = np.radians(12.0)
    true = np.array([np.sin(t), 0.0, np.cos(t)])
    light = random_hemisphere(np.tile(true, (8, 1)), rng, 0.4)
    view = random_hemisphere(np.tile(true, (8, 1)), rng, 0.4)
    refl = brdf.predict(light, view, true)
    g = np.radians(82.0)
    light = np.vstack([light, [-np.sin(g), 0.0, np.cos(g)]])
    view = np.vstack([view, [0.0, 0.0, 1.0]])
    refl = np.vstack([refl, [0.0, 0.0, 0.0]])
    lt = LumitexelSet(offsets=[0, 9], position=[[0, 0, 0]], normal=[[0, 0, 1.0]], light=light,
                      view=view, reflectance=refl)  # fmt: skip
    sv = SVBRDF(np.zeros(1, np.int32), [[brdf]], np.ones((1, 1), np.float32))
    normals, _, status, err = normal_fit(lt, sv, max_angle=40.0)
    n = normals[0]
    assert status[0] == FITTED and err[0, 1] < err[0, 0]
    assert np.all(light @ n > 0) and np.all(view @ n > 0)
    assert 0 < light[8] @ n < 0.02  # went up to the boundary, not past it
    assert 7.0 < _angle(normals, lt.normal)[0] < 10.0  # short of the 12 degrees it pulls to


def test_clustering_under_rushmeier_normals_rescues_narrow_lobes():
    """Narrow lobes, normals 5–20 degrees off: clustering under the mesh normals fits far
    too broad lobes; ``cluster_normals="auto"`` reclusters under the Rushmeier normals
    (F-RMS more than 25 % lower), and the fitted normals come out far closer to the truth."""
    mats = [((0.45, 0.12, 0.08), 20.0), ((0.10, 0.30, 0.12), 40.0), ((0.12, 0.15, 0.45), 80.0)]
    vs = varying_lumitexels(n_lumitexels=2000, materials=3, base_materials=mats, drift=0.1,
                            transition=0, dust=0, bumps=(5, 20), seed=4)  # fmt: skip
    lt = vs.lumitexels
    cl = cluster(lt, 3)
    sv = project(lt, cl, basis_size=4)
    mesh = fit_normals(lt, sv, iterations=1, cluster_normals="mesh")
    auto = fit_normals(lt, sv, iterations=1, cluster_normals="auto", clustering=cl.parameters)
    info = auto.parameters["normal_fit_clustering"]
    assert info["normals"] == "rushmeier" and info["F_rushmeier"] < 0.75 * sv.rms_error(lt)
    err_mesh = _angle(mesh.normals, vs.true_normals).mean()
    err_auto = _angle(auto.normals, vs.true_normals).mean()
    assert err_auto < 0.7 * err_mesh
    assert auto.rms["NF"] < mesh.rms["NF"]
    # the error chain before the normal fit is the input's (mesh normals)
    for k in ("1", "C", "P", "F"):
        assert auto.rms[k] == sv.rms[k]
    with pytest.raises(InputError, match="cluster_normals"):
        fit_normals(lt, sv, cluster_normals="woodham")


def test_auto_choice_on_a_subset_gives_the_full_choice():
    """``auto_samples``: the F-RMS test on a random subset first.  Narrow lobes: the subset
    picks the Rushmeier normals and the full run follows (the same result as deciding on
    all); exact mesh normals: the subset keeps the mesh clustering (as the full test does)."""
    mats = [((0.45, 0.12, 0.08), 20.0), ((0.10, 0.30, 0.12), 40.0), ((0.12, 0.15, 0.45), 80.0)]
    vs = varying_lumitexels(n_lumitexels=2000, materials=3, base_materials=mats, drift=0.1,
                            transition=0, dust=0, bumps=(5, 20), seed=4)  # fmt: skip
    lt = vs.lumitexels
    cl = cluster(lt, 3)
    sv = project(lt, cl, basis_size=4)
    kw = {"iterations": 1, "cluster_normals": "auto", "clustering": cl.parameters}
    full = fit_normals(lt, sv, auto_samples=0, **kw)
    sub = fit_normals(lt, sv, auto_samples=lt.n_samples // 2, **kw)
    info = sub.parameters["normal_fit_clustering"]
    assert info["normals"] == full.parameters["normal_fit_clustering"]["normals"] == "rushmeier"
    assert 0 < info["subset_lumitexels"] < lt.n_lumitexels
    assert info["subset_F_rushmeier"] < 0.75 * info["subset_F_mesh"]
    np.testing.assert_array_equal(sub.normals, full.normals)
    assert sub.rms == full.rms
    flat = varying_lumitexels(n_lumitexels=1500, materials=2, seed=2).lumitexels
    cf = cluster(flat, 2)
    svf = project(flat, cf, basis_size=3)
    kw = {"iterations": 1, "clustering": cf.parameters}
    fulla = fit_normals(flat, svf, cluster_normals="auto", auto_samples=0, **kw)
    suba = fit_normals(flat, svf, cluster_normals="auto", auto_samples=flat.n_samples // 2, **kw)
    assert fulla.parameters["normal_fit_clustering"]["normals"] == "mesh"
    assert suba.parameters["normal_fit_clustering"]["normals"] == "mesh"
    np.testing.assert_array_equal(suba.normals, fulla.normals)
    assert suba.rms["NF"] == fulla.rms["NF"]


# A lumitexel of the demo run with the Kaufman PFA step at 30 iterations (issue: a
# robust round's normal fit returned a zero normal): one sample seen in blue only, and a
# cluster basis with a basis BRDF of rho_d 2.5 and another of rho_d (0, 0, 0.0017).
_DEGENERATE = {
    "normal": [-0.019280437380075455, 0.8721662759780884, -0.48882946372032166],
    "light": [[0.42852506041526794, 0.48270806670188904, 0.7637795805931091]],
    "view": [[-0.35191014409065247, 0.9359075427055359, -0.015374806709587574]],
    "refl": [[0.0, 0.0, 0.00018989019736181945]],
    "weights": [0.7800374031066895, 0.03156645968556404, 0.24874158203601837,
                0.018161633983254433],
    "rho": [0.1550857154639195, 0.41146062369343467, 0.12376383619345066,
            0.10906240333575631, 0.12864288549561675, 0.030429072362945363, 0.0, 0.0,
            0.0016877278868992806, 0.9398875312973077, 2.542616778495919,
            0.7592963508657294],
    "cx": [-1.0399128621890654, -1.0391823289140114, -1.0399310330981475,
           -1.0399054818647464, -1.0389468982563836, -0.9623817190843217,
           -1.0364776122790322, -1.0365666897454553, -1.0376305196873492,
           -1.0057500361024454, -0.912725227744721, -1.0477889624691799],
    "cz": [1.0393784406289344, 1.0386016994701024, 1.0395506560397203, 1.0277949033221905,
           1.031141770643294, 1.0530833499232983, 1.0440247092370978, 1.0438161412023834,
           1.0431031096853076, 1.0155890714322517, 0.8709395285982493, 1.0087232387343334],
    "n": [72.73317521172581, 73.79993243821345, 71.65179673696032, 103.6738098700613,
          99.05739769238917, 45.62290927089878, 35.14531342408754, 36.85174061636082,
          36.63918759609185, 49.04932981458264, 6.703580037266165, 96.26666706434624],
}  # fmt: skip


def test_degenerate_nnls_keeps_finite_start_normals():
    """The NNLS of that lumitexel's first evaluation met a passive weight with x = z = 0
    (0 / 0 in the step-length test): ZeroDivisionError, which inside the kernel's
    parallel loop silently ended the thread's share, leaving the rest of the output
    uninitialized (a zero normal: "'normal' is not finite").  Now every lumitexel gets a
    finite unit normal: this one (1 sample < min_samples) keeps its start normal and
    weights, and the fitted copies around it are unaffected.  (Whether the kernel's own
    evaluation reproduces that exact system depends on the fastmath build; the NNLS
    system itself is checked directly, compiled and step for step in Python.)"""
    d = _DEGENERATE
    sl = [slice(3 * k, 3 * k + 3) for k in range(4)]
    b = [Lafortune(d["rho"][j], d["cx"][j], d["cz"][j], d["n"][j]) for j in sl]
    # the NNLS system of that evaluation (exactly; a Gram matrix of 3 rows, rank <= 3)
    gm = np.array([
        [8.0906630048895259e-05, 2.8541195250725977e-05, 8.0988350007377110e-08,
         4.9858752643259911e-04],
        [2.8541195250725977e-05, 1.1387367405336843e-05, 1.9912120040283916e-08,
         1.7552438768990623e-04],
        [8.0988350007377110e-08, 1.9912120040283916e-08, 1.1044122501807443e-09,
         4.9686694041318076e-07],
        [4.9858752643259911e-04, 1.7552438768990623e-04, 4.9686694041318076e-07,
         3.0726687758918193e-03],
    ])  # fmt: skip
    hv = np.array([2.3138195898851173e-07, 5.6888494976322188e-08, 3.1552818393565753e-09,
                   1.4195380695983780e-06])  # fmt: skip
    x = np.empty(4)
    nnls_normal(gm.copy(), hv.copy(), x, 0.0, nnls_work(4))  # raised ZeroDivisionError
    with np.errstate(divide="raise", invalid="raise"):  # the same steps in Python: 0 / 0
        x_py = np.empty(4)
        nnls_normal.py_func(gm.copy(), hv.copy(), x_py, 0.0, nnls_work(4))
    np.testing.assert_allclose(x_py, x, rtol=1e-9, atol=1e-15)
    grad = hv - gm @ x  # KKT of min x'Gx - 2h'x, x >= 0
    assert np.all(x >= 0) and np.all(np.isfinite(x))
    assert np.all(grad <= 1e-12 * np.abs(hv).max())
    assert np.all(np.abs(grad[x > 0]) <= 1e-12 * np.abs(hv).max())
    # the lumitexel in a set: itself plus 3 copies with 3 samples each, which do get fitted
    k = 3
    light = np.array(d["light"] * (1 + 3 * k))
    view = np.array(d["view"] * (1 + 3 * k))
    nrm = np.array([d["normal"]] * 4)
    refl = np.array(d["refl"] * (1 + 3 * k))
    refl[1:] = b[3].predict(light[1:], view[1:], np.repeat(nrm[1:], k, axis=0))
    lt = LumitexelSet(offsets=np.array([0, 1, 1 + k, 1 + 2 * k, 1 + 3 * k]), position=nrm,
                      normal=nrm, light=light, view=view, reflectance=refl)  # fmt: skip
    w0 = np.array([d["weights"]] * 4, np.float32)
    sv = SVBRDF(np.zeros(4, np.int32), [b], w0)
    normals, weights, status, err = normal_fit(lt, sv, sample_weights=np.full(1 + 3 * k, 0.25))
    assert np.all(np.isfinite(normals)) and np.all(np.isfinite(weights))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    assert status[0] == FEW and np.all(status[1:] != FEW)
    np.testing.assert_allclose(normals[0], _unit(nrm[:1].astype(np.float32).astype(float))[0],
                               atol=1e-15)  # fmt: skip
    np.testing.assert_array_equal(weights[0], w0[0])
    assert outcome_counts(status)["failed"] == 0


def test_a_fit_that_fails_keeps_its_start_and_is_counted(monkeypatch):
    """Whatever the kernel leaves behind (here: a non-finite normal for one lumitexel,
    nothing at all for the rest, as when an exception ends a thread's share of its
    parallel loop), normal_fit hands out finite unit normals: those lumitexels keep
    their start normal and weights and are counted as failed.  Bases whose evaluation
    overflows (N = 1e300) give finite normals too."""
    import lumitexel.normals as nm

    brdf = Lafortune.modified_phong([0.2, 0.3, 0.1], [20.0])
    lt, _ = _tilted_set(brdf, n=20, tilt_deg=8.0)
    mesh = _unit(np.asarray(lt.normal, np.float64))
    wild = Lafortune([1e300] * 3, [[-1e300] * 3], [[1e300] * 3], [[1e300] * 3])
    sv = SVBRDF(np.zeros(20, np.int32), [[brdf, wild]], np.full((20, 2), 0.5, np.float32))
    normals, weights, status, _ = normal_fit(lt, sv)
    assert np.all(np.isfinite(normals)) and np.all(np.isfinite(weights))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)

    def broken(*args):
        out_n, out_w, status, e0, e1 = args[-5:]
        out_n[0], out_w[0], status[0], e0[0], e1[0] = np.nan, 1.0, FITTED, 1.0, 0.5

    monkeypatch.setattr(nm, "vp_kernel", broken)
    sv = SVBRDF(np.zeros(20, np.int32), [[brdf]], np.full((20, 1), 0.5, np.float32))
    normals, weights, status, err = normal_fit(lt, sv)
    assert np.all(status == FAILED) and outcome_counts(status)["failed"] == 20
    np.testing.assert_array_equal(normals, mesh)
    np.testing.assert_array_equal(weights, 0.5)
    assert err[0, 1] == err[0, 0] == 1.0 and np.all(np.isnan(err[1:]))


def test_held_eval_error_gradient_and_gauss_newton_matrix():
    """The held-weight evaluation (few-sample normals), checked independently: the error
    against a numpy residual of the design, the gradient against central finite
    differences of the error, the Gauss-Newton matrix against J^T J of a finite-difference
    Jacobian of the design times the held weights."""
    from lumitexel.kernels.normal_fit import frame3, held_eval

    basis, rho, lob, n0, light, view, obs, wk = _vp_setup(ns=3)
    ns = len(light)
    held = np.array([0.7, 0.4, 0.0])
    y = np.ascontiguousarray(obs.ravel())
    sq = np.ones(ns)
    fr = np.array(frame3(*n0))
    t1, t2 = fr[:3], fr[3:]

    def design_at(a, b):
        n = _unit((n0 + a * t1 + b * t2)[None])[0]
        return np.stack([b_.predict(light, view, n).ravel() for b_ in basis], axis=1)

    def err_at(a, b):
        n = _unit((n0 + a * t1 + b * t2)[None])[0]
        f = np.array(frame3(*n))
        return held_eval(rho, lob, n, f[:3], f[3:], light, view, y, sq, ns, 0.0, np.empty(3),
                         np.empty((2, 2)), np.empty(2), wk, held)  # fmt: skip

    w, hh, gg = np.empty(3), np.empty((2, 2)), np.empty(2)
    e = held_eval(rho, lob, n0, t1, t2, light, view, y, sq, ns, 0.0, w, hh, gg, wk, held)
    np.testing.assert_array_equal(w, held)
    np.testing.assert_allclose(e, np.sum((design_at(0, 0) @ held - y) ** 2), rtol=1e-10)
    h = 1e-6
    fd = [(err_at(h, 0) - err_at(-h, 0)) / (2 * h), (err_at(0, h) - err_at(0, -h)) / (2 * h)]
    np.testing.assert_allclose(2 * gg, fd, rtol=1e-5, atol=1e-9 * abs(e))
    jac = np.stack(
        [(design_at(h, 0) - design_at(-h, 0)) @ held / (2 * h),
         (design_at(0, h) - design_at(0, -h)) @ held / (2 * h)], axis=1,
    )  # fmt: skip
    np.testing.assert_allclose(hh, jac.T @ jac, rtol=1e-5, atol=1e-8 * np.abs(jac.T @ jac).max())


def test_held_normals_are_the_map_estimate():
    """``held_normals`` against scipy's minimum of the same objective: the Eq. 6 error with
    the weights held plus ``kappa |n - n_0|^2``, over the tangent-plane parameters of the
    normal; a very strong pull leaves the mesh normal, a weak one moves it towards the
    true normal along the shading gradient."""
    from scipy.optimize import minimize

    from lumitexel.kernels.normal_fit import frame3
    from lumitexel.normals import held_normals

    brdf = Lafortune.modified_phong([0.2, 0.3, 0.1], [20.0])
    lt, true = _tilted_set(brdf, n=30, k=2, tilt_deg=6.0, seed=5)
    sv = SVBRDF(np.zeros(30, np.int32), [[brdf]], np.ones((30, 1), np.float32))
    lum = np.arange(30)
    unit = np.full(30, 0.05)
    nrm, status = held_normals(lt, sv, lum, 1.0, unit, xtol=1e-12, ftol=1e-15, max_iter=200)
    assert np.mean(status == FITTED) > 0.9
    for i in np.flatnonzero(status == FITTED)[:10]:
        n0 = lt.normal[i].astype(np.float64)
        fr = np.array(frame3(*n0))
        sl = slice(lt.offsets[i], lt.offsets[i + 1])

        def objective(p, n0=n0, fr=fr, sl=sl):
            n = _unit((n0 + p[0] * fr[:3] + p[1] * fr[3:])[None])
            r = brdf.predict(lt.light[sl], lt.view[sl], np.repeat(n, 2, 0)) - lt.reflectance[sl]
            return np.sum(r**2) + 0.05 * np.sum((n[0] - n0) ** 2)

        best = minimize(objective, [0.0, 0.0], method="Nelder-Mead",
                        options={"xatol": 1e-10, "fatol": 1e-16, "maxiter": 4000})  # fmt: skip
        ref = _unit((n0 + best.x[0] * fr[:3] + best.x[1] * fr[3:])[None])
        assert objective(np.zeros(2)) > best.fun
        assert _angle(nrm[i : i + 1], ref)[0] < 1e-3  # degrees
    stiff, _ = held_normals(lt, sv, lum, 1e9, unit)  # the step ~ gradient / kappa
    assert _angle(stiff, lt.normal).max() < 1e-3
    assert _angle(nrm, true).mean() < _angle(lt.normal, true).mean()
    with pytest.raises(InputError, match="strength"):
        held_normals(lt, sv, lum, 0.0, unit)


def _thinned_set(n=3000, seed=7):
    """A bumpy two-material set (image ids: the sample's index in its lumitexel, up to 14
    "views"), 40 % of its lumitexels thinned to 2-3 samples; its true normals and a
    projection with 4 basis BRDFs."""
    mats = [((0.30, 0.08, 0.05), 4.0), ((0.06, 0.20, 0.08), 6.0)]
    vs = varying_lumitexels(n_lumitexels=n, materials=2, base_materials=mats, drift=0.1,
                            transition=0, dust=0, bumps=(3, 8), seed=seed)  # fmt: skip
    lt = vs.lumitexels
    within = np.arange(lt.n_samples) - lt.offsets[lt.sample_lumitexel()]
    lt = LumitexelSet(**{**lt.__dict__, "image": within.astype(np.int32)})
    rng = np.random.default_rng(0)
    thin = rng.random(lt.n_lumitexels) < 0.4
    keep = np.where(thin[lt.sample_lumitexel()], within < rng.integers(2, 4, lt.n_lumitexels)[
        lt.sample_lumitexel()], True)  # fmt: skip
    lt, kept = lt.select_samples(keep)
    return lt, vs.true_normals[kept], project(lt, cluster(lt, 2), basis_size=4)


def test_few_sample_normals_chosen_by_validation():
    """Lumitexels thinned to 2-3 samples (fewer than the 4 basis BRDFs): ``auto`` picks a
    pull by held-out images, and their normals come out closer to the true (bumped)
    normals than the rounds' (mesh normal below 3 samples, the free fit at 3); ``off``
    is the result before this option, bit for bit."""
    lt, true, sv = _thinned_set()
    few = lt.counts < 4
    assert few.mean() > 0.3
    kw = dict(iterations=1, cluster_normals="mesh")
    auto = fit_normals(lt, sv, few_sample_normals="auto", **kw)
    off = fit_normals(lt, sv, few_sample_normals="off", **kw)
    rec = auto.parameters["few_sample_normals"]
    assert rec["strength"] != "off" and rec["moved"] > 0.5 * few.sum()
    scores = {c["strength"]: c["validation_relative_rms"] for c in rec["candidates"]}
    assert scores[rec["strength"]] < scores["off"]
    err_auto = _angle(auto.normals[few], true[few]).mean()
    assert err_auto < 0.8 * _angle(off.normals[few], true[few]).mean()
    np.testing.assert_array_equal(auto.normals[~few], off.normals[~few])
    assert off.parameters["few_sample_normals"] == {"strength": "off"}


def test_robust_rounds_take_the_plain_fits_few_sample_choice():
    """``few_sample_normals auto`` is chosen once, on the plain fit, and held by the robust
    rounds: their result records the plain fit's candidates and strength."""
    from lumitexel.options import NormalOptions
    from lumitexel.robust import fit_normals_robust

    lt, _, sv = _thinned_set(n=1500)
    opts = NormalOptions(iterations=1, cluster_normals="mesh", robust="cauchy", robust_rounds=1)
    out, info = fit_normals_robust(lt, sv, opts)
    first = info["plain"].parameters["few_sample_normals"]
    rec = out.parameters["few_sample_normals"]
    assert first["strength"] != "off" and "candidates" in first
    assert rec["chosen_on"] == "plain fit" and rec["strength"] == first["strength"]
    assert rec["candidates"] == first["candidates"] and rec["moved"] > 0


def test_normals_only_skips_the_last_projection_with_the_same_normals(monkeypatch):
    """``normals_only`` (the refinement round's fit): the normals of the full fit bit for
    bit, one projection fewer, and no NF."""
    import lumitexel.normals as normals_mod

    lt, _, sv = _thinned_set(n=800)
    calls = []
    real = normals_mod.project
    monkeypatch.setattr(normals_mod, "project", lambda *a, **k: calls.append(1) or real(*a, **k))
    kw = dict(iterations=2, cluster_normals="mesh", few_sample_normals="off")
    full = fit_normals(lt, sv, **kw)
    n_full = len(calls)
    only = fit_normals(lt, sv, normals_only=True, **kw)
    assert len(calls) - n_full == n_full - 1
    np.testing.assert_array_equal(only.normals, full.normals)
    assert "NF" in full.rms and "NF" not in only.rms


@pytest.mark.parametrize("bad", ["bogus", 0, "-1", float("nan")])
def test_few_sample_normals_option_names_its_values(bad):
    from lumitexel.options import NormalOptions

    with pytest.raises(InputError, match="few_sample_normals: 'auto', 'off' or a number > 0"):
        NormalOptions(few_sample_normals=bad)
    assert NormalOptions(few_sample_normals=" OFF ").few_sample_normals == "off"
    assert NormalOptions(few_sample_normals=0.3).few_sample_normals == "0.3"


def test_normal_filter_chosen_by_validation_brings_the_normals_closer_to_the_truth():
    """A bumpy set of broad lobes whose relief varies slowly across lumitexels, 10 random
    "views": ``choose_normal_filter`` picks a filter by the held-out views (a lower
    validation error than none), and the fitted normals filtered by it are closer to the
    true normals than the fit's own (measured: 2.46 -> 1.54 degrees mean);
    ``normal_filter_setting`` passes a number through and records how it was set."""
    from lumitexel.geometry import filter_normals, lumitexel_spacing
    from lumitexel.normals import choose_normal_filter, normal_filter_setting

    mats = [((0.30, 0.08, 0.05), 5.0), ((0.06, 0.20, 0.08), 10.0)]
    vs = varying_lumitexels(n_lumitexels=3000, materials=2, base_materials=mats, drift=0.0,
                            transition=0, dust=0, bumps=(3, 8), seed=4)  # fmt: skip
    lt = vs.lumitexels
    rng = np.random.default_rng(0)
    views = rng.integers(0, 10, lt.n_samples).astype(np.int32)
    # a tenth of the lumitexels seen only in the views the split holds out: the training
    # set is then a strict subset, and its rows must not be mixed up with the set's
    from lumitexel.validation import split_samples

    held = split_samples(LumitexelSet(**{**lt.__dict__, "image": views}), 0.2, 0).heldout_images
    only = np.repeat(rng.random(lt.n_lumitexels) < 0.1, lt.counts)
    views[only] = rng.choice(held, only.sum())
    lt = LumitexelSet(**{**lt.__dict__, "image": views})
    sv = fit_normals(lt, project(lt, cluster(lt, 2), basis_size=4), iterations=1,
                     cluster_normals="mesh")  # fmt: skip
    sigma, rec = choose_normal_filter(lt, sv)
    assert rec["train_lumitexels"] < 0.95 * lt.n_lumitexels
    scores = {c["sigma"]: c["validation_relative_rms"] for c in rec["candidates"]}
    assert sigma > 0 and scores[sigma] < scores[0.0]
    m = lt.normal / np.linalg.norm(lt.normal, axis=1, keepdims=True)
    filt = filter_normals(lt.position, m, sv.normals, sigma * lumitexel_spacing(lt.position))
    assert _angle(filt, vs.true_normals).mean() < 0.8 * _angle(sv.normals, vs.true_normals).mean()
    assert normal_filter_setting("0.5", sv, lt.subset) == (
        0.5,
        {"sigma": 0.5, "chosen_by": "option"},
    )
    auto, how = normal_filter_setting("auto", sv, lambda k: lt.subset(np.arange(k)))
    assert auto == sigma and how["chosen_by"] == "validation"
    one = LumitexelSet(**{**lt.__dict__, "image": np.zeros(lt.n_samples, np.int32)})
    assert normal_filter_setting("auto", sv, lambda k: one.subset(np.arange(k))) == (0.0, {
        "sigma": 0.0, "chosen_by": "not validated",
        "reason": "split_samples: 1 image(s), at least 2 needed"})  # fmt: skip
    # a model of a stage before the normal fit: nothing to filter, whatever the option
    plain = SVBRDF(sv.labels, sv.bases, sv.weights)
    assert normal_filter_setting("1.5", plain, lt.subset)[1]["chosen_by"] == "no fitted normals"
