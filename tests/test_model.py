"""Model directory: tangent frames, OBJ atlas IO, baking, textures, save/load."""

import json

import numba
import numpy as np
import pytest
import trimesh

from lumitexel import Lafortune
from lumitexel.errors import InputError
from lumitexel.geometry import Mesh, filter_normals, read_obj, triangle_atlas, write_obj
from lumitexel.model import (
    COVERED,
    FILLED,
    Model,
    build_model,
    corner_tangents,
    face_model,
    texel_frames,
)
from lumitexel.projection import SVBRDF
from lumitexel.resample import resample
from lumitexel.studio import StudioScene, studio_capture

RED = Lafortune.modified_phong([0.5, 0.15, 0.1], [30.0])
BLUE = Lafortune.modified_phong([0.1, 0.2, 0.5], [10.0])


def plane(flip_u=False):
    """A 2x2 grid in z = 0 with UVs (x, y) (or (-x, y) mirrored)."""
    xs, ys = np.meshgrid(np.linspace(0, 1, 3), np.linspace(0, 1, 3))
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(9)], axis=1)
    f = []
    for r in range(2):
        for c in range(2):
            a = 3 * r + c
            f += [[a, a + 1, a + 4], [a, a + 4, a + 3]]
    f = np.array(f)
    uv = v[:, :2].copy()
    if flip_u:
        uv[:, 0] = 1 - uv[:, 0]
    return Mesh(v, f, np.tile([0.0, 0.0, 1.0], (9, 1)), uv[f])


@pytest.mark.parametrize("flip", [False, True])
def test_corner_tangents_follow_the_uv_directions(flip):
    mesh = plane(flip)
    tan, sign = corner_tangents(mesh)
    expect = [-1.0, 0, 0] if flip else [1.0, 0, 0]
    np.testing.assert_allclose(tan.reshape(-1, 3), np.tile(expect, (tan.size // 3, 1)), atol=1e-12)
    face = np.arange(len(mesh.faces))
    t, b, n = texel_frames(mesh, (tan, sign), face, np.full((face.size, 2), 1 / 3))
    # the bitangent points along +v = +y in both cases (handedness flips)
    np.testing.assert_allclose(b, np.tile([0.0, 1.0, 0.0], (face.size, 1)), atol=1e-12)
    assert np.all(sign == (-1.0 if flip else 1.0))


def test_obj_round_trip_keeps_faces_normals_and_uvs(tmp_path):
    tm = trimesh.creation.icosphere(subdivisions=2)
    mesh = Mesh(tm.vertices, tm.faces, tm.vertices, triangle_atlas(len(tm.faces)))
    back = read_obj(write_obj(tmp_path / "m.obj", mesh))
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-8)
    np.testing.assert_allclose(back.vertex_normals, mesh.vertex_normals, atol=1e-6)
    np.testing.assert_allclose(back.face_uvs, mesh.face_uvs, atol=1e-8)
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3 4\n")
    with pytest.raises(InputError, match=r"bad\.obj:5"):
        read_obj(tmp_path / "bad.obj")


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """A two-material sphere capture, resampled on texels, with a perturbed-normal SVBRDF."""
    tmp = tmp_path_factory.mktemp("baked")
    tm = trimesh.creation.icosphere(subdivisions=3)
    mesh = Mesh(tm.vertices, tm.faces, tm.vertices)
    labels = (tm.vertices[tm.faces].mean(axis=1)[:, 2] < 0).astype(np.int64)
    scene = StudioScene(mesh, [RED, BLUE], labels)
    cap = studio_capture(tmp, scene, n_views=6)
    lt, summary = resample(cap, texture_size=96)
    n = lt.n_lumitexels
    rng = np.random.default_rng(0)
    lab = (lt.position[:, 2] < 0).astype(np.int32)
    w = rng.uniform(0.2, 1.0, (n, 2)).astype(np.float32)
    nrm = lt.normal + 0.1 * rng.normal(size=(n, 3))
    nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
    sv = SVBRDF(lab, [[RED, RED], [BLUE, BLUE]], w, normals=nrm)
    model = build_model(lt, sv, summary.atlas, summary.texture_size)
    return lt, sv, model, tmp


def test_bake_puts_every_lumitexel_in_its_texel(baked):
    lt, sv, model, _ = baked
    tx = np.rint(lt.texel).astype(np.int64)
    r, c = tx[:, 1], tx[:, 0]
    assert np.all(model.coverage[r, c] == COVERED)
    np.testing.assert_array_equal(model.cluster[r, c], sv.labels)
    m = model.basis_size
    for k in range(m):
        got = model.weights[r, c, sv.labels * m + k]
        np.testing.assert_array_equal(got, sv.weights[:, k])
        other = model.weights[r, c, (1 - sv.labels) * m + k]
        assert np.all(other == 0)
    # world normals rebuilt from the tangent-space map equal the fitted ones
    texel, world = model.world_normals()
    slot = {(int(a), int(b)): i for i, (a, b) in enumerate(texel)}
    idx = np.array([slot[(int(a), int(b))] for a, b in tx])
    np.testing.assert_allclose(world[idx], sv.normals, atol=2e-6)


def test_holes_take_the_nearest_covered_texel_and_the_mesh_normal(baked):
    lt, sv, model, _ = baked
    face, bary, tx = model.atlas_texels()
    cov = model.coverage[tx[:, 1], tx[:, 0]]
    holes = cov == FILLED
    assert holes.any() and (cov == COVERED).sum() == lt.n_lumitexels
    pos = model.mesh.interpolate_points(face, bary)
    from scipy.spatial import cKDTree

    _, near = cKDTree(lt.position).query(pos[holes])
    np.testing.assert_array_equal(model.cluster[tx[holes, 1], tx[holes, 0]], sv.labels[near])
    assert np.all(model.normal[tx[holes, 1], tx[holes, 0]] == [0.0, 0.0, 1.0])
    # outside the atlas every texel was filled from inside: no all-zero weight texel
    assert np.all(model.weights.sum(axis=2) > 0)


def test_model_directory_round_trip(baked):
    _, _, model, tmp = baked
    out = model.save(tmp / "model")
    doc = json.loads((out / "model.json").read_text())
    assert doc["format"] == "lumitexel-model" and doc["version"] == 1
    assert doc["texture_size"] == model.texture_size and len(doc["clusters"]) == 2
    back = Model.load(out)
    np.testing.assert_array_equal(back.weights, model.weights)
    np.testing.assert_array_equal(back.cluster, model.cluster)
    np.testing.assert_array_equal(back.normal, model.normal)
    np.testing.assert_array_equal(back.coverage, model.coverage)
    np.testing.assert_allclose(back.mesh.face_uvs, model.mesh.face_uvs, atol=1e-8)
    np.testing.assert_allclose(back.basis_params(), model.basis_params())
    # a damaged model names the file
    doc["version"] = 7
    (out / "model.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="model.json: unsupported version"):
        Model.load(out)


def test_bake_refuses_a_different_atlas(baked):
    lt, sv, model, _ = baked
    with pytest.raises(InputError, match="outside the"):
        build_model(lt, sv, model.mesh, 8)


def test_face_model_has_one_weight_per_face_material():
    mesh = plane()
    model = face_model(mesh, [RED, BLUE], [0, 0, 1, 1, 0, 0, 1, 1], 32)
    assert model.weights.shape == (32, 32, 2)
    np.testing.assert_allclose(model.weights.sum(axis=2), 1.0)
    np.testing.assert_array_equal(np.unique(model.cluster), [0, 1])


def _saved_face_model(tmp_path):
    """A small two-material plane model saved to ``tmp_path / "m"``."""
    model = face_model(plane(), [RED, BLUE], [0, 0, 1, 1, 0, 0, 1, 1], 16)
    return model, model.save(tmp_path / "m")


def _rewrite(out, name, edit):
    """Read a texture, let ``edit(channels)`` change it, write it back with lumitexel's
    own EXR writer."""
    from lumitexel.imageio import read_exr_channels, write_exr_channels

    chans = read_exr_channels(out / "textures" / name)
    edit(chans)
    write_exr_channels(out / "textures" / name, chans)


@pytest.mark.parametrize(
    ("name", "edit", "message"),
    [
        ("weights.exr", lambda d: d["c01.w0"].__setitem__((3, 5), np.nan),
         r"weights\.exr: non-finite weight at texel \(row, col\) = \(3, 5\)"),
        ("weights.exr", lambda d: d["c00.w0"].__setitem__((0, 2), -0.5),
         r"weights\.exr: negative weight at texel \(row, col\) = \(0, 2\)"),
        ("normal.exr", lambda d: d["G"].__setitem__((7, 1), np.inf),
         r"normal\.exr: non-finite normal at texel \(row, col\) = \(7, 1\)"),
        ("normal.exr", lambda d: d["B"].__setitem__((2, 9), 0.5),
         r"normal\.exr: normal is not a unit vector .* \(row, col\) = \(2, 9\)"),
        ("cluster.exr", lambda d: d["Y"].__setitem__((4, 4), np.nan),
         r"cluster\.exr: cluster index is not an integer at texel \(row, col\) = \(4, 4\)"),
        ("cluster.exr", lambda d: d["Y"].__setitem__((5, 6), 0.5),
         r"cluster\.exr: cluster index is not an integer at texel \(row, col\) = \(5, 6\)"),
        ("cluster.exr", lambda d: d["Y"].__setitem__((1, 1), 2.0),
         r"cluster\.exr: cluster index outside \[-1, 2\) at texel \(row, col\) = \(1, 1\)"),
        ("cluster.exr", lambda d: d["Y"].__setitem__((8, 8), -1.0),
         r"cluster\.exr: atlas texel \(coverage > 0\) without cluster .* = \(8, 8\)"),
        ("coverage.exr", lambda d: d["Y"].__setitem__((6, 3), np.nan),
         r"coverage\.exr: coverage code not 0, 1 or 2 at texel \(row, col\) = \(6, 3\)"),
        ("weights.exr", lambda d: d.__setitem__("c02.w0", d["c00.w0"]),
         r"weights\.exr: needs channels .*unexpected \['c02\.w0'\]"),
        ("weights.exr", lambda d: d.pop("c01.w0"), r"weights\.exr: needs .*missing \['c01\.w0'\]"),
        ("normal.exr", lambda d: d.update({c: np.ones((16, 8), np.float32) for c in "RGB"}),
         r"normal\.exr: size \(16, 8\) \(rows, cols\) does not match texture_size 16"),
    ],
)  # fmt: skip
def test_load_names_the_file_and_first_bad_texel(tmp_path, name, edit, message):
    _, out = _saved_face_model(tmp_path)
    Model.load(out)  # valid before the edit
    _rewrite(out, name, edit)
    with pytest.raises(InputError, match=message):
        Model.load(out)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(texture_size=10**9), r"'texture_size' must be an integer in \[1, "),
        (lambda d: d.update(texture_size=True), r"'texture_size' must be an integer"),
        (lambda d: d["clusters"][1]["basis"][0].update(rho_d=[0.1, -0.2, 0.1]),
         r"clusters\[1\]\.basis\[0\]\.rho_d: must be >= 0"),
        (lambda d: d["clusters"][0]["basis"][0]["lobes"][0].update(N=[1.0, float("nan"), 1]),
         r"clusters\[0\]\.basis\[0\]\.lobes\[0\]\.N: values must be finite"),
        (lambda d: d["clusters"][1]["basis"][0]["lobes"].append(
            d["clusters"][1]["basis"][0]["lobes"][0]), r"clusters\[1\]\.basis\[0\]: 2 lobes"),
        (lambda d: d.update(lobes=3), r"'lobes' is 3, the clusters give 1"),
        (lambda d: d.update(rms={"P": "x"}), r"'rms'\.P: expected a finite number"),
        (lambda d: d.update(provenance=[]), r"'provenance' must be an object"),
    ],
)  # fmt: skip
def test_load_checks_model_json(tmp_path, edit, message):
    _, out = _saved_face_model(tmp_path)
    doc = json.loads((out / "model.json").read_text())
    edit(doc)
    (out / "model.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"model\.json: .*" + message):
        Model.load(out)


def test_load_checks_texture_size_against_the_exr_header(tmp_path):
    _, out = _saved_face_model(tmp_path)
    doc = json.loads((out / "model.json").read_text())
    doc["texture_size"] = 8
    (out / "model.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"weights\.exr: size \(16, 16\) .* texture_size 8"):
        Model.load(out)


def test_load_reports_a_truncated_texture(tmp_path):
    _, out = _saved_face_model(tmp_path)
    f = out / "textures" / "normal.exr"
    f.write_bytes(f.read_bytes()[:200])
    with pytest.raises(InputError, match=r"normal\.exr: cannot read EXR"):
        Model.load(out)


def test_corner_groups_equal_numpys_unique_rows():
    """The lexsort grouping of corners numbers them as np.unique(axis=0) does, -0.0 and
    0.0 in one group."""
    from lumitexel.model import _corner_groups

    rng = np.random.default_rng(3)
    vertex = rng.integers(0, 50, 4000)
    uv = np.round(rng.integers(0, 8, (4000, 2)) / 8.0, 9)
    uv[:40, 0] = -0.0
    uv[40:80, 0] = 0.0
    key = np.concatenate([vertex[:, None].astype(np.float64), uv], axis=1)
    want = np.unique(key, axis=0, return_inverse=True)[1].ravel()
    np.testing.assert_array_equal(_corner_groups(vertex, uv), want)


# ------------------------------------------------------------------ normal filter
def _filter_brute(points, m, n, sigma):
    """filter_normals by its definition, one point at a time (an independent loop)."""
    out = np.empty_like(n)
    for a in range(len(points)):
        acc, wsum = np.zeros(3), 0.0
        for b in range(len(points)):
            d2 = float(np.sum((points[a] - points[b]) ** 2))
            if a != b and (d2 >= (3 * sigma) ** 2 or m[a] @ m[b] < 0.5):
                continue
            w = 1.0 if a == b else np.exp(-0.5 * d2 / sigma**2)
            acc += w * (n[b] - (n[b] @ m[b]) * m[b])
            wsum += w
        p = acc / wsum
        p -= (p @ m[a]) * m[a]
        v = np.sqrt(max(1 - p @ p, 0.0)) * m[a] + p
        out[a] = v / np.linalg.norm(v)
    return out


def _unit(a):
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def test_filter_normals_matches_its_definition():
    """Random points on a bent sheet with random perturbations: the vectorized filter
    equals the point-by-point sum of its definition to rounding."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 6, (300, 2))
    pts = np.c_[xy, 0.3 * np.sin(xy[:, 0])]
    m = _unit(np.c_[-0.3 * np.cos(xy[:, 0]), np.zeros(300), np.ones(300)])
    n = _unit(m + 0.1 * rng.normal(size=(300, 3)))
    got = filter_normals(pts, m, n, 0.7)
    np.testing.assert_allclose(got, _filter_brute(pts, m, n, 0.7), atol=1e-12)
    np.testing.assert_array_equal(filter_normals(pts, m, n, 0.0), n)
    # each point's sum runs in a fixed order: one thread gives the same bits
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        np.testing.assert_array_equal(filter_normals(pts, m, n, 0.7), got)
    finally:
        numba.set_num_threads(threads)
    # a grid of many cells (sigma small against the sheet) and of one cell (large)
    for sigma in (0.05, 0.2, 5.0):
        np.testing.assert_allclose(filter_normals(pts, m, n, sigma),
                                   _filter_brute(pts, m, n, sigma), atol=1e-12)  # fmt: skip


def test_filter_normals_keeps_a_crease_and_lowers_noise():
    """A 90-degree crease whose fitted normals are its mesh normals stays exact (the
    filter averages perturbations, not normals); noise of 2 degrees on a plane falls
    by ``sqrt(sum w^2) / sum w`` (a 2-D Gaussian of sigma = 1 spacing: about 0.28;
    measured 0.24-0.33 over five seeds, so below half)."""
    g = np.arange(20.0)
    u, v = [a.ravel() for a in np.meshgrid(g, g)]
    floor = np.c_[u, v, np.zeros_like(u)]
    wall = np.c_[u, np.zeros_like(u), v + 1.0]
    pts = np.r_[floor, wall]
    m = np.r_[np.tile([0.0, 0.0, 1.0], (400, 1)), np.tile([0.0, -1.0, 0.0], (400, 1))]
    np.testing.assert_allclose(filter_normals(pts, m, m, 1.5), m, atol=1e-15)
    rng = np.random.default_rng(0)
    noisy = _unit(floor * 0 + [0.0, 0.0, 1.0] + np.c_[np.radians(2.0) * rng.normal(size=(400, 2)),
                                                        np.zeros(400)])  # fmt: skip
    before = np.degrees(np.arccos(np.clip(noisy[:, 2], -1, 1))).mean()
    after = filter_normals(floor, m[:400], noisy, 1.0)
    inner = (u > 2) & (u < 17) & (v > 2) & (v < 17)  # away from the grid's edge
    assert np.degrees(np.arccos(np.clip(after[inner, 2], -1, 1))).mean() < 0.5 * before


def test_bake_with_a_normal_filter_changes_only_the_normal_map(baked):
    """The filter (here 1 texel) moves the covered texels' normals and nothing else; 0
    is the unfiltered bake, bit for bit."""
    lt, sv, model, _ = baked
    size = model.normal.shape[0]
    filt = build_model(lt, sv, model.mesh, size, normal_filter=1.0)
    np.testing.assert_array_equal(filt.weights, model.weights)
    np.testing.assert_array_equal(filt.coverage, model.coverage)
    cov = model.coverage == COVERED
    assert np.abs(filt.normal[cov] - model.normal[cov]).max() > 1e-2
    off = build_model(lt, sv, model.mesh, size, normal_filter=0.0)
    np.testing.assert_array_equal(off.normal, model.normal)


@pytest.mark.parametrize("bad", ["bogus", -1, "nan", 4])
def test_normal_filter_option_names_its_values(bad):
    from lumitexel.options import BakeOptions, ModelOptions, ReconstructConfig

    with pytest.raises(InputError, match="normal_filter"):
        BakeOptions(normal_filter=bad)
    assert BakeOptions().normal_filter == "auto"
    assert ModelOptions(normal_filter=" AUTO ").normal_filter == "auto"
    assert ReconstructConfig(normal_filter=1.5).model.normal_filter == "1.5"
    assert BakeOptions(normal_filter=0).normal_filter == "0"


def test_bake_of_a_tinted_fit_gives_every_texel_the_tinted_blend(baked):
    """A per-lumitexel tint (lumitexel.tint) bakes into ordinary textures: each texel's
    blend of the model's bases (lobes alone + three colour BRDFs, weights >= 0) equals
    ``sum_k t_k (lobes_k + tau rho_d,k)`` of its lumitexel, at random direction pairs."""
    from lumitexel.lumitexels import hemisphere_pairs

    lt, sv, _, _ = baked
    tau = np.random.default_rng(1).uniform(0.5, 1.5, (lt.n_lumitexels, 3))
    tinted = SVBRDF(sv.labels, sv.bases, sv.weights, normals=sv.normals, tint=tau)
    model = build_model(lt, tinted, baked[2].mesh, baked[2].texture_size)
    assert model.basis_size == 7 and np.all(model.weights >= 0)
    tx = np.rint(lt.texel).astype(np.int64)
    u, v = hemisphere_pairs(16)
    z = np.tile([0.0, 0.0, 1.0], (u.shape[0], 1))
    m = model.basis_size
    for i in np.random.default_rng(2).choice(lt.n_lumitexels, 25, replace=False):
        c = int(sv.labels[i])
        w = model.weights[tx[i, 1], tx[i, 0], c * m : (c + 1) * m].astype(np.float64)
        got = sum(wk * b.predict(u, v, z) for wk, b in zip(w, model.bases[c], strict=True))
        want = np.zeros_like(got)
        basis, t = sv.lumitexel_brdfs(i)
        for b, tk in zip(basis, t, strict=True):
            want += tk * (b.predict(u, v, z) + (tau[i] - 1.0) * b.rho_d * u[:, 2:3])
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)


def test_gltf_base_colour_of_a_tinted_fit_follows_the_tint(baked):
    """The glTF export's base colour (per-basis fits blended by the weights) of a tinted
    fit: close to the untinted fit's times the tint (median relative difference under 6 %
    per channel; the per-basis glTF fits of a basis's lobes alone and of a diffuse colour
    do not add up exactly to the fit of the whole basis)."""
    from lumitexel.export import material_maps

    lt, sv, model, _ = baked
    red = Lafortune.modified_phong(np.array([0.5, 0.15, 0.1]) / 3.2, [30.0], ks=0.2)
    blue = Lafortune.modified_phong(np.array([0.1, 0.2, 0.5]) / 3.2, [10.0], ks=0.2)
    tau = np.random.default_rng(1).uniform(0.5, 1.5, (lt.n_lumitexels, 3))
    tx = np.rint(lt.texel).astype(np.int64)
    base = []
    for tint in (None, tau):
        fit = SVBRDF(sv.labels, [[red, red], [blue, blue]], sv.weights, tint=tint)
        maps = material_maps(build_model(lt, fit, model.mesh, model.texture_size))
        base.append(maps["base"][tx[:, 1], tx[:, 0]])
    rel = np.abs(base[1] / (base[0] * tau) - 1.0)
    assert np.all(np.median(rel, axis=0) < 0.06), np.median(rel, axis=0)
