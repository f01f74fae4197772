"""DiLiGenT real photographs (../shared/data/DiLiGenT): the light intensities, the frames
and the per-light scale estimate, on a subsampled ball (fast: Lambertian only)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lumitexel.baselines import woodham
from lumitexel.photometric import load_photometric_stereo, photometric_lumitexels
from lumitexel.robust import light_scales, scale_lights

BALL = Path(__file__).resolve().parents[2] / "shared" / "data" / "DiLiGenT" / "ballPNG"
pytestmark = pytest.mark.skipif(
    not (BALL / "light_directions.txt").is_file(),
    reason=f"{BALL}: DiLiGenT data absent (../shared not mounted)",
)


def load(stride=3, quantization="auto"):
    ps = load_photometric_stereo(BALL, quantization=quantization)
    rows, cols = np.indices(ps.mask.shape)
    ps.mask &= (rows % stride == 0) & (cols % stride == 0)
    return ps


def lumitexels(ps):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return photometric_lumitexels(ps, normals="flat")


def errors(lt, ps, normals):
    gt = ps.normals[lt.texel[:, 1].astype(int), lt.texel[:, 0].astype(int)]
    return np.degrees(np.arccos(np.clip(np.sum(normals * gt, axis=1), -1, 1)))


def test_samples_are_pixels_divided_by_the_light_intensity():
    # the 8-bit copies are the 16-bit originals shifted right by 8 bits: by default a
    # code c is read as its interval's mean (c + 1/2) / 256, with "round" as c / 255
    rows = np.loadtxt(BALL / "light_intensities.txt")  # RGB per light
    for quantization, value in (("auto", lambda c: np.where(c > 0, (c + 0.5) / 256, 0.0)),
                                ("round", lambda c: c / 255.0)):  # fmt: skip
        ps = load(quantization=quantization)
        lt = lumitexels(ps)
        pick = np.random.default_rng(0).choice(lt.n_samples, 50, replace=False)
        owner = lt.sample_lumitexel()
        for i in pick:
            j = int(lt.image[i])
            col, row = lt.texel[owner[i]].astype(int)
            with Image.open(BALL / f"{j + 1:03d}.png") as im:  # read independently (Pillow)
                px = value(np.asarray(im.convert("RGB"), dtype=np.float64)[row, col])
            np.testing.assert_allclose(lt.reflectance[i], px / rows[j], rtol=1e-6)


def test_truncated_codes_lower_the_lambertian_error():
    # reading the shifted copies' codes as c / 255 biases the dark (grazing) samples low
    # and tilts least-squares normals towards the bright lights; against Normal_gt
    err = {}
    for q in ("auto", "round"):
        ps = load(quantization=q)
        lt = lumitexels(ps)
        err[q] = errors(lt, ps, woodham(lt)[0]).mean()
    # measured on every 3rd pixel: 2.88 against 3.48 degrees (every 2nd: 2.93 / 3.53)
    assert err["auto"] < err["round"] - 0.4, err


def test_woodham_on_the_ball_and_the_intensities_matter():
    ps = load()
    lt = lumitexels(ps)
    err = errors(lt, ps, woodham(lt)[0])
    # README: least squares on the whole crop 4.61 degrees mean (published 16-bit: 4.10)
    assert err.mean() < 5.0
    ps.intensities = np.ones_like(ps.intensities)
    err_ones = errors(lumitexels(ps), ps, woodham(lumitexels(ps))[0])
    assert err_ones.mean() > 3 * err.mean()  # the intensities vary by 47 % (std / mean)


def lambert_pred(lt):
    n, albedo, _ = woodham(lt)
    owner = lt.sample_lumitexel()
    cos = np.maximum(np.einsum("ij,ij->i", lt.light, n[owner]), 0.0)
    return albedo[owner] * cos[:, None], n


def test_per_light_scales_recover_the_calibrated_intensities():
    """With the intensities withheld, alternating a Lambertian fit and the per-light
    least-squares scales recovers them (up to the overall scale) and the normals."""
    ps = load()
    true = ps.intensities / ps.intensities.mean(axis=0)
    ps.intensities = np.ones_like(ps.intensities)
    raw = lumitexels(ps)
    lt, total = raw, np.ones((raw.image.max() + 1, 3))
    for _ in range(8):
        pred, _ = lambert_pred(lt)
        total = total * light_scales(lt, pred)
        total /= total.mean(axis=0)
        lt = scale_lights(raw, total)
    ratio = total / true
    ratio /= ratio.mean(axis=0)
    # measured: 7.9 % mean deviation (a slow drift along the light sequence, the
    # near-ambiguity of per-light scales and normals), from 37 % of the unit guess
    assert np.abs(ratio - 1).mean() < 0.1
    assert np.abs(1 / true - 1).mean() > 0.3
    _, n = lambert_pred(lt)
    # measured 7.8 degrees: 17.5 with the unit intensities, 3.5 with the calibrated ones
    assert errors(lt, ps, n).mean() < 9.0


def test_min_code_drops_the_dark_samples():
    ps = load()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        all_ = photometric_lumitexels(ps, normals="flat")
        dark = photometric_lumitexels(ps, normals="flat", min_code=3)
    codes = np.rint(all_.reflectance * ps.intensities[all_.image] * 255).max(axis=1)
    assert (codes < 3).sum() > 100  # the 8-bit crops have dark samples
    assert dark.n_samples == int((codes >= 3).sum())
    assert np.rint(dark.reflectance * ps.intensities[dark.image] * 255).max(axis=1).min() >= 3
