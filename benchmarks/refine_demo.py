"""Geometry refinement on the demo (issue 15): ``lumitexel demo`` without and with
``refine_rounds``, measured in the same run on the same captures.

For each seed the demo's capture is made once (the raw lab capture, calibrated by the
pipeline) and reconstructed with the demo's configuration, first without refinement (the
scan mesh as given, ``refine_rounds 0``) and then with each ``--rounds`` value (1: the
default since 2026-12-24).  Printed per run:
the relative RMS / mean absolute error of the re-rendered true held-out views (the
report's figures, views the fit never saw), the normal map's mean / median error against
the true bumps, the model mesh's faces, and the seconds of the reconstruction's stages (calibrate to
model, from their manifests).
``benchmarks/demo_heldout.py DIR/seedN`` then splits a run's held-out error further.

``--bust`` adds the studio bust (a concave neck and under-chin; the capture calibrated,
the demo's configuration): held-out figures and seconds.

Run:  .venv/bin/python benchmarks/refine_demo.py [--seeds 0 1 2] [--rounds 1 2]
      [--out /tmp/refine-demo] [--bust [--no-demo]] [--subdivisions K]
      [--set KEY=VALUE ...]   (configuration keys of the refined runs, e.g. robust=off)
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from _cli import parse_set


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--rounds", type=int, nargs="+", default=[1])
    ap.add_argument("--out", type=Path, default=Path("/tmp/refine-demo"))
    ap.add_argument("--quick", action="store_true", help="the demo's quick capture")
    ap.add_argument("--bust", action="store_true",
                    help="also the studio bust (concave neck and under-chin; calibrated "
                         "capture, the demo's configuration), one capture per seed")  # fmt: skip
    ap.add_argument("--no-demo", action="store_true", help="the bust alone (with --bust)")
    ap.add_argument("--subdivisions", type=int, default=-1,
                    help="refine_subdivisions of the refined runs (-1: auto)")  # fmt: skip
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a configuration key (public name, e.g. robust=off) for the refined "
                         "runs only; repeatable")  # fmt: skip
    args = ap.parse_args()
    args.extra = dict(parse_set(s) for s in args.set)
    from lumitexel.demo import run_demo
    from lumitexel.model import Model

    runs = [0] + [r for r in args.rounds if r > 0]
    rows = {r: [] for r in runs}
    print(f"load average at the start {os.getloadavg()[0]:.2f}")
    if not args.no_demo:
        print("| seed | refine_rounds | held-out rel. RMS | rel. MAE | normal map mean / "
              "median | faces | seconds |")  # fmt: skip
        print("|---|---|---|---|---|---|---|")
    for seed in [] if args.no_demo else args.seeds:
        out = args.out / f"seed{seed}"
        run_demo(out, quick=args.quick, seed=seed, overrides={"refine_rounds": 0})  # capture
        for r in runs:
            over = {"refine_rounds": r, "refine_subdivisions": args.subdivisions}
            if r > 0:
                over.update(args.extra)
            summary, _ = run_demo(out, quick=args.quick, seed=seed, overrides=over)
            # the stages' own seconds (the manifests'; r = 0 was run above and is reused)
            wall = sum(float(st.get("seconds", 0.0)) for st in summary["stages"].values())
            ne = summary["normal_error_deg"]
            faces = len(Model.load(out / "work" / "model").mesh.faces)
            fig = (summary["heldout_rms_mean"], summary["heldout_mae_mean"],
                   ne["fitted_mean"], ne["fitted_median"])  # fmt: skip
            rows[r].append(fig)
            print(f"| {seed} | {r} | {fig[0]:.2%} | {fig[1]:.2%} | {fig[2]:.3f} / {fig[3]:.3f}° "
                  f"| {faces} | {wall:.1f} |", flush=True)  # fmt: skip
    for r in runs if rows[0] else []:
        m = np.mean(rows[r], axis=0)
        print(f"| mean | {r} | {m[0]:.2%} | {m[1]:.2%} | {m[2]:.3f} / {m[3]:.3f}° | | |")
    if args.bust:
        bust(args, runs)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


def bust(args, runs):
    """The same comparison on the studio bust (no true normal map: held-out figures and
    seconds only)."""
    from lumitexel.options import ReconstructConfig
    from lumitexel.pipeline import reconstruct
    from lumitexel.studio import builtin_scene, studio_capture, write_truth

    print("\nstudio bust (24 views 320x240, 3 materials, calibrated capture)")
    print("| seed | refine_rounds | held-out rel. RMS | rel. MAE | seconds |")
    print("|---|---|---|---|---|")
    for seed in args.seeds:
        cap = args.out / f"bust{seed}" / "capture"
        if not (cap / "capture.json").is_file():
            scene = builtin_scene("bust", 3)
            studio_capture(cap, scene, n_views=24, width=320, height=240, focal=1.15 * 320,
                           noise=0.01, heldout=4, seed=seed, lights="varied")  # fmt: skip
            write_truth(cap, scene)
        for r in runs:
            cfg = ReconstructConfig(materials=3, texture_size=512, weighting="relative",
                                    seed=seed, heldout=False, refine_rounds=r,
                                    refine_subdivisions=args.subdivisions,
                                    **(args.extra if r > 0 else {}))  # fmt: skip
            s = reconstruct(cap, args.out / f"bust{seed}" / "work", cfg)
            secs = sum(float(st.get("seconds", 0.0)) for st in s["stages"].values())
            print(f"| {seed} | {r} | {s['heldout_rms_mean']:.2%} | {s['heldout_mae_mean']:.2%} "
                  f"| {secs:.1f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
