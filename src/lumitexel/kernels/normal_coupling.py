"""Spatially coupled normals: colour-ordered block Gauss–Seidel over a neighbour graph.

Minimizes, over the unit normals ``n_L`` of the lumitexels (and, eliminated by NNLS at
every trial normal as in :mod:`lumitexel.kernels.normal_fit`, their basis weights),

    sum_L E_L(n_L) + sum_{L~L'} lam |d_L - d_L'|^2 + sum_L mu_L |d_L|^2,
    d_L = n_L - m_L

(``E_L`` the Eq. 6 error of lumitexel ``L``'s samples, ``m_L`` its mesh normal, so
``d_L`` is the perturbation the normal map adds to the mesh; each edge once, ``lam``
the same on both of its ends).  With the neighbours held fixed, lumitexel ``L``'s part
is ``E_L(n) + K_L |n - p_L|^2 + const`` with ``K_L = lam_L deg_L + mu_L`` and
``p_L = m_L + lam_L sum_{L'~L} d_L' / K_L``: the independent fit's variable-projection
LM (:func:`~lumitexel.kernels.normal_fit.vp_lm`) with that quadratic pull added
(:func:`~lumitexel.kernels.normal_fit.add_prior`).  Its LM accepts only steps that
lower it, so every block step lowers the total and the sweeps converge (to a local
minimum).  The blocks of one colour of a greedy colouring
(:func:`lumitexel.kernels.smooth.greedy_colours`) share no edge, so they are solved in
parallel, and the result does not depend on the number of threads.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .normal_fit import (
    NBLOCK,
    add_prior,
    fit_buffers,
    frame3,
    load_samples,
    most_samples,
    vp_eval,
    vp_lm,
    whitening,
)

__all__ = ["coupled_sweep", "data_curvature"]


@nb.njit(cache=True, parallel=True)
def coupled_sweep(
    offsets, mesh_n, light, view, refl, sweight, basis_idx, rhos, lobs, s, cos_max, max_iter,
    ftol, xtol, free, nbr_off, nbr_idx, lam, mu, order, a, b, normals, weights, changed,
    solved, step,
):  # fmt: skip
    """One colour of a Gauss–Seidel sweep: lumitexels ``order[a:b]`` (no two adjacent).

    ``mesh_n`` (n, 3) unit mesh normals; ``normals`` (n, 3) the current normals and
    ``weights`` (n, m) their NNLS weights, updated in place; ``lam``, ``mu`` (n,) the
    absolute coupling and mesh-normal pull of each lumitexel; ``nbr_off``, ``nbr_idx``
    the symmetric CSR neighbour lists.  A lumitexel with ``K_L = 0`` or no samples, or
    whose current normal faces away from one of its samples, is left as it is.  One whose
    samples do not pin its normal down (``free[i]`` False: too few samples, or the
    independent fit was not significantly better than the mesh normal; its free weights
    fit its samples under almost any normal, and with a weak coupling LM drifts to where
    a scale fitted to them explodes) has its data term left out: its block takes
    ``normalize(p_L)`` (its neighbours' mean perturbation, with the prior's pull), where
    that lies within ``cos_max`` of the mesh normal and faces all its samples.

    ``changed`` (n,) int64: the ``step`` at which a lumitexel's normal last moved by more
    than ``xtol``; ``solved`` (n,): the step of its last solve (-1: never).  A lumitexel
    solved before none of whose neighbours has moved since is skipped (its solve would
    return the same normal to within the LM's tolerance), so the later sweeps cost only
    where the normals still change.
    """
    gamma = whitening(s)
    nbas = rhos.shape[1] // 3
    k = b - a
    maxs = most_samples(offsets, order[a:b], 1)
    nblocks = (k + NBLOCK - 1) // NBLOCK
    for blk in nb.prange(nblocks):
        lt, vw, yw, sq, wk, st = fit_buffers(maxs, nbas, lobs.shape[2])
        n = np.empty(3)
        n0 = np.empty(3)
        pt = np.empty(3)
        w = np.empty(nbas)
        for jj in range(a + blk * NBLOCK, min(a + (blk + 1) * NBLOCK, b)):
            i = order[jj]
            o = offsets[i]
            ns = offsets[i + 1] - o
            deg = nbr_off[i + 1] - nbr_off[i]
            kp = lam[i] * deg + mu[i]
            if ns == 0 or not kp > 0.0:
                continue
            if solved[i] >= 0:
                stale = False
                for e in range(nbr_off[i], nbr_off[i + 1]):
                    stale = stale or changed[nbr_idx[e]] > solved[i]
                if not stale:
                    continue
            solved[i] = step
            for d in range(3):
                n0[d] = mesh_n[i, d]
                n[d] = normals[i, d]
                acc = 0.0
                for e in range(nbr_off[i], nbr_off[i + 1]):
                    j = nbr_idx[e]
                    acc += normals[j, d] - mesh_n[j, d]
                pt[d] = n0[d] + lam[i] * acc / kp
            if not free[i]:  # the pull alone: n = normalize(p)
                pn = math.sqrt(pt[0] ** 2 + pt[1] ** 2 + pt[2] ** 2)
                ok = pn > 0.0
                for d in range(3):
                    n[d] = pt[d] / pn if ok else n0[d]
                ok = ok and n[0] * n0[0] + n[1] * n0[1] + n[2] * n0[2] >= cos_max
                for j in range(o, o + ns):
                    ok = ok and light[j, 0] * n[0] + light[j, 1] * n[1] + light[j, 2] * n[2] > 0.0
                    ok = ok and view[j, 0] * n[0] + view[j, 1] * n[1] + view[j, 2] * n[2] > 0.0
                if not ok:
                    continue
            else:
                rho = rhos[basis_idx[i]]
                lob = lobs[basis_idx[i]]
                load_samples(o, ns, light, view, refl, sweight, gamma, lt, vw, yw, sq)
                t1, t2 = st.t1, st.t2
                t1[0], t1[1], t1[2], t2[0], t2[1], t2[2] = frame3(n[0], n[1], n[2])
                e = vp_eval(rho, lob, n, t1, t2, lt, vw, yw, sq, ns, gamma, w, st.hh, st.gg, wk)
                if e < 0.0:
                    continue
                e += add_prior(kp, pt, n, t1, t2, st.hh, st.gg)
                vp_lm(rho, lob, n, w, e, n0, lt, vw, yw, sq, ns, gamma, cos_max, max_iter, ftol,
                      xtol, wk, st, kp, pt)  # fmt: skip
                for q in range(nbas):
                    weights[i, q] = w[q]
            dn = 0.0
            for d in range(3):
                dn += (n[d] - normals[i, d]) ** 2
                normals[i, d] = n[d]
            if dn > xtol * xtol:
                changed[i] = step


@nb.njit(cache=True, parallel=True)
def data_curvature(offsets, normals, light, view, refl, sweight, basis_idx, rhos, lobs, s, out):
    """``out[i]``: half the trace of lumitexel ``i``'s Gauss–Newton matrix of the Eq. 6
    error over its two normal parameters at ``normals[i]`` (NaN where that normal faces
    away from a sample or there is none): the stiffness the coupling is measured in."""
    gamma = whitening(s)
    nbas = rhos.shape[1] // 3
    n_lt = offsets.size - 1
    maxs = 1
    for i in range(n_lt):
        maxs = max(maxs, offsets[i + 1] - offsets[i])
    nblocks = (n_lt + NBLOCK - 1) // NBLOCK
    for blk in nb.prange(nblocks):
        lt, vw, yw, sq, wk, st = fit_buffers(maxs, nbas, lobs.shape[2])
        n = np.empty(3)
        w = np.empty(nbas)
        for i in range(blk * NBLOCK, min((blk + 1) * NBLOCK, n_lt)):
            o = offsets[i]
            ns = offsets[i + 1] - o
            out[i] = math.nan
            if ns == 0:
                continue
            for d in range(3):
                n[d] = normals[i, d]
            load_samples(o, ns, light, view, refl, sweight, gamma, lt, vw, yw, sq)
            st.t1[0], st.t1[1], st.t1[2], st.t2[0], st.t2[1], st.t2[2] = frame3(n[0], n[1], n[2])
            rho = rhos[basis_idx[i]]
            lob = lobs[basis_idx[i]]
            e = vp_eval(rho, lob, n, st.t1, st.t2, lt, vw, yw, sq, ns, gamma, w, st.hh, st.gg, wk)
            if e >= 0.0:
                out[i] = 0.5 * (st.hh[0, 0] + st.hh[1, 1])
