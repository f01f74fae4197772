"""Geometry refinement: subdivision with the atlas, heights from normals, the pipeline."""

import numpy as np
import pytest

from lumitexel.errors import InputError
from lumitexel.geometry import Mesh
from lumitexel.refine import (
    coherence,
    displacement_heights,
    edge_targets,
    refine_mesh,
    subdivide,
    subdivision_levels,
    texel_spacing,
    vertex_targets,
    weld,
)


def grid_mesh(n=40, size=1.0):
    """A flat (n x n)-vertex grid on z = 0 over [0, size]^2, UVs = x, y / size."""
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    uv = v[:, :2][f] / size
    return Mesh(v, f, np.tile([0.0, 0.0, 1.0], (n * n, 1)), uv)


def test_subdivide_keeps_surface_and_atlas():
    rng = np.random.default_rng(0)
    m = grid_mesh(6)
    m = Mesh(m.vertices + rng.normal(0, 0.02, m.vertices.shape), m.faces, None, m.face_uvs)
    s = subdivide(m, 2)
    assert len(s.faces) == 16 * len(m.faces)
    tri = lambda mm: mm.vertices[mm.faces]  # noqa: E731
    area = lambda t: 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)  # noqa: E731
    np.testing.assert_allclose(area(tri(s)).sum(), area(tri(m)).sum(), rtol=1e-12)
    # every child face is the same affine map UV -> 3-D as its parent (children of face k
    # are k, k + m, k + 2m, k + 3m at each level): the corners' positions follow from
    # the parent's barycentric coordinates of the corners' UVs
    parent = np.arange(len(s.faces)) % len(m.faces)
    pt, puv = tri(m)[parent], m.face_uvs[parent]
    e1, e2 = puv[:, 1] - puv[:, 0], puv[:, 2] - puv[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    for k in range(3):
        d = s.face_uvs[:, k] - puv[:, 0]
        u = (d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]) / det
        w = (e1[:, 0] * d[:, 1] - e1[:, 1] * d[:, 0]) / det
        want = pt[:, 0] + u[:, None] * (pt[:, 1] - pt[:, 0]) + w[:, None] * (pt[:, 2] - pt[:, 0])
        np.testing.assert_allclose(s.vertices[s.faces[:, k]], want, atol=1e-12)
    # shared edge midpoints: V + E vertices per level (Euler: a closed-free grid)
    assert len(subdivide(m, 1).vertices) == len(m.vertices) + len(
        np.unique(np.sort(np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]],
                                          m.faces[:, [2, 0]]]), axis=1), axis=0))  # fmt: skip
    assert np.allclose(np.linalg.norm(s.vertex_normals, axis=1), 1.0)


def test_heights_recover_a_known_relief():
    """Target normals of z = a sin(k x) cos(k y) on a flat grid: the solved heights are the
    relief (its wavelength 0.25 is far below the cut-off, 5 x the diagonal)."""
    m = grid_mesh(121)
    x, y = m.vertices[:, 0], m.vertices[:, 1]
    a, k = 0.004, 2 * np.pi / 0.25
    hz = a * np.sin(k * x) * np.cos(k * y)
    gx = a * k * np.cos(k * x) * np.cos(k * y)
    gy = -a * k * np.sin(k * x) * np.sin(k * y)
    grad = np.stack([gx, gy], 1)
    t = np.concatenate([-grad, np.ones((len(x), 1))], axis=1)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    h, before, after = displacement_heights(m, t, wavelength=5.0)
    assert after < 0.05 * before
    # within 1.5 % of the amplitude (0.5 % measured): an edge's target is the mean of its
    # end normals, the trapezoid rule for the slope, off by about (k L)^2 / 12 = 0.5 % at
    # 26 edges per wavelength; the pull to the mesh takes ~0.2 % at this cut-off
    assert np.sqrt(np.mean((h - hz) ** 2)) < 0.015 * a
    assert abs(np.corrcoef(h, hz)[0, 1]) > 0.999
    # a cut-off shorter than the relief keeps the mesh: the heights shrink
    h_short, _, _ = displacement_heights(m, t, wavelength=0.02)
    assert np.abs(h_short).max() < 0.5 * np.abs(h).max()
    with pytest.raises(InputError, match="wavelength"):
        displacement_heights(m, t, wavelength=0.0)


def test_vertex_targets_from_texels():
    m = grid_mesh(5)
    size = 8
    grid = np.zeros((size, size, 3))
    n = np.array([0.1, 0.0, 1.0]) / np.linalg.norm([0.1, 0.0, 1.0])
    grid[:4, :] = n  # the rows of v < 0.5 have a fitted normal
    target, has = vertex_targets(m, grid, size)
    low = m.vertices[:, 1] < 0.49
    assert has[low].all() and not has[m.vertices[:, 1] > 0.51].any()
    np.testing.assert_allclose(target[low], np.tile(n, (low.sum(), 1)), atol=1e-12)
    np.testing.assert_allclose(target[~has], m.vertex_normals[~has])
    with pytest.raises(InputError, match="atlas"):
        vertex_targets(Mesh(m.vertices, m.faces), grid, size)


def test_edge_targets_read_every_texel_an_edge_crosses():
    """An edge's target is the mean of the normal map at points along it (every half
    texel or closer), computed here independently per edge; an edge over no fitted
    texel takes its ends' targets."""
    m = grid_mesh(5)  # edges of 0.25 (diagonals 0.35): 4-6 texels of a 16-texel map
    size = 16
    rng = np.random.default_rng(1)
    grid = rng.normal(0.0, 0.2, (size, size, 3)) + [0.0, 0.0, 1.0]
    grid /= np.linalg.norm(grid, axis=2, keepdims=True)
    grid[12:] = 0.0  # the rows of v >= 0.75: no fitted normal
    target, _ = vertex_targets(m, grid, size)
    e, t = edge_targets(m, grid, size, target)
    assert len(e) == 3 * 16 + 8  # 4 x 4 cells: 2 x 20 grid edges and 16 diagonals
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0)
    uv = m.vertices[:, :2]  # the grid's atlas: u = x, v = y
    span = np.linalg.norm(uv[e[:, 1]] - uv[e[:, 0]], axis=1) * size
    steps = int(np.ceil(2 * span.mean()))
    for (a, b), got in zip(e, t, strict=True):
        pts = uv[a] + np.linspace(0.0, 1.0, steps + 1)[:, None] * (uv[b] - uv[a])
        tx = np.clip(np.floor(pts * size).astype(int), 0, size - 1)
        acc = grid[tx[:, 1], tx[:, 0]].sum(axis=0)
        if np.linalg.norm(acc) < 1e-9:
            acc = target[a] + target[b]
        np.testing.assert_allclose(got, acc / np.linalg.norm(acc), atol=1e-12)
    # the edges on the top row (v = 1) cross only unfitted texels: their ends' targets,
    # the vertices' own normals there
    top = (uv[e[:, 0], 1] > 0.99) & (uv[e[:, 1], 1] > 0.99)
    assert top.sum() == 4
    np.testing.assert_allclose(t[top], np.tile([0.0, 0.0, 1.0], (4, 1)), atol=1e-12)


def test_coherence_of_smooth_relief_and_of_noise():
    """A wave d = (sin k x, 0, 0) over the texels: horizontal neighbours differ by
    2 cos(k (x + 1/2)) sin(k/2), vertical ones not at all, so rho = cos^2(k / 2) (as many
    pairs each way); independent noise gives 0 within its sampling error; texels without
    a deviation (NaN) are left out."""
    size = 200
    x = np.arange(size)[None, :].repeat(size, axis=0).astype(float)
    for k in (2 * np.pi / 40, 2 * np.pi / 8):
        d = np.zeros((size, size, 3))
        d[..., 0] = np.sin(k * x)
        rho, pairs = coherence(d)
        assert pairs == 2 * size * (size - 1)
        assert rho == pytest.approx(np.cos(k / 2) ** 2, abs=0.01)
    noise = np.random.default_rng(0).normal(size=(size, size, 3))
    rho, pairs = coherence(noise)
    # |a - b|^2 of unit 3-D Gaussians: mean 6, sd sqrt(24); rho's sd ~ sqrt(24) / (6 sqrt(P))
    assert abs(rho) < 5 * np.sqrt(24) / (6 * np.sqrt(pairs))
    holes = d.copy()
    holes[::3] = np.nan  # every third row missing: the vertical pairs across them go
    rho_h, pairs_h = coherence(holes)
    n_h, n_v = (size - 1) * 133, 66 * size  # 133 rows left, 66 pairs of adjacent rows
    assert pairs_h == n_h + n_v
    # E|d|^2 = 1/2 still; the horizontal pairs' mean 2 sin^2(k/2), now with fewer zeros
    want = 1.0 - n_h / (n_h + n_v) * 2.0 * np.sin(k / 2) ** 2
    assert rho_h == pytest.approx(want, abs=0.01)
    assert np.isnan(coherence(np.zeros((4, 4, 3)))[0])  # no deviation at all


def test_levels_and_spacing():
    m = grid_mesh(11)  # edges 0.1 (and diagonals 0.14)
    assert texel_spacing(m, 100) == pytest.approx(0.01)
    assert subdivision_levels(m, 0.01) == 2  # mean edge ~0.114 -> 0.028 <= 4 texels
    assert subdivision_levels(m, 0.005) == 3  # -> 0.014 <= 0.02
    assert subdivision_levels(m, 0.2) == 0
    assert subdivision_levels(m, 0.005, max_faces=len(m.faces) * 4) == 1


def test_refine_mesh_moves_a_sphere_towards_its_bumps():
    """A coarse sphere with the true normals of a bumpy one as texel targets: the refined
    mesh's radii approach the bumpy radii."""
    import trimesh

    from lumitexel.geometry import atlas_uvs
    from lumitexel.studio import bump_normals, bump_radius

    ico = trimesh.creation.icosphere(subdivisions=3)
    mesh = Mesh(ico.vertices, ico.faces)
    mesh.face_uvs = atlas_uvs(mesh)
    size = 256
    fine = subdivide(mesh, 2)
    # texel normals: the true normal at each texel's point of the (fine) scan
    from lumitexel.geometry import rasterize_atlas

    face, bary, tx = rasterize_atlas(fine.face_uvs, size)
    pts = fine.interpolate_points(face, bary)
    grid = np.zeros((size, size, 3))
    grid[tx[:, 1], tx[:, 0]] = bump_normals(pts)
    out, info = refine_mesh(mesh, grid, size, levels=2, wavelength=1.0)
    assert info["faces"] == len(fine.faces) and info["targets"] > 0.95
    d = out.vertices / np.linalg.norm(out.vertices, axis=1, keepdims=True)
    before = np.sqrt(np.mean((np.linalg.norm(fine.vertices, axis=1) - bump_radius(d)) ** 2))
    after = np.sqrt(np.mean((np.linalg.norm(out.vertices, axis=1) - bump_radius(d)) ** 2))
    assert after < 0.5 * before
    np.testing.assert_array_equal(out.face_uvs, fine.face_uvs)


def test_reconstruct_refines_the_scan_towards_the_true_surface(tmp_path):
    """``refine_rounds = 1`` on a small capture of the bumpy sphere (the scan: the smooth
    sphere): the refine stage runs before the resample stage, the model is built on its
    mesh (the same atlas, subdivided), and that mesh is nearer the true bumps than the
    scan."""
    from lumitexel.cli import main
    from lumitexel.files import read_json
    from lumitexel.geometry import read_obj
    from lumitexel.model import Model
    from lumitexel.pipeline import ReconstructConfig, plan, reconstruct
    from lumitexel.studio import bump_radius

    cap = tmp_path / "cap"
    assert main(["synth", "bumpy", "-o", str(cap), "--views", "12", "--resolution", "160",
                 "120", "--materials", "1", "--heldout", "0", "-q"]) == 0  # fmt: skip
    cfg = ReconstructConfig(materials=1, texture_size=128, report_views=0, heldout=False,
                            refine_rounds=1, refine_subdivisions=1, robust="off",
                            normal_iterations=1)  # fmt: skip
    assert plan(cap, cfg)[:2] == ["refine", "resample"]
    assert plan(cap, ReconstructConfig())[:2] == ["refine", "resample"]  # the default
    assert "refine" not in plan(cap, ReconstructConfig(refine_rounds=0))
    # pixel sampling has no atlas to displace: the scan is used, and the run says so
    assert "refine" not in plan(cap, ReconstructConfig(sampling="pixels"))
    lines = []
    reconstruct(cap, tmp_path / "w", cfg, progress=lines.append)
    assert any(m.startswith("refine: done") for m in lines)
    work = tmp_path / "w"
    # the bumps make the fitted normals' deviation coherent (measured 0.78)
    (info,) = read_json(work / "refine" / "rounds.json")["rounds"]
    assert info["displaced"] and info["coherence"] > 0.6 and info["pairs"] > 1000
    refined = read_obj(work / "refine" / "mesh.obj")
    scan = read_obj(work / "refine" / "round0" / "resample" / "lumitexels.atlas.obj")
    levels = int(round(np.log(len(refined.faces) / len(scan.faces)) / np.log(4)))
    assert levels >= 1 and len(refined.faces) == len(scan.faces) * 4**levels
    model = Model.load(work / "model")
    assert len(model.mesh.faces) == len(refined.faces)

    def radius_error(v):
        d = v / np.linalg.norm(v, axis=1, keepdims=True)
        return np.sqrt(np.mean((np.linalg.norm(v, axis=1) - bump_radius(d)) ** 2))

    # against the scan's error at the same (subdivided) vertices, where the first fit gave
    # them a target normal (lumitexels with >= refine_min_samples samples)
    from lumitexel.lumitexels import LumitexelSet
    from lumitexel.projection import SVBRDF

    fine = subdivide(scan, levels)
    lt = LumitexelSet.load(work / "refine" / "round0" / "resample" / "lumitexels.npz")
    sv = SVBRDF.load(work / "refine" / "round0" / "normals")
    grid = np.zeros((128, 128, 3))
    ok = np.diff(lt.offsets) >= 3
    tx = np.rint(lt.texel[ok]).astype(int)
    grid[tx[:, 1], tx[:, 0]] = sv.normals[ok]
    _, seen = vertex_targets(fine, grid, 128)
    assert seen.mean() > 0.2
    # measured 0.0046 against 0.0079 (0.58x)
    assert radius_error(refined.vertices[seen]) < 0.8 * radius_error(fine.vertices[seen])


def test_weld_merges_split_seams():
    m = grid_mesh(4)
    # split the vertices of the first two faces off (the same positions)
    v = np.concatenate([m.vertices, m.vertices[m.faces[:2].ravel()]])
    f = m.faces.copy()
    f[:2] = len(m.vertices) + np.arange(6).reshape(2, 3)
    split = Mesh(v, f, None, m.face_uvs)
    w = weld(split)
    assert len(w.vertices) == len(m.vertices)
    np.testing.assert_array_equal(w.vertices[w.faces], split.vertices[split.faces])
    np.testing.assert_array_equal(w.face_uvs, m.face_uvs)
