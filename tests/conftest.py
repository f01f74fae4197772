"""Shared fixtures: small synthetic lumitexel sets with known BRDFs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lumitexel import Lafortune, LumitexelSet

SHARED = Path(__file__).resolve().parents[2] / "shared"


def random_hemisphere(normal, rng, min_cos=0.1):
    """Unit directions with ``d . n >= min_cos`` for each row of ``normal``."""
    out = np.empty_like(normal)
    todo = np.ones(normal.shape[0], dtype=bool)
    while todo.any():
        d = rng.normal(size=(todo.sum(), 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ok = np.einsum("ij,ij->i", d, normal[todo]) >= min_cos
        idx = np.flatnonzero(todo)[ok]
        out[idx] = d[ok]
        todo[idx] = False
    return out


def make_set(brdf: Lafortune, n=400, k=10, seed=0, noise=0.0):
    """Lumitexels with random normals (upper hemisphere) and random lights/views."""
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    nrm[:, 2] = np.abs(nrm[:, 2]) + 1.0
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = nrm.astype(np.float32).astype(np.float64)
    per = np.repeat(nrm, k, axis=0)
    light = random_hemisphere(per, rng).astype(np.float32)
    view = random_hemisphere(per, rng)
    # put a third of the lights near the mirror direction so the lobe is sampled
    mirror = 2.0 * np.einsum("ij,ij->i", view, per)[:, None] * per - view
    near = rng.random(per.shape[0]) < 0.35
    jitter = mirror[near] + 0.15 * rng.normal(size=(near.sum(), 3))
    jitter /= np.linalg.norm(jitter, axis=1, keepdims=True)
    ok = np.einsum("ij,ij->i", jitter, per[near]) > 0.1
    light[np.flatnonzero(near)[ok]] = jitter[ok]
    view = view.astype(np.float32)
    refl = brdf.predict(light, view, per)
    if noise:
        refl *= 1.0 + rng.uniform(-noise, noise, refl.shape)
    return LumitexelSet(
        offsets=np.arange(0, n * k + 1, k),
        position=nrm,
        normal=nrm,
        light=light,
        view=view,
        reflectance=refl,
    )


def imaged_varying():
    """The varying set (1500 lumitexels, 3-6 samples each, seed 2) with 8 "views": every
    sample gets the id of the image it came from; and its clustering into 3."""
    from lumitexel.clustering import cluster
    from lumitexel.synthetic import varying_lumitexels

    vs = varying_lumitexels(n_lumitexels=1500, samples=(3, 6), seed=2)
    lt = vs.lumitexels
    lt.image = np.random.default_rng(5).integers(0, 8, lt.n_samples).astype(np.int32)
    return vs, cluster(lt, 3)


@pytest.fixture
def phong20():
    return Lafortune.modified_phong([0.15, 0.3, 0.1], [20.0])


@pytest.fixture
def small_set(phong20):
    return make_set(phong20, n=300, k=10, seed=1)
