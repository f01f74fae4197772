"""Synthetic lumitexel sets with known BRDFs: the paper's §11 experiment and test data.

Lumitexels lie on a spherical cap (so that local directions vary from point to point),
materials occupy azimuthal sectors, each sample sees the point from one of a few fixed
view directions under a random light direction, and multiplicative noise "up to" a
given fraction is added (uniform in ``[-noise, +noise]``).

Reliable classification needs part of a highlight in at least one sample of every
lumitexel (§11, last paragraph); ``highlight_samples`` of each lumitexel's samples
therefore have their light drawn within ``highlight_cone`` of the mirror direction of
the view, the rest uniformly over the visible hemisphere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .brdf.lafortune import Lafortune
from .errors import InputError
from .lumitexels import LumitexelSet

__all__ = ["SyntheticSet", "paper_five_materials", "synthetic_lumitexels"]

#: The five BRDFs of the paper's synthetic experiment (§11).
PAPER_RHO_D = (0.15, 0.3, 0.1)
PAPER_EXPONENTS = (36.2, 42.2, 48.2, 54.2, 60.2)


@dataclass
class SyntheticSet:
    """A synthetic lumitexel set with its ground truth.

    Attributes
    ----------
    lumitexels : LumitexelSet
    labels : (n,) int32
        True material of each lumitexel.
    brdfs : list of Lafortune
        The true BRDFs, indexed by ``labels``.
    """

    lumitexels: LumitexelSet
    labels: np.ndarray
    brdfs: list


def _unit(a):
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def _cone(axis, half_angle, rng):
    """Uniform directions within ``half_angle`` of the unit vectors ``axis`` (m, 3)."""
    m = axis.shape[0]
    cos_t = 1.0 - rng.random(m) * (1.0 - math.cos(half_angle))
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t**2))
    phi = rng.random(m) * 2.0 * math.pi
    helper = np.where(np.abs(axis[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t = _unit(np.cross(axis, helper))
    b = np.cross(axis, t)
    return _unit(
        cos_t[:, None] * axis
        + sin_t[:, None] * (np.cos(phi)[:, None] * t + np.sin(phi)[:, None] * b)
    )


def synthetic_lumitexels(
    brdfs,
    n_lumitexels: int = 4200,
    samples: tuple[int, int] = (8, 14),
    n_views: int = 5,
    noise: float = 0.05,
    highlight_samples: int = 1,
    highlight_cone: float = math.radians(6.0),
    cap_angle: float = math.radians(60.0),
    min_cos: float = 0.1,
    layout: str = "sectors",
    seed: int = 0,
) -> SyntheticSet:
    """Lumitexels on a spherical cap, one material per region, with known BRDFs.

    Parameters
    ----------
    brdfs : list of Lafortune
        The materials.
    n_lumitexels : int
    samples : (int, int)
        Inclusive range of samples per lumitexel (uniform).
    n_views : int
        Number of fixed view directions (one at the zenith, the rest on a 35° ring).
    noise : float
        Multiplicative noise bound: ``r (1 + U(-noise, noise))``.
    highlight_samples : int
        Samples per lumitexel lit from within ``highlight_cone`` of the mirror direction.
    cap_angle : float
        Polar half-angle of the spherical cap holding the points (radians).
    min_cos : float
        Smallest cosine of light and view with the normal.
    layout : {"sectors", "random"}
        Materials as azimuthal sectors of the cap, or drawn independently per point.
    seed : int

    Returns
    -------
    SyntheticSet
    """
    brdfs = list(brdfs)
    if not brdfs:
        raise InputError("synthetic_lumitexels: no BRDFs given")
    lo, hi = int(samples[0]), int(samples[1])
    if lo < 1 or hi < lo:
        raise InputError(f"samples must be a range (lo, hi) with 1 <= lo <= hi, got {samples}")
    rng = np.random.default_rng(seed)
    n = int(n_lumitexels)
    # points on the cap, uniform in area
    cos_t = 1.0 - rng.random(n) * (1.0 - math.cos(cap_angle))
    phi = rng.random(n) * 2.0 * math.pi
    sin_t = np.sqrt(1.0 - cos_t**2)
    normal = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)
    k = len(brdfs)
    if layout == "sectors":
        labels = np.minimum((phi / (2.0 * math.pi) * k).astype(np.int32), k - 1)
    elif layout == "random":
        labels = rng.integers(0, k, n).astype(np.int32)
    else:
        raise InputError(f"layout must be 'sectors' or 'random', got {layout!r}")
    # view directions: zenith plus a ring
    views = [np.array([0.0, 0.0, 1.0])]
    for j in range(n_views - 1):
        a = 2.0 * math.pi * j / max(n_views - 1, 1)
        views.append(
            np.array([math.sin(0.6) * math.cos(a), math.sin(0.6) * math.sin(a), math.cos(0.6)])
        )
    views = np.array(views)
    counts = rng.integers(lo, hi + 1, n)
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    s_total = int(offsets[-1])
    owner = np.repeat(np.arange(n), counts)
    nrm = normal[owner]
    # views: random among those visible from each point
    vis = normal @ views.T > min_cos + 0.05
    vis[~vis.any(axis=1), 0] = True
    pick = rng.random((s_total, views.shape[0])) * vis[owner]
    view = views[np.argmax(pick, axis=1)]
    # lights: uniform over the visible hemisphere, a few near the mirror direction
    light = _cone(nrm, math.acos(min_cos), rng)
    first = np.arange(s_total) - offsets[owner] < highlight_samples
    mirror = _unit(2.0 * np.sum(view * nrm, axis=1, keepdims=True) * nrm - view)
    light[first] = _cone(mirror[first], highlight_cone, rng)
    bad = np.sum(light * nrm, axis=1) < min_cos
    light[bad] = _cone(nrm[bad], math.acos(min_cos), rng)  # keep lights above the horizon
    light = light.astype(np.float32)
    view = view.astype(np.float32)
    nrm32 = normal.astype(np.float32)
    refl = np.empty((s_total, 3))
    for j, b in enumerate(brdfs):
        sel = labels[owner] == j
        refl[sel] = b.predict(light[sel], view[sel], nrm32[owner[sel]])
    refl *= 1.0 + rng.uniform(-noise, noise, refl.shape)
    lts = LumitexelSet(
        offsets=offsets,
        position=normal,
        normal=nrm32,
        light=light,
        view=view,
        reflectance=refl.astype(np.float32),
    )
    return SyntheticSet(lts, labels, brdfs)


def paper_brdfs() -> list[Lafortune]:
    """The five modified-Phong Lafortune BRDFs of §11 (same colour, different N)."""
    return [Lafortune.modified_phong(PAPER_RHO_D, [n]) for n in PAPER_EXPONENTS]


def paper_five_materials(seed: int = 0, noise: float = 0.05, n_lumitexels: int = 4200):
    """The paper's synthetic experiment (§11): ~46 000 samples, ~11 per lumitexel."""
    return synthetic_lumitexels(paper_brdfs(), n_lumitexels=n_lumitexels, noise=noise, seed=seed)
