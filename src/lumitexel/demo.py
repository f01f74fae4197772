"""``lumitexel demo``: the whole tool on a virtual-studio object, with known answers.

Renders a capture of the built-in "bumpy" sphere (fine normal detail the smooth scan in
the capture lacks, three Lafortune materials as sectors) with held-out views, runs
:func:`lumitexel.pipeline.reconstruct` on it, and scores the result against the
studio's ground truth: the error chain, the held-out relighting error (from the report)
and the angular error of the reconstructed normal map against the true surface normals
(and, for reference, that of the scan's normals).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .capture import load_capture
from .model import COVERED, Model
from .pipeline import ReconstructConfig, reconstruct, sampled_refined_mesh
from .studio import builtin_scene, bump_normals, studio_capture, write_truth

__all__ = ["run_demo", "normal_errors"]


def normal_errors(model, true_normals: Callable) -> dict:
    """Mean / median angle (degrees) between a model's normal map at its covered texels
    and ``true_normals(points)``, and the same for the mesh's own normals (the model's
    mesh: the scan, or after the refine stage the refined mesh)."""

    face, bary, tx = model.atlas_texels()
    cov = model.coverage[tx[:, 1], tx[:, 0]] == COVERED
    _, world = model.world_normals()
    pos = model.mesh.interpolate_points(face[cov], bary[cov])
    truth = true_normals(pos)
    mesh_n = model.mesh.interpolate_normals(face[cov], bary[cov])

    def ang(a):
        return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, truth), -1.0, 1.0)))

    fit, scan = ang(world[cov]), ang(mesh_n)
    return {
        "fitted_mean": float(fit.mean()), "fitted_median": float(np.median(fit)),
        "scan_mean": float(scan.mean()), "scan_median": float(np.median(scan)),
    }  # fmt: skip


def calibration_errors(capture_dir, calibrated_doc) -> dict:
    """Calibrated values against the studio's ``truth/calibration.json``: focal length
    error (%), light position error (cm, mean and max over views), intensity error (%)."""

    truth = json.loads((Path(capture_dir) / "truth" / "calibration.json").read_text())
    cal = load_capture(calibrated_doc)
    name, tcam = next(iter(truth["cameras"].items()))
    cam = cal.cameras[name]
    tl = {v["id"]: np.asarray(v["light_position"]) for v in truth["views"]}
    err = [100 * np.linalg.norm(v.light.position - tl[v.id]) for v in cal.views]
    inten = np.asarray(truth["light_intensity"])
    # the merged images are in the sensor's units: compare I relative to the true radiance
    # scale, which the studio's sensor keeps at 1 (g(full) = 1, gain 1)
    ierr = 100 * (cal.views[0].light.intensity / inten - 1)
    return {"focal_pct": float(100 * (cam.fx / tcam["fx"] - 1)),
            "light_cm_mean": float(np.mean(err)), "light_cm_max": float(np.max(err)),
            "intensity_pct": [float(x) for x in ierr]}  # fmt: skip


def run_demo(
    out_dir,
    quick: bool = False,
    seed: int = 0,
    raw: bool = True,
    progress=None,
    overrides=None,
    flash: bool = False,
    heldout: bool = False,
):
    """Capture, reconstruct and score the demo object in ``out_dir``.

    With ``raw`` (default) the capture holds what a lab records — exposure brackets,
    dark frames, mirror-sphere images, checkerboards, a gray card — so the calibration
    stage runs first (the camera poses are given: a sphere-like object cannot be
    registered by its silhouette).  ``overrides``: configuration keys (public names, e.g.
    ``{"smoothness": "auto"}``) over the demo's; a second call on the same ``out_dir``
    reuses the capture and every stage whose options did not change.  With ``flash`` the
    light of every view is a flash at its camera (Nam et al. 2018); the capture is then
    calibrated (``raw`` is ignored: the mirror spheres locate lamps, not a flash) and
    lives in ``out_dir/capture-flash``, so a lamp demo and a flash demo share a folder.
    ``heldout`` runs the pipeline's held-out stage (every stage measured on views a second
    fit leaves out, :mod:`lumitexel.heldout`); off by default, since the demo compares
    re-renderings with its true held-out views anyway and the second fit doubles the time.

    Returns
    -------
    summary : dict
        The reconstruction summary (``work/summary.json``) plus ``"normal_error_deg"``.
    lines : list of str
        Headline lines for the console.
    """
    say = progress or (lambda msg: None)
    out = Path(out_dir)
    tag = "-flash" if flash else ""
    cap_dir, work = out / f"capture{tag}", out / f"work{tag}"
    views, (w, h) = (12, (256, 192)) if quick else (24, (320, 240))
    if not (cap_dir / "capture.json").is_file():
        say(f"virtual studio: {views} views {w}x{h} of the bumpy sphere, 3 materials"
            + (", flash on the camera" if flash else ""))  # fmt: skip
        scene = builtin_scene("bumpy", 3)
        studio_capture(cap_dir, scene, n_views=views, width=w, height=h, focal=1.15 * w,
                       noise=0.01, heldout=4, seed=seed,
                       lights="flash" if flash else "varied", raw=raw and not flash)  # fmt: skip
        write_truth(cap_dir, scene)
    # relative weighting separates the three equal studio sectors (uniform: 39 k / 46 k /
    # 57 k lumitexels for 45 k each)
    cfg = ReconstructConfig(materials=3, texture_size=256 if quick else 512,
                            weighting="relative", seed=seed,
                            **{"heldout": heldout, **(overrides or {})})  # fmt: skip
    summary = reconstruct(cap_dir, work, cfg, progress=say)
    model = Model.load(work / "model")
    nerr = normal_errors(model, bump_normals)
    # the model's mesh: the scan, or the scan displaced by the refine stage's normal map
    refined = sampled_refined_mesh(work)
    nerr["mesh"] = "refined" if refined else "scan"
    mesh_label = "the scan's normals"
    if refined:
        mesh_label = "the refined mesh's normals, the scan displaced by the first fit's map"
    summary["normal_error_deg"] = nerr
    lines = []
    if (work / "calibrate" / "capture.json").is_file():
        ce = calibration_errors(cap_dir, work / "calibrate" / "capture.json")
        summary["calibration_error"] = ce
        lines.append(
            f"  calibration vs truth: focal {ce['focal_pct']:+.2f} %, light position "
            f"{ce['light_cm_mean']:.1f} cm mean / {ce['light_cm_max']:.1f} cm max, intensity "
            + " / ".join(f"{x:+.1f}" for x in ce["intensity_pct"])
            + " %"
        )
    lines += [
        f"  normal map vs true normals: mean {nerr['fitted_mean']:.2f}°, median "
        f"{nerr['fitted_median']:.2f}° ({mesh_label}: {nerr['scan_mean']:.2f}° / "
        f"{nerr['scan_median']:.2f}°)",
        f"  capture: {cap_dir} (truth in {cap_dir / 'truth'})",
    ]
    return summary, lines
