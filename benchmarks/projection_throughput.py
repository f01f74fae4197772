"""Projection throughput: lumitexels per second for basis sizes m = 4 and 6.

Lumitexels with ~6 samples each (uniform 4..8) are projected into an m-BRDF basis by
the numba kernel (basis evaluation, normal equations, Lawson–Hanson NNLS).  Baseline
measured in the same run: building each lumitexel's stacked system with vectorized
numpy and calling ``scipy.optimize.nnls`` per lumitexel (on a subset, extrapolated
per lumitexel), and the maximum weight difference between the two over the lumitexels
the kernel solved (the rest take the documented fallback: fewer samples than basis
BRDFs, or a rank-deficient system; their share is printed).

Run:  .venv/bin/python benchmarks/projection_throughput.py [--lumitexels 1000000]
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
from scipy.optimize import nnls

from lumitexel import Lafortune
from lumitexel.projection import project_weights
from lumitexel.synthetic import synthetic_lumitexels


def basis_of(m):
    rng = np.random.default_rng(m)
    return [
        Lafortune.modified_phong(rng.uniform(0.05, 0.5, 3), [rng.uniform(5, 80)]) for _ in range(m)
    ]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lumitexels", type=int, default=1_000_000)
    ap.add_argument("--scipy-lumitexels", type=int, default=5000)
    args = ap.parse_args()
    syn = synthetic_lumitexels(
        basis_of(4)[:2], n_lumitexels=args.lumitexels, samples=(4, 8), noise=0.05, seed=1
    )
    lt = syn.lumitexels
    print(
        f"numba threads: {numba.get_num_threads()}; {lt.n_lumitexels} lumitexels, "
        f"{lt.n_samples / lt.n_lumitexels:.2f} samples each"
    )
    print(f"{'m':>3} {'kernel s':>9} {'M lumitexels/s':>15} {'scipy us/lumitexel':>19} "
          f"{'speed-up':>9} {'max |dw|':>9} {'fallbacks':>10}")  # fmt: skip
    for m in (4, 6):
        basis = basis_of(m)
        project_weights(lt.subset(np.arange(1000)), basis)  # compile / load cache
        best = np.inf
        for _ in range(3):
            t = time.perf_counter()
            w, _, status = project_weights(lt, basis)
            best = min(best, time.perf_counter() - t)
        # baseline: scipy per lumitexel on the first lumitexels
        k = min(args.scipy_lumitexels, lt.n_lumitexels)
        sub = lt.subset(np.arange(k))
        t = time.perf_counter()
        nrm = np.repeat(sub.normal, sub.counts, axis=0)
        cols = np.stack([b.predict(sub.light, sub.view, nrm) for b in basis], axis=-1)
        ref = np.empty((k, m))
        for i in range(k):
            a, b = sub.offsets[i], sub.offsets[i + 1]
            ref[i] = nnls(cols[a:b].reshape(-1, m), sub.reflectance[a:b].ravel())[0]
        t_scipy = (time.perf_counter() - t) / k
        rate = lt.n_lumitexels / best
        solved = status[:k] == 0  # fallbacks (too few samples, rank deficient) differ by design
        print(
            f"{m:>3} {best:>9.3f} {rate / 1e6:>15.2f} {t_scipy * 1e6:>19.1f} "
            f"{t_scipy * rate:>9.0f} {np.max(np.abs(w[:k][solved] - ref[solved])):>9.1e} "
            f"{np.mean(status != 0):>10.1%}"
        )


if __name__ == "__main__":
    main()
