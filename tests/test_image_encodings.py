"""Camera raw (rawpy / LibRaw), 8-bit images with a declared response, the flash studio
(issue 19, sections 2 and 3)."""

from __future__ import annotations

import json
import os
import struct

import cv2
import numpy as np
import pytest
import trimesh

from lumitexel import InputError, Lafortune
from lumitexel.capture import load_capture
from lumitexel.geometry import Mesh
from lumitexel.imageio import (
    linearize_8bit,
    load_response,
    read_linear_image,
    read_raw,
    srgb_decode,
    srgb_encode,
)
from lumitexel.importers import GL_TO_CV, import_capture
from lumitexel.studio import StudioScene, studio_capture

GLOSSY = Lafortune.modified_phong([0.4, 0.25, 0.15], [20.0])


# ------------------------------------------------------------------ a minimal DNG
def write_dng(path, cfa, black=64, white=4095, neutral=(1.0, 1.0, 1.0)):
    """An uncompressed RGGB Bayer DNG 1.4 of the uint16 codes ``cfa`` (H, W), written
    byte by byte (TIFF little endian, one IFD, one strip): identity colour matrix,
    ``AsShotNeutral`` = 1 / the as-shot white-balance multipliers.  LibRaw refuses
    images under 22 pixels a side."""
    cfa = np.ascontiguousarray(cfa, dtype="<u2")
    h, w = cfa.shape
    data = cfa.tobytes()

    def rat(vals, fmt):
        return b"".join(struct.pack(fmt, round(v * 10000), 10000) for v in vals)

    short, long_ = (lambda *v: struct.pack(f"<{len(v)}H", *v)), (lambda v: struct.pack("<I", v))
    entries = [  # tag, type (1 byte, 2 ascii, 3 short, 4 long, 5 rational, 10 srational)
        (254, 4, 1, long_(0)), (256, 4, 1, long_(w)), (257, 4, 1, long_(h)),
        (258, 3, 1, short(16)), (259, 3, 1, short(1)), (262, 3, 1, short(32803)),
        (271, 2, 10, b"lumitexel\0"), (272, 2, 5, b"test\0"), (273, 4, 1, None),
        (274, 3, 1, short(1)), (277, 3, 1, short(1)), (278, 4, 1, long_(h)),
        (279, 4, 1, long_(len(data))), (284, 3, 1, short(1)), (33421, 3, 2, short(2, 2)),
        (33422, 1, 4, bytes([0, 1, 1, 2])), (50706, 1, 4, bytes([1, 4, 0, 0])),
        (50708, 2, 15, b"lumitexel test\0"), (50714, 4, 1, long_(black)),
        (50717, 4, 1, long_(white)), (50721, 10, 9, rat([1, 0, 0, 0, 1, 0, 0, 0, 1], "<ii")),
        (50728, 5, 3, rat(neutral, "<II")), (50778, 3, 1, short(21)),
    ]  # fmt: skip
    extra_at = 8 + 2 + 12 * len(entries) + 4
    extra, where = b"", {}
    for tag, _, _, pay in entries:
        if pay is not None and len(pay) > 4:
            where[tag] = extra_at + len(extra)
            extra += pay + b"\0" * (len(pay) % 2)
    out = b"II*\0" + long_(8) + struct.pack("<H", len(entries))
    for tag, typ, cnt, pay in entries:
        pay = long_(extra_at + len(extra)) if tag == 273 else pay
        val = long_(where[tag]) if len(pay) > 4 else pay.ljust(4, b"\0")
        out += struct.pack("<HHI", tag, typ, cnt) + val
    path.write_bytes(out + long_(0) + extra + data)
    return path


def _bayer(h, w, rgb):
    """RGGB mosaic of one colour (codes per channel)."""
    cfa = np.zeros((h, w), np.uint16)
    r, g, b = rgb
    cfa[0::2, 0::2], cfa[0::2, 1::2], cfa[1::2, 0::2], cfa[1::2, 1::2] = r, g, g, b
    return cfa


def test_dng_reads_back_as_linear_sensor_values(tmp_path):
    black, white = 64, 4095
    codes = (1064, 2064, 564)
    path = write_dng(tmp_path / "a.DNG", _bayer(32, 40, codes), black, white)
    img = read_linear_image(path)  # dispatch by extension, any case
    assert img.shape == (32, 40, 3) and img.dtype == np.float32
    want = (np.asarray(codes) - black) / (white - black)
    # within the 16-bit output quantization (LibRaw's integer scaling), far below one
    # sensor step 1 / (white - black)
    np.testing.assert_allclose(img.reshape(-1, 3), np.broadcast_to(want, (32 * 40, 3)),
                               atol=2.0 / 65535)  # fmt: skip
    # a given white balance multiplies (normalized to the smallest multiplier, 1)
    np.testing.assert_allclose(read_raw(path, (2.0, 1.0, 1.0))[8, 8], want * [2, 1, 1],
                               atol=3.0 / 65535)  # fmt: skip
    # the file's as-shot white balance (AsShotNeutral = 1 / multipliers)
    shot = write_dng(tmp_path / "b.dng", _bayer(32, 40, codes), black, white, (0.5, 1.0, 0.8))
    np.testing.assert_allclose(read_raw(shot)[8, 8], want * [2.0, 1.0, 1.25], atol=3.0 / 65535)
    np.testing.assert_allclose(read_raw(shot, (1, 1, 1, 1))[8, 8], want, atol=2.0 / 65535)


def test_raw_saturation_reads_as_one(tmp_path):
    cfa = _bayer(32, 32, (1000, 1000, 1000))
    cfa[8:24, 8:24] = 4095  # sensor saturated in every channel
    img = read_raw(write_dng(tmp_path / "s.dng", cfa))
    assert np.all(img[12:20, 12:20] == 1.0) and img[:4, :4].max() < 0.3
    # a white balance pushes a channel past the white level: clipped to 1.0 too
    img = read_raw(write_dng(tmp_path / "t.dng", _bayer(32, 32, (3000, 1000, 1000))), (2, 1, 1))
    assert np.all(img[..., 0] == 1.0)


def test_raw_errors(tmp_path):
    (tmp_path / "junk.nef").write_bytes(b"not a raw file")
    with pytest.raises(InputError, match="junk.nef: cannot read camera raw"):
        read_linear_image(tmp_path / "junk.nef")
    with pytest.raises(InputError, match="not found"):
        read_raw(tmp_path / "missing.cr2")
    path = write_dng(tmp_path / "a.dng", _bayer(32, 32, (500, 500, 500)))
    with pytest.raises(InputError, match="white balance must be 3 or 4 positive"):
        read_raw(path, (1.0, -1.0, 1.0))


# ------------------------------------------------------------------ 8-bit with a response
def test_8bit_srgb_png_decodes_by_the_closed_form(tmp_path):
    codes = np.arange(256, dtype=np.uint8).reshape(16, 16)
    rgb = np.stack([codes, codes[::-1], codes.T], axis=-1)
    cv2.imwrite(str(tmp_path / "s.png"), rgb[..., ::-1])
    with pytest.raises(InputError, match=r"8-bit image is not linear radiance: declare its "
                       r"response .*\"response\": \"srgb\".*--response srgb"):  # fmt: skip
        read_linear_image(tmp_path / "s.png")
    got = read_linear_image(tmp_path / "s.png", response="srgb")
    v = rgb / 255.0
    closed = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(got, closed, rtol=1e-6, atol=1e-9)
    assert got[15, 15, 0] == 1.0 and got[0, 0, 0] == 0.0  # 255: saturated, as 16-bit 65535
    # the inverse of srgb_encode to the 8-bit rounding
    lin = np.linspace(0, 1, 1001)
    back = srgb_decode(np.round(srgb_encode(lin) * 255) / 255)
    assert np.abs(back - lin).max() < 0.01


def test_8bit_through_a_calibrate_response_file(tmp_path):
    g = np.stack([np.linspace(0, 2, 256) ** p for p in (2.0, 2.2, 1.8)], axis=1)
    doc = tmp_path / "calibration.json"
    doc.write_text(json.dumps({"response": {"method": "debevec", "g": g.tolist()}}))
    np.testing.assert_allclose(load_response(doc), g / g[-1])
    codes = np.array([[[0, 128, 255], [10, 20, 30]]], np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), codes[..., ::-1])
    got = read_linear_image(tmp_path / "a.png", response=doc)
    want = np.stack([(g / g[-1])[codes[..., c], c] for c in range(3)], axis=-1)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    np.testing.assert_array_equal(linearize_8bit(codes, g), got)
    (tmp_path / "bad.json").write_text(json.dumps({"intrinsics": {}}))
    with pytest.raises(InputError, match="no response curve"):
        read_linear_image(tmp_path / "a.png", response=tmp_path / "bad.json")
    # 16-bit and float images are linear whatever the response
    c16 = np.full((2, 2, 3), 65535, np.uint16)
    cv2.imwrite(str(tmp_path / "b.png"), c16)
    assert np.all(read_linear_image(tmp_path / "b.png", response="srgb") == 1.0)


def _one_view_capture(tmp_path, image, **top):
    (tmp_path / "mesh.ply").write_text("ply\n")
    doc = {"format": "lumitexel-capture", "version": 1, "mesh": "mesh.ply", **top,
           "cameras": {"c": {"model": "PINHOLE", "width": 4, "height": 3, "fx": 5.0,
                             "fy": 5.0, "cx": 1.5, "cy": 1.0}},
           "views": [{"id": "v0", "camera": "c", "world_to_camera": np.eye(4).tolist(),
                      "image": image, "light": {"position": [0, 0, 0],
                                                "intensity": [1, 1, 1]}}]}  # fmt: skip
    (tmp_path / "capture.json").write_text(json.dumps(doc))
    return tmp_path / "capture.json"


def test_capture_level_response_and_white_balance(tmp_path):
    codes = np.full((3, 4, 3), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "v0.jpg"), codes, [cv2.IMWRITE_JPEG_QUALITY, 100])
    with pytest.raises(InputError, match="declare its response"):
        c = load_capture(_one_view_capture(tmp_path, "v0.jpg"))
        c.read_image(c.views[0])
    cap = load_capture(_one_view_capture(tmp_path, "v0.jpg", response="srgb",
                                         white_balance=[2.0, 1.0, 1.5]))  # fmt: skip
    assert cap.response == "srgb" and cap.white_balance == (2.0, 1.0, 1.5)
    np.testing.assert_allclose(cap.read_image(cap.views[0]), srgb_decode(128 / 255), rtol=1e-5)
    doc = cap.to_json()
    assert doc["response"] == "srgb" and doc["white_balance"] == [2.0, 1.0, 1.5]
    (tmp_path / "cal.json").write_text(json.dumps({"response": {"g": [[i, i, i] for i in
                                                                      range(256)]}}))  # fmt: skip
    cap = load_capture(_one_view_capture(tmp_path, "v0.jpg", response="cal.json"))
    assert cap.response == (tmp_path / "cal.json").resolve()
    assert cap.to_json()["response"] == "cal.json"
    for bad, msg in [
        ({"response": 3}, r"response: expected 'srgb' or a response file"),
        ({"response": "nope.json"}, "response: file not found"),
        ({"response": "v0.jpg"}, "response: .*cannot read response file"),
        ({"white_balance": [1, 0, 1]}, r"white_balance\[1\]: must be positive"),
        ({"white_balance": [1, 1]}, "white_balance: expected a list of 3 or 4"),
    ]:
        with pytest.raises(InputError, match=msg):
            load_capture(_one_view_capture(tmp_path, "v0.jpg", **bad))


def test_raw_views_in_a_capture(tmp_path):
    write_dng(tmp_path / "v0.dng", _bayer(24, 24, (2064, 2064, 2064)))
    path = _one_view_capture(tmp_path, "v0.dng", white_balance=[1.0, 1.0, 2.0])
    cap = load_capture(path)
    np.testing.assert_allclose(cap.read_image(cap.views[0])[4, 4],
                               np.array([1, 1, 2]) * 2000 / 4031, atol=3 / 65535)  # fmt: skip


# -------------------------------------------------------------------- import + studio
@pytest.fixture(scope="module")
def flash_capture(tmp_path_factory):
    tm = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    scene = StudioScene(Mesh(tm.vertices, tm.faces, tm.vertices.copy()), [GLOSSY],
                        np.zeros(len(tm.faces), dtype=np.int64))  # fmt: skip
    root = tmp_path_factory.mktemp("flash")
    off = (0.05, -0.1, 0.0)
    cap = studio_capture(root, scene, n_views=6, width=64, height=48, focal=75.0,
                         lights="flash", flash_offset=off)  # fmt: skip
    return cap, off


def test_flash_studio_light_at_the_camera(flash_capture, tmp_path):
    cap, off = flash_capture
    for v in cap.views:
        r, t = v.world_to_camera[:3, :3], v.world_to_camera[:3, 3]
        np.testing.assert_allclose(r @ v.light.position + t, off, atol=1e-12)
        np.testing.assert_allclose(v.light.position, v.camera_centre + r.T @ off, atol=1e-12)
        assert cap.read_image(v).max() > 0
    tm = trimesh.creation.icosphere(subdivisions=1)
    scene = StudioScene(Mesh(tm.vertices, tm.faces, tm.vertices.copy()), [GLOSSY],
                        np.zeros(len(tm.faces), dtype=np.int64))  # fmt: skip
    co = studio_capture(tmp_path / "co", scene, n_views=2, width=24, height=24, focal=30.0,
                        lights="flash")  # fmt: skip
    for v in co.views:
        np.testing.assert_allclose(v.light.position, v.camera_centre, atol=1e-12)
    with pytest.raises(InputError, match="flash"):
        studio_capture(tmp_path / "raw", scene, n_views=2, width=24, height=24, lights="flash",
                       raw=True)  # fmt: skip


def _transforms(cap, path, folder=None, ext=".exr"):
    """The capture as a transforms.json, its images in ``folder`` (default: the capture's)
    with extension ``ext``."""
    (c,) = cap.cameras.values()
    frames = [{"file_path": os.path.relpath((folder or v.image.parent) / f"{v.id}{ext}",
                                            path.parent),
               "transform_matrix": (np.linalg.inv(v.world_to_camera) @ GL_TO_CV).tolist()}
              for v in cap.views]  # fmt: skip
    path.write_text(json.dumps({"camera_model": "OPENCV", "fl_x": c.fx, "fl_y": c.fy,
                                "cx": c.cx + 0.5, "cy": c.cy + 0.5, "w": c.width,
                                "h": c.height, "frames": frames}))  # fmt: skip
    return path


def test_import_8bit_needs_a_response(flash_capture, tmp_path):
    cap, _ = flash_capture
    for v in cap.views:  # 8-bit sRGB photographs beside the EXRs
        img = cap.read_image(v)
        code = np.round(srgb_encode(img / img.max()) * 255).astype(np.uint8)
        cv2.imwrite(str(tmp_path / f"{v.id}.png"), code[..., ::-1])
    doc = _transforms(cap, tmp_path / "transforms.json", tmp_path, ".png")
    with pytest.raises(InputError, match=r"8-bit images are not linear.*--response srgb"):
        import_capture("nerfstudio", doc, tmp_path / "a.json", mesh=cap.mesh)
    new, summary = import_capture("nerfstudio", doc, tmp_path / "b.json", mesh=cap.mesh,
                                  response="srgb", white_balance=(2.0, 1.0, 1.5))  # fmt: skip
    assert "response srgb" in str(summary)
    loaded = load_capture(tmp_path / "b.json")
    assert loaded.response == "srgb" and loaded.white_balance == (2.0, 1.0, 1.5)
    img = loaded.read_image(loaded.views[0])
    ref = cap.read_image(cap.views[0])
    np.testing.assert_allclose(img, ref / ref.max(), atol=0.01)
    for a, b in zip(cap.views, loaded.views, strict=True):  # co-located flash by default
        np.testing.assert_allclose(b.light.position, a.camera_centre, atol=1e-9)


@pytest.mark.slow
def test_flash_capture_reconstructs_end_to_end(flash_capture, tmp_path):
    """A flash studio capture imported (``--light flash --flash-offset``) and reconstructed."""
    from lumitexel.pipeline import ReconstructConfig, reconstruct

    cap, off = flash_capture
    doc = _transforms(cap, tmp_path / "transforms.json")
    import_capture("nerfstudio", doc, tmp_path / "cap" / "capture.json", mesh=cap.mesh,
                   flash_offset=off, intensity=float(cap.views[0].light.intensity[0]))  # fmt: skip
    cfg = ReconstructConfig(materials=1, texture_size=32, report_views=1, normal_iterations=1,
                            heldout=False, refine_rounds=0)  # the import, not the fit  # fmt: skip
    summary = reconstruct(tmp_path / "cap", tmp_path / "work", cfg)
    assert (tmp_path / "work" / "model").is_dir()
    text = json.dumps(summary)
    assert "rms" in text.lower()
