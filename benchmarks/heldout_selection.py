"""Held-out error per stage, and the model chosen by it vs. today's last-stage model.

For each data set the stages (one BRDF, cluster BRDFs, projection on the initial bases
and after PFA, normal fit; ``lumitexel.heldout.heldout_chain``) are fitted twice on two
different validation splits (seeds 0 and 1 of ``lumitexel.validation.split_samples``:
different held-out views or lights).  Split A chooses the model stage (``select_stage``,
what ``reconstruct`` does); split B, whose held-out images the choice never saw, scores
it: the printed "chosen on A, scored on B" is an honest held-out error of the selection,
beside the last stage (the model without the selection: NF) on the same split B, and
the stage split A chooses without P (before session 24 the held-out stage scored P
only without PFA).

Data sets (all made here or read from ../shared; the psmImages ones skip without it):
- ``varying``: a synthetic spatially varying set (4 materials, drift 0.25, dust, smooth
  transitions; ``lumitexel.synthetic.varying_lumitexels``; 10 "images", each sample
  drawn into one at random);
- ``studio``: a virtual-studio sphere of 2 materials, 12 views 128x96, 1 % noise,
  resampled as ``reconstruct`` does;
- ``psm-<object>``: psmImages photographs (12 lights, every ``--stride``-th mask pixel,
  Woodham normals as the mesh normals; 2 of the 12 lights held out).

Run:  .venv/bin/python benchmarks/heldout_selection.py [--sets varying studio psm-cat]
      [--stride 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from lumitexel.heldout import heldout_chain, select_stage
from lumitexel.options import ClusterOptions

ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "psmImages"
PSM_MATERIALS = {"cat": 3, "gray": 1, "horse": 2, "rock": 3}


def varying_set():
    from lumitexel.synthetic import varying_lumitexels

    lt = varying_lumitexels(n_lumitexels=4000, materials=4, drift=0.25, seed=0).lumitexels
    lt.image = np.random.default_rng(0).integers(0, 10, lt.n_samples).astype(np.int32)
    return lt, 4, 0.2


def studio_set():
    from lumitexel.capture import load_capture
    from lumitexel.resample import resample
    from lumitexel.studio import builtin_scene, studio_capture

    with tempfile.TemporaryDirectory() as tmp:
        studio_capture(Path(tmp) / "cap", builtin_scene("sphere", 2), n_views=12, width=128,
                       height=96, focal=1.15 * 128, noise=0.01, seed=0)  # fmt: skip
        lt, _ = resample(load_capture(Path(tmp) / "cap" / "capture.json"), texture_size=64)
    return lt, 2, 0.2


def psm_set(obj, stride):
    from lumitexel.photometric import load_photometric_stereo, photometric_lumitexels

    ps = load_photometric_stereo(ROOT / f"{obj}.txt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pixels dark under every light: reported elsewhere
        lt = photometric_lumitexels(ps, normals="woodham")
    return lt.subset(np.arange(0, lt.n_lumitexels, stride)), PSM_MATERIALS[obj], 2 / 12


def table(result):
    rows = {st["stage"]: st for st in result["stages"]}
    return " | ".join(
        f"{k} {st['train']['relative_rms']:.2%} / {st['heldout']['relative_rms']:.2%}"
        for k, st in rows.items()
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sets", nargs="*", default=["varying", "studio", "psm-cat"])
    ap.add_argument("--stride", type=int, default=3, help="psmImages: every n-th mask pixel")
    args = ap.parse_args()
    print("relative RMS, fitted / held out, per stage (1 one BRDF, C clusters, P initial "
          "bases, F after PFA, NF normals, NF0 plain normal fit)")  # fmt: skip
    out = []
    for name in args.sets:
        if name.startswith("psm-") and not (ROOT / "lights.txt").is_file():
            print(f"{name}: skipped ({ROOT} not found: ../shared is absent)")
            continue
        t0 = time.perf_counter()
        if name == "varying":
            lt, k, frac = varying_set()
        elif name == "studio":
            lt, k, frac = studio_set()
        else:
            lt, k, frac = psm_set(name[4:], args.stride)
        opts = ClusterOptions(materials=k)
        a = heldout_chain(lt, opts, fraction=frac, seed=0)
        b = heldout_chain(lt, opts, fraction=frac, seed=1)
        chosen, _ = select_stage(a)
        # the choice before the held-out stage scored P beside F (session 24)
        before, _ = select_stage({"stages": [x for x in a["stages"] if x["stage"] != "P"]})
        score_b = {st["stage"]: st["heldout"]["relative_rms"] for st in b["stages"]}
        print(f"\n{name}: {lt.n_lumitexels} lumitexels, {lt.n_samples} samples "
              f"({time.perf_counter() - t0:.0f} s)")  # fmt: skip
        print(f"  split A (held out {a['split']['heldout_images']}): {table(a)}")
        print(f"  split B (held out {b['split']['heldout_images']}): {table(b)}")
        print(f"  chosen on A: {chosen}; scored on B: {score_b[chosen]:.2%} "
              f"(without P: {before}, {score_b[before]:.2%}; the last stage NF: "
              f"{score_b['NF']:.2%}; best on B: {min(score_b, key=score_b.get)})")  # fmt: skip
        out.append((name, chosen, score_b[chosen], before, score_b[before], score_b["NF"]))
    print("\n| set | chosen stage | held-out rel. RMS, chosen | chosen without P | NF | "
          "ratio to NF |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for name, chosen, new, before, was, last in out:
        print(f"| {name} | {chosen} | {new:.2%} | {before} {was:.2%} | {last:.2%} | "
              f"{new / last:.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
