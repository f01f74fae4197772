"""Virtual photo studio (first version): ray-traced captures with known ground truth.

Renders a mesh whose faces carry Lafortune materials under a point light per view,
with cast shadows (Embree shadow rays), direct lighting only (no interreflections),
into the native capture format: ``capture.json``, ``mesh.ply`` and linear-radiance EXR
images.  Radiance at a pixel is ``L = f(u, v) u_z I / d^2`` with ``d`` the distance to
the light (§5.1), so a resampled reflectance sample ``L d^2 / I`` equals ``f u_z``.

This first version covers what the resampling tests need (pinhole OpenCV cameras on a
sphere around the object, a light beside each camera, optional multiplicative noise,
an optional rigid "misregistration" of the mesh written into the capture); procedural
objects, spatially varying materials, distortion and the ground-truth export of the
studio issue come later.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .brdf.lafortune import Lafortune, predict_each
from .capture import Camera, load_capture, write_exr
from .errors import InputError
from .files import atomic_write
from .geometry import Mesh, Raycaster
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
        labels = scene.face_labels[faces]
        for j, brdf in enumerate(scene.materials):
            sel = labels == j
            if not sel.any():
                continue
            if scene.drift and isinstance(brdf, Lafortune):
                params = scene.point_params(points[sel], j)
                rad[sel] = predict_each(params, light[sel], view[sel], normals[sel])
            else:
                rad[sel] = brdf.predict(light[sel], view[sel], normals[sel])
        return rad

    return trace_image(raycaster, camera, world_to_camera, light_position, intensity, shade)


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
    one phase angle, as in the paper's lab, §4).

    Returns
    -------
    Capture
    """
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    mesh = scene.mesh
    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    rc = Raycaster(mesh)
    k1, k2 = (float(x) for x in distortion)
    cam = Camera("OPENCV", width, height, focal, focal, (width - 1) / 2, (height - 1) / 2, k1, k2)
    views = []
    for i in range(n_views):
        az = 2 * math.pi * i / n_views
        el = math.radians(30.0 if i % 2 == 0 else -10.0)
        eye = centre + distance * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        if lights == "varied":
            k = i % len(_LIGHT_AZ)
            az_l, up = az + math.radians(light_offset * _LIGHT_AZ[k]), _LIGHT_UP[k]
        elif lights == "fixed":
            az_l, up = az + math.radians(light_offset), 0.3
        else:
            raise InputError(f"lights must be 'fixed' or 'varied', got {lights!r}")
        light = centre + distance * np.array(
            [math.cos(el) * math.cos(az_l), math.cos(el) * math.sin(az_l), math.sin(el) + up]
        )
        w2c = look_at(eye, centre)
        img, _ = render_view(scene, rc, cam, w2c, light, intensity)
        if noise:
            img = img * (1 + rng.uniform(-noise, noise, img.shape)).astype(np.float32)
        name = f"images/v{i:02d}.exr"
        write_exr(out / name, img)
        views.append({
            "id": f"v{i:02d}", "camera": "cam0", "world_to_camera": w2c.tolist(), "image": name,
            "light": {"position": light.tolist(), "intensity": [float(x) for x in intensity]},
        })  # fmt: skip
    if heldout:
        hv = []
        (out / "truth" / "heldout").mkdir(parents=True, exist_ok=True)
        for i in range(heldout):
            az = 2 * math.pi * (i + 0.5) / heldout + 0.3
            el = math.radians(15.0)
            eye = centre + distance * np.array(
                [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
            )
            az_l = az - math.radians(35.0)
            light = centre + distance * np.array([math.cos(az_l), math.sin(az_l), 0.8])
            w2c = look_at(eye, centre)
            img, _ = render_view(scene, rc, cam, w2c, light, intensity)
            name = f"heldout/h{i:02d}.exr"
            write_exr(out / "truth" / name, img)
            hv.append({
                "id": f"h{i:02d}", "camera": "cam0", "world_to_camera": w2c.tolist(),
                "image": name,
                "light": {"position": light.tolist(), "intensity": [float(x) for x in intensity]},
            })  # fmt: skip
        scene.mesh.save_ply(out / "truth" / "mesh.ply")
        hdoc = {
            "format": "lumitexel-capture", "version": 1, "mesh": "mesh.ply",
            "cameras": {"cam0": cam.to_json()}, "views": hv,
        }  # fmt: skip
        htext = json.dumps(hdoc, indent=2).encode()
        atomic_write(out / "truth" / "heldout.json", lambda fh: fh.write(htext))
    written = mesh if scene.scan is None else scene.scan
    if mesh_transform is not None:
        m = np.asarray(mesh_transform, dtype=np.float64)
        vv = written.vertices @ m[:3, :3].T + m[:3, 3]
        written = Mesh(vv, written.faces, written.vertex_normals @ m[:3, :3].T)
    written.save_ply(out / "mesh.ply")
    doc = {
        "format": "lumitexel-capture", "version": 1, "mesh": "mesh.ply",
        "cameras": {"cam0": cam.to_json()}, "views": views,
    }  # fmt: skip
    text = json.dumps(doc, indent=2).encode()
    atomic_write(out / "capture.json", lambda fh: fh.write(text))
    return load_capture(out / "capture.json")


def sphere_scene(materials=None, subdivisions: int = 4, radius: float = 1.0) -> StudioScene:
    """An icosphere whose upper and lower halves carry two materials."""
    import trimesh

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


def builtin_scene(
    name: str, materials: int = 2, ggx: bool = False, drift: float = 0.0
) -> StudioScene:
    """A built-in object (``sphere``, ``bumpy``, ``torus``) or a mesh file, with
    ``materials`` Lafortune materials laid out as azimuthal sectors around the vertical
    axis; with ``ggx`` the second material is a GGX microfacet BRDF instead (fitting under
    model mismatch); ``drift`` adds smooth within-material variation of ``rho_d`` and ``N``
    (see :meth:`StudioScene.point_params`)."""
    import trimesh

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
    elif name == "torus":
        tm = trimesh.creation.torus(1.0, 0.35, major_sections=96, minor_sections=48)
        mesh = Mesh(tm.vertices, tm.faces)
    else:
        from .geometry import load_mesh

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
        from .brdf.ggx import GGX

        mats[1] = GGX([0.10, 0.20, 0.50], 1.0, alpha=0.25, f0=0.05)
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    phi = np.arctan2(centroid[:, 1], centroid[:, 0]) + math.pi
    labels = np.minimum((phi / (2 * math.pi) * materials).astype(np.int64), materials - 1)
    return StudioScene(mesh, mats, labels, scan, float(drift))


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
    ``truth/mesh.ply`` (the rendered surface)."""
    from .files import save_npy

    truth = Path(out_dir) / "truth"
    truth.mkdir(parents=True, exist_ok=True)
    scene.mesh.save_ply(truth / "mesh.ply")
    save_npy(truth / "face_labels.npy", scene.face_labels.astype(np.int32))
    doc = {
        "materials": [m.to_json() for m in scene.materials],
        "drift": scene.drift,
        "drift_rule": "rho_d *= 1 + drift sin(3x + 2y + 1); N *= 1 + drift cos(2z - 3x)",
    }
    text = json.dumps(doc, indent=2).encode()
    atomic_write(truth / "materials.json", lambda fh: fh.write(text))
    return truth
