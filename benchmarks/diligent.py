"""DiLiGenT (real photographs, ground-truth normals): ours against Lambertian photometric stereo.

For each object (the five in ``../shared/data/DiLiGenT`` and any DiLiGenT-layout folder
given with ``--folders``, 16-bit originals included):

(a) least-squares Lambertian photometric stereo (Woodham) on the same samples and
    lights (every unsaturated, non-black sample of all lights), and
(b) ours: lumitexels with Woodham start normals, ``cluster`` (``--materials``, default
    3), ``project`` (+ PFA) and ``fit_normals`` with the library defaults — the
    ``lumitexel fit --materials 3 --normals`` of the issue — with every light in the fit;

mean and median angular error against ``Normal_gt.mat`` over the fitted pixels.  Then
held-out-light relighting: 12 lights held out (every 8th, starting with the 4th:
indices 3, 11, 19, ..., 91), both models fitted on the other lights, and the relative
RMS ``sqrt(sum |pred - obs|^2 / sum |obs|^2)`` over the held-out samples (the samples
of ours' lumitexel set; the Lambertian prediction is ``albedo_c max(0, l . n)``), ours
and the ratio ours / Lambertian, and beside it the relative mean absolute error
``sum |pred - obs| / sum |obs|`` and its ratio (the RMS of a glossy object turns on a
few hundred highlight samples).  Printed as the README's markdown table: our row and
the Woodham row measured here, the published rows beside them.

``--quantization auto round`` and ``--robust-clustering auto fresh`` run every object once
per pair of values and print the rows of each, so today's defaults and the earlier ones
are compared in one run: the way of reading the 8-bit codes
(:func:`lumitexel.imageio.dequantize`; ``auto``, the loader's default, reads the shared
8-bit copies as truncated, ``round`` as ``c / 255`` as before 2026-12-23) and the robust
rounds' clustering (``NormalOptions.robust_clustering``; ``auto`` warm-starts on these
single-view sets, ``fresh`` clusters from scratch as before).

``--set KEY=VALUE`` (a ``NormalOptions`` field), ``--project-set KEY=VALUE`` (a
``ProjectOptions`` field, e.g. ``pfa_samples=500000``) and ``--cluster-set KEY=VALUE`` (a
``ClusterOptions`` field, e.g. ``lobes=2``) change every run's fit, for
comparing a setting against the defaults in two runs.

``--heldout-seeds S ...`` fits the held-out model once per clustering seed and reports the
mean ratios beside each seed's: on the ball at full resolution the seed alone moves the
held-out RMS ratio from 0.78 to 1.10 (seeds 3 and 0; MAE 0.81-0.84), more than most
settings do, so one fit per object decides little (docs/projection.md).

``--heldout-first K ...`` holds out every 8th light from ``K`` instead of from 3, once
per ``K``: the same comparison over other light splits (on the ball the split of the
training lights that ``lobe_incidence auto`` validates on and the benchmark's split
disagreed by a factor of two, docs/projection.md).

``--stride K`` keeps the pixels with ``row % K == 0`` and ``column % K == 0`` (K^2 fewer)
for quick runs; ``--robust``, ``--shadows`` and ``--min-code`` select the robust fit, the
cast shadows of the integrated depth and the dark-sample handling (docs/robust-fitting.md).
``--light-tilt S`` scales every light's x and y by ``S`` (then unit length): a diagnostic
of the calibration (docs/photometric-stereo.md: a 6-8 % tilt lowers the ball's and pot1's
angular errors, while neither the held-out lights nor the fit's residual prefer it).

Run:  .venv/bin/python benchmarks/diligent.py [--stride 1] [--objects cat pot1]
      [--folders PATH ...] [--robust off|cauchy|tukey] [--shadows] [--min-code K]
      [--subset-samples N] [--quantization auto round floor]
      [--robust-clustering auto warm fresh] [--heldout-seeds 0 1 2] [--heldout-first 3 5 7]
      [--no-heldout] [--budget] [--light-tilt S] [--cluster-set KEY=VALUE]
      [--select]

``--select`` adds the model ``lumitexel reconstruct`` builds: every stage of the held-out
chain (one BRDF, cluster BRDFs, projection on the initial bases and after PFA, normals,
the plain normal fit) fitted on the 84 training lights and scored on the 12 held-out
ones, over Lambertian's held-out error, and the stage an inner split of the training
lights (20 %, seed 0, as the pipeline's held-out stage) chooses.

``--budget`` splits each object's held-out error: by the observed brightness (below the
median ... the brightest 1 %: our share of the squared error, Lambertian's, and our sum
over Lambertian's there) and by the samples the training fit's integrated height field
shadows (their fraction, our share of the error, our relative RMS were they black).
"""

from __future__ import annotations

import argparse
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
from _cli import parse_set

from lumitexel.baselines import woodham
from lumitexel.depth import cast_shadows
from lumitexel.heldout import heldout_chain, select_stage
from lumitexel.options import ClusterOptions, NormalOptions, ProjectOptions
from lumitexel.photometric import load_photometric_stereo, photometric_lumitexels
from lumitexel.robust import fit_photometric, predict_samples
from lumitexel.validation import split_samples

ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "DiLiGenT"
OBJECTS = ("ball", "cat", "pot1", "goblet", "reading")
#: Published mean angular errors (degrees) on the 16-bit data (DiLiGenT paper, table 2).
PUBLISHED = {
    "least squares (Woodham)": (4.10, 8.41, 8.89, 18.50, 19.80),
    "Goldman et al. 2010": (3.21, 8.22, 8.53, 14.22, 19.07),
    "Alldrin et al. 2008": (2.71, 6.53, 7.23, 13.93, 14.17),
    "Shi et al. 2014": (1.74, 6.12, 6.51, 10.09, 13.63),
    "Ikehata and Aizawa 2014": (3.34, 6.74, 6.64, 9.71, 14.19),
}
HELDOUT = np.arange(3, 96, 8)  # 12 lights: 3, 11, ..., 91


def angular(n, gt):
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(n * gt, axis=1), -1.0, 1.0)))


def subsample(ps, stride):
    if stride > 1:
        rows, cols = np.indices(ps.mask.shape)
        ps.mask = ps.mask & (rows % stride == 0) & (cols % stride == 0)
    return ps


def pixel_of(lt, shape):
    return lt.texel[:, 1].astype(np.int64) * shape[1] + lt.texel[:, 0].astype(np.int64)


def lambert_predict(lt, normal, albedo):
    """``albedo_c max(0, l . n)`` of every sample of ``lt`` with per-lumitexel normals."""
    owner = lt.sample_lumitexel()
    cos = np.maximum(np.einsum("ij,ij->i", lt.light, normal[owner]), 0.0)
    return albedo[owner] * cos[:, None]


def rel_rms(pred, obs):
    return float(np.sqrt(np.sum((pred - obs) ** 2) / np.sum(obs.astype(np.float64) ** 2)))


def rel_mae(pred, obs):
    """``sum |pred - obs| / sum |obs|``: the held-out error that a few highlight samples
    do not decide (on the ball at full resolution 100 of 180 000 held-out samples hold
    82 % of our squared error)."""
    return float(np.sum(np.abs(pred - obs)) / np.sum(np.abs(obs.astype(np.float64))))


def error_budget(pred, lam, obs, shadowed):
    """Where the held-out squared error is: per band of the observed brightness (below
    the median, median to 90th, 90th to 99th percentile, the brightest 1 %) our share of
    it, Lambertian's share and the ratio of our sum to Lambertian's there; and the
    samples in the cast shadow of the training fit's height field: their fraction, our
    share of the error, and our relative RMS were they predicted black."""
    e = np.sum((pred - obs) ** 2, axis=1)
    el = np.sum((lam - obs) ** 2, axis=1)
    y = obs.mean(axis=1)
    q = np.quantile(y, [0.5, 0.9, 0.99])
    bands = {}
    for name, lo, hi in (("< p50", -np.inf, q[0]), ("p50-p90", q[0], q[1]),
                         ("p90-p99", q[1], q[2]), ("> p99", q[2], np.inf)):  # fmt: skip
        m = (y >= lo) & (y < hi)
        bands[name] = (float(e[m].sum() / e.sum()), float(el[m].sum() / el.sum()),
                       float(e[m].sum() / max(el[m].sum(), 1e-300)))  # fmt: skip
    black = np.where(shadowed[:, None], 0.0, pred)
    return {"bands": bands, "shadowed": float(shadowed.mean()),
            "shadowed_share": float(e[shadowed].sum() / e.sum()),
            "ours_shadows_black": rel_rms(black, obs)}  # fmt: skip


def run_object(folder, args, quantization="auto", normal_options=None):
    t0 = time.perf_counter()
    ps = subsample(load_photometric_stereo(folder, quantization=quantization), args.stride)
    if args.light_tilt != 1.0:  # the lights' lateral components scaled, renormalized
        lights = ps.lights.copy()
        lights[:, :2] *= args.light_tilt
        ps.lights = lights / np.linalg.norm(lights, axis=1, keepdims=True)
    if ps.normals is None:
        raise SystemExit(f"{folder}: no Normal_gt.mat / normal.txt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        flat = photometric_lumitexels(ps, normals="flat", min_code=args.min_code)
        lt = photometric_lumitexels(ps, normals="woodham", min_code=args.min_code)
    shape = ps.mask.shape
    gt_flat = ps.normals.reshape(-1, 3)
    # (a) least squares Lambertian on every light
    n_ls, _, _ = woodham(flat)
    e_ls = angular(n_ls, gt_flat[pixel_of(flat, shape)])
    # (b) ours, every light in the fit (once per --fit-seeds clustering seed: the first
    # seed's fit is the object's row, the others give the spread of one fit)
    no = args.no if normal_options is None else normal_options
    fits = []
    for seed in args.fit_seeds or [None]:
        co = dict(args.co or {}, **({} if seed is None else {"seed": seed}))
        t = time.perf_counter()
        sv_k, info_k = fit_photometric(lt, args.materials, robust=args.robust,
                                       rounds=args.robust_rounds,
                                       normal_options=no, shadows=args.shadows,
                                       cluster_options=co or None,
                                       project_options=args.po)  # fmt: skip
        t_k = time.perf_counter() - t
        e_k = angular(sv_k.normals.astype(np.float64), gt_flat[pixel_of(lt, shape)])
        first = not fits  # only the first fit's SVBRDF is kept
        fits.append((sv_k if first else None, info_k if first else None, t_k, e_k))
        del sv_k, info_k
    sv, info, t_fit, e_ours = fits[0]
    res = {"name": ps.name, "pixels": lt.n_lumitexels, "ls": e_ls, "ours": e_ours,
           "t_fit": t_fit, "info": info, "quantization": ps.quantization,
           "incidence": [sv.parameters.get("lobe_incidence")],
           "tint": [_tint(sv)], "coupling": [_coupling(sv)]}  # fmt: skip
    if len(fits) > 1:
        res["fit_seeds"] = [(sd, float(f[3].mean())) for sd, f in
                            zip(args.fit_seeds, fits, strict=True)]  # fmt: skip
    if not args.no_heldout:
        seeds = args.heldout_seeds or [None]
        firsts = args.heldout_first or [int(HELDOUT[0])]
        n_lights = int(lt.image.max()) + 1
        runs, each = [(f, seed) for f in firsts for seed in seeds], []
        for first, seed in runs:  # per light split, the held-out fit per clustering seed
            lights = np.arange(first, n_lights, 8)
            train, tr_idx = lt.select_samples(~np.isin(lt.image, lights))
            co = dict(args.co or {}, **({} if seed is None else {"seed": seed}))
            sv_tr, _ = fit_photometric(train, args.materials, robust=args.robust,
                                       rounds=args.robust_rounds,
                                       normal_options=no, shadows=args.shadows,
                                       cluster_options=co or None,
                                       project_options=args.po)  # fmt: skip
            each.append(_heldout(lt, flat, shape, train, tr_idx, sv_tr, args, lights))
            res["incidence"].append(sv_tr.parameters.get("lobe_incidence"))
            res["tint"].append(_tint(sv_tr))
            res["coupling"].append(_coupling(sv_tr))
        res.update(each[0])
        if len(runs) > 1:  # the mean over the fits, and every fit's own ratios
            for key in (
                "held_ours",
                "held_ls",
                "held_ours_mae",
                "held_ls_mae",
                "held_untinted",
                "held_untinted_mae",
            ):
                res[key] = float(np.mean([e[key] for e in each]))
            res["held_seeds"] = [
                (f"lights {f}::8, seed {sd}" if len(firsts) > 1 else sd,
                 e["held_ours"] / e["held_ls"], e["held_ours_mae"] / e["held_ls_mae"])
                for (f, sd), e in zip(runs, each, strict=True)
            ]  # fmt: skip
    if args.select and "held_ls" in res:
        res["select"] = _selection(lt, args, no, res["held_ls"])
    res["t_total"] = time.perf_counter() - t0
    return res


def _selection(lt, args, no, held_ls):
    """The model ``lumitexel reconstruct`` would build (``--select``): every stage of the
    held-out chain (``heldout_chain``) fitted on the training lights and scored on the
    benchmark's held-out ones (every 8th from the first ``--heldout-first``), over
    Lambertian's held-out relative RMS ``held_ls`` (of the same lights), and
    the stage an inner split of the training lights chooses (the pipeline's held-out
    stage: 20 % of them, seed 0; ``select_stage``)."""
    first = args.heldout_first[0] if args.heldout_first else int(HELDOUT[0])
    lights = np.arange(first, int(lt.image.max()) + 1, 8)
    co = ClusterOptions(materials=args.materials, **(args.co or {}))
    po = ProjectOptions(**(args.po or {}))
    over = {"robust": args.robust, "robust_shadows": args.shadows}
    if args.robust_rounds is not None:
        over["robust_rounds"] = args.robust_rounds
    nf = NormalOptions.resolve(no, over)
    outer = heldout_chain(lt, co, po, nf, images=lights)
    inner = heldout_chain(split_samples(lt, images=lights).train, co, po, nf)
    chosen, _ = select_stage(inner)
    ratios = {st["stage"]: st["heldout"]["relative_rms"] / held_ls for st in outer["stages"]}
    inner_rms = {st["stage"]: st["heldout"]["relative_rms"] for st in inner["stages"]}
    return {"ratios": ratios, "chosen": chosen, "inner": inner_rms}


def _tint(sv) -> str:
    """``off`` or ``chroma 0``: the tint a fit chose (lumitexel.tint)."""
    t = sv.parameters.get("tint") or {"mode": "off"}
    return t["mode"] + (f" {t['prior']:g}" if t["mode"] != "off" else "")


def _coupling(sv) -> str:
    """The normal coupling's strength of a fit's last normal fit (``normal_smoothness``;
    ``auto``: the validation's choice, docs/normals.md)."""
    return f"{(sv.parameters.get('normal_coupling') or {}).get('smoothness', 0.0):g}"


def _heldout(lt, flat, shape, train, tr_idx, sv_tr, args, lights=HELDOUT):
    """The held-out figures of ``sv_tr``, fitted to the samples ``train`` of ``lt`` (its
    lumitexels ``tr_idx``) without the samples of the held-out ``lights``."""
    res = {}
    has = np.zeros(lt.n_lumitexels, bool)
    has[tr_idx] = True
    val_mask = np.isin(lt.image, lights) & has[lt.sample_lumitexel()]
    val, val_idx = lt.select_samples(val_mask)
    pos = np.full(lt.n_lumitexels, -1)
    pos[tr_idx] = np.arange(tr_idx.size)
    pred = predict_samples(val, sv_tr, lumitexels_in_svbrdf=pos[val_idx])
    # Lambertian on the training lights of the flat set, looked up by pixel
    fl_train, _ = flat.select_samples(~np.isin(flat.image, lights))
    n_l, a_l, _ = woodham(fl_train)
    lookup = {p: i for i, p in enumerate(pixel_of(fl_train, shape))}
    li = np.array([lookup.get(p, -1) for p in pixel_of(val, shape)])
    ok = li >= 0
    obs = val.reflectance.astype(np.float64)
    owner_ok = ok[val.sample_lumitexel()]
    lam = lambert_predict(val, np.where(ok[:, None], n_l[np.maximum(li, 0)], 0.0),
                          np.where(ok[:, None], a_l[np.maximum(li, 0)], 0.0))  # fmt: skip
    res["held_ours"] = rel_rms(pred[owner_ok], obs[owner_ok])
    # the same fit without its per-lumitexel tint (lumitexel.tint): the model before it
    plain = pred if sv_tr.tint is None else predict_samples(
        val, replace(sv_tr, tint=None), lumitexels_in_svbrdf=pos[val_idx])  # fmt: skip
    res["held_untinted"] = rel_rms(plain[owner_ok], obs[owner_ok])
    res["held_untinted_mae"] = rel_mae(plain[owner_ok], obs[owner_ok])
    res["held_ls"] = rel_rms(lam[owner_ok], obs[owner_ok])
    res["held_ours_mae"] = rel_mae(pred[owner_ok], obs[owner_ok])
    res["held_ls_mae"] = rel_mae(lam[owner_ok], obs[owner_ok])
    res["held_samples"] = int(owner_ok.sum())
    if args.budget:
        # cast shadows of the height field of the training fit's normals, over the
        # pixels it fitted; their held-out samples are val's, in the same order
        seen = lt.subset(tr_idx)
        shadowed = cast_shadows(seen, sv_tr.normals)[0][np.isin(seen.image, lights)]
        res["budget"] = error_budget(pred[owner_ok], lam[owner_ok], obs[owner_ok],
                                     shadowed[owner_ok])  # fmt: skip
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--stride", type=int, default=1, help="keep pixels with row, col %% K == 0")
    ap.add_argument("--objects", nargs="*", default=list(OBJECTS))
    ap.add_argument("--folders", nargs="*", default=[], type=Path,
                    help="further DiLiGenT-layout folders")  # fmt: skip
    ap.add_argument("--materials", type=int, default=3)
    ap.add_argument("--validation-pfa", action="store_true", help="the cluster prior's "
                    "validation refits the PFA bases on its training split")  # fmt: skip
    ap.add_argument("--weighting", default=None, help="the clustering's sample weighting "
                    "(uniform, relative, auto; default: the library's)")  # fmt: skip
    ap.add_argument(
        "--robust",
        default="auto",
        choices=("off", "cauchy", "tukey", "auto"),
        help="robust loss (default auto: the pipeline's default, cauchy)",
    )
    ap.add_argument(
        "--robust-rounds",
        type=int,
        default=None,
        help="rounds of the robust fit (default: the library's, 3)",
    )
    ap.add_argument(
        "--min-code",
        type=float,
        default=0.0,
        help="drop samples darker than this many 8-bit codes (0: keep all)",
    )
    ap.add_argument(
        "--shadows",
        action="store_true",
        help="robust rounds leave out cast shadows of the integrated depth",
    )
    ap.add_argument("--round-pfa", type=int, default=None,
                    help="NormalOptions.round_pfa_lumitexels (0: the rounds' PFA on as many "
                    "lumitexels as the final projection's; default: the library's)")  # fmt: skip
    ap.add_argument("--subset-samples", type=int, default=None,
                    help="ClusterOptions.subset_samples: the splitting subset holds at most "
                    "about this many samples (0: no bound; default: the library's)")  # fmt: skip
    ap.add_argument("--quantization", nargs="+", default=["auto"],
                    choices=("auto", "round", "floor"), help="how the 8-bit codes are read, "
                    "one run per value (default auto: the loader's)")  # fmt: skip
    ap.add_argument("--robust-clustering", nargs="+", default=["auto"],
                    choices=("auto", "warm", "fresh"), help="NormalOptions.robust_clustering, "
                    "one run per value (default auto: the library's)")  # fmt: skip
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a NormalOptions field of every run, e.g. pfa_warm_start=true "
                    "(the value as JSON where it parses, else the string; repeatable)")  # fmt: skip
    ap.add_argument("--project-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a ProjectOptions field of every run's projections, e.g. "
                    "pfa_samples=500000 (as --set; repeatable)")  # fmt: skip
    ap.add_argument("--cluster-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a ClusterOptions field of every run's clustering, e.g. lobes=2 "
                    "(as --set; repeatable)")  # fmt: skip
    ap.add_argument("--light-tilt", type=float, default=1.0, metavar="S",
                    help="scale the lights' x and y components by S (then unit length): "
                    "their angles from the view axis tan-scaled by S (default 1: the "
                    "calibration as given)")  # fmt: skip
    ap.add_argument("--no-heldout", action="store_true")
    ap.add_argument("--select", action="store_true",
                    help="also every stage of the held-out chain on the held-out lights, "
                    "and the stage reconstruct's held-out stage (an inner split of the "
                    "training lights) chooses: the model reconstruct builds")  # fmt: skip
    ap.add_argument("--heldout-seeds", type=int, nargs="+", default=None,
                    help="run the held-out fit once per clustering seed and report the mean "
                    "ratios and each seed's (the ball's RMS ratio moves 0.78-1.10 with the "
                    "seed alone; default: one fit, the library's seed)")  # fmt: skip
    ap.add_argument("--fit-seeds", type=int, nargs="+", default=None, metavar="S",
                    help="fit every light once per clustering seed S and print the mean and "
                    "spread of the mean angular error over them beside the first seed's "
                    "row (one fit's figure moves by several tenths of a degree with the "
                    "seed alone: docs/projection.md; default: one fit, the library's "
                    "seed)")  # fmt: skip
    ap.add_argument("--heldout-first", type=int, nargs="+", default=None, metavar="K",
                    help="hold out every 8th light from K (default 3: the issue's split), "
                    "once per K given: the held-out fits over several light splits (with "
                    "--heldout-seeds, every split with every seed)")  # fmt: skip
    ap.add_argument("--budget", action="store_true", help="split the held-out error by "
                    "brightness and by the cast shadows of the training fit's height "
                    "field")  # fmt: skip
    args = ap.parse_args()
    if not args.light_tilt > 0:
        raise SystemExit(f"--light-tilt must be positive, got {args.light_tilt}")
    extra = dict(parse_set(t) for t in args.set)
    if args.round_pfa is not None:
        extra["round_pfa_lumitexels"] = args.round_pfa
    try:
        args.no = NormalOptions.resolve(None, extra, where="--set")
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"--set: {exc}") from None
    runs = [(q, c) for q in args.quantization for c in args.robust_clustering]
    args.co = {"weighting": args.weighting} if args.weighting else {}
    if args.subset_samples is not None:
        args.co["subset_samples"] = args.subset_samples
    args.co.update(parse_set(t) for t in args.cluster_set)
    args.co = args.co or None
    args.po = {"validation_pfa": True} if args.validation_pfa else {}
    args.po.update(parse_set(t) for t in args.project_set)
    args.po = args.po or None
    folders = []
    for obj in args.objects:
        f = ROOT / f"{obj}PNG"
        if not f.is_dir():
            raise SystemExit(f"{f}: not found (../shared is absent?)")
        folders.append(f)
    folders += list(args.folders)
    results = {run: [] for run in runs}
    for f in folders:
        for q, c in runs:
            r = run_object(f, args, q, replace(args.no, robust_clustering=c))
            results[q, c].append(r)
            print(object_line(r, f"codes {q}: {r['quantization']}, clustering {c}"), flush=True)
    first = results[runs[0]]
    names = [r["name"].replace("PNG", "") for r in first]
    print()
    print(f"stride {args.stride}, robust {args.robust}, shadows {args.shadows}, "
          f"min_code {args.min_code}, "
          f"materials {args.materials}; mean angular error (degrees)")  # fmt: skip
    print("| method | " + " | ".join(names) + " | mean |")
    print("|---" * (len(names) + 2) + "|")

    def row(label, vals):
        vals = list(vals)
        cells = ["" if v is None else f"{v:.2f}" for v in vals]
        known = [v for v in vals if v is not None]
        mean = f"{np.mean(known):.2f}" if len(known) == len(vals) else ""
        print(f"| {label} | " + " | ".join(cells) + f" | {mean} |")

    def tag(run):
        return f", codes {run[0]}, clustering {run[1]}" if len(results) > 1 else ""

    for run, res in results.items():
        row(f"least squares (measured here{tag(run)})", [r["ls"].mean() for r in res])
        row(f"**ours**{tag(run)}", [r["ours"].mean() for r in res])
        row(f"ours, median{tag(run)}", [float(np.median(r["ours"])) for r in res])
        if all("fit_seeds" in r for r in res):
            seeds = " ".join(str(sd) for sd, _ in res[0]["fit_seeds"])
            row(f"ours, mean over clustering seeds {seeds}{tag(run)}",
                [np.mean([m for _, m in r["fit_seeds"]]) for r in res])  # fmt: skip
            row(f"ours, standard deviation over the seeds{tag(run)}",
                [np.std([m for _, m in r["fit_seeds"]], ddof=1) for r in res])  # fmt: skip
            row(f"ours, least over the seeds{tag(run)}",
                [min(m for _, m in r["fit_seeds"]) for r in res])  # fmt: skip
            row(f"ours, largest over the seeds{tag(run)}",
                [max(m for _, m in r["fit_seeds"]) for r in res])  # fmt: skip
    for label, vals in PUBLISHED.items():
        pub = dict(zip(OBJECTS, vals, strict=True))
        row(f"{label} (published, 16-bit)", [pub.get(n) for n in names])
    for run, res in results.items():
        if all("held_ours" in r for r in res):
            row(f"held-out rel. RMS, ours / Lambertian{tag(run)}",
                [r["held_ours"] / r["held_ls"] for r in res])  # fmt: skip
            row(f"held-out rel. MAE, ours / Lambertian{tag(run)}",
                [r["held_ours_mae"] / r["held_ls_mae"] for r in res])  # fmt: skip
            row(f"held-out rel. RMS, ours without the tint / Lambertian{tag(run)}",
                [r["held_untinted"] / r["held_ls"] for r in res])  # fmt: skip
        if all("select" in r for r in res):
            for stage in res[0]["select"]["ratios"]:
                row(f"held-out rel. RMS / Lambertian, stage {stage}{tag(run)}",
                    [r["select"]["ratios"].get(stage) for r in res])  # fmt: skip
            row(f"held-out rel. RMS / Lambertian, the stage the inner split chooses "
                f"({', '.join(r['select']['chosen'] for r in res)}){tag(run)}",
                [r["select"]["ratios"][r["select"]["chosen"]] for r in res])  # fmt: skip


def object_line(r, run):
    """One object's figures, as printed when it is done (``run``: which settings)."""
    line = (f"{r['name']} ({run}): {r['pixels']} pixels; Lambertian "
            f"mean {r['ls'].mean():.2f} median {np.median(r['ls']):.2f}; ours mean "
            f"{r['ours'].mean():.2f} median {np.median(r['ours']):.2f} deg")  # fmt: skip
    if "fit_seeds" in r:
        line += "; ours mean per clustering seed: " + ", ".join(
            f"{sd}: {m:.2f}" for sd, m in r["fit_seeds"]
        )
    if "held_seeds" in r:
        line += "; held-out ratios per seed (RMS / MAE): " + ", ".join(
            f"{sd}: {a:.3f} / {b:.3f}" for sd, a, b in r["held_seeds"]
        )
    if "held_ours" in r:
        line += (f"; held-out rel. RMS ours {r['held_ours']:.4f}, Lambertian "
                 f"{r['held_ls']:.4f}, ratio {r['held_ours'] / r['held_ls']:.3f}; rel. MAE ours "
                 f"{r['held_ours_mae']:.4f}, Lambertian {r['held_ls_mae']:.4f}, ratio "
                 f"{r['held_ours_mae'] / r['held_ls_mae']:.3f}; without the tint: RMS ratio "
                 f"{r['held_untinted'] / r['held_ls']:.3f}, MAE ratio "
                 f"{r['held_untinted_mae'] / r['held_ls_mae']:.3f}")  # fmt: skip
    if "select" in r:
        sel = r["select"]
        line += ("; stages over Lambertian (held-out lights) " + ", ".join(
            f"{k} {v:.3f}" for k, v in sel["ratios"].items()) + f"; the inner split chooses "
            f"{sel['chosen']} (its held-out RMS " + ", ".join(
            f"{k} {v:.4f}" for k, v in sel["inner"].items()) + ")")  # fmt: skip
    if "budget" in r:
        b = r["budget"]
        bands = ", ".join(f"{k} {v[0]:.2f}/{v[1]:.2f}/{v[2]:.2f}"
                          for k, v in b["bands"].items())  # fmt: skip
        line += ("; held-out error by brightness (ours share / Lambertian share / ours over "
                 f"Lambertian) {bands}; in cast shadow {b['shadowed']:.2%} of the samples, "
                 f"{b['shadowed_share']:.2%} of our error, ours with them black "
                 f"{b['ours_shadows_black']:.4f}")  # fmt: skip
    line += f"; fit {r['t_fit']:.0f} s, total {r['t_total']:.0f} s"
    # lobe_incidence of the all-lights fit, then of each held-out fit (auto: the choice)
    line += "; lobe_incidence " + " / ".join(str(x) for x in r.get("incidence", []))
    # the per-lumitexel tint's choice (lumitexel.tint) of the same fits
    line += "; tint " + " / ".join(r.get("tint", []))
    # the normal coupling of the same fits (normal_smoothness; auto: the choice)
    line += "; normal smoothness " + " / ".join(r.get("coupling", []))
    if r["info"]:
        info = {k: v for k, v in r["info"].items() if k not in ("left_out_per_lumitexel", "plain")}
        line += f"; robust {info}"
    return line


if __name__ == "__main__":
    main()
