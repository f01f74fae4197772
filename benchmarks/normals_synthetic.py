"""Normal maps on synthetic glossy data with fine normal detail (§9, Table II's NF-RMS).

Three materials (distinct colours) on a spherical cap with +-10 % drift of rho_d and N;
the samples are rendered with true normals tilted 5–20° from the stored smooth
("scanned") normals along smooth waves; ~11 samples per lumitexel, up to 5 % noise.
Two regimes: broad glossy lobes (N = 4, 6, 10: no sample is free of the lobe, where
photometric stereo fails) and narrower lobes (N = 20, 40, 80).

Reported per regime, measured in the same run: mean / median angular error of (a) the
given normals, (b) Woodham, (c) Rushmeier (25 % brightest discarded), (d) ours after 1
and 3 rounds of normal fit -> cluster refit -> projection, with the materials clustered
under the mesh normals (the paper), under the Rushmeier normals, and "auto" (the
latter where its F-RMS is >= 25 % lower), and the error chain 1/C/P/F/NF-RMS, with the
time of the normal stage; then (e) the same as "auto, 3 rounds" with the spatially coupled
normals of every ``--smoothness`` value (``normal_smoothness``; ``auto``: chosen by held-out
samples, which needs image ids: the synthetic samples have none, so with ``auto`` every
sample gets a random one of 10, seeded, and the split holds out 2 of them).

and (f) the default ``lumitexel fit --normals`` (``robust.fit_normals_robust``: the fit
above, then the robust rounds; ``--no-robust`` leaves it out), and (g) with ``--oracle``
the same default fit given the clustering and projection that the *true* normals give
(the normals then fitted from the given ones as always): how far the fitted bases, not
the normal fit, hold the result off (docs/normals.md, "Narrow lobes").

Run:  .venv/bin/python benchmarks/normals_synthetic.py [--lumitexels 6000] [--seed 0]
      [--smoothness 0.03 auto] [--modes mesh rushmeier auto] [--rounds 1 3] [--no-robust]
      [--oracle]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lumitexel.baselines import rushmeier, woodham
from lumitexel.clustering import cluster
from lumitexel.normals import fit_normals, replace_normals
from lumitexel.options import NormalOptions
from lumitexel.projection import project
from lumitexel.robust import fit_normals_robust
from lumitexel.synthetic import varying_lumitexels

REGIMES = {
    "broad glossy (N = 4, 6, 10)": [
        ((0.30, 0.08, 0.05), 4.0),
        ((0.06, 0.20, 0.08), 6.0),
        ((0.08, 0.10, 0.30), 10.0),
    ],
    "narrower lobes (N = 20, 40, 80)": [
        ((0.45, 0.12, 0.08), 20.0),
        ((0.10, 0.30, 0.12), 40.0),
        ((0.12, 0.15, 0.45), 80.0),
    ],
}


def angles(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lumitexels", type=int, default=6000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--smoothness", nargs="*", default=["0.03"],
                    help="normal_smoothness of the coupled rows (auto, numbers)")  # fmt: skip
    ap.add_argument("--modes", nargs="+", default=["mesh", "rushmeier", "auto"],
                    choices=["mesh", "rushmeier", "auto"])  # fmt: skip
    ap.add_argument("--rounds", nargs="+", type=int, default=[1, 3])
    ap.add_argument("--no-robust", action="store_true",
                    help="leave out the row of the default fit (robust rounds)")  # fmt: skip
    ap.add_argument("--oracle", action="store_true",
                    help="also the default fit from the bases of the true normals")  # fmt: skip
    args = ap.parse_args()
    warm = varying_lumitexels(n_lumitexels=300, materials=2, bumps=(5, 20), seed=99)
    warm_sv = project(warm.lumitexels, cluster(warm.lumitexels, 2), 4)
    fit_normals(warm.lumitexels, warm_sv, iterations=1, cluster_normals="mesh")

    for name, mats in REGIMES.items():
        vs = varying_lumitexels(
            n_lumitexels=args.lumitexels, materials=3, base_materials=mats, drift=0.1,
            transition=0.0, dust=0.0, bumps=(5.0, 20.0), seed=args.seed,
        )  # fmt: skip
        lt, true = vs.lumitexels, vs.true_normals
        if "auto" in args.smoothness:  # validation needs image ids: a random one per sample
            rng = np.random.default_rng(args.seed)
            lt.image = rng.integers(0, 10, lt.n_samples).astype(np.int32)
        print(f"\n{name}: {lt.n_lumitexels} lumitexels, {lt.n_samples} samples")
        rows = [("given (mesh) normals", angles(lt.normal.astype(np.float64), true))]
        t = time.perf_counter()
        rows.append(("Woodham", angles(woodham(lt)[0], true)))
        rows.append(("Rushmeier (25 %)", angles(rushmeier(lt)[0], true)))
        t_base = time.perf_counter() - t
        cl = cluster(lt, 3, seed=args.seed)
        sv = project(lt, cl, basis_size=4)
        chains = {}
        runs = [(mode, it, "0") for mode in args.modes for it in args.rounds]
        runs += [("auto", 3, v) for v in args.smoothness if v != "0"]
        for mode, it, smooth in runs:
            t = time.perf_counter()
            out = fit_normals(lt, sv, iterations=it, cluster_normals=mode,
                              clustering=cl.parameters, normal_smoothness=smooth)  # fmt: skip
            dt = time.perf_counter() - t
            used = out.parameters.get("normal_fit_clustering", {}).get("normals", "mesh")
            label = f"ours, {mode}{'->' + used if mode == 'auto' else ''}, {it} rd"
            if smooth != "0":
                lam = out.parameters["normal_coupling"]["smoothness"]
                label += f", coupled {smooth}" + (f" ({lam:g})" if smooth == "auto" else "")
            rows.append((f"{label} ({dt:.1f} s)", angles(out.normals, true)))
            chains[label] = out.rms
        if not args.no_robust:  # what `fit --normals` runs: the robust rounds after the fit
            t = time.perf_counter()
            out, info = fit_normals_robust(lt, sv, clustering=cl.parameters)
            label = f"ours, fit --normals default (robust {info.get('robust', 'off')})"
            rows.append((f"{label} ({time.perf_counter() - t:.1f} s)", angles(out.normals, true)))
            chains[label] = out.rms
        if args.oracle:  # clustering and projection under the true normals, fit from given
            t = time.perf_counter()
            ltt = replace_normals(lt, true)
            clt = cluster(ltt, 3, seed=args.seed)
            out, _ = fit_normals_robust(lt, project(ltt, clt, basis_size=4),
                                        NormalOptions(cluster_normals="mesh"),
                                        clustering=clt.parameters)  # fmt: skip
            label = "ours, default fit, bases of the true normals"
            rows.append((f"{label} ({time.perf_counter() - t:.1f} s)", angles(out.normals, true)))
            chains[label] = out.rms
        print(f"  {'normals':<50} {'mean deg':>9} {'median':>8} {'p90':>8}")
        for label, a in rows:
            print(f"  {label:<50} {a.mean():9.2f} {np.median(a):8.2f} {np.percentile(a, 90):8.2f}")
        print(f"  (baselines together {t_base:.2f} s)")
        for label, r in chains.items():
            print(f"  error chain, {label}: " + ", ".join(f"{k} {v:.4f}" for k, v in r.items()))


if __name__ == "__main__":
    main()
