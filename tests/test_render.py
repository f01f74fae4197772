import numpy as np
import trimesh

from lumitexel import Lafortune
from lumitexel.geometry import Mesh
from lumitexel.projection import SVBRDF
from lumitexel.render import SVBRDFRenderer
from lumitexel.resample import resample
from lumitexel.studio import StudioScene, look_at, studio_capture

GLOSSY = Lafortune.modified_phong([0.4, 0.25, 0.15], [20.0])


def test_true_model_reproduces_the_photographs(tmp_path):
    tm = trimesh.creation.icosphere(subdivisions=4)
    mesh = Mesh(tm.vertices, tm.faces, tm.vertices)
    scene = StudioScene(mesh, [GLOSSY], np.zeros(len(tm.faces), dtype=np.int64))
    cap = studio_capture(tmp_path, scene, n_views=6)
    lt, _ = resample(cap, texture_size=128)
    n = lt.n_lumitexels
    truth = SVBRDF(np.zeros(n, np.int32), [[GLOSSY]], np.ones((n, 1), np.float32))
    rend = SVBRDFRenderer(mesh, lt, truth)
    for view in cap.views[:3]:
        img = rend.render(cap.cameras[view.camera], view.world_to_camera, view.light.position,
                          view.light.intensity)  # fmt: skip
        ref = cap.read_image(view)
        np.testing.assert_allclose(img, ref, rtol=1e-5, atol=1e-7)  # same pixels, same values
    # a blend of two halves of the BRDF is the same BRDF
    half = SVBRDF(np.zeros(n, np.int32), [[GLOSSY, GLOSSY]], np.full((n, 2), 0.5, np.float32))
    v = cap.views[0]
    a = SVBRDFRenderer(mesh, lt, half).render(cap.cameras["cam0"], v.world_to_camera,
                                              v.light.position, v.light.intensity)  # fmt: skip
    np.testing.assert_allclose(a, cap.read_image(v), rtol=1e-5, atol=1e-7)
    # a view from behind a light-less side: the object is black where unlit, 0 off-object
    w2c = look_at([0, 0, -3.0], [0, 0, 0])
    dark = rend.render(cap.cameras["cam0"], w2c, [0, 0, 3.0], v.light.intensity)
    assert dark.max() == 0.0


# ------------------------------------------------------------- model renderer (§10)
from lumitexel.geometry import Raycaster, atlas_uvs, camera_rays  # noqa: E402
from lumitexel.model import corner_tangents, face_model, texel_frames  # noqa: E402
from lumitexel.render import ModelRenderer, mip_pyramid  # noqa: E402
from lumitexel.studio import render_view  # noqa: E402

BLUE = Lafortune.modified_phong([0.1, 0.2, 0.5], [10.0])


def _scene(materials):
    tm = trimesh.creation.icosphere(subdivisions=4)
    mesh = Mesh(tm.vertices, tm.faces, tm.vertices)
    labels = (tm.vertices[tm.faces].mean(axis=1)[:, 2] < 0).astype(np.int64)
    if len(materials) == 1:
        labels[:] = 0
    mesh.face_uvs = atlas_uvs(mesh)
    return StudioScene(mesh, materials, labels)


def _views():
    from lumitexel.capture import Camera

    cam = Camera("PINHOLE", 160, 120, 190.0, 190.0, 79.5, 59.5)
    return cam, [
        (look_at([2.5, 1.0, 1.2], [0, 0, 0]), np.array([2.0, -1.0, 2.0])),
        (look_at([-1.0, -2.6, -0.8], [0, 0, 0]), np.array([-2.5, -1.0, 1.0])),
    ]


def test_truth_model_reproduces_studio_images_to_float_noise():
    scene = _scene([GLOSSY])
    model = face_model(scene.mesh, scene.materials, scene.face_labels, 256)
    rend = ModelRenderer(model)
    rc = Raycaster(scene.mesh)
    cam, views = _views()
    for w2c, light in views:
        ref, face = render_view(scene, rc, cam, w2c, light, (10.0, 10.0, 10.0))
        got = rend.render(cam, w2c, light, (10.0, 10.0, 10.0))["radiance"]
        assert (face >= 0).sum() > 3000
        # float32 storage of the result; same BRDF, normal and light: same values
        np.testing.assert_allclose(got, ref, rtol=2e-6, atol=1e-8)


def test_two_material_truth_model_differs_only_at_the_material_border():
    scene = _scene([GLOSSY, BLUE])
    model = face_model(scene.mesh, scene.materials, scene.face_labels, 512)
    rc = Raycaster(scene.mesh)
    cam, views = _views()
    for w2c, light in views:
        ref, face = render_view(scene, rc, cam, w2c, light, (10.0, 10.0, 10.0))
        obj = face >= 0
        scale = ref[obj].max()
        # bilinear lookup blends the two materials within a texel of their border only;
        # coarser mip levels (here 1-2 levels down) blend over a few texels of it
        for mip, share in ((False, 0.99), (True, 0.96)):
            res = ModelRenderer(model, mipmap=mip).render(cam, w2c, light, (10.0, 10.0, 10.0),
                                                         aovs=("cluster",))  # fmt: skip
            err = np.abs(res["radiance"] - ref)[obj].max(axis=1)
            assert np.mean(err <= 1e-6 * scale) > share
        assert np.mean(res["cluster"][obj] == scene.face_labels[face[obj]]) > 0.98
        assert np.all(np.isnan(res["cluster"][~obj])) and np.all(res["radiance"][~obj] == 0)


def test_aov_normals_are_the_model_normals():
    scene = _scene([GLOSSY])
    model = face_model(scene.mesh, scene.materials, scene.face_labels, 256)
    tilt = np.array([0.25, -0.1, 1.0], np.float32)
    model.normal[:] = tilt / np.linalg.norm(tilt)
    rend = ModelRenderer(model)
    cam, views = _views()
    w2c, light = views[0]
    res = rend.render(cam, w2c, light, (10.0, 10.0, 10.0), aovs=("normal",))
    # independent: the frame at each pixel's hit point from the ray cast
    ys, xs = np.mgrid[0 : cam.height, 0 : cam.width]
    org, d = camera_rays(cam, w2c, np.stack([xs.ravel(), ys.ravel()], 1).astype(float))
    _, face, bary = Raycaster(scene.mesh).intersect(org, d)
    hit = face >= 0
    t, b, n = texel_frames(scene.mesh, corner_tangents(scene.mesh), face[hit], bary[hit])
    u = tilt / np.linalg.norm(tilt)
    expect = u[0] * t + u[1] * b + u[2] * n
    got = res["normal"].reshape(-1, 3)[hit]
    np.testing.assert_allclose(got, expect / np.linalg.norm(expect, axis=1, keepdims=True),
                               atol=1e-6)  # fmt: skip
    assert np.all(np.isnan(res["normal"].reshape(-1, 3)[~hit]))


def test_with_normal_map_renders_as_a_renderer_of_that_model():
    """with_normal_map shares the ray-casting scene and tangent frames; its renders equal
    those of a new renderer of the model with the other normal map, and the original
    renderer is unchanged."""
    scene = _scene([GLOSSY])
    model = face_model(scene.mesh, scene.materials, scene.face_labels, 128)
    tilt = np.array([0.25, -0.1, 1.0], np.float32)
    model.normal[:] = tilt / np.linalg.norm(tilt)
    flat = np.tile(np.array([0, 0, 1], np.float32), model.normal.shape[:2] + (1,))
    rend = ModelRenderer(model)
    cam, views = _views()
    w2c, light = views[0]
    before = rend.render(cam, w2c, light, (10.0, 10.0, 10.0), aovs=("normal",))
    other = rend.with_normal_map(flat)
    assert other.raycaster is rend.raycaster
    got = other.render(cam, w2c, light, (10.0, 10.0, 10.0), aovs=("normal",))
    from lumitexel.model import Model

    m = model
    fresh = ModelRenderer(Model(m.mesh, m.bases, m.weights, m.cluster, flat, m.coverage))
    want = fresh.render(cam, w2c, light, (10.0, 10.0, 10.0), aovs=("normal",))
    for key in ("radiance", "normal"):
        np.testing.assert_array_equal(got[key], want[key])
    assert not np.allclose(got["normal"][np.isfinite(got["normal"])],
                           before["normal"][np.isfinite(before["normal"])])  # fmt: skip
    again = rend.render(cam, w2c, light, (10.0, 10.0, 10.0), aovs=("normal",))
    np.testing.assert_array_equal(again["normal"], before["normal"])


def test_mip_pyramid_averages_blocks():
    rng = np.random.default_rng(3)
    tex = rng.random((9, 9, 2)).astype(np.float32)
    flat, off, sizes = mip_pyramid(tex)
    assert sizes.tolist() == [9, 5, 3, 2, 1]
    lv1 = flat[off[1] : off[1] + 25].reshape(5, 5, 2)
    pad = np.pad(tex, ((0, 1), (0, 1), (0, 0)), mode="edge")
    np.testing.assert_allclose(lv1[1, 2], pad[2:4, 4:6].mean(axis=(0, 1)), rtol=1e-6)
    const = np.full((16, 16, 3), 0.25, np.float32)
    flat, _, _ = mip_pyramid(const)
    np.testing.assert_allclose(flat, 0.25)


def _glossy_view(texture_size):
    """``render(**options)`` -> radiance of the glossy truth model in the first view."""
    scene = _scene([GLOSSY])
    rend = ModelRenderer(face_model(scene.mesh, scene.materials, scene.face_labels,
                                    texture_size))  # fmt: skip
    cam, views = _views()
    w2c, light = views[0]
    return lambda **kw: rend.render(cam, w2c, light, (10.0, 10.0, 10.0), **kw)["radiance"]


def test_supersampling_changes_interior_pixels_by_their_shading_variation_only():
    render = _glossy_view(128)
    a, b = render(), render(spp=4)
    inner = (a > 0).all(axis=2)
    # supersampling changes interior pixels by the pixel's shading variation only
    rel = np.abs(a - b)[inner].max(axis=1) / a[inner].max(axis=1)
    assert np.median(rel) < 0.02


def test_point_rendering_matches_ray_tracing_in_the_interior():
    render = _glossy_view(256)
    ray, pts = render(), render(points=True)
    both = (ray > 0).all(axis=2) & (pts > 0).all(axis=2)
    assert both.sum() > 0.9 * (ray > 0).all(axis=2).sum()
    rel = np.abs(ray - pts)[both].max(axis=1) / ray[both].max(axis=1)
    # a point's shading at its texel centre, not at the pixel: texel-sized differences
    assert np.median(rel) < 0.03
