"""Principal function analysis alone: CPU and wall seconds per cluster, fixed-weight vs
variable-projection (Kaufman) Gauss–Newton step (issue 18, rounds 3-4).

Clusters the DiLiGenT cat (every ``--step``-th pixel, 3 materials, as
``benchmarks/profile_stages.py`` does; ``--synthetic N``: N lumitexels of the paper's five
materials instead, 5 materials) and runs ``projection._pfa`` on each cluster's
lumitexels from its initial basis (4 basis BRDFs, at most 20 000 lumitexels per cluster as
``project`` does), once per step and iteration count of ``--runs`` (``STEP:ITERATIONS``,
default ``fixed:30 kaufman:30 kaufman:10``), interleaved cluster by cluster, printing per
cluster and run: CPU seconds (``time.process_time``: all threads), wall seconds,
iterations, accepted steps and the final objective; then, per cluster, the objective of
each run after 5 / 8 / 10 / 12 / 15 / 20 / 30 iterations and the first iteration at which
a run reaches the first run's final objective (a run's iterates do not depend on its
iteration limit, so a long run's prefix is a shorter run).  CPU seconds are the figure to
compare on a loaded machine.  Skips the cat with a message when ../shared is absent.

Run:  .venv/bin/python benchmarks/pfa_throughput.py [--step 4] [--runs fixed:30 kaufman:10]
      [--synthetic 150000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from profile_stages import CAT, cat_set, numpy_pass, synthetic_set  # noqa: E402

MARKS = (5, 8, 10, 12, 15, 20, 30)


def traced_pfa(lt, idx, basis, iterations, step):
    """``_pfa`` with the iteration of every accepted step recorded: ``(history, its
    iterations, iterations run)`` (trial scorings counted through ``project_weights``)."""
    import lumitexel.projection as pj

    calls = [0]
    inner_pw, inner_lm = pj.project_weights, pj.lm_solve

    def counting(*a, **k):
        calls[0] += 1
        return inner_pw(*a, **k)

    class Trace(list):
        def __init__(self):
            super().__init__()
            self.at = []

        def append(self, x):
            super().append(x)
            self.at.append(calls[0] - 1)  # the first call scores the start

    trace = Trace()

    def lm(prob, params, max_iter, ftol, xtol, history, reproject=None, **kw):
        return inner_lm(prob, params, max_iter, ftol, xtol, trace, reproject, **kw)

    pj.project_weights, pj.lm_solve = counting, lm
    try:
        _, hist, it = pj._pfa(lt, idx, basis, 1.0, iterations, step=step)
    finally:
        pj.project_weights, pj.lm_solve = inner_pw, inner_lm
    return list(trace), trace.at, it


def objective_at(hist, at, start, k):
    """Objective after ``k`` iterations (the last accepted step at or before ``k``)."""
    best = start
    for v, i in zip(hist, at, strict=True):
        if i <= k:
            best = v
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--step", type=int, default=4, help="every n-th pixel of the cat")
    ap.add_argument("--runs", nargs="*", default=["fixed:30", "kaufman:30", "kaufman:10"])
    ap.add_argument("--synthetic", type=int, default=0,
                    help="N synthetic lumitexels (5 materials) instead of the cat")  # fmt: skip
    args = ap.parse_args()
    runs = [(r.split(":")[0], int(r.split(":")[1])) for r in args.runs]
    from lumitexel.clustering import cluster
    from lumitexel.projection import SetOps, _pfa, _pfa_size, initial_bases, project_weights

    if args.synthetic:
        lt = synthetic_set(args.synthetic)
        what, materials = f"synthetic, {args.synthetic} lumitexels", 5
    else:
        if not CAT.is_dir():
            print(f"DiLiGenT cat: {CAT} not found (../shared is absent); skipped")
            return
        lt, _ = cat_set(args.step)
        what, materials = f"DiLiGenT cat, every {args.step}th pixel", 3
    c = cluster(lt, materials)
    bases = initial_bases(lt, c, 4, 0.2, 6)
    labels = np.asarray(c.labels)
    for step in sorted({s for s, _ in runs}):  # JIT outside the timing
        _pfa(lt, np.flatnonzero(labels == 0)[:300], bases[0], 1.0, 2, step=step)
    print(f"{what}: {lt.n_lumitexels} lumitexels, {lt.n_samples} samples; load average "
          f"{os.getloadavg()[0]:.2f}")  # fmt: skip
    print("| cluster | lumitexels | samples | step:iterations | CPU s | wall s | "
          "wall / numpy pass | iterations | accepted | objective |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    tot = {r: [0.0, 0.0] for r in runs}
    traces = []
    for k, basis in enumerate(bases):
        idx = np.flatnonzero(labels == k)
        size = _pfa_size(lt.counts[idx], 20000, 0)
        if idx.size > size:
            idx = idx[SetOps(lt).select(idx, size, 0)]
        sub = lt.subset(idx)
        unit = numpy_pass(sub)
        start = float(np.sum(project_weights(lt, basis, idx)[1]))
        per = []
        for r in runs:
            t0, c0 = time.perf_counter(), time.process_time()
            hist, at, it = traced_pfa(lt, idx, basis, r[1], r[0])
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            tot[r][0] += cpu
            tot[r][1] += wall
            per.append((hist, at))
            obj = f"{hist[-1]:.10g}" if hist else "-"
            print(f"| {k} | {idx.size} | {sub.n_samples} | {r[0]}:{r[1]} | {cpu:.2f} | "
                  f"{wall:.2f} | {wall / unit:.0f} | {it} | {len(hist)} | {obj} |")  # fmt: skip
        traces.append((start, per))
    for r in runs:
        print(f"| all | | | {r[0]}:{r[1]} | {tot[r][0]:.2f} | {tot[r][1]:.2f} | | | | |")
    print()
    print("objective after k iterations (start: the initial basis's projection); reached: "
          "first iteration at or below the first run's final objective")  # fmt: skip
    print("| cluster | step:iterations | start | " + " | ".join(f"k={m}" for m in MARKS)
          + " | reached |")  # fmt: skip
    print("|---|---|---|" + "---|" * (len(MARKS) + 1))
    for k, (start, per) in enumerate(traces):
        target = per[0][0][-1] if per[0][0] else start
        for r, (hist, at) in zip(runs, per, strict=True):
            vals = " | ".join(f"{objective_at(hist, at, start, m):.6g}" if m <= r[1] else ""
                              for m in MARKS)  # fmt: skip
            hit = next((i for v, i in zip(hist, at, strict=True) if v <= target), None)
            print(f"| {k} | {r[0]}:{r[1]} | {start:.6g} | {vals} | {hit if hit else '-'} |")
    print(f"load average (1 min) at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
