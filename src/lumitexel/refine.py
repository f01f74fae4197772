"""Geometry refinement: the fitted normal map integrated into a finer, displaced mesh.

A scanned mesh lacks the fine relief the normal map recovers (§9), and it lacks it in
the geometry as well as in the shading: a texel of the scan mesh is seen by every view
at the surface point *its* ray hits, which lies off the scan by the relief's height, so
each view samples a slightly different point of the real surface (parallax), and a
re-rendering puts highlights and silhouettes where the scan is, not where the surface
is.  This module turns the fitted normals back into geometry: the mesh is subdivided
(:func:`subdivide`, keeping its texture atlas, so the texel grid stays the same) and
every vertex is moved along its normal by the height that makes the displaced edges
orthogonal to the fitted normals (:func:`displacement_heights`), a sparse linear least
squares problem.  Resampling on the refined mesh then takes each texel's samples where
the views really see it, and the normal fit on those samples is free of most of the
parallax.  :func:`lumitexel.reconstruct` does this with ``refine_rounds`` (docs/refine.md).

The heights solve, for the unique edges ``(i, j)`` of the subdivided mesh with vertex
positions ``p``, displacement directions ``n`` (the mesh's vertex normals) and a target
normal ``t_ij`` per edge (the mean of the fitted normals along the edge in the atlas,
:func:`edge_targets`)::

    min_h  sum_ij ((p_j + h_j n_j - p_i - h_i n_i) . t_ij)^2  +  alpha sum_i h_i^2

The first term is zero when every displaced edge lies in the tangent plane of its
target normal.  It fixes the heights up to their slowest modes; ``alpha`` keeps those
at the scan: a height pattern of wavelength ``lambda`` costs about
``3 (2 pi L / lambda)^2`` per vertex in the first term (``L`` the mean edge length, three
edges per vertex), so ``alpha = 3 (2 pi L / lambda_c)^2`` leaves relief shorter than
``lambda_c`` to the normals and longer to the scanner (``wavelength``, relative to the
mesh's bounding-box diagonal).  Vertices whose texels have no fitted normal take their
own normal as target: the surface keeps its orientation there.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import cg, spsolve

from .errors import InputError
from .geometry import Mesh, scatter_add, uv_areas

__all__ = ["weld", "subdivide", "subdivision_levels", "texel_spacing", "vertex_targets",
           "edge_targets", "coherence", "displacement_heights", "refine_mesh"]  # fmt: skip

#: Most faces a refined mesh may have.
MAX_FACES = 4_000_000
#: Automatic subdivision stops once the mean edge is at most this many texels long.  The
#: relief shorter than a few texels has little height, so it costs little parallax, and
#: the normal map keeps it; the edges' targets read every texel along them
#: (:func:`edge_targets`).  With those, 4 texels (the demo and the studio bust: 2
#: subdivisions) gave the held-out error of 2 texels (3 subdivisions, 4x the faces) at
#: 2/3 of the extra time (docs/refine.md).
EDGE_TEXELS = 4.0
#: A round displaces the mesh only where the fitted normals' deviation from it is at least
#: this coherent between neighbouring texels (:func:`coherence`): below, more than half
#: its variance is texel-to-texel noise, which the heights would integrate (an exact
#: scan with 2.3 samples per texel: 0.07, its held-out error 10.5 -> 16.0 % when
#: displaced; the demo 0.94, the bust 0.93, the pipeline test's bumpy sphere 0.78).
MIN_COHERENCE = 0.5
#: Fewest adjacent texel pairs :func:`coherence` decides on (fewer: not displaced).
MIN_COHERENCE_PAIRS = 100
#: Most points per edge :func:`edge_targets` reads the normal map at, ends included - 1.
MAX_EDGE_STEPS = 16
#: Relative residual and iteration cap of the height solve's conjugate gradients.
CG_RTOL = 1e-10
CG_MAXITER = 20_000


def _edges(faces):
    """Unique undirected edges (e, 2) and, per face, the index of its edges 01, 12, 20."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    # one int64 key per edge, ordered as the rows (a, b) are: np.unique(e, axis=0)'s
    # edges and inverse, at a fifth of its time
    n = int(e.max()) + 1
    key, inv = np.unique(e[:, 0] * n + e[:, 1], return_inverse=True)
    ue = np.stack([key // n, key % n], axis=1)
    return ue, inv.ravel().reshape(3, -1).T


def weld(mesh: Mesh) -> Mesh:
    """The mesh with vertices at equal positions merged (a mesh read with its UV seams
    split, as trimesh reads an OBJ), normals the normalized mean, UVs kept per corner."""
    uniq, inv = np.unique(mesh.vertices, axis=0, return_inverse=True)
    inv = inv.ravel()
    if len(uniq) == len(mesh.vertices):
        return mesh
    n = scatter_add(inv, mesh.vertex_normals, len(uniq))
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(norm > 0, norm, 1.0)
    out = Mesh(uniq, inv[mesh.faces], n, mesh.face_uvs)
    out.path = mesh.path
    return out


def subdivide(mesh: Mesh, levels: int = 1) -> Mesh:
    """Midpoint subdivision: every triangle into four, ``levels`` times.

    Parameters
    ----------
    mesh : Mesh
        With or without ``face_uvs``.
    levels : int
        Subdivisions (0 returns a copy).

    Returns
    -------
    Mesh
        New vertices at the edge midpoints (shared by the two faces of an edge), vertex
        normals the normalized mean of the edge's end normals, per-corner UVs the
        midpoints of the face's corner UVs: the surface, its shading and its texture
        atlas are those of the input (a texel maps to the same surface point).
    """
    v, f, n = mesh.vertices, mesh.faces, mesh.vertex_normals
    uv = mesh.face_uvs
    for _ in range(int(levels)):
        ue, fe = _edges(f)
        mid = len(v) + fe
        nm = n[ue[:, 0]] + n[ue[:, 1]]
        norm = np.linalg.norm(nm, axis=1, keepdims=True)
        nm = np.where(norm > 0, nm / np.where(norm > 0, norm, 1.0), n[ue[:, 0]])
        v = np.concatenate([v, 0.5 * (v[ue[:, 0]] + v[ue[:, 1]])])
        n = np.concatenate([n, nm])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = mid[:, 0], mid[:, 1], mid[:, 2]
        f = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                            np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)])  # fmt: skip
        if uv is not None:
            u0, u1, u2 = uv[:, 0], uv[:, 1], uv[:, 2]
            u01, u12, u20 = 0.5 * (u0 + u1), 0.5 * (u1 + u2), 0.5 * (u2 + u0)
            quads = ([u0, u01, u20], [u01, u1, u12], [u20, u12, u2], [u01, u12, u20])
            uv = np.concatenate([np.stack(q, 1) for q in quads])
    out = Mesh(v, f, n, uv)
    out.path = mesh.path
    return out


def texel_spacing(mesh: Mesh, size: int) -> float:
    """Side of a texel on the surface: ``sqrt(surface area / (atlas area size^2))`` (the
    mean over the atlas; ``mesh.face_uvs`` required)."""
    if mesh.face_uvs is None:
        raise InputError("refine: the mesh has no texture atlas (face_uvs)")
    area, uv_area = mesh.face_areas().sum(), uv_areas(mesh.face_uvs).sum()
    return float(math.sqrt(area / max(uv_area * size * size, 1e-300)))


def subdivision_levels(mesh: Mesh, spacing: float, max_faces: int = MAX_FACES) -> int:
    """Subdivisions that bring the mean edge to at most :data:`EDGE_TEXELS` times
    ``spacing`` (the texel footprint on the surface), without exceeding ``max_faces``."""
    e, _ = _edges(mesh.faces)
    mean = float(np.mean(np.linalg.norm(mesh.vertices[e[:, 1]] - mesh.vertices[e[:, 0]], axis=1)))
    if not (spacing > 0 and math.isfinite(spacing)) or mean <= EDGE_TEXELS * spacing:
        return 0
    levels = int(math.ceil(math.log2(mean / (EDGE_TEXELS * spacing))))
    while levels > 0 and len(mesh.faces) * 4**levels > max_faces:
        levels -= 1
    return levels


def vertex_targets(mesh: Mesh, texel_normal, size: int):
    """Per-vertex target normals from a texel grid of fitted normals.

    Parameters
    ----------
    mesh : Mesh
        With ``face_uvs`` (the atlas the grid belongs to).
    texel_normal : (size, size, 3) float
        World normal per texel (row, column); rows of zeros: no fitted normal.
    size : int

    Returns
    -------
    target : (n, 3) float64
        The mean of the normals at the vertex's corners (each corner's texel), unit;
        a vertex without any: its own normal.
    has : (n,) bool
        Whether the vertex has a fitted target.
    """
    if mesh.face_uvs is None:
        raise InputError("refine: the mesh has no texture atlas (face_uvs)")
    tx = np.clip(np.floor(mesh.face_uvs * size).astype(np.int64), 0, size - 1)
    g = np.asarray(texel_normal, dtype=np.float64)[tx[..., 1], tx[..., 0]]  # (m, 3, 3)
    # corner 0 of every face first, as the loop over corners added them
    acc = scatter_add(mesh.faces.T.ravel(), g.transpose(1, 0, 2).reshape(-1, 3), len(mesh.vertices))
    norm = np.linalg.norm(acc, axis=1)
    has = norm > 1e-9
    target = np.where(has[:, None], acc / np.where(has, norm, 1.0)[:, None], mesh.vertex_normals)
    return target, has


def edge_targets(mesh: Mesh, texel_normal, size: int, target):
    """Per-edge target normals: the mean of the fitted normals at points along each edge
    of the atlas (its ends and between, every half texel or closer), so that every
    texel an edge crosses counts, not only those at its ends.

    Parameters
    ----------
    mesh : Mesh
        With ``face_uvs``.
    texel_normal : (size, size, 3) float
        World normal per texel; zero rows where none was fitted.
    size : int
    target : (n, 3) float
        :func:`vertex_targets` of the mesh: an edge crossing no fitted texel takes the
        sum of its ends' targets.

    Returns
    -------
    edges : (e, 2) int
        The unique edges (:func:`displacement_heights`' order).
    t : (e, 3) float64
        Unit target normal per edge.
    """
    if mesh.face_uvs is None:
        raise InputError("refine: the mesh has no texture atlas (face_uvs)")
    e, fe = _edges(mesh.faces)
    m = len(mesh.faces)
    # each edge's atlas segment, from one face that has it (the last one written)
    face = np.empty(len(e), dtype=np.int64)
    corner = np.empty(len(e), dtype=np.int64)
    for k in range(3):
        face[fe[:, k]] = np.arange(m)
        corner[fe[:, k]] = k
    uv0 = mesh.face_uvs[face, corner]
    uv1 = mesh.face_uvs[face, (corner + 1) % 3]
    span = np.linalg.norm(uv1 - uv0, axis=1) * size  # texels
    steps = int(min(max(math.ceil(2.0 * float(np.mean(span))), 1), MAX_EDGE_STEPS))
    grid = np.asarray(texel_normal, dtype=np.float64)
    acc = np.zeros((len(e), 3))
    for q in range(steps + 1):
        uv = uv0 + (q / steps) * (uv1 - uv0)
        tx = np.clip(np.floor(uv * size).astype(np.int64), 0, size - 1)
        acc += grid[tx[:, 1], tx[:, 0]]
    norm = np.linalg.norm(acc, axis=1)
    ends = target[e[:, 0]] + target[e[:, 1]]
    t = np.where((norm > 1e-9)[:, None], acc, ends)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    return e, t


def coherence(deviation) -> tuple[float, int]:
    """How much of a texel field of normal deviations is coherent between neighbours.

    ``rho = 1 - E|d_a - d_b|^2 / (2 E|d|^2)`` over the pairs ``(a, b)`` of horizontally
    and vertically adjacent texels that both have a deviation ``d`` (the fitted normal
    minus the mesh normal), ``E|d|^2`` over all texels that have one: the lag-1
    autocorrelation of the field.  Relief the scan lacks is smooth over a few texels
    (``rho`` near 1: the demo 0.94, the studio bust 0.93); independent noise per texel
    gives ``rho`` near 0 (an exact scan with 2.3 samples per texel: 0.07).

    Parameters
    ----------
    deviation : (size, size, 3) float
        NaN where a texel has no fitted normal.

    Returns
    -------
    rho : float
        NaN where there are no adjacent pairs or no deviation at all.
    pairs : int
        The adjacent pairs it was measured on.
    """
    d = np.asarray(deviation, dtype=np.float64)
    have = np.isfinite(d).all(axis=2)
    sq, n_pairs = 0.0, 0
    for a, b, ha, hb in ((d[:, :-1], d[:, 1:], have[:, :-1], have[:, 1:]),
                         (d[:-1], d[1:], have[:-1], have[1:])):  # fmt: skip
        both = ha & hb
        diff = a[both] - b[both]
        sq += float(np.einsum("ij,ij->", diff, diff))
        n_pairs += int(both.sum())
    dd = d[have]
    energy = float(np.einsum("ij,ij->", dd, dd)) / max(len(dd), 1)
    if n_pairs == 0 or energy <= 0.0:
        return float("nan"), n_pairs
    return 1.0 - (sq / n_pairs) / (2.0 * energy), n_pairs


def displacement_heights(mesh: Mesh, target, wavelength: float = 1.0, edge_target=None):
    """Heights ``h`` (n,) along the vertex normals that make the displaced edges
    orthogonal to ``target`` (module docstring), with the relief longer than
    ``wavelength`` times the bounding-box diagonal kept at the mesh.

    ``edge_target``: :func:`edge_targets`' ``(edges, t)``, unit normals per unique edge
    in place of the normalized sum of the ends' ``target`` (its edges are used as they
    are: the same :func:`_edges` of ``mesh``).

    Returns ``h`` and the RMS edge residual before and after (length units)."""
    if not (wavelength > 0 and math.isfinite(wavelength)):
        raise InputError(f"refine: wavelength must be > 0, got {wavelength}")
    v, n = mesh.vertices, mesh.vertex_normals
    if edge_target is None:
        e, _ = _edges(mesh.faces)
        t = target[e[:, 0]] + target[e[:, 1]]
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    else:
        e, t = edge_target
        t = np.asarray(t, dtype=np.float64)
    i, j = e[:, 0], e[:, 1]
    rhs = -np.einsum("ij,ij->i", v[j] - v[i], t)
    ne = len(e)
    rows = np.concatenate([np.arange(ne), np.arange(ne)])
    cols = np.concatenate([j, i])
    vals = np.concatenate([np.einsum("ij,ij->i", n[j], t), -np.einsum("ij,ij->i", n[i], t)])
    a = sp.csr_matrix((vals, (rows, cols)), shape=(ne, len(v)))
    length = float(np.mean(np.linalg.norm(v[j] - v[i], axis=1)))
    lam_c = wavelength * mesh.scale
    alpha = 3.0 * (2.0 * math.pi * length / lam_c) ** 2
    m = (a.T @ a + alpha * sp.identity(len(v), format="csr")).tocsr()
    b = a.T @ rhs
    # conjugate gradients with a Jacobi preconditioner (SPD; the demo's 164 k vertices:
    # ~700 iterations, 1.5 s, within 4e-9 of SuperLU's 7.3 s solve); SuperLU if it stalls
    h, info = cg(m, b, rtol=CG_RTOL, maxiter=CG_MAXITER, M=sp.diags(1.0 / m.diagonal()))
    if info != 0:
        h = spsolve(m.tocsc(), b)
    h = np.asarray(h, dtype=np.float64)
    if not np.all(np.isfinite(h)):
        raise InputError("refine: the height solve did not give finite heights")
    before = float(np.sqrt(np.mean(rhs**2)))
    after = float(np.sqrt(np.mean((a @ h - rhs) ** 2)))
    return h, before, after


def refine_mesh(mesh: Mesh, texel_normal, size: int, *, levels: int = 0,
                wavelength: float = 1.0) -> tuple[Mesh, dict]:  # fmt: skip
    """The mesh subdivided ``levels`` times and displaced to the fitted normals.

    Parameters
    ----------
    mesh : Mesh
        With the texture atlas the normals are on (``face_uvs``).
    texel_normal : (size, size, 3) float
        World normal per texel; zero rows where none was fitted.
    size : int
    levels : int
    wavelength : float
        Relief longer than this (times the bounding-box diagonal) stays with the mesh.

    Returns
    -------
    Mesh
        Displaced vertices (those at one position merged first: :func:`weld`), their
        area-weighted vertex normals, the same atlas.
    dict
        ``levels``, ``vertices``, ``faces``, ``targets`` (share of vertices with a fitted
        normal), ``height_rms`` / ``height_max`` (length units) and the RMS edge residual
        ``residual_before`` / ``residual_after``.
    """
    fine = subdivide(weld(mesh), levels)
    target, has = vertex_targets(fine, texel_normal, size)
    h, before, after = displacement_heights(
        fine, target, wavelength, edge_targets(fine, texel_normal, size, target)
    )
    v = fine.vertices + h[:, None] * fine.vertex_normals
    out = Mesh(v, fine.faces, None, fine.face_uvs)  # area-weighted normals of the new shape
    info = {"levels": int(levels), "vertices": len(v), "faces": len(fine.faces),
            "targets": float(has.mean()), "height_rms": float(np.sqrt(np.mean(h**2))),
            "height_max": float(np.abs(h).max()), "residual_before": before,
            "residual_after": after}  # fmt: skip
    return out, info
