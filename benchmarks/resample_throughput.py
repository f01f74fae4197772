"""Resampling throughput: a 20-view 1024x768 capture of a ~80 k-triangle mesh.

The virtual studio renders an icosphere (subdivision 6, 81 920 triangles) with two
materials into 20 EXR views of 1024x768; the capture is then resampled with texel
sampling (default, texture cap 1024) and with per-pixel sampling.  Reported: render
time (not part of the target), resampling time per mode, lumitexels, samples and the
drops per rule.  Baseline in the same run: the pure Embree cost (one primary ray per
pixel of every view), the floor any resampler pays.

Run:  .venv/bin/python benchmarks/resample_throughput.py [--views 20] [--size 1024 768]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from lumitexel.geometry import Raycaster, camera_rays
from lumitexel.resample import resample
from lumitexel.studio import sphere_scene, studio_capture


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", type=int, nargs=2, default=(1024, 768))
    ap.add_argument("--subdivisions", type=int, default=6)
    args = ap.parse_args()
    w, h = args.size
    scene = sphere_scene(subdivisions=args.subdivisions)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        cap = studio_capture(tmp, scene, n_views=args.views, width=w, height=h, focal=1.1 * w)
        t_render = time.perf_counter() - t
        print(f"{args.views} views {w}x{h}, {len(scene.mesh.faces)} triangles; "
              f"render {t_render:.1f} s")  # fmt: skip
        rc = Raycaster(scene.mesh)
        ys, xs = np.mgrid[0:h, 0:w]
        pix = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
        t = time.perf_counter()
        for v in cap.views:
            o, d = camera_rays(cap.cameras[v.camera], v.world_to_camera, pix)
            rc.intersect(o, d)
        print(f"baseline: primary rays only, {time.perf_counter() - t:.1f} s")
        for mode in ("texels", "pixels"):
            t = time.perf_counter()
            lt, summary = resample(cap, sampling=mode)
            print(f"resample ({mode}): {time.perf_counter() - t:.1f} s, {lt!r}; "
                  f"dropped {summary.dropped}")  # fmt: skip


if __name__ == "__main__":
    main()
