"""Principal function analysis alone: CPU and wall seconds per cluster (issue 18).

Clusters the DiLiGenT cat (every ``--step``-th pixel, 3 materials, as
``benchmarks/profile_stages.py`` does) and runs ``projection._pfa`` on each cluster's
lumitexels from its initial basis (4 basis BRDFs, ``--iterations`` LM iterations, at most
20 000 lumitexels per cluster as ``project`` does), printing per cluster: lumitexels,
samples, CPU seconds (``time.process_time``: all threads), wall seconds, iterations,
accepted steps and the final objective; and the same seconds over one vectorized numpy
pass over the cluster's samples measured in the same run (``profile_stages.numpy_pass``).
CPU seconds are the figure to compare between trees on a loaded machine (run the old
tree with ``PYTHONPATH=<old tree>/src``, interleaved with the new); the objectives show
whether two trees take the same steps.  Skips with a message when ../shared is absent.

Run:  .venv/bin/python benchmarks/pfa_throughput.py [--step 4] [--iterations 30]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from profile_stages import CAT, cat_set, numpy_pass  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--step", type=int, default=4, help="every n-th pixel of the cat")
    ap.add_argument("--iterations", type=int, default=30)
    args = ap.parse_args()
    if not CAT.is_dir():
        print(f"DiLiGenT cat: {CAT} not found (../shared is absent); skipped")
        return
    from lumitexel.clustering import cluster
    from lumitexel.projection import SetOps, _pfa, _pfa_size, initial_bases

    lt, _ = cat_set(args.step)
    c = cluster(lt, 3)
    bases = initial_bases(lt, c, 4, 0.2, 6)
    labels = np.asarray(c.labels)
    _pfa(lt, np.flatnonzero(labels == 0)[:300], bases[0], 1.0, 2)  # JIT outside the timing
    print(f"DiLiGenT cat, every {args.step}th pixel: {lt.n_lumitexels} lumitexels, "
          f"{lt.n_samples} samples; load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    print("| cluster | lumitexels | samples | CPU s | wall s | wall / numpy pass | "
          "iterations | accepted | objective |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    cpu_all = wall_all = 0.0
    for k, basis in enumerate(bases):
        idx = np.flatnonzero(labels == k)
        size = _pfa_size(lt.counts[idx], 20000, 0)
        if idx.size > size:
            idx = idx[SetOps(lt).select(idx, size, 0)]
        sub = lt.subset(idx)
        unit = numpy_pass(sub)
        t0, c0 = time.perf_counter(), time.process_time()
        _, hist, it = _pfa(lt, idx, basis, 1.0, args.iterations)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        cpu_all, wall_all = cpu_all + cpu, wall_all + wall
        obj = f"{hist[-1]:.10g}" if hist else "-"
        print(f"| {k} | {idx.size} | {sub.n_samples} | {cpu:.2f} | {wall:.2f} | "
              f"{wall / unit:.0f} | {it} | {len(hist)} | {obj} |")  # fmt: skip
    print(f"| all | | | {cpu_all:.2f} | {wall_all:.2f} | | | | |")
    print(f"load average (1 min) at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
