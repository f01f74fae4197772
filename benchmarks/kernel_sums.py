"""The per-sample sums of the PFA's kernels against their former formulations (issue 18).

Each row times one kernel of :mod:`lumitexel.kernels.samples` beside the formulation it
replaced (session 19), both numba, compiled here and run on the same data in the same
run (best of ``--repeats``), and prints the largest relative difference of their
results (the same sums, added in another order):

- the projection's per-lumitexel normal equations (``projection.normal_equations``:
  ``batch_normal_eqs`` writes each entry's per-sample products into a row over the
  batch, then sums the row over each lumitexel's run) against the former fused sums
  (one reduction per entry and run over an expression of eight arrays);
- the LM's ``J^T M J`` of one batch: ``gram_tiled`` (4 x 4 tiles of rows) against one
  dot product per entry, on the rows of a 4-basis, one-lobe stack (16 rows per
  channel, 512 samples);
- ``batch_channel`` (one channel's Lafortune lobes of a batch) against the former loop
  bodies that tested ``want_j`` inside;
- ``clustering.highlight_scores`` against the numpy form (float64 copies, einsum), which
  it must equal bit for bit.

Data: dense lumitexels as DiLiGenT's (80-100 samples each, ``--dense``) and sparse ones
as a multi-view capture's (4-8), from :func:`lumitexel.synthetic.synthetic_lumitexels`
(nothing read from disk).

Run:  .venv/bin/python benchmarks/kernel_sums.py [--lumitexels 15000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import math
import time

import numba as nb
import numpy as np

from lumitexel import Lafortune
from lumitexel.clustering import highlight_scores
from lumitexel.kernels import FASTMATH
from lumitexel.kernels.projection import PBLOCK
from lumitexel.kernels.samples import (
    B_MIN,
    BATCH,
    EXP_MAX,
    batch_buffers,
    batch_channel,
    gather,
    gram_tiled,
    prepare,
)
from lumitexel.kernels.vecmath import vexp, vlog
from lumitexel.projection import normal_equations, stack_params
from lumitexel.synthetic import synthetic_lumitexels


# --------------------------------------------------------------- former formulations
@nb.njit(cache=False, fastmath=FASTMATH)
def fused_normal_eqs(basis, alpha, m, uz, dxy, zz, hm, obs, owner, bufs, predall, sums,
                     gacc, hacc, racc):  # fmt: skip
    """The former ``batch_normal_eqs``: one fused reduction per entry and run."""
    nbas = basis.shape[0]
    bb, lb, xx, vob, s1, s2 = bufs[0], bufs[1], bufs[2], bufs[3], bufs[4], bufs[5]
    for q in range(nbas):
        for c in range(3):
            batch_channel(basis[q], c, m, uz, dxy, zz, hm, predall[q, c], predall[q], 0, False,
                          bb, lb, xx, vob, s1, s2)  # fmt: skip
        for i in range(m):
            sums[q, i] = predall[q, 0, i] + predall[q, 1, i] + predall[q, 2, i]
    for i in range(m):
        sums[nbas, i] = obs[0, i] + obs[1, i] + obs[2, i]
    i0 = 0
    while i0 < m:
        o = owner[i0]
        i1 = i0 + 1
        while i1 < m and owner[i1] == o:
            i1 += 1
        acc = 0.0
        for i in range(i0, i1):
            so = sums[nbas, i]
            acc += obs[0, i] ** 2 + obs[1, i] ** 2 + obs[2, i] ** 2 - alpha * so * so
        racc[o] += acc
        for q in range(nbas):
            acc = 0.0
            for i in range(i0, i1):
                acc += (
                    predall[q, 0, i] * obs[0, i]
                    + predall[q, 1, i] * obs[1, i]
                    + predall[q, 2, i] * obs[2, i]
                    - alpha * sums[q, i] * sums[nbas, i]
                )
            hacc[o, q] += acc
            for r in range(q, nbas):
                acc = 0.0
                for i in range(i0, i1):
                    acc += (
                        predall[q, 0, i] * predall[r, 0, i]
                        + predall[q, 1, i] * predall[r, 1, i]
                        + predall[q, 2, i] * predall[r, 2, i]
                        - alpha * sums[q, i] * sums[r, i]
                    )
                gacc[o, q, r] += acc
        i0 = i1


@nb.njit(cache=False, parallel=True)
def fused_kernel(offsets, normal, light, view, refl, lum, basis, s, gout, hout, rout):
    """The projection's normal equations with :func:`fused_normal_eqs` (the library's
    blocks and batches)."""
    alpha = (1.0 - s) / 3.0
    nbas = basis.shape[0]
    k = lum.shape[0]
    for blk in nb.prange((k + PBLOCK - 1) // PBLOCK):
        start = blk * PBLOCK
        stop = min(start + PBLOCK, k)
        uz, dxy, zz, hm, obs, owner, bufs, _pred = batch_buffers()
        predall = np.empty((nbas, 3, BATCH))
        sums = np.empty((nbas + 1, BATCH))
        gacc = np.zeros((PBLOCK, nbas, nbas))
        hacc = np.zeros((PBLOCK, nbas))
        racc = np.zeros(PBLOCK)
        t = 0
        for ii in range(start, stop):
            l = lum[ii]
            for i in range(offsets[l], offsets[l + 1]):
                owner[t] = ii - start
                t = gather(light, view, normal, refl, i, l, t, uz, dxy, zz, hm, obs)
                if t == BATCH or (i == offsets[l + 1] - 1 and ii == stop - 1):
                    fused_normal_eqs(basis, alpha, t, uz, dxy, zz, hm, obs, owner, bufs, predall,
                                     sums, gacc, hacc, racc)  # fmt: skip
                    t = 0
        for ii in range(start, stop):
            o = ii - start
            for q in range(nbas):
                for r in range(q, nbas):
                    gout[ii, q, r] = gacc[o, q, r]
                    gout[ii, r, q] = gacc[o, q, r]
                hout[ii, q] = hacc[o, q]
            rout[ii] = racc[o]


@nb.njit(cache=False, fastmath=FASTMATH)
def dot_gram(wjac, jac, rows, n, m, hb):
    """The former ``J^T M J`` of a batch: one dot product per entry (``y >= x``)."""
    for x in range(n):
        a = rows[x]
        for y in range(x, n):
            b = rows[y]
            acc = 0.0
            for i in range(m):
                acc += wjac[a, i] * jac[b, i]
            hb[a, b] += acc


@nb.njit(cache=False, fastmath=FASTMATH)
def branchy_channel(params, c, m, uz, dxy, zz, hm, pred, jac, row0, want_j, bb, lb, xx, vob,
                    s1, s2):  # fmt: skip
    """The former ``batch_channel``: ``want_j`` tested inside the loop bodies."""
    rho = params[c, 0]
    nl = (params.shape[1] - 1) // 3
    for i in range(m):
        pred[i] = rho
    if want_j:
        for i in range(m):
            jac[row0, i] = uz[i] * hm[i]
    for k in range(nl):
        cx, cz, ne = params[c, 1 + 3 * k], params[c, 2 + 3 * k], params[c, 3 + 3 * k]
        for i in range(m):
            b = cx * dxy[i] + cz * zz[i]
            bb[i] = b if b > B_MIN else 1.0
        vlog(bb, lb, s1, s2, m)
        for i in range(m):
            xx[i] = min((ne - 1.0) * lb[i], EXP_MAX)
        vexp(xx, vob, s1, m)
        for i in range(m):
            b = cx * dxy[i] + cz * zz[i]
            v1 = vob[i] if b > B_MIN else 0.0
            val = v1 * bb[i]
            pred[i] += val
            if want_j:
                t = uz[i] * hm[i]
                jac[row0 + 1 + 3 * k, i] = ne * v1 * dxy[i] * t
                jac[row0 + 2 + 3 * k, i] = ne * v1 * zz[i] * t
                jac[row0 + 3 + 3 * k, i] = val * lb[i] * t
    for i in range(m):
        pred[i] *= uz[i] * hm[i]


def gram_loop(fn):
    @nb.njit(cache=False)
    def run(reps, wjac, jac, rows, n, hb):
        for _ in range(reps):
            for c in range(3):
                fn(wjac, jac, rows[c], n, BATCH, hb)

    return run


def channel_loop(fn):
    @nb.njit(cache=False)
    def run(reps, params, uz, dxy, zz, hm, pred, jac, want, b0, b1, b2, b3, b4, b5):
        for r in range(reps):
            fn(params, r % 3, BATCH, uz, dxy, zz, hm, pred, jac, 0, want, b0, b1, b2, b3, b4, b5)

    return run


def highlight_numpy(lt, exponent=20.0):
    """The former ``highlight_scores`` (float64 copies of every sample's directions)."""
    nrm = np.repeat(lt.normal.astype(np.float64), lt.counts, axis=0)
    light, view = lt.light.astype(np.float64), lt.view.astype(np.float64)
    uz, vz = np.einsum("ij,ij->i", light, nrm), np.einsum("ij,ij->i", view, nrm)
    cr = np.clip(2.0 * uz * vz - np.einsum("ij,ij->i", light, view), 0.0, 1.0)
    return np.maximum.reduceat(cr**exponent, lt.offsets[:-1])


# ------------------------------------------------------------------------- timing
def best(fn, repeats):
    fn()  # compiled (and warm) before timing
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return min(t)


def rel_diff(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def basis4():
    return [Lafortune.modified_phong([0.3 + 0.05 * q] * 3, [10.0 + 15.0 * q]) for q in range(4)]


def row(name, t_new, t_old, diff, unit="ms", scale=1e3):
    print(f"| {name} | {t_old * scale:.2f} {unit} | {t_new * scale:.2f} {unit} | "
          f"{t_old / t_new:.2f}x | {diff:.1e} |")  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lumitexels", type=int, default=15000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    print(f"numba threads {nb.get_num_threads()}; best of {args.repeats}")
    print("| kernel | former | today | speed-up | max rel. difference |")
    print("|---|---|---|---|---|")
    basis = basis4()
    params = np.ascontiguousarray(stack_params(basis), dtype=np.float64)
    for label, samples in (("dense 80-100", (80, 100)), ("sparse 4-8", (4, 8))):
        lt = synthetic_lumitexels(basis, n_lumitexels=args.lumitexels, samples=samples,
                                  n_views=9, seed=1).lumitexels  # fmt: skip
        lum, _ = prepare(lt, None)
        k = lum.size
        for s in (1.0, 0.5):
            g0, h0, c0 = np.empty((k, 4, 4)), np.empty((k, 4)), np.empty(k)

            def old(s=s, g0=g0, h0=h0, c0=c0, lt=lt, lum=lum):
                fused_kernel(lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, lum,
                             params, s, g0, h0, c0)  # fmt: skip

            out = {}

            def new(s=s, lt=lt, out=out):
                out["v"] = normal_equations(lt, params, None, s)

            t_old, t_new = best(old, args.repeats), best(new, args.repeats)
            g, h, c = out["v"]
            diff = max(rel_diff(g, g0), rel_diff(h, h0), rel_diff(c, c0))
            row(f"projection normal equations, {label} ({lt.n_samples} samples), s = {s}",
                t_new, t_old, diff)  # fmt: skip
        t_old = best(lambda lt=lt: highlight_numpy(lt), args.repeats)
        t_new = best(lambda lt=lt: highlight_scores(lt), args.repeats)
        same = np.array_equal(highlight_scores(lt), highlight_numpy(lt))
        row(f"highlight scores, {label} (bit for bit: {same})", t_new, t_old, 0.0 if same else
            rel_diff(highlight_scores(lt), highlight_numpy(lt)))  # fmt: skip

    rng = np.random.default_rng(0)
    ptot, pc, nbas = 48, 4, 4
    wjac, jac = rng.standard_normal((ptot, BATCH)), rng.standard_normal((ptot, BATCH))
    rows = np.array([[q * 12 + c * pc + j for q in range(nbas) for j in range(pc)]
                     for c in range(3)], dtype=np.int64)  # fmt: skip
    reps = 2000
    h_new, h_old = np.zeros((ptot, ptot)), np.zeros((ptot, ptot))
    tiled, dots = gram_loop(gram_tiled), gram_loop(dot_gram)
    t_new = best(lambda: tiled(reps, wjac, jac, rows, 16, h_new), args.repeats)
    t_old = best(lambda: dots(reps, wjac, jac, rows, 16, h_old), args.repeats)
    upper = np.triu(np.ones((ptot, ptot), dtype=bool)) & (h_old != 0)
    row("LM J^T M J of a 512-sample batch, 4 BRDFs x 3 channels (per batch)",
        t_new / reps, t_old / reps, rel_diff(h_new[upper], h_old[upper]), "us", 1e6)  # fmt: skip

    m = BATCH
    uz, zz = rng.random(m), rng.random(m)
    dxy, hm = rng.random(m) - 0.5, (rng.random(m) > 0.1) * 1.0
    p3 = np.array([[0.3, -0.8, 0.9, 20.0], [0.2, -0.7, 0.8, 30.0], [0.1, 0.5, 0.4, 5.0]])
    reps = 20000
    for want in (False, True):
        res = []
        for fn in (batch_channel, branchy_channel):
            pred, jm = np.empty(m), np.zeros((4, m))
            bufs = [np.empty(m) for _ in range(6)]
            loop = channel_loop(fn)
            args_ = (p3, uz, dxy, zz, hm, pred, jm, want, *bufs)
            res.append((best(lambda loop=loop, a=args_: loop(reps, *a), args.repeats),
                        np.concatenate([pred, jm.ravel()])))  # fmt: skip
        (t_new, v_new), (t_old, v_old) = res
        per = reps * m
        row(f"Lafortune lobe of one channel, derivatives {want} (per sample and lobe)",
            t_new / per, t_old / per, rel_diff(v_new, v_old), "ns", 1e9)  # fmt: skip
    print(
        "(the same sums in another order: differences of a few ulp are expected; "
        f"float64 eps {math.ulp(1.0):.1e})"
    )


if __name__ == "__main__":
    main()
