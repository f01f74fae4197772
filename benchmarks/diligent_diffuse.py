"""How far DiLiGenT's matte parts are from Lambert's cosine, measured under the true normals.

For each object (the shared DiLiGenT folders), every sample of a pixel away from its
highlight (the half vector more than ``--half-angle`` degrees, default 25, from the true
normal of ``Normal_gt.mat``) is divided by ``albedo cos(theta_i)``: ``theta_i`` the angle
of the light from the true normal, the albedo that pixel's mean of ``obs / cos(theta_i)``
over its samples lit within 37 degrees of the normal (``cos > 0.8``; pixels with fewer
than 3 such samples are skipped). A Lambertian surface gives 1 at every incidence; the
median per band of ``theta_i`` shows where the surface darkens or brightens against the
cosine (a single view cannot separate a ``theta_o`` factor from the albedo, so only the
incidence is measured). Least-squares photometric stereo tilts normals away from the
lights under which a surface looks darker than the cosine predicts.

Run:  .venv/bin/python benchmarks/diligent_diffuse.py [--objects ball cat] [--stride 2]
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from diligent import OBJECTS, ROOT, pixel_of, subsample  # noqa: E402

from lumitexel.photometric import load_photometric_stereo, photometric_lumitexels  # noqa: E402

BANDS = np.arange(0, 91, 10)


def incidence_ratios(lt, gt, half_angle: float = 25.0):
    """Per sample ``obs / (albedo cos theta_i)`` and ``theta_i`` (degrees) of the body
    samples (see the module docstring); NaN where a sample is not measured."""
    own = lt.sample_lumitexel()
    n = gt[own]
    light = lt.light.astype(np.float64)
    view = lt.view.astype(np.float64)
    ci = np.einsum("ij,ij->i", light, n)
    h = light + view
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    body = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", h, n), -1, 1))) > half_angle
    y = lt.reflectance.astype(np.float64).mean(axis=1)
    ratio = y / np.maximum(ci, 1e-3)
    sel = body & (ci > 0.8)
    total = np.bincount(own[sel], ratio[sel], minlength=lt.n_lumitexels)
    count = np.bincount(own[sel], minlength=lt.n_lumitexels)
    albedo = np.where(count >= 3, total / np.maximum(count, 1), np.nan)
    r = ratio / albedo[own]
    r[~(body & (ci > 0.02))] = np.nan
    return r, np.degrees(np.arccos(np.clip(ci, -1, 1)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--objects", nargs="*", default=list(OBJECTS))
    ap.add_argument("--stride", type=int, default=2, help="keep pixels with row, col %% K == 0")
    ap.add_argument("--half-angle", type=float, default=25.0)
    args = ap.parse_args()
    rows = {}
    for obj in args.objects:
        folder = ROOT / f"{obj}PNG"
        if not folder.is_dir():
            raise SystemExit(f"{folder}: not found (../shared is absent?)")
        ps = subsample(load_photometric_stereo(folder), args.stride)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pixels dark under every light
            lt = photometric_lumitexels(ps, normals="flat")
        gt = ps.normals.reshape(-1, 3)[pixel_of(lt, ps.mask.shape)].astype(np.float64)
        r, th = incidence_ratios(lt, gt, args.half_angle)
        rows[obj] = []
        for lo, hi in zip(BANDS[:-1], BANDS[1:], strict=True):
            m = np.isfinite(r) & (th >= lo) & (th < hi)
            rows[obj].append((float(np.median(r[m])) if m.sum() >= 100 else None, int(m.sum())))
    print(f"median obs / (albedo cos theta_i) on the body (stride {args.stride}, half vector "
          f"> {args.half_angle:g} deg from the true normal)")  # fmt: skip
    print("| theta_i | " + " | ".join(rows) + " |")
    print("|---" * (len(rows) + 1) + "|")
    for b, (lo, hi) in enumerate(zip(BANDS[:-1], BANDS[1:], strict=True)):
        cells = [("" if v[b][0] is None else f"{v[b][0]:.3f}") for v in rows.values()]
        print(f"| {lo}–{hi}° | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
