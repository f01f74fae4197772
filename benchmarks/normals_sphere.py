"""Coupled normals on a smooth studio sphere whose mesh normals are the true ones (issue 15).

The ``studio`` set of ``benchmarks/heldout_selection.py`` (2 materials, 12 views 128x96,
1 % noise, texture 64: 2209 lumitexels, ~2.3 samples each): the normal fit can only
move the true normals here.  Per ``normal_smoothness`` (``0``, today's independent fits,
always first): the full fit's F- and NF-RMS, the fitted normals' mean / median / max
angle to the true (mesh) normals, and the held-out relative RMS per stage of
:func:`lumitexel.heldout.heldout_chain` (20 % of the views held out, split seed 0).

Run:  .venv/bin/python benchmarks/normals_sphere.py [--smoothness 0.03 0.3 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from lumitexel import cluster, fit_normals, project
from lumitexel.heldout import heldout_chain
from lumitexel.options import ClusterOptions, NormalOptions

sys.path.insert(0, str(Path(__file__).resolve().parent))
from heldout_selection import studio_set  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--smoothness", nargs="*", default=["0.03", "0.3", "3"])
    args = ap.parse_args()
    lt, k, frac = studio_set()
    true = lt.position / np.linalg.norm(lt.position, axis=1, keepdims=True)
    print(f"{lt!r}")
    cl = cluster(lt, k)
    sv = project(lt, cl)
    sv.parameters["clustering"] = cl.parameters
    for v in ["0"] + [x for x in args.smoothness if x != "0"]:
        out = fit_normals(lt, sv, normal_smoothness=v)
        n = out.normals.astype(np.float64)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        a = np.degrees(np.arccos(np.clip(np.sum(n * true, axis=1), -1.0, 1.0)))
        h = heldout_chain(lt, ClusterOptions(materials=k),
                          normal_options=NormalOptions(normal_smoothness=v), fraction=frac,
                          seed=0)  # fmt: skip
        held = ", ".join(f"{st['stage']} {st['heldout']['relative_rms']:.2%}" for st in h["stages"])
        print(f"normal_smoothness {v}: F {out.rms['F']:.4f} NF {out.rms['NF']:.4f}; normals vs "
              f"truth mean {a.mean():.2f} median {np.median(a):.2f} max {a.max():.2f} deg; "
              f"held-out relative RMS {held}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
