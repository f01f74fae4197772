"""Resampling of registered images into lumitexels (paper §5.1, §5.2).

This version implements the paper's per-pixel sampling (``sampling="pixels"``): every
triangle is assigned to the view in which its projected area is largest, and one
lumitexel is generated for every pixel of that view whose camera ray first hits the
triangle; position from the ray hit, normal interpolated from the vertex normals.

For each lumitexel and each view a reflectance sample is made when the point is

- inside that image (and its mask) and in front of the camera;
- visible from the camera (the camera ray towards the point first hits it, up to
  ``visibility_tol`` of the mesh size);
- lit (no occluder along the shadow ray to the light, Embree);
- above both horizons (``u_z > 0`` and ``v_z > 0`` with the interpolated normal);
- not at a depth discontinuity or shadow boundary of that view (§5.2): the view's depth
  map (camera z, background = 2x the farthest depth) is blurred with a ``filter_size``
  box filter and pixels whose blurred depth deviates by more than ``depth_step /
  filter_size`` are dropped (a depth step ``depth_step`` across a straight edge moves
  the box average of the pixels next to it by at least that much); likewise pixels
  where the box-blurred lit mask is strictly between 0 and 1 (near shadow edges);
- unsaturated (no channel at or above ``saturation``, when given).

Its colour is bilinearly interpolated at the projected position; the reflectance is
``r = L d^2 / I`` with ``d`` the distance to the light (§5.1).  ``depth_step``
defaults to 2 % of the mesh size.  The texel-atlas sampling of the capture issue
(``sampling="texels"``) is not implemented yet.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .capture import Capture
from .errors import InputError
from .geometry import Raycaster, camera_rays, load_mesh, project_points
from .lumitexels import LumitexelSet

__all__ = ["ResampleSummary", "resample"]


@dataclass
class ResampleSummary:
    """Counts of what resampling kept and dropped."""

    lumitexels: int = 0
    samples: int = 0
    dropped: dict = field(default_factory=dict)
    samples_per_lumitexel: list = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "lumitexels": self.lumitexels,
            "samples": self.samples,
            "dropped": dict(self.dropped),
            "samples_per_lumitexel_histogram": self.samples_per_lumitexel,
        }


def _box(img, k):
    import cv2

    return cv2.blur(img.astype(np.float64), (k, k), borderType=cv2.BORDER_REPLICATE)


class _ViewData:
    """Per-view maps: hit faces, points, depth, discontinuity and shadow-edge masks."""

    def __init__(self, capture, view, rc, filter_size, depth_step):
        cam = capture.cameras[view.camera]
        self.cam, self.view = cam, view
        self.w2c = view.world_to_camera
        h, w = cam.height, cam.width
        ys, xs = np.mgrid[0:h, 0:w]
        pix = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
        org, dirs = camera_rays(cam, self.w2c, pix)
        t, face, bary = rc.intersect(org, dirs)
        hit = face >= 0
        self.face = face.reshape(h, w)
        self.bary = bary.reshape(h, w, 2)
        pts = org + np.where(hit, t, 0.0)[:, None] * dirs
        self.points = pts.reshape(h, w, 3)
        z = pts @ self.w2c[2, :3] + self.w2c[2, 3]
        zmap = np.where(hit, z, np.nan).reshape(h, w)
        far = 2.0 * np.nanmax(zmap) if hit.any() else 1.0
        filled = np.where(np.isnan(zmap), far, zmap)
        k = int(filter_size)
        self.depth_bad = np.zeros((h, w), bool)
        if k > 1:
            self.depth_bad = np.abs(_box(filled, k) - filled) > depth_step / k
        # lit map for the shadow-boundary rule
        lit = np.zeros(h * w)
        if hit.any():
            p = pts[hit]
            n = rc.mesh.interpolate_normals(face[hit], bary[hit])
            to_l = view.light.position - p
            dist = np.linalg.norm(to_l, axis=1)
            occ = rc.occluded(p + rc.offset * n, to_l / dist[:, None], dist - 2 * rc.offset)
            facing = np.einsum("ij,ij->i", to_l, n) > 0
            lit[hit] = (~occ & facing).astype(np.float64)
        lit = lit.reshape(h, w)
        self.shadow_bad = np.zeros((h, w), bool)
        if k > 1:
            bl = _box(lit, k)
            self.shadow_bad = (bl > 1e-9) & (bl < 1 - 1e-9) & hit.reshape(h, w)
        self.image = capture.read_image(view)
        if self.image.shape[:2] != (h, w):
            raise InputError(
                f"view {view.id}: image is {self.image.shape[1]}x{self.image.shape[0]}, "
                f"camera {view.camera} is {w}x{h}"
            )
        self.mask = None
        if view.mask is not None:
            import cv2

            m = cv2.imread(str(view.mask), cv2.IMREAD_GRAYSCALE)
            if m is None or m.shape != (h, w):
                raise InputError(f"{view.mask}: unreadable or not {w}x{h}")
            self.mask = m > 127


def _bilinear(img, uv):
    h, w = img.shape[:2]
    x, y = uv[:, 0], uv[:, 1]
    x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return (
        img[y0, x0] * (1 - fx) * (1 - fy)
        + img[y0, x0 + 1] * fx * (1 - fy)
        + img[y0 + 1, x0] * (1 - fx) * fy
        + img[y0 + 1, x0 + 1] * fx * fy
    )


def resample(
    capture: Capture,
    *,
    sampling: str = "pixels",
    filter_size: int = 5,
    depth_step: float | None = None,
    shadow_filter: bool = True,
    depth_filter: bool = True,
    saturation: float | None = None,
    visibility_tol: float = 1e-3,
    min_samples: int = 1,
    progress: Callable[[str], None] | None = None,
):
    """Turn a calibrated capture into a lumitexel set (see the module docstring).

    Returns
    -------
    lumitexels : LumitexelSet
        With ``image`` (view index per sample) and ``origin`` (view, x, y).
    summary : ResampleSummary
    """
    if sampling != "pixels":
        raise InputError(f"sampling {sampling!r} is not implemented yet (use 'pixels')")
    if capture.needs_calibration:
        raise InputError(
            "the capture needs calibration first: " + ", ".join(capture.needs_calibration)
        )
    say = progress or (lambda msg: None)
    mesh = load_mesh(capture.mesh)
    rc = Raycaster(mesh)
    step = 0.02 * mesh.scale if depth_step is None else float(depth_step)
    views = [_ViewData(capture, v, rc, filter_size, step) for v in capture.views]
    say(f"ray cast {len(views)} views")
    # best view per face: largest projected area (faces facing the camera)
    nf = len(mesh.faces)
    area = np.zeros((len(views), nf))
    fn = mesh.face_normals()
    tri = mesh.vertices[mesh.faces]
    for j, vd in enumerate(views):
        uv, z = project_points(vd.cam, vd.w2c, tri.reshape(-1, 3))
        uv = uv.reshape(nf, 3, 2)
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        a = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        centre = -vd.w2c[:3, :3].T @ vd.w2c[:3, 3]
        facing = np.einsum("ij,ij->i", centre - tri.mean(axis=1), fn) > 0
        area[j] = np.where(facing & (z.reshape(nf, 3) > 0).all(axis=1), a, 0.0)
    best = np.argmax(area, axis=0)
    # lumitexels: pixels of each face's best view
    pos, nrm, origin = [], [], []
    for j, vd in enumerate(views):
        ys, xs = np.nonzero(vd.face >= 0)
        f = vd.face[ys, xs]
        sel = best[f] == j
        if vd.mask is not None:
            sel &= vd.mask[ys, xs]
        ys, xs, f = ys[sel], xs[sel], f[sel]
        pos.append(vd.points[ys, xs])
        nrm.append(mesh.interpolate_normals(f, vd.bary[ys, xs]))
        origin.append(np.stack([np.full(ys.size, j), xs, ys], axis=1))
    pos = np.concatenate(pos)
    nrm = np.concatenate(nrm)
    origin = np.concatenate(origin).astype(np.int32)
    n = pos.shape[0]
    if n == 0:
        raise InputError("no surface point is seen by any view")
    say(f"{n} lumitexels")
    dropped = dict.fromkeys(("outside", "occluded", "shadowed", "horizon", "depth_edge",
                             "shadow_edge", "mask", "saturated"), 0)  # fmt: skip
    owners, lights, viewsv, refl, ids = [], [], [], [], []
    for j, vd in enumerate(views):
        cam = vd.cam
        uv, z = project_points(cam, vd.w2c, pos)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] >= 0)
        inside &= uv[:, 1] <= cam.height - 1
        dropped["outside"] += int((~inside).sum())
        idx = np.flatnonzero(inside)
        centre = -vd.w2c[:3, :3].T @ vd.w2c[:3, 3]
        to_c = centre - pos[idx]
        dc = np.linalg.norm(to_c, axis=1)
        vdir = to_c / dc[:, None]
        t, _, _ = rc.intersect(np.broadcast_to(centre, to_c.shape), -vdir)
        visible = np.abs(t - dc) <= visibility_tol * rc.size
        dropped["occluded"] += int((~visible).sum())
        idx, vdir = idx[visible], vdir[visible]
        p, nn = pos[idx], nrm[idx]
        to_l = vd.view.light.position - p
        dl = np.linalg.norm(to_l, axis=1)
        ldir = to_l / dl[:, None]
        up = (np.einsum("ij,ij->i", ldir, nn) > 0) & (np.einsum("ij,ij->i", vdir, nn) > 0)
        dropped["horizon"] += int((~up).sum())
        idx, vdir, ldir, dl, p, nn = idx[up], vdir[up], ldir[up], dl[up], p[up], nn[up]
        shadow = rc.occluded(p + rc.offset * nn, ldir, dl - 2 * rc.offset)
        dropped["shadowed"] += int(shadow.sum())
        keep = ~shadow
        px = np.rint(uv[idx]).astype(np.int64)
        pxx, pxy = px[:, 0], px[:, 1]
        if depth_filter:
            bad = vd.depth_bad[pxy, pxx] & keep
            dropped["depth_edge"] += int(bad.sum())
            keep &= ~bad
        if shadow_filter:
            bad = vd.shadow_bad[pxy, pxx] & keep
            dropped["shadow_edge"] += int(bad.sum())
            keep &= ~bad
        if vd.mask is not None:
            bad = ~vd.mask[pxy, pxx] & keep
            dropped["mask"] += int(bad.sum())
            keep &= ~bad
        colour = _bilinear(vd.image.astype(np.float64), uv[idx])
        if saturation is not None:
            bad = (colour >= saturation).any(axis=1) & keep
            dropped["saturated"] += int(bad.sum())
            keep &= ~bad
        inten = np.asarray(vd.view.light.intensity, dtype=np.float64)
        owners.append(idx[keep])
        lights.append(ldir[keep])
        viewsv.append(vdir[keep])
        refl.append(colour[keep] * dl[keep, None] ** 2 / inten)
        ids.append(np.full(int(keep.sum()), j, dtype=np.int32))
    owner = np.concatenate(owners)
    order = np.argsort(owner, kind="stable")
    owner = owner[order]
    counts = np.bincount(owner, minlength=n)
    alive = counts >= min_samples
    keep_s = alive[owner]
    remap = np.cumsum(alive) - 1
    owner = remap[owner[keep_s]]
    counts = counts[alive]
    offsets = np.zeros(counts.size + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    lt = LumitexelSet(
        offsets=offsets,
        position=pos[alive],
        normal=nrm[alive],
        light=np.concatenate(lights)[order][keep_s],
        view=np.concatenate(viewsv)[order][keep_s],
        reflectance=np.concatenate(refl)[order][keep_s],
        image=np.concatenate(ids)[order][keep_s],
        origin=origin[alive],
    )
    hist = np.bincount(counts).tolist()
    summary = ResampleSummary(lt.n_lumitexels, lt.n_samples, dropped, hist)
    say(f"{lt.n_lumitexels} lumitexels, {lt.n_samples} samples; dropped {dropped}")
    return lt, summary
