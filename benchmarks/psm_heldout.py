"""Real photographs, held-out lights: our model vs Lambertian photometric stereo (issue 15).

For each psmImages object (../shared/data/psmImages: 12 lights, one view, 8-bit images
treated as linear) two of the twelve lights are held out (whole images,
``lumitexel.validation.split_samples`` with fraction 2/12, one split per ``--seeds``).  On the
ten training lights:

- the Lambertian baseline: least-squares photometric stereo per pixel
  (``lumitexel.baselines.woodham``: normal and per-channel albedo), predicting a held-out
  sample as ``albedo max(0, l . n)``;
- ours: the default pipeline (cluster, project with PFA, normal fit;
  ``lumitexel.heldout.heldout_chain``, which fits on exactly these training lights),
  started from the Woodham normals of the *training* lights (no held-out light reaches
  the fit), once per configuration: ``today`` (the options as they were before issue 15's
  bounds and prior: ``lobe_bounds="off"``, ``cluster_prior=0``), ``plain`` (the same with
  the normal fit's robust loss off: the defaults before the robust default) and ``new``
  (the current defaults), measured in the same run.

Printed per object: the relative RMS ``sqrt(sum r^2 / sum obs^2)`` over the held-out
samples of the Lambertian fit and of every stage (C cluster BRDFs, F projection, NF
normal fit: the default model), and the ratio NF / Lambertian (target <= 0.95 on every
object, aim 0.9).  ``--select`` also scores the stage a second, inner split of the
ten training lights would choose (``select_stage``; the pipeline's ``--select-by-heldout``),
and beside it the stage the same inner split chooses without P (the projection on the
initial bases; before session 24 the held-out stage scored it only without PFA).

Run:  .venv/bin/python benchmarks/psm_heldout.py [--objects cat gray horse rock]
      [--stride 2] [--seeds 0 1 2] [--select]
      [--configs today plain new scales vpfa round0 warm fresh shared incidence incauto xcal
                 notint chroma diffuse angle]
"""

from __future__ import annotations

import argparse
import itertools
import math
import time
import warnings
from pathlib import Path

import numpy as np

from lumitexel.baselines import woodham
from lumitexel.heldout import heldout_chain, select_stage
from lumitexel.normals import replace_normals
from lumitexel.options import ClusterOptions, NormalOptions, ProjectOptions
from lumitexel.photometric import load_photometric_stereo, photometric_lumitexels
from lumitexel.robust import fit_photometric, light_scales, predict_samples, scale_lights
from lumitexel.validation import split_samples

ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "psmImages"
MATERIALS = {"cat": 3, "gray": 1, "horse": 2, "rock": 3}
FRACTION = 2 / 12
#: (project options, normal-fit options) per configuration: ``today`` the defaults before
#: issue 15's bounds and prior (its normal fit as now), ``plain`` today's with the normal
#: fit's robust loss off (the default before session 6), ``new`` the current defaults
CONFIGS = {
    "today": ({"lobe_bounds": "off", "cluster_prior": "0"}, {}),
    "plain": ({"lobe_bounds": "off", "cluster_prior": "0"}, {"robust": "off"}),
    "new": ({}, {}),
    # the current defaults on training images rescaled by per-light RGB scales estimated
    # from a first fit to them (``lumitexel.robust.light_scales``: uncalibrated lamps);
    # the held-out images are left as they are
    "scales": ({}, {}),
    # the cluster prior's validation with PFA bases fitted on its training split only
    "vpfa": ({"validation_pfa": True}, {}),
    # the current defaults with every normal round's PFA on as many lumitexels as the
    # final projection's (before round_pfa_lumitexels, docs/performance.md round 6)
    "round0": ({}, {"round_pfa_lumitexels": 0}),
    # the robust rounds' clustering warm-started from the previous fit's clusters
    "warm": ({}, {"robust_clustering": "warm"}),
    "fresh": ({}, {"robust_clustering": "fresh"}),
    # the PFA's bases with one lobe shape for the three channels (docs/projection.md)
    "shared": ({"lobe_shape": "shared"}, {}),
    # the PFA's lobes' normal-incidence peak at most 10x their grazing one
    "incidence": ({"lobe_incidence": 10.0}, {}),
    # the bound chosen by held-out lights at the normal fit's last projection (0 or 10)
    "incauto": ({"lobe_incidence": "auto"}, {}),
    # the current defaults on images whose lights are calibrated on the *other* objects
    # (``cross_light_scales``: per light the median, over the other objects, of observed /
    # Lambertian prediction from their other eleven lights), training and held-out images
    # alike, the Lambertian baseline on the same rescaled images: the lamps as a
    # calibration target would give them, no image of this object under a held-out light
    "xcal": ({}, {}),
    # the current defaults without the per-lumitexel tint (lumitexel.tint: the defaults
    # before session 22)
    # the cluster prior validated on the samples of the widest light-view angles (the most
    # oblique lights of a single view) instead of two drawn lights
    "angle": ({"validation_split": "angle"}, {}),
    "notint": ({}, {"tint": "off"}),
    # the tint's modes alone (their prior chosen by validation)
    "chroma": ({}, {"tint": "chroma"}),
    "diffuse": ({}, {"tint": "diffuse"}),
    # two robust rounds (the default before session 26) and three (the default since)
    "rounds2": ({}, {"robust_rounds": 2}),
    "rounds3": ({}, {"robust_rounds": 3}),
}


def lambertian_heldout(split) -> float:
    """Relative RMS on the held-out samples of Woodham's PS fitted to the training lights."""
    normals, albedo, _ = woodham(split.train)
    val = split.validation
    owner = val.sample_lumitexel()
    rows = split.validation_in_train[owner]
    shade = np.maximum(np.einsum("ij,ij->i", val.light.astype(np.float64), normals[rows]), 0.0)
    pred = albedo[rows] * shade[:, None]
    obs = val.reflectance.astype(np.float64)
    rel = math.sqrt(float(np.sum((pred - obs) ** 2)) / float(np.sum(obs**2)))
    # per held-out light the median of observed / predicted (lit samples): a light whose
    # intensity differs from its calibration shows as a ratio away from 1 (both models)
    lit = pred.mean(axis=1) > 0.05
    ratio = {int(i): float(np.median(obs[lit & (val.image == i)].mean(axis=1)
                                     / pred[lit & (val.image == i)].mean(axis=1)))
             for i in np.unique(val.image)}  # fmt: skip
    return rel, ratio


def loo_light_ratios(lt) -> np.ndarray:
    """(12, 3): per light and channel the median of observed / predicted over the lit
    samples, the prediction least-squares Lambertian photometric stereo fitted to the
    other eleven lights (a light whose intensity differs from ``lights.txt``'s shows as a
    ratio away from 1)."""
    img, owner = lt.image.astype(np.int64), lt.sample_lumitexel()
    k = int(img.max()) + 1
    out = np.ones((k, 3))
    for j in range(k):
        tr, keep = lt.select_samples(img != j)
        normals, albedo, _ = woodham(tr)
        pos = np.full(lt.n_lumitexels, -1)
        pos[keep] = np.arange(keep.size)
        m = (img == j) & (pos[owner] >= 0)
        rows = pos[owner[m]]
        shade = np.maximum(np.einsum("ij,ij->i", lt.light[m].astype(np.float64),
                                     normals[rows]), 0.0)  # fmt: skip
        pred = albedo[rows] * shade[:, None]
        obs = lt.reflectance[m].astype(np.float64)
        lit = pred.mean(axis=1) > 0.05
        out[j] = np.median(obs[lit] / np.maximum(pred[lit], 1e-12), axis=0)
    return out


def cross_light_scales(obj, objects, stride, cache) -> np.ndarray:
    """(12, 3) RGB scale per light of ``obj`` from the *other* objects: the median over
    them of :func:`loo_light_ratios` (the twelve lights are the same lamps for every
    object of psmImages)."""
    for o in objects:
        if o not in cache:
            cache[o] = loo_light_ratios(load(o, stride))
    others = [cache[o] for o in objects if o != obj]
    return np.median(np.stack(others), axis=0)


def load(obj, stride):
    ps = load_photometric_stereo(ROOT / f"{obj}.txt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pixels dark under every light: reported elsewhere
        lt = photometric_lumitexels(ps, normals="woodham")
    return lt.subset(np.arange(0, lt.n_lumitexels, stride))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--objects", nargs="*", default=list(MATERIALS))
    ap.add_argument("--stride", type=int, default=2, help="use every n-th mask pixel")
    ap.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[0],
        help="seeds of the held-out lights (one split each)",
    )
    ap.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument(
        "--select",
        action="store_true",
        help="also score the stage an inner split of the training lights picks",
    )
    args = ap.parse_args()
    if not (ROOT / "lights.txt").is_file():
        raise SystemExit(f"{ROOT}: psmImages not found (../shared is absent)")
    rows = []
    ratio_cache = {}
    for obj, seed in itertools.product(args.objects, args.seeds):
        lt = load(obj, args.stride)
        split = split_samples(lt, FRACTION, seed)
        # the fit's start normals from the training lights only (Woodham on all twelve
        # would let the held-out lights into the model through its normals)
        start = lt.normal.astype(np.float64).copy()
        start[split.train_lumitexels] = woodham(split.train)[0]
        lt = replace_normals(lt, start)
        lam, ratio = lambertian_heldout(split_samples(lt, FRACTION, seed))
        print(f"\n{obj} (seed {seed}): {lt.n_lumitexels} lumitexels, {lt.n_samples} samples; "
              f"held-out lights {split.heldout_images.tolist()}; Lambertian {lam:.2%} (median "
              "observed / Lambertian per held-out light: "
              + ", ".join(f"{i}: {r:.3f}" for i, r in ratio.items()) + ")")  # fmt: skip
        for name in args.configs:
            t0 = time.perf_counter()
            opts, nopts = ProjectOptions(**CONFIGS[name][0]), NormalOptions(**CONFIGS[name][1])
            fit_lt, base = lt, lam
            if name == "xcal":
                sc = cross_light_scales(obj, list(MATERIALS), args.stride, ratio_cache)
                fit_lt = scale_lights(lt, sc)
                # the baseline on the same calibrated images (and start normals from them)
                sp = split_samples(fit_lt, FRACTION, seed)
                start = fit_lt.normal.astype(np.float64).copy()
                start[sp.train_lumitexels] = woodham(sp.train)[0]
                fit_lt = replace_normals(fit_lt, start)
                base, xr = lambertian_heldout(split_samples(fit_lt, FRACTION, seed))
                print("  lights calibrated on the other objects (mean RGB scale per light: "
                      + ", ".join(f"{i}: {x:.3f}" for i, x in enumerate(sc.mean(axis=1)))
                      + f"); Lambertian {base:.2%} (median observed / Lambertian per "
                      "held-out light: " + ", ".join(f"{i}: {r:.3f}" for i, r in xr.items())
                      + ")")  # fmt: skip
            if name == "scales":
                tr = split_samples(lt, FRACTION, seed).train
                sv, _ = fit_photometric(tr, MATERIALS[obj])
                sc = light_scales(tr, predict_samples(tr, sv))
                k = int(lt.image.max()) + 1  # held-out images past the training ids: 1
                sc = np.vstack([sc, np.ones((k - sc.shape[0], 3))])
                fit_lt = scale_lights(lt, sc)
                each = ", ".join(f"{i}: {x:.3f}" for i, x in enumerate(sc.mean(axis=1)))
                print(f"  light scales (mean RGB per image): {each}")
            res = heldout_chain(fit_lt, ClusterOptions(materials=MATERIALS[obj]), opts, nopts,
                                fraction=FRACTION, seed=seed)  # fmt: skip
            st = {s["stage"]: s for s in res["stages"]}
            held = {k: v["heldout"]["relative_rms"] for k, v in st.items()}
            line = " | ".join(f"{k} {st[k]['train']['relative_rms']:.2%} / {held[k]:.2%}"
                              for k in st)  # fmt: skip
            chosen = before = None
            if args.select:
                inner = heldout_chain(split_samples(lt, FRACTION, seed).train,
                                      ClusterOptions(materials=MATERIALS[obj]), opts, nopts,
                                      fraction=1 / 10, seed=seed + 1)  # fmt: skip
                chosen = select_stage(inner)[0]
                # the choice before the held-out stage scored P beside F (session 24)
                inner["stages"] = [x for x in inner["stages"] if x["stage"] != "P"]
                before = select_stage(inner)[0]
            dt = time.perf_counter() - t0
            ch = st["NF"].get("choices") or {}
            prior = (f"; prior {ch['cluster_prior']:g} {ch.get('prior_kind', '')}"
                     if "cluster_prior" in ch else "")  # fmt: skip
            if ch.get("tint"):  # the per-lumitexel tint's choice (lumitexel.tint)
                t = ch["tint"]
                prior += f"; tint {t['mode']}" + (f" {t['prior']:g}" if t["mode"] != "off" else "")
            print(f"  {name:<5} fitted / held out: {line}; NF/Lambertian "
                  f"{held['NF'] / base:.3f}" + (f"; inner split picks {chosen}: "
                  f"{held[chosen]:.2%} = {held[chosen] / base:.3f}x (without P: {before} "
                  f"{held[before] / base:.3f}x)" if chosen else "")
                  + f"{prior} ({dt:.0f} s)")  # fmt: skip
            rows.append((f"{obj} s{seed}", name, base, held, chosen, before))
    print("\n| object | config | Lambertian PS | C | P | F | NF | NF / Lambertian | selected "
          "| selected without P |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for obj, name, lam, held, chosen, before in rows:
        sel = f"{chosen} {held[chosen] / lam:.3f}x" if chosen else "-"
        sel0 = f"{before} {held[before] / lam:.3f}x" if chosen else "-"
        p = f"{held['P']:.2%}" if "P" in held else "-"
        print(f"| {obj} | {name} | {lam:.2%} | {held['C']:.2%} | {p} | {held['F']:.2%} | "
              f"{held['NF']:.2%} | {held['NF'] / lam:.3f} | {sel} | {sel0} |")  # fmt: skip


if __name__ == "__main__":
    main()
