"""Photometric stereo: loaders for single-view, directionally lit data sets.

Two folder layouts of single-view, directionally lit photographs are read into a
:class:`PhotometricStereo` object by :func:`load_photometric_stereo` and turned into a
lumitexel set (one lumitexel per pixel inside the mask) by :func:`photometric_lumitexels`
(initial normals from the Lambertian baselines of :mod:`lumitexel.baselines`), or into
a native capture (:mod:`lumitexel.capture`) by :func:`photometric_capture` for the
pipeline and the report:

- **psmImages** (the real photographs in ``../shared/data/psmImages``):
  ``psmImages/OBJ.txt`` holds the image count, then the image paths
  ``psmImages/OBJ/OBJ.N.tga`` relative to the folder above ``psmImages``, then the mask
  path; ``psmImages/lights.txt`` holds the count and one light direction per line.
  8-bit images, scaled to [0, 1] and treated as linear.
- **DiLiGenT**: ``001.png ...`` (or the names in ``filenames.txt``),
  ``light_directions.txt`` (one direction per line), ``light_intensities.txt``
  (RGB per line), ``mask.png``; optional ground-truth normals ``Normal_gt.mat`` or
  ``normal.txt``.  16-bit PNGs scaled to [0, 1].  8-bit copies in this layout (the
  cropped DiLiGenT copies of learning papers: every pixel the 16-bit original shifted
  right by 8 bits) are truncated, not rounded, and are read as such by default
  (``quantization``, :func:`lumitexel.imageio.dequantize`).

Conventions.  Both layouts give light directions in a camera frame with x right, y up
and z towards the viewer; lumitexel works in the OpenCV camera frame (x right, y down,
z forward), so directions are converted by ``(x, y, z) -> (x, -y, -z)``.  The camera is
orthographic: the view direction of every sample is ``(0, 0, -1)`` (towards the camera).
A lumitexel's ``texel`` is its pixel ``(column, row)`` and its ``position`` is
``(column, row, 0)`` in pixel units, so results map back to the image.  The
reflectance sample is the pixel value divided by the light's intensity (§5.1, distant
light).  See ``docs/photometric-stereo.md``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.io import loadmat

from . import baselines
from .capture import FORMAT, VERSION, Capture, load_capture
from .errors import InputError
from .files import write_json
from .geometry import Mesh, write_obj
from .imageio import QUANTIZATIONS, dequantize, read_rgb, write_exr, write_png
from .lumitexels import LumitexelSet

__all__ = [
    "PS_DISTANCE",
    "SATURATION",
    "PhotometricStereo",
    "load_photometric_stereo",
    "photometric_capture",
    "photometric_lumitexels",
    "photometric_mesh",
]

#: Camera frame of the data sets (x right, y up, z to the viewer) -> OpenCV frame.
TO_OPENCV = np.array([1.0, -1.0, -1.0])
#: Pixel values at or above this fraction of full scale count as saturated.
SATURATION = 0.99


@dataclass
class PhotometricStereo:
    """Single-view photographs under known directional lights.

    Attributes
    ----------
    images : (k, H, W, 3) float32
        Linear values in [0, 1].
    mask : (H, W) bool
        Object pixels.
    lights : (k, 3) float64
        Unit light directions (surface to light) in the OpenCV camera frame.
    intensities : (k, 3) float64
        Light intensity per channel (1 where the data set gives none).
    normals : (H, W, 3) float64 or None
        Ground-truth normals (OpenCV frame) when the data set has them.
    name : str
    bit_depth : int
    quantization : {"round", "floor"}
        How the integer codes were read (:func:`lumitexel.imageio.dequantize`).
    """

    images: np.ndarray
    mask: np.ndarray
    lights: np.ndarray
    intensities: np.ndarray
    normals: np.ndarray | None = None
    name: str = ""
    bit_depth: int = 8
    quantization: str = "round"


def _read_mask(path: Path, shape) -> np.ndarray:
    img, _ = read_rgb(path)
    if img.shape[:2] != tuple(shape):
        raise InputError(
            f"{path}: mask is {img.shape[1]}x{img.shape[0]}, images {shape[1]}x{shape[0]}"
        )
    return img.max(axis=2) > 0.5


def _read_rows(path: Path, cols: int, skip_count: bool) -> np.ndarray:
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    if skip_count:
        if not lines or len(lines[0]) != 1:
            raise InputError(f"{path}: line 1 must hold the number of lights")
        count = int(lines[0][0])
        lines = lines[1:]
        if len(lines) != count:
            raise InputError(f"{path}: says {count} lights but lists {len(lines)}")
    rows = []
    for i, ln in enumerate(lines):
        if len(ln) != cols:
            raise InputError(f"{path}: line {i + 1 + skip_count} needs {cols} numbers, got {ln}")
        try:
            rows.append([float(x) for x in ln])
        except ValueError:
            raise InputError(f"{path}: line {i + 1 + skip_count} is not numeric: {ln}") from None
    return np.array(rows, dtype=np.float64).reshape(-1, cols)


def _unit_lights(lights, where):
    norm = np.linalg.norm(lights, axis=1)
    if np.any(norm < 1e-9):
        raise InputError(f"{where}: light {int(np.argmin(norm))} has zero length")
    return lights / norm[:, None] * TO_OPENCV


def _load_psm(txt: Path) -> PhotometricStereo:
    try:
        lines = [ln.strip() for ln in txt.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise InputError(f"{txt}: cannot read ({exc})") from None
    try:
        count = int(lines[0])
    except (IndexError, ValueError):
        raise InputError(f"{txt}: line 1 must hold the number of images") from None
    if len(lines) < count + 2:
        raise InputError(f"{txt}: expected {count} image paths and a mask path")
    root = txt.parent.parent  # paths are relative to the folder above psmImages
    images = []
    depth = 8
    for rel in lines[1 : count + 1]:
        img, depth = read_rgb(root / rel)
        if images and img.shape != images[0].shape:
            raise InputError(f"{root / rel}: size {img.shape} differs from the first image")
        images.append(img)
    images = np.stack(images)
    mask = _read_mask(root / lines[count + 1], images.shape[1:3])
    lpath = txt.parent / "lights.txt"
    lights = _read_rows(lpath, 3, skip_count=True)
    if lights.shape[0] != count:
        raise InputError(f"{lpath}: {lights.shape[0]} lights for {count} images in {txt}")
    return PhotometricStereo(
        images, mask, _unit_lights(lights, lpath), np.ones((count, 3)), None, txt.stem, depth
    )


def _load_diligent(folder: Path) -> PhotometricStereo:
    lpath = folder / "light_directions.txt"
    lights = _read_rows(lpath, 3, skip_count=False)
    k = lights.shape[0]
    ipath = folder / "light_intensities.txt"
    intens = _read_rows(ipath, 3, skip_count=False) if ipath.is_file() else np.ones((k, 3))
    if intens.shape[0] != k:
        raise InputError(f"{ipath}: {intens.shape[0]} rows for {k} lights")
    if np.any(intens <= 0):
        raise InputError(f"{ipath}: intensities must be positive")
    names_file = folder / "filenames.txt"
    if names_file.is_file():
        names = [ln.strip() for ln in names_file.read_text().splitlines() if ln.strip()]
    else:
        names = [f"{i + 1:03d}.png" for i in range(k)]
    if len(names) != k:
        raise InputError(f"{names_file}: {len(names)} names for {k} lights")
    images = []
    depth = 8
    for nm in names:
        img, depth = read_rgb(folder / nm)
        if images and img.shape != images[0].shape:
            raise InputError(f"{folder / nm}: size {img.shape} differs from the first image")
        images.append(img)
    images = np.stack(images)
    mask = _read_mask(folder / "mask.png", images.shape[1:3])
    normals = None
    if (folder / "Normal_gt.mat").is_file():
        normals = np.asarray(loadmat(folder / "Normal_gt.mat")["Normal_gt"], dtype=np.float64)
    elif (folder / "normal.txt").is_file():
        normals = np.loadtxt(folder / "normal.txt").reshape(images.shape[1], images.shape[2], 3)
    if normals is not None:
        normals = normals * TO_OPENCV
    return PhotometricStereo(
        images, mask, _unit_lights(lights, lpath), intens, normals, folder.name, depth
    )


def load_photometric_stereo(path, quantization: str = "auto") -> PhotometricStereo:
    """Load a psmImages object (its ``OBJ.txt``) or a DiLiGenT-layout folder.

    Parameters
    ----------
    path : str or Path
        ``psmImages/OBJ.txt``, the folder ``psmImages/OBJ``, or a DiLiGenT folder.
    quantization : {"auto", "round", "floor"}
        How the images' integer codes map to values
        (:func:`lumitexel.imageio.dequantize`).  ``"auto"``: ``"floor"`` for 8-bit images
        in a DiLiGenT-layout folder (DiLiGenT's photographs are 16-bit; its 8-bit copies
        are the originals shifted right by 8 bits, i.e. truncated), ``"round"`` for
        everything else (psmImages, 16-bit and float images).

    Returns
    -------
    PhotometricStereo

    Raises
    ------
    InputError
        Naming the file and line of any problem.
    """
    if quantization not in ("auto", *QUANTIZATIONS):
        raise InputError(f"quantization must be 'auto' or one of {', '.join(QUANTIZATIONS)}, "
                         f"got {quantization!r}")  # fmt: skip
    path = Path(path)
    ps = diligent = None
    if path.is_file() and path.suffix == ".txt":
        ps = _load_psm(path)
    elif path.is_dir():
        if (path / "light_directions.txt").is_file():
            ps, diligent = _load_diligent(path), True
        elif (path.parent / "lights.txt").is_file() and path.with_suffix(".txt").is_file():
            ps = _load_psm(path.with_suffix(".txt"))  # psmImages/OBJ given instead of OBJ.txt
    if ps is None:
        raise InputError(
            f"{path}: not a photometric-stereo data set (expected a psmImages OBJ.txt or a "
            "folder with light_directions.txt)"
        )
    if quantization == "auto":
        quantization = "floor" if diligent and ps.bit_depth == 8 else "round"
    if quantization != "round":
        for i in range(ps.images.shape[0]):  # one image at a time: memory stays flat
            ps.images[i] = dequantize(ps.images[i], ps.bit_depth, quantization)
    ps.quantization = quantization
    return ps


def photometric_lumitexels(
    ps: PhotometricStereo,
    normals: str | np.ndarray = "woodham",
    saturation: float = SATURATION,
    min_samples: int = 3,
    min_code: float = 0.0,
) -> LumitexelSet:
    """One lumitexel per mask pixel with one sample per unsaturated, lit image.

    Parameters
    ----------
    ps : PhotometricStereo
    normals : {"woodham", "rushmeier", "flat"} or (H, W, 3) array
        Initial normals: a Lambertian photometric-stereo estimate (Core III baselines;
        ``flat`` = facing the camera where the estimate fails), ``flat``, or given.
    saturation : float
        Samples with any channel at or above this value are dropped.
    min_samples : int
        Pixels with fewer usable samples are left out.
    min_code : float
        Samples whose brightest channel is below this many codes of the images' bit
        depth (``min_code / (2^bit_depth - 1)``) are dropped as well (coarsely quantized
        dark samples, mostly shadow); 0 keeps every non-black sample.

    Returns
    -------
    LumitexelSet
        ``texel`` holds each lumitexel's pixel ``(column, row)``.
    """
    k, h, w, _ = ps.images.shape
    rows, cols = np.nonzero(ps.mask)
    vals = ps.images[:, rows, cols, :].transpose(1, 0, 2).astype(np.float64)  # (n, k, 3)
    dark = max(float(min_code), 0.0) / (2.0 ** int(ps.bit_depth) - 1.0)
    usable = (vals.max(axis=2) < saturation) & (vals.max(axis=2) > 0.0)
    usable &= vals.max(axis=2) >= dark
    keep = usable.sum(axis=1) >= min_samples
    rows, cols, vals, usable = rows[keep], cols[keep], vals[keep], usable[keep]
    if rows.size == 0:
        raise InputError(f"{ps.name}: no mask pixel has {min_samples} usable samples")
    counts = usable.sum(axis=1)
    offsets = np.zeros(rows.size + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    pix, img = np.nonzero(usable)
    light = ps.lights[img]
    refl = vals[pix, img] / ps.intensities[img]
    view = np.tile([0.0, 0.0, -1.0], (pix.size, 1))
    flat = np.tile([0.0, 0.0, -1.0], (rows.size, 1))
    position = np.stack([cols, rows, np.zeros_like(cols)], axis=1).astype(np.float64)
    texel = np.stack([cols, rows], axis=1).astype(np.float32)
    if isinstance(normals, np.ndarray):
        if normals.shape != (h, w, 3):
            raise InputError(f"normals has shape {normals.shape}, expected ({h}, {w}, 3)")
        nrm = normals[rows, cols].astype(np.float64)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    elif normals in ("woodham", "rushmeier", "flat"):
        nrm = flat
    else:
        raise InputError(
            f"normals must be 'woodham', 'rushmeier', 'flat' or an array, got {normals!r}"
        )
    lt = _build(offsets, position, nrm, light, view, refl, texel, img)
    if isinstance(normals, str) and normals != "flat":
        est, _, ok = getattr(baselines, normals)(lt)
        facing = est[:, 2] < -0.05  # must face the camera
        good = ok & facing
        if not good.all():
            warnings.warn(
                f"{ps.name}: {int((~good).sum())} of {good.size} pixels keep the flat normal "
                f"({normals} failed or faced away)",
                stacklevel=2,
            )
        nrm = np.where(good[:, None], est, flat)
        lt = _build(offsets, position, nrm, light, view, refl, texel, img)
    # samples must lie above the horizon of the initial normal
    owner = np.repeat(np.arange(rows.size), counts)
    above = (np.einsum("ij,ij->i", light, nrm[owner]) > 0) & (nrm[owner, 2] < 0)
    if not above.all():
        lt = _drop_samples(lt, above, min_samples=1)
    return lt


def _build(offsets, position, normal, light, view, refl, texel, image):
    return LumitexelSet(
        offsets=offsets, position=position, normal=normal, light=light, view=view,
        reflectance=refl, texel=texel, image=image.astype(np.int32),
    )  # fmt: skip


def _drop_samples(lt: LumitexelSet, keep: np.ndarray, min_samples: int) -> LumitexelSet:
    """Remove samples (and lumitexels left with fewer than ``min_samples``)."""
    owner = lt.sample_lumitexel()
    counts = np.bincount(owner[keep], minlength=lt.n_lumitexels)
    alive = counts >= min_samples
    keep = keep & alive[owner]
    counts = counts[alive]
    offsets = np.zeros(counts.size + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return LumitexelSet(
        offsets=offsets, position=lt.position[alive], normal=lt.normal[alive],
        light=lt.light[keep], view=lt.view[keep], reflectance=lt.reflectance[keep],
        image=None if lt.image is None else lt.image[keep],
        texel=None if lt.texel is None else lt.texel[alive],
    )  # fmt: skip


# ---------------------------------------------------- photometric stereo as a capture
#: Distance of the virtual camera and lights of :func:`photometric_capture` (pixels).
PS_DISTANCE = 1.0e5


def photometric_mesh(mask):
    """The image plane under a photometric-stereo mask as a mesh: two triangles per mask
    pixel over the pixel's square (pixel units, ``z = 0``, normals towards the camera,
    ``-z``), with UVs ``((x + 0.5) / S, (y + 0.5) / S)``, ``S = max(H, W)``, so that atlas
    texel ``(column, row)`` is pixel ``(x, y)``.

    Parameters
    ----------
    mask : (H, W) array_like of bool

    Returns
    -------
    Mesh
        Vertices at the mask pixels' corners ``(x +- 0.5, y +- 0.5, 0)``.
    """

    m = np.asarray(mask, bool)
    h, w = m.shape
    rows, cols = np.nonzero(m)
    corner = np.zeros((h + 1, w + 1), bool)
    for dy in (0, 1):
        for dx in (0, 1):
            corner[rows + dy, cols + dx] = True
    index = np.full((h + 1, w + 1), -1, dtype=np.int64)
    cy, cx = np.nonzero(corner)
    index[cy, cx] = np.arange(cy.size)
    verts = np.stack([cx - 0.5, cy - 0.5, np.zeros(cy.size)], axis=1).astype(np.float64)
    a, b = index[rows, cols], index[rows, cols + 1]
    c, d = index[rows + 1, cols + 1], index[rows + 1, cols]
    # (x right, y down): a-d-c is counter-clockwise seen from -z, i.e. facing the camera
    faces = np.concatenate([np.stack([a, d, c], 1), np.stack([a, c, b], 1)])
    size = float(max(h, w))
    uv = (verts[:, :2] + 0.5) / size
    normals = np.tile([0.0, 0.0, -1.0], (verts.shape[0], 1))
    return Mesh(verts, faces, normals, uv[faces])


def photometric_capture(ps: PhotometricStereo, out_dir) -> Capture:
    """Write a photometric-stereo data set as a native capture (for the pipeline and the
    report): the mask's plane mesh (:func:`photometric_mesh`), the images as EXR, an
    orthographic camera and directional lights approximated by a pinhole and point lights
    ``PS_DISTANCE`` pixels away (intensity times distance squared, so the radiance is
    ``f u_z I``; the rays' directions vary by less than 0.3° over a 512-pixel image).

    Parameters
    ----------
    ps : PhotometricStereo
    out_dir : str or Path
        Receives ``capture.json``, ``mesh.obj`` and ``images/``.

    Returns
    -------
    Capture
        The written capture, loaded back.
    """
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    k, h, w, _ = ps.images.shape
    mesh = photometric_mesh(ps.mask)

    write_obj(out / "mesh.obj", mesh, comments=(f"photometric-stereo plane of {ps.name}",))
    d = PS_DISTANCE
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    w2c = np.eye(4)
    w2c[:3, 3] = [-cx, -cy, d]  # camera at (cx, cy, -d) looking along +z
    cam = {"model": "PINHOLE", "width": int(w), "height": int(h), "fx": d, "fy": d,
           "cx": cx, "cy": cy}  # fmt: skip
    views = []
    centre = np.array([cx, cy, 0.0])
    for i in range(k):
        name = f"images/{i:02d}.exr"
        write_exr(out / name, ps.images[i])
        view = {"id": f"{i:02d}", "camera": "cam0", "world_to_camera": w2c.tolist(),
                "image": name,
                "light": {"position": (centre + d * ps.lights[i]).tolist(),
                          "intensity": (ps.intensities[i] * d * d).tolist()}}  # fmt: skip
        views.append(view)
    write_png(out / "images" / "mask.png", (ps.mask * 255).astype(np.uint8))
    for v in views:
        v["mask"] = "images/mask.png"
    doc = {"format": FORMAT, "version": VERSION, "mesh": "mesh.obj",
           "cameras": {"cam0": cam}, "views": views}  # fmt: skip
    write_json(out / "capture.json", doc)
    return load_capture(out / "capture.json")
