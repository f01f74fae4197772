"""glTF export: readable by trimesh and pygltflib, extension complete and exact."""

import math

import numpy as np
import pygltflib
import pytest
import trimesh

from lumitexel import Lafortune
from lumitexel.export import (
    EXTENSION,
    closed_form_maps,
    export_gltf,
    lobe_roughness,
    material_maps,
)
from lumitexel.geometry import Mesh, atlas_uvs
from lumitexel.model import face_model

MATTE = Lafortune.modified_phong([0.5 / math.pi, 0.25 / math.pi, 0.1 / math.pi], [20.0], ks=0.0)
SHINY = Lafortune.modified_phong([0.1, 0.2, 0.5], [40.0])


@pytest.fixture(scope="module")
def model():
    tm = trimesh.creation.icosphere(subdivisions=3)
    mesh = Mesh(tm.vertices, tm.faces, tm.vertices)
    mesh.face_uvs = atlas_uvs(mesh)
    labels = (tm.vertices[tm.faces].mean(axis=1)[:, 2] < 0).astype(np.int64)
    m = face_model(mesh, [MATTE, SHINY], labels, 64)
    m.rms = {"1": 0.1, "C": 0.05}
    return m


def test_roughness_fit_is_the_beckmann_blinn_phong_relation():
    n = np.array([1.0, 10.0, 100.0, 1000.0])
    alpha = lobe_roughness(n) ** 2  # glTF: alpha = roughness^2
    # Walter et al. 2007: Blinn-Phong exponent 2 / alpha^2 - 2, here 4 N (Phong N)
    np.testing.assert_allclose(2.0 / alpha**2 - 2.0, 4.0 * n, rtol=1e-12)
    assert np.all(np.diff(lobe_roughness(n)) < 0)


def test_fit_keeps_a_matte_albedo(model):
    maps = material_maps(model)
    inside = model.cluster == 0
    np.testing.assert_allclose(maps["base"][inside], [[0.5, 0.25, 0.1]] * inside.sum(), atol=1e-3)
    assert maps["f90"][inside].max() < 1e-3  # no specular term


def test_base_colour_is_the_diffuse_albedo(model):
    base, rough = closed_form_maps(model)
    inside = model.cluster == 0
    np.testing.assert_allclose(base[inside], np.tile([0.5, 0.25, 0.1], (inside.sum(), 1)),
                               rtol=1e-6)  # fmt: skip
    assert np.all(rough[inside] == 1.0)  # no specular lobe -> fully rough
    shiny = model.cluster == 1
    np.testing.assert_allclose(rough[shiny], lobe_roughness(40.0), rtol=1e-9)


def test_glb_opens_in_trimesh_and_pygltflib(model, tmp_path):
    path = export_gltf(model, tmp_path / "m.glb")
    scene = trimesh.load(path)
    geom = next(iter(scene.geometry.values()))
    assert len(geom.faces) == len(model.mesh.faces)
    mat = geom.visual.material
    assert mat.baseColorTexture.size == (64, 64)
    assert mat.normalTexture is not None and mat.metallicRoughnessTexture is not None
    # same surface: every exported vertex is a mesh vertex
    d = np.linalg.norm(geom.vertices[:, None] - model.mesh.vertices[None], axis=2).min(axis=1)
    assert d.max() < 1e-6
    gl = pygltflib.GLTF2().load(str(path))
    assert EXTENSION in gl.extensionsUsed
    prim = gl.meshes[0].primitives[0]
    assert prim.attributes.TANGENT is not None and prim.attributes.TEXCOORD_0 is not None
    ext = gl.materials[0].extensions[EXTENSION]
    blob = gl.binary_blob()

    def view(key, dtype):
        bv = gl.bufferViews[ext[key]["bufferView"]]
        raw = blob[bv.byteOffset : bv.byteOffset + bv.byteLength]
        return np.frombuffer(raw, dtype=dtype).reshape(ext[key]["shape"])

    np.testing.assert_array_equal(view("weights", "<f4"), model.weights)
    np.testing.assert_array_equal(view("normal", "<f4"), model.normal)
    np.testing.assert_array_equal(view("cluster", "<i4"), model.cluster)
    assert ext["clusters"][1]["basis"][0] == SHINY.to_json()
    assert ext["rms"] == {"1": 0.1, "C": 0.05}
    # tangents are unit and orthogonal to the normals
    acc = gl.accessors[prim.attributes.TANGENT]
    bv = gl.bufferViews[acc.bufferView]
    tng = np.frombuffer(blob[bv.byteOffset : bv.byteOffset + bv.byteLength], "<f4").reshape(-1, 4)
    acc = gl.accessors[prim.attributes.NORMAL]
    bv = gl.bufferViews[acc.bufferView]
    nrm = np.frombuffer(blob[bv.byteOffset : bv.byteOffset + bv.byteLength], "<f4").reshape(-1, 3)
    np.testing.assert_allclose(np.linalg.norm(tng[:, :3], axis=1), 1.0, atol=1e-5)
    assert np.abs(np.einsum("ij,ij->i", tng[:, :3], nrm)).max() < 1e-4
    assert set(np.unique(tng[:, 3])) <= {-1.0, 1.0}


def test_strong_lobes_export_without_overflow_and_nan_is_refused(tmp_path):
    """A valid basis with Cz > 1 and the largest N (Cz^N overflows a float) exports
    (tests run with warnings as errors); a model with NaN weights is refused."""
    from lumitexel.constants import tol
    from lumitexel.errors import InputError

    tm = trimesh.creation.icosphere(subdivisions=2)
    mesh = Mesh(tm.vertices, tm.faces, tm.vertices)
    mesh.face_uvs = atlas_uvs(mesh)
    strong = Lafortune.from_params(np.array([[0.1, -5.0, 5.0, tol.n_max]] * 3))
    m = face_model(mesh, [strong, SHINY], (tm.vertices[tm.faces][:, 0, 2] < 0).astype(int), 16)
    base, rough = closed_form_maps(m)
    assert np.isfinite(base).all() and np.isfinite(rough).all()
    assert rough.min() >= 0 and rough.max() <= 1
    path = export_gltf(m, tmp_path / "strong.glb")
    assert pygltflib.GLTF2().load(str(path)).materials
    m.weights[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="weights hold non-finite"):
        export_gltf(m, tmp_path / "nan.glb")
    assert not (tmp_path / "nan.glb").exists()


def test_ggx_albedo_against_quadrature_and_three_js_table():
    """The directional albedo behind three.js's multiple-scattering factor: against a
    scipy quadrature over the light hemisphere, and against three.js's own 16 x 16 DFG
    table (tests/js/node_modules, where installed) within its resolution."""
    import re
    from pathlib import Path

    from scipy.integrate import dblquad

    from lumitexel.export import ggx_albedo, gltf_brdf

    for r, mu in ((0.8, 0.3), (0.5, 0.9), (0.3, 0.6)):
        v = np.array([[math.sqrt(1 - mu * mu), 0.0, mu]])

        def f(theta, phi, r=r, v=v):  # D V cos(theta_l) sin(theta_l), F = 1
            u = np.array([[math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                           math.cos(theta)]])  # fmt: skip
            spec = gltf_brdf(np.zeros(3), np.ones(3), 1.0, r, u, v)[0, 0]
            return spec * math.cos(theta) * math.sin(theta)

        want, _ = dblquad(f, 0.0, 2 * math.pi, 0.0, math.pi / 2, epsabs=1e-7)
        assert ggx_albedo(r, [mu])[0] == pytest.approx(want, abs=2e-3)
    lut = Path(__file__).parent / "js/node_modules/three/src/renderers/shaders/DFGLUTData.js"
    if not lut.is_file():
        pytest.skip("three.js is not installed (npm ci --prefix tests/js): table not compared")
    text = lut.read_text().split("new Uint16Array")[1].split("]")[0]
    data = np.array([int(x, 16) for x in re.findall(r"0x[0-9a-f]{4}", text)], np.uint16)
    table = data.view(np.float16).astype(np.float64).reshape(16, 16, 2).sum(axis=2)
    centres = (np.arange(16) + 0.5) / 16  # texel centres: row = n.v, column = roughness
    # three.js's table (Monte Carlo, 4096 samples, half floats) agrees within 0.012 for
    # n.v >= 0.15 (rows 2..15); at the most grazing row it is off by up to 0.06
    ours = np.array([[ggx_albedo(r, [mu])[0] for r in centres] for mu in centres])
    assert np.abs(ours - table)[2:].max() < 0.012
    assert np.abs(ours - table).mean() < 0.005


def test_fit_is_never_worse_than_the_closed_form():
    """Per basis the export takes the fit or the closed form, whichever is closer to the
    Lafortune BRDF over the image pairs; on a strong and a coloured lobe the fit is."""
    from lumitexel.export import fit_gltf

    for b in (SHINY, Lafortune.modified_phong([0.05, 0.25, 0.30], [8.0], ks=0.5)):
        f = fit_gltf(b)
        assert f["error"] == min(f["fit_error"], f["closed_form_error"])
        assert f["source"] == "fit" and f["fit_error"] < 0.8 * f["closed_form_error"]
        assert np.all(f["f0"] <= f["f90"] + 1e-12) and 0.045 <= f["roughness"] <= 1.0
