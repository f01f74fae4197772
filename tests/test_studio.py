import math

import numpy as np
import pytest
import trimesh

from lumitexel import Lafortune
from lumitexel.capture import load_capture
from lumitexel.geometry import Mesh
from lumitexel.resample import resample
from lumitexel.studio import StudioScene, builtin_scene, studio_capture


def _sphere_scene(brdf, sub=5):
    tm = trimesh.creation.icosphere(subdivisions=sub)
    return StudioScene(Mesh(tm.vertices, tm.faces, tm.vertices), [brdf],
                       np.zeros(len(tm.faces), dtype=np.int64))  # fmt: skip


def _analytic_pixels(cap, view, pixels):
    """Ray-sphere intersection for pixels (independent of Embree and the mesh)."""
    cam = cap.cameras[view.camera]
    r, t = view.world_to_camera[:3, :3], view.world_to_camera[:3, 3]
    centre = -r.T @ t
    d_cam = np.stack([(pixels[:, 0] - cam.cx) / cam.fx, (pixels[:, 1] - cam.cy) / cam.fy,
                      np.ones(len(pixels))], axis=1)  # fmt: skip
    d = d_cam @ r
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = d @ centre
    disc = b**2 - (centre @ centre - 1.0)
    s = -b - np.sqrt(disc)
    p = centre + s[:, None] * d
    return p, p / np.linalg.norm(p, axis=1, keepdims=True), -d


def _pixel_geometry(cap, view, count):
    """Image values at ``count`` object pixels, with analytic point, normal, light, view."""
    img = cap.read_image(view)
    ys, xs = np.nonzero(img.max(axis=2) > 0)
    pick = np.linspace(0, len(ys) - 1, count).astype(int)
    pix = np.stack([xs[pick], ys[pick]], axis=1).astype(float)
    p, n, v = _analytic_pixels(cap, view, pix)
    to_l = view.light.position - p
    d = np.linalg.norm(to_l, axis=1)
    return img[ys[pick], xs[pick]], n, to_l / d[:, None], v, d


def test_lambertian_energy_and_independent_pixels(tmp_path):
    albedo = np.array([0.8, 0.5, 0.3])
    white = Lafortune(albedo / math.pi, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    cap = studio_capture(tmp_path / "lam", _sphere_scene(white), n_views=2)
    view = cap.views[0]
    got, n, u, _, d = _pixel_geometry(cap, view, 40)
    cos = np.clip(np.einsum("ij,ij->i", u, n), 0, None)
    expected = albedo / math.pi * view.light.intensity * (cos / d**2)[:, None]
    lit = cos > 0.2  # away from the terminator, where facets matter most
    # level-5 icosphere facets (~1.2 deg) vs the analytic sphere: 2 % in shading
    np.testing.assert_allclose(got[lit], expected[lit], rtol=0.02)
    assert np.median(np.abs(got[lit] / expected[lit] - 1)) < 0.003


def test_glossy_pixels_match_an_independent_evaluation(tmp_path):
    brdf = Lafortune.modified_phong([0.2, 0.3, 0.1], [15.0])
    cap = studio_capture(tmp_path / "g", _sphere_scene(brdf), n_views=2)
    view = cap.views[1]
    got, n, u, v, d = _pixel_geometry(cap, view, 60)
    uz, vz = np.einsum("ij,ij->i", u, n), np.einsum("ij,ij->i", v, n)
    mirror = 2 * vz[:, None] * n - v  # modified Phong: (N+2)/2pi cos^N(u, mirror(v))
    cosa = np.clip(np.einsum("ij,ij->i", u, mirror), 0, None)
    f = brdf.rho_d + ((15.0 + 2) / (2 * math.pi) * cosa**15.0)[:, None]
    expected = f * (np.clip(uz, 0, None) / d**2)[:, None] * view.light.intensity
    ok = (uz > 0.2) & (vz > 0.2)
    np.testing.assert_allclose(got[ok], expected[ok], rtol=0.03)


def test_deterministic_noise_heldout_and_distortion(tmp_path):
    scene = builtin_scene("sphere", 2)
    a = studio_capture(tmp_path / "a", scene, n_views=2, noise=0.05, seed=3)
    b = studio_capture(tmp_path / "b", scene, n_views=2, noise=0.05, seed=3)
    c = studio_capture(tmp_path / "c", scene, n_views=2, noise=0.05, seed=4)
    ia, ib, ic = (x.read_image(x.views[0]) for x in (a, b, c))
    np.testing.assert_array_equal(ia, ib)
    assert not np.array_equal(ia, ic)
    # held-out views and a distorted camera: resampling still lines up exactly
    d = studio_capture(tmp_path / "d", scene, n_views=4, heldout=2, distortion=(-0.08, 0.01))
    held = load_capture(tmp_path / "d" / "truth" / "heldout.json")
    assert len(held.views) == 2 and held.read_image(held.views[0]).max() > 0
    assert d.cameras["cam0"].k1 == -0.08
    lt, _ = resample(d, sampling="pixels")
    owner = lt.sample_lumitexel()
    best = lt.image == lt.origin[owner, 0]
    pos = lt.position[owner]
    # generating-pixel samples reproduce the image value exactly (up to float32)
    for j, view in enumerate(d.views):
        img = d.read_image(view)
        sel = best & (lt.image == j)
        o = lt.origin[owner[sel]]
        dist2 = np.sum((np.asarray(view.light.position) - pos[sel]) ** 2, axis=1)
        expect = img[o[:, 2], o[:, 1]] * dist2[:, None] / np.asarray(view.light.intensity)
        np.testing.assert_allclose(lt.reflectance[sel], expect, rtol=2e-5, atol=1e-7)


def test_bumpy_scan_normals_are_recovered(tmp_path):
    from lumitexel.clustering import cluster
    from lumitexel.normals import fit_normals
    from lumitexel.projection import project
    from lumitexel.studio import bump_normals

    scene = builtin_scene("bumpy", 1)
    # bump normals: analytic vs the rendered mesh's (area-weighted vertex normals)
    d = scene.mesh.vertices / np.linalg.norm(scene.mesh.vertices, axis=1, keepdims=True)
    dev = np.degrees(
        np.arccos(np.clip(np.sum(bump_normals(d) * scene.mesh.vertex_normals, 1), -1, 1))
    )
    assert np.median(dev) < 0.3
    cap = studio_capture(tmp_path, scene, n_views=16, width=120, height=90, focal=140.0)
    assert len(load_mesh_faces(cap)) < len(scene.mesh.faces)  # the scan is coarser
    lt, _ = resample(cap, texture_size=128)
    true = bump_normals(lt.position)

    def err(n):
        n = np.asarray(n, float) / np.linalg.norm(n, axis=1, keepdims=True)
        return np.degrees(np.arccos(np.clip(np.sum(n * true, 1), -1, 1)))[lt.counts >= 3].mean()

    out = fit_normals(lt, project(lt, cluster(lt, 1), basis_size=2, pfa=False), iterations=1,
                      cluster_normals="mesh")  # fmt: skip
    assert err(out.normals) < 0.6 * err(lt.normal)


def load_mesh_faces(cap):
    from lumitexel.geometry import load_mesh

    return load_mesh(cap.mesh).faces


def test_fitting_under_model_mismatch(tmp_path):
    from lumitexel.brdf import GGX
    from lumitexel.clustering import cluster

    scene = builtin_scene("sphere", 2, ggx=True)
    assert isinstance(scene.materials[1], GGX)
    cap = studio_capture(tmp_path, scene, n_views=12, width=96, height=72)
    lt, _ = resample(cap, texture_size=128)
    c = cluster(lt, 2)
    owner = lt.sample_lumitexel()
    pos = lt.position[owner]
    phi = np.arctan2(pos[:, 1], pos[:, 0]) + np.pi
    true_mat = (phi >= np.pi).astype(int)  # sector layout of builtin_scene with 2 materials
    for m, bound in ((0, 0.03), (1, 0.25)):  # exact model vs GGX fitted by a Lafortune lobe
        sel = true_mat == m
        lab = np.bincount(c.labels[owner[sel]]).argmax()
        pred = c.brdfs[lab].predict(lt.light[sel], lt.view[sel], lt.normal[owner[sel]])
        obs = lt.reflectance[sel].astype(float)
        rel = np.sqrt(np.mean((pred - obs) ** 2)) / np.sqrt(np.mean(obs**2))
        assert rel < bound, (m, rel)


# ------------------------------------------------------------ materials, bust, raw
def test_transitions_and_dust_blend_materials_smoothly():
    from lumitexel.studio import builtin_scene

    scene = builtin_scene("sphere", 3, transition=0.2, dust=0.7, seed=1)
    phi = np.linspace(-np.pi, np.pi, 2001)[:-1]
    pts = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    faces = np.zeros(phi.size, dtype=np.int64)
    w = scene.material_weights(pts, faces)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(w >= 0) and w[:, -1].max() > 0.05 and w[:, -1].max() <= 0.9
    # continuous around the equator: no jump larger than a step of the smoothstep
    assert np.abs(np.diff(w, axis=0)).max() < 0.05
    # at a sector centre away from dust: one material only
    plain = builtin_scene("sphere", 3, transition=0.2)
    wc = plain.material_weights(pts, faces)
    assert np.mean(wc.max(axis=1) == 1.0) > 0.7 and wc[:, -1].max() == 0


def test_bust_is_closed_outward_and_concave_at_the_neck():
    import trimesh

    from lumitexel.studio import bust_mesh

    mesh, scan = bust_mesh(96, 64), bust_mesh(48, 32, detail=False)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and tm.volume > 0
    assert len(scan.faces) < len(mesh.faces) / 3
    r = np.linalg.norm(mesh.vertices[:, :2], axis=1)
    z = mesh.vertices[:, 2]
    neck = r[(z > -0.05) & (z < 0.1)].max()
    assert neck < 0.5 * r[(z > 0.45) & (z < 0.7)].max() and neck < 0.5 * r[z < -0.4].max()


def test_truth_surface_has_per_vertex_brdfs(tmp_path):
    from lumitexel.studio import builtin_scene, write_truth

    scene = builtin_scene("sphere", 2, drift=0.2, dust=0.5)
    truth = write_truth(tmp_path, scene)
    with np.load(truth / "surface.npz") as s:
        v, w, p = s["vertices"], s["material_weights"], s["params"]
        assert w.shape == (len(v), 3) and p.shape == (len(v), 2, 3, 4)
        np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(p[:, 1], scene.point_params(v, 1))
        np.testing.assert_allclose(np.linalg.norm(s["normals"], axis=1), 1.0, atol=1e-9)


def test_raw_brackets_follow_the_response_and_exposure_times(tmp_path):
    import json

    from lumitexel.calibrate.hdr import read_bracket_image
    from lumitexel.imageio import read_exr
    from lumitexel.studio import Sensor, builtin_scene, studio_capture

    scene = builtin_scene("sphere", 2)
    studio_capture(tmp_path, scene, n_views=2, width=96, height=72, raw=True)
    doc = json.loads((tmp_path / "capture.json").read_text())
    s = Sensor()
    for v in doc["views"]:
        ref = read_exr(tmp_path / "images" / f"{v['id']}.exr").astype(np.float64)
        dark = s.inverse(read_bracket_image(tmp_path / v["dark_frame"]))
        obj = ref.max(axis=2) > 0.05 * ref.max()
        for e in v["exposures"]:
            z = read_bracket_image(tmp_path / e["file"])
            ok = obj[..., None] & (z > 60) & (z < 250)
            est = (s.inverse(z) - dark) / e["time"]
            # codes invert to L t + D up to 8-bit quantization and the sensor noise
            assert np.median(np.abs(est[ok] / ref[ok] - 1)) < 0.03, e["file"]


def test_every_material_shows_a_highlight(tmp_path):
    import json

    from lumitexel.studio import builtin_scene, sphere_scene, studio_capture

    studio_capture(tmp_path / "a", builtin_scene("sphere", 3), n_views=12, lights="varied")
    cover = json.loads((tmp_path / "a" / "truth" / "highlights.json").read_text())
    assert len(cover["min_half_angle_deg"]) == 3 and max(cover["min_half_angle_deg"]) < 5.0
    # one view from above: the lower half's material is never seen in its highlight
    with pytest.warns(UserWarning, match=r"materials \[1\] show no highlight"):
        studio_capture(tmp_path / "b", sphere_scene(), n_views=1)


def test_supersampled_rays_are_kept_per_camera_and_equal_a_fresh_grid():
    """The studio keeps the last ray grids (every checkerboard and sphere image of a
    capture shares one camera): a kept grid equals a freshly computed one, cannot be
    written to, and another camera or grid size gets its own."""
    from lumitexel.capture import Camera
    from lumitexel.studio import _grid_rays, _supersampled_rays

    a = Camera("opencv", 40, 30, 45.0, 45.0, 19.5, 14.5, k1=-0.1)
    b = Camera("opencv", 40, 30, 50.0, 50.0, 19.5, 14.5, k1=-0.1)
    ra = _supersampled_rays(a)
    assert ra.shape == (9, 1200, 3) and not ra.flags.writeable
    np.testing.assert_array_equal(ra, _grid_rays(a, 3))
    assert _supersampled_rays(a) is ra
    rb = _supersampled_rays(b)
    np.testing.assert_array_equal(rb, _grid_rays(b, 3))
    assert not np.array_equal(ra, rb)
    r1 = _supersampled_rays(a, 1)
    np.testing.assert_array_equal(r1, _grid_rays(a, 1))
    assert r1.shape == (1, 1200, 3)
    np.testing.assert_allclose(np.linalg.norm(ra, axis=2), 1.0, rtol=1e-12)
