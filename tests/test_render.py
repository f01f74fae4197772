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
