"""Normal-fitting throughput: per-lumitexel LM fits per second (§9).

Lumitexels with ~6 samples (uniform 4..8) rendered with normals tilted 5–20° from the
stored ones, a basis of m = 4 BRDFs with known weights; one pass of
``lumitexel.normals.normal_fit`` (start selection, LM over normal offset and weights,
safeguards).  Baseline in the same run: the same fits with ``scipy.optimize.least_squares``
per lumitexel (trust-region reflective with bounds on the weights, finite-difference
Jacobian) on a subset, extrapolated per lumitexel; and the angular errors of both.

Run:  .venv/bin/python benchmarks/normals_throughput.py [--lumitexels 200000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import math
import time

import numba
import numpy as np
from scipy.optimize import least_squares

from lumitexel import Lafortune, LumitexelSet
from lumitexel.brdf.lafortune import predict
from lumitexel.normals import normal_fit
from lumitexel.projection import SVBRDF
from lumitexel.synthetic import _unit, synthetic_lumitexels


def make(n, seed):
    rng = np.random.default_rng(seed)
    basis = [
        Lafortune.modified_phong([0.3, 0.1, 0.05], [8.0]),
        Lafortune.modified_phong([0.05, 0.25, 0.1], [20.0]),
        Lafortune.modified_phong([0.1, 0.1, 0.3], [40.0]),
        Lafortune.modified_phong([0.2, 0.2, 0.2], [3.0]),
    ]
    base = synthetic_lumitexels(basis[:1], n_lumitexels=n, samples=(4, 8), noise=0.0, seed=seed)
    lt = base.lumitexels
    mesh = lt.normal.astype(np.float64)
    tilt = np.radians(rng.uniform(5, 20, n))
    helper = _unit(np.cross(mesh, rng.normal(size=(n, 3))))
    true = np.cos(tilt)[:, None] * mesh + np.sin(tilt)[:, None] * helper
    w = rng.uniform(0.0, 1.0, (n, 4))
    w[:, 0] += 0.5
    owner = lt.sample_lumitexel()
    nt = true[owner]
    refl = sum(w[owner, k : k + 1] * b.predict(lt.light, lt.view, nt) for k, b in enumerate(basis))
    refl *= 1.0 + rng.uniform(-0.02, 0.02, refl.shape)
    # keep samples that see both normals
    lt = LumitexelSet(
        offsets=lt.offsets, position=lt.position, normal=mesh, light=lt.light, view=lt.view,
        reflectance=refl,
    )  # fmt: skip
    vis = (np.einsum("ij,ij->i", lt.light, nt) > 0) & (np.einsum("ij,ij->i", lt.view, nt) > 0)
    return lt, basis, w, true, vis


def scipy_fit(lt, basis, w0, i):
    a, b = lt.offsets[i], lt.offsets[i + 1]
    light, view, obs = lt.light[a:b], lt.view[a:b], lt.reflectance[a:b].astype(float)
    n0 = lt.normal[i].astype(float)
    t = _unit(np.cross(n0, [0.3, 0.5, 0.8]))
    bt = np.cross(n0, t)
    params = [x.to_params() for x in basis]

    def resid(x):
        n = _unit(n0 + x[0] * t + x[1] * bt)
        pred = sum(x[2 + k] * predict(p, light, view, n) for k, p in enumerate(params))
        return (pred - obs).ravel()

    x0 = np.concatenate([[0.0, 0.0], w0])
    lo = np.concatenate([[-1.0, -1.0], np.zeros(4)])
    res = least_squares(resid, x0, bounds=(lo, np.inf))
    return _unit(n0 + res.x[0] * t + res.x[1] * bt)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lumitexels", type=int, default=200_000)
    ap.add_argument("--scipy-lumitexels", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    lt, basis, w, true, _ = make(args.lumitexels, 1)
    labels = np.zeros(lt.n_lumitexels, dtype=np.int32)
    start_w = np.full((lt.n_lumitexels, 4), 0.5, np.float32)
    sv = SVBRDF(labels, [basis], start_w)
    small = lt.subset(np.arange(100))
    normal_fit(small, SVBRDF(labels[:100], [basis], start_w[:100]), max_angle=40.0)  # compile
    times = []
    for _ in range(args.repeat):  # shared machines are noisy: report the best and the median
        t0 = time.perf_counter()
        normals, _, status, _ = normal_fit(lt, sv, max_angle=40.0)
        times.append(time.perf_counter() - t0)
    dt = min(times)
    ang = np.degrees(np.arccos(np.clip(np.sum(normals * true, axis=1), -1, 1)))
    k = args.scipy_lumitexels
    t0 = time.perf_counter()
    ref = np.array([scipy_fit(lt, basis, start_w[i].astype(float), i) for i in range(k)])
    t_scipy = (time.perf_counter() - t0) / k
    ang_ref = np.degrees(np.arccos(np.clip(np.sum(ref * true[:k], axis=1), -1, 1)))
    start = np.degrees(np.arccos(np.clip(np.sum(lt.normal * true, axis=1), -1, 1)))
    print(
        f"numba threads {numba.get_num_threads()}; {lt.n_lumitexels} lumitexels, "
        f"{lt.n_samples / lt.n_lumitexels:.2f} samples each, m = 4, 2 % noise; "
        f"start error mean {start.mean():.2f} deg"
    )
    print(
        f"kernel: best of {len(times)} {dt:.3f} s = {lt.n_lumitexels / dt / 1e3:.0f} k fits/s "
        f"(median {lt.n_lumitexels / np.median(times) / 1e3:.0f} k/s); angular error "
        f"median {np.median(ang):.3f} deg, mean {ang.mean():.3f} deg "
        f"(first {k}: median {np.median(ang[:k]):.3f})"
    )
    print(
        f"scipy least_squares per lumitexel: {t_scipy * 1e3:.2f} ms "
        f"({1 / t_scipy:.0f} fits/s, kernel {t_scipy * lt.n_lumitexels / dt:.0f}x faster); "
        f"angular error median {np.median(ang_ref):.3f} deg, mean {ang_ref.mean():.3f} deg"
    )
    print(f"status counts (fitted, kept, few samples): {np.bincount(status, minlength=3)}")
    if math.isnan(ang.mean()):
        raise SystemExit("NaN normals")


if __name__ == "__main__":
    main()
