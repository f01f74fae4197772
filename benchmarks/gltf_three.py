"""The glTF export in three.js: the error table per material, closed form vs the fit.

The two-cluster normal-mapped sphere of tests/test_viewer.py (strong normalized Phong
lobes over bright diffuse albedos) is exported with ``--approximation closed-form`` and
``fit``, rendered by three.js (tests/js: npm ``three``, ``npm ci --prefix tests/js``) in
headless Chromium (Debian's ``chromium``, SwiftShader) under one point light, no
environment, and compared with ``ModelRenderer`` for the same camera and light in two
views (above the equator: material 0 faces camera and light; mirrored below: material 1
does).  Printed: mean |three.js - ModelRenderer| / mean over every object pixel, per view
and over both, for all pixels and per material; and per basis BRDF the mean absolute
error of the fit and of the closed form over the fit's light/view pairs
(``lumitexel.export.fit_gltf``), with the time of the fit.

Run:  .venv/bin/python benchmarks/gltf_three.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import test_gltf_three as t3  # noqa: E402
from playwright.sync_api import sync_playwright  # noqa: E402
from test_viewer import _model  # noqa: E402

from lumitexel.export import export_gltf, fit_gltf  # noqa: E402


def main():
    model = _model()
    print("per basis BRDF, mean |glTF - Lafortune| / mean over the fit's light/view pairs:")
    for c, basis in enumerate(model.bases):
        for k, b in enumerate(basis):
            t0 = time.perf_counter()
            f = fit_gltf(b)
            print(f"  cluster {c} basis {k}: closed form {100 * f['closed_form_error']:5.1f} %, "
                  f"fit {100 * f['fit_error']:5.1f} % -> {f['source']} "
                  f"(roughness {f['roughness']:.3f}, F90 {f['f90']:.3f}; "
                  f"{time.perf_counter() - t0:.1f} s)")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        site = Path(tmp)
        for name, approx in (("closed.glb", "closed-form"), ("fit.glb", "fit")):
            t0 = time.perf_counter()
            export_gltf(model, site / name, approximation=approx)
            print(f"export {approx}: {time.perf_counter() - t0:.1f} s")
        import functools
        import http.server
        import shutil
        import threading

        shutil.copy(t3.JS / "render.html", site / "render.html")
        (site / "node_modules").symlink_to(t3.JS / "node_modules")
        handler = functools.partial(t3._Quiet, directory=str(site))
        srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        url = f"http://127.0.0.1:{srv.server_address[1]}"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(t3.CHROMIUM),
                                        args=["--no-sandbox", "--use-angle=swiftshader",
                                              "--enable-unsafe-swiftshader"])  # fmt: skip
            page = browser.new_page(viewport={"width": t3.W + 40, "height": t3.H + 40})
            print(f"three.js 0.187 in Chromium {browser.version} (SwiftShader) vs ModelRenderer, "
                  "mean |diff| / mean over the object:")  # fmt: skip
            for name in ("closed.glb", "fit.glb"):
                parts = []
                for view, (eye, light) in t3.VIEWS.items():
                    ref, cluster, target, f = t3._reference(model, eye, light)
                    img = t3._three(page, url, name, target, f, eye=eye, light=light)
                    sums, _ = t3._sums(img, ref, cluster)
                    parts.append(sums)
                    row = t3._errors([sums])
                    print(f"  {name:11s} {view:6s} "
                          + "  ".join(f"{k} {100 * v:5.1f} %" for k, v in row.items()))  # fmt: skip
                row = t3._errors(parts)
                print(f"  {name:11s} both   "
                      + "  ".join(f"{k} {100 * v:5.1f} %" for k, v in row.items()))  # fmt: skip
            browser.close()
        srv.shutdown()
        srv.server_close()


if __name__ == "__main__":
    main()
