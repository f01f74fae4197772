"""How much of the held-out-light error on psmImages is per-pixel colour (issue 15).

The model of the paper blends a cluster's basis BRDFs with one non-negative weight per
basis BRDF: a lumitexel's colour is a blend of its cluster's basis colours, not free per
channel.  Least-squares Lambertian photometric stereo (``lumitexel.baselines.woodham``)
fits a free RGB albedo per pixel.  This measures what that freedom is worth on held-out
lights by constraining the Lambertian fit's albedo, measured in the same run on the same
split (two of twelve lights held out, ``lumitexel.validation.split_samples``, as
``benchmarks/psm_heldout.py``):

- ``per-channel``: Woodham's fit as it is (the baseline of ``psm_heldout.py``);
- ``k chroma``: each pixel's albedo replaced by its sum times the nearest of ``k``
  chromaticities (k-means on ``albedo / sum(albedo)``, seeded): a per-pixel scalar times
  one of ``k`` material colours, the colour freedom of a ``k``-material model whose
  basis BRDFs share a colour;
- ``1 chroma``: one global chromaticity.

Printed: the held-out relative RMS of each.  Where ``k chroma`` is well above
``per-channel`` the object's colour varies within its materials, and a model without a
per-pixel colour cannot match Lambertian photometric stereo there.

Run:  .venv/bin/python benchmarks/psm_chroma.py [--objects cat gray horse rock]
      [--seeds 0 1 2] [--stride 2] [--k 3]
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from psm_heldout import FRACTION, MATERIALS, ROOT, load
from scipy.cluster.vq import kmeans2

from lumitexel.baselines import woodham
from lumitexel.validation import split_samples


def heldout_rms(split, normals, albedo) -> float:
    val = split.validation
    rows = split.validation_in_train[val.sample_lumitexel()]
    shade = np.maximum(np.einsum("ij,ij->i", val.light.astype(np.float64), normals[rows]), 0.0)
    obs = val.reflectance.astype(np.float64)
    pred = albedo[rows] * shade[:, None]
    return math.sqrt(float(np.sum((pred - obs) ** 2)) / float(np.sum(obs**2)))


def chroma_albedo(albedo, k: int, seed: int = 0):
    """Each row's sum times the nearest of ``k`` k-means chromaticities (``k = 1``: the
    albedo-weighted mean chromaticity)."""
    total = albedo.sum(axis=1, keepdims=True)
    if k == 1:
        return total * (albedo.sum(axis=0) / max(float(total.sum()), 1e-300))
    chroma = albedo / np.maximum(total, 1e-12)
    cent, lab = kmeans2(chroma, k, seed=seed, minit="++")
    return total * cent[lab]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--objects", nargs="*", default=list(MATERIALS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--k", type=int, default=3, help="chromaticities of the middle column")
    args = ap.parse_args()
    if not (ROOT / "lights.txt").is_file():
        raise SystemExit(f"{ROOT}: psmImages not found (../shared is absent)")
    print(f"| object | seed | per-channel | {args.k} chroma | 1 chroma |")
    print("|---|---|---|---|---|")
    for obj in args.objects:
        lt = load(obj, args.stride)
        for seed in args.seeds:
            split = split_samples(lt, FRACTION, seed)
            normals, albedo, _ = woodham(split.train)
            row = [heldout_rms(split, normals, a) for a in
                   (albedo, chroma_albedo(albedo, args.k), chroma_albedo(albedo, 1))]  # fmt: skip
            print(f"| {obj} | {seed} | " + " | ".join(f"{x:.2%}" for x in row) + " |", flush=True)


if __name__ == "__main__":
    main()
