"""``lumitexel view``: the bundle, the server (no path traversal) and, in headless
Chromium (Debian's ``chromium``, driven by Playwright), the page against
:class:`lumitexel.render.ModelRenderer` in linear radiance (docs/viewer.md)."""

from __future__ import annotations

import base64
import http.client
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from lumitexel import Lafortune
from lumitexel.capture import Camera
from lumitexel.geometry import Mesh, atlas_uvs
from lumitexel.model import Model, face_model
from lumitexel.render import ModelRenderer
from lumitexel.studio import look_at
from lumitexel.viewer import (
    ASSETS,
    PALETTE,
    build_bundle,
    export_bundle,
    fragment,
    make_server,
    url_of,
)

#: Debian's Chromium (never a downloaded browser); LUMITEXEL_CHROMIUM names another
CHROMIUM = Path(os.environ.get("LUMITEXEL_CHROMIUM", "/usr/bin/chromium"))
W, H, FOV = 200, 150, 40.0
EYE, LIGHT, INTENSITY = (2.6, 1.1, 1.3), (2.0, -1.5, 2.2), 12.0


# ------------------------------------------------------------------ the model
def _model(size=128) -> Model:
    """Two clusters of two basis BRDFs each, weights varying over the surface and a
    bumpy normal map, on an icosphere (convex: no cast shadows)."""
    tm = trimesh.creation.icosphere(subdivisions=4)
    mesh = Mesh(tm.vertices, tm.faces, tm.vertices)
    mesh.face_uvs = atlas_uvs(mesh)
    labels = (tm.vertices[tm.faces].mean(axis=1)[:, 2] < 0).astype(np.int64)
    base = face_model(mesh, [Lafortune.modified_phong([0.1, 0.1, 0.1], [1.0])] * 2, labels, size)
    bases = [
        [Lafortune.modified_phong([0.35, 0.20, 0.10], [30.0]),
         Lafortune.modified_phong([0.05, 0.25, 0.30], [8.0], ks=0.5)],
        [Lafortune.modified_phong([0.10, 0.15, 0.45], [60.0]),
         Lafortune.modified_phong([0.30, 0.30, 0.05], [4.0])],
    ]  # fmt: skip
    s = size
    v, u = np.mgrid[0:s, 0:s] + 0.5
    a = 0.5 + 0.5 * np.sin(2 * np.pi * 3 * u / s) * np.cos(2 * np.pi * 2 * v / s)
    own = base.weights.argmax(axis=2)  # the cluster of each texel (gutters too)
    w = np.zeros((s, s, 4), np.float32)
    for c in range(2):
        w[..., 2 * c] = np.where(own == c, a, 0.0)
        w[..., 2 * c + 1] = np.where(own == c, 1.0 - a, 0.0)
    tn = np.stack([0.25 * np.sin(2 * np.pi * 10 * u / s), 0.25 * np.cos(2 * np.pi * 7 * v / s),
                   np.ones_like(u)], axis=-1)  # fmt: skip
    tn /= np.linalg.norm(tn, axis=2, keepdims=True)
    return Model(mesh, bases, w, base.cluster, tn.astype(np.float32), base.coverage)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("viewer") / "model"
    _model().save(d)
    return d


@pytest.fixture(scope="module")
def bundle(model_dir):
    return build_bundle(Model.load(model_dir), title="test")


def _reference(model_dir):
    model = Model.load(model_dir)
    f = 0.5 * W / np.tan(np.radians(FOV) / 2)
    cam = Camera("PINHOLE", W, H, f, f, (W - 1) / 2, (H - 1) / 2)
    target = model.mesh.vertices.mean(axis=0)
    res = ModelRenderer(model).render(cam, look_at(EYE, target), np.asarray(LIGHT),
                                      np.full(3, INTENSITY), aovs=("normal",))  # fmt: skip
    return res["radiance"], target, np.isfinite(res["normal"]).all(axis=2)


# ------------------------------------------------------------------ bundle and server
def test_bundle_holds_the_mesh_textures_and_bases(bundle):
    m = bundle.manifest
    assert m["channels"] == 4 and m["clusters"] == 2 and m["basis_size"] == 2
    assert m["layers"] == 2  # one RGBA weight layer + the normal layer
    assert m["atlas"]["levels"][0] == [0, 0, 128] and m["atlas"]["levels"][1] == [128, 0, 64]
    assert m["atlas"]["width"] == 192 and m["atlas"]["height"] == 128
    assert set(bundle.blobs) == {"layer0", "layer1", "mesh"}
    for name, data in bundle.blobs.items():
        assert len(data) == m["blobs"][name]["bytes"]
    corners = np.frombuffer(bundle.blobs["mesh"], "<f4").reshape(-1, m["corner_floats"])
    assert corners.shape[0] == m["corners"] == 3 * 5120
    np.testing.assert_allclose(np.linalg.norm(corners[:, 3:6], axis=1), 1.0, atol=1e-5)


def _get(port, path):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", path)  # sent as written: http.client does not normalize "../"
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, body


@pytest.fixture
def server(bundle):
    srv = make_server(bundle, 0)
    th = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    yield srv
    srv.shutdown()
    srv.server_close()


def test_server_binds_localhost_and_serves_only_its_routes(server, bundle, model_dir):
    host, port = server.server_address[:2]
    assert host == "127.0.0.1" and port > 0
    assert url_of(server) == f"http://127.0.0.1:{port}/"
    status, body = _get(port, "/")
    assert status == 200 and b"viewer.js" in body
    status, body = _get(port, "/data/layer0.bin")
    assert status == 200 and body == bundle.blobs["layer0"]
    assert _get(port, "/viewer.js")[0] == 200
    assert _get(port, "/data/manifest.json")[0] == 200
    files = [p.name for p in model_dir.rglob("*")]
    assert "model.json" in files
    for bad in ["/../model.json", "/data/../../model.json", "/%2e%2e/model.json",
                "/..%2fmodel.json", "/data/%2e%2e%2f%2e%2e%2fmodel.json", "/model.json",
                "/textures/weights.exr", "/../../../../etc/passwd", "//etc/passwd",
                "/data/manifest.json/..", "/viewer.js%00", "/data/", "/data/mesh"]:  # fmt: skip
        status, body = _get(port, bad)
        assert status == 404, bad
        assert b"lumitexel-model" not in body and b"root:" not in body


def test_port_in_use_is_an_input_error(server, bundle):
    from lumitexel.errors import InputError

    with pytest.raises(InputError, match="cannot listen"):
        make_server(bundle, server.server_address[1])


def test_fragment_names_follow_render_quick_form():
    f = fragment(EYE, (0, 0, 0), LIGHT, INTENSITY, (W, H), FOV, exposure=2.0, ui=False)
    assert f == ("eye=2.6,1.1,1.3&target=0.0,0.0,0.0&light=2.0,-1.5,2.2&intensity=12.0"
                 "&resolution=200,150&fov=40.0&exposure=2.0&ui=0")  # fmt: skip


def test_export_writes_a_static_bundle(bundle, tmp_path):
    index = export_bundle(bundle, tmp_path / "site")
    names = sorted(p.relative_to(tmp_path / "site").as_posix() for p in index.parent.rglob("*")
                   if p.is_file())  # fmt: skip
    assert names == sorted([*ASSETS, "data/manifest.js", "data/layer0.js", "data/layer1.js",
                            "data/mesh.js"])  # fmt: skip
    text = (index.parent / "data" / "layer0.js").read_text()
    b64 = text.split('"')[3]
    assert base64.b64decode(b64) == bundle.blobs["layer0"]


def test_cli_view_export_and_serve(model_dir, tmp_path):
    from lumitexel.cli import main

    assert main(["view", str(model_dir), "--export", str(tmp_path / "b"), "-q"]) == 0
    assert (tmp_path / "b" / "index.html").is_file()
    assert main(["view", str(tmp_path / "missing")]) == 2
    # the server prints its URL and stops on Ctrl-C (SIGINT)
    import signal

    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    # a test run started in the background (``cmd &``, nohup) ignores SIGINT, and children
    # inherit that: give the server the default disposition, as in a terminal
    with subprocess.Popen([sys.executable, "-m", "lumitexel", "view", str(model_dir)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
                          ) as proc:  # fmt: skip
        try:
            line = proc.stdout.readline()
            assert line.startswith("http://127.0.0.1:"), line + proc.stderr.read()
            port = int(line.split(":")[2].split("/")[0])
            assert _get(port, "/")[0] == 200
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=30) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.communicate()


# ------------------------------------------------------------------ in the browser
def _browser():
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium): browser tests skip")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright): browser tests skip")
    return sync_playwright


def _launch(p):
    """Headless Chromium with software WebGL2 (SwiftShader), reading ``file://`` bundles."""
    return p.chromium.launch(
        executable_path=str(CHROMIUM),
        args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
              "--allow-file-access-from-files"],
    )  # fmt: skip


@pytest.fixture(scope="module")
def page():
    sync_playwright = _browser()
    with sync_playwright() as p:
        browser = _launch(p)
        pg = browser.new_page(viewport={"width": W + 40, "height": H + 40})
        errors = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.errors = errors
        yield pg
        browser.close()


def _load(page, url):
    page.goto("about:blank")  # a new document: a fragment change alone would not reload
    page.goto(url)
    page.wait_for_function("window.lumitexel && (window.lumitexel.ready || window.lumitexel.error)",
                           timeout=60000)  # fmt: skip
    err = page.evaluate("window.lumitexel.error")
    assert err is None, err
    assert not page.errors, page.errors


def _linear(page) -> np.ndarray:
    b64 = page.evaluate("window.lumitexel.renderLinear()")
    return np.frombuffer(base64.b64decode(b64), "<f4").reshape(H, W, 4)


def _compare(img, ref, hit=None):
    """Mean |page - CPU| over the object (``hit``: every pixel the CPU ray hits, lit or in
    shadow; by default the CPU's lit pixels) / the mean there."""
    obj = ref.max(axis=2) > 0 if hit is None else hit
    mask = img[..., 3] > 0
    mad = float(np.mean(np.abs(img[..., :3][obj] - ref[obj]))) / float(np.mean(ref[obj]))
    return mad, obj, mask


def test_browser_matches_the_cpu_renderer(page, server, model_dir):
    ref, target, hit = _reference(model_dir)
    frag = fragment(EYE, target, LIGHT, INTENSITY, (W, H), FOV, exposure=1.5, ui=False)
    t0 = time.perf_counter()
    _load(page, url_of(server, frag))
    load_s = time.perf_counter() - t0
    img = _linear(page)
    mad, obj, mask = _compare(img, ref, hit)
    silhouette = int(np.sum(mask != hit))
    print(
        f"\nbrowser vs CPU: mean |diff| = {100 * mad:.3f} % of the mean over {obj.sum()} "
        f"object pixels; {silhouette} pixels differ in coverage; load {load_s:.1f} s"
    )
    assert mad < 0.02
    assert silhouette <= 0.01 * hit.sum()
    # the page's fragment is the view it shows, and the canvas is tone-mapped like --png
    state = page.evaluate("location.hash")
    assert "exposure=1.5" in state and "resolution=200,150" in state
    shot = page.locator("#view").screenshot()
    from io import BytesIO

    from PIL import Image

    from lumitexel.report import tone_map

    png = np.asarray(Image.open(BytesIO(shot)).convert("RGB")).astype(np.int64)
    want = tone_map(ref, 1.5).astype(np.int64)
    inner = obj & mask
    d8 = np.abs(png - want)[inner]
    print(
        f"canvas vs tone_map(CPU, 1.5): mean {d8.mean():.2f} of 255, "
        f"{np.mean(d8.max(axis=1) > 8) * 100:.2f} % pixels off by > 8"
    )
    assert d8.mean() < 3.0


def test_browser_aovs_and_interaction(page, server, model_dir):
    _, target, _ = _reference(model_dir)
    frag = fragment(EYE, target, LIGHT, INTENSITY, (W, H), FOV, exposure=1.0, ui=False)
    _load(page, url_of(server, frag) + "&aov=1")  # the panel would be in the screenshot
    shot = page.locator("#view").screenshot()
    from io import BytesIO

    from PIL import Image

    px = np.asarray(Image.open(BytesIO(shot)).convert("RGB"))
    colours = {tuple(c) for c in px.reshape(-1, 3)}
    assert len(colours) <= 4  # background + the two cluster colours (+ their boundary)
    # the same cluster per pixel as the CPU renderer's cluster AOV
    f = 0.5 * W / np.tan(np.radians(FOV) / 2)
    cam = Camera("PINHOLE", W, H, f, f, (W - 1) / 2, (H - 1) / 2)
    cpu = ModelRenderer(Model.load(model_dir)).render(
        cam, look_at(EYE, target), np.asarray(LIGHT), np.full(3, INTENSITY), aovs=("cluster",)
    )["cluster"]
    pal = np.asarray(PALETTE[:2]) * 255
    page_cl = np.argmin(np.linalg.norm(px[:, :, None, :] - pal[None, None], axis=3), axis=2)
    both = np.isfinite(cpu) & (px.max(axis=2) > 0)
    agree = np.mean(page_cl[both] == cpu[both])
    assert agree > 0.99, agree
    # dragging orbits the camera and the fragment follows
    before = page.evaluate("location.hash")
    box = page.locator("#view").bounding_box()
    page.mouse.move(box["x"] + 100, box["y"] + 75)
    page.mouse.down()
    page.mouse.move(box["x"] + 140, box["y"] + 80, steps=4)
    page.mouse.up()
    page.wait_for_timeout(200)
    after = page.evaluate("location.hash")
    assert after != before and "eye=" in after
    eye = [float(x) for x in after.split("eye=")[1].split("&")[0].split(",")]
    target_now = [float(x) for x in after.split("target=")[1].split("&")[0].split(",")]
    r0 = np.linalg.norm(np.subtract(EYE, target))
    assert np.linalg.norm(np.subtract(eye, target_now)) == pytest.approx(r0, rel=1e-4)


def test_exported_bundle_from_file_url(page, bundle, model_dir, tmp_path):
    ref, target, _ = _reference(model_dir)
    index = export_bundle(bundle, tmp_path / "site")
    frag = fragment(EYE, target, LIGHT, INTENSITY, (W, H), FOV, exposure=1.0, ui=False)
    _load(page, index.resolve().as_uri() + "#" + frag)
    mad, _, _ = _compare(_linear(page), ref)
    print(f"\nexported bundle (file://) vs CPU: {100 * mad:.3f} %")
    assert mad < 0.02


def _torus_model(size=64):
    """A two-material torus (concave: the ring casts shadows on itself)."""
    tm = trimesh.creation.torus(1.0, 0.35, major_sections=48, minor_sections=24)
    mesh = Mesh(tm.vertices, tm.faces)
    mesh.face_uvs = atlas_uvs(mesh)
    labels = (tm.vertices[tm.faces].mean(axis=1)[:, 0] < 0).astype(np.int64)
    brdfs = [Lafortune.modified_phong([0.35, 0.20, 0.10], [30.0]),
             Lafortune.modified_phong([0.10, 0.15, 0.45], [8.0], ks=0.5)]  # fmt: skip
    return face_model(mesh, brdfs, labels, size)


def test_browser_cast_shadows_match_the_shadow_rays(page, tmp_path):
    """The page's shadow map against ModelRenderer's shadow rays on a torus under a low
    light, where the outer ring shades the inner one: within 2 % over the object (every
    pixel the CPU ray hits, lit or in shadow); without the shadow map (``shadows=0``) the
    page is far off there (that is what the shadow map changes)."""
    model = _torus_model()
    srv = make_server(build_bundle(model), 0)
    th = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    try:
        eye, light = (2.6, 1.1, 1.6), (-2.5, -0.5, 0.4)
        target = model.mesh.vertices.mean(axis=0)
        f = 0.5 * W / np.tan(np.radians(FOV) / 2)
        cam = Camera("PINHOLE", W, H, f, f, (W - 1) / 2, (H - 1) / 2)
        res = ModelRenderer(model).render(cam, look_at(eye, target), np.asarray(light),
                                          np.full(3, INTENSITY), aovs=("normal",))  # fmt: skip
        ref, hit = res["radiance"], np.isfinite(res["normal"]).all(axis=2)
        shadowed = hit & (ref.max(axis=2) == 0)
        assert shadowed.sum() > 0.3 * hit.sum()  # most of the ring is in shadow
        frag = fragment(eye, target, light, INTENSITY, (W, H), FOV, exposure=1.0, ui=False)
        _load(page, url_of(srv, frag + "&shadows=0"))
        off, _, _ = _compare(_linear(page), ref, hit)
        page.evaluate(
            "window.location.hash = window.location.hash.replace('shadows=0', 'shadows=1')"
        )
        page.wait_for_function("window.lumitexel.state.shadows === true", timeout=10000)
        img = _linear(page)
        on, _, _ = _compare(img, ref, hit)
        lit_wrong = np.sum(shadowed & (img[..., :3].max(axis=2) > 0))
        print(
            f"\ntorus, low light: page vs CPU {100 * on:.2f} % with the shadow map, "
            f"{100 * off:.1f} % without; {lit_wrong} of {shadowed.sum()} shadowed pixels lit"
        )
        assert on < 0.02
        assert off > 0.5
        assert lit_wrong <= 0.02 * shadowed.sum()
    finally:
        srv.shutdown()
        srv.server_close()


# ------------------------------------------------------------------ input photographs
PW, PH = 160, 120
#: a camera unlike the quick form's: fx != fy, off-centre principal point
PCAM = Camera("PINHOLE", PW, PH, 150.0, 140.0, 84.3, 55.1)


def _rolled(eye, target, degrees):
    """look_at with the camera rolled about its axis (a pose the quick form cannot give)."""
    w2c = look_at(eye, target)
    a = np.radians(degrees)
    roll = np.eye(4)
    roll[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return roll @ w2c


@pytest.fixture(scope="module")
def capture_doc(model_dir, tmp_path_factory):
    """Two calibrated views of the test model; each photograph is the CPU rendering plus a
    background gradient (so the photo pane shows the photo, not the model)."""
    from lumitexel.capture import Capture, Light, View
    from lumitexel.imageio import write_exr

    root = tmp_path_factory.mktemp("photos")
    model = Model.load(model_dir)
    model.mesh.save_ply(root / "mesh.ply")
    target = model.mesh.vertices.mean(axis=0)
    rend = ModelRenderer(model)
    views = []
    grad = np.linspace(0.0, 0.3, PW, dtype=np.float32)[None, :, None] * np.array([1, 0.5, 0.2])
    for vid, eye, light, inten, roll in (("v0", (2.4, -1.4, 1.2), (1.5, -2.5, 2.0),
                                          (14.0, 11.0, 8.0), 12.0),
                                         ("v1", (-1.0, 2.6, 0.8), (0.5, 2.5, 2.4),
                                          (9.0, 10.0, 12.0), -20.0)):  # fmt: skip
        w2c = _rolled(eye, target, roll)
        img = rend.render(PCAM, w2c, np.asarray(light), np.asarray(inten))["radiance"]
        img = img + np.where(img.max(axis=2, keepdims=True) > 0, 0, grad).astype(np.float32)
        write_exr(root / f"{vid}.exr", img)
        views.append(View(vid, "cam0", w2c, root / f"{vid}.exr", None,
                          Light(np.asarray(light, float), np.asarray(inten, float))))  # fmt: skip
    Capture(root, root / "mesh.ply", {"cam0": PCAM}, views).save(root / "capture.json")
    return root / "capture.json"


def test_capture_photos_downscale_by_blocks_and_scale_the_camera(capture_doc):
    from lumitexel.capture import load_capture
    from lumitexel.geometry import project_points
    from lumitexel.viewer import capture_photos

    cap = load_capture(capture_doc)
    full = capture_photos(capture_doc, 512)
    assert [e["id"] for e, _ in full] == ["v0", "v1"]
    e, img = full[1]
    np.testing.assert_array_equal(img, cap.read_image(cap.views[1]))  # 160 <= 512: as is
    assert (e["width"], e["height"], e["fx"], e["cx"]) == (PW, PH, 150.0, 84.3)
    np.testing.assert_allclose(e["intensity"], [9, 10, 12])
    small = capture_photos(capture_doc, 64)  # 160 / 64 -> factor 3: 53 x 40
    e, img = small[0]
    assert img.shape == (40, 53, 3)
    ref = cap.read_image(cap.views[0]).astype(np.float64)
    np.testing.assert_allclose(img[7, 11], ref[21:24, 33:36].mean(axis=(0, 1)), rtol=1e-6)
    # the scaled camera sees a world point at the same place in the downscaled image:
    # pixel u of the full image is (u + 0.5) / 3 - 0.5 there
    pts = np.random.default_rng(0).normal(size=(20, 3)) * 0.5
    cam3 = Camera("PINHOLE", e["width"], e["height"], e["fx"], e["fy"], e["cx"], e["cy"])
    w2c = np.asarray(e["world_to_camera"])
    uv_full, _ = project_points(PCAM, w2c, pts)
    uv_small, _ = project_points(cam3, w2c, pts)
    np.testing.assert_allclose(uv_small, (uv_full + 0.5) / 3 - 0.5, atol=1e-9)


@pytest.fixture(scope="module")
def photo_server(model_dir, capture_doc):
    from lumitexel.viewer import capture_photos

    b = build_bundle(Model.load(model_dir), photos=capture_photos(capture_doc))
    srv = make_server(b, 0)
    th = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    yield srv, b
    srv.shutdown()
    srv.server_close()


def _photo_pane(page):
    b64 = page.evaluate("""() => { const c = document.getElementById('photo');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let s = ''; for (let i = 0; i < d.length; i += 32768)
          s += String.fromCharCode.apply(null, d.subarray(i, i + 32768));
        return btoa(s); }""")
    return np.frombuffer(base64.b64decode(b64), np.uint8).reshape(PH, PW, 4)[..., :3]


def test_browser_photo_beside_the_model_from_its_camera(page, photo_server, model_dir,
                                                        capture_doc):  # fmt: skip
    """``#photo=v1``: the model pane is the model from v1's camera (rolled, fx != fy,
    off-centre) under v1's RGB light, as ``ModelRenderer`` renders that view (< 2 %); the
    photo pane is the photograph tone-mapped like ``lumitexel render --png``."""
    from lumitexel.capture import load_capture
    from lumitexel.report import tone_map

    srv, bundle = photo_server
    assert [p["id"] for p in bundle.manifest["photos"]] == ["v0", "v1"]
    cap = load_capture(capture_doc)
    model = Model.load(model_dir)
    for i, vid in ((1, "v1"), (0, "v0")):
        v = cap.views[i]
        res = ModelRenderer(model).render(PCAM, v.world_to_camera, v.light.position,
                                          v.light.intensity, aovs=("normal",))  # fmt: skip
        ref, hit = res["radiance"], np.isfinite(res["normal"]).all(axis=2)
        if i == 1:
            _load(page, url_of(srv, f"exposure=1.3&ui=0&photo={vid}"))
        else:  # the page follows a fragment change to another photograph
            page.evaluate("location.hash = location.hash.replace('photo=v1', 'photo=v0')")
        page.wait_for_function(f"window.lumitexel.photoShown === '{vid}'", timeout=20000)
        img = np.frombuffer(base64.b64decode(page.evaluate("window.lumitexel.renderLinear()")),
                            "<f4").reshape(PH, PW, 4)  # fmt: skip
        mad, _, mask = _compare(img, ref, hit)
        print(
            f"\n{vid}: model pane vs ModelRenderer of the view {100 * mad:.3f} %, "
            f"{int(np.sum(mask != hit))} pixels differ in coverage"
        )
        assert mad < 0.02
        assert np.sum(mask != hit) <= 0.01 * hit.sum()
        # the photo pane: the photograph (float16 in the bundle) tone-mapped at 1.3
        photo = cap.read_image(v).astype(np.float16).astype(np.float32)
        got = _photo_pane(page).astype(int)
        want = tone_map(photo, 1.3).astype(int)
        assert np.abs(got - want).max() <= 1
        assert np.mean(got != want) < 0.01
        frag = page.evaluate("location.hash")
        assert f"photo={vid}" in frag
        eye = [float(x) for x in frag.split("eye=")[1].split("&")[0].split(",")]
        np.testing.assert_allclose(eye, v.camera_centre, rtol=1e-5, atol=1e-6)
    # orbiting leaves the photograph's camera: the photo pane goes, the fragment follows
    page.evaluate("window.lumitexel.state.ui = true")
    box = page.locator("#view").bounding_box()
    page.mouse.move(box["x"] + 80, box["y"] + 60)
    page.mouse.down()
    page.mouse.move(box["x"] + 100, box["y"] + 60, steps=3)
    page.mouse.up()
    page.wait_for_timeout(200)
    assert page.evaluate("document.getElementById('photo').hidden") is True
    assert "photo=" not in page.evaluate("location.hash")


def test_cli_view_takes_the_capture_the_model_records(model_dir, capture_doc, tmp_path):
    """``--capture`` puts the photographs into the static bundle; without it the capture
    in the model's provenance is used where it exists; ``--no-photos`` leaves them out."""
    import json

    from lumitexel.cli import main

    def photos(d):
        text = (d / "data" / "manifest.js").read_text()
        return [p["id"] for p in json.loads(text.split("=", 1)[1].rstrip().rstrip(";"))["photos"]]

    assert main(["view", str(model_dir), "--capture", str(capture_doc), "--export",
                 str(tmp_path / "a"), "-q"]) == 0  # fmt: skip
    assert photos(tmp_path / "a") == ["v0", "v1"] and (tmp_path / "a/data/photo1.js").is_file()
    m = Model.load(model_dir)
    m.provenance = {"capture": str(capture_doc)}
    m.save(tmp_path / "m")
    assert main(["view", str(tmp_path / "m"), "--export", str(tmp_path / "b"), "-q"]) == 0
    assert photos(tmp_path / "b") == ["v0", "v1"]
    assert main(["view", str(tmp_path / "m"), "--no-photos", "--export", str(tmp_path / "c"),
                 "-q"]) == 0  # fmt: skip
    assert photos(tmp_path / "c") == []
    assert main(["view", str(model_dir), "--export", str(tmp_path / "d"), "-q"]) == 0
    assert photos(tmp_path / "d") == []  # the test model records no capture
    # a capture given that is not there is an input error (exit 2), not a silent default
    assert main(["view", str(model_dir), "--capture", str(tmp_path / "nope.json"), "--export",
                 str(tmp_path / "e"), "-q"]) == 2  # fmt: skip


def test_browser_renders_a_tinted_model_as_the_cpu(page, tmp_path):
    """A tinted fit's model (lumitexel.tint.expand_tint: per cluster the basis BRDFs,
    their lobes alone and three colour BRDFs; 14 weight channels here) renders in the
    browser as the CPU renderer renders it, and differs from the untinted model."""
    from lumitexel.projection import SVBRDF
    from lumitexel.tint import expand_tint

    model = _model(64)
    s, m = model.texture_size, model.basis_size
    cl = model.cluster.ravel()
    own = np.maximum(cl, 0)
    flat = model.weights.reshape(s * s, -1)
    w = np.stack([flat[np.arange(s * s), own * m + k] for k in range(m)], axis=1)
    v, u = np.mgrid[0:s, 0:s] / s
    tau = np.stack([1 + 0.4 * np.sin(6 * u), 1 - 0.3 * np.cos(5 * v), 0.8 + 0.4 * u], -1)
    ex = expand_tint(SVBRDF(own.astype(np.int32), model.bases, w.astype(np.float32),
                            tint=tau.reshape(-1, 3)))  # fmt: skip
    k = ex.weights.shape[1]
    wt = np.zeros((s * s, len(ex.bases) * k), np.float32)
    for c in range(len(ex.bases)):
        wt[own == c, c * k : (c + 1) * k] = ex.weights[own == c]
    tinted = Model(model.mesh, ex.bases, wt.reshape(s, s, -1), model.cluster, model.normal,
                   model.coverage)  # fmt: skip
    assert tinted.basis_size == 2 * m + 3
    d = tmp_path / "model"
    tinted.save(d)
    srv = make_server(build_bundle(Model.load(d), title="tinted"), 0)
    th = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    try:
        ref, target, hit = _reference(d)
        frag = fragment(EYE, target, LIGHT, INTENSITY, (W, H), FOV, exposure=1.5, ui=False)
        _load(page, url_of(srv, frag))
        mad, _, _ = _compare(_linear(page), ref, hit)
    finally:
        srv.shutdown()
        srv.server_close()
    plain = tmp_path / "plain"
    model.save(plain)
    untinted, _, _ = _reference(plain)
    change = float(np.mean(np.abs(untinted[hit] - ref[hit]))) / float(np.mean(ref[hit]))
    print(f"\ntinted model, browser vs CPU: {100 * mad:.3f} %; the tint changes it {change:.1%}")
    assert mad < 0.02 and change > 0.05
