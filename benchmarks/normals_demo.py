"""Coupled normals on the ``lumitexel demo`` capture (issue 15): held-out relighting error
and normal-map error against the truth, independent fits beside coupled ones.

Runs the demo (24 views of the bumpy sphere, 3 materials, ~4.3 samples per lumitexel) once
per ``--smoothness`` value in the same directory: the capture and every stage before the
normal fit are made once and reused, the normal fit, model and report run again with
``normal_smoothness`` set (``0``: the independent per-lumitexel fits of before, always
run first).  Printed per value: the relative RMS and mean absolute error of the
re-rendered true held-out views (the demo's own measure), the normal map's mean / median
angle to the true normals, the NF-RMS and the time of the normal stage.

Run:  .venv/bin/python benchmarks/normals_demo.py [-o /tmp/normals-demo] [--quick]
      [--smoothness 0.03 0.1]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from lumitexel.demo import run_demo


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("-o", "--output", default="/tmp/normals-demo")
    ap.add_argument("--quick", action="store_true", help="the demo's quick capture")
    ap.add_argument("--smoothness", nargs="+", default=["0.03"],
                    help="normal_smoothness values measured after 0 (numbers or auto)")  # fmt: skip
    ap.add_argument("--prior", type=float, default=0.0, help="normal_prior of the coupled runs")
    args = ap.parse_args()
    values = ["0"] + [v for v in args.smoothness if v != "0"]
    rows = []
    for v in values:
        t = time.perf_counter()
        over = {"normal_smoothness": v, "normal_prior": 0.0 if v == "0" else args.prior}
        summary, _ = run_demo(args.output, quick=args.quick, overrides=over)
        work = Path(args.output) / "work"
        log = json.loads((work / "normals" / "svbrdf.json").read_text())["parameters"]
        ne = summary["normal_error_deg"]
        rows.append((v, summary["heldout_rms_mean"], summary["heldout_mae_mean"],
                     ne["fitted_mean"], ne["fitted_median"], summary["error_chain"]["NF"],
                     log.get("normal_coupling", {}),
                     summary["stages"]["normals"]["seconds"]))  # fmt: skip
        print(f"normal_smoothness {v}: done in {time.perf_counter() - t:.0f} s", flush=True)
    print(f"\n{'normal_smoothness':>18} {'held-out RMS':>13} {'MAE':>7} {'normals mean':>13} "
          f"{'median':>7} {'NF-RMS':>8} {'normal stage':>13}  coupling")  # fmt: skip
    for v, rms, mae, nm, nmed, nf, rec, sec in rows:
        used = f"smoothness {rec.get('smoothness', 0):g}, prior {rec.get('prior', 0):g}"
        print(f"{v:>18} {rms:13.2%} {mae:7.2%} {nm:12.2f}° {nmed:6.2f}° {nf:8.4f} {sec:11.1f} s"
              f"  {used}")  # fmt: skip


if __name__ == "__main__":
    main()
