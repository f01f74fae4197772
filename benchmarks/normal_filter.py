"""The model's normal filter: the grid kernel against a scipy k-d tree, same points.

``lumitexel.geometry.filter_normals`` (the model stage's ``normal_filter``) replaces each
fitted normal's perturbation from its mesh normal by a Gaussian mean over the points
within ``3 sigma``.  It runs a numba kernel over a grid of cells at least ``3 sigma``
wide, the points sorted by cell.  Baseline, measured in the same run on the same points:
the version before it (2026-12-24), which gathered blocks of 8192 points' neighbours with
``scipy.spatial.cKDTree.sparse_distance_matrix`` and summed them with ``np.bincount``.
Printed per sigma (in point spacings): best-of-``--repeat`` seconds, tracemalloc's peak of
numpy memory, and the largest difference between the two results.

The points: ``--points`` on the unit sphere (a Fibonacci lattice, the spacing of the
demo's 135 k lumitexels on its unit sphere at the default), mesh normals radial, fitted
normals perturbed by 2 degrees of seeded noise.

Run:  .venv/bin/python benchmarks/normal_filter.py [--points 135000] [--sigmas 1 1.5 3]
"""

from __future__ import annotations

import argparse
import math
import time
import tracemalloc

import numpy as np
from scipy.spatial import cKDTree

from lumitexel.geometry import filter_normals, lumitexel_spacing, scatter_add, unit_rows


def kdtree_filter(points, frame_normal, normals, sigma, block=1 << 13):
    """The filter as it was before the grid kernel: blocks of points against a k-d tree."""
    n = np.asarray(normals, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    m = np.asarray(frame_normal, dtype=np.float64)
    p = n - np.einsum("ij,ij->i", n, m)[:, None] * m
    tree = cKDTree(pts)
    out = np.empty_like(n)
    k = n.shape[0]
    for a in range(0, k, block):
        b = min(a + block, k)
        pr = cKDTree(pts[a:b]).sparse_distance_matrix(tree, 3.0 * sigma, output_type="ndarray")
        i, j = pr["i"], pr["j"]
        keep = np.einsum("ij,ij->i", m[a + i], m[j]) >= 0.5
        i, j, d = i[keep], j[keep], pr["v"][keep]
        w = np.exp(-0.5 * (d / sigma) ** 2)
        acc = scatter_add(i, w[:, None] * p[j], b - a) / scatter_add(i, w, b - a)[:, None]
        mb = m[a:b]
        acc -= np.einsum("ij,ij->i", acc, mb)[:, None] * mb
        z = np.sqrt(np.maximum(1.0 - np.einsum("ij,ij->i", acc, acc), 0.0))
        out[a:b] = z[:, None] * mb + acc
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def sphere_points(k, seed):
    """``k`` Fibonacci-lattice points on the unit sphere, their radial normals and
    normals perturbed by 2 degrees of noise (seeded)."""
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    pts = np.c_[r * np.cos(phi), r * np.sin(phi), z]
    rng = np.random.default_rng(seed)
    return pts, pts.copy(), unit_rows(pts + math.radians(2.0) * rng.normal(size=(k, 3)))


def measure(fn, args, repeat):
    best = math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t)
    tracemalloc.start()
    fn(*args)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return out, best, peak


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--points", type=int, default=135_000)
    ap.add_argument("--sigmas", type=float, nargs="+", default=[1.0, 1.5, 3.0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    pts, mesh, fitted = sphere_points(args.points, args.seed)
    spacing = lumitexel_spacing(pts)
    filter_normals(pts[:100], mesh[:100], fitted[:100], spacing)  # compile outside the timing
    print(f"{args.points} points on the unit sphere, spacing {spacing:.3g}")
    print(
        "| sigma (spacings) | grid kernel s | k-d tree s | speed-up | grid MiB | k-d tree MiB "
        "| max difference |"
    )
    print("|---|---|---|---|---|---|---|")
    for s in args.sigmas:
        sig = s * spacing
        ours, t_ours, m_ours = measure(filter_normals, (pts, mesh, fitted, sig), args.repeat)
        base, t_base, m_base = measure(kdtree_filter, (pts, mesh, fitted, sig), args.repeat)
        diff = float(np.abs(ours - base).max())
        print(f"| {s:g} | {t_ours:.3f} | {t_base:.3f} | {t_base / t_ours:.1f}x "
              f"| {m_ours / 2**20:.0f} | {m_base / 2**20:.0f} | {diff:.1e} |")  # fmt: skip


if __name__ == "__main__":
    main()
