"""Renderers for reconstructions (paper §10).

:class:`ModelRenderer` renders a model directory (textures over the atlas, mip-maps,
AOVs, supersampling, point-based rendering; see its docstring and
docs/model-format.md).  :class:`SVBRDFRenderer` renders a fit without textures: it ray
traces a mesh with Embree under a point light, like the virtual studio, but every
surface point takes the BRDF of its nearest lumitexel (in 3-D position, scipy's
cKDTree): the weighted sum of its cluster's basis BRDFs, in the frame of the
lumitexel's fitted normal when the SVBRDF has normals (§10), times ``u_z I / d^2``, with
shadow rays.  The camera model is the capture format's (OpenCV intrinsics,
``world_to_camera``), so a rendering lines up pixel for pixel with a photograph of the
same view; pixels that miss the object are 0.
"""

from __future__ import annotations

import copy
import math

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from .brdf.lafortune import channel_value, predict, stack_params
from .capture import Camera
from .errors import InputError
from .geometry import Mesh, Raycaster, camera_rays, project_points
from .lumitexels import LumitexelSet
from .model import COVERED, Model, corner_tangents, texel_frames
from .options import AOVS, MAX_IMAGE_SIDE, MAX_PIXELS
from .projection import SVBRDF
from .tint import expand_tint

__all__ = ["AOVS", "ModelRenderer", "SVBRDFRenderer", "check_render_size", "mip_pyramid",
           "trace_image"]  # fmt: skip


def _cast(raycaster: Raycaster, camera: Camera, world_to_camera, jitter=(0.0, 0.0)):
    """Primary rays through the pixel centres (+ ``jitter``) of a view.

    Returns ``hit`` (H*W,) bool and, for hit pixels, ``points, dirs, t, face, bary``.
    """
    h, w = camera.height, camera.width
    ys, xs = np.mgrid[0:h, 0:w]
    pix = np.stack([xs.ravel() + jitter[0], ys.ravel() + jitter[1]], axis=1).astype(np.float64)
    org, dirs = camera_rays(camera, np.asarray(world_to_camera, dtype=np.float64), pix)
    t, face, bary = raycaster.intersect(org, dirs)
    hit = face >= 0
    # the hit point from the triangle and its barycentrics lies on the surface; o + t d
    # carries Embree's float32 error in t, which for a far camera can put the point
    # behind the surface (and in its own shadow)
    p = raycaster.mesh.interpolate_points(face[hit], bary[hit])
    return hit, p, dirs[hit], t[hit], face[hit], bary[hit]


def _light(raycaster: Raycaster, points, normals, light_position, intensity):
    """Unit light directions and ``I / d^2`` per point, 0 where a shadow ray is blocked."""
    to_l = np.asarray(light_position, dtype=np.float64) - points
    dist = np.linalg.norm(to_l, axis=1)
    lvec = to_l / dist[:, None]
    off = raycaster.offset
    shadow = raycaster.occluded(points + off * normals, lvec, dist - 2 * off)
    inten = np.asarray(intensity, dtype=np.float64)
    return lvec, (inten / dist[:, None] ** 2) * (~shadow)[:, None]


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
    hit, p, dirs, _, face, bary = _cast(raycaster, camera, world_to_camera)
    img = np.zeros((h * w, 3))
    if hit.any():
        n = raycaster.mesh.interpolate_normals(face, bary)
        lvec, irr = _light(raycaster, p, n, light_position, intensity)
        img[hit] = shade(p, n, face, lvec, -dirs) * irr
    faces = np.full(h * w, -1, dtype=np.int64)
    faces[hit] = face
    return img.reshape(h, w, 3).astype(np.float32), faces.reshape(h, w)


class SVBRDFRenderer:
    """Render a reconstruction (mesh + lumitexel positions + SVBRDF) from any view."""

    def __init__(self, mesh: Mesh, lumitexels: LumitexelSet, svbrdf: SVBRDF):
        if svbrdf.labels.shape != (lumitexels.n_lumitexels,):
            raise InputError("the SVBRDF and the lumitexel set have different sizes")
        self.mesh = mesh
        self.raycaster = Raycaster(mesh)
        self.tree = cKDTree(lumitexels.position.astype(np.float64))
        svbrdf = expand_tint(svbrdf)  # a tint as its untinted equivalent (lumitexel.tint)
        self.svbrdf = svbrdf
        self.normals = None if svbrdf.normals is None else svbrdf.normals.astype(np.float64)
        self.params = [stack_params(b) for b in svbrdf.bases]

    def shade(self, points, mesh_normals, faces, light, view):
        """``f_pi(u, v) u_z`` (m, 3) at surface points for unit light/view directions."""
        _, nearest = self.tree.query(points)
        labels = self.svbrdf.labels[nearest]
        normals = mesh_normals if self.normals is None else self.normals[nearest]
        out = np.zeros((points.shape[0], 3))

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
        check_render_size(camera)
        img, _ = trace_image(self.raycaster, camera, world_to_camera, light_position, intensity,
                             self.shade)  # fmt: skip
        return img


# ------------------------------------------------------------- texture-based renderer
# AOVS (from lumitexel.options): the AOVs the model renderer can write besides the radiance.


def check_render_size(camera: Camera, spp: int = 1) -> None:
    """:class:`InputError` for an image too large to render (at most ``MAX_IMAGE_SIDE``
    pixels per side and ``MAX_PIXELS`` in all; the buffers take ~200 bytes a pixel) or
    ``spp`` < 1."""
    w, h = int(camera.width), int(camera.height)
    if not (1 <= w <= MAX_IMAGE_SIDE and 1 <= h <= MAX_IMAGE_SIDE) or w * h > MAX_PIXELS:
        raise InputError(f"camera {w} x {h}: cannot render more than {MAX_IMAGE_SIDE} pixels "
                         f"per side and {MAX_PIXELS} pixels")  # fmt: skip
    if not isinstance(spp, int | np.integer) or spp < 1:
        raise InputError(f"spp must be an integer >= 1, got {spp!r}")


def mip_pyramid(texture, levels: int | None = None):
    """Mip-map levels of an (S, S, c) texture by 2x2 averaging (odd sizes padded by edge
    replication), flattened for the kernels.

    Returns
    -------
    flat : (total, c) float32
        All levels' texels, level by level, row-major.
    offsets : (L,) int64
        First row of each level in ``flat``.
    sizes : (L,) int64
        Edge length of each level (level 0 = S, then ceil(S / 2), ... down to 1).
    """
    tex = np.asarray(texture, dtype=np.float32)
    lv = [tex]
    while lv[-1].shape[0] > 1 and (levels is None or len(lv) < levels):
        a = lv[-1]
        if a.shape[0] % 2:
            a = np.concatenate([a, a[-1:]], axis=0)
            a = np.concatenate([a, a[:, -1:]], axis=1)
        lv.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
    sizes = np.array([a.shape[0] for a in lv], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes**2)[:-1]]).astype(np.int64)
    flat = np.concatenate([a.reshape(-1, tex.shape[2]) for a in lv], axis=0)
    return np.ascontiguousarray(flat, dtype=np.float32), offsets, sizes


@nb.njit(cache=True, inline="always")
def _bilinear_add(flat, off, s, u, v, scale, acc):
    x = u * s - 0.5
    y = v * s - 0.5
    x0 = math.floor(x)
    y0 = math.floor(y)
    fx = x - x0
    fy = y - y0
    for dy in range(2):
        yy = min(max(int(y0) + dy, 0), s - 1)
        wy = fy if dy == 1 else 1.0 - fy
        for dx in range(2):
            xx = min(max(int(x0) + dx, 0), s - 1)
            wgt = scale * wy * (fx if dx == 1 else 1.0 - fx)
            if wgt == 0.0:
                continue
            row = off + yy * s + xx
            for j in range(acc.shape[0]):
                acc[j] += wgt * flat[row, j]


@nb.njit(cache=True, parallel=True)
def _shade_texture(uv, level, tan, bit, nrm, light, view, wflat, nflat, offsets, sizes, params,
                   out, out_n, out_w):  # fmt: skip
    """Per hit: trilinear weights and tangent-space normal, ``sum_k w_k f_k(u, v) u_z``."""
    nlev = sizes.shape[0]
    kk = params.shape[0]
    for i in nb.prange(uv.shape[0]):
        acc_w = out_w[i]
        for j in range(kk):
            acc_w[j] = 0.0
        tn = np.zeros(3)
        lv = min(max(level[i], 0.0), nlev - 1.0)
        l0 = int(math.floor(lv))
        fr = lv - l0
        l1 = min(l0 + 1, nlev - 1)
        _bilinear_add(wflat, offsets[l0], sizes[l0], uv[i, 0], uv[i, 1], 1.0 - fr, acc_w)
        _bilinear_add(nflat, offsets[l0], sizes[l0], uv[i, 0], uv[i, 1], 1.0 - fr, tn)
        if fr > 0.0:
            _bilinear_add(wflat, offsets[l1], sizes[l1], uv[i, 0], uv[i, 1], fr, acc_w)
            _bilinear_add(nflat, offsets[l1], sizes[l1], uv[i, 0], uv[i, 1], fr, tn)
        n = np.empty(3)
        for d in range(3):
            n[d] = tn[0] * tan[i, d] + tn[1] * bit[i, d] + tn[2] * nrm[i, d]
        norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        if norm <= 0.0:
            for d in range(3):
                n[d] = nrm[i, d]
            norm = 1.0
        uz = 0.0
        vz = 0.0
        uvd = 0.0
        for d in range(3):
            n[d] /= norm
            out_n[i, d] = n[d]
            uz += light[i, d] * n[d]
            vz += view[i, d] * n[d]
            uvd += light[i, d] * view[i, d]
        for c in range(3):
            out[i, c] = 0.0
        if uz <= 0.0 or vz <= 0.0:
            continue
        for k in range(kk):
            wk = acc_w[k]
            if wk <= 1e-12:
                continue
            for c in range(3):
                out[i, c] += wk * channel_value(params[k], c, uz, vz, uvd) * uz


@nb.njit(cache=True)
def _splat(px, py, z, radius, h, w, zbuf, owner):
    """Z-buffer of discs: each point covers the pixels within ``radius`` of its centre."""
    for i in range(px.shape[0]):
        r = radius[i]
        x0 = max(int(math.ceil(px[i] - r)), 0)
        x1 = min(int(math.floor(px[i] + r)), w - 1)
        y0 = max(int(math.ceil(py[i] - r)), 0)
        y1 = min(int(math.floor(py[i] + r)), h - 1)
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                if (x - px[i]) ** 2 + (y - py[i]) ** 2 <= r * r and z[i] < zbuf[y, x]:
                    zbuf[y, x] = z[i]
                    owner[y, x] = i


@nb.njit(cache=True, parallel=True)
def _shade_points(weights, normals, light, view, params, out):
    for i in nb.prange(weights.shape[0]):
        uz = 0.0
        vz = 0.0
        uvd = 0.0
        for d in range(3):
            uz += light[i, d] * normals[i, d]
            vz += view[i, d] * normals[i, d]
            uvd += light[i, d] * view[i, d]
        for c in range(3):
            out[i, c] = 0.0
        if uz <= 0.0 or vz <= 0.0:
            continue
        for k in range(params.shape[0]):
            wk = weights[i, k]
            if wk <= 1e-12:
                continue
            for c in range(3):
                out[i, c] += wk * channel_value(params[k], c, uz, vz, uvd) * uz


class ModelRenderer:
    """Render a :class:`~lumitexel.model.Model` under a point light (§10).

    Per pixel (Embree primary ray): the texel of the hit point, the trilinearly filtered
    (mip-mapped) weight texture and tangent-space normal, the weighted sum of all basis
    BRDFs in the local frame of the normal-mapped normal, times ``u_z I / d^2``, with a
    shadow ray from the geometric surface.  The camera model is the capture format's.

    Mip level (§10): ``log2`` of the pixel footprint in texels, ``rho = t / sqrt(fx fy) /
    sqrt(max(|cos|, 0.1)) * texels_per_metre(face) / n_ss`` (``t`` the hit distance,
    ``cos`` between the ray and the face normal, ``n_ss`` the supersampling grid edge);
    averaging weights is exact for the BRDF blend, averaging normals (renormalized) is
    the usual approximation.

    ``points=True`` instead forward-projects the model's covered texels as discs
    (radius 0.75 texel footprint, at least 0.71 pixel) into a z-buffer (§10, point-based
    rendering), each shaded with its own weights and normal.
    """

    def __init__(self, model, mipmap: bool = True):
        self.model = model
        self._mipmap = mipmap
        mesh = model.mesh
        self.raycaster = Raycaster(mesh)
        self.tangents = corner_tangents(mesh)
        self.params = np.ascontiguousarray(model.basis_params(), dtype=np.float64)
        levels = None if mipmap else 1
        self.wflat, self.offsets, self.sizes = mip_pyramid(model.weights, levels)
        self.nflat, _, _ = mip_pyramid(model.normal, levels)
        s = model.texture_size
        p = mesh.vertices[mesh.faces]
        world = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        t = mesh.face_uvs
        d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        uva = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]) * s * s
        self.texels_per_metre = np.sqrt(uva / np.maximum(world, 1e-300))
        self._covered = COVERED
        self._points = None

    def with_normal_map(self, normal) -> ModelRenderer:
        """A renderer of the same model with the tangent-space normal map ``normal``
        (size, size, 3) in place of its own (e.g. the mesh normals, (0, 0, 1)
        everywhere), sharing this one's ray-casting scene and tangent frames."""
        m = self.model
        other = copy.copy(self)
        other.model = Model(m.mesh, m.bases, m.weights, m.cluster, normal, m.coverage)
        other.nflat, _, _ = mip_pyramid(normal, None if self._mipmap else 1)
        other._points = None
        return other

    # ------------------------------------------------------------------ textures
    def _shade_hits(self, face, bary, dirs, t, lvec, camera, n_ss):
        mesh = self.model.mesh

        tan, bit, nrm = texel_frames(mesh, self.tangents, face, bary)
        fu = mesh.face_uvs[face]
        u, v = bary[:, 0:1], bary[:, 1:2]
        uv = (1.0 - u - v) * fu[:, 0] + u * fu[:, 1] + v * fu[:, 2]
        fn = mesh.face_normals()[face]
        cos = np.abs(np.einsum("ij,ij->i", fn, dirs))
        foot = t / math.sqrt(camera.fx * camera.fy) / np.sqrt(np.maximum(cos, 0.1)) / n_ss
        level = np.log2(np.maximum(foot * self.texels_per_metre[face], 1.0))
        m = face.size
        out = np.zeros((m, 3))
        out_n = np.zeros((m, 3))
        out_w = np.zeros((m, self.params.shape[0]))
        _shade_texture(np.ascontiguousarray(uv), level, tan, bit, nrm, lvec,
                       np.ascontiguousarray(-dirs), self.wflat, self.nflat, self.offsets,
                       self.sizes, self.params, out, out_n, out_w)  # fmt: skip
        return out, out_n, out_w

    def render(self, camera: Camera, world_to_camera, light_position, intensity,
               aovs=(), spp: int = 1, points: bool = False) -> dict:  # fmt: skip
        """Render one view.

        Parameters
        ----------
        camera : Camera
        world_to_camera : (4, 4) float
        light_position : (3,) float
        intensity : (3,) float
            The light's radiant intensity in image units (as in the capture).
        aovs : sequence of str
            Any of ``"normal"`` (world-space unit normal), ``"cluster"`` (the cluster with
            the largest weight sum), ``"weights"`` (that cluster's basis weights).
        spp : int
            Samples per pixel on a stratified ``n x n`` grid (``n = round(sqrt(spp))``).
        points : bool
            Point-based rendering of the covered texels instead of ray tracing.

        Returns
        -------
        dict
            ``"radiance"`` (H, W, 3) float32 (0 off the object) and each AOV
            (``normal`` (H, W, 3), ``cluster`` (H, W), ``weights`` (H, W, m); NaN off the
            object).
        """
        bad = [a for a in aovs if a not in AOVS]
        if bad:
            raise InputError(f"unknown AOV {bad[0]!r} (known: {', '.join(AOVS)})")
        check_render_size(camera, spp)
        if points:
            return self._render_points(camera, world_to_camera, light_position, intensity, aovs)
        h, w = camera.height, camera.width
        n = max(1, int(round(math.sqrt(spp))))
        jit = [((i + 0.5) / n - 0.5, (j + 0.5) / n - 0.5) for j in range(n) for i in range(n)]
        img = np.zeros((h * w, 3))
        result = self._aovs(aovs, np.zeros(h * w, bool), None, None, h, w)
        for jj in jit:
            out = self._trace(camera, world_to_camera, light_position, intensity, jj, n)
            if out is not None:
                img[out[0]] += out[1] / len(jit)
                if n == 1:
                    result = self._aovs(aovs, out[0], out[2], out[3], h, w)
        if aovs and n > 1:  # AOVs of the pixel centres
            out = self._trace(camera, world_to_camera, light_position, intensity, (0.0, 0.0), 1)
            if out is not None:
                result = self._aovs(aovs, out[0], out[2], out[3], h, w)
        result["radiance"] = img.reshape(h, w, 3).astype(np.float32)
        return result

    def _trace(self, camera, world_to_camera, light_position, intensity, jitter, n_ss):
        hit, p, dirs, t, face, bary = _cast(self.raycaster, camera, world_to_camera, jitter)
        if not hit.any():
            return None
        geo = self.model.mesh.interpolate_normals(face, bary)
        lvec, irr = _light(self.raycaster, p, geo, light_position, intensity)
        out, out_n, out_w = self._shade_hits(face, bary, dirs, t, lvec, camera, n_ss)
        return hit, out * irr, out_n, out_w

    def _aovs(self, aovs, hit, out_n, out_w, h, w) -> dict:
        res = {}
        m = self.model.basis_size
        nc = len(self.model.bases)
        if "normal" in aovs:
            a = np.full((h * w, 3), np.nan, np.float32)
            if out_n is not None:
                a[hit] = out_n
            res["normal"] = a.reshape(h, w, 3)
        if "cluster" in aovs or "weights" in aovs:
            cl = np.full(h * w, np.nan, np.float32)
            wt = np.full((h * w, m), np.nan, np.float32)
            if out_w is not None:
                per = out_w.reshape(-1, nc, m)
                best = np.argmax(per.sum(axis=2), axis=1)
                cl[hit] = best
                wt[hit] = per[np.arange(best.size), best]
            if "cluster" in aovs:
                res["cluster"] = cl.reshape(h, w)
            if "weights" in aovs:
                res["weights"] = wt.reshape(h, w, m)
        return res

    # ------------------------------------------------------------------ points
    def _point_set(self):
        if self._points is None:
            model = self.model
            face, bary, tx = model.atlas_texels()
            keep = model.coverage[tx[:, 1], tx[:, 0]] == self._covered
            face, bary, tx = face[keep], bary[keep], tx[keep]
            pos = model.mesh.interpolate_points(face, bary)
            _, nrm = model.world_normals()
            nrm = nrm[keep]
            geo = model.mesh.interpolate_normals(face, bary)
            wt = model.weights[tx[:, 1], tx[:, 0]].astype(np.float64)
            foot = 1.0 / self.texels_per_metre[face]
            self._points = (pos, np.ascontiguousarray(nrm), geo, np.ascontiguousarray(wt), foot)
        return self._points

    def _render_points(self, camera, world_to_camera, light_position, intensity, aovs):
        pos, nrm, geo, wt, foot = self._point_set()
        h, w = camera.height, camera.width
        w2c = np.asarray(world_to_camera, dtype=np.float64)
        centre = -w2c[:3, :3].T @ w2c[:3, 3]
        front = np.einsum("ij,ij->i", centre - pos, geo) > 0
        uvp, z = project_points(camera, w2c, pos)
        ok = front & (z > 0)
        idx = np.flatnonzero(ok)
        rad = np.maximum(0.75 * foot[idx] * math.sqrt(camera.fx * camera.fy) / z[idx], 0.71)
        zbuf = np.full((h, w), np.inf)
        owner = np.full((h, w), -1, dtype=np.int64)
        _splat(uvp[idx, 0].copy(), uvp[idx, 1].copy(), z[idx].copy(), rad, h, w, zbuf, owner)
        owner = owner.ravel()
        hit = owner >= 0
        sel = idx[owner[hit]]
        img = np.zeros((h * w, 3))
        result = self._aovs(aovs, np.zeros(h * w, bool), None, None, h, w)
        if sel.size:
            uniq, inv = np.unique(sel, return_inverse=True)
            p = pos[uniq]
            lvec, irr = _light(self.raycaster, p, geo[uniq], light_position, intensity)
            vdir = centre - p
            vdir /= np.linalg.norm(vdir, axis=1, keepdims=True)
            out = np.zeros((uniq.size, 3))
            _shade_points(wt[uniq], nrm[uniq], lvec, vdir, self.params, out)
            img[hit] = (out * irr)[inv]
            result = self._aovs(aovs, hit, nrm[sel], wt[sel], h, w)
        result["radiance"] = img.reshape(h, w, 3).astype(np.float32)
        return result
