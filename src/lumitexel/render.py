"""Relighting renderer for reconstructed SVBRDFs (first version, paper §10).

Ray traces a mesh with Embree under a point light, like the virtual studio, but every
surface point takes the BRDF of its nearest lumitexel (in 3-D position, scipy's
cKDTree): the weighted sum of its cluster's basis BRDFs, in the frame of the
lumitexel's fitted normal when the SVBRDF has normals (§10), times ``u_z I / d^2``, with
shadow rays.  The camera model is the capture format's (OpenCV intrinsics,
``world_to_camera``), so a rendering lines up pixel for pixel with a photograph of the
same view; pixels that miss the object are 0.

The model directory with textures, mip-maps and glTF export of the model issue are
not part of this first version.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .capture import Camera
from .errors import InputError
from .geometry import Mesh, Raycaster, camera_rays
from .lumitexels import LumitexelSet
from .projection import SVBRDF, _stack

__all__ = ["SVBRDFRenderer", "trace_image"]


def trace_image(raycaster: Raycaster, camera: Camera, world_to_camera, light_position, intensity,
                shade):  # fmt: skip
    """Ray trace one view under a point light with cast shadows (direct light only).

    ``shade(points, normals, faces, light_dirs, view_dirs)`` returns ``f u_z`` (m, 3) at
    the visible surface points; the radiance is that times ``I / d^2`` where the light is
    not occluded.

    Returns
    -------
    image : (H, W, 3) float32
    face : (H, W) int64
        Hit triangle per pixel, -1 for background.
    """
    h, w = camera.height, camera.width
    ys, xs = np.mgrid[0:h, 0:w]
    pix = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    org, dirs = camera_rays(camera, np.asarray(world_to_camera, dtype=np.float64), pix)
    t, face, bary = raycaster.intersect(org, dirs)
    hit = face >= 0
    img = np.zeros((h * w, 3))
    if hit.any():
        p = org[hit] + t[hit, None] * dirs[hit]
        n = raycaster.mesh.interpolate_normals(face[hit], bary[hit])
        to_l = np.asarray(light_position, dtype=np.float64) - p
        dist = np.linalg.norm(to_l, axis=1)
        lvec = to_l / dist[:, None]
        off = raycaster.offset
        shadow = raycaster.occluded(p + off * n, lvec, dist - 2 * off)
        rad = shade(p, n, face[hit], lvec, -dirs[hit])
        inten = np.asarray(intensity, dtype=np.float64)
        img[hit] = rad * (inten / dist[:, None] ** 2) * (~shadow)[:, None]
    return img.reshape(h, w, 3).astype(np.float32), face.reshape(h, w)


class SVBRDFRenderer:
    """Render a reconstruction (mesh + lumitexel positions + SVBRDF) from any view."""

    def __init__(self, mesh: Mesh, lumitexels: LumitexelSet, svbrdf: SVBRDF):
        if svbrdf.labels.shape != (lumitexels.n_lumitexels,):
            raise InputError("the SVBRDF and the lumitexel set have different sizes")
        self.mesh = mesh
        self.raycaster = Raycaster(mesh)
        self.tree = cKDTree(lumitexels.position.astype(np.float64))
        self.svbrdf = svbrdf
        self.normals = None if svbrdf.normals is None else svbrdf.normals.astype(np.float64)
        self.params = [_stack(b) for b in svbrdf.bases]

    def shade(self, points, mesh_normals, faces, light, view):
        """``f_pi(u, v) u_z`` (m, 3) at surface points for unit light/view directions."""
        _, nearest = self.tree.query(points)
        labels = self.svbrdf.labels[nearest]
        normals = mesh_normals if self.normals is None else self.normals[nearest]
        out = np.zeros((points.shape[0], 3))
        from .brdf.lafortune import predict

        for c, params in enumerate(self.params):
            sel = np.flatnonzero(labels == c)
            if sel.size == 0:
                continue
            w = self.svbrdf.weights[nearest[sel], : params.shape[0]].astype(np.float64)
            for k in range(params.shape[0]):
                out[sel] += w[:, k : k + 1] * predict(
                    params[k], light[sel], view[sel], normals[sel]
                )
        return out

    def render(self, camera: Camera, world_to_camera, light_position, intensity) -> np.ndarray:
        """Radiance image (H, W, 3) float32 in the capture's units."""
        img, _ = trace_image(self.raycaster, camera, world_to_camera, light_position, intensity,
                             self.shade)  # fmt: skip
        return img
