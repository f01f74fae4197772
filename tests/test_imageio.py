"""Image IO against OpenEXR's and Pillow's own readers and writers, and known codes."""

import cv2
import numpy as np
import OpenEXR
import pytest
from PIL import Image

from lumitexel import InputError
from lumitexel.imageio import (
    dequantize,
    read_exr,
    read_exr_channels,
    read_linear_image,
    read_rgb,
    write_exr,
    write_exr_channels,
    write_png,
)


def _exr_by_openexr(path, channels):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))


def test_write_exr_is_read_back_by_openexr(tmp_path):
    rgb = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32) * 4
    rgb[0, 0] = [0.0, 1e-8, 1e6]  # float32 values survive unchanged
    path = write_exr(tmp_path / "sub" / "a.exr", rgb)
    assert path == tmp_path / "sub" / "a.exr" and not list(path.parent.glob(".*tmp*"))
    with OpenEXR.File(str(path), separate_channels=True) as f:
        assert f.header()["compression"] == OpenEXR.ZIP_COMPRESSION
        ch = f.channels()
        assert sorted(ch) == ["B", "G", "R"]
        for i, c in enumerate("RGB"):
            np.testing.assert_array_equal(ch[c].pixels, rgb[:, :, i])
    got = read_exr(path)
    assert got.dtype == np.float32 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, rgb)


def test_read_exr_of_separate_and_luminance_channels(tmp_path):
    r, g, b = (np.full((3, 4), v, np.float32) for v in (0.25, 0.5, 2.0))
    _exr_by_openexr(tmp_path / "rgb.exr", {"R": r, "G": g, "B": b})
    np.testing.assert_array_equal(read_exr(tmp_path / "rgb.exr")[1, 2], [0.25, 0.5, 2.0])
    y = np.arange(12, dtype=np.float32).reshape(3, 4)
    _exr_by_openexr(tmp_path / "y.exr", {"Y": y})
    got = read_exr(tmp_path / "y.exr")
    np.testing.assert_array_equal(got, np.repeat(y[..., None], 3, axis=2))
    _exr_by_openexr(tmp_path / "z.exr", {"Z": y})
    with pytest.raises(
        InputError, match=r"no R, G, B \(or Y\) channels, in any layer \(have \[.Z.\]\)"
    ):
        read_exr(tmp_path / "z.exr")
    (tmp_path / "bad.exr").write_bytes(b"junk")
    with pytest.raises(InputError, match="cannot read EXR"):
        read_exr(tmp_path / "bad.exr")
    with pytest.raises(InputError, match=r"expected an \(H, W, 3\) array, got \(3, 4\)"):
        write_exr(tmp_path / "c.exr", y)


def test_multichannel_exr_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    chans = {name: rng.random((6, 5)).astype(np.float32) for name in ("w.2", "w.10", "a", "Z")}
    write_exr_channels(tmp_path / "m.exr", chans)
    with OpenEXR.File(str(tmp_path / "m.exr"), separate_channels=True) as f:
        theirs = {k: np.asarray(c.pixels) for k, c in f.channels().items()}
    got = read_exr_channels(tmp_path / "m.exr")
    assert list(got) == sorted(chans)  # OpenEXR's order: sorted by name
    assert sorted(theirs) == sorted(chans)
    for k, a in chans.items():
        np.testing.assert_array_equal(got[k], a)
        np.testing.assert_array_equal(theirs[k], a)
    with pytest.raises(InputError, match="one common"):
        write_exr_channels(tmp_path / "x.exr", {"a": np.zeros((2, 2)), "b": np.zeros((2, 3))})
    with pytest.raises(InputError, match="not found"):
        read_exr_channels(tmp_path / "missing.exr")


def test_read_linear_image_of_png_codes(tmp_path):
    codes = np.array([[[0, 1, 65535], [32768, 1000, 65534]]], np.uint16)  # (1, 2, 3) RGB
    cv2.imwrite(str(tmp_path / "b.png"), codes[..., ::-1])  # OpenCV writes BGR
    got = read_linear_image(tmp_path / "b.png")
    assert got.shape == (1, 2, 3) and got.dtype == np.float32
    np.testing.assert_array_equal(got, codes.astype(np.float32) / np.float32(65535))
    assert got[0, 0, 2] == 1.0 and got[0, 0, 0] == 0.0
    gray = np.array([[0, 13107], [52428, 65535]], np.uint16)  # 0, 0.2, 0.8, 1
    cv2.imwrite(str(tmp_path / "g.png"), gray)
    np.testing.assert_allclose(read_linear_image(tmp_path / "g.png")[..., 1],
                               [[0.0, 0.2], [0.8, 1.0]], atol=1e-7)  # fmt: skip
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(InputError, match="8-bit image is not linear"):
        read_linear_image(tmp_path / "c.png")
    (tmp_path / "d.png").write_bytes(b"junk")
    with pytest.raises(InputError, match="cannot read image"):
        read_linear_image(tmp_path / "d.png")
    rgb = np.random.default_rng(2).random((3, 4, 3)).astype(np.float32)
    write_exr(tmp_path / "e.exr", rgb)
    np.testing.assert_array_equal(read_linear_image(tmp_path / "e.exr"), rgb)


def test_read_rgb_of_8_and_16_bit_and_tga(tmp_path):
    rgb8 = np.array([[[255, 0, 51], [102, 204, 1]]], np.uint8)
    Image.fromarray(rgb8).save(tmp_path / "a.png")  # Pillow writes RGB
    img, depth = read_rgb(tmp_path / "a.png")
    assert depth == 8
    np.testing.assert_allclose(img[0, 0], [1.0, 0.0, 0.2], atol=1e-7)
    np.testing.assert_allclose(img[0, 1], [0.4, 0.8, 1 / 255], atol=1e-7)
    Image.fromarray(rgb8).save(tmp_path / "a.tga")
    tga, depth = read_rgb(tmp_path / "a.tga")
    assert depth == 8
    np.testing.assert_array_equal(tga, img)
    cv2.imwrite(str(tmp_path / "b.png"), np.array([[0, 65535, 13107]], np.uint16))
    img, depth = read_rgb(tmp_path / "b.png")
    assert depth == 16 and img.shape == (1, 3, 3)
    np.testing.assert_allclose(img[0, :, 0], [0.0, 1.0, 0.2], atol=1e-7)
    with pytest.raises(InputError, match="image not found"):
        read_rgb(tmp_path / "none.png")


def test_dequantize_truncated_codes_is_the_mean_of_each_codes_interval():
    # the 16-bit values 0 .. 65535, truncated to 8 bits by a shift (DiLiGenT's copies):
    # each 8-bit code holds 256 of them, and their mean is (c + 1/2) / 256 of full scale
    v16 = np.arange(65536)
    code = (v16 >> 8).astype(np.float64)
    img = np.tile((code / 255.0)[:, None], (1, 3)).astype(np.float32)
    out = dequantize(img, 8, "floor")
    assert out.dtype == np.float32
    mean = np.array([np.mean(v16[(v16 >> 8) == c]) / 65535.0 for c in range(256)])
    # (c + 1/2) / 256 is the continuous interval's mean: the 16-bit codes' mean differs
    # by under one 16-bit code (1 / 65535 = 1.5e-5), where the two scales' tops differ
    np.testing.assert_allclose(out[::256, 0][1:], mean[1:], rtol=0, atol=1e-5)
    assert np.all(out[:256] == 0.0)  # code 0: below one code, left as black
    # rounding (a camera's converter): c / 255 is already the mean; returned as read
    np.testing.assert_array_equal(dequantize(img, 8, "round"), img)
    f32 = np.array([[[0.3, 0.2, 0.1]]], np.float32)
    np.testing.assert_array_equal(dequantize(f32, 32, "floor"), f32)  # a float image
    # a zero channel of a lit pixel is half a code; a black pixel stays black
    v = np.array([[[0, 1, 65535], [0, 0, 0]]]) / 65535.0
    want = [[0.5 / 65536, 1.5 / 65536, 65535.5 / 65536], [0, 0, 0]]
    np.testing.assert_allclose(dequantize(v, 16, "floor")[0], want)
    gray = np.array([[0, 3, 255]]) / 255.0  # a gray image: each pixel on its own
    np.testing.assert_allclose(dequantize(gray, 8, "floor"), [[0, 3.5 / 256, 255.5 / 256]])
    with pytest.raises(InputError, match="quantization must be one of round, floor"):
        dequantize(img, 8, "ceil")


def test_dequantize_reads_a_dark_channel_of_a_lit_pixel_without_bias():
    # a red surface: 16-bit blue values 0 .. 255 (code 0 after the shift) beside a bright
    # red; the truth is the 16-bit value, the reading's bias over those pixels must be a
    # small fraction of a code (reading the zero channel as 0: low by half a code)
    rng = np.random.default_rng(3)
    v16 = np.stack([rng.integers(20000, 60000, 4000), rng.integers(256, 3000, 4000),
                    rng.integers(0, 256, 4000)], axis=1)[None]  # fmt: skip
    img = ((v16 >> 8) / 255.0).astype(np.float32)
    out = dequantize(img, 8, "floor").astype(np.float64)
    code = 1.0 / 256.0
    bias = np.mean(out[0, :, 2] - v16[0, :, 2] / 65535.0) / code
    assert abs(bias) < 0.05  # sampling error of 4000 uniform values: ~0.005 codes
    assert np.mean(0.0 - v16[0, :, 2] / 65535.0) / code < -0.45  # what a 0 would be


def test_write_png_is_rgb_for_pillow(tmp_path):
    rgb8 = np.array([[[255, 0, 10], [1, 2, 3]]], np.uint8)
    write_png(tmp_path / "a.png", rgb8)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "a.png")), rgb8)
    gray16 = np.array([[0, 40000], [65535, 7]], np.uint16)
    write_png(tmp_path / "g.png", gray16)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "g.png"), cv2.IMREAD_UNCHANGED),
                                  gray16)  # fmt: skip


def test_srgb_encode_known_values():
    from lumitexel.imageio import srgb_encode

    # IEC 61966-2-1: linear 0.5 -> 0.7353570, 0.18 -> 0.4613561; the linear segment
    # below 0.0031308; out-of-range values clipped
    got = srgb_encode(np.array([-1.0, 0.0, 0.001, 0.0031308, 0.18, 0.5, 1.0, 3.0]))
    want = [0.0, 0.0, 0.01292, 0.040449936, 0.4613561, 0.7353570, 1.0, 1.0]
    np.testing.assert_allclose(got, want, atol=2e-7)


def _planes(seed=1, shape=(4, 6)):
    rng = np.random.default_rng(seed)
    return {c: rng.random(shape).astype(np.float32) * 3 for c in "RGBA"}


def test_read_exr_of_rgba_ignores_alpha(tmp_path):
    p = _planes()
    _exr_by_openexr(tmp_path / "rgba.exr", dict(p))
    want = np.stack([p["R"], p["G"], p["B"]], axis=-1)
    np.testing.assert_array_equal(read_exr(tmp_path / "rgba.exr"), want)
    np.testing.assert_array_equal(read_linear_image(tmp_path / "rgba.exr"), want)
    # the same as one interleaved RGBA group (OpenEXR's own grouping)
    _exr_by_openexr(tmp_path / "group.exr", {"RGBA": np.stack([p[c] for c in "RGBA"], axis=-1)})
    np.testing.assert_array_equal(read_exr(tmp_path / "group.exr"), want)
    # half floats are widened
    _exr_by_openexr(tmp_path / "half.exr", {c: p[c].astype(np.float16) for c in "RGBA"})
    got = read_exr(tmp_path / "half.exr")
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, want.astype(np.float16).astype(np.float32))


def test_read_exr_of_layers(tmp_path):
    beauty, diffuse, bare = _planes(1), _planes(2), _planes(3)
    chans = {f"beauty.{c}": a for c, a in beauty.items()}
    chans |= {f"diffuse.{c}": diffuse[c] for c in "RGB"}
    chans["depth.Z"] = bare["A"]
    path = tmp_path / "layers.exr"
    _exr_by_openexr(path, chans)

    def rgb(p):
        return np.stack([p[c] for c in "RGB"], axis=-1)

    # no unprefixed R, G, B: the first layer in sorted order
    np.testing.assert_array_equal(read_exr(path), rgb(beauty))
    np.testing.assert_array_equal(read_exr(path, layer="diffuse"), rgb(diffuse))
    np.testing.assert_array_equal(read_linear_image(path, layer="diffuse"), rgb(diffuse))
    with pytest.raises(InputError, match=r"layers\.exr: no layer 'depth' with R, G, B or Y .*"
                                         r"'beauty\.A'.*'depth\.Z'"):  # fmt: skip
        read_exr(path, layer="depth")
    with pytest.raises(InputError, match=r"no layer '' with R, G, B"):
        read_exr(path, layer="")
    # unprefixed R, G, B win over layers
    _exr_by_openexr(tmp_path / "both.exr", chans | {c: bare[c] for c in "RGB"})
    np.testing.assert_array_equal(read_exr(tmp_path / "both.exr"), rgb(bare))
    np.testing.assert_array_equal(read_exr(tmp_path / "both.exr", layer="beauty"), rgb(beauty))


def test_read_exr_without_rgb_names_the_file_and_channels(tmp_path):
    p = _planes()
    _exr_by_openexr(tmp_path / "rg.exr", {"R": p["R"], "G": p["G"], "beauty.R": p["B"]})
    with pytest.raises(InputError, match=r"rg\.exr: no R, G, B \(or Y\) channels, in any layer "
                                         r"\(have \['G', 'R', 'beauty\.R'\]\)"):  # fmt: skip
        read_exr(tmp_path / "rg.exr")
    (tmp_path / "junk.exr").write_bytes(b"not an exr")
    with pytest.raises(InputError, match=r"junk\.exr: cannot read EXR"):
        read_exr(tmp_path / "junk.exr")
