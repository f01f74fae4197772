"""Spatially varying synthetic object: the error chain of Table II and held-out accuracy.

Four materials (distinct colours, N = 25 ... 120) on a spherical cap; within each
material rho_d and N drift by up to +-25 % along smooth waves, a smooth transition
blends the first two materials, a dusty patch mixes in a nearly diffuse grey; ~11
samples per lumitexel, up to 5 % multiplicative noise (``lumitexel.synthetic.
varying_lumitexels``).

Reported: 1/C/P/F-RMS over the measured samples (Table II), and how close the
per-lumitexel BRDFs come to the true ones: RMS of ``f u_z`` over 64 held-out
(light, view) pairs per lumitexel (8 fixed local directions with cos >= 0.2, all pairs),
absolute and relative to the RMS of the true values.  Baselines in the same run: the
per-cluster BRDFs alone (what clustering gives) and projection without PFA.

Run:  .venv/bin/python benchmarks/svbrdf_synthetic.py [--lumitexels 6000] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from lumitexel.clustering import cluster
from lumitexel.projection import SVBRDF, project
from lumitexel.synthetic import heldout_directions, varying_lumitexels


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lumitexels", type=int, default=6000)
    ap.add_argument("--materials", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    warm = varying_lumitexels(n_lumitexels=400, seed=99)
    project(warm.lumitexels, cluster(warm.lumitexels, 2), 4)  # load compiled kernels

    vs = varying_lumitexels(n_lumitexels=args.lumitexels, materials=args.materials, seed=args.seed)
    lt = vs.lumitexels
    ho = heldout_directions(lt)
    ho.reflectance = vs.true_reflectance(ho).astype(np.float32)
    scale = math.sqrt(np.mean(ho.reflectance.astype(np.float64) ** 2))
    print(
        f"{lt.n_lumitexels} lumitexels, {lt.n_samples} samples "
        f"({lt.n_samples / lt.n_lumitexels:.1f} each); held-out: {ho.n_samples} values, "
        f"RMS of the true f u_z {scale:.4f}"
    )
    t = time.perf_counter()
    c = cluster(lt, args.materials, seed=args.seed)
    t_cluster = time.perf_counter() - t
    c_only = SVBRDF(c.labels, [[b] for b in c.brdfs], np.ones((lt.n_lumitexels, 1), np.float32))
    h_c = c_only.rms_error(ho)
    print(f"clustering: {c.n_clusters} clusters in {t_cluster:.2f} s; "
          f"held-out RMS of the cluster BRDFs {h_c:.4f} ({h_c / scale:.1%})")  # fmt: skip
    print(f"{'m':>2} {'PFA':>4} {'1-RMS':>8} {'C-RMS':>8} {'P-RMS':>8} {'F-RMS':>8} "
          f"{'held-out':>9} {'rel.':>6} {'fallbacks':>9} {'time s':>7}")  # fmt: skip
    for m in (4, 6):
        for pfa in (False, True):
            t = time.perf_counter()
            sv = project(lt, c, basis_size=m, pfa=pfa, seed=args.seed)
            dt = time.perf_counter() - t
            r = sv.rms
            h = sv.rms_error(ho)
            nfb = sv.fallback["few_samples"] + sv.fallback["rank_deficient"]
            print(
                f"{m:>2} {'yes' if pfa else 'no':>4} {r['1']:8.4f} {r['C']:8.4f} {r['P']:8.4f} "
                f"{r.get('F', float('nan')):8.4f} {h:9.4f} {h / scale:6.1%} {nfb:>9d} {dt:7.2f}"
            )


if __name__ == "__main__":
    main()
