"""Per-stage profile of `fit --normals` at real sizes (issue 18).

Prints, for each data set, a table: stage, seconds, numpy-pass equivalents (the stage's
seconds over the cost of one vectorized numpy pass over all samples — a one-lobe
Lafortune BRDF evaluated on every sample and its squared residual summed — measured in
the same run), calls, LM iterations and lumitexels touched (summed over the calls).

Data sets:

- synthetic: ``--lumitexels`` lumitexels (default 150 000, ~1 M samples, about 1-2 min
  on 2 cores) of the paper's five materials (``synthetic.paper_brdfs``) on a spherical
  cap, 4-9 samples each (6.5 on average), mesh normals 5° off the truth (at most 200 000
  distinct lumitexels, repeated beyond, each copy with its own normal error);
  ``--bird`` sets 1.9 M lumitexels (the paper's bird, Table I: ~12 M samples; several
  minutes, a few GB; not run in CI);
- the DiLiGenT cat (../shared/data/DiLiGenT/catPNG: ~45 k pixels x up to 96 lights,
  Woodham normals as the "mesh" normals), skipped with a message when ../shared is
  absent.

The pipeline is that of ``lumitexel fit --normals``: ``cluster`` (``--materials``; 5
synthetic, 3 cat), ``project`` with PFA, ``fit_normals`` with ``cluster_normals="auto"``
and the default rounds.  Stages are timed through the public functions: the stage
modules' names (``clustering.fit_brdf``, ``normals.cluster`` ...) are wrapped for the
run, and the progress messages of ``project`` separate projection and PFA.

Also (``--threads``, default on): parallel efficiency of the kernels (LM fit of one
BRDF to all samples, NNLS projection, normal fit) with NUMBA_NUM_THREADS=1 and 2 in
subprocesses; and (``--sweep``) the cost of those kernels and of the numpy pass against
the number of samples, 1e5 to ``--sweep-max`` (default 1e7), as a table with a text
plot of seconds per million samples (flat = linear).

``--cli`` runs the user's command instead of the profile: the synthetic set is saved to
a temporary ``.npz`` and ``lumitexel fit LT.npz --normals --materials M`` runs in a fresh
process; printed are its seconds and its own peak memory (the child's max RSS), which
the profile's figure (this process: it also built the set and ran the numpy pass) is not.

Run:  .venv/bin/python benchmarks/profile_stages.py [--lumitexels 150000 | --bird]
      [--no-cat] [--no-threads] [--cluster-only] [--sweep] [--sweep-max 1e7] [--cli]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[2] / "shared"
CAT = SHARED / "data" / "DiLiGenT" / "catPNG"
BIRD = 1_900_000


# ------------------------------------------------------------------------- data sets
#: distinct synthetic lumitexels at most; larger sets repeat them (generating is slow)
DISTINCT = 200_000


def synthetic_set(n, seed=0, normal_error_deg=5.0, truth=False):
    """``n`` lumitexels: at most :data:`DISTINCT` distinct ones, repeated up to ``n``, each
    copy with its own mesh-normal error (``truth``: also the true normals (n, 3))."""

    from lumitexel.normals import replace_normals
    from lumitexel.synthetic import paper_brdfs, synthetic_lumitexels

    k = min(n, DISTINCT)
    lt = synthetic_lumitexels(paper_brdfs(), n_lumitexels=k, samples=(4, 9), seed=seed).lumitexels
    if n > k:
        lt = lt.subset(np.arange(n) % k)
    rng = np.random.default_rng(seed + 1)
    nrm = lt.normal + np.tan(np.radians(normal_error_deg)) * _tangent(lt.normal, rng)
    out = replace_normals(lt, nrm)
    return (out, np.asarray(lt.normal, dtype=np.float64)) if truth else out


def _tangent(n, rng):
    t = rng.normal(size=n.shape)
    t -= np.sum(t * n, axis=1, keepdims=True) * n
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def cat_set(step=1):
    """The cat's lumitexels (every ``step``-th pixel) and its ground-truth normals (n, 3)."""
    from lumitexel.photometric import load_photometric_stereo, photometric_lumitexels

    ps = load_photometric_stereo(CAT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lt = photometric_lumitexels(ps, normals="woodham")
    if step > 1:
        lt = lt.subset(np.arange(0, lt.n_lumitexels, step))
    gt = None
    if ps.normals is not None:
        col, row = lt.texel[:, 0].astype(int), lt.texel[:, 1].astype(int)
        gt = ps.normals[row, col]
        gt = gt / np.linalg.norm(gt, axis=1, keepdims=True)
    return lt, gt


# ------------------------------------------------------------------------ numpy pass
def numpy_pass(lt, repeats=3):
    """Best-of seconds of one vectorized numpy pass: a one-lobe Lafortune BRDF (with the
    cosine) on every sample and its summed squared residual."""

    owner = lt.sample_lumitexel()
    rho, cxy, cz, ex = np.array([0.2, 0.25, 0.3]), -1.0, 1.0, 20.0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = lt.normal[owner]
        li, vi = lt.light.astype(np.float64), lt.view.astype(np.float64)
        nl = np.einsum("ij,ij->i", li, n)
        nv = np.einsum("ij,ij->i", vi, n)
        lv = np.einsum("ij,ij->i", li, vi)
        lobe = np.maximum(cxy * (lv - nl * nv) + cz * nl * nv, 0.0) ** ex
        f = (rho[None, :] / np.pi + 0.5 * lobe[:, None]) * nl[:, None]
        float(np.sum((f - lt.reflectance) ** 2))
        best = min(best, time.perf_counter() - t0)
    return best


# ------------------------------------------------------------------------ the timer
class Profile:
    """Stage rows: seconds, calls, iterations, lumitexels touched."""

    def __init__(self):
        self.rows = {}
        self.order = []
        self.stack = []

    def add(self, name, seconds, iterations=0, touched=0, calls=1, cpu=0.0):
        if name not in self.rows:
            self.rows[name] = [0.0, 0, 0, 0, 0.0]
            self.order.append(name)
        r = self.rows[name]
        r[0] += seconds
        r[1] += calls
        r[2] += iterations
        r[3] += touched
        r[4] += cpu

    @contextmanager
    def stage(self, name):
        self.stack.append(name)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.stack.pop()
            self.add(name, time.perf_counter() - t0, touched=0, calls=1,
                     cpu=time.process_time() - c0)  # fmt: skip

    def prefix(self):
        return self.stack[-1] if self.stack else "?"


def _touched(args, kwargs, pos=1):
    lt = args[0] if args else kwargs.get("lumitexels")
    idx = args[pos] if len(args) > pos else kwargs.get("indices")
    if isinstance(idx, np.ndarray):
        return int(idx.size)
    return int(getattr(lt, "n_lumitexels", 0))


@contextmanager
def wrapped(prof, module, names, label):
    """Time ``module.<name>`` calls under ``<current stage>: <label(name)>``."""

    saved = {n: getattr(module, n) for n in names}

    def make(n, fn):
        def wrapper(*args, **kwargs):
            t0, c0 = time.perf_counter(), time.process_time()
            res = fn(*args, **kwargs)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if n == "_pfa":  # (bases, history, iterations)
                it = res[2] if len(res) > 2 else len(res[1])
            else:
                it = getattr(res, "iterations", 0)
            pos = 2 if n == "lumitexel_errors" else 1  # (lumitexels, brdfs, indices, ...)
            prof.add(f"{prof.prefix()}: {label(n)}", dt, int(it or 0),
                     _touched(args, kwargs, pos), cpu=dc)  # fmt: skip
            return res

        return wrapper

    try:
        for n, fn in saved.items():
            setattr(module, n, make(n, fn))
        yield
    finally:
        for n, fn in saved.items():
            setattr(module, n, fn)


def run_pipeline(lt, materials, prof, cluster_only=False, robust=True, fit_lumitexels=None,
                 fit_samples=None):  # fmt: skip
    """``fit --normals``: cluster, project + PFA, fit_normals (auto clustering normals)
    and, with ``robust`` (the default of ``fit --normals``), the robust rounds
    (``fit_normals_robust``: each a clustering, a projection and the normal rounds on the
    kept samples); ``cluster_only``: the clustering alone (returns ``(clustering, None,
    None)``); ``fit_lumitexels``, ``fit_samples``: those ``NormalOptions`` fields (None: the
    default)."""

    from lumitexel import baselines, clustering, normals, projection
    from lumitexel import robust as robust_mod
    from lumitexel.clustering import cluster
    from lumitexel.normals import fit_normals
    from lumitexel.options import NormalOptions
    from lumitexel.projection import project

    labels = {"fit_brdf": "LM fits (fit_brdf)", "lumitexel_errors": "Eq. 6 errors (assign)"}
    pfa_labels = {"fit_brdf": "1-RMS LM (fit_brdf)", "_pfa": "PFA LM (per cluster)"}
    with (
        wrapped(prof, clustering, ["fit_brdf", "lumitexel_errors"], labels.get),
        wrapped(prof, projection, ["fit_brdf", "_pfa"], pfa_labels.get),
    ):
        marks = []
        with prof.stage("clustering"):
            c = cluster(lt, materials, progress=lambda m: marks.append((time.perf_counter(), m)))
        steps, prev = {}, 0.0
        for h in c.history:  # "seconds" count from the clustering's start
            k = str(h.get("step", "?")).split()[0]
            sec = float(h.get("seconds", 0.0))
            d, prev = (sec - prev if sec >= prev else sec), sec
            steps.setdefault(k, [0.0, 0, 0])
            steps[k][0] += d
            steps[k][1] += 1
            steps[k][2] += int(h.get("lumitexels", 0))
        for k, (sec, cnt, touched) in steps.items():
            prof.add(f"clustering: '{k}' steps (history)", sec, 0, touched, calls=cnt)
        if cluster_only:
            return c, None, None

        marks = []

        def say(m):
            marks.append((time.perf_counter(), m))

        t0 = time.perf_counter()
        with prof.stage("projection + PFA"):
            sv = project(lt, c, progress=say)
        t_end = time.perf_counter()
        t_p = next((t for t, m in marks if m.startswith("P-RMS")), t_end)
        t_c = next((t for t, m in marks if m.startswith("1-RMS")), t0)
        prof.add("projection + PFA: 1-/C-RMS", t_c - t0, 0, lt.n_lumitexels)
        prof.add("projection + PFA: projection (bases, NNLS, P-RMS)", t_p - t_c, 0, lt.n_lumitexels)
        prof.add("projection + PFA: PFA + F-RMS", t_end - t_p, 0, 0)
        sv.parameters["clustering"] = c.parameters

    # normals: the auto choice runs before the first normal_fit, round k after the k-th
    state = {"phase": "normals: auto clustering-normals choice", "round": 0}

    def phase():
        return state["phase"]

    orig_fit = normals.normal_fit

    def counted_normal_fit(*args, **kwargs):
        state["round"] += 1
        state["phase"] = f"normals: round {state['round']}"
        prof.stack.append(state["phase"])
        try:
            t0, c0 = time.perf_counter(), time.process_time()
            res = orig_fit(*args, **kwargs)
            prof.add(f"{state['phase']}: normal fit", time.perf_counter() - t0, 0,
                     args[0].n_lumitexels, cpu=time.process_time() - c0)  # fmt: skip
            return res
        finally:
            prof.stack.pop()

    names = ["cluster", "project", "fit_brdf"]
    lab = {"rushmeier": "Rushmeier normals", "cluster": "clustering", "project": "projection",
           "fit_brdf": "cluster refits (fit_brdf)",
           "keep_samples": "residuals, weights, kept set"}  # fmt: skip
    prof.prefix = lambda: prof.stack[-1] if prof.stack and prof.stack[-1] != "normals" else phase()
    normals.normal_fit = counted_normal_fit
    orig_keep = robust_mod.keep_samples
    kept = {"rounds": 0}

    def round_keep(*args, **kwargs):  # a robust round starts: its own phase
        kept["rounds"] += 1
        state["phase"] = f"normals: robust round {kept['rounds']} (cluster, project)"
        return orig_keep(*args, **kwargs)

    robust_mod.keep_samples = round_keep
    try:
        with (
            wrapped(prof, normals, names, lab.get),
            wrapped(prof, robust_mod, ["cluster", "project", "keep_samples"], lab.get),
            wrapped(prof, baselines, ["rushmeier"], lab.get),
            wrapped(prof, clustering, ["fit_brdf", "lumitexel_errors"], labels.get),
            wrapped(prof, projection, ["_pfa"], pfa_labels.get),
            prof.stage("normals"),
        ):
            if robust:
                draw = {
                    k: v
                    for k, v in (("fit_lumitexels", fit_lumitexels), ("fit_samples", fit_samples))
                    if v is not None
                }
                no = NormalOptions(cluster_normals="auto", **draw)
                nf, _ = robust_mod.fit_normals_robust(lt, sv, no, clustering=c.parameters)
            else:
                nf = fit_normals(lt, sv, cluster_normals="auto")
    finally:
        normals.normal_fit = orig_fit
        robust_mod.keep_samples = orig_keep
    return c, sv, nf


def print_table(title, prof, unit, lt):
    per = lt.n_samples / lt.n_lumitexels
    print(f"\n{title}: {lt.n_lumitexels} lumitexels, {lt.n_samples} samples ({per:.1f} per "
          f"lumitexel); numpy pass {unit * 1e3:.1f} ms")  # fmt: skip
    print(f"| {'stage':58s} | {'seconds':>8s} | {'CPU s':>8s} | {'numpy passes':>12s} | "
          f"{'calls':>5s} | {'LM iter':>7s} | {'lumitexels touched':>18s} |")  # fmt: skip
    print(f"|{'-' * 60}|{'-' * 10}|{'-' * 10}|{'-' * 14}|{'-' * 7}|{'-' * 9}|{'-' * 20}|")
    top = [n for n in prof.order if ":" not in n]
    total = sum(prof.rows[n][0] for n in top)
    cpu = sum(prof.rows[n][4] for n in top)
    for name in top + ["total"]:
        rows = [(name, prof.rows[name])] if name != "total" else [("total", [total, 0, 0, 0, cpu])]
        rows += [(n, prof.rows[n]) for n in prof.order if n.startswith(name + ":")]
        for n, (sec, calls, it, touched, c) in rows:
            label = n if n in top or n == "total" else "  " + n.split(": ", 1)[-1]
            cs = f"{c:8.2f}" if c else " " * 8
            print(f"| {label:58s} | {sec:8.2f} | {cs} | {sec / unit:12.0f} | "
                  f"{calls or '':>5} | {it or '':>7} | {touched or '':>18} |")  # fmt: skip


# ------------------------------------------------------------------ accuracy figures
def _angles(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def summary(c, sv, nf, gt=None):
    """The accuracy figures of one run (arrays and numbers, for ``--save`` / ``--compare``);
    the clustering's alone where ``sv`` is None (``--cluster-only``)."""
    if sv is None:
        return {"labels_clustering": np.asarray(c.labels), "rms": "{}", "choice": "",
                "brdfs_clustering": np.stack([b.to_params() for b in c.brdfs])}  # fmt: skip
    out = {
        "labels_clustering": np.asarray(c.labels),
        "labels_final": np.asarray(nf.labels),
        "brdfs_clustering": np.stack([b.to_params() for b in c.brdfs]),
        "brdfs_final": np.stack([b.to_params() for b in nf.cluster_brdfs]),
        "normals": np.asarray(nf.normals, dtype=np.float64),
        "rms": json.dumps(
            {
                **{f"{k} (projection)": v for k, v in sv.rms.items()},
                **{f"{k} (final)": v for k, v in nf.rms.items()},
            }
        ),  # fmt: skip
        "choice": str(nf.parameters.get("normal_fit_clustering", {}).get("normals", "mesh")),
    }
    if gt is not None:
        out["gt"] = np.asarray(gt, dtype=np.float64)
    return out


def print_summary(title, now, ref=None):
    """Accuracy of this run, beside a reference run's (``--compare``) when given."""
    rms = json.loads(str(now["rms"]))
    rref = json.loads(str(ref["rms"])) if ref is not None else {}
    print(f"\naccuracy, {title}" + (" (reference: --compare file)" if ref is not None else ""))
    print("| figure | this run | reference |")
    print("|---|---|---|")
    for k, v in rms.items():
        print(f"| {k}-RMS | {v:.6g} | {rref[k]:.6g} |" if k in rref else f"| {k}-RMS | {v:.6g} | |")
    if now["choice"]:
        print(f"| clustering-normals choice | {now['choice']} | "
              f"{ref['choice'] if ref is not None else ''} |")  # fmt: skip
    if "gt" in now and "normals" in now:
        e = _angles(now["normals"], now["gt"])
        line = (
            f"| normal error vs ground truth, mean / median deg | {e.mean():.3f} / "
            f"{np.median(e):.3f} |"
        )
        if ref is not None:
            r = _angles(ref["normals"], ref["gt"])
            line += f" {r.mean():.3f} / {np.median(r):.3f} |"
        print(line if ref is not None else line + " |")
    if ref is None:
        return
    from scipy.optimize import linear_sum_assignment

    for lab, brd in (("labels_clustering", "brdfs_clustering"), ("labels_final", "brdfs_final")):
        if lab not in now or lab not in ref:
            continue
        a, b = np.asarray(now[lab]), np.asarray(ref[lab])
        k = int(max(a.max(), b.max())) + 1
        conf = np.zeros((k, k), dtype=np.int64)
        np.add.at(conf, (a, b), 1)
        rows, cols = linear_sum_assignment(-conf)  # cluster order may differ between runs
        same = conf[rows, cols].sum() / a.size
        name = lab.replace("_", " ")
        print(f"| {name}: equal to the reference (clusters matched) | {same:.4%} | |")
        pa, pb = np.asarray(now[brd]), np.asarray(ref[brd])
        if pa.shape == pb.shape:
            order = np.empty(k, dtype=np.int64)
            order[cols] = rows  # reference cluster j is this run's cluster order[j]
            d = np.max(np.abs(pa[order] - pb) / np.maximum(np.abs(pb), 1e-3))
            print(f"| {brd.replace('_', ' ')}: largest relative parameter change | {d:.2e} | |")
    if "normals" not in now or "normals" not in ref:
        return
    d = _angles(now["normals"], ref["normals"])
    print(f"| normals: angle to the reference's, mean / max deg | {d.mean():.4f} / "
          f"{d.max():.4f} | |")  # fmt: skip


# ------------------------------------------------------------------ kernel timings
def kernel_times(n_lumitexels, repeats=2):
    """Seconds of the three kernels (best of ``repeats``, after a warm-up) and the numpy
    pass on a synthetic set: {"lm", "nnls", "normal_fit", "numpy", "samples"}."""

    from lumitexel.clustering import Clustering
    from lumitexel.fitting import fit_brdf
    from lumitexel.normals import normal_fit
    from lumitexel.projection import project, project_weights
    from lumitexel.synthetic import paper_brdfs

    lt = synthetic_set(n_lumitexels)
    small = lt.subset(np.arange(min(2000, lt.n_lumitexels)))
    brdfs = paper_brdfs()
    labels = np.zeros(lt.n_lumitexels, np.int32)
    clus = Clustering(labels, [brdfs[0]], np.zeros(1), np.array([lt.n_lumitexels]))
    sv_small = project(small, Clustering(labels[:small.n_lumitexels], [brdfs[0]], np.zeros(1),
                                         np.array([small.n_lumitexels])), pfa=False)  # fmt: skip
    # warm-up (JIT)
    fit_brdf(small, init=brdfs[0], max_iter=3, reweight_rounds=0)
    project_weights(small, brdfs[:3])
    normal_fit(small, sv_small, max_iter=3)
    sv = project(lt, clus, pfa=False)

    def best(fn):
        b = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            b = min(b, time.perf_counter() - t0)
        return b

    return {
        "samples": lt.n_samples,
        "lm": best(
            lambda: fit_brdf(lt, init=brdfs[1], max_iter=10, ftol=0, xtol=0, reweight_rounds=0)
        ),  # fmt: skip
        "nnls": best(lambda: project_weights(lt, brdfs[:3])),
        "normal_fit": best(lambda: normal_fit(lt, sv, max_iter=10)),
        "numpy": numpy_pass(lt),
    }


def threads(n_lumitexels):
    out = {}
    for k in (1, 2):
        env = {**os.environ, "NUMBA_NUM_THREADS": str(k)}
        cmd = [sys.executable, __file__, "--_kernels", str(n_lumitexels)]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        out[k] = json.loads(res.stdout.strip().splitlines()[-1])
    print(
        f"\nparallel efficiency of the kernels ({out[1]['samples']} samples; "
        "NUMBA_NUM_THREADS=1 vs 2, subprocesses; efficiency = t1 / (2 t2)):"
    )
    print("| kernel | 1 thread s | 2 threads s | speed-up | efficiency |")
    print("|---|---|---|---|---|")
    for key, name in (("lm", "LM fit of one BRDF, 10 iterations"), ("nnls", "NNLS projection, 3 "
                      "BRDFs"), ("normal_fit", "normal fit, <= 10 LM iterations"),
                      ("numpy", "numpy pass (not a numba kernel)")):  # fmt: skip
        t1, t2 = out[1][key], out[2][key]
        print(f"| {name} | {t1:.3f} | {t2:.3f} | {t1 / t2:.2f} | {t1 / (2 * t2):.0%} |")


def sweep(max_samples):
    sizes = [s for s in (1e5, 3e5, 1e6, 3e6, 1e7, 3e7) if s <= max_samples * 1.01]
    rows = []
    for s in sizes:
        rows.append(kernel_times(int(s / 6.5), repeats=1 if s > 2e6 else 2))
    print("\ncost vs samples (seconds; per million samples in brackets; flat = linear):")
    print("| samples | LM fit (10 it) | NNLS | normal fit | numpy pass | LM / numpy |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        m = r["samples"] / 1e6
        print(f"| {r['samples']:.2e} | " + " | ".join(
            f"{r[k]:.3f} ({r[k] / m:.3f})" for k in ("lm", "nnls", "normal_fit", "numpy"))
            + f" | {r['lm'] / r['numpy']:.1f} |")  # fmt: skip
    print("\nLM fit, seconds per million samples (text plot):")
    peak = max(r["lm"] / (r["samples"] / 1e6) for r in rows)
    for r in rows:
        v = r["lm"] / (r["samples"] / 1e6)
        print(f"  {r['samples']:9.2e} {'#' * max(1, int(round(50 * v / peak)))} {v:.3f}")


# ------------------------------------------------------------------------------ main
def _max_rss_gb():
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # kB on Linux


def cli_run(lt, materials):
    """``lumitexel fit LT.npz --normals --materials M`` in a fresh process on ``lt``: its
    wall seconds, CPU seconds and peak memory (the child's max RSS)."""
    import resource
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = lt.save(Path(tmp) / "lt.npz")
        size = path.stat().st_size / 2**30
        del lt
        cmd = [sys.executable, "-m", "lumitexel", "fit", str(path), "-o", str(Path(tmp) / "fit"),
               "--normals", "--materials", str(materials), "--quiet"]  # fmt: skip
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        print(f"`lumitexel fit --normals --materials {materials}` on the saved set "
              f"({size:.2f} GB .npz) in a fresh process: {wall:.1f} s wall, {cpu:.1f} s CPU, "
              f"peak memory (its max RSS) {after.ru_maxrss / 2**20:.2f} GB")  # fmt: skip


def _accuracy(args, name, c, sv, nf, gt, title=None):
    """Print the run's accuracy (beside ``--compare PREFIX-name.npz``); ``--save`` it."""
    now = summary(c, sv, nf, gt)
    ref = None
    if args.compare and Path(f"{args.compare}-{name}.npz").is_file():
        ref = dict(np.load(f"{args.compare}-{name}.npz", allow_pickle=False))
    print_summary(title or name, now, ref)
    if args.save:
        np.savez(f"{args.save}-{name}.npz", **now)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lumitexels", type=int, default=150_000)
    ap.add_argument("--bird", action="store_true", help=f"{BIRD} lumitexels (the paper's bird)")
    ap.add_argument("--fit-lumitexels", type=int, default=None, metavar="N",
                    help="NormalOptions.fit_lumitexels of the synthetic set's fit (default: "
                         "the library's; 0: every round on every lumitexel, as before "
                         "session 27)")  # fmt: skip
    ap.add_argument("--fit-samples", type=int, default=None, metavar="S",
                    help="NormalOptions.fit_samples of both sets' fits (default: the "
                         "library's, 0: no draw by samples; 1700000 draws the cat's "
                         "rounds on about 18 800 of its 45 200 pixels)")  # fmt: skip
    ap.add_argument("--materials", type=int, default=5)
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--no-cat", action="store_true")
    ap.add_argument("--no-threads", action="store_true")
    ap.add_argument("--cat-step", type=int, default=1, help="every n-th pixel of the cat")
    ap.add_argument("--no-robust", action="store_true",
                    help="the plain normal fit only (fit --normals --robust off)")  # fmt: skip
    ap.add_argument("--cluster-only", action="store_true",
                    help="profile the clustering alone (e.g. --bird --cluster-only)")  # fmt: skip
    ap.add_argument(
        "--save",
        metavar="PREFIX",
        help="write each run's accuracy figures to PREFIX-{synthetic,cat}.npz",
    )
    ap.add_argument(
        "--compare",
        metavar="PREFIX",
        help="print each run's accuracy beside PREFIX-{synthetic,cat}.npz "
        "(an earlier --save, e.g. of the previous commit)",
    )
    ap.add_argument("--cli", action="store_true",
                    help="run `lumitexel fit --normals` on the synthetic set in a fresh "
                    "process instead of the profile: its seconds and peak memory")  # fmt: skip
    ap.add_argument("--sweep", action="store_true", help="cost vs samples, 1e5 .. --sweep-max")
    ap.add_argument("--sweep-max", type=float, default=1e7)
    ap.add_argument("--_kernels", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._kernels:
        print(json.dumps(kernel_times(args._kernels)))
        return
    if not args.no_synthetic:
        n = BIRD if args.bird else args.lumitexels
        t0 = time.perf_counter()
        lt, gt = synthetic_set(n, truth=True)
        print(f"synthetic set built in {time.perf_counter() - t0:.1f} s")
        if args.cli:
            cli_run(lt, args.materials)
            return
        warm = synthetic_set(3000, seed=7)  # JIT compilation outside the profile
        run_pipeline(warm, args.materials, Profile(), args.cluster_only, not args.no_robust)
        prof = Profile()
        unit = numpy_pass(lt)
        load0 = os.getloadavg()[0]
        c, sv, nf = run_pipeline(lt, args.materials, prof, args.cluster_only, not args.no_robust,
                                 args.fit_lumitexels, args.fit_samples)  # fmt: skip
        print_table(f"synthetic ({args.materials} materials)", prof, unit, lt)
        print(f"load average (1 min) {load0:.2f} at the start, {os.getloadavg()[0]:.2f} "
              f"at the end; peak memory (max RSS) {_max_rss_gb():.2f} GB")  # fmt: skip
        _accuracy(args, "synthetic", c, sv, nf, gt)
    if not args.no_cat:
        if not CAT.is_dir():
            print(f"\nDiLiGenT cat: {CAT} not found (../shared is absent); skipped")
        else:
            lt, gt = cat_set(args.cat_step)
            if args.no_synthetic:
                warm = max(1, 40 // args.cat_step)  # JIT compilation outside the profile
                run_pipeline(lt.subset(np.arange(0, lt.n_lumitexels, warm)), 3, Profile(),
                             args.cluster_only)  # fmt: skip
            prof = Profile()
            unit = numpy_pass(lt)
            load0 = os.getloadavg()[0]
            c, sv, nf = run_pipeline(lt, 3, prof, args.cluster_only, not args.no_robust,
                                     fit_samples=args.fit_samples)  # fmt: skip
            step = f", every {args.cat_step}th pixel" if args.cat_step > 1 else ""
            title = f"DiLiGenT cat{step} (3 materials, Woodham normals as mesh normals)"
            print_table(title, prof, unit, lt)
            print(f"load average (1 min) {load0:.2f} at the start, {os.getloadavg()[0]:.2f} "
                  "at the end")  # fmt: skip
            _accuracy(args, "cat", c, sv, nf, gt, f"DiLiGenT cat{step}")
    if not args.no_threads:
        threads(min(args.lumitexels, 150_000))
    if args.sweep:
        sweep(args.sweep_max)


if __name__ == "__main__":
    main()
