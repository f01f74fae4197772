"""Virtual studio speed: a 20-view 512x512 capture of a ~50 k-triangle object.

Renders the built-in bust (48 k triangles, 3 materials with transitions and dust) into
a capture directory: once calibrated (EXR images) and once raw (brackets, dark frames,
sphere images, silhouettes, checkerboards, gray card).  Baseline in the same run: the
primary rays alone (Embree, the same pixels), i.e. the part no shading can avoid.

Run:  .venv/bin/python benchmarks/studio_throughput.py [--views 20] [--size 512 512]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from lumitexel.capture import Camera
from lumitexel.geometry import Raycaster, camera_rays
from lumitexel.studio import builtin_scene, look_at, studio_capture


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", type=int, nargs=2, default=(512, 512))
    args = ap.parse_args()
    w, h = args.size
    scene = builtin_scene("bust", 3, transition=0.15, dust=0.5, drift=0.1)
    rc = Raycaster(scene.mesh)
    cam = Camera("PINHOLE", w, h, 1.15 * w, 1.15 * w, (w - 1) / 2, (h - 1) / 2)
    ys, xs = np.mgrid[0:h, 0:w]
    pix = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    t0 = time.perf_counter()
    for i in range(args.views):
        az = 2 * np.pi * i / args.views
        o, d = camera_rays(cam, look_at([3 * np.cos(az), 3 * np.sin(az), 1.0], [0, 0, 0]), pix)
        rc.intersect(o, d)
    t_rays = time.perf_counter() - t0
    times = {}
    for raw in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            studio_capture(tmp, scene, n_views=args.views, width=w, height=h, focal=1.15 * w,
                           lights="varied", raw=raw, heldout=0)  # fmt: skip
            times[raw] = time.perf_counter() - t0
    print(f"bust: {len(scene.mesh.faces)} triangles, {args.views} views {w}x{h}")
    print(f"  primary rays only (baseline)   {t_rays:6.1f} s")
    print(f"  capture (EXR images)           {times[False]:6.1f} s")
    print(f"  raw capture (brackets, spheres, silhouettes, boards, card) {times[True]:6.1f} s")


if __name__ == "__main__":
    main()
