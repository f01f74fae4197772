"""The model checks of every BRDF: closed form, reciprocity, energy bounds (GGX)."""

import math

import numpy as np
import pytest

from lumitexel import InputError
from lumitexel.brdf import GGX, from_json


def _hemi(rng, m):
    d = rng.normal(size=(m, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.05
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_closed_form_at_normal_incidence():
    b = GGX([0.2, 0.3, 0.4], 1.0, alpha=0.3, f0=0.05)
    u = np.array([[0.0, 0.0, 1.0]])
    f = b.evaluate_local(u, u)
    # h = n: D = 1/(pi alpha^2), F = f0, G = 1: spec = 1 / (4 pi alpha^2) f0
    np.testing.assert_allclose(
        f, np.array([[0.2, 0.3, 0.4]]) / math.pi + 0.05 / (4 * math.pi * 0.09)
    )


def test_reciprocity_and_json():
    rng = np.random.default_rng(0)
    b = GGX([0.2, 0.3, 0.4], [0.5, 0.6, 0.7], alpha=0.2)
    u, v = _hemi(rng, 500), _hemi(rng, 500)
    np.testing.assert_allclose(b.evaluate_local(u, v), b.evaluate_local(v, u), rtol=1e-12)
    back = from_json(b.to_json())
    np.testing.assert_array_equal(back.evaluate_local(u, v), b.evaluate_local(u, v))
    with pytest.raises(InputError, match="alpha"):
        GGX([0.1, 0.1, 0.1], 1.0, alpha=0.0)


def test_energy_bound():
    # directional albedo of the specular lobe with F = 1 never exceeds 1 (Smith G)
    b = GGX([0.0, 0.0, 0.0], 1.0, alpha=0.4, f0=1.0)
    n_t, n_p = 400, 400
    mu = (np.arange(n_t) + 0.5) / n_t
    phi = (np.arange(n_p) + 0.5) / n_p * 2 * math.pi
    mu, phi = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - mu**2)
    v = np.stack([s * np.cos(phi), s * np.sin(phi), mu], axis=-1).reshape(-1, 3)
    for theta in (0.0, 0.8, 1.3):
        u = np.array([math.sin(theta), 0, math.cos(theta)])
        f = b.evaluate_local(np.broadcast_to(u, v.shape), v)
        albedo = (f[:, 0] * v[:, 2]).sum() / n_t * (2 * math.pi / n_p)
        assert 0.5 < albedo <= 1.0 + 1e-3
    # the Lambertian part alone: albedo rho_d
    d = GGX([0.5, 0.5, 0.5], 0.0, alpha=0.5)
    f = d.evaluate_local(np.broadcast_to([0, 0, 1.0], v.shape), v)
    np.testing.assert_allclose(
        (f[:, 0] * v[:, 2]).sum() / n_t * (2 * math.pi / n_p), 0.5, rtol=1e-3
    )
