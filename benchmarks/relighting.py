"""Relighting: re-render held-out views from the reconstruction and compare.

The virtual studio renders a two-material sphere (with ``--drift`` a smooth variation of
rho_d and N within each material) for ``--views`` capture views and, with
the same scene, ``--heldout`` views whose cameras and lights are not in the capture
(between the capture's azimuths, light on the other side).  The capture is resampled,
clustered, projected with PFA and normal-fitted; the reconstruction is rendered for the
held-out views and compared with their true images.  Baselines in the same run: one
average BRDF and the per-cluster BRDFs (what clustering alone gives), rendered the same
way.  Reported: relative RMS over object pixels, per model; the projection and normal fit
once per ``--configs`` entry (default ``today new``: the projection options before issue
15's lobe bounds and validated cluster prior, ``lobe_bounds="off", cluster_prior=0``,
beside the current defaults; ``auto``: the defaults with ``smoothness=auto``, the weights
coupled to their neighbours with the strength chosen by held-out views), with the time of
``project`` and the prior / smoothness the validation chose; ``angle``: the cluster
prior validated on the samples of the widest light-view angles instead of held-out views
(``ProjectOptions.validation_split``); ``NFT``: the normal fit with
its per-lumitexel diffuse tint (``lumitexel.tint``, ``auto``: the pipeline's default).
``--select`` adds the model ``lumitexel reconstruct`` builds by default: the stage (C, P,
F, NF or NF0) whose fit on a split of the capture's own views (``heldout_chain``, 20 % of
the views held out, the defaults) predicts its held-out views best (``select_stage``),
fitted on all views (NF / NF0: the default normal fit, robust rounds and tint included).

Run:  .venv/bin/python benchmarks/relighting.py [--views 16] [--heldout 4] [--drift 0.25]
      [--configs today new auto vpfa incauto angle] [--select]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time

import numpy as np

from lumitexel.clustering import cluster
from lumitexel.fitting import fit_brdf
from lumitexel.geometry import Raycaster
from lumitexel.heldout import cluster_svbrdf, heldout_chain, select_stage
from lumitexel.normals import fit_normals
from lumitexel.options import ClusterOptions, NormalOptions, ProjectOptions
from lumitexel.projection import SVBRDF, project
from lumitexel.render import SVBRDFRenderer
from lumitexel.resample import resample
from lumitexel.robust import fit_normals_robust, fit_tint
from lumitexel.studio import builtin_scene, look_at, render_view, studio_capture

CONFIGS = {
    "today": {"smoothness": "0", "cluster_prior": "0", "lobe_bounds": "off"},
    "new": {},
    "auto": {"smoothness": "auto"},
    # the prior's validation with PFA bases fitted on its training split only
    "vpfa": {"validation_pfa": True},
    # the lobes' normal-incidence bound chosen by held-out views at the normal fit
    "incauto": {"lobe_incidence": "auto"},
    # the cluster prior validated on the samples of the widest light-view angles
    "angle": {"validation_split": "angle"},
}


def heldout_views(n, distance=3.0):
    out = []
    for i in range(n):
        az = 2 * math.pi * (i + 0.5) / n + 0.3
        el = math.radians(15.0)
        eye = distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                   math.sin(el)])  # fmt: skip
        az_l = az - math.radians(35.0)
        light = distance * np.array([math.cos(az_l), math.sin(az_l), 0.8])
        out.append((look_at(eye, [0, 0, 0]), light))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--heldout", type=int, default=4)
    ap.add_argument("--size", type=int, nargs=2, default=(160, 120))
    ap.add_argument("--drift", type=float, default=0.0, help="within-material variation")
    ap.add_argument("--configs", nargs="+", default=["today", "new"], choices=list(CONFIGS))
    ap.add_argument(
        "--select",
        action="store_true",
        help="also the model reconstruct builds: the stage chosen by held-out views",
    )
    args = ap.parse_args()
    w, h = args.size
    scene = builtin_scene("sphere", 2, drift=args.drift)
    with tempfile.TemporaryDirectory() as tmp:
        cap = studio_capture(tmp, scene, n_views=args.views, width=w, height=h,
                             focal=1.15 * w, noise=0.02)  # fmt: skip
        lt, _ = resample(cap)
        cam = cap.cameras["cam0"]
        intensity = cap.views[0].light.intensity
    c = cluster(lt, 2)
    one = fit_brdf(lt).brdf
    n = lt.n_lumitexels
    models = {
        "1 (one BRDF)": SVBRDF(np.zeros(n, np.int32), [[one]], np.ones((n, 1), np.float32)),
        "C (clusters)": SVBRDF(c.labels, [[b] for b in c.brdfs], np.ones((n, 1), np.float32)),
    }
    notes = []
    for sm in args.configs:
        t0 = time.perf_counter()
        sv = project(lt, c, basis_size=4, **CONFIGS[sm])
        t1 = time.perf_counter()
        nf = fit_normals(lt, sv, iterations=1, cluster_normals="mesh")
        t2 = time.perf_counter()
        models[f"P+F {sm}"] = sv
        models[f"NF  {sm}"] = nf
        # the normal fit with its per-lumitexel tint (lumitexel.tint; NormalOptions.tint
        # auto: the pipeline's normals stage fits it last), chosen by held-out views
        nft = fit_tint(lt, nf, "auto", robust="off")
        models[f"NFT {sm}"] = nft
        tint = nft.parameters["tint"]
        rec = sv.parameters.get("smoothing", {})
        notes.append(f"  {sm}: tint {tint['mode']}"
                     + (f" {tint['prior']:g}" if tint["mode"] != "off" else "")
                     + " (validation RMS " + ", ".join(
                         f"{x['mode']} {x['prior']:g}: {x['validation_rms']:.4g}"
                         for x in tint.get("candidates", [])) + ")")  # fmt: skip
        notes.append(f"  {sm}: project {t1 - t0:.1f} s, fit_normals {t2 - t1:.1f} s"
                     + (f"; chose smoothness {rec['smoothness']:g} / prior "
                        f"{rec['cluster_prior']:g} {rec.get('prior_kind', 'value')}, "
                        "validation RMS (smoothness/prior kind) " + ", ".join(
                            f"{x['smoothness']:g}/{x['cluster_prior']:g} "
                            f"{x.get('prior_kind', 'value')}: {x['validation_rms']:.4g}"
                            for x in rec["candidates"])
                        if "candidates" in rec else ""))  # fmt: skip
    if args.select:  # reconstruct's default model: the stage its held-out split prefers
        t0 = time.perf_counter()
        chain = heldout_chain(lt, ClusterOptions(materials=2), ProjectOptions(basis_size=4),
                              NormalOptions())  # fmt: skip
        stage, errs = select_stage(chain)
        if stage == "C":
            model = cluster_svbrdf(c)
        elif stage in ("F", "P"):  # P: the initial bases, no PFA
            model = project(lt, c, basis_size=4, pfa=stage == "F")
        else:
            nf, info = fit_normals_robust(lt, project(lt, c, basis_size=4), NormalOptions(),
                                          clustering=c.parameters)  # fmt: skip
            model = info["plain"] if stage == "NF0" and info.get("plain") is not None else nf
        models[f"selected ({stage})"] = model
        notes.append(f"  selected: stage {stage} (split held-out relative RMS "
                     + ", ".join(f"{k} {v:.4g}" for k, v in errs.items())
                     + f"), {time.perf_counter() - t0:.1f} s")  # fmt: skip
    rc = Raycaster(scene.mesh)
    truth = [render_view(scene, rc, cam, w2c, light, intensity)[0]
             for w2c, light in heldout_views(args.heldout)]  # fmt: skip
    print(f"capture: {args.views} views {w}x{h}, {lt!r}; held-out views: {args.heldout}")
    for name, model in models.items():
        rend = SVBRDFRenderer(scene.mesh, lt, model)
        errs = []
        for (w2c, light), ref in zip(heldout_views(args.heldout), truth, strict=True):
            img = rend.render(cam, w2c, light, intensity)
            obj = ref.max(axis=2) > 0
            errs.append(
                np.sqrt(np.mean((img[obj] - ref[obj]) ** 2)) / np.sqrt(np.mean(ref[obj] ** 2))
            )
        print(f"  {name:<24} held-out relative RMS {np.mean(errs):.2%} (per view "
              + ", ".join(f"{e:.2%}" for e in errs) + ")")  # fmt: skip
    print("\n".join(notes))


if __name__ == "__main__":
    main()
