"""``lumitexel view``: an interactive WebGL2 relighting viewer for a model directory.

The page (``viewer_assets/index.html`` + ``viewer.js``, plain WebGL2 / GLSL ES 3.0, no
library, no network) renders the model exactly as :class:`lumitexel.render.ModelRenderer`
does, per pixel: the texel of the surface point, the trilinearly filtered weight texture
and tangent-space normal (the same mip pyramid, :func:`lumitexel.render.mip_pyramid`,
the same level ``log2`` of the pixel footprint), the weighted sum of every basis
Lafortune BRDF in the frame of the normal-mapped normal, times ``u_z I / d^2``, with cast
shadows from a shadow map where the CPU renderer traces shadow rays (docs/viewer.md).
With a capture (:func:`capture_photos`) the page also shows each input photograph
(downscaled, linear, tone-mapped like the model) beside the model seen from that
photograph's camera under its light.

:func:`build_bundle` converts a model into what JavaScript reads without parsing EXR: a
JSON manifest and float32 blobs (the mesh expanded per corner with its tangent frames,
the mip pyramids packed into one texture atlas per 4 channels; the photographs as
float16 RGB).  :func:`serve` serves
them and the assets from memory on 127.0.0.1 (only those names: nothing else can be
requested); :func:`export_bundle` writes a static bundle whose data are JavaScript files,
so that the page works from ``file://`` as well as from any web server.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import quote, unquote, urlsplit

import numpy as np

from .errors import InputError
from .files import atomic_write
from .model import Model, corner_tangents
from .render import mip_pyramid

__all__ = ["ASSETS", "Bundle", "build_bundle", "capture_photos", "export_bundle", "make_server",
           "serve"]  # fmt: skip

#: the page's files (package data in ``lumitexel/viewer_assets``)
ASSETS = ("index.html", "viewer.js")
#: floats per mesh corner: position 3, normal 3, uv 2, tangent 3 + sign 1, face normal 3,
#: texels per metre 1
CORNER_FLOATS = 16
#: cluster colours of the "cluster" AOV (repeated for more clusters)
PALETTE = [(0.90, 0.10, 0.10), (0.10, 0.60, 0.95), (0.20, 0.80, 0.20), (0.95, 0.75, 0.10),
           (0.70, 0.30, 0.90), (0.10, 0.85, 0.80), (0.95, 0.45, 0.70), (0.55, 0.40, 0.20),
           (0.60, 0.60, 0.60), (0.00, 0.35, 0.35)]  # fmt: skip
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".json": "application/json", ".bin": "application/octet-stream"}  # fmt: skip


@dataclass
class Bundle:
    """A model converted for the page: ``manifest`` (JSON-able) and ``blobs`` (name ->
    little-endian float32 bytes) that the manifest names."""

    manifest: dict
    blobs: dict


def asset(name: str) -> bytes:
    """The bytes of one of the page's :data:`ASSETS`."""
    if name not in ASSETS:
        raise InputError(f"no viewer asset {name!r}")
    return resources.files("lumitexel").joinpath("viewer_assets", name).read_bytes()


def _corners(model: Model) -> np.ndarray:
    """(3 F, CORNER_FLOATS) float32: the mesh expanded per face corner."""
    mesh = model.mesh
    f = mesh.faces
    p = mesh.vertices[f]
    tan, sign = corner_tangents(mesh)
    fn = mesh.face_normals()
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    world = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    t = mesh.face_uvs
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    s = model.texture_size
    uva = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]) * s * s
    tpm = np.sqrt(uva / np.maximum(world, 1e-300))  # as ModelRenderer.texels_per_metre
    m = f.shape[0]
    out = np.empty((m, 3, CORNER_FLOATS), np.float64)
    out[:, :, 0:3] = p
    out[:, :, 3:6] = mesh.vertex_normals[f]
    out[:, :, 6:8] = t
    out[:, :, 8:11] = tan
    out[:, :, 11] = sign[:, 0:1]  # the renderer takes the handedness of corner 0
    out[:, :, 12:15] = fn[:, None, :]
    out[:, :, 15] = tpm[:, None]
    return out.reshape(-1, CORNER_FLOATS).astype(np.float32)


def _mip_atlas(texture: np.ndarray):
    """The mip pyramid of an (S, S, c) texture packed into one (S, W, c) image: level 0
    at x = 0, the others stacked at x = S.  Returns the image and per level
    ``[x, y, size]``."""
    flat, offsets, sizes = mip_pyramid(texture)
    s = int(sizes[0])
    width = s + (int(sizes[1]) if sizes.size > 1 else 0)
    img = np.zeros((s, width, texture.shape[2]), np.float32)
    rects = []
    y = 0
    for lv, (off, n) in enumerate(zip(offsets, sizes, strict=True)):
        n = int(n)
        block = flat[off : off + n * n].reshape(n, n, -1)
        x0, y0 = (0, 0) if lv == 0 else (s, y)
        img[y0 : y0 + n, x0 : x0 + n] = block
        if lv > 0:
            y += n
        rects.append([x0, y0, n])
    return img, rects


def _downscale(img: np.ndarray, k: int) -> np.ndarray:
    """Mean of ``k x k`` pixel blocks of an (H, W, 3) image (the right / bottom
    remainder dropped)."""
    if k == 1:
        return img
    h, w = img.shape[0] // k * k, img.shape[1] // k * k
    x = np.asarray(img[:h, :w], np.float64).reshape(h // k, k, w // k, k, -1)
    return x.mean(axis=(1, 3))


def capture_photos(capture, photo_size: int = 512) -> list:
    """The input photographs of a capture for the page: per calibrated view with an
    image, the linear radiance downscaled by the smallest integer factor ``k`` that makes
    its longer side at most ``photo_size`` (mean of ``k x k`` blocks), with the camera
    scaled to match (``f / k``, ``(c + 0.5) / k - 0.5``: OpenCV pixel centres), its pose
    and light.

    Parameters
    ----------
    capture : Path or :class:`lumitexel.capture.Capture`
    photo_size : int

    Returns
    -------
    list of (dict, (h, w, 3) float32)
        The manifest entry (``id``, ``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy``,
        ``distortion`` (5,), ``world_to_camera`` (4, 4), ``light`` (3,), ``intensity``
        (3,)) and the image.
    """
    from .capture import Capture, load_capture

    cap = capture if isinstance(capture, Capture) else load_capture(capture, require_images=False)
    out = []
    for v in cap.views:
        if (v.world_to_camera is None or v.light.position is None or v.light.intensity is None
                or v.image is None or not Path(v.image).is_file()):  # fmt: skip
            continue
        cam = cap.cameras[v.camera]
        img = cap.read_image(v)
        k = max(1, -(-max(img.shape[0], img.shape[1]) // max(int(photo_size), 1)))
        small = np.asarray(_downscale(img, k), np.float32)
        entry = {
            "id": v.id,
            "width": int(small.shape[1]),
            "height": int(small.shape[0]),
            "fx": cam.fx / k,
            "fy": cam.fy / k,
            "cx": (cam.cx + 0.5) / k - 0.5,
            "cy": (cam.cy + 0.5) / k - 0.5,
            "distortion": [float(x) for x in cam.distortion],
            "world_to_camera": np.asarray(v.world_to_camera, np.float64).tolist(),
            "light": [float(x) for x in v.light.position],
            "intensity": [float(x) for x in np.broadcast_to(v.light.intensity, (3,))],
        }
        out.append((entry, small))
    return out


def build_bundle(model: Model, title: str = "", photos=()) -> Bundle:
    """Convert a loaded model into the page's manifest and float32 blobs.

    Texture layers: layer ``j < ceil(K / 4)`` holds weight channels ``4j .. 4j + 3``
    (RGBA, zero-padded), the last layer the tangent-space normal (RGB); every layer is
    the mip atlas of :func:`_mip_atlas`.  ``photos`` (:func:`capture_photos`) become
    ``manifest["photos"]`` and the blobs ``photo<i>`` (float16 RGB rows, top first),
    which the page loads when a photograph is shown.
    """
    params = np.asarray(model.basis_params(), dtype=np.float64)  # (K, 3, 1 + 3L)
    k = params.shape[0]
    n_layers = -(-k // 4)
    w = np.zeros(model.weights.shape[:2] + (4 * n_layers,), np.float32)
    w[:, :, :k] = model.weights
    blobs = {}
    rects = None
    for j in range(n_layers):
        img, rects = _mip_atlas(w[:, :, 4 * j : 4 * j + 4])
        blobs[f"layer{j}"] = img
    nrm = np.zeros(model.normal.shape[:2] + (4,), np.float32)
    nrm[:, :, :3] = model.normal
    img, _ = _mip_atlas(nrm)
    blobs[f"layer{n_layers}"] = img
    corners = _corners(model)
    blobs["mesh"] = corners
    v = model.mesh.vertices
    centre = v.mean(axis=0)
    lo, hi = v.min(axis=0), v.max(axis=0)
    manifest = {
        "format": "lumitexel-viewer",
        "version": 1,
        "title": title,
        "texture_size": model.texture_size,
        "atlas": {"width": int(img.shape[1]), "height": int(img.shape[0]), "levels": rects},
        "layers": n_layers + 1,
        "channels": k,
        "clusters": len(model.bases),
        "basis_size": model.basis_size,
        "lobes": model.lobes,
        # per channel, per colour channel: rho_d, Cx_0, Cz_0, N_0, ...
        "params": params.tolist(),
        "corners": int(corners.shape[0]),
        "corner_floats": CORNER_FLOATS,
        "centre": [float(x) for x in centre],
        "radius": float(np.linalg.norm(v - centre, axis=1).max()),
        "bounds": [[float(x) for x in lo], [float(x) for x in hi]],
        "palette": [list(PALETTE[c % len(PALETTE)]) for c in range(len(model.bases))],
        "rms": {str(a): float(b) for a, b in model.rms.items()},
        "blob_format": "bin",
        "blobs": {},
    }
    out = {}
    for name, arr in blobs.items():
        data = np.ascontiguousarray(arr, dtype="<f4").tobytes()
        out[name] = data
        manifest["blobs"][name] = {"bytes": len(data), "shape": list(arr.shape)}
    manifest["photos"] = []
    for i, (entry, img) in enumerate(photos):
        name = f"photo{i}"
        half = np.clip(np.nan_to_num(np.asarray(img, np.float64)), 0.0, 65504.0)
        data = np.ascontiguousarray(half, dtype="<f2").tobytes()
        out[name] = data
        manifest["photos"].append(dict(entry, blob=name, bytes=len(data)))
    return Bundle(manifest, out)


# ------------------------------------------------------------------ static bundle
def _write(path, data: bytes) -> None:
    atomic_write(path, lambda fh: fh.write(data))


def export_bundle(bundle: Bundle, out_dir) -> Path:
    """Write a static bundle: ``index.html``, ``viewer.js``, ``data/manifest.js`` and one
    ``data/<blob>.js`` per blob (base64 in a script, so that the page also works from
    ``file://``, where browsers refuse ``fetch``).  Returns ``out_dir/index.html``."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--export {out}: exists and is not a directory")
    (out / "data").mkdir(parents=True, exist_ok=True)
    for name in ASSETS:
        _write(out / name, asset(name))
    manifest = dict(bundle.manifest, blob_format="js")
    for name, data in bundle.blobs.items():
        text = (f"window.lumitexelBlob({json.dumps(name)}, \""
                + base64.b64encode(data).decode("ascii") + "\");\n")  # fmt: skip
        _write(out / "data" / f"{name}.js", text.encode("ascii"))
    _write(out / "data" / "manifest.js",
                 f"window.LUMITEXEL_MANIFEST = {json.dumps(manifest)};\n".encode())  # fmt: skip
    return out / "index.html"


# ------------------------------------------------------------------ server
def _routes(bundle: Bundle) -> dict:
    """Every URL path the server answers, with its bytes; nothing else exists."""
    routes = {"/": asset("index.html")}
    for name in ASSETS:
        routes["/" + name] = asset(name)
    routes["/data/manifest.json"] = json.dumps(bundle.manifest).encode()
    for name, data in bundle.blobs.items():
        routes[f"/data/{name}.bin"] = data
    return routes


def make_server(bundle: Bundle, port: int = 0, quiet: bool = True) -> ThreadingHTTPServer:
    """An HTTP server on 127.0.0.1 (``port`` 0: a free one) answering GET/HEAD for the
    bundle's routes only (404 for anything else, e.g. ``/../model.json``)."""
    routes = _routes(bundle)

    class Handler(BaseHTTPRequestHandler):
        server_version = "lumitexel-view"

        def _answer(self, body: bool):
            path = unquote(urlsplit(self.path).path)
            data = routes.get(path)
            if data is None:
                self.send_error(404, "not found")
                return
            name = "index.html" if path == "/" else path
            self.send_response(200)
            self.send_header("Content-Type", _TYPES.get(Path(name).suffix, "text/plain"))
            self.send_header("Content-Length", str(len(data)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            if body:
                self.wfile.write(data)

        def do_GET(self):
            self._answer(True)

        def do_HEAD(self):
            self._answer(False)

        def log_message(self, format, *args):
            if not quiet:
                super().log_message(format, *args)

    try:
        server = ThreadingHTTPServer(("127.0.0.1", int(port)), Handler)
    except OSError as exc:
        raise InputError(f"cannot listen on 127.0.0.1:{port}: {exc.strerror or exc}") from None
    server.daemon_threads = True
    return server


def url_of(server: ThreadingHTTPServer, fragment: str = "") -> str:
    host, port = server.server_address[:2]
    return f"http://{host}:{port}/" + (f"#{fragment}" if fragment else "")


def serve(bundle: Bundle, port: int = 0, quiet: bool = False, on_ready=None) -> None:
    """Serve the bundle until Ctrl-C; ``on_ready(url)`` is called once listening."""
    server = make_server(bundle, port, quiet=True)
    try:
        if on_ready is not None:
            on_ready(url_of(server))
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


def fragment(eye, target, light, intensity, resolution, fov, exposure=None, ui=None,
             photo=None) -> str:  # fmt: skip
    """The URL fragment of a view, in the names of ``lumitexel render``'s quick form;
    ``photo``: show that input view's photograph beside the model seen from its camera
    under its light (which then replace ``eye``, ``light``, ... on the page)."""

    def xyz(a):
        return ",".join(repr(float(x)) for x in a)

    res = f"{int(resolution[0])},{int(resolution[1])}"
    parts = [
        f"eye={xyz(eye)}",
        f"target={xyz(target)}",
        f"light={xyz(light)}",
        f"intensity={float(intensity)!r}",
        f"resolution={res}",
        f"fov={float(fov)!r}",
    ]
    if exposure is not None:
        parts.append(f"exposure={float(exposure)!r}")
    if ui is not None:
        parts.append(f"ui={int(bool(ui))}")
    if photo is not None:
        parts.append(f"photo={quote(str(photo), safe='')}")
    if not all(math.isfinite(float(x)) for x in (*eye, *target, *light, intensity, fov)):
        raise InputError("the view has non-finite numbers")
    return "&".join(parts)
