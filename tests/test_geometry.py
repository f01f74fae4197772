"""lumitexel.geometry against closed forms and other libraries (OpenCV, trimesh, numpy).

Cameras: the OpenCV pinhole + Brown-Conrady model written out in numpy, and
``cv2.projectPoints`` with a rotation vector from scipy.  Ray casting: planes and spheres
in closed form, and a float64 Moller-Trumbore ray-triangle test in numpy.  Mesh IO:
trimesh's OBJ reader.  Atlases: point-in-triangle counts on a grid of sample points.
"""

import math

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from lumitexel.capture import Camera
from lumitexel.errors import InputError
from lumitexel.geometry import (
    Mesh,
    Raycaster,
    atlas_uvs,
    camera_rays,
    project_points,
    rasterize_atlas,
    read_obj,
    triangle_atlas,
    write_obj,
)

CAM = Camera("opencv", 640, 480, fx=800.0, fy=780.0, cx=319.5, cy=241.0)
CAM_DIST = Camera("opencv", 640, 480, fx=800.0, fy=780.0, cx=319.5, cy=241.0,
                  k1=-0.12, k2=0.03, p1=0.001, p2=-0.0015, k3=0.002)  # fmt: skip


def _pose(seed=0):
    """A random rigid world_to_camera (4x4) that sees the unit cube around the origin."""
    rng = np.random.default_rng(seed)
    r = Rotation.random(random_state=seed).as_matrix()
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = [0.1, -0.2, 6.0] + 0.1 * rng.normal(size=3)  # origin about 6 in front
    return m


def _opencv_model(cam, w2c, pts):
    """The OpenCV camera model written out (docs of cv::projectPoints)."""
    xc = pts @ w2c[:3, :3].T + w2c[:3, 3]
    x, y = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    r2 = x * x + y * y
    radial = 1 + cam.k1 * r2 + cam.k2 * r2**2 + cam.k3 * r2**3
    xd = x * radial + 2 * cam.p1 * x * y + cam.p2 * (r2 + 2 * x * x)
    yd = y * radial + cam.p1 * (r2 + 2 * y * y) + 2 * cam.p2 * x * y
    return np.stack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy], axis=1), xc[:, 2]


@pytest.mark.parametrize("cam", [CAM, CAM_DIST], ids=["pinhole", "distorted"])
def test_project_points_is_the_opencv_model(cam):
    w2c = _pose(1)
    pts = np.random.default_rng(2).uniform(-1, 1, (200, 3))
    uv, z = project_points(cam, w2c, pts)
    want, zw = _opencv_model(cam, w2c, pts)
    # float64 throughout: agreement to rounding (pixel coordinates ~ 1e3, so 1e-9 px)
    np.testing.assert_allclose(uv, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(z, zw, rtol=1e-14)
    rvec = Rotation.from_matrix(w2c[:3, :3]).as_rotvec()  # not cv2.Rodrigues
    cv_uv, _ = cv2.projectPoints(pts[:, None], rvec, w2c[:3, 3], cam.matrix, cam.distortion)
    np.testing.assert_allclose(uv, cv_uv.reshape(-1, 2), rtol=0, atol=1e-8)


@pytest.mark.parametrize("cam", [CAM, CAM_DIST], ids=["pinhole", "distorted"])
def test_project_points_is_opencv_bit_for_bit(cam):
    """project_points runs the OpenCV model in numpy (about 10x faster on 10^5 points);
    it gives cv2.projectPoints' pixel coordinates exactly, so no sample moves."""
    cv_calls = []
    real = cv2.projectPoints
    rng = np.random.default_rng(7)
    for seed in range(8):
        w2c = _pose(seed)
        pts = np.random.default_rng(seed).uniform(-1, 1, (5000, 3))
        pts[0] = -w2c[:3, :3].T @ w2c[:3, 3]  # the camera centre: z = 0
        rvec, _ = cv2.Rodrigues(w2c[:3, :3])
        dist = cam.distortion * rng.uniform(0.5, 2.0, 5)  # other coefficients each time
        c = Camera(cam.model, cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, *dist)
        want, _ = real(pts[:, None], rvec, w2c[:3, 3], c.matrix, c.distortion)
        try:
            cv2.projectPoints = lambda *a, **k: cv_calls.append(1) or real(*a, **k)
            uv, _ = project_points(c, w2c, pts)
        finally:
            cv2.projectPoints = real
        np.testing.assert_array_equal(uv, want.reshape(-1, 2))
    assert not cv_calls  # the numpy path ran


def test_pixel_centres_are_at_integer_coordinates():
    w2c = np.eye(4)
    # the principal point is a pixel coordinate: the optical axis lands exactly on (cx, cy)
    uv, z = project_points(CAM, w2c, [[0.0, 0.0, 3.0]])
    np.testing.assert_allclose(uv, [[CAM.cx, CAM.cy]], atol=1e-12)
    assert z[0] == 3.0
    # the ray through pixel (0, 0) is the ray to the centre of the top-left pixel:
    # x_n = (0 - cx) / fx, no half-pixel shift; +y points down the image
    org, d = camera_rays(CAM, w2c, [[0.0, 0.0], [CAM.cx, CAM.cy]])
    np.testing.assert_allclose(org, 0.0, atol=1e-15)
    want = np.array([-CAM.cx / CAM.fx, -CAM.cy / CAM.fy, 1.0])
    np.testing.assert_allclose(d[0], want / np.linalg.norm(want), atol=1e-12)
    np.testing.assert_allclose(d[1], [0, 0, 1], atol=1e-12)


@pytest.mark.parametrize("cam", [CAM, CAM_DIST], ids=["pinhole", "distorted"])
def test_camera_rays_invert_the_projection(cam):
    w2c = _pose(3)
    rng = np.random.default_rng(4)
    pix = np.stack([rng.uniform(0, cam.width - 1, 300), rng.uniform(0, cam.height - 1, 300)], 1)
    org, d = camera_rays(cam, w2c, pix)
    centre = -w2c[:3, :3].T @ w2c[:3, 3]
    np.testing.assert_allclose(org, np.broadcast_to(centre, org.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    depth = rng.uniform(2, 10, 300)
    pts = org + depth[:, None] * d
    uv, z = _opencv_model(cam, w2c, pts)
    assert np.all(z > 0)  # rays go forward (+z of the camera)
    # pinhole: exact to rounding.  Distorted: cv2.undistortPoints iterates a fixed number
    # of times; with |k1| = 0.12 out to the image corners the residual stays far below
    # 1e-4 px (measured 3e-6 px).
    atol = 1e-8 if cam is CAM else 1e-4
    np.testing.assert_allclose(uv, pix, rtol=0, atol=atol)


def test_camera_rays_look_at_a_known_point():
    from lumitexel.studio import look_at

    w2c = look_at([3.0, -4.0, 2.0], [0.0, 0.0, 0.5])
    uv, z = project_points(CAM, w2c, [[0.0, 0.0, 0.5]])
    np.testing.assert_allclose(uv, [[CAM.cx, CAM.cy]], atol=1e-9)
    np.testing.assert_allclose(z, [math.sqrt(9 + 16 + 1.5**2)], rtol=1e-12)
    org, d = camera_rays(CAM, w2c, uv)
    np.testing.assert_allclose(org[0], [3.0, -4.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(org[0] + z[0] * d[0], [0.0, 0.0, 0.5], atol=1e-9)


def _icosphere(radius=1.0, sub=3, centre=(0.0, 0.0, 0.0)):
    tm = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    return Mesh(tm.vertices + np.asarray(centre), tm.faces)


def test_ray_plane_hits_match_the_closed_form():
    z0 = 0.3
    v = np.array([[-2, -2, z0], [2, -2, z0], [2, 2, z0], [-2, 2, z0]], float)
    mesh = Mesh(v, [[0, 1, 2], [0, 2, 3]])
    rc = Raycaster(mesh)
    rng = np.random.default_rng(5)
    o = np.column_stack([rng.uniform(-1, 1, (500, 2)), rng.uniform(1, 4, 500)])
    target = np.column_stack([rng.uniform(-1.5, 1.5, (500, 2)), np.full(500, z0)])
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, face, bary = rc.intersect(o, d)
    t_exact = (z0 - o[:, 2]) / d[:, 2]
    assert np.all(face >= 0)
    # Embree works in float32 on the mesh scaled to unit size (here 4 sqrt 2): the
    # distance is good to a few float32 ulps of the ray length, ~1e-6 of the mesh size
    np.testing.assert_allclose(t, t_exact, rtol=0, atol=2e-6 * mesh.scale)
    # the barycentrics follow the Embree convention that interpolate_points uses
    np.testing.assert_allclose(mesh.interpolate_points(face, bary), target, atol=2e-6 * 6)
    # upward rays and rays beside the square miss
    t2, f2, _ = rc.intersect([[0, 0, 1.0], [3.0, 0, 1.0]], [[0, 0, 1.0], [0, 0, -1.0]])
    assert np.all(f2 == -1) and np.all(np.isinf(t2))
    occ = rc.occluded(o[:2], d[:2], [t_exact[0] - 1e-3, t_exact[1] + 1e-3])
    np.testing.assert_array_equal(occ, [False, True])


def test_many_rays_on_threads_equal_one_thread():
    """Above ``PARALLEL_RAYS`` rays per thread the casts run in contiguous parts on
    threads: the same hits, bit for bit, as numba's thread count 1 (one Embree call);
    misses included."""
    import numba

    from lumitexel.geometry import PARALLEL_RAYS

    if numba.get_num_threads() < 2:
        pytest.skip("one thread: the threaded casts are not taken")
    rc = Raycaster(_icosphere(1.0, sub=4))
    k = 3 * PARALLEL_RAYS + 17
    rng = np.random.default_rng(8)
    o = np.tile([0.0, 0.0, 3.0], (k, 1)) + 0.01 * rng.normal(size=(k, 3))
    d = np.c_[0.5 * rng.normal(size=(k, 2)), -np.ones(k)]  # about a third miss
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        one = rc.intersect(o, d)
    finally:
        numba.set_num_threads(threads)
    many = rc.intersect(o, d)
    assert 0 < np.mean(one[1] < 0) < 0.9
    for a, b in zip(one, many, strict=True):
        np.testing.assert_array_equal(a, b)


def test_ray_sphere_hits_bracketed_by_the_closed_form():
    r, c = 1.7, np.array([0.4, -0.2, 0.9])
    mesh = _icosphere(r, sub=4, centre=c)
    rc = Raycaster(mesh)
    rng = np.random.default_rng(6)
    o = c + 5.0 * Rotation.random(400, random_state=7).apply([0, 0, 1.0])
    aim = c + rng.uniform(-0.6, 0.6, (400, 3))  # rays hit the sphere well inside its rim
    d = (aim - o) / np.linalg.norm(aim - o, axis=1, keepdims=True)
    t, face, bary = rc.intersect(o, d)
    assert np.all(face >= 0)
    # analytic first hit of the sphere |o + t d - c| = r
    oc = o - c
    b = np.einsum("ij,ij->i", oc, d)
    t_sphere = -b - np.sqrt(b * b - (np.einsum("ij,ij->i", oc, oc) - r * r))
    # the inscribed polyhedron lies between the sphere and the sphere of radius h_min
    # (closest face plane); a ray crossing the shell at incidence cos_i travels at most
    # (r - h_min) / cos_i further; float32 adds ~1e-6 of the size
    fn = mesh.face_normals()
    h_min = np.min(np.abs(np.einsum("ij,ij->i", fn, mesh.vertices[mesh.faces[:, 0]] - c)))
    p_sphere = o + t_sphere[:, None] * d
    cos_i = -np.einsum("ij,ij->i", d, (p_sphere - c) / r)
    slack = 2e-6 * mesh.scale
    assert np.all(t >= t_sphere - slack)
    assert np.all(t - t_sphere <= (r - h_min) / cos_i + slack)
    hit = mesh.interpolate_points(face, bary)
    np.testing.assert_allclose(hit, o + t[:, None] * d, atol=slack)
    rad = np.linalg.norm(hit - c, axis=1)
    assert np.all(rad <= r + slack) and np.all(rad >= h_min - slack)


def _moller_trumbore(o, d, tri):
    """Nearest hit distance and triangle of each ray, float64 (Moller & Trumbore 1997)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = b - a, c - a
    t_best = np.full(len(o), np.inf)
    f_best = np.full(len(o), -1)
    for i in range(len(o)):
        p = np.cross(d[i], e2)
        det = np.einsum("ij,ij->i", e1, p)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = o[i] - a
            u = np.einsum("ij,ij->i", s, p) * inv
            q = np.cross(s, e1)
            v = (q @ d[i]) * inv
            t = np.einsum("ij,ij->i", e2, q) * inv
        ok = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        if ok.any():
            j = np.flatnonzero(ok)[np.argmin(t[ok])]
            t_best[i], f_best[i] = t[j], j
    return t_best, f_best


def test_ray_hits_equal_an_independent_ray_triangle_test():
    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35)
    mesh = Mesh(tm.vertices, tm.faces)
    rng = np.random.default_rng(8)
    o = rng.uniform(-2, 2, (300, 3))
    o[:, 2] = 2.5
    d = np.column_stack([rng.normal(0, 0.2, (300, 2)), -np.ones(300)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, face, _ = Raycaster(mesh).intersect(o, d)
    t_ref, f_ref = _moller_trumbore(o, d, mesh.vertices[mesh.faces])
    hits = np.isfinite(t_ref)
    assert 50 < hits.sum() < 300  # some rays pass through the hole or beside the torus
    # rays grazing a silhouette edge may hit in one and miss in the other (float32 vs 64)
    agree = (face >= 0) == hits
    assert agree.mean() > 0.98
    both = agree & hits
    np.testing.assert_allclose(t[both], t_ref[both], rtol=0, atol=2e-6 * mesh.scale)
    assert (face[both] == f_ref[both]).mean() > 0.98  # (ties on shared edges aside)


def test_interpolated_normals_of_a_sphere():
    r = 2.0
    tm = trimesh.creation.icosphere(subdivisions=3, radius=r)
    rng = np.random.default_rng(9)
    face = rng.integers(0, len(tm.faces), 500)
    uv = rng.random((500, 2))
    flip = uv.sum(1) > 1
    uv[flip] = 1 - uv[flip]
    # with the exact radial vertex normals n_i = v_i / r, the interpolated normal is the
    # normalised barycentric point: exactly the radial direction through it
    exact = Mesh(tm.vertices, tm.faces, tm.vertices / r)
    p = exact.interpolate_points(face, uv)
    np.testing.assert_allclose(exact.interpolate_normals(face, uv), p / np.linalg.norm(p, axis=1,
                               keepdims=True), atol=1e-12)  # fmt: skip
    # the computed (area-weighted) vertex normals of an icosphere are nearly radial; the
    # interpolated normal then is within a fraction of the facet angle (~4.6 deg at level 3)
    # of the analytic sphere normal at the point
    mesh = Mesh(tm.vertices, tm.faces)
    np.testing.assert_allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0, atol=1e-12)
    cos_v = np.sum(mesh.vertex_normals * tm.vertices / r, 1)
    assert np.degrees(np.arccos(np.clip(cos_v, -1, 1))).max() < 1.0  # measured 0.68 deg
    n = mesh.interpolate_normals(face, uv)
    ang = np.degrees(np.arccos(np.clip(np.sum(n * p / np.linalg.norm(p, axis=1)[:, None], 1),
                                       -1, 1)))  # fmt: skip
    assert ang.max() < 1.0
    # face normals point outwards (counter-clockwise winding)
    c = tm.vertices[tm.faces].mean(1)
    assert np.all(np.einsum("ij,ij->i", mesh.face_normals(), c) > 0)


def test_obj_round_trip_and_trimesh_reads_it(tmp_path):
    tm = trimesh.creation.icosphere(subdivisions=2)
    uv = triangle_atlas(len(tm.faces))
    mesh = Mesh(tm.vertices, tm.faces, None, uv)
    path = write_obj(tmp_path / "m.obj", mesh, comments=["made by a test", "second"])
    text = path.read_text()
    assert text.startswith("# made by a test\n# second\n")
    # shared UV pairs are written once
    assert sum(line.startswith("vt ") for line in text.splitlines()) == len(
        np.unique(uv.reshape(-1, 2), axis=0)
    )
    back = read_obj(path)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    # %.9g of coordinates of size ~1: 1e-9 relative; normals %.7g
    np.testing.assert_allclose(back.vertices, mesh.vertices, rtol=0, atol=1e-8)
    np.testing.assert_allclose(back.vertex_normals, mesh.vertex_normals, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.face_uvs, mesh.face_uvs, rtol=0, atol=1e-8)
    # another reader: trimesh sees the same triangles and per-corner UVs
    other = trimesh.load(path, process=False)
    assert len(other.faces) == len(mesh.faces)
    np.testing.assert_allclose(other.vertices[other.faces], mesh.vertices[mesh.faces], atol=1e-8)
    np.testing.assert_allclose(other.visual.uv[other.faces], uv, atol=1e-8)
    # without UVs
    plain = read_obj(write_obj(tmp_path / "p.obj", Mesh(tm.vertices, tm.faces)))
    assert plain.face_uvs is None
    np.testing.assert_array_equal(plain.faces, tm.faces)


def test_write_obj_text_equals_a_row_by_row_formatting(tmp_path):
    """write_obj formats each block with one %-operation; the text equals the plain
    per-row formatting (f-strings, 1-based indices, UV pairs numbered as np.unique)."""
    tm = trimesh.creation.icosphere(subdivisions=2)
    uv = triangle_atlas(len(tm.faces))
    mesh = Mesh(tm.vertices * [1.0, -2.5e-3, 3e4], tm.faces, None, uv)
    text = write_obj(tmp_path / "m.obj", mesh, comments=["c"]).read_text()
    ref = ["# c"] + [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in mesh.vertices]
    ref += [f"vn {x:.7g} {y:.7g} {z:.7g}" for x, y, z in mesh.vertex_normals]
    pairs, inv = np.unique(uv.reshape(-1, 2), axis=0, return_inverse=True)
    ref += [f"vt {a:.9g} {b:.9g}" for a, b in pairs]
    t = inv.reshape(-1, 3) + 1
    ref += [" ".join(["f"] + [f"{v + 1}/{ti}/{v + 1}" for v, ti in zip(fv, ft, strict=True)])
            for fv, ft in zip(mesh.faces, t, strict=True)]  # fmt: skip
    assert text == "\n".join(ref) + "\n"
    plain = write_obj(tmp_path / "p.obj", Mesh(tm.vertices, tm.faces)).read_text()
    faces = [line for line in plain.splitlines() if line.startswith("f ")]
    assert faces == [" ".join(["f"] + [f"{v + 1}//{v + 1}" for v in fv]) for fv in tm.faces]


def test_read_obj_fast_path_equals_the_line_parser(tmp_path):
    """write_obj's layout is parsed by numpy (``_read_obj_fast``); every array equals the
    line-by-line parser's, and a file in any other layout goes to the line parser."""
    from lumitexel.geometry import _read_obj_fast, _read_obj_lines

    tm = trimesh.creation.icosphere(subdivisions=2)
    for uv in (None, triangle_atlas(len(tm.faces))):  # the UV file's text is used below
        path = write_obj(tmp_path / "m.obj", Mesh(tm.vertices, tm.faces, None, uv), ["c"])
        text = path.read_text()
        fast, slow = _read_obj_fast(text), _read_obj_lines(path, text)
        assert fast is not None
        for a, b in zip(fast, slow, strict=True):
            b = np.asarray(b, dtype=np.asarray(a).dtype) if len(b) else np.empty(0)
            np.testing.assert_array_equal(np.asarray(a).reshape(b.shape), b)
    # other layouts: an object name, a quad among triangles, 3-component UVs, a bad number,
    # a vertex after the faces, a face without UVs among faces with them, a trailing space
    for extra in ("o name\n", "f 1/1/1 2/2/2 3/3/3 4/4/4\n", "vt 0 0 0\n", "v 0 0 x\n",
                  "v 0 0 0\n", "f 1//1 2//2 3//3\n", "f 1/1/1 2/2/2 3/3/3 \n"):  # fmt: skip
        assert _read_obj_fast(text + extra) is None
    # CR line ends, a tab, a comment inside the vertex block (its numbers are no vertex)
    assert _read_obj_fast(text.replace("\n", "\r\n")) is None
    assert _read_obj_fast(text.replace("v ", "v\t", 1)) is None
    first_v = text.index("\nv ") + 1
    assert _read_obj_fast(text[:first_v] + "v 1 2 3\n# 4 5 6\n" + text[first_v:]) is None
    # the layout without its last newline, and a non-ASCII comment: parsed, equal arrays
    for variant in (text.rstrip("\n"), "# réf ü\n" + text):
        fast, slow = _read_obj_fast(variant), _read_obj_lines(path, variant)
        assert fast is not None
        for a, b in zip(fast, slow, strict=True):
            np.testing.assert_array_equal(np.asarray(a).reshape(np.shape(b)), b)


def test_read_obj_errors_name_the_file_and_line(tmp_path):
    with pytest.raises(InputError, match=r"none\.obj: not found"):
        read_obj(tmp_path / "none.obj")
    bad = tmp_path / "quad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\n\nv 0 1 0\nv 1 1 0\nf 1 2 3 4\n")
    with pytest.raises(InputError, match=r"quad\.obj:6: cannot parse"):
        read_obj(bad)
    bad.write_text("v 0 0 x\n")
    with pytest.raises(InputError, match=r"quad\.obj:1"):
        read_obj(bad)
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/1\n")
    with pytest.raises(InputError, match=r"quad\.obj: faces with missing or out-of-range UV"):
        read_obj(bad)
    bad.write_text("# nothing\n")
    with pytest.raises(InputError, match=r"quad\.obj: no vertices or triangles"):
        read_obj(bad)


def _containment(uv, pts, eps=1e-9):
    """(len(pts),) number of atlas triangles whose interior contains each point."""
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    count = np.zeros(len(pts), np.int64)

    def cross(p, q, x):
        return (q[:, None, 0] - p[:, None, 0]) * (x[None, :, 1] - p[:, None, 1]) - (
            q[:, None, 1] - p[:, None, 1]
        ) * (x[None, :, 0] - p[:, None, 0])

    sign = np.sign(cross(a, b, c[:, :]).diagonal())[:, None]  # orientation of each triangle
    for lo in range(0, len(pts), 4096):
        x = pts[lo : lo + 4096]
        inside = (
            (sign * cross(a, b, x) > eps)
            & (sign * cross(b, c, x) > eps)
            & (sign * cross(c, a, x) > eps)
        )
        count[lo : lo + 4096] = inside.sum(0)
    return count


def _grid(n):
    g = (np.arange(n) + 0.5) / n
    return np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)


@pytest.mark.parametrize("m", [1, 2, 7, 50])
def test_triangle_atlas_in_unit_square_and_non_overlapping(m):
    uv = triangle_atlas(m)
    assert uv.shape == (m, 3, 2)
    assert uv.min() >= 0 and uv.max() <= 1
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    k = math.ceil(math.sqrt(m / 2))
    # every triangle is a right triangle of leg (1 - 3 g) / k with g = 0.1
    np.testing.assert_allclose(area, 0.5 * (0.7 / k) ** 2, rtol=1e-12)
    count = _containment(uv, _grid(256))
    assert count.max() == 1
    # every triangle covers its share of the samples (area * 256^2 up to the boundary)
    np.testing.assert_allclose(count.sum(), area.sum() * 256**2, rtol=0.1)


def test_rasterize_atlas_texel_centres():
    uv = triangle_atlas(20)
    size = 48
    face, bary, texel = rasterize_atlas(uv, size)
    centres = (texel + 0.5) / size  # (column, row) -> (u, v), row 0 at v = 0
    # barycentrics reproduce the texel centre in the atlas triangle
    p = (
        (1 - bary.sum(1, keepdims=True)) * uv[face, 0]
        + bary[:, :1] * uv[face, 1]
        + bary[:, 1:] * uv[face, 2]
    )
    np.testing.assert_allclose(p, centres, atol=1e-12)
    assert bary.min() >= 0 and bary.sum(1).max() <= 1
    # the same texels as an independent containment count of all texel centres
    count = _containment(uv, _grid(size), eps=0.0)
    grid_texels = np.flatnonzero(count > 0)
    np.testing.assert_array_equal(np.sort(texel[:, 1] * size + texel[:, 0]), grid_texels)


def test_atlas_uvs_keeps_own_uvs_and_xatlas_gives_a_valid_atlas():
    tm = trimesh.creation.icosphere(subdivisions=1)
    own = triangle_atlas(len(tm.faces))[::-1].copy()
    mesh = Mesh(tm.vertices, tm.faces, None, own)
    assert atlas_uvs(mesh) is mesh.face_uvs
    np.testing.assert_array_equal(mesh.face_uvs, own)
    # a mesh without UVs goes to xatlas: one UV triangle per face, face order kept
    cyl = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=12)
    bare = Mesh(cyl.vertices, cyl.faces)
    uv = atlas_uvs(bare)
    assert uv.shape == (len(cyl.faces), 3, 2) and bare.face_uvs is uv
    assert uv.min() >= 0 and uv.max() <= 1
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    assert np.all(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 0)  # none degenerate
    # charts do not overlap: no sample point lies inside two triangles (eps excludes
    # points on shared edges)
    assert _containment(uv, _grid(300), eps=1e-7).max() == 1
    # xatlas keeps the shape: UV areas proportional to the 3-D areas (within chart packing
    # scale, one factor for the whole atlas up to ~20 % distortion on this coarse cylinder)
    ratio = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) / cyl.area_faces
    assert ratio.max() / ratio.min() < 1.5


# ----------------------------------------------------------------- hardening (issue 17)
def test_degenerate_meshes_are_refused_naming_the_file(tmp_path):
    from lumitexel.geometry import load_mesh, read_obj

    f = np.array([[0, 1, 2], [0, 2, 3]])
    cases = {
        "point": np.full((4, 3), 0.25),
        "line": np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3.0]]),
        "nan": np.array([[0, 0, 0], [1, 0, 0], [1, 1, np.nan], [0, 1, 0.0]]),
    }
    for name, v in cases.items():
        path = tmp_path / f"{name}.obj"
        lines = [f"v {a!r} {b!r} {c!r}" for a, b, c in v.tolist()]
        path.write_text("\n".join(lines + [f"f {a} {b} {c}" for a, b, c in (f + 1).tolist()]))
        for reader in (load_mesh, read_obj):
            with pytest.raises(InputError, match=rf"{name}\.obj: (degenerate|.*non-finite)"):
                reader(path)


def test_unreferenced_vertices_are_dropped_and_ignored_by_the_tolerances(tmp_path):
    from lumitexel.geometry import Mesh, Raycaster, load_mesh

    ico = _icosphere(sub=2)
    v, f = ico.vertices, ico.faces
    far = np.vstack([v, np.full((10, 3), 1000.0)])
    tm = trimesh.Trimesh(far, f, process=False)
    path = tmp_path / "far.ply"
    path.write_bytes(tm.export(file_type="ply"))
    m = load_mesh(path)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_allclose(m.vertices, v.astype(np.float32))
    a, b = Mesh(v, f), Mesh(far, f)  # built directly: bounds from the used vertices only
    assert a.scale == b.scale == pytest.approx(2 * math.sqrt(3) * v.max(), rel=1e-12)
    assert Raycaster(a).size == Raycaster(b).size and Raycaster(b).centre == pytest.approx(0)


def test_xatlas_gets_a_normalized_mesh_and_non_finite_uvs_fall_back(monkeypatch):
    import lumitexel.geometry as geo

    ico = _icosphere(sub=2)
    v, f = ico.vertices, ico.faces
    for s, o in ((1e-6, 0.0), (1.0, 1e6), (1e-3, -3e5)):
        mesh = geo.Mesh(s * v + o, f)
        uv = geo._xatlas(mesh)
        assert uv is not None and np.isfinite(uv).all() and uv.min() >= 0 and uv.max() <= 1
        local = geo._unit_vertices(mesh)
        d = np.linalg.norm(local.max(0) - local.min(0))
        assert 2 <= d < 4 and np.abs(local.max(0) + local.min(0)).max() < 1e-6
    # a unit mesh at the origin goes in as its float32 vertices (atlas unchanged)
    np.testing.assert_array_equal(geo._unit_vertices(geo.Mesh(v, f)), v.astype(np.float32))
    monkeypatch.setattr(geo, "_XATLAS_SCRIPT", geo._XATLAS_SCRIPT.replace(
        "uvs=np.asarray(uvs)", "uvs=np.asarray(uvs) * np.nan"))  # fmt: skip
    mesh = geo.Mesh(v, f)
    assert geo._xatlas(mesh) is None
    with pytest.warns(UserWarning, match="xatlas failed"):
        uv = geo.atlas_uvs(mesh)
    np.testing.assert_array_equal(uv, geo.triangle_atlas(len(f)))
    bad = geo.Mesh(v, f, face_uvs=np.full((len(f), 3, 2), np.nan))
    with pytest.raises(InputError, match="non-finite texture coordinates"):
        geo.atlas_uvs(bad)


def test_scatter_add_is_np_add_at_bit_for_bit():
    """scatter_add (np.bincount per column) adds in the same order as np.add.at."""
    from lumitexel.geometry import scatter_add

    rng = np.random.default_rng(3)
    index = rng.integers(0, 50, 4000)
    values = rng.normal(size=(4000, 3)) * 10.0 ** rng.integers(-8, 8, (4000, 1))
    want = np.zeros((60, 3))
    np.add.at(want, index, values)
    np.testing.assert_array_equal(scatter_add(index, values, 60), want)
    want1 = np.zeros(60)
    np.add.at(want1, index, values[:, 0])
    np.testing.assert_array_equal(scatter_add(index, values[:, 0], 60), want1)
