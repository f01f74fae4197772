"""The robust loss on multi-view captures (issue 16 §4): does it help where the mesh is known?

A multi-view capture finds cast shadows by shadow rays against its mesh (§5), but the
mesh is a scan: smoother than the object (fine bumps missing), so samples at the scan's
silhouettes and in its concave parts still see light the model cannot explain.  This
runs ``reconstruct`` on virtual-studio captures with the robust loss off and on
(``NormalOptions.robust``: Tukey, Cauchy; docs/robust-fitting.md) and prints, per
capture and setting, measured in the same run:

- the held-out relighting error: relative RMS and mean absolute error of the re-rendered
  held-out views (cameras and lights not in the capture) over the object's pixels, as
  the report computes it;
- the error chain's NF-RMS on the fitted samples, the fraction of samples left out, and
  the normal map's angular error against the true (bumpy) normals;
- the reconstruct seconds (the capture and every unchanged stage are reused between
  settings, so this is the cost of the stages the setting reruns).

Captures: ``bumpy`` (the demo's object and capture settings, ``lumitexel demo``) and
``bust`` (a surface of revolution with a concave neck and under-chin).

Run:  .venv/bin/python benchmarks/robust_multiview.py [--objects bumpy bust]
      [--robust off tukey cauchy] [--rounds 2] [--out /tmp/robust-mv]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from lumitexel.demo import normal_errors
from lumitexel.model import Model
from lumitexel.options import ReconstructConfig
from lumitexel.pipeline import reconstruct
from lumitexel.studio import builtin_scene, bump_normals, studio_capture, write_truth


def capture(out: Path, name: str, seed: int):
    cap = out / f"capture-{name}"
    if not (cap / "capture.json").is_file():
        scene = builtin_scene(name, 3)
        studio_capture(cap, scene, n_views=24, width=320, height=240, focal=1.15 * 320,
                       noise=0.01, heldout=4, seed=seed, lights="varied")  # fmt: skip
        write_truth(cap, scene)
    return cap


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--objects", nargs="*", default=["bumpy", "bust"])
    ap.add_argument("--robust", nargs="*", default=["off", "tukey", "cauchy"])
    ap.add_argument("--out", type=Path, default=Path("/tmp/robust-mv"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=2, help="robust_rounds of the robust fit")
    args = ap.parse_args()
    rows = []
    for name in args.objects:
        cap = capture(args.out, name, args.seed)
        for robust in args.robust:
            work = args.out / f"work-{name}"
            cfg = ReconstructConfig(materials=3, texture_size=512, weighting="relative",
                                    seed=args.seed, heldout=False, robust=robust,
                                    robust_rounds=args.rounds)  # fmt: skip
            t = time.perf_counter()
            s = reconstruct(cap, work, cfg)
            dt = time.perf_counter() - t
            nerr = (
                normal_errors(Model.load(work / "model"), bump_normals) if name == "bumpy" else None
            )
            left = (s.get("robust") or {}).get("left_out")
            rows.append((name, robust, s["heldout_rms_mean"], s["heldout_mae_mean"],
                         s["error_chain"].get("NF", float("nan")), left, nerr, dt))  # fmt: skip
            r = rows[-1]
            print(f"{name:6s} {robust:7s} held-out rel. RMS {100 * r[2]:6.2f} %  MAE "
                  f"{100 * r[3]:6.2f} %  NF-RMS {r[4]:.5f}  left out "
                  + (f"{100 * left:5.2f} %" if isinstance(left, float) else f"{left!s:>7s}")
                  + (f"  normals {nerr['fitted_mean']:.2f} / {nerr['fitted_median']:.2f} deg"
                     if nerr else "")
                  + f"  {dt:6.1f} s", flush=True)  # fmt: skip
    print("\nheld-out relative RMS against robust off, same run:")
    for name in args.objects:
        base = {r[1]: r for r in rows if r[0] == name}
        if "off" in base:
            for k, r in base.items():
                rms, mae = r[2] / base["off"][2], r[3] / base["off"][3]
                print(f"  {name:6s} {k:7s} {rms:.3f}x  (MAE {mae:.3f}x)")


if __name__ == "__main__":
    main()
