"""Geometry layer: mesh IO, interpolated normals, Embree ray casting, camera rays.

Ray casting uses Embree through embreex.  Embree works in float32, so the mesh is
re-centred on its bounding-box centre and scaled to unit size before it is handed to
Embree (as trimesh does); ray offsets are relative to that scale
(:attr:`Tolerances`-style ``offset = 1e-4`` of the mesh size).

Cameras follow OpenCV: ``x_cam = R x_world + t`` from the 4x4 ``world_to_camera``,
pixel centres at integer coordinates, distortion by ``cv2.projectPoints`` /
``cv2.undistortPoints``.
"""

from __future__ import annotations

import math
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import cv2
import numba as nb
import numpy as np
import trimesh
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from .errors import InputError
from .files import atomic_write

__all__ = [
    "Mesh",
    "Raycaster",
    "atlas_uvs",
    "uv_areas",
    "camera_rays",
    "load_mesh",
    "read_obj",
    "write_obj",
    "project_points",
    "rasterize_atlas",
    "triangle_atlas",
    "scatter_add",
    "filter_normals",
    "lumitexel_spacing",
    "unit_rows",
]

#: Ray offset relative to the mesh size (bounding-box diagonal).
RAY_OFFSET = 1e-4


class Mesh:
    """Triangle mesh with per-vertex normals and optional per-face UVs (arrays, float64)."""

    def __init__(self, vertices, faces, vertex_normals=None, face_uvs=None):
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or len(self.vertices) == 0:
            raise InputError(f"mesh vertices must be (n, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise InputError(f"mesh faces must be (m, 3) triangles, got {self.faces.shape}")
        if self.faces.min() < 0 or self.faces.max() >= len(self.vertices):
            raise InputError("mesh faces index missing vertices")
        if vertex_normals is None:
            vertex_normals = _vertex_normals(self.vertices, self.faces)
        self.vertex_normals = np.ascontiguousarray(vertex_normals, dtype=np.float64)
        self.face_uvs = None if face_uvs is None else np.asarray(face_uvs, dtype=np.float64)
        if self.face_uvs is not None and self.face_uvs.shape != (len(self.faces), 3, 2):
            raise InputError(f"face_uvs must be (m, 3, 2), got {self.face_uvs.shape}")
        #: the file the mesh was read from (named in errors), when known
        self.path = None

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounding box ``(lo, hi)`` of the vertices the faces use (unreferenced vertices
        do not count: they must not change tolerances)."""
        used = np.zeros(len(self.vertices), dtype=bool)
        used[self.faces.ravel()] = True
        v = self.vertices if used.all() else self.vertices[used]
        return v.min(0), v.max(0)

    @property
    def scale(self) -> float:
        """Bounding-box diagonal (of the referenced vertices)."""
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))

    def compact(self) -> Mesh:
        """The mesh without unreferenced vertices (faces renumbered, order kept); ``self``
        when every vertex is used."""
        used = np.zeros(len(self.vertices), dtype=bool)
        used[self.faces.ravel()] = True
        if used.all():
            return self
        new = np.cumsum(used) - 1
        out = Mesh(self.vertices[used], new[self.faces], self.vertex_normals[used],
                   self.face_uvs)  # fmt: skip
        out.path = self.path
        return out

    def check(self, name=None) -> Mesh:
        """Refuse non-finite coordinates or UVs and degenerate meshes (all vertices at one
        point, zero total area) with an :class:`InputError` naming ``name`` (the file)."""
        name = name or self.path or "mesh"
        if not np.isfinite(self.vertices).all():
            bad = int((~np.isfinite(self.vertices).all(axis=1)).sum())
            raise InputError(f"{name}: {bad} vertices with non-finite coordinates")
        if self.face_uvs is not None and not np.isfinite(self.face_uvs).all():
            raise InputError(f"{name}: non-finite texture coordinates (UVs)")
        scale = self.scale
        v = self.vertices[self.faces]
        area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
        if not scale > 0:
            raise InputError(f"{name}: degenerate mesh: all vertices at one point")
        if not area.sum() > 1e-12 * scale**2:
            raise InputError(f"{name}: degenerate mesh: the triangles have zero area")
        return self

    def face_areas(self) -> np.ndarray:
        """(m,) area of every triangle."""
        v = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    def face_normals(self) -> np.ndarray:
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def interpolate_normals(self, face, bary) -> np.ndarray:
        """Unit normals at barycentric points ``(u, v)`` of faces (Embree convention:
        ``p = (1 - u - v) v0 + u v1 + v v2``)."""
        vn = self.vertex_normals[self.faces[face]]
        u, v = bary[:, 0:1], bary[:, 1:2]
        n = (1.0 - u - v) * vn[:, 0] + u * vn[:, 1] + v * vn[:, 2]
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def interpolate_points(self, face, bary) -> np.ndarray:
        vv = self.vertices[self.faces[face]]
        u, v = bary[:, 0:1], bary[:, 1:2]
        return (1.0 - u - v) * vv[:, 0] + u * vv[:, 1] + v * vv[:, 2]

    def save_ply(self, path) -> Path:
        """Write as binary PLY (via trimesh), atomically."""

        tm = trimesh.Trimesh(self.vertices, self.faces, vertex_normals=self.vertex_normals,
                             process=False)  # fmt: skip
        data = tm.export(file_type="ply")
        return atomic_write(path, lambda fh: fh.write(data))


def scatter_add(index, values, n: int) -> np.ndarray:
    """Sums of ``values`` by ``index``: ``out[i]`` is the sum of the rows ``values[j]``
    with ``index[j] == i``, added in the order of ``j`` (what ``np.add.at`` on zeros
    gives, bit for bit, by ``np.bincount`` per column: 5-10x faster).

    Parameters
    ----------
    index : (k,) int
        Values in ``[0, n)``.
    values : (k,) or (k, c) float
    n : int

    Returns
    -------
    out : (n,) or (n, c) float64
    """
    index = np.asarray(index).ravel()
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        return np.bincount(index, weights=values, minlength=n)
    cols = [np.bincount(index, weights=values[:, c], minlength=n) for c in range(values.shape[1])]
    return np.stack(cols, axis=1) if cols else np.zeros((n, 0))


def _vertex_normals(vertices, faces):
    v = vertices[faces]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # area-weighted
    # the corners' face normals summed per vertex, corner 0 of every face first
    vn = scatter_add(faces.T.ravel(), np.tile(fn, (3, 1)), len(vertices))
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0)


def load_mesh(path) -> Mesh:
    """Load a PLY/OBJ triangle mesh with trimesh (vertex normals computed if absent; an
    OBJ in :func:`write_obj`'s layout by :func:`read_obj`'s numpy parser)."""

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: mesh not found")
    if path.suffix.lower() == ".obj":
        # write_obj's own layout (the refine stage's meshes) parsed by numpy: the same
        # triangles, corner UVs and normals as trimesh's reader (which splits the vertices
        # at UV seams), at a third of its time; any other OBJ goes to trimesh
        try:
            fast = _read_obj_fast(path.read_text())
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: cannot read mesh ({exc})") from None
        if fast is not None:
            return _obj_mesh(path, fast).compact()
    try:
        tm = trimesh.load(path, process=False)
        if isinstance(tm, trimesh.Scene):
            tm = tm.to_mesh()
    except Exception as exc:
        raise InputError(f"{path}: cannot read mesh ({exc})") from None
    if not isinstance(tm, trimesh.Trimesh) or len(tm.faces) == 0:
        raise InputError(f"{path}: no triangles")
    # vertex normals stored in the file land in trimesh's cache; else compute our own
    stored = "vertex_normals" in tm._cache.cache
    uv = getattr(tm.visual, "uv", None)
    face_uvs = None
    if uv is not None and len(uv) == len(tm.vertices):
        face_uvs = np.asarray(uv, dtype=np.float64)[tm.faces]
    try:
        normals = np.asarray(tm.vertex_normals) if stored else None
        mesh = Mesh(tm.vertices, tm.faces, normals, face_uvs)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    mesh.path = path
    return mesh.check(path).compact()


def write_obj(path, mesh: Mesh, comments=()) -> Path:
    """Write a mesh with per-corner UVs (``mesh.face_uvs``) and vertex normals as Wavefront
    OBJ (``f v/vt/vn``, 1-based), atomically.  UV pairs are shared where equal."""

    # each block formatted by one %-operation over a flat tuple (the same text as a
    # per-row f-string, about 2-3x faster on the refined meshes' 10^5 vertices)
    parts = [f"# {c}\n" for c in comments]
    parts += [_rows("v %.9g %.9g %.9g\n", mesh.vertices),
              _rows("vn %.7g %.7g %.7g\n", mesh.vertex_normals)]  # fmt: skip
    f = mesh.faces + 1
    if mesh.face_uvs is not None:
        # unique UV pairs, as np.unique(axis=0) orders them (complex sort is lexicographic
        # in (real, imag)), at a seventh of its time
        flat = mesh.face_uvs.reshape(-1, 2)
        cu, inv = np.unique(flat[:, 0] + 1j * flat[:, 1], return_inverse=True)
        parts.append(_rows("vt %.9g %.9g\n", np.stack([cu.real, cu.imag], axis=1)))
        t = inv.reshape(-1, 3) + 1
        # corners a/ta/a: vertex, UV, vertex (the normal is indexed like the vertex)
        parts.append(_rows("f %d/%d/%d %d/%d/%d %d/%d/%d\n",
                           np.stack([f, t, f], axis=2).reshape(-1, 9)))  # fmt: skip
    else:
        parts.append(_rows("f %d//%d %d//%d %d//%d\n", np.repeat(f, 2, axis=1)))
    text = "".join(parts).encode()
    return atomic_write(path, lambda fh: fh.write(text))


def _rows(fmt: str, a) -> str:
    """``fmt`` (one row, ending in a newline) applied to every row of the 2-D array ``a``."""
    a = np.asarray(a)
    return (fmt * len(a)) % tuple(a.ravel().tolist()) if len(a) else ""


def read_obj(path) -> Mesh:
    """Read a triangle OBJ keeping the face order, vertex normals (``vn`` indexed like the
    vertices, as :func:`write_obj` writes them) and per-corner UVs (``face_uvs``).

    Errors name the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    fast = _read_obj_fast(text)
    return _obj_mesh(path, fast if fast is not None else _read_obj_lines(path, text))


def _obj_mesh(path, arrays) -> Mesh:
    """The :class:`Mesh` of an OBJ's parsed arrays (``v, vn, vt, fv, ft, fn``)."""
    v, vn, vt, fv, ft, fn = arrays
    if not len(v) or not len(fv):
        raise InputError(f"{path}: no vertices or triangles")
    verts, faces = np.asarray(v, dtype=np.float64), np.asarray(fv, dtype=np.int64)
    normals = None
    fn = np.asarray(fn, dtype=np.int64)
    if len(vn) and (fn == faces).all():
        normals = np.asarray(vn, dtype=np.float64)
        if normals.shape != verts.shape:
            raise InputError(f"{path}: {len(vn)} normals for {len(v)} vertices")
    ft = np.asarray(ft, dtype=np.int64)
    face_uvs = None
    if len(vt):
        if (ft < 0).any() or ft.max() >= len(vt):
            raise InputError(f"{path}: faces with missing or out-of-range UV indices")
        face_uvs = np.asarray(vt, dtype=np.float64)[ft]
    try:
        mesh = Mesh(verts, faces, normals, face_uvs)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    mesh.path = path
    return mesh.check(path)


#: _read_obj_fast's line heads: kind, numbers per line (faces: corners).
_OBJ_KINDS = {b"v ": (1, 3), b"vn ": (2, 3), b"vt ": (3, 2), b"f ": (4, 3)}


def _read_obj_fast(text: str):
    """The arrays of an OBJ in :func:`write_obj`'s own layout (``v x y z``, ``vn``, ``vt u
    v``, ``f a/b/c a/b/c a/b/c`` or ``f a//c ...``, each kind in one block of lines,
    comments, ``\\n`` line ends), parsed by numpy; None for anything else (then
    :func:`_read_obj_lines` parses it line by line, with errors naming the line)."""
    b = np.frombuffer(text.encode(), dtype=np.uint8)
    if not b.size or (b == 13).any() or (b == 9).any():  # CR or tab: the line parser
        return None
    starts = np.concatenate([[0], np.flatnonzero(b == 10) + 1])
    ends = np.concatenate([starts[1:] - 1, [b.size]])
    pad = np.concatenate([b, np.zeros(3, np.uint8)])  # the heads of the last lines
    c0, c1, c2 = pad[starts], pad[starts + 1], pad[starts + 2]
    kind = np.zeros(len(starts), np.uint8)
    for key, (k, _) in _OBJ_KINDS.items():
        kind[(c0 == key[0]) & (c1 == key[1]) & ((c2 == key[2]) if len(key) == 3 else True)] = k
    if ((kind == 0) & (ends > starts) & (c0 != ord("#"))).any():
        return None
    out = {}
    try:
        with warnings.catch_warnings():
            # numpy warns (does not raise) where a number does not parse: a slow-path file
            warnings.simplefilter("error")
            for key, (k, width) in _OBJ_KINDS.items():
                out[k] = _obj_block(b, starts, ends, kind == k, key.decode(), width, k == 4)
                if out[k] is False:
                    return None
    except (ValueError, DeprecationWarning):
        return None
    if out[4] is None:
        return None
    f, uv = out[4]
    fv = f[:, :, 0]
    ft = f[:, :, 1] if uv else np.full_like(fv, -1)
    return out[1], out[2], out[3], fv, ft, f[:, :, -1]


def _obj_block(b, starts, ends, rows, head, width, faces):
    """The numbers of the lines ``rows`` (one contiguous block of lines starting with
    ``head``): a (lines, width) float array, for ``faces`` ((lines, 3, 2 or 3) int array
    0-based, has-UVs); None where there are no such lines, False where the block is not
    in :func:`write_obj`'s layout."""
    idx = np.flatnonzero(rows)
    if not idx.size:
        return None if faces else np.empty((0, width))
    lo, hi = idx[0], idx[-1]
    if hi - lo + 1 != idx.size:  # other lines inside the block
        return False
    blk = b[starts[lo] : ends[hi]]
    at = starts[lo : hi + 1] - starts[lo]
    # every line: the head's space and one before each further number (faces: corner)
    if (np.add.reduceat(blk == 32, at, dtype=np.int32) != width).any():
        return False
    text = blk.tobytes().decode().replace(head, " " * len(head))
    if not faces:
        a = np.fromstring(text, dtype=np.float64, sep=" ")
        return a.reshape(-1, width) if a.size == width * idx.size else False
    slashes = np.add.reduceat(blk == 47, at, dtype=np.int32)
    if (slashes != 6).any():
        return False
    uv = "//" not in text  # f a/b/c, or f a//c on every line (6 slashes each)
    if not uv and text.count("//") != 3 * idx.size:
        return False
    per = 3 if uv else 2
    a = np.fromstring(text.replace("/", " "), dtype=np.int64, sep=" ")
    if a.size != 3 * per * idx.size:
        return False
    return a.reshape(-1, 3, per) - 1, uv


def _read_obj_lines(path, text: str):
    """:func:`read_obj`'s parse of any triangle OBJ, line by line."""
    v, vn, vt, fv, ft, fn = [], [], [], [], [], []
    for no, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            if parts[0] == "v":
                v.append([float(x) for x in parts[1:4]])
            elif parts[0] == "vn":
                vn.append([float(x) for x in parts[1:4]])
            elif parts[0] == "vt":
                vt.append([float(x) for x in parts[1:3]])
            elif parts[0] == "f":
                if len(parts) != 4:
                    raise ValueError("only triangles are supported")
                idx = [(c.split("/") + ["", ""])[:3] for c in parts[1:]]
                fv.append([int(a) - 1 for a, _, _ in idx])
                ft.append([int(b) - 1 if b else -1 for _, b, _ in idx])
                fn.append([int(c) - 1 if c else -1 for _, _, c in idx])
        except (ValueError, IndexError) as exc:
            raise InputError(f"{path}:{no}: cannot parse {line.strip()!r} ({exc})") from None
    return v, vn, vt, fv, ft, fn


_XATLAS_SCRIPT = """
import sys
import numpy as np
import xatlas
data = np.load(sys.argv[1])
_, indices, uvs = xatlas.parametrize(data["vertices"], data["faces"])
np.savez(sys.argv[2], indices=np.asarray(indices), uvs=np.asarray(uvs))
"""


def _unit_vertices(mesh: Mesh) -> np.ndarray:
    """The vertices re-centred on the bounding box of the used vertices and scaled by a
    power of two to a diagonal in [2, 4) (float32 for xatlas).

    xatlas works in float32 with absolute epsilons: a mesh of size 1e-3 or 1e-6 gives
    NaN UVs, one offset by 1e6 loses its detail in float32, and its charts change with
    the scale even by powers of two below size 2.  Scaling by a power of two is exact,
    so a mesh centred at the origin with a diagonal in [2, 4) (a unit sphere) goes in
    bit-identical to its float32 vertices."""
    lo, hi = mesh.bounds
    centre = 0.5 * (lo + hi)
    diag = max(float(np.linalg.norm(hi - lo)), 1e-300)
    scale = 2.0 ** (math.floor(math.log2(diag)) - 1)
    return ((mesh.vertices - centre) / scale).astype(np.float32)


def _xatlas(mesh: Mesh, timeout: float = 600.0):
    """xatlas UVs per face, or None when xatlas fails, crashes or returns non-finite UVs.

    xatlas runs in a separate Python process (it can crash on some meshes,
    jpcy/xatlas#151); data travel through temporary ``.npz`` files.  The mesh goes in
    normalized (:func:`_unit_vertices`).
    """
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, vertices=_unit_vertices(mesh), faces=mesh.faces.astype(np.uint32))
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _XATLAS_SCRIPT, str(src), str(dst)],
                capture_output=True, timeout=timeout, check=False,
            )  # fmt: skip
        except (OSError, subprocess.TimeoutExpired):
            return None
        if proc.returncode != 0 or not dst.is_file():
            return None
        with np.load(dst) as out:
            indices, uvs = out["indices"], out["uvs"]
    if indices.shape != mesh.faces.shape or indices.min() < 0 or indices.max() >= len(uvs):
        return None
    uv = np.asarray(uvs, dtype=np.float64)[indices]
    if not np.isfinite(uv).all():
        return None
    return uv


def triangle_atlas(n_faces: int, gutter: float = 0.1) -> np.ndarray:
    """A simple atlas: every triangle gets half of its own grid cell (m, 3, 2).

    Cells form a ``k x k`` grid with ``k = ceil(sqrt(m / 2))``; each cell holds two
    right triangles, shrunk by ``gutter`` of the cell so that texels do not bleed.
    Texel density then varies with the triangles' shapes and sizes.
    """
    k = max(1, int(math.ceil(math.sqrt(n_faces / 2.0))))
    f = np.arange(n_faces)
    cell = f // 2
    cx, cy = (cell % k).astype(np.float64), (cell // k).astype(np.float64)
    g = gutter
    lower = np.array([[g, g], [1 - 2 * g, g], [g, 1 - 2 * g]])
    upper = np.array([[1 - g, 2 * g], [1 - g, 1 - g], [2 * g, 1 - g]])
    tri = np.where((f % 2 == 0)[:, None, None], lower[None], upper[None])
    return (tri + np.stack([cx, cy], axis=1)[:, None, :]) / k


def uv_areas(face_uv) -> np.ndarray:
    """(m,) area of every triangle of per-face UVs ``face_uv`` (m, 3, 2), in atlas units."""
    return 0.5 * np.abs(
        (face_uv[:, 1, 0] - face_uv[:, 0, 0]) * (face_uv[:, 2, 1] - face_uv[:, 0, 1])
        - (face_uv[:, 1, 1] - face_uv[:, 0, 1]) * (face_uv[:, 2, 0] - face_uv[:, 0, 0])
    )


def atlas_uvs(mesh: Mesh) -> np.ndarray:
    """Per-face UVs (m, 3, 2) in [0, 1]: the mesh's own, else an xatlas parametrization.

    xatlas runs in a separate process because it crashes on some meshes
    (jpcy/xatlas#151); if it fails, :func:`triangle_atlas` is used with a warning.
    xatlas keeps the face order (one output face per input face).
    """
    if mesh.face_uvs is not None:
        if not np.isfinite(mesh.face_uvs).all():
            raise InputError(f"{mesh.path or 'mesh'}: non-finite texture coordinates (UVs)")
        return mesh.face_uvs
    uv = _xatlas(mesh)
    if uv is None:
        warnings.warn(
            "xatlas failed on this mesh; using a per-triangle atlas (uneven texel density); "
            "give the mesh UVs or use pixel sampling for an even one",
            stacklevel=2,
        )
        uv = triangle_atlas(len(mesh.faces))
    mesh.face_uvs = uv
    return uv


@nb.njit(cache=True)
def _raster(face_uv, size, face_map, bary_map):
    for f in range(face_uv.shape[0]):
        x0, y0 = face_uv[f, 0, 0] * size, face_uv[f, 0, 1] * size
        x1, y1 = face_uv[f, 1, 0] * size, face_uv[f, 1, 1] * size
        x2, y2 = face_uv[f, 2, 0] * size, face_uv[f, 2, 1] * size
        det = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(det) < 1e-18:
            continue
        lo_x = max(int(math.floor(min(x0, x1, x2))), 0)
        hi_x = min(int(math.ceil(max(x0, x1, x2))), size - 1)
        lo_y = max(int(math.floor(min(y0, y1, y2))), 0)
        hi_y = min(int(math.ceil(max(y0, y1, y2))), size - 1)
        for j in range(lo_y, hi_y + 1):
            cy = j + 0.5
            for i in range(lo_x, hi_x + 1):
                cx = i + 0.5
                u = ((cx - x0) * (y2 - y0) - (x2 - x0) * (cy - y0)) / det
                v = ((x1 - x0) * (cy - y0) - (cx - x0) * (y1 - y0)) / det
                if u >= 0.0 and v >= 0.0 and u + v <= 1.0:
                    face_map[j, i] = f
                    bary_map[j, i, 0] = u
                    bary_map[j, i, 1] = v


def rasterize_atlas(face_uv, size: int):
    """Texels of a ``size`` x ``size`` texture whose centres lie in an atlas triangle.

    Returns
    -------
    face : (k,) int64
    bary : (k, 2) float64
        Barycentrics ``(u, v)`` of the texel centre (``p = (1-u-v) p0 + u p1 + v p2``).
    texel : (k, 2) int64
        ``(column, row)``; row 0 is ``v = 0``.
    """
    face_map = np.full((size, size), -1, dtype=np.int64)
    bary_map = np.zeros((size, size, 2))
    _raster(np.ascontiguousarray(face_uv, dtype=np.float64), int(size), face_map, bary_map)
    rows, cols = np.nonzero(face_map >= 0)
    return face_map[rows, cols], bary_map[rows, cols], np.stack([cols, rows], axis=1)


#: Rays per thread below which :meth:`Raycaster.intersect` casts on the calling thread.
PARALLEL_RAYS = 1 << 15


class Raycaster:
    """Embree ray casting on a mesh, in float32 after re-centring and scaling."""

    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        lo, hi = mesh.bounds
        self.centre = 0.5 * (lo + hi)
        self.size = max(float(np.linalg.norm(hi - lo)), 1e-12)
        self.offset = RAY_OFFSET * self.size
        local = ((mesh.vertices - self.centre) / self.size).astype(np.float32)
        self._scene = rtcs.EmbreeScene()
        TriangleMesh(self._scene, local[mesh.faces])

    def _local(self, origins, directions):
        o = ((np.asarray(origins, np.float64) - self.centre) / self.size).astype(np.float32)
        d = np.asarray(directions, np.float64)
        d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
        return np.ascontiguousarray(o), np.ascontiguousarray(d)

    def intersect(self, origins, directions):
        """First hits of rays (m, 3).

        Returns
        -------
        t : (m,) float64
            Distance along the unit direction (world units), ``inf`` for a miss.
        face : (m,) int64
            Hit triangle, -1 for a miss.
        bary : (m, 2) float64
            Embree barycentrics ``(u, v)``.
        """
        origins = np.asarray(origins)
        directions = np.asarray(directions)
        m = origins.shape[0]
        threads = min(nb.get_num_threads(), m // PARALLEL_RAYS)
        if threads > 1:
            # Embree releases the GIL: contiguous parts on threads (each ray's hit is its
            # own, so the same arrays as one call; 1.6x on 2 cores for 2 M rays)
            from concurrent.futures import ThreadPoolExecutor

            cuts = np.linspace(0, m, threads + 1).astype(np.int64)
            parts = [slice(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
            with ThreadPoolExecutor(threads) as pool:
                hits = list(pool.map(lambda p: self._intersect(origins[p], directions[p]),
                                     parts))  # fmt: skip
            return tuple(np.concatenate([h[i] for h in hits]) for i in range(3))
        return self._intersect(origins, directions)

    def _intersect(self, origins, directions):
        o, d = self._local(origins, directions)
        res = self._scene.run(o, d, output=1)
        face = np.asarray(res["primID"], dtype=np.int64)
        t = np.asarray(res["tfar"], dtype=np.float64) * self.size
        hit = face >= 0
        t = np.where(hit, t, np.inf)
        bary = np.stack([res["u"], res["v"]], axis=1).astype(np.float64)
        return t, face, bary

    def occluded(self, origins, directions, distances) -> np.ndarray:
        """True where something lies along the ray closer than ``distances`` (m,)."""
        t, _, _ = self.intersect(origins, directions)
        return t < np.asarray(distances, dtype=np.float64)


def camera_rays(camera, world_to_camera, pixels):
    """World-space rays through pixel coordinates (m, 2) ``(x, y)`` of a camera.

    Returns
    -------
    origins, directions : (m, 3) float64
    """

    pix = np.ascontiguousarray(np.asarray(pixels, np.float64).reshape(-1, 1, 2))
    und = cv2.undistortPoints(pix, camera.matrix, camera.distortion).reshape(-1, 2)
    d_cam = np.concatenate([und, np.ones((und.shape[0], 1))], axis=1)
    r, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
    d = d_cam @ r  # R^T d for each row
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre = -r.T @ t
    return np.broadcast_to(centre, d.shape).copy(), d


def project_points(camera, world_to_camera, points):
    """Pixel coordinates (m, 2) and camera depth z (m,) of world points (OpenCV model)."""

    pts = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
    r, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
    z = pts @ r[2] + t[2]
    rvec, _ = cv2.Rodrigues(r)
    dist = np.zeros(5) if camera.distortion is None else np.ravel(camera.distortion)
    if dist.size == 5:
        return _project_opencv(camera.matrix, cv2.Rodrigues(rvec)[0], t, dist, pts), z
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, t.astype(np.float64),
                              camera.matrix, dist)  # fmt: skip
    return uv.reshape(-1, 2), z


def _project_opencv(k, r, t, dist, pts):
    """``cv2.projectPoints`` with ``k1, k2, p1, p2, k3`` distortion, in numpy, bit for
    bit: the rotation ``r`` is OpenCV's own (through its Rodrigues vector), and every
    term is computed in the order of OpenCV's ``cvProjectPoints2Internal`` (its further
    coefficients and its tilt are zero and the identity here, which leave the values
    unchanged); about 10x faster on 10^5 points (the refined meshes' vertices, the
    texel points)."""
    k1, k2, p1, p2, k3 = (float(c) for c in dist)
    x, y, w = pts[:, 0], pts[:, 1], pts[:, 2]
    cx = r[0, 0] * x + r[0, 1] * y + r[0, 2] * w + t[0]
    cy = r[1, 0] * x + r[1, 1] * y + r[1, 2] * w + t[1]
    cz = r[2, 0] * x + r[2, 1] * y + r[2, 2] * w + t[2]
    nz = cz != 0
    inv = np.where(nz, 1.0 / np.where(nz, cz, 1.0), 1.0)
    x, y = cx * inv, cy * inv
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    a1, a2, a3 = 2 * x * y, r2 + 2 * x * x, r2 + 2 * y * y
    cdist = 1 + k1 * r2 + k2 * r4 + k3 * r6
    xd = x * cdist + p1 * a1 + p2 * a2
    yd = y * cdist + p1 * a3 + p2 * a1
    return np.stack([xd * k[0, 0] + k[0, 2], yd * k[1, 1] + k[1, 2]], axis=1)


# ------------------------------------------------------------ normal filter
def unit_rows(a) -> np.ndarray:
    """``a`` (k, 3) as float64 rows of unit length."""
    a = np.asarray(a, dtype=np.float64)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def lumitexel_spacing(points) -> float:
    """Median distance from each point (k, 3) to its nearest other one: the spacing of a
    set's lumitexels (one texel, or one pixel of single-view data); 1 for fewer than two
    points."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[0] < 2:
        return 1.0
    d, _ = cKDTree(pts).query(pts, k=2)
    return float(np.median(d[:, 1]))


#: Cells of :func:`filter_normals`'s grid along an axis, at most (so a cell's integer key,
#: the product of three such counts, stays far inside int64).
FILTER_MAX_CELLS = 1 << 20


@nb.njit(cache=True, parallel=True)
def _filter_kernel(pts, m, p, cell, dims, keys, sigma, out):
    """:func:`filter_normals`'s sums over points sorted by their grid cell (``cell`` (k, 3),
    ``keys`` (k,) its integer key, ascending): for every point, its neighbours within
    ``3 sigma`` in the 27 cells around its own.  Each point's sum runs in a fixed order
    (the cells, then the points), so the result does not depend on the thread count;
    the sorted order keeps the neighbours' rows close in memory (4x faster than the same
    loop over the unsorted points)."""
    k = pts.shape[0]
    r2 = 9.0 * sigma * sigma
    inv = -0.5 / (sigma * sigma)
    for i in nb.prange(k):
        ax = 0.0
        ay = 0.0
        az = 0.0
        ws = 0.0
        for x in range(max(cell[i, 0] - 1, 0), min(cell[i, 0] + 2, dims[0])):
            for y in range(max(cell[i, 1] - 1, 0), min(cell[i, 1] + 2, dims[1])):
                # the three cells along z are one run of the sorted keys
                base = (x * dims[1] + y) * dims[2]
                z0 = max(cell[i, 2] - 1, 0)
                z1 = min(cell[i, 2] + 1, dims[2] - 1)
                lo = np.searchsorted(keys, base + z0)
                hi = np.searchsorted(keys, base + z1 + 1)
                for j in range(lo, hi):
                    dx = pts[j, 0] - pts[i, 0]
                    dy = pts[j, 1] - pts[i, 1]
                    dz = pts[j, 2] - pts[i, 2]
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 >= r2 and j != i:
                        continue
                    if m[i, 0] * m[j, 0] + m[i, 1] * m[j, 1] + m[i, 2] * m[j, 2] < 0.5:
                        continue
                    w = math.exp(inv * d2)
                    ax += w * p[j, 0]
                    ay += w * p[j, 1]
                    az += w * p[j, 2]
                    ws += w
        ax /= ws
        ay /= ws
        az /= ws
        dm = ax * m[i, 0] + ay * m[i, 1] + az * m[i, 2]
        ax -= dm * m[i, 0]
        ay -= dm * m[i, 1]
        az -= dm * m[i, 2]
        z = math.sqrt(max(1.0 - (ax * ax + ay * ay + az * az), 0.0))
        vx = z * m[i, 0] + ax
        vy = z * m[i, 1] + ay
        vz = z * m[i, 2] + az
        nv = math.sqrt(vx * vx + vy * vy + vz * vz)
        out[i, 0] = vx / nv
        out[i, 1] = vy / nv
        out[i, 2] = vz / nv


def filter_normals(points, frame_normal, normals, sigma: float):
    """Gaussian filter of a normal map's detail over the surface (the model's
    ``normal_filter``).

    Each normal's perturbation from its mesh normal, the tangent vector
    ``p = n - (n . m) m``, is replaced by the Gaussian-weighted mean (standard deviation
    ``sigma``, cut at ``3 sigma``) of the perturbations of the points around it whose
    mesh normals lie within 60 degrees of its own, projected into its tangent plane; the
    normal is then ``sqrt(1 - |p|^2) m + p``.  Perturbations rather than the normals
    themselves are averaged, so a crease of the mesh stays sharp.

    The fitted normals of neighbouring texels scatter by the noise of each texel's few
    samples (§9 fits each lumitexel alone), and a re-rendering shows that scatter as
    speckle in the highlights.  Filtering at the scale of a texel keeps the relief the
    texels resolve together and removes most of the scatter (docs/normals.md, "The model's
    normal filter").

    Parameters
    ----------
    points : (k, 3) float
        Surface points (lumitexel positions).
    frame_normal : (k, 3) float
        Their unit mesh normals.
    normals : (k, 3) float
        Their unit fitted normals.
    sigma : float
        Standard deviation of the filter, in the units of ``points``; 0 returns
        ``normals`` unchanged.

    Returns
    -------
    (k, 3) float64
        Unit normals.
    """
    n = np.asarray(normals, dtype=np.float64)
    if not sigma > 0.0 or n.shape[0] < 2:
        return n
    pts = np.ascontiguousarray(points, dtype=np.float64)
    m = np.ascontiguousarray(frame_normal, dtype=np.float64)
    p = n - np.einsum("ij,ij->i", n, m)[:, None] * m
    # a grid of cells at least 3 sigma wide: every neighbour is in the 27 cells around
    lo = pts.min(axis=0)
    extent = pts.max(axis=0) - lo
    width = np.maximum(3.0 * float(sigma), extent / FILTER_MAX_CELLS)
    dims = np.floor(extent / width).astype(np.int64) + 1
    cell = np.minimum(np.floor((pts - lo) / width).astype(np.int64), dims - 1)
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    got = np.empty_like(n)
    _filter_kernel(pts[order], m[order], p[order], cell[order], dims, key[order],
                   float(sigma), got)  # fmt: skip
    out = np.empty_like(n)
    out[order] = got
    return out
