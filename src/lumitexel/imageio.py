"""Image files: linear-radiance EXR and PNG/TIFF reading and writing.

- EXR (OpenEXR >= 3.3 ``File`` API): :func:`read_exr` / :func:`write_exr` for RGB
  radiance, :func:`read_exr_channels` / :func:`write_exr_channels` for named float32
  channels (the model's textures).  Files are written ZIP-compressed, scanline, through a
  temporary file beside the target (atomic).
- :func:`read_linear_image`: a capture's radiance image: EXR, a 16-bit PNG/TIFF
  declared linear, camera raw (:func:`read_raw`, by extension: DNG, CR2, NEF, ARW, ...)
  or an 8-bit PNG/JPEG/TIFF with a declared response (:func:`linearize_8bit`: ``"srgb"``
  or the curve of ``lumitexel calibrate``); an 8-bit file without one is refused.
- :func:`read_rgb`: any RGB photograph (TGA via Pillow, else OpenCV) scaled to [0, 1]
  with its bit depth, for data sets whose 8-bit images are taken as linear
  (photometric stereo); :func:`dequantize`: its integer codes as the mean of the
  values each code stands for, for images rounded (a camera's) or truncated from a
  deeper original (e.g. 16-bit values shifted right by 8 bits).
- :func:`write_png`: an 8- or 16-bit PNG, atomically; :func:`srgb_encode`: the sRGB
  transfer function for 8-bit display images of linear values.

Images are (H, W, 3) RGB (OpenCV's BGR order is flipped on the way in and out).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import OpenEXR
from PIL import Image

from .errors import InputError
from .files import atomic_write

__all__ = [
    "RAW_EXTENSIONS",
    "RESPONSES",
    "linearize_8bit",
    "load_response",
    "read_exr",
    "read_exr_channels",
    "read_linear_image",
    "read_raw",
    "read_rgb",
    "srgb_decode",
    "srgb_encode",
    "write_exr",
    "write_exr_channels",
    "write_png",
]


# ------------------------------------------------------------------------------- EXR
def _rgb_layers(names) -> list:
    """Layer prefixes (``""`` for none, ``"beauty."``) that have ``R``, ``G`` and ``B``."""
    prefixes = {n[:-1] for n in names if n[-1:] in ("R", "G", "B") and (len(n) == 1 or
                                                                         n[-2] == ".")}  # fmt: skip
    return sorted(p for p in prefixes if all(p + c in names for c in "RGB"))


def read_exr(path, layer: str | None = None) -> np.ndarray:
    """An RGB EXR image as (H, W, 3) float32 (OpenEXR >= 3.3 ``File`` API, first part).

    Parameters
    ----------
    path : str or Path
        An EXR with ``R``, ``G``, ``B`` channels (an ``A`` channel and any others are
        ignored), possibly under a layer prefix (``beauty.R``, ``beauty.G``, ...), or a
        ``Y`` channel (repeated to RGB).
    layer : str, optional
        The layer to read (``"beauty"`` reads ``beauty.R, beauty.G, beauty.B``; ``""``
        the unprefixed channels).  By default the unprefixed ``R, G, B`` when present,
        else the first layer with ``R, G, B`` in sorted name order, else ``Y``.

    Returns
    -------
    (H, W, 3) float32

    Raises
    ------
    InputError
        When the file cannot be read or has no such channels (naming the file and the
        channels it has).
    """

    path = Path(path)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = {k: c.pixels for k, c in f.channels().items()}
    except Exception as exc:
        raise InputError(f"{path}: cannot read EXR ({exc})") from None
    layers = _rgb_layers(channels)
    if layer is not None:
        prefix = f"{layer}." if layer else ""
        if prefix not in layers and prefix + "Y" not in channels:
            raise InputError(f"{path}: no layer {layer!r} with R, G, B or Y channels "
                             f"(have {sorted(channels)})")  # fmt: skip
    elif layers:
        prefix = layers[0]  # "" sorts first: the unprefixed channels win
    elif "Y" in channels:
        prefix = ""
    else:
        raise InputError(f"{path}: no R, G, B (or Y) channels, in any layer "
                         f"(have {sorted(channels)})")  # fmt: skip
    if prefix in layers:
        planes = [np.asarray(channels[prefix + c]) for c in "RGB"]
    else:
        planes = [np.asarray(channels[prefix + "Y"])] * 3
    if planes[0].ndim != 2 or any(p.shape != planes[0].shape for p in planes):
        raise InputError(f"{path}: channels of differing or sub-sampled size")
    return np.ascontiguousarray(np.stack(planes, axis=-1), dtype=np.float32)


def write_exr(path, rgb) -> Path:
    """Write (H, W, 3) float32 radiance as a ZIP-compressed RGB EXR, atomically.

    Parameters
    ----------
    path : str or Path
        Its folder is created when missing.
    rgb : (H, W, 3) array_like
        Converted to float32.

    Returns
    -------
    Path
    """
    arr = np.ascontiguousarray(np.asarray(rgb, dtype=np.float32))
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise InputError(f"write_exr: expected an (H, W, 3) array, got {arr.shape}")
    return _write_exr(path, {"RGB": arr})


def _write_exr(path, channels: dict) -> Path:
    """ZIP-compressed scanline EXR through a temporary file beside ``path``."""

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    tmp = path.with_name(f".{path.name}.tmp.exr")
    try:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_exr_channels(path, channels: dict) -> Path:
    """Write named (H, W) float32 channels as a ZIP-compressed EXR, atomically.

    OpenEXR stores channels sorted by name; :func:`read_exr_channels` returns them so.

    Parameters
    ----------
    path : str or Path
    channels : dict
        ``{name: (H, W) array_like}``, one common shape.

    Returns
    -------
    Path
    """
    chans = {k: np.ascontiguousarray(np.asarray(a, dtype=np.float32)) for k, a in channels.items()}
    shapes = {a.shape for a in chans.values()}
    if not chans or len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise InputError(f"write_exr_channels: channels need one common (H, W) shape, got {shapes}")
    return _write_exr(path, chans)


def read_exr_channels(path) -> dict:
    """All channels of an EXR as ``{name: (H, W) float32}`` (multi-part channels split).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    dict
    """

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: not found")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            out = {k: np.asarray(c.pixels, dtype=np.float32) for k, c in f.channels().items()}
    except Exception as exc:
        raise InputError(f"{path}: cannot read EXR ({exc})") from None
    return out


# ------------------------------------------------------------------------- PNG, TIFF
def _read_cv2(path: Path) -> np.ndarray:
    """An image file through OpenCV, unchanged depth, as (H, W, 3) RGB."""

    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise InputError(f"{path}: cannot read image")
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    return arr[:, :, :3][:, :, ::-1]  # BGR -> RGB


#: camera raw files read through rawpy (LibRaw), by extension (lower case)
RAW_EXTENSIONS = (".dng", ".cr2", ".cr3", ".crw", ".nef", ".nrw", ".arw", ".srf", ".sr2",
                  ".raf", ".orf", ".rw2", ".rwl", ".pef", ".srw", ".3fr", ".iiq", ".erf",
                  ".kdc", ".dcr", ".mrw", ".mos", ".x3f")  # fmt: skip
#: named responses of 8-bit images (besides a response file)
RESPONSES = ("srgb",)


def read_raw(path, white_balance=None) -> np.ndarray:
    """A camera raw file (DNG, CR2, NEF, ARW, ...) as linear camera RGB in [0, 1].

    Developed by LibRaw (``rawpy``) with no tone curve and no brightening:
    ``postprocess(gamma=(1, 1), no_auto_bright=True, adjust_maximum_thr=0,
    output_bps=16, output_color=ColorSpace.raw, user_flip=0)``.  The colour space is the
    camera's own (white-balanced sensor RGB, no colour matrix): each channel stays a
    linear function of its own sensor values, so a clipped sensor value clips only its
    channel.  LibRaw subtracts the black level and scales ``white level - black`` to the
    code 65535 in the channel of the smallest white-balance multiplier (the others by
    their multiplier, clipped at 65535); the codes are divided by 65535, so 1.0 is the
    white level and a pixel at 1.0 is saturated (as the maximum code of a 16-bit PNG).
    The pixels are in the sensor's orientation (the file's orientation flag is not
    applied: registration tools see the same pixels).

    Parameters
    ----------
    path : str or Path
    white_balance : sequence of 3 or 4 positive floats, optional
        Multipliers ``R, G, B[, G2]`` (``G2 = G`` when three are given); by default the
        file's as-shot white balance.

    Returns
    -------
    (H, W, 3) float32

    Raises
    ------
    InputError
        For a missing or unreadable file, or a bad white balance.
    """
    import rawpy

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image not found")
    wb = None
    if white_balance is not None:
        wb = [float(x) for x in white_balance]
        if len(wb) == 3:
            wb.append(wb[1])
        if len(wb) != 4 or not all(np.isfinite(x) and x > 0 for x in wb):
            raise InputError(f"{path}: white balance must be 3 or 4 positive multipliers "
                             f"(R G B [G2]), got {list(white_balance)}")  # fmt: skip
    try:
        with rawpy.imread(str(path)) as raw:
            rgb = raw.postprocess(
                gamma=(1, 1), no_auto_bright=True, adjust_maximum_thr=0.0, output_bps=16,
                output_color=rawpy.ColorSpace.raw, use_camera_wb=wb is None, user_wb=wb,
                user_flip=0,
            )  # fmt: skip
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read camera raw ({exc})") from None
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise InputError(f"{path}: camera raw developed to shape {rgb.shape}, not RGB")
    return np.ascontiguousarray(rgb[:, :, :3], dtype=np.float32) / np.float32(65535.0)


def srgb_decode(encoded) -> np.ndarray:
    """The inverse sRGB transfer function (IEC 61966-2-1): encoded values in [0, 1] to
    linear (:func:`srgb_encode` inverted).

    Parameters
    ----------
    encoded : array_like

    Returns
    -------
    ndarray (float64)
    """
    v = np.clip(np.asarray(encoded, dtype=np.float64), 0.0, 1.0)
    return np.where(v <= 0.04045, v / 12.92, np.power((v + 0.055) / 1.055, 2.4))


def load_response(path) -> np.ndarray:
    """The inverse response ``g`` (256, 3) of a response file: the ``calibration.json``
    written by ``lumitexel calibrate`` (its ``response.g``, normalized to
    ``g(255) = 1``), or a JSON object ``{"g": [[r, g, b], ...]}`` of 256 rows.

    Raises
    ------
    InputError
        When the file is missing, holds no response, or the curve is not 256 increasing
        positive rows.
    """
    import json

    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: response file not found") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read response file ({exc})") from None
    resp = obj.get("response", obj) if isinstance(obj, dict) else None
    g = resp.get("g") if isinstance(resp, dict) else None
    if g is None:
        raise InputError(f"{path}: no response curve (expected `response.g`, as written by "
                         "`lumitexel calibrate` from 8-bit brackets)")  # fmt: skip
    try:
        g = np.asarray(g, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: response.g is not a table of numbers") from None
    if g.shape != (256, 3) or not np.all(np.isfinite(g)) or np.any(g < 0) or g[-1].min() <= 0:
        raise InputError(f"{path}: response.g must be 256 rows of 3 finite non-negative "
                         f"numbers, got shape {g.shape}")  # fmt: skip
    if np.any(np.diff(g, axis=0) < 0):
        raise InputError(f"{path}: response.g must be non-decreasing")
    return g / g[-1]


def linearize_8bit(codes, response) -> np.ndarray:
    """8-bit codes (H, W, 3) to linear values through a declared response.

    Parameters
    ----------
    codes : (H, W, 3) uint8
    response : str, Path or (256, 3) array
        ``"srgb"`` (the inverse sRGB transfer, IEC 61966-2-1), a response file
        (:func:`load_response`), or the inverse response ``g`` itself (normalized here
        to ``g(255) = 1``).  Code 255 maps to 1.0 either way (saturated, as the maximum
        code of a 16-bit image).

    Returns
    -------
    (H, W, 3) float32
    """
    if isinstance(response, str) and response.lower() == "srgb":
        g = np.repeat(srgb_decode(np.arange(256) / 255.0)[:, None], 3, axis=1)
    elif isinstance(response, (str, Path)):
        g = load_response(response)
    else:
        g = np.asarray(response, dtype=np.float64)
        if g.shape != (256, 3) or g[-1].min() <= 0:
            raise InputError(f"response curve must be (256, 3) with g(255) > 0, got {g.shape}")
        g = g / g[-1]
    z = np.asarray(codes)
    lut = g.astype(np.float32)
    return np.ascontiguousarray(np.stack([lut[z[..., c], c] for c in range(3)], axis=-1))


def read_linear_image(path, layer: str | None = None, *, response=None,
                      white_balance=None) -> np.ndarray:  # fmt: skip
    """A linear-radiance image: EXR (float), 16-bit PNG/TIFF declared linear, camera raw,
    or an 8-bit image with a declared response.

    Parameters
    ----------
    path : str or Path
    layer : str, optional
        An EXR's layer (:func:`read_exr`).
    response : str, Path or (256, 3) array, optional
        The response of 8-bit images (:func:`linearize_8bit`): ``"srgb"`` or a response
        file of ``lumitexel calibrate``.  Without one an 8-bit image is refused; 16-bit,
        float and raw images ignore it (they are linear).
    white_balance : sequence of float, optional
        Camera raw only (:func:`read_raw`): multipliers instead of the file's.

    Returns
    -------
    (H, W, 3) float32
        16-bit codes divided by 65535, float files unchanged, raw scaled by the white
        level, 8-bit codes through the response; 1.0 is the saturation of an integer-coded
        image.

    Raises
    ------
    InputError
        For an unreadable file or an 8-bit image without a declared response.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        return read_exr(path, layer)
    if suffix in RAW_EXTENSIONS:
        return read_raw(path, white_balance)
    arr = _read_cv2(path)
    if arr.dtype == np.uint8:
        if response is None:
            raise InputError(
                f"{path}: an 8-bit image is not linear radiance: declare its response "
                '(capture.json `"response": "srgb"` or a response file of `lumitexel '
                "calibrate`; `lumitexel import ... --response srgb`), or use EXR, 16-bit "
                "or camera raw"
            )
        return linearize_8bit(arr, response)
    if arr.dtype != np.uint16 and arr.dtype.kind != "f":
        raise InputError(f"{path}: {arr.dtype} samples are not linear radiance (use EXR, "
                         "16 bit or camera raw)")  # fmt: skip
    scale = 65535.0 if arr.dtype == np.uint16 else 1.0
    return np.ascontiguousarray(arr, dtype=np.float32) / np.float32(scale)


def read_rgb(path) -> tuple[np.ndarray, int]:
    """An RGB image as float32 in [0, 1] and its bit depth (TGA via Pillow, else OpenCV).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    image : (H, W, 3) float32
        8-bit codes / 255, 16-bit codes / 65535, float images unchanged.
    bit_depth : int
        8, 16 or 32 (float).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image not found")
    if path.suffix.lower() == ".tga":
        try:
            with Image.open(path) as im:
                arr = np.asarray(im.convert("RGB"))
        except OSError as exc:
            raise InputError(f"{path}: cannot read image ({exc})") from None
        return arr.astype(np.float32) / 255.0, 8
    arr = _read_cv2(path)
    if arr.dtype == np.uint16:
        return arr.astype(np.float32) / 65535.0, 16
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0, 8
    return arr.astype(np.float32), 32


#: How an integer image's codes were made from the values (:func:`dequantize`).
QUANTIZATIONS = ("round", "floor")


def dequantize(img, bit_depth: int, quantization: str = "round") -> np.ndarray:
    """The values an integer image's codes stand for, from :func:`read_rgb`'s output.

    Parameters
    ----------
    img : (H, W, 3) float
        ``read_rgb``'s values: codes ``c`` over ``2^b - 1``.
    bit_depth : int
        ``b``: 8 or 16 (32, a float image, is returned unchanged).
    quantization : {"round", "floor"}
        ``"round"``: each code is the value rounded to the nearest code (a camera's
        converter), so ``c / (2^b - 1)`` is its mean and ``img`` is returned unchanged.
        ``"floor"``: the code is the value truncated, ``c = floor(2^b v)`` (an image cut
        from a deeper one by a shift, as the 8-bit DiLiGenT copies: every pixel the 16-bit
        original shifted right by 8 bits); the code then stands for
        ``[c, c + 1) / 2^b``, whose mean ``(c + 1/2) / 2^b`` is returned.  Reading such an
        image as ``c / (2^b - 1)`` biases every value low by half a code: 5 % at code 10,
        so dark samples (grazing light) pull photometric-stereo normals towards the
        brighter lights.  A black pixel (code 0 in every channel) stays 0: below one
        code, mostly shadow, left out as black by the photometric loaders.  A zero
        channel of a pixel that is lit in another channel is a value below one code
        like any other, and reads as half a code: as 0 it would be low by half a code
        (a red surface's blue channel under grazing light).

    Returns
    -------
    (H, W, 3) float32
        (or (H, W) for a gray image, where a pixel is black at code 0)
    """
    if quantization not in QUANTIZATIONS:
        raise InputError(
            f"quantization must be one of {', '.join(QUANTIZATIONS)}, got {quantization!r}"
        )
    if quantization == "round" or int(bit_depth) not in (8, 16):
        return np.asarray(img, dtype=np.float32)
    top = 2.0 ** int(bit_depth)
    code = np.rint(np.asarray(img, dtype=np.float64) * (top - 1.0))
    lit = code > 0.0 if code.ndim < 3 else np.max(code, axis=-1, keepdims=True) > 0.0
    return np.where(lit, (code + 0.5) / top, 0.0).astype(np.float32)


def write_png(path, img) -> Path:
    """Write an 8- or 16-bit image, (H, W) gray or (H, W, 3) RGB, as PNG, atomically.

    Parameters
    ----------
    path : str or Path
    img : (H, W) or (H, W, 3) uint8 or uint16 array

    Returns
    -------
    Path
    """

    a = np.asarray(img)
    if a.ndim == 3:
        a = a[:, :, ::-1]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a))
    if not ok:  # pragma: no cover
        raise InputError(f"{path}: cannot encode PNG")
    return atomic_write(path, lambda fh: fh.write(buf.tobytes()))


def srgb_encode(linear) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1) of linear values clipped to [0, 1].

    Parameters
    ----------
    linear : array_like

    Returns
    -------
    ndarray
        Encoded values in [0, 1] (times 255 and rounded: 8-bit sRGB).
    """
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)
