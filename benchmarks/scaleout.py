"""Scale-out on Dask (issue 21): 1 vs 2 workers for a batch and a chunked capture, and the
chunked path's memory under a memory budget smaller than the capture's lumitexels.

A. Batch: ``--captures`` studio spheres (``lumitexel synth sphere``), ``run_batch`` with
   1 and with 2 local worker processes: wall time, speed-up, the peak resident memory of
   the largest worker (child processes of this one, sampled every 0.25 s).
B. Chunked capture: one sphere reconstructed by ``lumitexel reconstruct`` in one process
   (the baseline) and with ``--scheduler`` of a LocalCluster of 1 and of 2 workers
   (``--block`` lumitexels per task), each in a fresh process: per stage the seconds and
   the peak resident memory of the client and of every worker, sampled every 0.25 s
   (psutil; ``client.run`` on the workers); outputs checked equal to the baseline
   (labels, weights, normals).
R. Resample memory: a larger sphere (``--big-*``) resampled in memory vs into the Zarr
   store, each in a fresh process: seconds and peak resident memory (``ru_maxrss``);
   its lumitexel data (40 bytes a sample + 36 a lumitexel) against ``--budget`` MiB.
C. Memory budget: that sphere reconstructed in one process and with ``--workers 1`` and
   ``--workers 2 --memory-budget``, each in a fresh process whose LocalCluster gives its
   workers Dask's memory limit from the budget (``scaleout.worker_memory_limit``): per
   stage the seconds and the peak resident memory of the client and of every worker
   process (its child processes, psutil, every 0.25 s) against the single-process run's,
   the workers' memory limit and restarts; the speed-up of 2 vs 1 workers.  The process
   of a ``--workers`` run also holds the LocalCluster's scheduler and nannies; a last run
   on a scheduler of this process (2 workers, the same memory limit) samples the client
   alone.

Before any part, one single-process ``reconstruct`` of the first small capture (not
timed) fills numba's on-disk cache (``cache=True``), so that no measured run compiles the
kernels (in a fresh checkout the first run would: tens of seconds).

The machine is shared (2 cores for 4 engineers): timings are noisy; the figures printed
are one run each, the baseline always measured in the same run.

Run:  .venv/bin/python benchmarks/scaleout.py [--captures 3] [--views 12] [--size 192 144]
          [--big-views 24] [--big-size 400 300] [--big-texture 256] [--budget 4]
          [--parts ABRC]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

from lumitexel.batch import run_batch
from lumitexel.cli import main as cli
from lumitexel.model import Model
from lumitexel.options import BatchOptions, ReconstructConfig
from lumitexel.projection import SVBRDF
from lumitexel.scaleout import open_client

STAGES = ("resample", "cluster", "project", "normals", "heldout", "model", "report")


def _rss_mib():
    return psutil.Process().memory_info().rss / 2**20


class Sampler:
    """Peak resident memory per stage of a ``reconstruct`` subprocess (``pid``; its stage
    read from the work directory's log) and of every worker of ``client`` or, with
    ``children``, of every worker process it started itself (``--workers``), every 0.25 s."""

    def __init__(self, pid, log: Path, client=None, children=False):
        self.proc, self.log, self.client = psutil.Process(pid), log, client
        self.children, self.workers = children, {}  # worker pid -> its number
        self.stage, self.peaks, self.stop, self.seen = "start", {}, False, 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop = True
        self.thread.join()

    def _note(self, who, mib):
        key = (self.stage, who)
        self.peaks[key] = max(self.peaks.get(key, 0.0), mib)

    def _stage(self):
        try:
            lines = self.log.read_text().splitlines()
        except FileNotFoundError:
            return
        for line in lines[self.seen :]:
            words = line.split()
            if len(words) >= 4 and words[3] == "running" and words[2].rstrip(":") in STAGES:
                self.stage = words[2].rstrip(":")
        self.seen = len(lines)

    def _run(self):
        while not self.stop:
            self._stage()
            try:
                self._note("client", self.proc.memory_info().rss / 2**20)
            except psutil.NoSuchProcess:
                pass
            if self.client is not None:
                try:
                    rss = self.client.run(_rss_mib)
                except Exception:  # a worker restarting: skip this sample
                    rss = {}
                for i, (_, mib) in enumerate(sorted(rss.items())):
                    self._note(f"worker {i}", mib)
            if self.children:
                self._children()
            time.sleep(0.25)

    def _children(self):
        """The Dask worker processes among the children (multiprocessing's spawn), each
        numbered once by first appearance (a restarted worker gets a new number)."""
        try:
            kids = self.proc.children(recursive=True)
        except psutil.NoSuchProcess:
            return
        for k in kids:
            try:
                if k.pid not in self.workers:
                    if "spawn_main" not in " ".join(k.cmdline()):
                        continue
                    self.workers[k.pid] = len(self.workers)
                self._note(f"worker {self.workers[k.pid]}", k.memory_info().rss / 2**20)
            except psutil.NoSuchProcess:
                continue

    def table(self, seconds):
        whos = sorted({w for _, w in self.peaks})
        head = f"    {'stage':9s} {'s':>6s} " + " ".join(f"{w + ' MiB':>13s}" for w in whos)
        lines = [head]
        for st in STAGES:
            if st not in seconds:
                continue
            cells = " ".join(f"{self.peaks.get((st, w), float('nan')):13.0f}" for w in whos)
            lines.append(f"    {st:9s} {seconds[st]:6.1f} {cells}")
        return "\n".join(lines)


def _reconstruct(cap, work, cfg_args, client=None, budget=None, block=None, workers=0):
    """``lumitexel reconstruct`` in a fresh process (on ``client``'s scheduler when given,
    else on ``workers`` local workers of its own), sampled: (wall seconds, Sampler)."""
    cmd = [sys.executable, "-m", "lumitexel", "reconstruct", str(cap), "-o", str(work),
           *cfg_args, "-q"]  # fmt: skip
    if client is not None:
        cmd += ["--scheduler", client.scheduler.address]
    if workers:
        cmd += ["--workers", str(workers)]
    if budget is not None:
        cmd += ["--memory-budget", str(budget)]
    if block is not None:
        cmd += ["--block", str(block)]
    t = time.perf_counter()
    proc = subprocess.Popen(cmd)
    with Sampler(proc.pid, Path(work) / "reconstruct.log", client, bool(workers)) as smp:
        if proc.wait() != 0:
            raise RuntimeError(f"{cmd}: exit {proc.returncode}")
    return time.perf_counter() - t, smp


def _seconds(work: Path) -> dict:
    out = {}
    for st in STAGES:
        man = work / st / "manifest.json"
        if man.is_file():
            out[st] = json.loads(man.read_text())["seconds"]
    return out


def _synth(path, views, size, seed):
    cli(["synth", "sphere", "-o", str(path), "--views", str(views), "--resolution",
         str(size[0]), str(size[1]), "--materials", "2", "--heldout", "1", "--seed", str(seed),
         "-q"])  # fmt: skip
    return path


def _equal(a: Path, b: Path) -> str:
    """Whether two work directories' outputs are equal bit for bit: the project and normal
    stages' labels, weights and normals, the robust fit's plain first step and its
    left-out fractions, the cluster prior's choice (strength, kind), the model stage's
    choice and textures. ``"yes"``, else the names of the outputs that differ."""
    bad = []
    for st in ("project", "normals", "normals/plain"):
        if not (a / st).is_dir() and not (b / st).is_dir():
            continue
        sa, sb = SVBRDF.load(a / st), SVBRDF.load(b / st)
        for name in ("labels", "weights", "normals"):
            x, y = getattr(sa, name), getattr(sb, name)
            if not (x is None and y is None or np.array_equal(x, y)):
                bad.append(f"{st} {name}")
        for name in ("cluster_prior", "prior_kind"):
            if sa.parameters.get(name) != sb.parameters.get(name):
                bad.append(f"{st} {name}")
    lo_a, lo_b = a / "normals" / "left_out.npy", b / "normals" / "left_out.npy"
    if lo_a.is_file() != lo_b.is_file() or (
        lo_a.is_file() and not np.array_equal(np.load(lo_a), np.load(lo_b))
    ):
        bad.append("normals left_out")
    ma, mb = Model.load(a / "model"), Model.load(b / "model")
    for name in ("weights", "cluster", "normal", "coverage"):
        if not np.array_equal(getattr(ma, name), getattr(mb, name)):
            bad.append(f"model {name}")
    sa, sb = (json.loads((w / "model" / "manifest.json").read_text())["summary"] for w in (a, b))
    if sa.get("model_stage") != sb.get("model_stage"):
        bad.append("model_stage")
    return "yes" if not bad else "NO: " + ", ".join(bad)


class ChildSampler:
    """Peak resident memory of every child process of this one (the batch's workers)."""

    def __init__(self):
        self.peaks, self.stop = {}, False
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop = True
        self.thread.join()

    def _run(self):
        me = psutil.Process()
        while not self.stop:
            for p in me.children(recursive=True):
                try:
                    mib = p.memory_info().rss / 2**20
                except psutil.NoSuchProcess:
                    continue
                self.peaks[p.pid] = max(self.peaks.get(p.pid, 0.0), mib)
            time.sleep(0.25)


def batch_part(root, caps, cfg):
    print(f"A. batch of {len(caps)} captures")
    res = {}
    for w in (1, 2):
        out = root / f"batch{w}"
        t = time.perf_counter()
        with ChildSampler() as smp:
            doc = run_batch(caps, out, cfg, BatchOptions(workers=w))
        secs = time.perf_counter() - t
        peak = max(smp.peaks.values())  # the largest worker (the other children are small)
        done = sum(c["status"] == "done" for c in doc["captures"])
        res[w] = secs
        print(f"   {w} worker{'s' if w > 1 else ' '}: {secs:6.1f} s, {done} done, peak per worker "
              f"{peak:.0f} MiB")  # fmt: skip
    print(f"   speed-up 2 vs 1 workers: {res[1] / res[2]:.2f}x")


def _cfg_args(cfg):
    return ["--materials", "2", "--texture-size", str(cfg.resample.texture_size),
            "--report-views", "1", "--normal-iterations", "1"]  # fmt: skip


def chunked_part(root, cap, cfg, block):
    print(f"B. one capture, chunked (blocks of {block} lumitexels) vs one process")
    base = root / "single"
    total, smp = _reconstruct(cap, base, _cfg_args(cfg))
    st = json.loads((base / "resample" / "manifest.json").read_text())["summary"]
    print(f"   {st['lumitexels']} lumitexels, {st['samples']} samples")
    print(f"   single process: {total:.1f} s")
    print(smp.table(_seconds(base)))
    times = {}
    for w in (1, 2):
        client, local, _ = open_client(w)
        try:
            work = root / f"chunked{w}"
            times[w], smp = _reconstruct(cap, work, _cfg_args(cfg), client, block=block)
            print(f"   {w} worker{'s' if w > 1 else ''}: {times[w]:.1f} s (equal to the single "
                  f"process: {_equal(base, work)})")  # fmt: skip
            print(smp.table(_seconds(work)))
        finally:
            client.close()
            local.close()
    print(f"   speed-up 2 vs 1 workers: {times[1] / times[2]:.2f}x; "
          f"vs single process: {total / times[2]:.2f}x")  # fmt: skip


RESAMPLE = """
import resource, sys, time
from lumitexel.capture import load_capture
from lumitexel.resample import resample
t = time.perf_counter()
store = None if sys.argv[3] == "-" else sys.argv[3]
lt, _ = resample(load_capture(sys.argv[1]), texture_size=int(sys.argv[2]), store=store)
print(lt.n_lumitexels, lt.n_samples, time.perf_counter() - t,
      resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def _resample_peak(cap, texture, store=None):
    """(lumitexels, samples, seconds, peak MiB) of resampling in a fresh process."""
    args = [sys.executable, "-c", RESAMPLE, str(cap), str(texture), str(store or "-")]
    out = subprocess.run(args, capture_output=True, text=True, check=True).stdout.split()
    return int(out[0]), int(out[1]), float(out[2]), float(out[3])


def resample_part(root, cap, cfg, budget):
    print("R. resample in memory vs into the store (fresh processes)")
    tex = cfg.resample.texture_size
    n, s, t_mem, p_mem = _resample_peak(cap, tex)
    data = (40 * s + 36 * n) / 2**20
    _, _, t_st, p_st = _resample_peak(cap, tex, root / "peak.zarr")
    print(f"   {n} lumitexels, {s} samples: {data:.1f} MiB of lumitexel data "
          f"({data / budget:.1f}x the budget of {budget:g} MiB)")  # fmt: skip
    print(f"   resample in memory: {t_mem:.1f} s, peak {p_mem:.0f} MiB; into the store: "
          f"{t_st:.1f} s, peak {p_st:.0f} MiB")  # fmt: skip


def budget_part(root, cap, cfg, budget):
    print(f"C. the larger capture under --memory-budget {budget:g} MiB, 1 and 2 workers")
    base = root / "big-single"
    total, smp = _reconstruct(cap, base, _cfg_args(cfg))
    st = json.loads((base / "resample" / "manifest.json").read_text())["summary"]
    data = (40 * st["samples"] + 36 * st["lumitexels"]) / 2**20
    print(f"   {st['lumitexels']} lumitexels, {st['samples']} samples: {data:.1f} MiB of "
          f"lumitexel data, {data / budget:.1f}x the budget")  # fmt: skip
    print(f"   single process: {total:.1f} s")
    print(smp.table(_seconds(base)))
    times, stage_s = {}, {}
    for w in (1, 2):
        work = root / f"big-chunked{w}"
        times[w], smp = _reconstruct(cap, work, _cfg_args(cfg), budget=budget, workers=w)
        stage_s[w] = _seconds(work)
        man = json.loads((work / "normals" / "manifest.json").read_text())["summary"]
        peak = max(v for (_, who), v in smp.peaks.items() if who != "client")
        print(f"   --workers {w} --memory-budget {budget:g}: {times[w]:.1f} s (equal: "
              f"{_equal(base, work)}); worker memory limit {man['worker_memory_limit_mib']:.0f} "
              f"MiB, peak of any worker {peak:.0f} MiB, {len(smp.workers)} worker processes "
              f"seen ({len(smp.workers) - w} restarts)")  # fmt: skip
        print(smp.table(stage_s[w]))
    # the client alone: the same run on a scheduler of this process (its LocalCluster with
    # the memory limit --workers gives), so that the reconstruct process holds no scheduler
    client, local, where = open_client(2, memory_budget=budget)
    try:
        work = root / "big-scheduler2"
        secs, smp = _reconstruct(cap, work, _cfg_args(cfg), client, budget=budget)
        print(f"   --scheduler of 2 workers ({where}), --memory-budget {budget:g}: {secs:.1f} s "
              f"(equal: {_equal(base, work)}); the client process alone")  # fmt: skip
        print(smp.table(_seconds(work)))
    finally:
        client.close()
        local.close()
    chunked = ("cluster", "project", "normals")
    per = {w: sum(stage_s[w][st] for st in chunked) for w in (1, 2)}
    print(f"   speed-up 2 vs 1 workers: whole run {times[1] / times[2]:.2f}x, cluster + project "
          f"+ normals {per[1] / per[2]:.2f}x ({per[1]:.1f} -> {per[2]:.1f} s)")  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--captures", type=int, default=3)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--size", type=int, nargs=2, default=(192, 144))
    ap.add_argument("--texture", type=int, default=64)
    ap.add_argument("--block", type=int, default=256)
    ap.add_argument("--big-views", type=int, default=24)
    ap.add_argument("--big-size", type=int, nargs=2, default=(400, 300))
    ap.add_argument("--big-texture", type=int, default=256)
    ap.add_argument("--budget", type=float, default=4.0)
    ap.add_argument(
        "--parts",
        default="ABRC",
        help="A batch, B chunked capture, R resample memory, C memory budget",
    )
    args = ap.parse_args()
    cfg = ReconstructConfig(materials=2, texture_size=args.texture, report_views=1,
                            normal_iterations=1)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        caps = [_synth(root / f"cap{i}", args.views, args.size, i + 1)
                for i in range(args.captures)]  # fmt: skip
        t = time.perf_counter()
        _reconstruct(caps[0], root / "warm-up", _cfg_args(cfg))
        print(f"warm-up (numba's cache filled, not measured): {time.perf_counter() - t:.1f} s")
        if "A" in args.parts:
            batch_part(root, caps, cfg)
        if "B" in args.parts:
            chunked_part(root, caps[0], cfg, args.block)
        if "R" in args.parts or "C" in args.parts:
            big = _synth(root / "big", args.big_views, args.big_size, 9)
            cfg_big = ReconstructConfig(materials=2, texture_size=args.big_texture,
                                        report_views=1, normal_iterations=1)  # fmt: skip
        if "R" in args.parts:
            resample_part(root, big, cfg_big, args.budget)
        if "C" in args.parts:
            budget_part(root, big, cfg_big, args.budget)


if __name__ == "__main__":
    main()
