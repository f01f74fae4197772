"""The viewer (``lumitexel view``) in headless Chromium: accuracy and frames per second.

Part 1, accuracy.  The true model (``face_model``) of a studio object (``sphere``: convex;
``torus`` and ``bust``: concave, with cast shadows) under one camera and light: mean
absolute difference of the page's linear radiance (float framebuffer) from
``ModelRenderer.render`` (which traces shadow rays), relative to the mean over the
object (every pixel the CPU ray hits, lit or in shadow), with the page's shadow map
(``after``) and without it (``shadows=0``, the page before it had cast shadows), in the
same page.

Part 2, speed.  Frames per second of the page at 1280x720 for a torus model with a 512²
and a 2048² texture (3 clusters): ``draw`` + a 1-pixel ``readPixels`` (a sync) in a
loop, with the shadow map (cached: it is re-rendered only when the light moves) and
without it (``shadows=0``), in Debian's Chromium with SwiftShader (software WebGL2 on the
CPU: a GPU is much faster).

Run:  .venv/bin/python benchmarks/viewer_fps.py [--frames 10] [--sizes 512 2048] [--no-accuracy]
"""

from __future__ import annotations

import argparse
import base64
import threading
import time

import numpy as np

from lumitexel.capture import Camera
from lumitexel.geometry import atlas_uvs
from lumitexel.model import face_model
from lumitexel.render import ModelRenderer
from lumitexel.studio import builtin_scene, look_at
from lumitexel.viewer import build_bundle, fragment, make_server, url_of

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _model(name, size, materials=3):
    scene = builtin_scene(name, materials=materials)
    mesh = scene.mesh
    if mesh.face_uvs is None:
        mesh.face_uvs = atlas_uvs(mesh)
    return face_model(mesh, scene.materials, scene.face_labels, size)


def _serve(model):
    srv = make_server(build_bundle(model), 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


def _open(browser, url, w, h):
    page = browser.new_page(viewport={"width": w, "height": h})
    page.goto(url)
    page.wait_for_function("window.lumitexel && (window.lumitexel.ready || window.lumitexel.error)",
                           timeout=300000)  # fmt: skip
    err = page.evaluate("window.lumitexel.error")
    if err:
        raise RuntimeError(err)
    return page


def accuracy(browser, name, light, w=320, h=240):
    model = _model(name, 512)
    print(f"  {name}: {len(model.mesh.faces)} faces", flush=True)
    srv = _serve(model)
    eye, inten, fov = (2.6, 1.1, 1.6), 12.0, 40.0
    target = model.mesh.vertices.mean(axis=0)
    f = 0.5 * w / np.tan(np.radians(fov) / 2)
    cam = Camera("PINHOLE", w, h, f, f, (w - 1) / 2, (h - 1) / 2)
    res = ModelRenderer(model).render(cam, look_at(eye, target), np.asarray(light),
                                      np.full(3, inten), aovs=("normal",))  # fmt: skip
    ref = res["radiance"]
    page = _open(browser, url_of(srv, fragment(eye, target, light, inten, (w, h), fov, 1.0, 0)),
                 w + 20, h + 20)  # fmt: skip
    # every pixel on the object, lit or not (in shadow the CPU image is 0 and the page
    # without shadows is not: those pixels must count)
    obj = np.isfinite(res["normal"]).all(axis=2)
    out = {}
    for shadows in (False, True):
        page.evaluate(f"window.lumitexel.state.shadows = {str(shadows).lower()}")
        img = np.frombuffer(base64.b64decode(page.evaluate("window.lumitexel.renderLinear()")),
                            "<f4").reshape(h, w, 4)  # fmt: skip
        out[shadows] = float(np.mean(np.abs(img[..., :3][obj] - ref[obj])) / np.mean(ref[obj]))
    page.close()
    srv.shutdown()
    srv.server_close()
    return out


def fps(browser, size, frames, w=1280, h=720):
    model = _model("torus", size)
    t0 = time.perf_counter()
    srv = _serve(model)
    target = model.mesh.vertices.mean(axis=0)
    frag = fragment((2.6, 1.1, 1.6), target, (2.0, -1.5, 2.2), 12.0, (w, h), 40.0, 1.0, 0)
    page = _open(browser, url_of(srv, frag), w, h)
    load = time.perf_counter() - t0
    rates = {}
    for shadows in (False, True):
        page.evaluate(f"window.lumitexel.state.shadows = {str(shadows).lower()}")
        rates[shadows] = 1.0 / page.evaluate(
            """(n) => { const c = document.querySelector('canvas');
        const gl = c.getContext('webgl2'); const px = new Uint8Array(4);
        const sync = () => gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
        window.lumitexel.draw(); sync();
        const t = performance.now();
        for (let i = 0; i < n; i++) { window.lumitexel.draw(); sync(); }
        return (performance.now() - t) / 1000 / n; }""",
            frames,
        )
    page.close()
    srv.shutdown()
    srv.server_close()
    return rates, load, len(model.mesh.faces)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="*",
        default=[512, 2048],
        help="texture sizes of the speed part (none: skip it)",
    )
    ap.add_argument("--no-accuracy", action="store_true", help="skip the accuracy part")
    a = ap.parse_args()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        print(f"Chromium {browser.version}, SwiftShader (software WebGL2)")
        cases = [] if a.no_accuracy else [
            ("sphere", (2.0, -1.5, 2.2)), ("torus", (2.0, -1.5, 2.2)),
            ("torus", (-2.5, -0.5, 0.4)), ("bust", (2.0, -1.5, 2.2)),
            ("bust", (-2.5, -0.5, 0.4))]  # fmt: skip
        if cases:
            print("accuracy: mean |page - ModelRenderer| / the object's mean, 320x240, 512^2")
        for name, light in cases:
            mad = accuracy(browser, name, light)
            print(f"accuracy {name:6s} light {light}: no cast shadows (before) "
                  f"{100 * mad[False]:.2f} %, shadow map (after) {100 * mad[True]:.2f} %",
                  flush=True)  # fmt: skip
        for size in a.sizes:
            rate, load, faces = fps(browser, size, a.frames)
            print(f"fps 1280x720, torus {faces} faces, {size}^2 texture: {rate[True]:.2f} "
                  f"frames/s with cast shadows, {rate[False]:.2f} without "
                  f"(conversion + load {load:.1f} s)", flush=True)  # fmt: skip
        browser.close()


if __name__ == "__main__":
    main()
