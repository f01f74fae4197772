"""The reconstructed model: mesh with UV atlas, basis BRDFs and textures (paper §10).

A model is what a user keeps after a reconstruction and what the renderer and the
exporters read.  Its directory (``docs/model-format.md``)::

    model.json            format, version, BRDF model, lobes, texture size, per-cluster
                          basis BRDFs (Lafortune JSON), error chain, provenance
    mesh.obj              the mesh with per-corner UVs (the atlas) and vertex normals
    textures/weights.exr  one channel per (cluster, basis BRDF): "c{c:02d}.w{k}" -- the
                          paper's "weight texture map for every cluster" (§10); a texel
                          carries weights only in its own cluster's channels
    textures/cluster.exr  channel "Y": cluster index per texel, -1 outside the atlas
    textures/normal.exr   RGB: tangent-space normal (x along the UV tangent, y along the
                          bitangent, z along the interpolated mesh normal)
    textures/coverage.exr channel "Y": 1 texel with a lumitexel, 2 hole filled from the
                          nearest covered texel, 0 outside the atlas (gutter fill)

The BRDF at a surface point is ``f = sum_c sum_k w_ck f_ck`` over all weight channels,
so any linear filtering of the weight texture (bilinear lookup, mip-map averaging) is
a valid blend of the basis BRDFs (§10: "mip-mapping ... by averaging the weights").

Tangent space: per corner, the UV tangent ``T`` (area-weighted mean of the faces'
``dp/du`` over corners sharing the vertex and the UV) and handedness ``w = sign((N x T)
. dp/dv)``; at a point ``T`` is interpolated, made orthogonal to the interpolated normal
``N`` (Gram-Schmidt), and ``B = w N x T``.  A model without normal detail has the
tangent-space normal ``(0, 0, 1)`` everywhere and shades with the mesh normal exactly.
The same frames define the exported glTF ``TANGENT`` attribute.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import OpenEXR
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from ._version import __version__
from .brdf.lafortune import Lafortune
from .constants import tol
from .errors import InputError
from .files import read_json, write_json
from .geometry import (
    Mesh,
    filter_normals,
    lumitexel_spacing,
    rasterize_atlas,
    read_obj,
    scatter_add,
    unit_rows,
    write_obj,
)
from .imageio import read_exr_channels, write_exr_channels
from .lumitexels import tangent_frame
from .projection import parse_bases
from .tint import expand_tint

__all__ = ["FORMAT", "VERSION", "Model", "build_model", "corner_tangents", "texel_frames"]

FORMAT = "lumitexel-model"
VERSION = 1

#: coverage codes
OUTSIDE, COVERED, FILLED = 0, 1, 2
#: largest texture size a model may declare (one 65536^2 float32 channel is 16 GiB)
MAX_TEXTURE = 65536


def _corner_groups(vertex, uv):
    """Group index (k,) of every corner by its (vertex, u, v), numbered in lexicographic
    order: ``np.unique(np.c_[vertex, uv], axis=0, return_inverse=True)[1]`` by a lexsort
    (a tenth of its time on a 328 k-face mesh)."""
    uv = uv + 0.0  # -0.0 -> 0.0: equal keys compare equal
    order = np.lexsort((uv[:, 1], uv[:, 0], vertex))
    sv, su, sw = vertex[order], uv[order, 0], uv[order, 1]
    new = np.ones(len(order), dtype=bool)
    new[1:] = (sv[1:] != sv[:-1]) | (su[1:] != su[:-1]) | (sw[1:] != sw[:-1])
    group = np.empty(len(order), dtype=np.int64)
    group[order] = np.cumsum(new) - 1
    return group


def corner_tangents(mesh: Mesh):
    """Per-corner UV tangents and handedness of a mesh with ``face_uvs``.

    Returns
    -------
    tangent : (m, 3, 3) float64
        Unit tangents (``dp/du`` direction) per face corner; zero where undefined.
    sign : (m, 3) float64
        Handedness ``w`` (+1 or -1) per corner.
    """
    if mesh.face_uvs is None:
        raise InputError("the mesh has no UV atlas")
    p = mesh.vertices[mesh.faces]
    t = mesh.face_uvs
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    r = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(r) > 1e-20
    rs = np.where(ok, r, 1.0)[:, None]
    tu = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / rs
    tv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) / rs
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)

    def unit(a):
        n = np.linalg.norm(a, axis=1, keepdims=True)
        return np.where(n > 0, a / np.where(n > 0, n, 1.0), 0.0)

    tu = unit(tu) * (area * ok)[:, None]
    tv = unit(tv) * (area * ok)[:, None]
    # corners sharing a vertex and a UV share a tangent
    group = _corner_groups(mesh.faces.reshape(-1), np.round(t.reshape(-1, 2), 9))
    ng = int(group.max()) + 1
    su = scatter_add(group, np.repeat(tu, 3, axis=0), ng)
    sv = scatter_add(group, np.repeat(tv, 3, axis=0), ng)
    n = mesh.vertex_normals[mesh.faces].reshape(-1, 3)
    tan = su[group]
    tan = unit(tan - n * np.einsum("ij,ij->i", tan, n)[:, None])
    sign = np.where(np.einsum("ij,ij->i", np.cross(n, tan), sv[group]) < 0, -1.0, 1.0)
    return tan.reshape(-1, 3, 3), sign.reshape(-1, 3)


def texel_frames(mesh: Mesh, tangents, face, bary):
    """Orthonormal frames ``(T, B, N)`` at barycentric points of faces.

    Parameters
    ----------
    mesh : Mesh
    tangents : tuple
        :func:`corner_tangents` of ``mesh``.
    face : (k,) int
    bary : (k, 2) float

    Returns
    -------
    t, b, n : (k, 3) float64
    """

    tan, sign = tangents
    n = mesh.interpolate_normals(face, bary)
    u, v = bary[:, 0:1], bary[:, 1:2]
    tc = tan[face]
    t = (1.0 - u - v) * tc[:, 0] + u * tc[:, 1] + v * tc[:, 2]
    t = t - n * np.einsum("ij,ij->i", t, n)[:, None]
    norm = np.linalg.norm(t, axis=1)
    bad = norm < 1e-6
    if bad.any():  # no UV tangent (degenerate UVs): any tangent will do
        t[bad] = tangent_frame(n[bad])[0]
        norm[bad] = 1.0
    t /= norm[:, None]
    b = sign[face, 0][:, None] * np.cross(n, t)
    return t, b, n


@dataclass
class Model:
    """A reconstructed object (see the module docstring for the meaning of each array).

    Attributes
    ----------
    mesh : Mesh
        With ``face_uvs`` (the atlas).
    bases : list of list of Lafortune
        Basis BRDFs per cluster.
    weights : (S, S, C * m) float32
        Channel ``c * m + k`` is the weight of basis BRDF ``k`` of cluster ``c``.
    cluster : (S, S) int32
    normal : (S, S, 3) float32
        Tangent-space unit normals.
    coverage : (S, S) uint8
    rms : dict
        Error chain (Table II) of the fit the model was built from.
    provenance : dict
    """

    mesh: Mesh
    bases: list
    weights: np.ndarray
    cluster: np.ndarray
    normal: np.ndarray
    coverage: np.ndarray
    rms: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    @property
    def texture_size(self) -> int:
        return int(self.cluster.shape[0])

    @property
    def basis_size(self) -> int:
        return max(len(b) for b in self.bases)

    @property
    def lobes(self) -> int:
        return self.bases[0][0].lobes

    def basis_params(self) -> np.ndarray:
        """Parameters (C * m, 3, 1 + 3L) of every weight channel's BRDF (zeros for unused
        slots of clusters with fewer than ``m`` basis BRDFs)."""
        m = self.basis_size
        first = self.bases[0][0].to_params()
        out = np.zeros((len(self.bases) * m,) + first.shape)
        out[:, :, 2::3] = 1.0  # harmless Cz, N for unused slots (their weights are 0)
        out[:, :, 3::3] = 1.0
        for c, basis in enumerate(self.bases):
            for k, b in enumerate(basis):
                out[c * m + k] = b.to_params()
        return out

    def channel_names(self) -> list:
        m = self.basis_size
        return [f"c{c:02d}.w{k}" for c in range(len(self.bases)) for k in range(m)]

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "brdf_model": "lafortune",
            "lobes": self.lobes,
            "texture_size": self.texture_size,
            "basis_size": self.basis_size,
            "clusters": [{"basis": [b.to_json() for b in basis]} for basis in self.bases],
            "rms": {k: float(v) for k, v in self.rms.items()},
            "coverage": {
                "covered": int(np.sum(self.coverage == COVERED)),
                "filled": int(np.sum(self.coverage == FILLED)),
            },
            "files": {
                "mesh": "mesh.obj",
                "weights": "textures/weights.exr",
                "cluster": "textures/cluster.exr",
                "normal": "textures/normal.exr",
                "coverage": "textures/coverage.exr",
            },
            "normal_space": "tangent",
            "provenance": self.provenance,
        }

    def save(self, out_dir) -> Path:
        """Write the model directory (each file atomically; ``model.json`` last)."""

        out = Path(out_dir)
        (out / "textures").mkdir(parents=True, exist_ok=True)
        write_obj(out / "mesh.obj", self.mesh, comments=(f"lumitexel {__version__} model mesh",))
        names = self.channel_names()
        write_exr_channels(out / "textures" / "weights.exr",
                           {n: self.weights[:, :, j] for j, n in enumerate(names)})  # fmt: skip
        write_exr_channels(out / "textures" / "cluster.exr", {"Y": self.cluster})
        write_exr_channels(out / "textures" / "normal.exr",
                           {c: self.normal[:, :, j] for j, c in enumerate("RGB")})  # fmt: skip
        write_exr_channels(out / "textures" / "coverage.exr", {"Y": self.coverage})
        write_json(out / "model.json", self.to_json())
        return out

    @classmethod
    def load(cls, model_dir) -> Model:
        """Read and validate a model directory written by :meth:`save`.

        Every check happens here, vectorized, before a renderer or exporter sees the
        data (``docs/robustness.md``): ``model.json`` fields and basis BRDFs (finite,
        ``rho_d >= 0``, ``N > 0``, one lobe count), the mesh's atlas, each texture's
        size (read from the EXR header before any pixel is decoded), channels, and
        texel values: weights finite and ``>= 0``, normals finite unit vectors,
        cluster and coverage integer codes in range, every atlas texel in a cluster.
        The first bad texel is named as ``(row, col)``.

        Raises
        ------
        InputError
            Naming the file, the field or channel and the first bad texel.
        """

        root = Path(model_dir)
        path = root / "model.json"
        obj = read_json(path)
        if obj.get("format") != FORMAT:
            raise InputError(f"{path}: 'format' must be {FORMAT!r}, got {obj.get('format')!r}")
        if obj.get("version") != VERSION:
            raise InputError(f"{path}: unsupported version {obj.get('version')!r}")
        size = obj.get("texture_size")
        if isinstance(size, bool) or not isinstance(size, int) or not 1 <= size <= MAX_TEXTURE:
            raise InputError(
                f"{path}: 'texture_size' must be an integer in [1, {MAX_TEXTURE}], got {size!r}"
            )
        bases = parse_bases(obj, path)
        for i, basis in enumerate(bases):
            for j, b in enumerate(basis):
                where = f"{path}: clusters[{i}].basis[{j}]"
                if not isinstance(b, Lafortune):
                    raise InputError(f"{where}: only Lafortune bases are supported")
                if b.lobes != bases[0][0].lobes:
                    raise InputError(
                        f"{where}: {b.lobes} lobes, clusters[0].basis[0] has {bases[0][0].lobes}"
                    )
                if np.any(b.rho_d < 0):
                    raise InputError(f"{where}.rho_d: must be >= 0, got {b.rho_d.tolist()}")
        for key, want in (("lobes", bases[0][0].lobes), ("basis_size", max(map(len, bases)))):
            if key in obj and obj[key] != want:
                raise InputError(f"{path}: '{key}' is {obj[key]!r}, the clusters give {want}")
        rms = _number_dict(obj.get("rms", {}), f"{path}: 'rms'")
        provenance = obj.get("provenance", {})
        if not isinstance(provenance, dict):
            raise InputError(f"{path}: 'provenance' must be an object")
        mesh = read_obj(root / "mesh.obj")
        if mesh.face_uvs is None:
            raise InputError(f"{root / 'mesh.obj'}: no UV atlas (vt)")
        if not np.all(np.isfinite(mesh.face_uvs)):
            raise InputError(f"{root / 'mesh.obj'}: non-finite texture coordinates (vt)")
        model = cls(mesh, bases, np.zeros((1, 1, 1), np.float32), np.zeros((1, 1), np.int32),
                    np.zeros((1, 1, 3), np.float32), np.zeros((1, 1), np.uint8),
                    rms, provenance)  # fmt: skip
        tex = root / "textures"

        def read(name, chans):
            file = tex / name
            shape = _exr_shape(file)
            if shape != (size, size):
                raise InputError(
                    f"{file}: size {shape} (rows, cols) does not match texture_size {size}"
                )
            d = read_exr_channels(file)
            missing = [c for c in chans if c not in d]
            extra = sorted(set(d) - set(chans))
            if missing or extra:
                raise InputError(
                    f"{file}: needs channels {_short(chans)}; missing {_short(missing)}, "
                    f"unexpected {_short(extra)}"
                )
            return np.stack([d[c] for c in chans], axis=-1)

        weights = read("weights.exr", model.channel_names())
        normal = read("normal.exr", list("RGB"))
        cluster = read("cluster.exr", ["Y"])[:, :, 0]
        coverage = read("coverage.exr", ["Y"])[:, :, 0]

        def refuse(name, bad, what):
            if np.any(bad):
                r, c = np.unravel_index(int(np.flatnonzero(bad.ravel())[0]), bad.shape)
                raise InputError(f"{tex / name}: {what} at texel (row, col) = ({r}, {c})")

        refuse("coverage.exr", ~np.isin(coverage, (OUTSIDE, COVERED, FILLED)),
               "coverage code not 0, 1 or 2")  # fmt: skip
        inside = coverage != OUTSIDE
        c_ok = np.isfinite(cluster) & (cluster == np.round(cluster))
        refuse("cluster.exr", ~c_ok, "cluster index is not an integer")
        refuse("cluster.exr", (cluster < -1) | (cluster >= len(bases)),
               f"cluster index outside [-1, {len(bases)})")  # fmt: skip
        refuse("cluster.exr", inside & (cluster < 0), "atlas texel (coverage > 0) without cluster")
        w_ok = np.isfinite(weights).all(axis=2)
        refuse("weights.exr", ~w_ok, "non-finite weight")
        refuse("weights.exr", (weights < 0).any(axis=2), "negative weight")
        n_ok = np.isfinite(normal).all(axis=2)
        refuse("normal.exr", ~n_ok, "non-finite normal")
        length = np.sqrt(np.einsum("ijk,ijk->ij", normal.astype(np.float64), normal))
        refuse("normal.exr", np.abs(length - 1.0) > tol.unit,
               f"normal is not a unit vector (tolerance {tol.unit:g})")  # fmt: skip
        model.weights = np.ascontiguousarray(weights, dtype=np.float32)
        model.normal = np.ascontiguousarray(normal, dtype=np.float32)
        model.cluster = cluster.astype(np.int32)
        model.coverage = coverage.astype(np.uint8)
        return model

    # ----------------------------------------------------------------- texel geometry
    def atlas_texels(self):
        """Texels inside the atlas: ``face, bary, texel (col, row)`` (as rasterized)."""
        return rasterize_atlas(self.mesh.face_uvs, self.texture_size)

    def world_normals(self):
        """World-space normals of the atlas texels: ``texel (k, 2), normal (k, 3)``."""
        face, bary, tx = self.atlas_texels()
        t, b, n = texel_frames(self.mesh, corner_tangents(self.mesh), face, bary)
        tn = self.normal[tx[:, 1], tx[:, 0]].astype(np.float64)
        w = tn[:, 0:1] * t + tn[:, 1:2] * b + tn[:, 2:3] * n
        return tx, w / np.linalg.norm(w, axis=1, keepdims=True)


def _exr_shape(path) -> tuple:
    """``(rows, cols)`` of an EXR from its header alone (nothing decoded or allocated)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: not found")
    try:
        with OpenEXR.File(str(path), header_only=True) as f:
            (x0, y0), (x1, y1) = f.header()["dataWindow"]
    except Exception as exc:
        raise InputError(f"{path}: cannot read EXR header ({exc})") from None
    return int(y1) - int(y0) + 1, int(x1) - int(x0) + 1


def _short(names) -> str:
    names = list(names)
    return str(names[:4])[:-1] + (f", ... {len(names)} in all]" if len(names) > 4 else "]")


def _number_dict(value, where) -> dict:
    """A JSON object of finite numbers (``rms``)."""
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected an object of numbers")
    for k, v in value.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise InputError(f"{where}.{k}: expected a finite number, got {v!r}")
    return dict(value)


def _fill_outside(arrays, inside):
    """Copy every outside-atlas texel from its nearest inside texel (texture space)."""

    if inside.all():
        return arrays
    _, (ri, ci) = distance_transform_edt(~inside, return_indices=True)
    return [a[ri, ci] for a in arrays]


def build_model(
    lumitexels,
    svbrdf,
    mesh: Mesh,
    texture_size: int,
    *,
    rms: dict | None = None,
    provenance: dict | None = None,
    normal_filter: float = 0.0,
) -> Model:
    """Bake a fit (lumitexels + SVBRDF) into textures over the mesh's atlas.

    Placement: lumitexels made by texel sampling (with ``texel``) go to their own texel
    (checked to lie in the atlas); others (pixel sampling) are assigned to atlas texels by
    nearest 3-D position, where closer than 1.5 texel footprints.

    Hole filling (documented rule): an atlas texel without a lumitexel takes the cluster
    and weights of the nearest covered texel in 3-D (surface position) and the mesh normal
    (tangent-space ``(0, 0, 1)``); texels outside the atlas copy their nearest atlas texel
    in texture space so that bilinear lookups and mip-maps near chart borders do not mix
    in empty texels.

    Parameters
    ----------
    lumitexels : LumitexelSet or LumitexelPoints
        Read: ``n_lumitexels``, ``position``, ``normal``, ``texel`` (no sample:
        :meth:`lumitexel.store.LumitexelStore.points` of a chunked run's store will do).
    svbrdf : SVBRDF
        With ``normals`` when normals were fitted (else the lumitexels' own normals).
    mesh : Mesh
        With ``face_uvs``: the atlas the lumitexels were sampled on.
    texture_size : int
    normal_filter : float
        Standard deviation of :func:`filter_normals`, applied to the fitted normals over
        the lumitexels' positions, in units of their spacing (:func:`lumitexel_spacing`:
        a texel, or a pixel of single-view data); 0: each texel its own fitted normal.  The CLI's
        and the pipeline's default: :attr:`lumitexel.options.ModelOptions.normal_filter`.
    """

    if mesh.face_uvs is None:
        raise InputError("build_model: the mesh has no UV atlas")
    if svbrdf.labels.shape != (lumitexels.n_lumitexels,):
        raise InputError(
            f"the SVBRDF has {svbrdf.labels.size} labels, the lumitexel set "
            f"{lumitexels.n_lumitexels} lumitexels"
        )
    # a per-lumitexel tint as its untinted equivalent: per cluster the basis BRDFs, their
    # lobes alone and three one-channel diffuse BRDFs (lumitexel.tint.expand_tint)
    svbrdf = expand_tint(svbrdf)
    size = int(texture_size)
    face, bary, tx = rasterize_atlas(mesh.face_uvs, size)
    if face.size == 0:
        raise InputError(f"the atlas covers no texel of a {size}x{size} texture")
    slot = np.full((size, size), -1, dtype=np.int64)
    slot[tx[:, 1], tx[:, 0]] = np.arange(face.size)
    pos = mesh.interpolate_points(face, bary)
    t, b, n = texel_frames(mesh, corner_tangents(mesh), face, bary)

    m = max(len(basis) for basis in svbrdf.bases)
    n_ch = len(svbrdf.bases) * m
    owner = np.full(face.size, -1, dtype=np.int64)  # lumitexel per atlas texel
    if lumitexels.texel is not None:
        lt_tx = np.rint(lumitexels.texel).astype(np.int64)
        out = (lt_tx < 0).any(axis=1) | (lt_tx >= size).any(axis=1)
        sl = np.full(lt_tx.shape[0], -1, dtype=np.int64)
        sl[~out] = slot[lt_tx[~out, 1], lt_tx[~out, 0]]
        if (sl < 0).any():
            i = int(np.flatnonzero(sl < 0)[0])
            raise InputError(
                f"lumitexel {i} lies at texel {tuple(lt_tx[i])}, outside the "
                f"{size}x{size} atlas: the mesh/atlas or texture size differ from resampling"
            )
        owner[sl] = np.arange(lt_tx.shape[0])
    else:
        foot = math.sqrt(float(mesh.face_areas().sum()) / face.size)
        dist, near = cKDTree(lumitexels.position.astype(np.float64)).query(pos)
        owner = np.where(dist <= 1.5 * foot, near, -1)
    covered = owner >= 0
    if not covered.any():
        raise InputError("no lumitexel lands on the atlas")
    # weights and clusters of covered texels
    labels = svbrdf.labels.astype(np.int64)
    wt = np.zeros((face.size, n_ch), dtype=np.float32)
    cl = np.full(face.size, -1, dtype=np.int32)
    own = owner[covered]
    lab = labels[own]
    cl[covered] = lab
    rows = np.flatnonzero(covered)
    for k in range(m):
        wt[rows, lab * m + k] = svbrdf.weights[own, k] if k < svbrdf.weights.shape[1] else 0.0
    nrm = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (face.size, 1))
    fitted = svbrdf.normals if svbrdf.normals is not None else lumitexels.normal
    if normal_filter > 0.0 and svbrdf.normals is not None:
        fitted = filter_normals(lumitexels.position, unit_rows(lumitexels.normal), fitted,
                                normal_filter * lumitexel_spacing(lumitexels.position))  # fmt: skip
    fitted = np.asarray(fitted, dtype=np.float64)[own]
    loc = np.stack([np.einsum("ij,ij->i", fitted, a[covered]) for a in (t, b, n)], axis=1)
    nrm[covered] = loc / np.linalg.norm(loc, axis=1, keepdims=True)
    # hole filling: nearest covered texel on the surface
    holes = np.flatnonzero(~covered)
    if holes.size:
        _, near = cKDTree(pos[covered]).query(pos[holes])
        src = rows[near]
        wt[holes], cl[holes] = wt[src], cl[src]
    cov = np.where(covered, COVERED, FILLED).astype(np.uint8)
    # scatter into textures, then fill outside the atlas
    inside = slot >= 0
    wtex = np.zeros((size, size, n_ch), np.float32)
    ntex = np.zeros((size, size, 3), np.float32)
    ctex = np.full((size, size), -1, np.int32)
    covtex = np.zeros((size, size), np.uint8)
    r_, c_ = tx[:, 1], tx[:, 0]
    wtex[r_, c_], ntex[r_, c_], ctex[r_, c_], covtex[r_, c_] = wt, nrm, cl, cov
    wtex, ntex = _fill_outside([wtex, ntex], inside)
    bases = [list(basis) for basis in svbrdf.bases]
    return Model(mesh, bases, np.ascontiguousarray(wtex), ctex, np.ascontiguousarray(ntex),
                 covtex, dict(svbrdf.rms if rms is None else rms),
                 {"software": f"lumitexel {__version__}", **(provenance or {})})  # fmt: skip


def face_model(mesh: Mesh, materials, face_labels, texture_size: int, provenance=None) -> Model:
    """A model whose clusters are given per face, one basis BRDF each, no normal detail.

    Used for ground-truth models of studio scenes (the studio's own materials) and as
    the simplest model of a mesh.  ``materials`` are Lafortune BRDFs; ``face_labels``
    (faces,) index them.
    """
    size = int(texture_size)
    face, _, tx = rasterize_atlas(mesh.face_uvs, size)
    labels = np.asarray(face_labels, dtype=np.int64)[face]
    c = len(materials)
    wt = np.zeros((size, size, c), np.float32)
    wt[tx[:, 1], tx[:, 0], labels] = 1.0
    inside = np.zeros((size, size), bool)
    inside[tx[:, 1], tx[:, 0]] = True
    ctex = np.full((size, size), -1, np.int32)
    ctex[tx[:, 1], tx[:, 0]] = labels
    cov = np.zeros((size, size), np.uint8)
    cov[tx[:, 1], tx[:, 0]] = COVERED
    ntex = np.zeros((size, size, 3), np.float32)
    ntex[..., 2] = 1.0
    (wt,) = _fill_outside([wt], inside)
    return Model(mesh, [[m] for m in materials], np.ascontiguousarray(wt), ctex, ntex, cov,
                 {}, {"software": f"lumitexel {__version__}", **(provenance or {})})  # fmt: skip
