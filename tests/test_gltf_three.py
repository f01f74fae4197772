"""The exported GLB in the glTF ecosystem: rendered by three.js (npm ``three``, a test-time
dependency in tests/js) in headless Chromium against :class:`ModelRenderer`, and checked
by the Khronos glTF validator (npm ``gltf-validator``). Skips with the reason where
Chromium, Playwright, node or ``npm ci --prefix tests/js`` are missing."""

from __future__ import annotations

import base64
import functools
import http.server
import json
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pytest
from test_viewer import EYE, FOV, INTENSITY, LIGHT, H, W, _browser, _model

from lumitexel.capture import Camera
from lumitexel.export import export_gltf
from lumitexel.render import ModelRenderer
from lumitexel.studio import look_at

JS = Path(__file__).resolve().parent / "js"
CHROMIUM = Path(os.environ.get("LUMITEXEL_CHROMIUM", "/usr/bin/chromium"))
#: mean |three.js - ModelRenderer| over the object / its mean, both views: measured 28.9 %
#: for the fit (38.7 % for the closed-form export) with three 0.187 (docs/model-format.md);
#: the bound guards the measured figure, not a goal
THRESHOLD = 0.32


def _need(pkg):
    if not (JS / "node_modules" / pkg / "package.json").is_file():
        pytest.skip(f"tests/js/node_modules/{pkg} missing (npm ci --prefix tests/js): skip")


@pytest.fixture(scope="module")
def model():
    return _model()


@pytest.fixture(scope="module")
def site(model, tmp_path_factory):
    d = tmp_path_factory.mktemp("three")
    t0 = time.perf_counter()
    export_gltf(model, d / "fit.glb", approximation="fit")
    fit_s = time.perf_counter() - t0
    export_gltf(model, d / "closed.glb", approximation="closed-form")
    print(f"\nexport with the least-squares fit: {fit_s:.1f} s")
    return d


@pytest.fixture(scope="module")
def server(site):
    _need("three")
    shutil.copy(JS / "render.html", site / "render.html")
    (site / "node_modules").symlink_to(JS / "node_modules")
    handler = functools.partial(_Quiet, directory=str(site))
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    th = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def page():
    sync_playwright = _browser()
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=str(CHROMIUM),
            args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
        )
        yield browser.new_page(viewport={"width": W + 40, "height": H + 40})
        browser.close()


#: the views of the comparison: the camera and light of tests/test_viewer.py, above the
#: equator (material 0, the upper half, faces them), and the same mirrored below it
#: (material 1 faces them), so that each material is seen lit from the front once
VIEWS = {"above": (EYE, LIGHT), "below": (EYE[:2] + (-EYE[2],), LIGHT[:2] + (-LIGHT[2],))}


def _reference(model, eye=EYE, light=LIGHT):
    f = 0.5 * W / np.tan(np.radians(FOV) / 2)
    cam = Camera("PINHOLE", W, H, f, f, (W - 1) / 2, (H - 1) / 2)
    target = model.mesh.vertices.mean(axis=0)
    res = ModelRenderer(model).render(cam, look_at(eye, target), np.asarray(light),
                                      np.full(3, INTENSITY), aovs=("cluster",))  # fmt: skip
    return res["radiance"], res["cluster"], target, f


def _three(page, server, name, target, f, drop_tangents=False, eye=EYE, light=LIGHT):
    fovy = float(np.degrees(2 * np.arctan(0.5 * H / f)))
    q = {"url": f"{server}/{name}", "width": W, "height": H, "fovy": fovy, "eye": list(eye),
         "target": [float(x) for x in target], "light": list(light), "intensity": INTENSITY,
         "dropTangents": drop_tangents}  # fmt: skip
    page.goto("about:blank")
    page.goto(f"{server}/render.html#" + quote(json.dumps(q)))
    page.wait_for_function("window.result || window.error", timeout=120000)
    err = page.evaluate("window.error || null")
    assert err is None, err
    raw = base64.b64decode(page.evaluate("window.result"))
    return np.frombuffer(raw, "<f4").reshape(H, W, 4)


def _sums(img, ref, cluster):
    """Sum |diff| and sum of the reference per region (all, each material, over every
    pixel on the object, lit or not) and the pixels that differ in coverage."""
    obj = np.isfinite(cluster)
    out = {}
    for key, m in (("all", obj), ("material 0", obj & (cluster == 0)),
                   ("material 1", obj & (cluster == 1))):  # fmt: skip
        out[key] = np.array([np.abs(img[..., :3][m] - ref[m]).sum(), ref[m].sum()])
    return out, int(np.sum((img[..., 3] > 0) != obj))


def _errors(parts):
    """Mean |diff| / mean reference per region over the summed views."""
    tot = {k: sum(p[k] for p in parts) for k in parts[0]}
    return {k: float(d / r) for k, (d, r) in tot.items()}


def test_three_js_matches_the_cpu_renderer(page, server, model):
    rows = {"closed.glb": {}, "fit.glb": {}, "fit.glb, derived tangents": {}}
    for view, (eye, light) in VIEWS.items():
        ref, cluster, target, f = _reference(model, eye, light)
        for name in rows:
            img = _three(page, server, name.split(",")[0], target, f, eye=eye, light=light,
                         drop_tangents="derived" in name)  # fmt: skip
            # the normal-map convention: viewers that derive their own tangents (three.js
            # without a TANGENT attribute, MikkTSpace-like) see the same normals
            rows[name][view], silhouette = _sums(img, ref, cluster)
            assert silhouette <= 0.01 * np.sum(np.isfinite(cluster))
    print("\nthree.js 0.187 vs ModelRenderer, mean |diff| / mean over the object:")
    table = {}
    for name, per in rows.items():
        for view in VIEWS:
            table[f"{name}, {view}"] = _errors([per[view]])
        table[f"{name}, both"] = _errors(list(per.values()))
    for key, r in table.items():
        print(f"  {key:36s} " + "  ".join(f"{k} {100 * v:5.1f} %" for k, v in r.items()))
    fit, closed = table["fit.glb, both"], table["closed.glb, both"]
    assert fit["all"] < THRESHOLD
    for k in fit:  # the fit is better than the closed form on every material
        assert fit[k] < closed[k], k
    assert table["fit.glb, derived tangents, both"]["all"] < THRESHOLD + 0.02


def test_glb_passes_the_khronos_validator(site):
    _need("gltf-validator")
    if shutil.which("node") is None:
        pytest.skip("node is not installed: the validator test skips")
    for name in ("fit.glb", "closed.glb"):
        out = subprocess.run(["node", str(JS / "validate.mjs"), str(site / name)],
                             capture_output=True, text=True, timeout=120, cwd=JS)  # fmt: skip
        assert out.returncode == 0, out.stderr
        rep = json.loads(out.stdout)["issues"]
        msgs = [m for m in rep["messages"] if m["severity"] <= 1]
        print(
            f"\n{name}: {rep['numErrors']} errors, {rep['numWarnings']} warnings, "
            f"{rep['numInfos']} infos, {rep['numHints']} hints {msgs}"
        )
        assert rep["numErrors"] == 0, rep["messages"]
