"""The README picture, from `lumitexel demo`: relighting and normal map of the demo object.

Runs (or reuses) the demo in ``--demo DIR`` and writes ``docs/images/demo.png``: top row,
a held-out view (camera and light not in the capture): true image, re-rendering of the
reconstructed model, 4x absolute difference; bottom row, the same view in cluster
colours, the normals of the model's mesh (the scan, or with the default refine stage the
scan displaced by the first fit's normal map) and the fitted normal map (normals as RGB =
(n + 1) / 2).
Prints the relative RMS of the view and the normal-map error against the truth.

Run:  .venv/bin/python benchmarks/demo_figure.py [--demo lumitexel-demo] [-o docs/images/demo.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from lumitexel.capture import load_capture
from lumitexel.demo import run_demo
from lumitexel.model import Model
from lumitexel.render import ModelRenderer
from lumitexel.report import cluster_image, flat_normals, normal_image, tone_map


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--demo", type=Path, default=Path("lumitexel-demo"))
    ap.add_argument("-o", "--output", type=Path, default=Path("docs/images/demo.png"))
    ap.add_argument("--view", type=int, default=0, help="held-out view index")
    args = ap.parse_args()
    summary, lines = run_demo(args.demo)
    model = Model.load(args.demo / "work" / "model")
    held = load_capture(args.demo / "capture" / "truth" / "heldout.json")
    v = held.views[args.view]
    cam = held.cameras[v.camera]
    ref = held.read_image(v)
    res = ModelRenderer(model).render(cam, v.world_to_camera, v.light.position, v.light.intensity,
                                      aovs=("cluster", "normal"))  # fmt: skip
    n_scan = ModelRenderer(flat_normals(model)).render(cam, v.world_to_camera, v.light.position,
                                        v.light.intensity, aovs=("normal",))["normal"]  # fmt: skip
    got = res["radiance"]
    obj = ref.max(axis=2) > 0
    rms = np.sqrt(np.mean((got - ref)[obj] ** 2) / np.mean(ref[obj] ** 2))
    expo = 0.9 / np.percentile(ref.max(axis=2)[obj], 99)

    cimg = cluster_image(res["cluster"])
    top = np.concatenate([tone_map(ref, expo), tone_map(got, expo),
                          tone_map(4 * np.abs(got - ref), expo)], axis=1)  # fmt: skip
    bottom = np.concatenate([cimg, normal_image(n_scan), normal_image(res["normal"])], axis=1)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate([top, bottom], axis=0)).save(args.output, optimize=True)
    print(f"held-out view {v.id}: relative RMS {rms:.1%}; wrote {args.output}")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
