"""Single-view depth from normals: a height field, its mesh, and cast shadows (§5).

Photometric-stereo data (one orthographic view, lumitexel ``texel`` = pixel
``(column, row)``) has no mesh, so the shadow rays of §5 cannot be cast.  Integrating
the current normals into a depth map gives one:

- :func:`integrate_normals`: least-squares (Poisson) integration of the normals'
  gradients over the mask (Horn and Brooks; the discrete form of Simchony, Chellappa
  and Shao 1990 on an arbitrary mask).  In the OpenCV camera frame (x right, y down,
  z forward) a surface ``z(x, y)`` seen by an orthographic camera has normal
  ``n ~ (z_x, z_y, -1)``, so ``z_x = n_x / -n_z`` and ``z_y = n_y / -n_z`` (slopes
  clipped at ``max_slope``).  Every pair of 4-neighbours in the mask gives one equation
  ``z_j - z_i = h (p_i + p_j) / 2`` (``h`` the grid spacing); a weak pull
  ``gauge * z = 0`` fixes each connected part's constant.  Solved by
  ``scipy.sparse.linalg.lsqr``.
- :func:`height_field_mesh`: the depth map as triangles between neighbouring pixel
  centres (pixel units, the lumitexels' ``position`` frame with ``z`` = depth).
- :func:`cast_shadows`: per sample, whether the ray from its pixel's surface point to
  its (distant) light hits the height field (Embree, :class:`lumitexel.geometry.Raycaster`).

The grid is that of the lumitexels' texels: with every k-th pixel (a subsampled set)
the spacing is ``k`` pixels.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.linalg import lsqr

from .errors import InputError
from .geometry import Mesh, Raycaster
from .lumitexels import LumitexelSet

__all__ = ["cast_shadows", "height_field_mesh", "integrate_normals", "texel_grid"]


def texel_grid(lumitexels: LumitexelSet):
    """The lumitexels' pixels as a grid: ``(ix, iy, spacing, origin)`` with grid indices
    ``ix = (column - c0) / spacing`` (ints), ``spacing`` the gcd of the pixel offsets."""
    if lumitexels.texel is None:
        raise InputError("depth: the lumitexel set has no texels (pixel coordinates)")
    cols = np.rint(lumitexels.texel[:, 0]).astype(np.int64)
    rows = np.rint(lumitexels.texel[:, 1]).astype(np.int64)
    c0, r0 = int(cols.min()), int(rows.min())
    g = int(np.gcd.reduce(np.concatenate([cols - c0, rows - r0, [0]])))
    g = max(g, 1)
    return (cols - c0) // g, (rows - r0) // g, g, (c0, r0)


def integrate_normals(mask, normals, spacing: float = 1.0, max_slope: float = 10.0,
                      gauge: float = 1e-4) -> np.ndarray:  # fmt: skip
    """Least-squares depth of a normal map over a mask (module docstring).

    Parameters
    ----------
    mask : (H, W) bool
    normals : (H, W, 3) float
        Unit normals facing the camera (``n_z < 0``), OpenCV frame.
    spacing : float
        Grid spacing (pixels) between neighbouring mask cells.
    max_slope : float
        Largest ``|z_x|``, ``|z_y|`` (10: 84 degrees from the view).
    gauge : float
        Weight of ``z = 0`` per cell (fixes the constants).

    Returns
    -------
    depth : (H, W) float64
        In pixel units, NaN outside the mask.
    """
    mask = np.asarray(mask, dtype=bool)
    n = np.asarray(normals, dtype=np.float64)
    if n.shape != (*mask.shape, 3):
        raise InputError(f"normals has shape {n.shape}, expected {(*mask.shape, 3)}")
    nz = np.minimum(n[..., 2], -1e-6)
    p = np.clip(n[..., 0] / -nz, -max_slope, max_slope)
    q = np.clip(n[..., 1] / -nz, -max_slope, max_slope)
    index = np.full(mask.shape, -1, dtype=np.int64)
    rr, cc = np.nonzero(mask)
    k = rr.size
    if k == 0:
        raise InputError("integrate_normals: empty mask")
    index[rr, cc] = np.arange(k)
    rows, cols, vals, rhs = [], [], [], []
    eq = 0
    for dr, dc, grad in ((0, 1, p), (1, 0, q)):
        a = mask[: mask.shape[0] - dr, : mask.shape[1] - dc]
        b = mask[dr:, dc:]
        both = a & b
        r1, c1 = np.nonzero(both)
        i, j = index[r1, c1], index[r1 + dr, c1 + dc]
        m = i.size
        e = np.arange(eq, eq + m)
        rows += [e, e]
        cols += [j, i]
        vals += [np.ones(m), -np.ones(m)]
        rhs.append(spacing * 0.5 * (grad[r1, c1] + grad[r1 + dr, c1 + dc]))
        eq += m
    e = np.arange(eq, eq + k)
    rows.append(e)
    cols.append(np.arange(k))
    vals.append(np.full(k, gauge))
    rhs.append(np.zeros(k))
    eq += k
    a = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(eq, k)).tocsr()  # fmt: skip
    z = lsqr(a, np.concatenate(rhs), atol=1e-12, btol=1e-12, iter_lim=20 * k)[0]
    depth = np.full(mask.shape, np.nan)
    depth[rr, cc] = z
    return depth


def height_field_mesh(depth, spacing: float = 1.0, origin=(0.0, 0.0)) -> Mesh:
    """Triangles between neighbouring finite cells of a depth map: two per 2x2 block of
    cells, one per block with three.  Vertex ``(origin_x + spacing ix, origin_y +
    spacing iy, depth)``."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d)
    h, w = d.shape
    index = np.full((h, w), -1, dtype=np.int64)
    rr, cc = np.nonzero(ok)
    index[rr, cc] = np.arange(rr.size)
    verts = np.stack([origin[0] + spacing * cc, origin[1] + spacing * rr, d[rr, cc]], 1)
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, e = index[1:, 1:], index[1:, :-1]  # a b / e c
    faces = []
    for tri in ((a, e, c), (a, c, b)):  # both halves of full blocks
        sel = (a >= 0) & (b >= 0) & (c >= 0) & (e >= 0)
        faces.append(np.stack([t[sel] for t in tri], 1))
    for tri, miss in (((a, e, b), c), ((a, c, b), e), ((a, e, c), b), ((e, c, b), a)):
        sel = (miss < 0) & np.logical_and.reduce([t >= 0 for t in tri])
        faces.append(np.stack([t[sel] for t in tri], 1))
    faces = np.concatenate(faces)
    if faces.size == 0:
        raise InputError("height_field_mesh: no 2x2 block of cells to triangulate")
    return Mesh(verts, faces)


def cast_shadows(lumitexels: LumitexelSet, normals=None, max_slope: float = 10.0,
                 start: float = 1.5) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Samples whose light the height field of ``normals`` blocks.

    Parameters
    ----------
    lumitexels : LumitexelSet
        Single-view photometric-stereo set (``texel`` = pixel).
    normals : (n, 3) float, optional
        Per lumitexel (default: the set's).
    max_slope : float
        See :func:`integrate_normals`.
    start : float
        Rays start this many grid spacings towards the light (past the pixel's own
        triangles).

    Returns
    -------
    shadowed : (S,) bool
    depth : (n,) float64
        The integrated depth of each lumitexel (pixel units).
    """
    lt = lumitexels
    nrm = lt.normal if normals is None else np.asarray(normals, dtype=np.float64)
    ix, iy, g, (c0, r0) = texel_grid(lt)
    h, w = int(iy.max()) + 1, int(ix.max()) + 1
    mask = np.zeros((h, w), dtype=bool)
    mask[iy, ix] = True
    grid_n = np.zeros((h, w, 3))
    grid_n[..., 2] = -1.0
    grid_n[iy, ix] = nrm
    depth = integrate_normals(mask, grid_n, spacing=g, max_slope=max_slope)
    z = depth[iy, ix]
    mesh = height_field_mesh(depth, spacing=g, origin=(c0, r0))
    rc = Raycaster(mesh)
    owner = lt.sample_lumitexel()
    pts = np.stack([c0 + g * ix, r0 + g * iy, z], 1).astype(np.float64)[owner]
    d = lt.light.astype(np.float64)
    shadowed = rc.occluded(pts + start * g * d, d, np.full(lt.n_samples, math.inf))
    return shadowed, z
