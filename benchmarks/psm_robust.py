"""Real photographs, held-out lights: what the robust rounds change (issues 15 and 16).

The normal fit's robust rounds (``NormalOptions.robust``, Cauchy by default: each round
leaves out and down-weights the samples the current model explains worst, clusters,
projects and fits the normals again, docs/robust-fitting.md) lower the held-out error of
some psmImages splits and raise it on others.  Per object and split (two of the twelve
lights held out, ``lumitexel.validation.split_samples`` with fraction 2/12, as
``psm_heldout.py``; the fit starts from the Woodham normals of the training lights) this
fits the default chain once on the training lights and scores on the held-out lights,
as the ratio to least-squares Lambertian photometric stereo on the same training lights:

- ``plain``: the robust fit's first step, the plain fit (the held-out chain's ``NF0``);
- ``robust``: the robust fit (``NF``, without its per-lumitexel tint, so the two differ
  by the rounds alone);
- ``R bases + P normals``: the robust fit's basis BRDFs and labels under the plain fit's
  normals, the weights solved again (NNLS, Eq. 12) on every training sample;
- ``R bases, own normals``: the same under the robust fit's own normals (what the
  robust weights add over a plain NNLS on all samples);
- ``P bases + R normals``: the plain fit's bases under the robust fit's normals.

Also printed: the normal fit's outcome counts (lumitexels whose fitted normal passed the
Akaike test, ``fitted``, against ``kept``: the start normal) in the plain fit and in the
last robust round, and the angle of each fit's normals from the Woodham normals (median
/ 90th percentile, degrees).

Run:  .venv/bin/python benchmarks/psm_robust.py [--objects cat gray horse rock]
      [--seeds 0 1 2] [--stride 2]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from psm_heldout import FRACTION, MATERIALS, load

from lumitexel.baselines import woodham
from lumitexel.clustering import cluster
from lumitexel.normals import replace_normals
from lumitexel.options import ClusterOptions, NormalOptions, ProjectOptions
from lumitexel.projection import project, project_weights
from lumitexel.robust import fit_normals_robust, predict_samples
from lumitexel.validation import split_samples


def reweighted(train, sv, normals):
    """``sv``'s bases and labels under ``normals`` (n, 3), the weights solved again by
    NNLS on every sample of ``train``."""
    sub = replace_normals(train, normals)
    wt = sv.weights.copy()
    for c, basis in enumerate(sv.bases):
        mine = np.flatnonzero(sv.labels == c)
        if mine.size:
            wt[mine, : len(basis)] = project_weights(sub, basis, mine)[0]
    return replace(sv, weights=wt.astype(np.float32), normals=normals.astype(np.float32),
                   tint=None)  # fmt: skip


def angles(a, b) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def run_split(obj: str, seed: int, stride: int) -> dict:
    lt = load(obj, stride)
    split = split_samples(lt, FRACTION, seed)
    start = lt.normal.astype(np.float64).copy()
    start[split.train_lumitexels] = woodham(split.train)[0]
    split = split_samples(replace_normals(lt, start), FRACTION, seed)
    tr, va, rows = split.train, split.validation, split.validation_in_train
    t0 = time.perf_counter()
    clus = cluster(tr, options=ClusterOptions(materials=MATERIALS[obj]))
    sv = project(tr, clus, options=ProjectOptions())
    robust, info = fit_normals_robust(tr, sv, NormalOptions(tint="off"),
                                      clustering=clus.parameters)  # fmt: skip
    seconds = time.perf_counter() - t0
    plain = info["plain"]
    obs = va.reflectance.astype(np.float64)
    n_w, albedo, _ = woodham(tr)
    own = rows[va.sample_lumitexel()]
    shade = np.maximum(np.einsum("ij,ij->i", va.light.astype(np.float64), n_w[own]), 0.0)
    lam = float(np.sqrt(np.sum((albedo[own] * shade[:, None] - obs) ** 2)))

    def ratio(model) -> float:
        return float(np.sqrt(np.sum((predict_samples(va, model, rows) - obs) ** 2))) / lam

    n_p, n_r = plain.normals.astype(np.float64), robust.normals.astype(np.float64)
    return {
        "plain": ratio(plain),
        "robust": ratio(robust),
        "R bases + P normals": ratio(reweighted(tr, robust, n_p)),
        "R bases, own normals": ratio(reweighted(tr, robust, n_r)),
        "P bases + R normals": ratio(reweighted(tr, plain, n_r)),
        "fitted": (
            plain.parameters["normal_fit"]["fitted"],
            robust.parameters["normal_fit"]["fitted"],
        ),  # fmt: skip
        "kept": (plain.parameters["normal_fit"]["kept"], robust.parameters["normal_fit"]["kept"]),
        "angle": (angles(n_p, n_w), angles(n_r, n_w)),
        "left_out": info["left_out"],
        "seconds": seconds,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--objects", nargs="*", default=list(MATERIALS), choices=list(MATERIALS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--stride", type=int, default=2, help="use every n-th mask pixel")
    args = ap.parse_args()
    cols = ["plain", "robust", "R bases + P normals", "R bases, own normals",
            "P bases + R normals"]  # fmt: skip
    print("held-out relative RMS over Lambertian photometric stereo (same training lights)")
    print(
        "| object | seed | " + " | ".join(cols) + " | fitted / kept normals, plain -> "
        "robust | angle from Woodham, plain -> robust (median / p90) | left out | s |"
    )
    print("|" + "---|" * (len(cols) + 6))
    for obj in args.objects:
        for seed in args.seeds:
            r = run_split(obj, seed, args.stride)
            a_p, a_r = r["angle"]
            print(f"| {obj} | {seed} | " + " | ".join(f"{r[c]:.4f}" for c in cols)
                  + f" | {r['fitted'][0]} / {r['kept'][0]} -> {r['fitted'][1]} / {r['kept'][1]}"
                  f" | {np.median(a_p):.2f} / {np.percentile(a_p, 90):.2f} -> "
                  f"{np.median(a_r):.2f} / {np.percentile(a_r, 90):.2f} | "
                  f"{r['left_out']:.1%} | {r['seconds']:.0f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
