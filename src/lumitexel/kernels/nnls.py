"""Non-negative least squares on small normal equations (Lawson–Hanson), in numba.

The active-set NNLS of the projection (§8, Eq. 12) and of the normal fit's variable
projection (§9): :func:`nnls_normal` solves ``min x^T G x - 2 h^T x, x >= 0`` with a
Cholesky factor of the passive block that grows by one row per entering variable
(:func:`chol_append`) and is rebuilt when variables leave.  A pivot below
:data:`PIVOT_RTOL` times the diagonal counts as rank deficient.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..errors import InputError

__all__ = ["NEGLIGIBLE", "PIVOT_RTOL", "nnls"]

#: Relative pivot below which an active NNLS subsystem counts as rank deficient.
PIVOT_RTOL = 1e-10
#: A basis BRDF whose predicted energy for a lumitexel is below this fraction of the
#: observed energy counts as predicting nothing there (its weight would exceed 1e12).
NEGLIGIBLE = 1e-24


@nb.njit(cache=True, inline="always")
def chol_append(g, idx, npas, chol, invd, rtol_abs):
    """Extend the Cholesky factor of ``G[idx[:npas], idx[:npas]]`` by ``idx[npas]``.

    Returns False (factor unchanged) when the new pivot is at most ``rtol_abs``.
    """
    j = idx[npas]
    d = g[j, j]
    for k in range(npas):
        acc = g[j, idx[k]]
        for l in range(k):
            acc -= chol[npas, l] * chol[k, l]
        acc *= invd[k]
        chol[npas, k] = acc
        d -= acc * acc
    if d <= rtol_abs:
        return False
    r = math.sqrt(d)
    chol[npas, npas] = r
    invd[npas] = 1.0 / r
    return True


@nb.njit(cache=True, inline="always")
def chol_solve(h, idx, npas, chol, invd, y, z):
    """``z[idx[:npas]] = G_PP^-1 h_P`` from the factor (other entries of z untouched)."""
    for a in range(npas):
        acc = h[idx[a]]
        for k in range(a):
            acc -= chol[a, k] * y[k]
        y[a] = acc * invd[a]
    for a in range(npas - 1, -1, -1):
        acc = y[a]
        for k in range(a + 1, npas):
            acc -= chol[k, a] * y[k]
        y[a] = acc * invd[a]
    for a in range(npas):
        z[idx[a]] = y[a]


@nb.njit(cache=True, inline="always")
def drop_negligible(g, h, floor):
    """Take the basis BRDFs that predict (next to) nothing out of ``G x = h``.

    A column with ``G_qq <= floor`` (:data:`NEGLIGIBLE` times the observed energy) would
    need a weight beyond float32 (a lobe's far tail got 1e42): its row and column are
    zeroed, its diagonal set to the largest one and ``h_q`` to 0, so its weight is 0.
    Returns True when every column was dropped.
    """
    m = g.shape[0]
    gmax = 0.0
    for q in range(m):
        gmax = max(gmax, g[q, q])
    dropped = 0
    for q in range(m):
        if g[q, q] <= floor:
            for r in range(m):
                g[q, r] = 0.0
                g[r, q] = 0.0
            g[q, q] = gmax if gmax > 0.0 else 1.0
            h[q] = 0.0
            dropped += 1
    return dropped == m


@nb.njit(cache=True)
def full_rank(g, chol, invd, idx):
    """Cholesky of the whole normal matrix; False if a column is (nearly) dependent.

    Column ``k`` counts as dependent when its pivot is below :data:`PIVOT_RTOL` times
    ``G_kk``, i.e. the sine of its angle to the span of the previous columns is below
    ``1e-5``, or when it is zero.  On success ``chol``/``invd`` hold the factor of G
    (``idx`` = 0..m-1), ready for :func:`chol_solve`.
    """
    m = g.shape[0]
    for k in range(m):
        idx[k] = k
    for k in range(m):
        if g[k, k] <= 0.0 or not chol_append(g, idx, k, chol, invd, PIVOT_RTOL * g[k, k]):
            return False
    return True


@nb.njit(cache=True, inline="always")
def solve_nonnegative(g, h, x, tol, chol, invd, ident, yv, work):
    """NNLS of a full-rank system whose Cholesky factor :func:`full_rank` left in
    ``chol`` / ``invd`` (``ident`` its order): the unconstrained solution where every
    entry is positive (then it is the NNLS one), else :func:`nnls_normal` with ``tol``.
    Returns False where that fails (rank deficient)."""
    m = g.shape[0]
    chol_solve(h, ident, m, chol, invd, yv, x)
    for q in range(m):
        if not x[q] > 0.0:
            return nnls_normal(g, h, x, tol, work)
    return True


@nb.njit(cache=True)
def nnls_work(m):
    """Work arrays of :func:`nnls_normal` (allocate once per thread, not per call)."""
    return (
        np.zeros(m, dtype=np.bool_),
        np.zeros(m),
        np.empty(m),
        np.zeros((m, m)),
        np.empty(m, dtype=np.int64),
        np.empty(m),
        np.empty(m),
    )


@nb.njit(cache=True)
def nnls_normal(g, h, x, tol, work):
    """Lawson–Hanson NNLS on the normal equations: min x^T G x - 2 h^T x, x >= 0.

    The Cholesky factor of the passive block is extended by one row when a variable
    enters and rebuilt when variables leave.  ``work`` comes from :func:`nnls_work`.
    Returns False when the passive subsystem became rank deficient (a pivot below
    :data:`PIVOT_RTOL` times the largest diagonal entry of G).
    """
    m = g.shape[0]
    passive, z, w, chol, idx, y, invd = work
    gmax = 0.0
    for i in range(m):
        x[i] = 0.0
        z[i] = 0.0
        passive[i] = False
        gmax = max(gmax, g[i, i])
    rtol_abs = PIVOT_RTOL * gmax
    npas = 0
    for _outer in range(3 * m + 3):
        # w = h - G x: the negative gradient
        best = -1
        wbest = tol
        for i in range(m):
            if passive[i]:
                continue
            acc = h[i]
            for k in range(m):
                acc -= g[i, k] * x[k]
            if acc > wbest:
                wbest = acc
                best = i
        if best < 0:
            return True
        passive[best] = True
        idx[npas] = best
        if not chol_append(g, idx, npas, chol, invd, rtol_abs):
            return False
        npas += 1
        for _inner in range(3 * m + 3):
            chol_solve(h, idx, npas, chol, invd, y, z)
            feasible = True
            alpha = 1.0
            for a in range(npas):
                i = idx[a]
                if z[i] <= 0.0:
                    feasible = False
                    # x = z = 0 (an entering variable solved to exactly 0, e.g. in a
                    # rank-deficient or underflowing system) does not bound the step;
                    # 0 / 0 here raised ZeroDivisionError, which inside a prange
                    # silently ended that thread's share of the caller's loop
                    if x[i] > z[i]:
                        t = x[i] / (x[i] - z[i])
                        if t < alpha:
                            alpha = t
            if feasible:
                for a in range(npas):
                    x[idx[a]] = z[idx[a]]
                break
            # step towards z, drop the variables that reach zero, refactor
            kept = 0
            for a in range(npas):
                i = idx[a]
                x[i] += alpha * (z[i] - x[i])
                if x[i] <= 1e-15 * (abs(z[i]) + 1e-300):
                    x[i] = 0.0
                    z[i] = 0.0
                    passive[i] = False
                else:
                    idx[kept] = i
                    kept += 1
            npas = 0
            for _a in range(kept):
                if not chol_append(g, idx, npas, chol, invd, rtol_abs):
                    return False
                npas += 1
            if npas == 0:
                break
    return True


@nb.njit(cache=True, parallel=True)
def nnls_many(a, b, x, status):
    for j in nb.prange(a.shape[0]):
        aj = a[j]
        m = aj.shape[1]
        g = aj.T @ aj
        h = aj.T @ b[j]
        gmax = 0.0
        for i in range(m):
            gmax = max(gmax, g[i, i])
        bb = 0.0
        for i in range(b.shape[1]):
            bb += b[j, i] * b[j, i]
        xj = np.empty(m)
        ok = nnls_normal(g, h, xj, 1e-13 * math.sqrt(gmax * bb), nnls_work(m))
        status[j] = 0 if ok else 1
        x[j] = xj


def nnls(a, b):
    """Non-negative least squares ``min |A x - b|, x >= 0`` by the projection kernel's NNLS.

    Parameters
    ----------
    a : (k, rows, m) or (rows, m) float
    b : (k, rows) or (rows,) float

    Returns
    -------
    x : (k, m) or (m,) float64
    ok : (k,) or () bool
        False where the active subsystem was rank deficient.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    single = a.ndim == 2
    if single:
        a, b = a[None], b[None]
    if a.ndim != 3 or b.shape != a.shape[:2]:
        raise InputError(f"nnls: shapes {a.shape} and {b.shape} do not match")
    x = np.empty((a.shape[0], a.shape[2]))
    status = np.empty(a.shape[0], dtype=np.int8)
    nnls_many(np.ascontiguousarray(a), np.ascontiguousarray(b), x, status)
    ok = status == 0
    return (x[0], bool(ok[0])) if single else (x, ok)
