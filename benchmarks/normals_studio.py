"""Normal maps on a virtual-studio capture: a bumpy sphere scanned as a smooth one (§9).

The true surface is a sphere with bumps (radius 1 + 0.02 sin(9x) sin(9y) sin(9z),
82 k triangles) and two glossy materials (N = 30 and 10); the mesh in the capture is
the smooth sphere (5 k triangles), so its normals miss the bumps.  24 views 200x150,
1 % noise.  After resampling, clustering and projection the normals are fitted; the
angular error against the analytic true normals is compared with the scan normals and
the Woodham and Rushmeier baselines measured in the same run (lumitexels with >= 3
samples), with the error chain; then the same with the spatially coupled normals
(``normal_smoothness``, each ``--smoothness`` value; ``auto``: chosen by held-out views).

Run:  .venv/bin/python benchmarks/normals_studio.py [--smoothness 0.03 auto]
      [--modes mesh rushmeier auto] [--rounds 1 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from lumitexel.baselines import rushmeier, woodham
from lumitexel.clustering import cluster
from lumitexel.normals import fit_normals
from lumitexel.projection import project
from lumitexel.resample import resample
from lumitexel.studio import builtin_scene, bump_normals, studio_capture


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--smoothness", nargs="*", default=["0.03"],
                    help="normal_smoothness of the coupled runs (auto, numbers)")  # fmt: skip
    ap.add_argument("--modes", nargs="+", default=["mesh", "rushmeier", "auto"],
                    choices=["mesh", "rushmeier", "auto"])  # fmt: skip
    ap.add_argument("--rounds", nargs="+", type=int, default=[1, 3])
    args = ap.parse_args()
    scene = builtin_scene("bumpy", 2)
    with tempfile.TemporaryDirectory() as tmp:
        cap = studio_capture(tmp, scene, n_views=24, width=200, height=150, focal=230.0,
                             noise=0.01)  # fmt: skip
        lt, _ = resample(cap, texture_size=256)
    true = bump_normals(lt.position)
    ok = lt.counts >= 3

    def err(n):
        n = np.asarray(n, np.float64)
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        a = np.degrees(np.arccos(np.clip(np.sum(n * true, axis=1), -1, 1)))[ok]
        return f"mean {a.mean():.2f} deg, median {np.median(a):.2f} deg"

    print(f"{lt!r}; {ok.sum()} lumitexels with >= 3 samples")
    print(f"  scan normals: {err(lt.normal)}")
    print(f"  Woodham:      {err(woodham(lt)[0])}")
    print(f"  Rushmeier:    {err(rushmeier(lt)[0])}")
    cl = cluster(lt, 2)
    sv = project(lt, cl, basis_size=4)
    sv.parameters["clustering"] = cl.parameters
    runs = [(mode, it, "0") for mode in args.modes for it in args.rounds]
    runs += [("auto", 3, v) for v in args.smoothness if v != "0"]
    for mode, it, smooth in runs:
        t = time.perf_counter()
        out = fit_normals(lt, sv, iterations=it, cluster_normals=mode, normal_smoothness=smooth)
        chain = ", ".join(f"{k} {v:.4f}" for k, v in out.rms.items())
        used = out.parameters.get("normal_fit_clustering", {}).get("normals", "mesh")
        coupled = ""
        if smooth != "0":
            coupled = f", coupled {smooth} ({out.parameters['normal_coupling']['smoothness']:g})"
        print(
            f"  ours, clustering {mode:<9} -> {used:<9} {it} round(s){coupled} "
            f"({time.perf_counter() - t:.1f} s): {err(out.normals)}; {chain}"
        )


if __name__ == "__main__":
    main()
