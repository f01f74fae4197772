"""Photometric-stereo baselines in the lumitexel framework (paper §3.4).

- :func:`woodham`: Lambertian photometric stereo (Woodham 1980).  Per lumitexel the
  albedo-scaled normal ``g = rho n`` solves ``min sum_i (l_i . g - y_i)^2`` with ``y``
  the mean of the three channels of each sample (samples already hold the cosine,
  ``r = rho (l . n)`` for a Lambertian surface); ``n = g / |g|``.
- :func:`rushmeier`: Rushmeier et al. 1997: the same after discarding the brightest
  ``discard`` fraction of each lumitexel's samples (highlights).

The albedo per channel is the least-squares ``rho_c`` of ``r_c = rho_c (l . n)`` over
the samples used, in the units of the Lafortune ``rho_d``.  Lumitexels with fewer than
``min_samples`` usable samples, or whose lights are (nearly) coplanar, keep their
given normal (``ok`` is False).

They serve as references in the normal-map benchmark and as start normals where no
mesh normal exists (single-view photometric-stereo data).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .errors import InputError
from .lumitexels import LumitexelSet

__all__ = ["rushmeier", "woodham"]

#: Smallest pivot of the 3x3 light matrix, relative to its trace, for a valid solve.
COPLANAR_RTOL = 1e-6


@nb.njit(cache=True, parallel=True)
def _lambertian(offsets, normal, light, refl, discard, min_samples, out_n, out_a, ok):
    n = offsets.shape[0] - 1
    for l in nb.prange(n):
        a0 = offsets[l]
        ns = offsets[l + 1] - a0
        y = np.empty(ns)
        for j in range(ns):
            y[j] = (np.float64(refl[a0 + j, 0]) + refl[a0 + j, 1] + refl[a0 + j, 2]) / 3.0
        order = np.argsort(y)
        drop = int(math.ceil(discard * ns)) if discard > 0.0 else 0
        keep = ns - drop
        for d in range(3):
            out_n[l, d] = normal[l, d]
            out_a[l, d] = 0.0
        ok[l] = False
        if keep < min_samples:
            continue
        m = np.zeros((3, 3))
        b = np.zeros(3)
        for jj in range(keep):
            j = order[jj]
            for p in range(3):
                lp = np.float64(light[a0 + j, p])
                b[p] += lp * y[j]
                for q in range(3):
                    m[p, q] += lp * light[a0 + j, q]
        # Cholesky of the 3x3 light matrix; (nearly) coplanar lights fail
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        c = np.zeros((3, 3))
        good = True
        for p in range(3):
            for q in range(p + 1):
                acc = m[p, q]
                for k in range(q):
                    acc -= c[p, k] * c[q, k]
                if p == q:
                    if acc <= COPLANAR_RTOL * tr:
                        good = False
                        break
                    c[p, p] = math.sqrt(acc)
                else:
                    c[p, q] = acc / c[q, q]
            if not good:
                break
        if not good:
            continue
        z = np.empty(3)
        for p in range(3):
            acc = b[p]
            for k in range(p):
                acc -= c[p, k] * z[k]
            z[p] = acc / c[p, p]
        g = np.empty(3)
        for p in range(2, -1, -1):
            acc = z[p]
            for k in range(p + 1, 3):
                acc -= c[k, p] * g[k]
            g[p] = acc / c[p, p]
        gn = math.sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2)
        if gn <= 0.0:
            continue
        for d in range(3):
            out_n[l, d] = g[d] / gn
        num = np.zeros(3)
        den = 0.0
        for jj in range(keep):
            j = order[jj]
            s = 0.0
            for d in range(3):
                s += light[a0 + j, d] * out_n[l, d]
            den += s * s
            for d in range(3):
                num[d] += s * refl[a0 + j, d]
        for d in range(3):
            out_a[l, d] = num[d] / den if den > 0.0 else 0.0
        ok[l] = True


def _run(lumitexels, discard, min_samples):
    if not isinstance(lumitexels, LumitexelSet):
        raise InputError(f"expected a LumitexelSet, got {type(lumitexels).__name__}")
    if not 0.0 <= discard < 1.0:
        raise InputError(f"discard must be in [0, 1), got {discard}")
    if min_samples < 3:
        raise InputError(f"min_samples must be >= 3 (three unknowns), got {min_samples}")
    lt = lumitexels
    n = lt.n_lumitexels
    normals = np.empty((n, 3))
    albedo = np.empty((n, 3))
    ok = np.empty(n, dtype=np.bool_)
    _lambertian(lt.offsets, lt.normal, lt.light, lt.reflectance, float(discard), int(min_samples),
                normals, albedo, ok)  # fmt: skip
    return normals, albedo, ok


def woodham(lumitexels: LumitexelSet, min_samples: int = 3):
    """Lambertian photometric stereo per lumitexel.

    Returns
    -------
    normals : (n, 3) float64
        Unit normals (the given normal where ``ok`` is False).
    albedo : (n, 3) float64
    ok : (n,) bool

    References
    ----------
    R. J. Woodham. Photometric method for determining surface orientation from multiple
    images. Optical Engineering 19(1), 1980.
    """
    return _run(lumitexels, 0.0, min_samples)


def rushmeier(lumitexels: LumitexelSet, discard: float = 0.25, min_samples: int = 3):
    """Lambertian photometric stereo after discarding the brightest samples (§3.4).

    Parameters
    ----------
    discard : float
        Fraction of each lumitexel's samples dropped, brightest first (rounded up).

    References
    ----------
    H. Rushmeier, G. Taubin, A. Guéziec. Applying shape from lighting variation to bump
    map capture. Eurographics Rendering Workshop 1997.
    """
    return _run(lumitexels, discard, min_samples)
