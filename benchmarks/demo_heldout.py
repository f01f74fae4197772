"""Where the demo's held-out relighting error comes from (issue 15).

Renders the held-out views of a ``lumitexel demo`` work directory with the model and
with models that swap one ingredient for the truth or for something simpler, all on the
same atlas of the scan mesh:

- ``truth``: the studio's materials and the true (bumpy) normals as a normal map: the
  floor any model on the scan mesh can reach (what remains: the scan's silhouettes,
  shadows and parallax, the texture resolution);
- ``truth, scan normals``: the true materials under the scan's normals;
- ``model``: the reconstruction; ``model, scan normals``: its normal map replaced by the
  mesh normals; ``model, true normals``: by the true normals;
- ``model, true normals at K samples``: the true normals on the texels with K samples
  alone (groups 0, 1-2, 3-4, 5-6, >= 7; and the texels with >= 7 samples by their
  map's error against the truth), the model's elsewhere: whose normal errors the
  held-out error comes from;
- ``cluster BRDF``: every texel its cluster's BRDF alone (weights of the basis blend
  closest to the cluster BRDF), the model's normals.

Per held-out view: relative RMS, and the model's squared error split by pixel class
(silhouette mismatch, hole-filled texels, samples per texel, highlights).

Run:  .venv/bin/python benchmarks/demo_heldout.py /tmp/demo-quick
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation, binary_erosion
from scipy.spatial import cKDTree

from lumitexel.brdf import from_json
from lumitexel.capture import load_capture
from lumitexel.geometry import Raycaster, camera_rays
from lumitexel.lumitexels import LumitexelSet
from lumitexel.model import COVERED, Model, corner_tangents, texel_frames
from lumitexel.projection import SVBRDF, cluster_prior_weights
from lumitexel.render import ModelRenderer
from lumitexel.studio import bump_normals


def with_(model, **kw):
    d = dict(mesh=model.mesh, bases=model.bases, weights=model.weights, cluster=model.cluster,
             normal=model.normal, coverage=model.coverage)  # fmt: skip
    d.update(kw)
    return Model(**d)


def texel_world(model):
    face, bary, tx = model.atlas_texels()
    pos = model.mesh.interpolate_points(face, bary)
    t, b, n = texel_frames(model.mesh, corner_tangents(model.mesh), face, bary)
    return tx, pos, (t, b, n)


def to_tangent(world, frames):
    loc = np.stack([np.einsum("ij,ij->i", world, a) for a in frames], axis=1)
    return loc / np.linalg.norm(loc, axis=1, keepdims=True)


def angle(a, b):
    """(k,) degrees between unit vectors ``a``, ``b`` (k, 3)."""
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def blurred_truth(points, sigma, samples=32, seed=0):
    """The true normals averaged over a Gaussian of ``sigma`` on each point's tangent
    plane (``samples`` seeded draws; what a pixel of that footprint averages)."""
    u = points / np.linalg.norm(points, axis=1, keepdims=True)
    helper = np.where(np.abs(u[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(u, e1)
    rng = np.random.default_rng(seed)
    acc = np.zeros_like(points)
    for _ in range(samples):
        off = rng.normal(size=(points.shape[0], 2)) * sigma
        acc += bump_normals(points + off[:, :1] * e1 + off[:, 1:] * e2)
    return acc / np.linalg.norm(acc, axis=1, keepdims=True)


def pixel_texels(model, cam, w2c):
    rc = Raycaster(model.mesh)
    h, w = cam.height, cam.width
    ys, xs = np.mgrid[0:h, 0:w]
    pix = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    org, dirs = camera_rays(cam, np.asarray(w2c, np.float64), pix)
    _, face, bary = rc.intersect(org, dirs)
    hit = face >= 0
    fu = model.mesh.face_uvs[face[hit]]
    u, v = bary[hit, 0:1], bary[hit, 1:2]
    uv = (1 - u - v) * fu[:, 0] + u * fu[:, 1] + v * fu[:, 2]
    s = model.texture_size
    tx = np.clip(np.floor(uv * s).astype(np.int64), 0, s - 1)
    out = np.full((h * w, 2), -1, np.int64)
    out[hit] = tx
    return hit.reshape(h, w), out.reshape(h, w, 2)


def rel(got, ref, obj):
    return float(np.sqrt(np.mean((got[obj] - ref[obj]) ** 2) / np.mean(ref[obj] ** 2)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("demo_dir")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    root = Path(args.demo_dir)
    work, truth_dir = root / "work", root / "capture" / "truth"
    model = Model.load(work / "model")
    held = load_capture(truth_dir / "heldout.json")
    fit_dir = work / "normals" if (work / "normals" / "svbrdf.json").is_file() else work / "project"
    sv = SVBRDF.load(fit_dir)
    lt = LumitexelSet.load(work / "resample" / "lumitexels.npz")
    s = model.texture_size

    # truth per texel: material (sector) and bump normal, from the nearest truth vertex
    surf = np.load(truth_dir / "surface.npz")
    doc = json.loads((truth_dir / "materials.json").read_text())
    mats = [from_json(m) for m in doc["materials"]]
    tx, pos, frames = texel_world(model)
    tv = surf["vertices"] / np.linalg.norm(surf["vertices"], axis=1, keepdims=True)
    _, near = cKDTree(tv).query(pos / np.linalg.norm(pos, axis=1, keepdims=True))
    tmat = np.argmax(surf["material_weights"][near, : len(mats)], axis=1)
    tn_world = bump_normals(pos)
    tnorm = np.tile(np.array([0, 0, 1], np.float32), (s, s, 1))
    tnorm[tx[:, 1], tx[:, 0]] = to_tangent(tn_world, frames)
    tw = np.zeros((s, s, len(mats)), np.float32)
    tw[tx[:, 1], tx[:, 0], tmat] = 1.0
    tcl = np.full((s, s), -1, np.int32)
    tcl[tx[:, 1], tx[:, 0]] = tmat
    flat = np.tile(np.array([0, 0, 1], np.float32), (s, s, 1))
    truth = Model(model.mesh, [[m] for m in mats], tw, tcl, tnorm, model.coverage)
    # diffuse-only truth: where the truth's lobe adds more than the diffuse part = highlight
    dmats = []
    for m in mats:
        j = m.to_json()
        for lobe in j["lobes"]:
            lobe["Cx"], lobe["Cz"] = [0.0] * 3, [0.0] * 3
        dmats.append(from_json(j))
    tdiff = Model(model.mesh, [[m] for m in dmats], tw, tcl, tnorm, model.coverage)

    # cluster BRDF alone in the model's own basis
    m = model.basis_size
    cw = np.zeros_like(model.weights)
    for c, basis in enumerate(model.bases):
        pw = cluster_prior_weights(basis, sv.cluster_brdfs[c])
        sel = model.cluster == c
        cw[sel, c * m : c * m + len(basis)] = pw
    # samples per texel
    counts = np.zeros((s, s), np.int64)
    ltx = np.rint(lt.texel).astype(np.int64)
    counts[ltx[:, 1], ltx[:, 0]] = np.diff(lt.offsets)
    tnorm_model = with_(model, normal=tnorm)

    variants = {
        "truth (true BRDF, true normals)": truth,
        "truth, scan normals": with_(truth, normal=flat),
        "model": model,
        "model, scan normals": with_(model, normal=flat),
        "model, true normals": tnorm_model,
        "cluster BRDF, model normals": with_(model, weights=cw),
        "cluster BRDF, true normals": with_(model, weights=cw, normal=tnorm),
    }
    for lo, hi in ((0, 0), (1, 2), (3, 4), (5, 6), (7, None)):
        # the true normals on the texels with lo..hi samples alone: whose normals matter
        grp = (counts >= lo) & (counts <= (hi if hi is not None else counts.max()))
        name = f">= {lo}" if hi is None else (f"{lo}" if hi == lo else f"{lo}-{hi}")
        variants[f"model, true normals at {name} samples"] = with_(
            model, normal=np.where(grp[..., None], tnorm, model.normal)
        )
    # the best-seen texels (>= 7 samples) split by their map's error against the truth
    mn = model.normal.astype(np.float64)
    mn /= np.maximum(np.linalg.norm(mn, axis=2, keepdims=True), 1e-12)
    ang = np.degrees(np.arccos(np.clip(np.sum(mn * tnorm, axis=2), -1.0, 1.0)))
    best = counts[tx[:, 1], tx[:, 0]] >= 7
    v0 = held.views[0]
    foot = float(np.linalg.norm(np.asarray(v0.world_to_camera)[:3, 3])) / held.cameras[v0.camera].fx
    blurred = blurred_truth(pos[best], foot)
    a_t = ang[tx[best, 1], tx[best, 0]]
    a_b = angle(model.world_normals()[1][best], blurred)
    print(f"texels with >= 7 samples: {best.sum()}; map against the true normals "
          f"{a_t.mean():.3f} deg mean / {np.median(a_t):.3f} median; against the truth "
          f"averaged over a pixel's footprint ({foot:.4f}, Gaussian sigma): {a_b.mean():.3f} / "
          f"{np.median(a_b):.3f} (the averaging moves the truth by "
          f"{angle(bump_normals(pos[best]), blurred).mean():.3f} deg)\n")  # fmt: skip
    for lo, hi in ((0, 1), (1, 2), (2, 4), (4, 180)):
        grp = (counts >= 7) & (ang >= lo) & (ang < hi)
        variants[f"model, true normals at >= 7 samples, {lo}-{hi} deg off"] = with_(
            model, normal=np.where(grp[..., None], tnorm, model.normal)
        )
    for k in (3, 4, 5):  # the cluster BRDF where a texel has fewer than k samples
        few = (counts < k)[..., None]
        variants[f"model, cluster BRDF below {k} samples"] = with_(
            model, weights=np.where(few, cw, model.weights)
        )
    rend = {k: ModelRenderer(v) for k, v in variants.items()}
    rows, classes = {k: [] for k in variants}, []
    for view in held.views:
        cam = held.cameras[view.camera]
        ref = held.read_image(view)
        args_ = (cam, view.world_to_camera, view.light.position, view.light.intensity)
        imgs = {k: r.render(*args_)["radiance"] for k, r in rend.items()}
        dif = ModelRenderer(tdiff).render(*args_)["radiance"]
        hit, ptx = pixel_texels(model, cam, view.world_to_camera)
        obj = (ref.max(axis=2) > 0) | hit
        for k in variants:
            rows[k].append(rel(imgs[k], ref, obj))
        got = imgs["model"]
        err = ((got - ref) ** 2).sum(axis=2)
        tot = err[obj].sum()
        ptx_c = np.where(hit[..., None], ptx, 0)
        cov = model.coverage[ptx_c[..., 1], ptx_c[..., 0]]
        cnt = counts[ptx_c[..., 1], ptx_c[..., 0]]
        # silhouette mismatch: the true object covers the pixel and the scan not, or back
        sil = obj & ((ref.max(axis=2) > 0) != hit)
        # within 2 px of the scan's silhouette
        edge = (hit & ~binary_erosion(hit, iterations=2)) | (
            binary_dilation(hit, iterations=2) & ~hit
        )
        edge &= obj & ~sil
        hl = hit & ~sil & ~edge & (ref.sum(axis=2) > 1.5 * dif.sum(axis=2) + 1e-6)
        inner = hit & ~sil & ~edge
        cls = {
            "silhouette mismatch": sil,
            "2 px of the silhouette": edge,
            "hole-filled texel": inner & (cov != COVERED),
            "texel with 1-2 samples": inner & (cov == COVERED) & (cnt <= 2),
            "texel with 3-4 samples": inner & (cov == COVERED) & (cnt >= 3) & (cnt <= 4),
            "texel with >= 5 samples": inner & (cov == COVERED) & (cnt >= 5),
            "highlight (truth > 1.5x diffuse)": hl,
            "diffuse (rest)": inner & ~hl,
        }
        classes.append({k: (float(c.sum() / obj.sum()), float(err[c].sum() / tot))
                        for k, c in cls.items()})  # fmt: skip
    names = [v.id for v in held.views]
    print(f"{'relative RMS':36s}" + "".join(f"{n:>9s}" for n in names) + "     mean")
    for k, r in rows.items():
        print(f"{k:36s}" + "".join(f"{x:9.2%}" for x in r) + f"{np.mean(r):9.2%}")
    print("\nmodel's squared error by pixel class: share of pixels / share of error, per view")
    for k in classes[0]:
        print(f"{k:36s}" + "".join(f"  {c[k][0]:5.1%}/{c[k][1]:5.1%}" for c in classes))
    if args.json:
        Path(args.json).write_text(json.dumps({"views": names, "rms": rows, "classes": classes}))


if __name__ == "__main__":
    main()
