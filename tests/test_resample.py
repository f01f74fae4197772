import numpy as np
import pytest
import trimesh

from lumitexel import InputError, Lafortune
from lumitexel.capture import load_capture
from lumitexel.geometry import Mesh, Raycaster, load_mesh
from lumitexel.resample import resample
from lumitexel.studio import StudioScene, look_at, studio_capture

GLOSSY = Lafortune.modified_phong([0.4, 0.25, 0.15], [20.0])


def _sphere(centre=(0, 0, 0), radius=1.0, sub=4):
    tm = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    return tm.vertices + np.asarray(centre), tm.faces, tm.vertices / radius


def _truth(lt, brdf):
    owner = lt.sample_lumitexel()
    return brdf.predict(lt.light, lt.view, lt.normal[owner].astype(np.float64))


@pytest.fixture(scope="module")
def sphere_capture(tmp_path_factory):
    v, f, n = _sphere()
    scene = StudioScene(Mesh(v, f, n), [GLOSSY], np.zeros(len(f), dtype=np.int64))
    return scene, studio_capture(tmp_path_factory.mktemp("cap"), scene, n_views=10)


def test_positions_normals_and_reflectance_match_the_truth(sphere_capture):
    scene, cap = sphere_capture
    lt, summary = resample(cap, sampling="pixels")
    assert lt.n_lumitexels == summary.lumitexels > 5000
    r = np.linalg.norm(lt.position, axis=1)
    assert np.all(r <= 1.0 + 1e-6) and np.all(r > 0.995)  # on the (flat-faceted) sphere
    radial = lt.position / r[:, None]
    assert np.degrees(np.arccos(np.clip(np.sum(lt.normal * radial, 1), -1, 1))).max() < 2.0
    truth = _truth(lt, GLOSSY)
    rel = np.abs(lt.reflectance - truth).max(1) / np.maximum(truth.max(1), 1e-3)
    best = lt.image == lt.origin[lt.sample_lumitexel(), 0]
    assert best.sum() > 0.9 * lt.n_lumitexels
    assert rel[best].max() < 1e-4  # the generating pixel: no resampling at all
    assert np.percentile(rel[~best], 99) < 0.02  # bilinear interpolation elsewhere
    assert lt.n_samples > lt.n_lumitexels  # other views contribute
    assert summary.dropped["occluded"] > 0 and summary.dropped["horizon"] > 0


def test_occluded_and_shadowed_samples_are_absent(tmp_path):
    va, fa, na = _sphere((0, 0, 0), 1.0, 3)
    vb, fb, nb = _sphere((1.2, 0.3, 0.9), 0.45, 3)
    mesh = Mesh(np.vstack([va, vb]), np.vstack([fa, fb + len(va)]), np.vstack([na, nb]))
    scene = StudioScene(mesh, [GLOSSY], np.zeros(len(mesh.faces), dtype=np.int64))
    cap = studio_capture(tmp_path, scene, n_views=10, distance=4.0)
    lt, summary = resample(cap, texture_size=256)
    assert summary.dropped["shadowed"] > 0
    owner = lt.sample_lumitexel()
    p = lt.position[owner].astype(np.float64)
    lights = np.array([v.light.position for v in cap.views])[lt.image]
    cams = np.array([v.camera_centre for v in cap.views])[lt.image]

    def hits(a, b, c, rad):
        """Does the open segment a->b pass within rad of c (analytic, shrunk spheres)?"""
        d = b - a
        s = np.clip(np.einsum("ij,ij->i", c - a, d) / np.einsum("ij,ij->i", d, d), 1e-3, 1.0)
        return np.linalg.norm(a + s[:, None] * d - c, axis=1) < rad

    for c, rad in (((0, 0, 0), 0.98), ((1.2, 0.3, 0.9), 0.43)):
        c = np.broadcast_to(np.asarray(c, float), p.shape)
        on_it = (
            np.abs(
                np.linalg.norm(p - c, axis=1)
                - rad / 0.98 * (1 if rad > 0.9 else 0.98 / 0.43 * 0.45)
            )
            < 0.02
        )
        assert not np.any(hits(p, lights, c, rad) & ~on_it), "a shadowed sample survived"
        assert not np.any(hits(p, cams, c, rad) & ~on_it), "an occluded sample survived"
    truth = _truth(lt, GLOSSY)
    assert np.median(np.abs(lt.reflectance - truth)) < 1e-3


def test_depth_discontinuities_are_discarded_on_misregistration(tmp_path):
    v, f, n = _sphere()
    scene = StudioScene(Mesh(v, f, n), [GLOSSY], np.zeros(len(f), dtype=np.int64))
    shift = np.eye(4)
    shift[:3, 3] = [0.03, -0.02, 0.02]  # the "scan" is misregistered by ~1.5 pixels
    cap = studio_capture(tmp_path, scene, n_views=10, mesh_transform=shift)
    on, s_on = resample(cap, sampling="pixels")
    off, s_off = resample(cap, sampling="pixels", depth_filter=False, shadow_filter=False)

    def stripes(lt):
        """Samples that picked up background instead of the object (Fig. 5's dark stripes)."""
        truth = _truth(lt, GLOSSY).max(1)
        return int(np.sum(lt.reflectance.max(1) < 0.2 * truth))

    assert s_on.dropped["depth_edge"] > 0
    assert stripes(off) > 50
    assert stripes(on) < 0.1 * stripes(off)
    assert on.n_samples > 0.6 * off.n_samples  # flat regions stay


def test_raycaster_and_mesh_io(tmp_path):
    v, f, n = _sphere(radius=2.0, sub=2)
    mesh = Mesh(v, f, n)
    rc = Raycaster(mesh)
    t, face, _ = rc.intersect([[0, 0, -5.0], [0, 5, 5.0]], [[0, 0, 1.0], [0, 0, 1.0]])
    assert face[0] >= 0 and face[1] == -1 and np.isinf(t[1])
    assert abs(t[0] - 3.0) < 0.05  # facet depth of a level-2 icosphere
    mesh.save_ply(tmp_path / "m.ply")
    back = load_mesh(tmp_path / "m.ply")
    np.testing.assert_allclose(back.vertex_normals, n, atol=1e-6)
    with pytest.raises(InputError, match="mesh not found"):
        load_mesh(tmp_path / "none.ply")
    w2c = look_at([0, -3, 0], [0, 0, 0])
    np.testing.assert_allclose(w2c[:3, :3] @ w2c[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(w2c[:3, :3] @ [0, 3.0, 0], [0, 0, 3.0], atol=1e-12)  # +z forward


def test_uncalibrated_capture_is_refused(sphere_capture):
    _, cap = sphere_capture
    cap2 = load_capture(cap.root / "capture.json")
    cap2.needs_calibration = ["views[0].image (from exposures)"]
    with pytest.raises(InputError, match="needs calibration"):
        resample(cap2)
    with pytest.raises(InputError, match="sampling must be"):
        resample(cap, sampling="points")


def test_texel_sampling(sphere_capture):
    from lumitexel.geometry import atlas_uvs

    scene, cap = sphere_capture
    lt, summary = resample(cap, texture_size=128)
    size = 128
    assert lt.texel is not None and lt.origin is None
    tx = lt.texel.astype(np.int64)
    assert tx.min() >= 0 and tx.max() < size
    assert np.unique(tx[:, 1] * size + tx[:, 0]).size == lt.n_lumitexels  # one per texel
    r = np.linalg.norm(lt.position, axis=1)
    assert np.all(r <= 1.0 + 1e-6) and np.all(r > 0.995)
    truth = _truth(lt, GLOSSY)
    rel = np.abs(lt.reflectance - truth).max(1) / np.maximum(truth.max(1), 1e-3)
    assert np.percentile(rel, 99) < 0.03 and np.median(rel) < 2e-3
    # texels cover the atlas: the covered UV area matches the atlas triangles' area
    uv = atlas_uvs(load_mesh(cap.mesh))
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    atlas_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum() * size**2
    covered = np.unique(tx[:, 1] * size + tx[:, 0]).size
    assert 0.5 * atlas_area < covered <= 1.05 * atlas_area  # visible part of the sphere


def test_resample_cli_native(sphere_capture, tmp_path, capsys):
    import json

    from lumitexel import LumitexelSet
    from lumitexel.cli import main

    _, cap = sphere_capture
    out = tmp_path / "lt.npz"
    assert main(["resample", str(cap.root), "-o", str(out)]) == 0
    lt = LumitexelSet.load(out)
    summary = json.loads((tmp_path / "lt.summary.json").read_text())
    assert summary["lumitexels"] == lt.n_lumitexels and summary["samples"] == lt.n_samples
    assert lt.texel is not None and lt.image is not None


def test_triangle_atlas_and_xatlas_fallback(monkeypatch):
    import lumitexel.geometry as geo

    uv = geo.triangle_atlas(50)
    assert uv.shape == (50, 3, 2) and uv.min() > 0 and uv.max() < 1
    face, _, tx = geo.rasterize_atlas(uv, 64)
    assert np.unique(face).size == 50  # every triangle gets texels
    assert np.unique(tx[:, 1] * 64 + tx[:, 0]).size == tx.shape[0]  # no texel shared
    v, f, n = _sphere(sub=1)
    mesh = Mesh(v, f, n)
    monkeypatch.setattr(geo, "_xatlas", lambda m: None)  # as if xatlas crashed
    with pytest.warns(UserWarning, match="xatlas failed"):
        out = geo.atlas_uvs(mesh)
    np.testing.assert_array_equal(out, geo.triangle_atlas(len(f)))
