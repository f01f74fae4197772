"""The PFA's variable-projection (Kaufman) Gauss–Newton matrix (kernels/varpro.py).

Checked against independent numpy computations on a tiny problem: the finite-difference
Jacobian of the variable-projection residual ``r(theta) = A(theta) t*(theta) - y``
(``t*`` scipy's NNLS of every lumitexel, the Eq. 6 metric ``M`` by its square root) at a
zero-residual point, where Golub–Pereyra's Jacobian equals Kaufman's ``P_perp J``; and,
with noise, ``(P_perp J)^T M (P_perp J)`` with ``J`` the finite difference of
``A(theta) t`` at fixed weights.
"""

import dataclasses

import numpy as np
import pytest
from scipy.optimize import nnls as scipy_nnls

from lumitexel import Lafortune
from lumitexel.brdf.lafortune import stack_params
from lumitexel.clustering import cluster
from lumitexel.kernels.samples import CHUNK, Problem, prepare
from lumitexel.kernels.varpro import KaufmanProblem
from lumitexel.projection import _pfa, initial_bases, project_weights
from lumitexel.synthetic import varying_lumitexels

BASIS = [
    Lafortune.modified_phong([0.5, 0.1, 0.1], [20.0]),
    Lafortune.modified_phong([0.1, 0.4, 0.1], [60.0]),
    Lafortune.modified_phong([0.1, 0.1, 0.5], [8.0]),
    Lafortune.modified_phong([0.3, 0.3, 0.2], [3.0]),
]
EPS = 1e-6  # central differences: truncation ~EPS^2, rounding ~1e-16 / EPS relative


def _columns(lt, i, params):
    """(3 |L|, nb) predictions of the basis ``params`` for lumitexel ``i`` (RGB rows)."""
    sl = slice(lt.offsets[i], lt.offsets[i + 1])
    nrm = np.repeat(lt.normal[i][None].astype(np.float64), sl.stop - sl.start, axis=0)
    return np.stack([Lafortune.from_params(p).predict(lt.light[sl], lt.view[sl], nrm).ravel()
                     for p in params], axis=1)  # fmt: skip


def _root_m(n, s):
    """``M^(1/2)`` over ``n`` RGB samples: ``I - b 1 1^T`` per sample, ``(1 - 3 b)^2 = s``."""
    b = (1.0 - np.sqrt(s)) / 3.0
    return np.kron(np.eye(n), np.eye(3) - b)


def _tiny(noise, seed=3, size=3):
    """12 lumitexels (8–14 samples) whose samples are positive blends of the first
    ``size`` BRDFs of :data:`BASIS` (4: the kernel's unrolled path), plus ``noise`` times
    Gaussian noise."""
    lt = varying_lumitexels(n_lumitexels=12, seed=seed).lumitexels
    rng = np.random.default_rng(seed)
    params = stack_params(BASIS[:size])
    refl = np.array(lt.reflectance, dtype=np.float64)
    for i in range(lt.n_lumitexels):
        t = rng.uniform(0.3, 1.0, size)
        pred = _columns(lt, i, params) @ t
        pred += noise * np.abs(pred).mean() * rng.normal(size=pred.size)
        refl[lt.offsets[i] : lt.offsets[i + 1]] = pred.reshape(-1, 3)
    return dataclasses.replace(lt, reflectance=refl.astype(np.float32)), params


def _kernel(lt, params, s):
    lum, lum_w = prepare(lt, None)
    w, _, _ = project_weights(lt, params, lum, s)
    chi, g, h_k, _ = KaufmanProblem(lt, lum, lum_w, s, CHUNK, blend=w).evaluate(params, 1)
    chi0, g0, h0, _ = Problem(lt, lum, lum_w, s, CHUNK, blend=w).evaluate(params, 1)
    np.testing.assert_allclose(chi, chi0, rtol=1e-12)  # chi and the gradient: Problem's
    np.testing.assert_allclose(g, g0, rtol=0, atol=1e-12 * np.abs(g0).max())
    return w, h_k, h0


@pytest.mark.parametrize("s, size", [(1.0, 3), (0.5, 4)])
def test_kaufman_matrix_is_the_gauss_newton_matrix_of_the_projected_residual(s, size):
    """Zero residual: ``J_FD^T J_FD`` of the weighted variable-projection residual (NNLS
    re-solved at every difference point) is the kernel's ``H_K``, not the fixed-weight
    ``H`` (which differs by ~10-40 % of its largest entry here)."""
    lt, params = _tiny(0.0, size=size)
    w, h_k, h0 = _kernel(lt, params, s)
    assert np.all(w > 0)  # every weight free: the NNLS's free set stays put under EPS
    ptot = params.size
    h_fd = np.zeros((ptot, ptot))
    for i in range(lt.n_lumitexels):
        y = lt.reflectance[lt.offsets[i] : lt.offsets[i + 1]].astype(np.float64).ravel()
        n = y.size // 3
        root = _root_m(n, s) / np.sqrt(n)  # weight 1 / |L| of Eq. 8

        def residual(p, i=i, root=root, y=y):
            a = root @ _columns(lt, i, p)
            return a @ scipy_nnls(a, root @ y)[0] - root @ y

        jac = np.empty((root.shape[0], ptot))
        for k in range(ptot):
            d = np.zeros(ptot)
            d[k] = EPS
            d = d.reshape(params.shape)
            jac[:, k] = (residual(params + d) - residual(params - d)) / (2 * EPS)
        h_fd += jac.T @ jac
    scale = np.abs(h_fd).max()
    assert np.abs(h_fd - h0).max() > 0.05 * scale  # the test tells the two matrices apart
    np.testing.assert_allclose(h_k, h_fd, rtol=0, atol=1e-6 * scale)


@pytest.mark.parametrize("s, size", [(0.7, 3), (1.0, 4)])
def test_kaufman_matrix_with_residuals_and_zero_weights(s, size):
    """Noisy samples (some NNLS weights at 0): the kernel's ``H_K`` equals
    ``sum_L (P_perp J)^T M (P_perp J) / |L|`` in numpy, ``P_perp`` the M-orthogonal
    projector off the free columns, ``J`` the finite difference of ``A(theta) t``."""
    lt, params = _tiny(0.6, seed=5, size=size)
    w, h_k, _ = _kernel(lt, params, s)
    assert np.any(w == 0) and np.all(np.any(w > 0, axis=1))
    ptot = params.size
    ref = np.zeros((ptot, ptot))
    for i in range(lt.n_lumitexels):
        n = lt.offsets[i + 1] - lt.offsets[i]
        m = _root_m(n, s) @ _root_m(n, s)
        t, free = w[i], w[i] > 0
        jac = np.empty((3 * n, ptot))
        for k in range(ptot):
            d = np.zeros(ptot)
            d[k] = EPS
            d = d.reshape(params.shape)
            jac[:, k] = (_columns(lt, i, params + d) - _columns(lt, i, params - d)) @ t / (2 * EPS)
        af = _columns(lt, i, params)[:, free]
        perp = np.eye(3 * n) - af @ np.linalg.solve(af.T @ m @ af, af.T @ m)
        ref += (perp @ jac).T @ m @ (perp @ jac) / n
    np.testing.assert_allclose(h_k, ref, rtol=0, atol=1e-6 * np.abs(ref).max())


def test_pfa_with_the_kaufman_step_descends_monotonically():
    """Every accepted Kaufman step lowers the objective, which is the Eq. 6 sum of the
    re-projection (as the fixed step's, test_projection.py), and ends below the start."""
    lt = varying_lumitexels(n_lumitexels=800, seed=2).lumitexels
    c = cluster(lt, 2)
    bases = initial_bases(lt, c, basis_size=4)
    idx = np.flatnonzero(c.labels == 0)
    start = float(np.sum(project_weights(lt, bases[0], idx)[1]))
    new, history, iterations = _pfa(lt, idx, bases[0], 1.0, 8, step="kaufman")
    assert iterations <= 8 and len(history) >= 2
    assert start > history[0] and all(a > b for a, b in zip(history, history[1:], strict=False))
    np.testing.assert_allclose(history[-1], np.sum(project_weights(lt, new, idx)[1]), rtol=1e-9)
