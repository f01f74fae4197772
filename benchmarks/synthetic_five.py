"""The paper's synthetic experiment (§11): five materials, same colour, different lobes.

Five modified-Phong Lafortune BRDFs with rho_d = (0.15, 0.3, 0.1) and
N = 36.2 ... 60.2, ~46 000 samples (~11 per lumitexel) on a spherical cap, random
light directions (one per lumitexel near the mirror direction, see
``lumitexel.synthetic``), five view directions, up to 5 % multiplicative noise.

Reported per sample weighting (uniform least squares, the paper's; and the
heteroscedastic "relative" weighting), measured in the same run:
  - clusters found and the fraction of lumitexels labelled with their true material,
    next to the fraction the *true* BRDFs would label correctly (the data's limit);
  - per material the relative error of rho_d (max over channels) and N (mean of the
    three channel fits), with the 1-sigma relative uncertainty from the covariance;
  - 1-RMS (one average BRDF) and C-RMS (per-cluster BRDFs) as in Table II;
  - the time of the clustering (after a warm-up run that loads the compiled kernels).

Run:  .venv/bin/python benchmarks/synthetic_five.py [--seeds 3] [--noise 0.05]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import linear_sum_assignment

from lumitexel.clustering import cluster
from lumitexel.fitting import fit_brdf, lumitexel_errors, rms_error
from lumitexel.synthetic import paper_five_materials


def evaluate(syn, result):
    k = len(syn.brdfs)
    conf = np.zeros((result.n_clusters, k), dtype=int)
    np.add.at(conf, (result.labels, syn.labels), 1)
    rows, cols = linear_sum_assignment(-conf)
    correct = conf[rows, cols].sum() / syn.labels.size
    per = []
    for r, c in sorted(zip(rows, cols, strict=True), key=lambda rc: rc[1]):
        fit, true = result.brdfs[r], syn.brdfs[c]
        sd = np.sqrt(np.diag(result.covariances[r])).reshape(3, -1)
        rho_err = np.max(np.abs(fit.rho_d / true.rho_d - 1))
        n_err = abs(fit.n.mean() / true.n.mean() - 1)
        per.append(
            {
                "N_true": true.n.mean(),
                "rho_err": rho_err,
                "rho_sigma": np.max(sd[:, 0] / true.rho_d),
                "N_err": n_err,
                "N_sigma": np.sqrt(np.mean(sd[:, 3] ** 2)) / np.sqrt(3) / true.n.mean(),
                "N_channels": fit.n[0].copy(),
            }
        )
    return correct, per


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=1, help="number of data sets (seeds 0..)")
    ap.add_argument("--noise", type=float, default=0.05)
    ap.add_argument("--lumitexels", type=int, default=4200)
    args = ap.parse_args()

    warm = paper_five_materials(seed=99, n_lumitexels=300)
    cluster(warm.lumitexels, 2, weighting="relative")  # load / compile kernels

    summary = {}
    for seed in range(args.seeds):
        syn = paper_five_materials(seed=seed, noise=args.noise, n_lumitexels=args.lumitexels)
        lt = syn.lumitexels
        oracle = np.mean(np.argmin(lumitexel_errors(lt, syn.brdfs), axis=1) == syn.labels)
        one = fit_brdf(lt)
        print(
            f"\nseed {seed}: {lt.n_lumitexels} lumitexels, {lt.n_samples} samples "
            f"({lt.n_samples / lt.n_lumitexels:.1f} per lumitexel), noise <= {args.noise:.0%}"
        )
        print(f"  1-RMS (single average BRDF): {rms_error(lt, one.brdf):.5f}")
        print(f"  labels the true BRDFs get right (data limit): {oracle:.2%}")
        for weighting in ("uniform", "relative"):
            t0 = time.perf_counter()
            res = cluster(lt, 5, seed=seed, weighting=weighting)
            dt = time.perf_counter() - t0
            correct, per = evaluate(syn, res)
            c_rms = rms_error(lt, res.brdfs, res.labels)
            print(
                f"  [{weighting:>8}] {res.n_clusters} clusters, {correct:.2%} correct labels, "
                f"C-RMS {c_rms:.5f}, {dt:.2f} s"
            )
            head = ("N true", "rho_d err", "(1 sigma)", "N err", "(1 sigma)")
            print("    {:>7} {:>10} {:>10} {:>9} {:>10}   N per channel".format(*head))
            for m in per:
                print(
                    f"    {m['N_true']:7.1f} {m['rho_err']:10.4%} {m['rho_sigma']:10.4%} "
                    f"{m['N_err']:9.4%} {m['N_sigma']:10.4%}   "
                    + " ".join(f"{x:.3f}" for x in m["N_channels"])
                )
            s = summary.setdefault(weighting, {"correct": [], "rho": [], "N": [], "time": []})
            s["correct"].append(correct)
            s["rho"].append(max(m["rho_err"] for m in per))
            s["N"].append(max(m["N_err"] for m in per))
            s["time"].append(dt)
    print(f"\nover {args.seeds} data set(s): worst material per set, then mean over sets")
    for weighting, s in summary.items():
        print(
            f"  [{weighting:>8}] correct labels {np.mean(s['correct']):.2%} "
            f"(min {np.min(s['correct']):.2%}), max rho_d error {np.mean(s['rho']):.3%}, "
            f"max N error {np.mean(s['N']):.3%}, time {np.mean(s['time']):.2f} s"
        )


if __name__ == "__main__":
    main()
