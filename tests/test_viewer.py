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
    with subprocess.Popen([sys.executable, "-m", "lumitexel", "view", str(model_dir)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          env=env) as proc:  # fmt: skip
        try:
            line = proc.stdout.readline()
            assert line.startswith("http://127.0.0.1:"), line + proc.stderr.read()
            port = int(line.split(":")[2].split("/")[0])
            assert _get(port, "/")[0] == 200
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=20) == 0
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


@pytest.fixture(scope="module")
def page():
    sync_playwright = _browser()
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=str(CHROMIUM),
            args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--allow-file-access-from-files"],
        )  # fmt: skip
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
    shot = page.locator("canvas").screenshot()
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
    shot = page.locator("canvas").screenshot()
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
    box = page.locator("canvas").bounding_box()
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
