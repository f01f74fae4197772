"""Calibration from raw images (§4, §4.1) against the virtual studio's ground truth.

A raw studio capture (``--views`` views, sphere object, varied lights; brackets through
the studio's 8-bit gamma-2.2 sensor with noise and dark signal, mirror-sphere images,
10 checkerboards, a gray card) is calibrated with ``calibrate_capture``; reported:

- intrinsics: focal length and principal point errors;
- HDR: radiance error over well-exposed pixels (brighter than 5 % of the view's
  maximum), after the gray-card scale, for our merge (dark frame subtracted) and for
  OpenCV's ``MergeDebevec`` on the same brackets and response (baseline);
- camera response: the recovered inverse response against the sensor's (shape over codes
  40-250, up to scale) and the seconds of its solve, ours (``recover_response``,
  Debevec & Malik's least squares in float64) beside OpenCV's ``CalibrateDebevec`` on
  the same pixels (``method="opencv-debevec"``, the solver before 2026-12-23);
- light positions from the spheres: error in cm, mean / median / max over the views;
- light intensity from the gray card: error in %;
- silhouette registration (bunny scan, ``--registrations`` views, initial pose 5° /
  5 % off): mean vertex reprojection error in pixels and rotation error in degrees,
  before and after;
- the psmImages chrome sphere (when ../shared is present): light directions against
  lights.txt, degrees.

Run:  .venv/bin/python benchmarks/calibration.py [--views 20] [--size 320 240]
      [--registrations 3] [--registration-size 384 384] [--registration-only]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from lumitexel.calibrate import calibrate_capture
from lumitexel.calibrate.hdr import read_bracket_image
from lumitexel.capture import load_capture
from lumitexel.imageio import read_exr
from lumitexel.studio import builtin_scene, studio_capture

SHARED = Path(__file__).resolve().parents[2] / "shared"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", type=int, nargs=2, default=(320, 240))
    ap.add_argument("--registrations", type=int, default=3)
    ap.add_argument("--registration-size", type=int, nargs=2, default=(320, 240),
                    help="image size of the registration views (the issue's: 384 384)")  # fmt: skip
    ap.add_argument("--registration-only", action="store_true")
    args = ap.parse_args()
    if args.registration_only:
        registration(args.registrations, args.registration_size)
        return
    w, h = args.size
    with tempfile.TemporaryDirectory() as tmp:
        cap_dir = Path(tmp) / "cap"
        t0 = time.perf_counter()
        studio_capture(cap_dir, builtin_scene("sphere", 2), n_views=args.views, width=w,
                       height=h, focal=1.15 * w, raw=True, lights="varied", seed=5)  # fmt: skip
        t_render = time.perf_counter() - t0
        t0 = time.perf_counter()
        rep = calibrate_capture(cap_dir, Path(tmp) / "cal")
        t_cal = time.perf_counter() - t0
        truth = json.loads((cap_dir / "truth" / "calibration.json").read_text())
        cal = load_capture(Path(tmp) / "cal")
        tcam, cam = truth["cameras"]["cam0"], cal.cameras["cam0"]
        print(f"raw capture: {args.views} views {w}x{h} rendered in {t_render:.1f} s, "
              f"calibrated in {t_cal:.1f} s")  # fmt: skip
        rms = rep["intrinsics"]["rms_px"]
        print(f"  intrinsics: fx {100 * (cam.fx / tcam['fx'] - 1):+.3f} %, fy "
              f"{100 * (cam.fy / tcam['fy'] - 1):+.3f} %, cx {cam.cx - tcam['cx']:+.2f} px, cy "
              f"{cam.cy - tcam['cy']:+.2f} px (checkerboard RMS {rms:.3f} px)")  # fmt: skip
        inten = np.asarray(truth["light_intensity"])
        est = cal.views[0].light.intensity
        print("  gray card intensity error: "
              + " / ".join(f"{x:+.2f}" for x in 100 * (est / inten - 1)) + " %")  # fmt: skip
        errs = [100 * np.linalg.norm(v.light.position - tv["light_position"])
                for v, tv in zip(cal.views, truth["views"], strict=True)]  # fmt: skip
        print(f"  light position from spheres: mean {np.mean(errs):.2f} cm, median "
              f"{np.median(errs):.2f} cm, max {np.max(errs):.2f} cm (light ~3 m away)")  # fmt: skip
        raw = json.loads((cap_dir / "capture.json").read_text())
        response_rows(cap_dir, raw["views"])
        import cv2

        g = np.asarray(json.loads((Path(tmp) / "cal" / "calibration.json").read_text())
                       ["response"]["g"])  # fmt: skip
        ours, base = [], []
        for v, rv in zip(cal.views, raw["views"], strict=True):
            ref = read_exr(cap_dir / "images" / f"{v.id}.exr")
            ok = ref.max(axis=2) > 0.05 * ref.max()
            scale = inten / v.light.intensity
            got = read_exr(v.image) * scale
            ours.append(np.median(np.abs(got - ref)[ok] / ref[ok]))
            imgs = [read_bracket_image(cap_dir / e["file"])[:, :, ::-1].copy()
                    for e in rv["exposures"]]  # fmt: skip
            times = np.array([e["time"] for e in rv["exposures"]], np.float32)
            resp = g[:, ::-1].reshape(256, 1, 3).astype(np.float32)
            cvm = cv2.createMergeDebevec().process(imgs, times, resp)[:, :, ::-1]
            # OpenCV's merge has no dark frame and its own scale: fit the scale on the pixels
            k = np.median(ref[ok] / np.maximum(cvm[ok], 1e-12), axis=0)
            base.append(np.median(np.abs(cvm * k - ref)[ok] / ref[ok]))
        print(f"  HDR radiance, median relative error over well-exposed pixels: ours "
              f"{np.mean(ours):.2%}, OpenCV MergeDebevec (scale fitted to the truth) "
              f"{np.mean(base):.2%}")  # fmt: skip
    registration(args.registrations, args.registration_size)
    chrome()


def response_rows(cap_dir, raw_views):
    """The response of the first 8 views' brackets (as ``calibrate`` takes them), ours and
    OpenCV's, against the studio sensor's inverse response."""
    from lumitexel.calibrate.hdr import recover_response
    from lumitexel.studio import Sensor

    stacks = [[read_bracket_image(cap_dir / e["file"]) for e in rv["exposures"]]
              for rv in raw_views[:8]]  # fmt: skip
    times = [[e["time"] for e in rv["exposures"]] for rv in raw_views[:8]]
    z = np.arange(40, 251)
    true = Sensor().inverse(z)[:, None]
    for method, name in (("debevec", "ours"), ("opencv-debevec", "OpenCV CalibrateDebevec")):
        t0 = time.perf_counter()
        g = recover_response(stacks, times, method=method)
        dt = time.perf_counter() - t0
        ratio = g[z] / true
        err = np.abs(ratio / np.median(ratio, axis=0) - 1)
        print(f"  camera response ({name}, {len(stacks)} views): shape error mean "
              f"{err.mean():.3%}, max {err.max():.3%} over codes 40-250; {dt:.2f} s")  # fmt: skip


def registration(n, size=(320, 240)):
    from lumitexel.calibrate.registration import register_silhouette, silhouette_mask
    from lumitexel.capture import Camera
    from lumitexel.geometry import Mesh, Raycaster, load_mesh, project_points
    from lumitexel.studio import _perturb, look_at

    bunny = SHARED / "data" / "meshes" / "bunny.ply"
    if not bunny.is_file() or n == 0:
        return
    m = load_mesh(bunny)
    c = 0.5 * (m.vertices.min(0) + m.vertices.max(0))
    mesh = Mesh((m.vertices - c) * (2 / m.scale), m.faces)
    w, h = size
    f = 1.15 * w  # 368 px at 320 x 240
    cam = Camera("PINHOLE", w, h, f, f, (w - 1) / 2, (h - 1) / 2)
    rc = Raycaster(mesh)
    rng = np.random.default_rng(0)
    rows = []
    for k in range(n):
        az = 2.1 * k
        w2c = look_at([3 * np.cos(az), 3 * np.sin(az), 1.0], [0, 0, 0])
        init = _perturb(w2c, rng, 5.0, 0.1)
        t0 = time.perf_counter()
        res = register_silhouette(mesh, cam, silhouette_mask(rc, cam, w2c), init)
        dt = time.perf_counter() - t0
        px = project_points(cam, w2c, mesh.vertices)[0]

        def err(pose, px=px, w2c=w2c):
            e = np.linalg.norm(project_points(cam, pose, mesh.vertices)[0] - px, axis=1).mean()
            r = pose[:3, :3] @ w2c[:3, :3].T
            return e, np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))

        rows.append((*err(init), *err(res.world_to_camera), res.mismatch, dt))
    a = np.array(rows)
    print(f"silhouette registration, bunny scan, {n} views {w}x{h} (initial 5°, 5 % off):")
    for r in rows:
        print(f"  {r[0]:6.2f} px / {r[1]:.2f}° -> {r[2]:.3f} px / {r[3]:.3f}°, silhouette "
              f"mismatch {r[4]:.2%}, {r[5]:.1f} s")  # fmt: skip
    print(f"  mean {a[:, 2].mean():.3f} px, {a[:, 3].mean():.3f}°, {a[:, 5].mean():.2f} s per view")


def chrome():
    from lumitexel.calibrate.spheres import chrome_sphere_directions
    from lumitexel.photometric import load_photometric_stereo

    path = SHARED / "data" / "psmImages" / "chrome.txt"
    if not path.is_file():
        return
    ps = load_photometric_stereo(path)
    d = chrome_sphere_directions(ps.images, ps.mask)
    ang = np.degrees(np.arccos(np.clip(np.sum(d * ps.lights, axis=1), -1, 1)))
    print(f"psmImages chrome sphere: light directions vs lights.txt: mean {ang.mean():.2f}°, "
          f"median {np.median(ang):.2f}°, max {ang.max():.2f}° (per light "
          + ", ".join(f"{a:.1f}" for a in ang) + ")")  # fmt: skip


if __name__ == "__main__":
    main()
