"""The PFA's Gauss–Newton step, fixed weights against variable projection (Kaufman), by
held-out error (issue 18, round 4).

For every ``STEP:ITERATIONS`` of ``--runs`` (default ``fixed:30 kaufman:12``), one after
the other in this process, with ``pfa_step`` and ``pfa_iterations`` set as the library's
defaults for the run (so every projection of the pipeline, the normal rounds' included,
uses them):

- ``--demo DIR``: ``lumitexel demo`` in ``DIR`` (the capture is rendered once and reused;
  the stages from the projection on re-run): held-out relighting relative RMS and mean
  absolute error, the normal map's error against the true normals, the error chain, and
  the wall / CPU seconds of the run;
- ``--cat``: DiLiGenT cat, every ``--stride``-th row and column (``benchmarks/diligent.py``'s
  ``run_object``: cluster, project, fit_normals with the library defaults), the normal
  error against ``Normal_gt.mat`` and, unless ``--no-heldout``, the relative RMS on 12
  held-out lights of a second fit without them; the fit's wall / CPU seconds.

Run:  .venv/bin/python benchmarks/pfa_step_accuracy.py --demo /tmp/pfa-demo --cat
      [--stride 4] [--runs fixed:30 kaufman:12] [--no-heldout]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


@contextmanager
def pfa_defaults(step, iterations):
    """``ProjectOptions``' defaults of ``pfa_step`` and ``pfa_iterations`` set for a run
    (the dataclass fields' defaults, which ``Options._build`` reads, and ``__init__``'s)."""
    from lumitexel.options import ProjectOptions

    fields = {f.name: f for f in dataclasses.fields(ProjectOptions)}
    names = list(fields)
    new = {"pfa_step": step, "pfa_iterations": iterations}
    old = {k: fields[k].default for k in new}
    init_defaults = ProjectOptions.__init__.__defaults__

    def apply(values):
        for k, v in values.items():
            fields[k].default = v
        d = list(ProjectOptions.__init__.__defaults__)
        for k, v in values.items():
            d[len(d) - len(names) + names.index(k)] = v
        ProjectOptions.__init__.__defaults__ = tuple(d)

    apply(new)
    try:
        yield
    finally:
        apply(old)
        ProjectOptions.__init__.__defaults__ = init_defaults


def demo_run(out):
    from lumitexel.demo import run_demo

    summary, _ = run_demo(out)
    ne = summary["normal_error_deg"]
    return {"held-out RMS": summary["heldout_rms_mean"],
            "held-out MAE": summary.get("heldout_mae_mean"),
            "normals mean": ne["fitted_mean"], "normals median": ne["fitted_median"],
            "rms": summary.get("rms")}  # fmt: skip


def cat_run(args):
    import diligent

    ns = argparse.Namespace(stride=args.stride, materials=3, robust="auto", min_code=0.0,
                            shadows=False, no_heldout=args.no_heldout)  # fmt: skip
    from lumitexel.options import NormalOptions

    ns.no = NormalOptions()
    r = diligent.run_object(diligent.ROOT / "catPNG", ns)
    out = {"pixels": r["pixels"], "normals mean": float(r["ours"].mean()),
           "normals median": float(np.median(r["ours"])), "fit s": r["t_fit"]}  # fmt: skip
    if "held_ours" in r:
        out["held-out RMS"] = r["held_ours"]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", nargs="*", default=["fixed:30", "kaufman:12"])
    ap.add_argument("--demo", help="demo work directory (omit: no demo)")
    ap.add_argument("--cat", action="store_true")
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--no-heldout", action="store_true")
    args = ap.parse_args()
    runs = [(r.split(":")[0], int(r.split(":")[1])) for r in args.runs]
    rows = []
    for what in (["demo"] if args.demo else []) + (["cat"] if args.cat else []):
        for step, iters in runs:
            load0 = os.getloadavg()[0]
            t0, c0 = time.perf_counter(), time.process_time()
            with pfa_defaults(step, iters):
                res = demo_run(args.demo) if what == "demo" else cat_run(args)
            res["wall s"] = time.perf_counter() - t0
            res["CPU s"] = time.process_time() - c0
            res["load"] = f"{load0:.1f}-{os.getloadavg()[0]:.1f}"
            rows.append((what, f"{step}:{iters}", res))
            print(what, f"{step}:{iters}", res, flush=True)
    print()
    keys = ["held-out RMS", "held-out MAE", "normals mean", "normals median", "wall s",
            "CPU s", "load"]  # fmt: skip
    print("| set | step:iterations | " + " | ".join(keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for what, run, res in rows:
        cells = []
        for k in keys:
            v = res.get(k)
            cells.append("" if v is None else f"{v:.4%}" if "held" in k
                         else f"{v:.3f}" if isinstance(v, float) else str(v))  # fmt: skip
        print(f"| {what} | {run} | " + " | ".join(cells) + " |")
    for what, run, res in rows:
        if res.get("rms"):
            print(what, run, "error chain", res["rms"])


if __name__ == "__main__":
    main()
