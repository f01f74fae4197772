"""Virtual photo studio: ray-traced captures with known ground truth (docs/studio.md).

Renders a mesh whose faces carry Lafortune materials under a point light per view,
with cast shadows (Embree shadow rays), direct lighting only (no interreflections),
into the native capture format: ``capture.json``, ``mesh.ply`` and linear-radiance EXR
images.  Radiance at a pixel is ``L = f(u, v) u_z I / d^2`` with ``d`` the distance to
the light (§5.1), so a resampled reflectance sample ``L d^2 / I`` equals ``f u_z``.

Cameras are OpenCV pinholes (optional radial distortion) on a sphere around the object
with a light beside each (fixed or varied offsets) or on each (a flash); materials are
Lafortune (or GGX) with drift, smooth transitions and dust patches; objects are built in
(sphere, bumpy, bust, torus) or any mesh, with a smoother "scan" where the truth has fine
detail.  The raw acquisition (``raw=True``) renders what a lab records instead of
calibrated images: exposure brackets through :class:`Sensor`, dark frames, mirror-sphere
images (§4.1), silhouettes, checkerboards and a gray card.  Ground truth goes to ``truth/``.
"""

from __future__ import annotations

import math
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from .brdf.ggx import GGX
from .brdf.lafortune import Lafortune, predict_each
from .capture import (
    Camera,
    Capture,
    Checkerboard,
    Exposure,
    GrayCard,
    Light,
    RawCapture,
    RawView,
    Spheres,
    View,
    from_checkerboard,
    load_capture,
)
from .errors import InputError
from .files import atomic_write, save_npy, write_json
from .geometry import Mesh, Raycaster, camera_rays, load_mesh, project_points
from .imageio import write_exr, write_png
from .render import trace_image

__all__ = ["StudioScene", "look_at", "render_view", "studio_capture"]


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 OpenCV ``world_to_camera`` for a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # y down in the image
    r = np.stack([x, y, z])
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = -r @ eye
    return m


@dataclass
class StudioScene:
    """Geometry and materials of a studio object.

    ``mesh`` is the true surface that is rendered; ``scan`` (optional) is the "scanned"
    mesh written into the capture, smoother than the truth so that the normal-map stage
    has detail to recover (§9).
    """

    mesh: Mesh
    materials: list
    face_labels: np.ndarray
    scan: Mesh | None = None
    drift: float = 0.0
    #: width (fraction of a sector) of smooth blends between azimuthal material sectors
    transition: float = 0.0
    #: strength of dust / imperfection patches (0: none, 1: up to 90 % dust)
    dust: float = 0.0
    dust_seed: int = 0

    def material_weights(self, points, faces) -> np.ndarray:
        """Blend weights (m, M + 1) of the materials and, last, of :data:`DUST` at surface
        points: the face's material, or with ``transition`` a smoothstep blend across the
        borders of the azimuthal sectors; dust patches (Gaussian blobs of radius 12 % of
        the object size around 16 seeded surface directions) take a share ``a <= 0.9``."""
        m = points.shape[0]
        k = len(self.materials)
        w = np.zeros((m, k + 1))
        if self.transition > 0 and k > 1:
            phi = np.arctan2(points[:, 1], points[:, 0]) + math.pi
            s = phi / (2 * math.pi) * k
            idx = np.minimum(np.floor(s).astype(np.int64), k - 1)
            u = s - idx
            tau = float(self.transition)

            def smooth(x):
                x = np.clip(x, 0.0, 1.0)
                return x * x * (3 - 2 * x)

            prev = smooth(0.5 - u / tau)
            nxt = smooth(0.5 - (1 - u) / tau)
            rows = np.arange(m)
            w[rows, idx] = 1.0 - prev - nxt
            w[rows, (idx - 1) % k] += prev
            w[rows, (idx + 1) % k] += nxt
        else:
            w[np.arange(m), self.face_labels[faces]] = 1.0
        if self.dust > 0:
            rng = np.random.default_rng(self.dust_seed)
            centre = 0.5 * (self.mesh.vertices.min(0) + self.mesh.vertices.max(0))
            size = self.mesh.scale
            dirs = rng.normal(size=(16, 3))
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            d = points - centre
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12 * size)
            near = d @ dirs.T  # cosine to each blob's direction
            a = np.exp(-(1.0 - near) / (2 * 0.12**2)).sum(axis=1)
            a = np.clip(self.dust * a, 0.0, 0.9)
            w[:, :k] *= (1.0 - a)[:, None]
            w[:, k] = a
        return w

    def point_params(self, points, material):
        """Lafortune parameters (m, 3, pc) of ``material`` at surface points, with the
        within-material drift: ``rho_d`` times ``1 + drift sin(3x + 2y + 1)`` and ``N`` times
        ``1 + drift cos(2z - 3x)``, the lobe kept energy-normalized (modified Phong)."""
        base = self.materials[material].to_params()
        p = np.broadcast_to(base, (points.shape[0],) + base.shape).copy()
        if self.drift:
            x, y, z = points[:, 0], points[:, 1], points[:, 2]
            p[:, :, 0] *= (1.0 + self.drift * np.sin(3 * x + 2 * y + 1))[:, None]
            ne = p[:, :, 3::3] * (1.0 + self.drift * np.cos(2 * z - 3 * x))[:, None, None]
            ratio = p[:, :, 1::3] / p[:, :, 2::3]  # keep the off-specular ratio
            cz = ((ne + 2.0) / (2.0 * math.pi)) ** (1.0 / ne)
            p[:, :, 2::3], p[:, :, 1::3], p[:, :, 3::3] = cz, ratio * cz, ne
        return p

    def __post_init__(self):
        self.face_labels = np.asarray(self.face_labels, dtype=np.int64)
        if self.face_labels.shape != (len(self.mesh.faces),):
            raise InputError("face_labels needs one material index per face")
        if self.face_labels.min() < 0 or self.face_labels.max() >= len(self.materials):
            raise InputError("face_labels index missing materials")


def render_view(scene: StudioScene, raycaster: Raycaster, camera: Camera, world_to_camera,
                light_position, intensity):  # fmt: skip
    """Radiance image (H, W, 3) float32 and the per-pixel hit face (H, W) (-1 = background)."""

    def shade(points, normals, faces, light, view):
        rad = np.zeros((points.shape[0], 3))
        weights = scene.material_weights(points, faces)
        for j, brdf in enumerate([*scene.materials, DUST]):
            w = weights[:, j]
            sel = w > 0
            if not sel.any():
                continue
            if scene.drift and isinstance(brdf, Lafortune) and j < len(scene.materials):
                params = scene.point_params(points[sel], j)
                f = predict_each(params, light[sel], view[sel], normals[sel])
            else:
                f = brdf.predict(light[sel], view[sel], normals[sel])
            rad[sel] += w[sel, None] * f
        return rad

    return trace_image(raycaster, camera, world_to_camera, light_position, intensity, shade)


#: The dust / imperfection material of :meth:`StudioScene.material_weights`: matte gray.
DUST = Lafortune.modified_phong([0.30 / math.pi, 0.29 / math.pi, 0.27 / math.pi], [1.0], ks=0.0)

#: Light azimuth factors and heights of ``lights="varied"`` (cycled over the views).
_LIGHT_AZ = (1.0, -1.8, 2.6, -0.6, 1.6, -2.4)
_LIGHT_UP = (0.3, 0.9, -0.2, 1.4, 0.6, -0.1)


def studio_capture(
    out_dir,
    scene: StudioScene,
    n_views: int = 8,
    width: int = 96,
    height: int = 72,
    focal: float = 110.0,
    distance: float = 3.0,
    light_offset: float = 25.0,
    intensity=(10.0, 10.0, 10.0),
    noise: float = 0.0,
    mesh_transform=None,
    distortion=(0.0, 0.0),
    heldout: int = 0,
    seed: int = 0,
    lights: str = "fixed",
    raw: bool = False,
    raw_poses: bool = True,
    sensor: Sensor | None = None,
    flash_offset=(0.0, 0.0, 0.0),
):
    """Render a capture of ``scene`` into ``out_dir`` and load it back.

    Cameras sit on a sphere of radius ``distance`` around the mesh's centre (a ring at
    30° elevation, alternating up and down), each looking at the centre; the light of
    view ``i`` sits ``light_offset`` degrees beside its camera, so highlights appear.
    ``mesh_transform`` (4x4) is applied to the mesh written into the capture (not to the
    rendered one): a deliberate misregistration.  ``distortion = (k1, k2)`` gives the
    camera OpenCV radial distortion.  ``heldout`` extra views (cameras between the
    capture's azimuths at 15° elevation, lights on the other side) are rendered
    noise-free into ``truth/heldout/`` with ``truth/heldout.json`` (same layout as a
    capture document) for relighting tests.  ``lights="varied"`` moves the light of view
    ``i`` by ``light_offset`` times (1, -1.8, 2.6, -0.6, 1.6, -2.4) in azimuth and by
    (0.3, 0.9, -0.2, 1.4, 0.6, -0.1) x ``distance`` in height, cycling, so that every
    surface point is seen under several light-view angles (the BRDF is sampled beyond
    one phase angle, as in the paper's lab, §4).  ``lights="flash"`` puts the light of
    every view at its camera, offset by ``flash_offset`` (camera frame, metres; 0: the
    co-located flash of Nam et al. 2018), as a flash on the camera does (``light_offset``
    is unused).

    ``raw=True`` writes what a real lab records instead of calibrated fields (paper §4,
    see ``docs/studio.md``): per view exposure brackets through :class:`Sensor` and a
    dark frame, the two mirror-sphere images of §4.1 and a silhouette image with a
    perturbed ``initial_world_to_camera``; per capture checkerboard images (the camera
    entry keeps only its model and size) and a gray card.  With ``raw_poses=False`` the
    views carry no ``world_to_camera`` either (registration from the silhouettes).  The
    true values go to ``truth/calibration.json`` and the calibrated twin of the capture
    to ``truth/capture.json``.  The loaded capture is then uncalibrated.

    Returns
    -------
    Capture
    """
    if raw and lights == "flash":
        raise InputError("the raw studio acquisition locates lamps with mirror spheres; a "
                         "flash sits at the camera: use lights='flash' without raw")  # fmt: skip
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    mesh = scene.mesh
    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    rc = Raycaster(mesh)
    k1, k2 = (float(x) for x in distortion)
    cam = Camera("OPENCV", width, height, focal, focal, (width - 1) / 2, (height - 1) / 2, k1, k2)
    intensity = np.asarray(intensity, dtype=np.float64)
    views, clean, eyes_lights = [], [], []

    def noisy(img):
        return img * (1 + rng.uniform(-noise, noise, img.shape)).astype(np.float32)

    for i in range(n_views):
        eye, light = _view_eye_light(centre, distance, i, n_views, light_offset, lights,
                                     flash_offset)  # fmt: skip
        view, img, face = _render_into(out / "images", f"v{i:02d}", scene, rc, cam, eye, centre,
                                       light, intensity, noisy if noise else None)  # fmt: skip
        eyes_lights.append((eye, light))
        clean.append((img, face >= 0))
        views.append(view)
    if heldout:
        _heldout_capture(out, scene, rc, cam, centre, distance, heldout, intensity)
    _write_scan(out / "mesh.ply", scene, mesh_transform)
    capture = Capture(out, out / "mesh.ply", {"cam0": cam}, views)
    _check_highlights(out, scene, rc, eyes_lights)
    if raw:
        truth = Capture(out / "truth", out / "mesh.ply", {"cam0": cam}, views)
        truth.save(out / "truth" / "capture.json")
        capture = _raw_capture(out, capture, clean, intensity, rng, sensor or Sensor(),
                               raw_poses)  # fmt: skip
    capture.save(out / "capture.json")
    return load_capture(out / "capture.json", allow_uncalibrated=raw)


def _on_sphere(centre, distance, az, el, up=0.0):
    """The point at azimuth ``az`` and elevation ``el`` (radians) on the sphere of radius
    ``distance`` around ``centre``, raised by ``up`` times ``distance``."""
    return centre + distance * np.array(
        [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el) + up]
    )


def _view_eye_light(centre, distance, i, n_views, light_offset, lights, flash_offset=(0, 0, 0)):
    """Camera and light positions of capture view ``i`` (see :func:`studio_capture`)."""
    az = 2 * math.pi * i / n_views
    el = math.radians(30.0 if i % 2 == 0 else -10.0)
    if lights == "flash":
        eye = _on_sphere(centre, distance, az, el)
        w2c = look_at(eye, centre)
        off = np.asarray(flash_offset, dtype=np.float64).reshape(3)
        return eye, w2c[:3, :3].T @ (off - w2c[:3, 3])
    if lights == "varied":
        k = i % len(_LIGHT_AZ)
        az_l, up = az + math.radians(light_offset * _LIGHT_AZ[k]), _LIGHT_UP[k]
    elif lights == "fixed":
        az_l, up = az + math.radians(light_offset), 0.3
    else:
        raise InputError(f"lights must be 'fixed', 'varied' or 'flash', got {lights!r}")
    return _on_sphere(centre, distance, az, el), _on_sphere(centre, distance, az_l, el, up)


def _render_into(folder, vid, scene, rc, cam, eye, centre, light, intensity, noisy=None):
    """Render the view from ``eye`` towards ``centre`` into ``folder/vid.exr`` (through
    ``noisy`` when given): the :class:`View` (camera ``cam0``), the noise-free radiance
    image and the hit faces."""
    w2c = look_at(eye, centre)
    img, face = render_view(scene, rc, cam, w2c, light, intensity)
    path = folder / f"{vid}.exr"
    write_exr(path, img if noisy is None else noisy(img))
    return View(vid, "cam0", w2c, path, None, Light(light, intensity)), img, face


def _heldout_capture(out, scene, rc, cam, centre, distance, count, intensity):
    """Noise-free held-out views (cameras between the capture's azimuths at 15°
    elevation, lights 35° to the other side) as ``truth/heldout.json`` with the true
    mesh."""
    truth = out / "truth"
    views = []
    for i in range(count):
        az = 2 * math.pi * (i + 0.5) / count + 0.3
        eye = _on_sphere(centre, distance, az, math.radians(15.0))
        light = _on_sphere(centre, distance, az - math.radians(35.0), 0.0, 0.8)
        view, _, _ = _render_into(truth / "heldout", f"h{i:02d}", scene, rc, cam, eye, centre,
                                  light, intensity)  # fmt: skip
        views.append(view)
    scene.mesh.save_ply(truth / "mesh.ply")
    Capture(truth, truth / "mesh.ply", {"cam0": cam}, views).save(truth / "heldout.json")


def _write_scan(path, scene, mesh_transform):
    """The mesh written into the capture: the scan (or the true mesh) under
    ``mesh_transform``."""
    written = scene.mesh if scene.scan is None else scene.scan
    if mesh_transform is not None:
        m = np.asarray(mesh_transform, dtype=np.float64)
        vv = written.vertices @ m[:3, :3].T + m[:3, 3]
        written = Mesh(vv, written.faces, written.vertex_normals @ m[:3, :3].T)
    written.save_ply(path)


def _check_highlights(out, scene, rc, eyes_lights):
    """``truth/highlights.json``, and a warning naming the materials without a highlight
    in any view (§4)."""
    cover = highlight_coverage(scene, rc, eyes_lights)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    write_json(out / "truth" / "highlights.json", {"min_half_angle_deg": cover})
    missing = [j for j, a in enumerate(cover) if a > HIGHLIGHT_DEG]
    if missing:
        warnings.warn(
            f"materials {missing} show no highlight in any view (normal within "
            f"{HIGHLIGHT_DEG}° of the half vector at a visible, lit point); add views (§4)",
            stacklevel=3,
        )


def sphere_scene(materials=None, subdivisions: int = 4, radius: float = 1.0) -> StudioScene:
    """An icosphere whose upper and lower halves carry two materials."""

    tm = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh = Mesh(tm.vertices, tm.faces, tm.vertices / radius)
    if materials is None:
        materials = [
            Lafortune.modified_phong([0.5, 0.15, 0.1], [30.0]),
            Lafortune.modified_phong([0.1, 0.2, 0.5], [10.0]),
        ]
    centroid_z = mesh.vertices[mesh.faces].mean(axis=1)[:, 2]
    labels = (centroid_z < 0).astype(np.int64) if len(materials) > 1 else np.zeros(len(tm.faces))
    return StudioScene(mesh, materials, labels)


#: Built-in studio materials (cycled when more are asked for): colour and exponent.
STUDIO_MATERIALS = (
    ((0.50, 0.15, 0.10), 30.0),
    ((0.10, 0.20, 0.50), 10.0),
    ((0.15, 0.40, 0.12), 60.0),
    ((0.35, 0.33, 0.30), 5.0),
    ((0.45, 0.35, 0.10), 120.0),
)


def bust_mesh(sections: int = 96, rings: int = 64, detail: bool = True) -> Mesh:
    """A bust-like figure (surface of revolution with a concave neck and under-chin, a nose
    and, with ``detail``, fine bumps of 0.8 % of its size: the scan is ``detail=False`` at
    lower resolution).  About 2 units tall, centred at the origin."""

    t = np.linspace(0.0, 1.0, rings)
    z = 1.0 - 2.0 * t
    # profile: head (z 0.2..1), neck (z ~ 0.05), shoulders and chest (z -0.3..-1)
    head = np.sqrt(np.clip(0.42**2 - (z - 0.58) ** 2, 0.0, None))
    neck = 0.17 + 0.5 * np.clip(0.05 - z, 0.0, None) ** 1.5
    chest = np.where(z < -0.2, 0.78 * np.sqrt(np.clip(1.0 - ((z + 0.62) / 0.42) ** 2, 0, 1)), 0)
    r = np.maximum(np.maximum(head, neck * (z < 0.3) * (z > -0.35)), chest)
    r[0] = r[-1] = 0.0
    tm = trimesh.creation.revolve(np.stack([r, z], axis=1), sections=sections)
    tm.merge_vertices()
    if tm.volume < 0:
        tm.invert()  # outward normals
    v = np.asarray(tm.vertices, dtype=np.float64).copy()
    n = np.asarray(tm.vertex_normals, dtype=np.float64)
    nose = np.exp(-(((v[:, 2] - 0.55) / 0.09) ** 2 + (np.arctan2(v[:, 1], v[:, 0]) / 0.25) ** 2))
    v += (0.1 * nose * (v[:, 0] > 0))[:, None] * n
    if detail:
        k = 14.0
        v += (0.008 * np.sin(k * v[:, 0]) * np.sin(k * v[:, 1]) * np.sin(k * v[:, 2]))[:, None] * n
    return Mesh(v, np.asarray(tm.faces))


def builtin_scene(
    name: str, materials: int = 2, ggx: bool = False, drift: float = 0.0,
    transition: float = 0.0, dust: float = 0.0, seed: int = 0,
) -> StudioScene:  # fmt: skip
    """A built-in object (``sphere``, ``bumpy``, ``bust``, ``torus``) or a mesh file, with
    ``materials`` Lafortune materials laid out as azimuthal sectors around the vertical
    axis; with ``ggx`` the second material is a GGX microfacet BRDF instead (fitting under
    model mismatch); ``drift`` adds smooth within-material variation of ``rho_d`` and ``N``
    (see :meth:`StudioScene.point_params`); ``transition`` blends neighbouring sectors
    smoothly and ``dust`` adds imperfection patches (:meth:`StudioScene.material_weights`)."""

    scan = None
    if name == "sphere":
        tm = trimesh.creation.icosphere(subdivisions=5)
        mesh = Mesh(tm.vertices, tm.faces, tm.vertices)
    elif name == "bumpy":
        # true surface: a sphere with bumps; the scan: the smooth sphere
        tm = trimesh.creation.icosphere(subdivisions=6)
        d = tm.vertices / np.linalg.norm(tm.vertices, axis=1, keepdims=True)
        mesh = Mesh(d * bump_radius(d)[:, None], tm.faces)
        sm = trimesh.creation.icosphere(subdivisions=4)
        scan = Mesh(sm.vertices, sm.faces, sm.vertices)
    elif name == "bust":
        mesh = bust_mesh(192, 128, detail=True)
        scan = bust_mesh(64, 48, detail=False)
    elif name == "torus":
        tm = trimesh.creation.torus(1.0, 0.35, major_sections=96, minor_sections=48)
        mesh = Mesh(tm.vertices, tm.faces)
    else:
        mesh = load_mesh(name)
        c = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
        mesh = Mesh((mesh.vertices - c) * (2.0 / mesh.scale), mesh.faces, mesh.vertex_normals)
    if materials < 1:
        raise InputError(f"materials must be >= 1, got {materials}")
    mats = [
        Lafortune.modified_phong(*[[v] if isinstance(v, float) else v for v in
                                   STUDIO_MATERIALS[i % len(STUDIO_MATERIALS)]])
        for i in range(materials)
    ]  # fmt: skip
    if ggx and materials >= 2:
        mats[1] = GGX([0.10, 0.20, 0.50], 1.0, alpha=0.25, f0=0.05)
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    phi = np.arctan2(centroid[:, 1], centroid[:, 0]) + math.pi
    labels = np.minimum((phi / (2 * math.pi) * materials).astype(np.int64), materials - 1)
    return StudioScene(mesh, mats, labels, scan, float(drift), float(transition), float(dust),
                       int(seed))  # fmt: skip


#: Bump amplitude and frequency of the built-in "bumpy" sphere.
BUMP_AMPLITUDE = 0.02
BUMP_FREQUENCY = 9.0


def bump_radius(directions) -> np.ndarray:
    """Radius of the "bumpy" sphere along unit directions (n, 3)."""
    d = np.asarray(directions, dtype=np.float64)
    k = BUMP_FREQUENCY
    return 1.0 + BUMP_AMPLITUDE * np.sin(k * d[:, 0]) * np.sin(k * d[:, 1]) * np.sin(k * d[:, 2])


def bump_normals(directions, h: float = 1e-5) -> np.ndarray:
    """True unit normals of the "bumpy" sphere along unit directions (central differences
    of the radius function on the tangent plane)."""
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    helper = np.where(np.abs(d[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(d, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(d, t1)

    def point(dd):
        dd = dd / np.linalg.norm(dd, axis=1, keepdims=True)
        return dd * bump_radius(dd)[:, None]

    a = point(d + h * t1) - point(d - h * t1)
    b = point(d + h * t2) - point(d - h * t2)
    n = np.cross(a, b)
    n *= np.sign(np.einsum("ij,ij->i", n, d))[:, None]
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def write_truth(out_dir, scene: StudioScene) -> Path:
    """Ground truth beside a capture: ``truth/materials.json``, ``truth/face_labels.npy``,
    ``truth/mesh.ply`` (the rendered surface), ``truth/surface.npz`` (per vertex: true
    normals, material and dust weights, drifted Lafortune parameters)."""

    truth = Path(out_dir) / "truth"
    truth.mkdir(parents=True, exist_ok=True)
    scene.mesh.save_ply(truth / "mesh.ply")
    save_npy(truth / "face_labels.npy", scene.face_labels.astype(np.int32))
    # the BRDF as a function over the surface: per true-mesh vertex
    v = scene.mesh.vertices
    vf = np.zeros(len(v), dtype=np.int64)
    vf[scene.mesh.faces.ravel()] = np.repeat(np.arange(len(scene.mesh.faces)), 3)
    weights = scene.material_weights(v, vf)
    lafortune = [j for j, m in enumerate(scene.materials) if isinstance(m, Lafortune)]
    params = np.stack([scene.point_params(v, j) for j in lafortune], axis=1) if lafortune else None
    normals = scene.mesh.vertex_normals
    if scene.scan is not None and np.allclose(np.linalg.norm(scene.scan.vertices, axis=1), 1.0):
        normals = bump_normals(v)  # the bumpy sphere: analytic normals
    arrays = {"vertices": v, "normals": normals, "material_weights": weights,
              "dust_params": DUST.to_params()}  # fmt: skip
    if params is not None:
        arrays["params"] = params
        arrays["params_materials"] = np.asarray(lafortune)
    atomic_write(truth / "surface.npz", lambda fh: np.savez(fh, **arrays))
    doc = {
        "materials": [m.to_json() for m in scene.materials],
        "surface": "surface.npz: per vertex of mesh.ply: normals (true), material_weights "
        "(vertices, materials + 1; last = dust), params (vertices, materials, 3, "
        "1 + 3L; Lafortune with drift), dust_params",
        "transition": scene.transition,
        "dust": scene.dust,
        "drift": scene.drift,
        "drift_rule": "rho_d *= 1 + drift sin(3x + 2y + 1); N *= 1 + drift cos(2z - 3x)",
    }
    write_json(truth / "materials.json", doc)
    return truth


# =================================================================== raw acquisition
@dataclass
class Sensor:
    """The virtual camera's sensor and response (raw acquisition, §4).

    A bracket at exposure ``t`` records ``z = round(full * f(clip(L t + D + noise, 0, 1)))``
    with the response ``f(x) = x^(1/gamma)``, the dark signal ``D = dark_level +
    dark_pattern * u`` (``u`` uniform per pixel, fixed per capture; the same in every
    bracket and in the lens-capped dark frame), Gaussian noise of variance
    ``read_noise^2 + shot_noise * signal``.  Exposure times are ``ratios`` times a base
    time that maps the view's brightest pixel to ``headroom`` of full scale.
    """

    gamma: float = 2.2
    bits: int = 8
    read_noise: float = 0.0008
    shot_noise: float = 1e-4
    dark_level: float = 0.004
    dark_pattern: float = 0.002
    ratios: tuple = (1.0, 4.0, 16.0, 64.0)
    headroom: float = 0.8

    @property
    def full(self) -> int:
        return 255 if self.bits == 8 else 65535

    def response(self, x):
        return np.clip(x, 0.0, 1.0) ** (1.0 / self.gamma)

    def inverse(self, z):
        """Linear signal of codes ``z`` (the true inverse response, ``g(full) = 1``)."""
        return (np.asarray(z, dtype=np.float64) / self.full) ** self.gamma

    def expose(self, radiance, t, dark, rng):
        x = np.asarray(radiance, dtype=np.float64) * t + dark
        sigma = np.sqrt(self.read_noise**2 + self.shot_noise * np.maximum(x, 0.0))
        x = x + rng.normal(size=x.shape) * sigma
        z = np.rint(self.response(x) * self.full)
        return z.astype(np.uint8 if self.bits == 8 else np.uint16)


def _supersampled_rays(camera, n=3):
    """Camera-frame unit rays of an ``n x n`` grid inside every pixel: (n*n, H*W, 3),
    read-only (the last two grids are kept: every checkerboard and every view's mirror
    spheres of a capture share one camera)."""
    key = (int(camera.height), int(camera.width), int(n),
           np.asarray(camera.matrix, np.float64).tobytes(),
           np.asarray(camera.distortion, np.float64).tobytes())  # fmt: skip
    with _RAYS_LOCK:
        rays = _RAYS.get(key)
    if rays is None:
        rays = _grid_rays(camera, n)
        rays.flags.writeable = False
        with _RAYS_LOCK:
            while len(_RAYS) >= 2:
                _RAYS.pop(next(iter(_RAYS)))
            _RAYS[key] = rays
    return rays


#: :func:`_supersampled_rays`'s last grids, by camera and ``n``.
_RAYS: dict = {}
_RAYS_LOCK = threading.Lock()


def _grid_rays(camera, n):
    h, w = camera.height, camera.width
    ys, xs = np.mgrid[0:h, 0:w]
    out = []
    for j in range(n):
        for i in range(n):
            pix = np.stack([xs.ravel() + (i + 0.5) / n - 0.5, ys.ravel() + (j + 0.5) / n - 0.5], 1)
            und = cv2.undistortPoints(pix.reshape(-1, 1, 2).astype(np.float64), camera.matrix,
                                      camera.distortion).reshape(-1, 2)  # fmt: skip
            d = np.concatenate([und, np.ones((und.shape[0], 1))], axis=1)
            out.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    return np.stack(out)


def sphere_fixture(camera, depth: float = 1.8, radius: float = 0.12, spacing: float = 0.26,
                   count: int = 6) -> np.ndarray:  # fmt: skip
    """Camera-frame centres (count, 3) of the mirror spheres of one view: a line across the
    image diagonal at ``depth``, centred on the optical axis."""
    d = np.array([1.0, 0.55, 0.25])
    d *= spacing / np.linalg.norm(d)
    p0 = np.array([0.0, 0.0, depth]) - 0.5 * (count - 1) * d
    return p0[None] + np.arange(count)[:, None] * d[None]


def mirror_point(centre, radius, light, eye=(0.0, 0.0, 0.0), iterations: int = 100):
    """The point of a mirror sphere that reflects ``light`` towards ``eye`` (camera frame):
    its normal bisects the directions to both (fixed-point iteration, converges for an
    eye and a light outside the sphere)."""
    c, lp, o = (np.asarray(x, dtype=np.float64) for x in (centre, light, eye))

    def unit(x):
        return x / math.sqrt(x @ x)  # np.linalg.norm's number for a 3-vector, at less cost

    n = unit(unit(o - c) + unit(lp - c))
    for _ in range(iterations):
        q = c + radius * n
        nxt = unit(unit(o - q) + unit(lp - q))
        if np.array_equal(nxt, n):
            break  # a fixed point: every further iteration returns it again
        n = nxt
    return c + radius * n


def render_spheres(camera, centres, radius, light_cam, psf: float = 0.8):
    """The two §4.1 images of mirror spheres (camera frame): lit by the point light only,
    and by a ring flash at the lens.  The spheres' bodies reflect a black room (0.02);
    each highlight is the image of a small light: a Gaussian spot of the lens's point
    spread ``psf`` (pixels) at the projection of the sphere's mirror point of the light
    (:func:`mirror_point`; for the flash, the point facing the camera).  Returns two (H, W)
    float images in [0, 1]."""

    rays = _supersampled_rays(camera, 1)[0]
    h, w = camera.height, camera.width
    body = np.zeros(rays.shape[0], bool)
    for c in centres:
        b = rays @ c
        body |= (b * b - (c @ c - radius * radius) >= 0) & (b > 0)
    base = np.where(body, 0.02, 0.0).reshape(h, w)
    ys, xs = np.mgrid[0:h, 0:w]
    out = []
    for target in (np.asarray(light_cam, dtype=np.float64), np.zeros(3)):
        img = base.copy()
        for c in centres:
            q = mirror_point(c, radius, target)
            nrm = (q - c) / radius
            if nrm @ (target - q) <= 0 or nrm @ (-q) <= 0:
                continue  # the light is behind this sphere's visible half
            ((px, py),) = project_points(camera, np.eye(4), q[None])[0]
            img += np.exp(-((xs - px) ** 2 + (ys - py) ** 2) / (2 * psf * psf))
        out.append(np.clip(img, 0.0, 1.0))
    return out[0], out[1]


def render_checkerboard(camera, board_to_camera, inner=(9, 6), square=0.12):
    """A checkerboard (OpenCV layout: inner corner (i, j) at (i, j) * square in the board
    plane) with a white margin of one square, on a gray background: (H, W) in [0, 1]."""
    rays = _supersampled_rays(camera)
    m = np.asarray(board_to_camera, dtype=np.float64)
    r, t = m[:3, :3], m[:3, 3]
    n = r[:, 2]
    cols, rows = inner
    acc = np.zeros(rays.shape[1])
    for v in rays:
        s = (n @ t) / (v @ n)
        loc = (v * s[:, None] - t) @ r
        u, w = loc[:, 0] / square, loc[:, 1] / square
        inside = (u >= -1) & (u < cols) & (w >= -1) & (w < rows)
        margin = (u >= -2) & (u < cols + 1) & (w >= -2) & (w < rows + 1)
        black = (np.floor(u) + np.floor(w)) % 2 == 0
        val = np.where(inside, np.where(black, 0.08, 0.92), np.where(margin, 0.92, 0.35))
        acc += np.where(s > 0, val, 0.35)
    return (acc / rays.shape[0]).reshape(camera.height, camera.width)


def checkerboard_poses(n: int = 10, inner=(9, 6), square=0.12, seed: int = 0):
    """``n`` board-to-camera poses, 2.5-3.4 m away, tilted up to 35°, spread over the
    image (boards near the corners constrain the principal point and distortion)."""

    rng = np.random.default_rng(seed)
    cols, rows = inner
    centre = np.array([(cols - 1) / 2 * square, (rows - 1) / 2 * square, 0.0])
    out = []
    for _ in range(n):
        ang = rng.uniform(-35, 35, 3) * np.array([1.0, 1.0, 0.3])
        r = Rotation.from_euler("xyz", ang, degrees=True).as_matrix()
        pos = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(2.5, 3.4)])
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = pos - r @ centre
        out.append(m)
    return out


def render_gray_card(camera, world_to_camera, centre, normal, size, albedo, light, intensity):
    """Radiance (H, W, 3) of a square Lambertian card (edge ``size``) under a point light."""

    h, w = camera.height, camera.width
    ys, xs = np.mgrid[0:h, 0:w]
    pix = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    org, d = camera_rays(camera, np.asarray(world_to_camera, np.float64), pix)
    c, n = np.asarray(centre, float), np.asarray(normal, float) / np.linalg.norm(normal)
    s = ((c - org) @ n) / (d @ n)
    p = org + s[:, None] * d
    a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    inside = (s > 0) & (np.abs((p - c) @ a) <= size / 2) & (np.abs((p - c) @ b) <= size / 2)
    to_l = np.asarray(light, float) - p
    dist = np.linalg.norm(to_l, axis=1)
    cos = np.maximum((to_l @ n) / dist, 0.0)
    rad = albedo / math.pi * cos / dist**2
    img = np.where(inside[:, None], rad[:, None] * np.asarray(intensity, float)[None], 0.0)
    return img.reshape(h, w, 3)


def _perturb(world_to_camera, rng, degrees, shift):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    r = Rotation.from_rotvec(np.radians(degrees) * axis).as_matrix()
    m = np.asarray(world_to_camera, dtype=np.float64).copy()
    m[:3, :3] = r @ m[:3, :3]
    m[:3, 3] = r @ m[:3, 3] + rng.normal(size=3) * shift / math.sqrt(3)
    return m


#: A material "shows a highlight" when some visible, lit point's normal lies within this
#: angle of the half vector of its light and view directions (§4: every material needs one).
HIGHLIGHT_DEG = 5.0


def highlight_coverage(scene, raycaster, eyes_lights) -> list:
    """Per material, the smallest angle (degrees) between a vertex normal and the half
    vector of its light and view directions over the vertices that are visible and lit
    in some view: small means the material's highlight was photographed."""
    mesh = scene.mesh
    v, n = mesh.vertices, mesh.vertex_normals
    vf = np.zeros(len(v), dtype=np.int64)
    vf[mesh.faces.ravel()] = np.repeat(np.arange(len(mesh.faces)), 3)
    weights = scene.material_weights(v, vf)
    k = len(scene.materials)
    best = np.full(k, 180.0)
    off = raycaster.offset
    for eye, light in eyes_lights:
        to_e = np.asarray(eye, float) - v
        de = np.linalg.norm(to_e, axis=1)
        to_l = np.asarray(light, float) - v
        dl = np.linalg.norm(to_l, axis=1)
        e, lv = to_e / de[:, None], to_l / dl[:, None]
        front = (np.einsum("ij,ij->i", e, n) > 0) & (np.einsum("ij,ij->i", lv, n) > 0)
        idx = np.flatnonzero(front)
        if idx.size == 0:
            continue
        seen = ~raycaster.occluded(v[idx] + off * n[idx], e[idx], de[idx] - 2 * off)
        lit = ~raycaster.occluded(v[idx] + off * n[idx], lv[idx], dl[idx] - 2 * off)
        idx = idx[seen & lit]
        hv = e[idx] + lv[idx]
        hv /= np.linalg.norm(hv, axis=1, keepdims=True)
        ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", hv, n[idx]), -1, 1)))
        for j in range(k):
            sel = weights[idx, j] > 0.5
            if sel.any():
                best[j] = min(best[j], float(ang[sel].min()))
    return [round(float(a), 3) for a in best]


#: Mirror-sphere fixture and gray card of the raw studio (metres).
SPHERE_RADIUS, SPHERE_SPACING, SPHERE_COUNT = 0.12, 0.26, 6
BOARD_INNER, BOARD_SQUARE = (9, 6), 0.12
CARD_ALBEDO, CARD_SIZE = 0.18, 0.8


def _brackets(out, stem, radiance, sensor, rng, dark_signal, mask=None):
    """Write exposure brackets and a dark frame: ``(exposures, dark_frame)``."""
    peak = float(np.max(radiance[mask] if mask is not None and mask.any() else radiance))
    base = sensor.headroom / max(peak, 1e-12)
    exps = []
    for k, ratio in enumerate(sensor.ratios):
        t = base * ratio
        name = f"raw/{stem}_e{k}.png"
        write_png(out / name, sensor.expose(radiance, t, dark_signal, rng))
        exps.append(Exposure(out / name, float(t)))
    dark = out / f"raw/{stem}_dark.png"
    write_png(dark, sensor.expose(np.zeros_like(radiance), base, dark_signal, rng))
    return tuple(exps), dark


def _raw_capture(out, capture, clean, intensity, rng, sensor, raw_poses) -> Capture:
    """Raw-acquisition images and the raw capture (see :func:`studio_capture`); the true
    values go to ``truth/calibration.json``."""
    (out / "raw").mkdir(parents=True, exist_ok=True)
    cam = capture.cameras["cam0"]
    h, w = cam.height, cam.width
    dark_signal = sensor.dark_level + sensor.dark_pattern * rng.uniform(size=(h, w, 1))
    dark_signal = np.repeat(dark_signal, 3, axis=2)
    truth_views = []
    views = []
    for v, (img, mask) in zip(capture.views, clean, strict=True):
        view, truth_view = _raw_view(out, v, cam, img, mask, sensor, rng, dark_signal, raw_poses)
        views.append(view)
        truth_views.append(truth_view)
    boards = _raw_checkerboards(out, cam, rng)
    gray = _raw_gray_card(out, cam, intensity, sensor, rng, dark_signal)
    truth = {
        "cameras": {k: c.to_json() for k, c in capture.cameras.items()},
        "views": truth_views,
        "light_intensity": [float(x) for x in intensity],
        "sensor": {"gamma": sensor.gamma, "bits": sensor.bits, "ratios": list(sensor.ratios),
                   "read_noise": sensor.read_noise, "shot_noise": sensor.shot_noise,
                   "dark_level": sensor.dark_level, "dark_pattern": sensor.dark_pattern},
        "response": "z = full * x^(1/gamma)",
    }  # fmt: skip
    write_json(out / "truth" / "calibration.json", truth)
    raw = RawCapture(Checkerboard("cam0", boards, BOARD_INNER, BOARD_SQUARE), gray)
    return Capture(capture.root, capture.mesh, capture.cameras, views,
                   [from_checkerboard(k) for k in capture.cameras], raw)  # fmt: skip


def _raw_view(out, view, cam, img, mask, sensor, rng, dark_signal, raw_poses):
    """One view's silhouette, perturbed initial pose, brackets and mirror-sphere images:
    the raw :class:`View` and its true values."""
    vid = view.id
    w2c = np.asarray(view.world_to_camera)
    light = np.asarray(view.light.position)
    sil = out / f"raw/{vid}_silhouette.png"
    write_png(sil, (mask * 255).astype(np.uint8))
    init = np.asarray(_perturb(w2c, rng, 3.0, 0.05), dtype=np.float64)
    exposures, dark = _brackets(out, vid, img, sensor, rng, dark_signal, mask)
    centres = sphere_fixture(cam, radius=SPHERE_RADIUS, spacing=SPHERE_SPACING,
                             count=SPHERE_COUNT)  # fmt: skip
    light_cam = w2c[:3, :3] @ light + w2c[:3, 3]
    li, fl = render_spheres(cam, centres, SPHERE_RADIUS, light_cam)
    names = {"light_image": f"raw/{vid}_spheres_light.png",
             "flash_image": f"raw/{vid}_spheres_flash.png"}  # fmt: skip
    for key, im in (("light_image", li), ("flash_image", fl)):
        im = np.clip(im + rng.normal(size=im.shape) * 0.004, 0.0, 1.0)  # sensor noise
        write_png(out / names[key], np.rint(im * 255).astype(np.uint8))
    spheres = Spheres(out / names["light_image"], out / names["flash_image"], SPHERE_RADIUS,
                      SPHERE_SPACING, SPHERE_COUNT)  # fmt: skip
    raw = RawView(sil, init, exposures, dark, spheres)
    pose = w2c if raw_poses else None
    truth = {"id": vid, "world_to_camera": w2c.tolist(), "light_position": light.tolist(),
             "sphere_centres_camera": centres.tolist()}  # fmt: skip
    return View(vid, view.camera, pose, None, None, Light(None, None), raw), truth


def _raw_checkerboards(out, cam, rng):
    """16 noisy checkerboard images (:func:`checkerboard_poses`); their file names."""
    boards = []
    for k, pose in enumerate(checkerboard_poses(16, BOARD_INNER, BOARD_SQUARE)):
        img = render_checkerboard(cam, pose, BOARD_INNER, BOARD_SQUARE)
        img = img + rng.normal(size=img.shape) * 0.01
        name = f"raw/checkerboard_{k:02d}.png"
        write_png(out / name, np.rint(np.clip(img, 0, 1) * 255).astype(np.uint8))
        boards.append(out / name)
    return tuple(boards)


def _raw_gray_card(out, cam, intensity, sensor, rng, dark_signal):
    """Brackets of the gray card; its capture entry."""
    card_w2c = look_at([0.0, -2.5, 0.6], [0.0, 0.0, 0.0])
    card_light = [0.8, -2.0, 1.4]
    card_normal = [0.0, -2.5, 0.6] / np.linalg.norm([0.0, -2.5, 0.6])
    card = render_gray_card(cam, card_w2c, [0, 0, 0], card_normal, CARD_SIZE, CARD_ALBEDO,
                            card_light, intensity)  # fmt: skip
    exposures, dark = _brackets(out, "gray_card", card, sensor, rng, dark_signal,
                                card.max(axis=2) > 0)  # fmt: skip
    return GrayCard("cam0", np.asarray(card_w2c, np.float64), np.asarray(card_light, np.float64),
                    CARD_ALBEDO, np.zeros(3), np.asarray(card_normal, np.float64), CARD_SIZE,
                    exposures, None, dark)  # fmt: skip
