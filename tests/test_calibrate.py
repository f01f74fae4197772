"""Calibration from raw images (§4, §4.1) against the virtual studio's ground truth."""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED

from lumitexel.calibrate import calibrate_capture, gray_card_intensity
from lumitexel.calibrate.hdr import (
    debevec_log_response,
    debevec_weights,
    merge_brackets,
    recover_response,
)
from lumitexel.calibrate.intrinsics import calibrate_intrinsics
from lumitexel.calibrate.spheres import (
    chrome_sphere_directions,
    light_from_spheres,
    sphere_centres,
)
from lumitexel.capture import Camera, load_capture
from lumitexel.errors import InputError
from lumitexel.geometry import project_points
from lumitexel.imageio import read_exr
from lumitexel.studio import (
    Sensor,
    builtin_scene,
    checkerboard_poses,
    look_at,
    render_checkerboard,
    render_gray_card,
    sphere_fixture,
    studio_capture,
)

CAM = Camera("OPENCV", 320, 240, 368.0, 366.0, 161.0, 118.5, -0.05, 0.01)


def _radiance(rng, shape=(60, 80, 3)):
    return np.exp(rng.uniform(np.log(0.01), np.log(1.0), shape))


def test_merge_with_the_true_response_and_dark_frame():
    rng = np.random.default_rng(0)
    s = Sensor()
    radiance = _radiance(rng)
    dark = s.dark_level + s.dark_pattern * rng.uniform(size=radiance.shape)
    times = [0.8 * r for r in s.ratios]
    imgs = [s.expose(radiance, t, dark, rng) for t in times]
    capped = s.expose(np.zeros_like(radiance), times[0], dark, rng)
    g = np.repeat(s.inverse(np.arange(256))[:, None], 3, axis=1)
    got = merge_brackets(imgs, times, g, capped)
    rel = np.abs(got / radiance - 1)
    # the sensor's shot noise alone is 1.4 % per bracket at half scale; measured 1.1 %
    # median, 3.5 % at the 95th percentile
    assert np.median(rel) < 0.015 and np.percentile(rel, 95) < 0.05
    # without the dark frame the dark signal biases the darkest pixels upwards
    nodark = merge_brackets(imgs, times, g)
    low = radiance < 0.03
    assert np.median((nodark / radiance)[low]) > np.median((got / radiance)[low]) + 0.005


@pytest.mark.parametrize("method", ["debevec", "opencv-debevec"])
def test_recovered_response_matches_the_true_curve_up_to_scale(method):
    rng = np.random.default_rng(1)
    s = Sensor()
    radiance = _radiance(rng)
    times = [0.8 * r for r in s.ratios]
    imgs = [s.expose(radiance, t, 0.0, rng) for t in times]
    g = recover_response([imgs], [times], method=method)
    z = np.arange(40, 250)
    ratio = g[z] / s.inverse(z)[:, None]
    err = ratio / np.median(ratio, axis=0) - 1
    assert np.abs(err).mean() < 0.01 and np.abs(err).max() < 0.03


def _debevec_codes(rng, n=300, exposures=5):
    t = (4.0 ** np.arange(exposures) / 64).astype(np.float32)
    radiance = np.exp(rng.uniform(np.log(0.02), np.log(30.0), n))
    x = radiance[:, None] * t[None, :]
    codes = np.rint(255 * (x / (1 + x)) ** 0.8 + rng.normal(0, 1.5, x.shape))
    return np.clip(codes, 0, 255).astype(np.uint8), t


def test_debevec_response_solves_the_papers_least_squares_system():
    """Against numpy's dense least squares on the explicit (n P + 255) x (256 + n) system
    of Debevec & Malik's Eq. 3 (data rows, g(128) = 0, weighted second differences), and
    against OpenCV's CalibrateDebevec, which solves the same system by a float32 SVD."""
    import cv2

    rng = np.random.default_rng(3)
    codes, t = _debevec_codes(rng)
    n, p = codes.shape
    lam = 100.0
    g = debevec_log_response(codes, np.log(t.astype(np.float64)), lam)
    w = debevec_weights()
    a = np.zeros((n * p + 255, 256 + n))
    b = np.zeros(a.shape[0])
    rows = np.arange(n * p)
    a[rows, codes.ravel()] = w[codes.ravel()]
    a[rows, 256 + np.repeat(np.arange(n), p)] = -w[codes.ravel()]
    b[rows] = w[codes.ravel()] * np.tile(np.log(t.astype(np.float64)), n)
    a[n * p, 128] = 1.0
    for k in range(1, 255):
        a[n * p + k, k - 1 : k + 2] = lam * w[k] * np.array([1.0, -2.0, 1.0])
    ref = np.linalg.lstsq(a, b, rcond=None)[0][:256]
    np.testing.assert_allclose(g, ref, rtol=0, atol=1e-5)
    strip = [np.ascontiguousarray(np.repeat(codes[:, j][None, :, None], 3, axis=2))
             for j in range(p)]  # fmt: skip
    cv = cv2.createCalibrateDebevec(samples=n, lambda_=lam, random=False).process(strip, t)
    # up to a constant: the only weakly held direction of the system (g + c, ln E + c
    # change the g(128) = 0 row alone), where the float32 SVD is 0.06 off; recover_response
    # normalizes the scale away (measured 2.5e-4 after the offset)
    diff = np.log(cv.reshape(256, 3)) - ref[:, None]
    assert np.abs(diff - np.median(diff, axis=0)).max() < 1e-3


def test_debevec_response_refuses_mismatched_times():
    codes = np.zeros((4, 3), np.uint8)
    with pytest.raises(InputError, match="log_times"):
        debevec_log_response(codes, np.zeros(2))


def test_all_saturated_brackets_name_the_view():
    img = np.full((4, 4, 3), 255, np.uint8)
    g = np.linspace(0, 1, 256)[:, None].repeat(3, axis=1)
    with pytest.raises(InputError, match="view v07: 16 pixel"):
        merge_brackets([img, img], [0.1, 0.4], g, where="view v07")


def test_intrinsics_from_rendered_checkerboards():
    rng = np.random.default_rng(2)
    imgs = []
    for pose in checkerboard_poses(10):
        im = render_checkerboard(CAM, pose) + rng.normal(size=(240, 320)) * 0.01
        imgs.append(np.rint(np.clip(im, 0, 1) * 255).astype(np.uint8))
    res = calibrate_intrinsics(imgs, (9, 6), 0.12)
    cam = res.camera
    assert abs(cam.fx / CAM.fx - 1) < 0.005 and abs(cam.fy / CAM.fy - 1) < 0.005
    assert abs(cam.cx - CAM.cx) < 1.5 and abs(cam.cy - CAM.cy) < 1.5
    assert abs(cam.k1 - CAM.k1) < 0.02 and res.rms < 0.3
    blank = [np.full((240, 320), 128, np.uint8)] * 3
    with pytest.raises(InputError, match="found in 0 of 3 images.*board-a"):
        calibrate_intrinsics(blank, (9, 6), 0.12, names=["board-a", "board-b", "board-c"])


def test_sphere_centres_from_exact_flash_highlights():
    centres = sphere_fixture(CAM)
    px, _ = project_points(CAM, np.eye(4), centres)
    got = sphere_centres(px[::-1], CAM, 0.26)  # any order
    d = np.linalg.norm(got[:, None] - centres[None], axis=2).min(axis=1)
    assert d.max() < 1e-9


def _mirror_point(c, r, light, n=400):
    """Brute force: the sphere point whose mirror ray from the camera hits ``light``."""
    best = None
    th = np.linspace(0, math.pi, n)
    ph = np.linspace(-math.pi, math.pi, 2 * n)
    for _ in range(3):
        t, p = np.meshgrid(th, ph)
        nrm = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
        q = c + r * nrm
        v = q / np.linalg.norm(q, axis=1, keepdims=True)
        refl = v - 2 * np.einsum("ij,ij->i", v, nrm)[:, None] * nrm
        to = light - q
        miss = np.linalg.norm(np.cross(refl, to), axis=1) / np.linalg.norm(to, axis=1)
        miss[np.einsum("ij,ij->i", v, nrm) > 0] = np.inf
        k = int(np.argmin(miss))
        best = q[k]
        t0, p0 = t.ravel()[k], p.ravel()[k]
        span = 3 * (th[1] - th[0])
        th = np.linspace(t0 - span, t0 + span, 60)
        ph = np.linspace(p0 - span, p0 + span, 60)
    return best


def test_light_from_exact_light_highlights():
    centres = sphere_fixture(CAM)
    light = np.array([0.9, -1.1, 0.4])
    pts = np.array([_mirror_point(c, 0.12, light) for c in centres])
    px, _ = project_points(CAM, np.eye(4), pts)
    got, spread = light_from_spheres(px, centres, 0.12, CAM)
    assert np.linalg.norm(got - light) < 2e-3 and spread < 2e-3


def test_gray_card_gives_the_light_intensity():
    w2c = look_at([0.0, -2.5, 0.6], [0.0, 0.0, 0.0])
    nrm = np.array([0.0, -2.5, 0.6]) / np.linalg.norm([0.0, -2.5, 0.6])
    light, inten = [0.8, -2.0, 1.4], [7.0, 8.0, 9.0]
    img = render_gray_card(CAM, w2c, [0, 0, 0], nrm, 0.8, 0.18, light, inten)
    got, spread = gray_card_intensity(img, CAM, w2c, light, 0.18, [0, 0, 0], nrm, 0.8)
    np.testing.assert_allclose(got, inten, rtol=1e-9)
    assert spread < 1e-9


@pytest.mark.skipif(not (SHARED / "data" / "psmImages").is_dir(), reason="no shared data")
def test_chrome_sphere_directions_agree_with_lights_txt():
    from lumitexel.photometric import load_photometric_stereo

    ps = load_photometric_stereo(SHARED / "data" / "psmImages" / "chrome.txt")
    d = chrome_sphere_directions(ps.images, ps.mask)
    ang = np.degrees(np.arccos(np.clip(np.sum(d * ps.lights, axis=1), -1, 1)))
    # measured: 1.1-8.5° (mean 3.1°, median 2.1°); two lights of lights.txt sit 6-9 px
    # away from their highlights in these images
    assert np.median(ang) < 2.5 and ang.mean() < 3.5


def test_registration_recovers_a_perturbed_pose():
    from lumitexel.calibrate.registration import register_silhouette, silhouette_mask
    from lumitexel.geometry import Mesh, Raycaster
    from lumitexel.studio import _perturb

    bunny = SHARED / "data" / "meshes" / "bunny.ply"
    if not bunny.is_file():
        pytest.skip("no shared data")
    from lumitexel.geometry import load_mesh

    m = load_mesh(bunny)
    c = 0.5 * (m.vertices.min(0) + m.vertices.max(0))
    mesh = Mesh((m.vertices - c) * (2 / m.scale), m.faces)
    cam = Camera("PINHOLE", 320, 240, 368.0, 368.0, 159.5, 119.5)
    w2c = look_at([3.0, 0.0, 1.0], [0, 0, 0])
    sil = silhouette_mask(Raycaster(mesh), cam, w2c)
    init = _perturb(w2c, np.random.default_rng(0), 5.0, 0.1)
    res = register_silhouette(mesh, cam, sil, init)
    true_px, _ = project_points(cam, w2c, mesh.vertices)
    err0 = np.linalg.norm(project_points(cam, init, mesh.vertices)[0] - true_px, axis=1).mean()
    err = np.linalg.norm(project_points(cam, res.world_to_camera, mesh.vertices)[0] - true_px,
                         axis=1).mean()  # fmt: skip
    # measured 0.045 px from 12 px; other views of the bunny 0.06 px
    assert err0 > 8 and err < 0.3 and res.mismatch < 0.01


@pytest.fixture(scope="module")
def raw_capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("raw") / "cap"
    scene = builtin_scene("sphere", 2)
    studio_capture(out, scene, n_views=4, width=320, height=240, focal=1.15 * 320, raw=True,
                   lights="varied", seed=3)  # fmt: skip
    return out


def test_calibrate_capture_against_the_truth(raw_capture, tmp_path):
    before = {p: p.stat().st_mtime_ns for p in raw_capture.rglob("*") if p.is_file()}
    rep = calibrate_capture(raw_capture, tmp_path / "cal")
    assert {p: p.stat().st_mtime_ns for p in raw_capture.rglob("*") if p.is_file()} == before
    truth = json.loads((raw_capture / "truth" / "calibration.json").read_text())
    cal = load_capture(tmp_path / "cal")
    # outside the capture the calibrated document points back with absolute paths (it
    # still loads after being moved); inside it (the default) with relative ones
    doc = json.loads((tmp_path / "cal" / "capture.json").read_text())
    assert Path(doc["mesh"]).is_absolute() and doc["views"][0]["image"] == "hdr/v00.exr"
    tcam = truth["cameras"]["cam0"]
    assert abs(cal.cameras["cam0"].fx / tcam["fx"] - 1) < 0.005
    assert rep["intrinsics"]["rms_px"] < 0.3
    inten = cal.views[0].light.intensity
    np.testing.assert_allclose(inten, truth["light_intensity"], rtol=0.03)
    errs = [np.linalg.norm(v.light.position - tv["light_position"])
            for v, tv in zip(cal.views, truth["views"], strict=True)]  # fmt: skip
    # measured 0.5-0.8 cm mean over 20-view captures, 2.4 cm at worst
    assert np.median(errs) < 0.02
    for v in cal.views:
        ref = read_exr(raw_capture / "images" / f"{v.id}.exr")
        got = read_exr(v.image) * (np.asarray(truth["light_intensity"]) / v.light.intensity)
        ok = ref.max(axis=2) > 0.05 * ref.max()
        rel = np.abs(got - ref)[ok] / ref[ok]
        assert np.median(rel) < 0.02, v.id  # measured 1.1 %
    shutil.move(tmp_path / "cal", tmp_path / "moved")
    assert load_capture(tmp_path / "moved").views[0].image.is_file()


def test_calibrate_errors_name_the_problem(raw_capture, tmp_path):
    bad = tmp_path / "cap"
    shutil.copytree(raw_capture, bad)
    with pytest.raises(InputError, match="must not be the capture's own"):
        calibrate_capture(bad, bad)
    (bad / "raw" / "v01_spheres_flash.png").unlink()
    with pytest.raises(
        InputError, match=r"views\[1\]\.light\.spheres\.flash_image: file not found"
    ):
        calibrate_capture(bad, tmp_path / "out")


def test_entropy_dark_scaling_finds_the_dark_current_factor():
    from lumitexel.calibrate.hdr import entropy_dark_scale

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:200, 0:200]
    smooth = 0.3 + 0.2 * np.sin(xx / 40.0) * np.cos(yy / 55.0)
    pattern = rng.uniform(size=(200, 200)) * 0.02
    for k in (0.5, 1.5, 2.2):
        img = smooth + k * pattern + rng.normal(size=smooth.shape) * 0.001
        assert abs(entropy_dark_scale(img, pattern) - k) < 0.06 * k  # measured 0.6-3.4 %


def _edit_capture(cap, edit):
    doc = json.loads((cap / "capture.json").read_text())
    edit(doc)
    (cap / "capture.json").write_text(json.dumps(doc))


def test_calibrate_never_writes_over_an_input(raw_capture, tmp_path):
    cap = tmp_path / "cap"
    shutil.copytree(raw_capture, cap)
    # view v00 keeps a calibrated image where the merge of v01 would go by default
    (cap / "calibrated" / "hdr").mkdir(parents=True)
    shutil.copy(cap / "images" / "v00.exr", cap / "calibrated" / "hdr" / "v01.exr")
    before = (cap / "calibrated" / "hdr" / "v01.exr").read_bytes()

    def keep_v00(doc):
        v = doc["views"][0]
        for k in ("exposures", "dark_frame"):
            del v[k]
        v["image"] = "calibrated/hdr/v01.exr"

    _edit_capture(cap, keep_v00)
    with pytest.raises(InputError, match=r"calibrated/hdr/v01\.exr: refusing to overwrite an "
                                         r"input of the capture"):  # fmt: skip
        calibrate_capture(cap, cap / "calibrated")
    assert (cap / "calibrated" / "hdr" / "v01.exr").read_bytes() == before
    assert sorted(p.name for p in (cap / "calibrated").rglob("*")) == ["hdr", "v01.exr"]
    # the same for the calibrated capture.json itself
    _edit_capture(cap, lambda d: d.__setitem__("mesh", "calibrated/capture.json"))
    shutil.copy(cap / "mesh.ply", cap / "calibrated" / "capture.json")
    with pytest.raises(InputError, match=r"calibrated/capture\.json: refusing to overwrite"):
        calibrate_capture(cap, cap / "calibrated")


def test_calibrate_reads_hdr_exr_sphere_images(raw_capture, tmp_path):
    from lumitexel.imageio import write_exr
    from lumitexel.studio import SPHERE_COUNT, SPHERE_RADIUS, SPHERE_SPACING, render_spheres

    truth = json.loads((raw_capture / "truth" / "calibration.json").read_text())
    cam = Camera(**truth["cameras"]["cam0"])
    centres = sphere_fixture(cam, radius=SPHERE_RADIUS, spacing=SPHERE_SPACING,
                             count=SPHERE_COUNT)  # fmt: skip
    cap = tmp_path / "cap"
    shutil.copytree(raw_capture, cap)
    for tv in truth["views"]:
        w2c = np.asarray(tv["world_to_camera"])
        light_cam = w2c[:3, :3] @ tv["light_position"] + w2c[:3, 3]
        li, fl = render_spheres(cam, centres, SPHERE_RADIUS, light_cam)
        for name, im in (("light", li), ("flash", fl)):  # linear HDR, arbitrary units
            write_exr(cap / "hdr_spheres" / f"{tv['id']}_{name}.exr",
                      np.repeat(37.5 * im[..., None], 3, axis=2))  # fmt: skip

    def to_exr(doc):
        for v in doc["views"]:
            sp = v["light"]["spheres"]
            sp["light_image"] = f"hdr_spheres/{v['id']}_light.exr"
            sp["flash_image"] = f"hdr_spheres/{v['id']}_flash.exr"

    _edit_capture(cap, to_exr)
    calibrate_capture(raw_capture, tmp_path / "png")
    calibrate_capture(cap, tmp_path / "exr")
    png, exr = load_capture(tmp_path / "png"), load_capture(tmp_path / "exr")
    for vp, ve, tv in zip(png.views, exr.views, truth["views"], strict=True):
        # measured 0.2-0.5 cm apart; from the truth 0.2-1.0 cm (the PNG path 0.3-0.8 cm)
        assert np.linalg.norm(ve.light.position - vp.light.position) < 0.01, vp.id
        assert np.linalg.norm(ve.light.position - tv["light_position"]) < 0.02, vp.id


def test_silhouettes_of_8_bit_16_bit_and_hdr_images_agree():
    from lumitexel.calibrate import silhouette_from_image

    rng = np.random.default_rng(0)
    obj = np.zeros((40, 50), bool)
    obj[10:30, 12:40] = True
    level = np.where(obj, 0.9, 0.05) + rng.uniform(-0.04, 0.04, obj.shape)
    img = np.repeat(level[..., None], 3, axis=2)
    for coded in ((img * 255).round().astype(np.uint8), (img * 65535).round().astype(np.uint16),
                  (img * 12.0).astype(np.float32)):  # fmt: skip
        np.testing.assert_array_equal(silhouette_from_image(coded), obj)
    with pytest.raises(InputError, match="silhouette image is black"):
        silhouette_from_image(np.zeros((4, 4, 3), np.float32))
