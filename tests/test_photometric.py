import warnings

import cv2
import numpy as np
import pytest
from conftest import SHARED

from lumitexel import InputError
from lumitexel.baselines import woodham
from lumitexel.cli import main
from lumitexel.photometric import (
    PS_DISTANCE,
    load_photometric_stereo,
    photometric_capture,
    photometric_lumitexels,
    photometric_mesh,
)

PSM = SHARED / "data" / "psmImages"
needs_psm = pytest.mark.skipif(not (PSM / "lights.txt").is_file(), reason="../shared absent")


def _sphere_folder(tmp_path, k=8, size=64, seed=0, bits=16):
    """A DiLiGenT-layout folder: a Lambertian sphere under k lights, 16-bit PNGs (``bits``
    8: the 16-bit images shifted right by 8 bits, as DiLiGenT's 8-bit copies)."""
    rng = np.random.default_rng(seed)
    # lights in the data set's frame: x right, y up, z towards the viewer
    lights = rng.normal(size=(k, 3))
    lights[:, 2] = np.abs(lights[:, 2]) + 1.5
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    intens = rng.uniform(0.8, 1.2, (k, 3))
    yy, xx = np.mgrid[0:size, 0:size]
    c, r = (size - 1) / 2, size * 0.4
    u, v = (xx - c) / r, (c - yy) / r  # v up
    inside = u**2 + v**2 < 0.95
    nz = np.sqrt(np.clip(1 - u**2 - v**2, 0, 1))
    normal = np.stack([u, v, nz], axis=-1)  # data-set frame
    albedo = np.array([0.6, 0.4, 0.2])
    for i in range(k):
        shade = np.clip(normal @ lights[i], 0, None)[..., None] * albedo * intens[i]
        img = np.where(inside[..., None], shade, 0.0)
        v16 = (img[..., ::-1] * 65535).astype(np.uint16)
        cv2.imwrite(str(tmp_path / f"{i + 1:03d}.png"),
                    v16 if bits == 16 else (v16 >> 8).astype(np.uint8))  # fmt: skip
    cv2.imwrite(str(tmp_path / "mask.png"), (inside * 255).astype(np.uint8))
    np.savetxt(tmp_path / "light_directions.txt", lights)
    np.savetxt(tmp_path / "light_intensities.txt", intens)
    np.savetxt(tmp_path / "normal.txt", np.where(inside[..., None], normal, 0).reshape(-1, 3))
    return lights, intens, normal, inside, albedo


def test_diligent_folder_roundtrip(tmp_path):
    lights, intens, normal, inside, albedo = _sphere_folder(tmp_path)
    ps = load_photometric_stereo(tmp_path)
    assert ps.images.shape == (8, 64, 64, 3) and ps.bit_depth == 16
    np.testing.assert_allclose(ps.lights, lights * [1, -1, -1], atol=1e-12)  # OpenCV frame
    np.testing.assert_allclose(ps.intensities, intens)
    np.testing.assert_array_equal(ps.mask, inside)
    lt = photometric_lumitexels(ps, normals="woodham")
    cols, rows = lt.texel[:, 0].astype(int), lt.texel[:, 1].astype(int)
    assert np.all(inside[rows, cols])
    np.testing.assert_allclose(lt.view, np.tile([0, 0, -1.0], (lt.n_samples, 1)))
    true = normal[rows, cols] * [1, -1, -1]
    ang = np.degrees(np.arccos(np.clip(np.sum(lt.normal * true, axis=1), -1, 1)))
    # Lambertian data divided by the intensities: Woodham is exact up to 16-bit rounding
    ok = lt.counts >= 4
    assert np.median(ang[ok]) < 0.1
    _, alb, _ = woodham(lt)
    np.testing.assert_allclose(np.median(alb[ok], axis=0), albedo, rtol=2e-3)
    np.testing.assert_allclose(ps.normals[rows, cols], true, atol=1e-6)


def test_truncated_8bit_diligent_copies_are_read_without_bias(tmp_path):
    # DiLiGenT's 8-bit copies (16-bit originals shifted right by 8 bits): read as
    # c / 255, every value is low by half a code on average, most in relative terms on
    # the dark (grazing) samples, which tilts Lambertian normals towards the bright lights
    lights, intens, normal, inside, albedo = _sphere_folder(tmp_path, k=12, bits=8, seed=3)
    assert load_photometric_stereo(tmp_path).quantization == "floor"  # auto
    truth = np.zeros((12, 64, 64, 3))
    for i in range(12):
        shade = np.clip(normal @ lights[i], 0, None)[..., None] * albedo * intens[i]
        truth[i] = np.floor(np.where(inside[..., None], shade, 0.0) * 65535) / 65535
    true_n = normal * [1, -1, -1]
    bias, err = {}, {}
    for q in ("floor", "round"):
        ps = load_photometric_stereo(tmp_path, quantization=q)
        dark = (ps.images > 0) & (truth < 20 / 255)  # codes 1-19: the grazing samples
        bias[q] = np.mean(ps.images[dark] - truth[dark]) * 255  # in 8-bit codes
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            lt = photometric_lumitexels(ps, normals="woodham", min_samples=6)
        cols, rows = lt.texel[:, 0].astype(int), lt.texel[:, 1].astype(int)
        cos = np.clip(np.sum(lt.normal * true_n[rows, cols], axis=1), -1, 1)
        err[q] = np.degrees(np.arccos(cos)).mean()
    # the mean of each code's interval is unbiased up to the sampling noise (a code's
    # spread 0.29 over ~1e4 dark values: 0.003 codes); c / 255 is low by 1/2 - c / 256
    # codes, 0.43-0.50 here (measured: 0.007 and -0.447)
    assert abs(bias["floor"]) < 0.02 and -0.5 < bias["round"] < -0.42, bias
    assert err["floor"] < 0.7 * err["round"], err  # measured 0.108 against 0.229 deg


def test_loader_errors(tmp_path):
    _sphere_folder(tmp_path)
    with pytest.raises(InputError, match="not a photometric-stereo data set"):
        load_photometric_stereo(tmp_path / "nothing")
    (tmp_path / "light_intensities.txt").write_text("1 1 1\n")
    with pytest.raises(InputError, match="light_intensities.txt: 1 rows for 8 lights"):
        load_photometric_stereo(tmp_path)
    (tmp_path / "light_intensities.txt").unlink()
    (tmp_path / "003.png").unlink()
    with pytest.raises(InputError, match="003.png: image not found"):
        load_photometric_stereo(tmp_path)
    (tmp_path / "light_directions.txt").write_text("0 0 1\n0 x 1\n")
    with pytest.raises(InputError, match="line 2 is not numeric"):
        load_photometric_stereo(tmp_path)


def test_photometric_mesh_covers_the_mask_pixels():
    mask = np.zeros((3, 5), bool)
    mask[1, 1:3] = True  # two neighbouring pixels
    mask[2, 4] = True
    mesh = photometric_mesh(mask)
    assert mesh.faces.shape == (6, 3)  # two triangles per pixel
    assert len(mesh.vertices) == 6 + 4  # shared edge: 6 corners, the lone pixel 4
    tri = mesh.vertices[mesh.faces]
    # every triangle lies in its pixel's square, covering half of it (area 1/2)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    cross = np.cross(e1, e2)
    np.testing.assert_allclose(0.5 * np.abs(cross[:, 2]), 0.5)
    assert np.all(cross[:, 2] < 0)  # normals (right-handed) towards the camera, -z
    centres = np.unique(np.floor(tri[:, :, :2].mean(axis=1) + 0.5).astype(int), axis=0)
    np.testing.assert_array_equal(centres, [[1, 1], [2, 1], [4, 2]])  # (x, y) of the pixels
    # texel (column, row) of an S x S atlas is pixel (x, y): uv = (x + 0.5) / S at a corner
    corners = tri[:, :, :2].reshape(-1, 2)
    np.testing.assert_allclose(mesh.face_uvs.reshape(-1, 2), (corners + 0.5) / 5.0)
    np.testing.assert_allclose(mesh.vertex_normals, np.tile([0, 0, -1.0], (10, 1)))


def test_photometric_capture_projects_pixels_onto_themselves(tmp_path):
    from lumitexel.geometry import project_points
    from lumitexel.imageio import read_exr

    _sphere_folder(tmp_path / "ps" if (tmp_path / "ps").mkdir() is None else tmp_path, k=4,
                   size=16)  # fmt: skip
    ps = load_photometric_stereo(tmp_path / "ps")
    cap = photometric_capture(ps, tmp_path / "cap")
    assert len(cap.views) == 4 and cap.needs_calibration == []
    cam = cap.cameras["cam0"]
    ys, xs = np.mgrid[0:16, 0:16]
    pix = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1).astype(float)
    for i, v in enumerate(cap.views):
        uv, z = project_points(cam, v.world_to_camera, pix)
        np.testing.assert_allclose(uv, pix[:, :2], atol=1e-9)
        np.testing.assert_allclose(z, PS_DISTANCE)
        np.testing.assert_array_equal(read_exr(v.image), ps.images[i])
        # the point light sits PS_DISTANCE along the light direction from the image centre
        np.testing.assert_allclose(v.light.position, [7.5, 7.5, 0] + PS_DISTANCE * ps.lights[i])
        np.testing.assert_allclose(v.light.intensity, ps.intensities[i] * PS_DISTANCE**2)
        # from a pixel the light's direction is the data set's direction to 1e-4
        to_l = v.light.position - pix
        to_l /= np.linalg.norm(to_l, axis=1, keepdims=True)
        np.testing.assert_allclose(to_l, np.tile(ps.lights[i], (pix.shape[0], 1)), atol=1e-4)
    mask = cv2.imread(str(cap.views[0].mask), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(mask > 127, ps.mask)


def test_resample_cli(tmp_path, capsys):
    _sphere_folder(tmp_path / "ps" if (tmp_path / "ps").mkdir() is None else tmp_path)
    out = tmp_path / "ps.npz"
    assert main(["resample", str(tmp_path / "ps"), "-o", str(out)]) == 0
    assert "lumitexels" in capsys.readouterr().out
    assert out.is_file()


@needs_psm
def test_psm_gray_sphere_normals():
    ps = load_photometric_stereo(PSM.parent / "psmImages" / "gray.txt")
    assert ps.images.shape == (12, 340, 512, 3) and ps.mask.sum() > 30000
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lt = photometric_lumitexels(ps, normals="woodham")
    # geometric normals of the sphere from its circular silhouette (bounding box)
    rows, cols = np.nonzero(ps.mask)
    cy = 0.5 * (rows.min() + rows.max())
    cx = 0.5 * (cols.min() + cols.max())
    r = 0.25 * (cols.max() - cols.min() + rows.max() - rows.min())
    u, v = (lt.texel[:, 0] - cx) / r, (lt.texel[:, 1] - cy) / r
    inner = u**2 + v**2 < 0.6
    geo = np.stack([u, v, -np.sqrt(np.clip(1 - u**2 - v**2, 0, 1))], axis=1)
    ang = np.degrees(np.arccos(np.clip(np.sum(lt.normal * geo, axis=1), -1, 1)))
    # real 8-bit photographs of a matte sphere: photometric stereo within a few degrees
    assert np.median(ang[inner]) < 8.0


@needs_psm
def test_psm_cat_error_chain():
    from lumitexel.clustering import cluster
    from lumitexel.projection import project

    ps = load_photometric_stereo(PSM / "cat")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lt = photometric_lumitexels(ps)
    sub = lt.subset(np.arange(0, lt.n_lumitexels, 8))  # every 8th pixel keeps it quick
    sv = project(sub, cluster(sub, 3, subset=2000), basis_size=4, pfa=False)
    assert sv.rms["1"] > sv.rms["C"] > sv.rms["P"]
