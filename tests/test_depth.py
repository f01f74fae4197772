"""Single-view depth (lumitexel.depth): Poisson integration of normals against analytic
surfaces, and cast shadows of the height field against an analytic ray march."""

from __future__ import annotations

import numpy as np

from lumitexel.depth import cast_shadows, height_field_mesh, integrate_normals
from lumitexel.lumitexels import LumitexelSet


def sphere(size=61, radius=28.0):
    ys, xs = np.indices((size, size))
    x, y = xs - size // 2, ys - size // 2
    mask = x**2 + y**2 < (0.9 * radius) ** 2
    z = -np.sqrt(np.clip(radius**2 - x**2 - y**2, 0, None))
    n = np.stack([x, y, z], -1) / radius
    return mask, n, z


def test_sphere_depth_up_to_a_constant():
    mask, n, z = sphere()
    d = integrate_normals(mask, n)
    e = (d - z)[mask]
    e -= e.mean()
    # 15.8 px of relief; the midpoint rule's error on this curvature: < 0.05 px
    assert np.sqrt(np.mean(e**2)) < 0.05
    assert np.all(np.isnan(d[~mask]))
    # every 2nd pixel, spacing 2: same surface
    d2 = integrate_normals(mask[1::2, 1::2], n[1::2, 1::2], spacing=2.0)
    e2 = (d2 - z[1::2, 1::2])[mask[1::2, 1::2]]
    assert np.sqrt(np.mean((e2 - e2.mean()) ** 2)) < 0.1


def bump(size=48, amp=12.0, sigma=6.0):
    ys, xs = np.indices((size, size)).astype(np.float64)
    r2 = (xs - size / 2) ** 2 + (ys - size / 2) ** 2
    z = -amp * np.exp(-r2 / (2 * sigma**2))  # towards the camera (-z)
    zx = z * -(xs - size / 2) / sigma**2
    zy = z * -(ys - size / 2) / sigma**2
    n = np.stack([zx, zy, -np.ones_like(z)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return xs, ys, z, n, (amp, sigma, size)


def marched_shadow(px, py, d, shape):
    """Analytic: does the ray from (px, py, z(px, py)) along d pass under the bump?"""
    amp, sigma, size = shape

    def height(x, y):
        return -amp * np.exp(-((x - size / 2) ** 2 + (y - size / 2) ** 2) / (2 * sigma**2))

    t = np.linspace(0.5, 200, 8000)
    x, y = px + t * d[0], py + t * d[1]
    z = height(px, py) + t * d[2]
    return bool(np.any(z > height(x, y) + 1e-9))


def test_cast_shadows_of_a_bump_match_a_ray_march():
    xs, ys, z, n, shape = bump()
    size = shape[2]
    cols, rows = xs.ravel().astype(int), ys.ravel().astype(int)
    k = cols.size
    lights = np.array([[0.8, 0.0, -0.6], [-0.5, 0.5, -0.707], [0.0, 0.0, -1.0]])
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    m = lights.shape[0]
    lt = LumitexelSet(
        offsets=np.arange(0, k * m + 1, m), position=np.stack([cols, rows, 0 * cols], 1) * 1.0,
        normal=n.reshape(-1, 3), light=np.tile(lights, (k, 1)),
        view=np.tile([0.0, 0.0, -1.0], (k * m, 1)), reflectance=np.ones((k * m, 3)),
        texel=np.stack([cols, rows], 1).astype(np.float32),
        image=np.tile(np.arange(m), k).astype(np.int32),
    )  # fmt: skip
    shadowed, depth = cast_shadows(lt)
    e = depth - z.ravel()
    assert np.abs(e - e.mean()).max() < 0.3  # 12 px of relief
    shadowed = shadowed.reshape(k, m)
    want = np.array([[marched_shadow(c, r, lights[j], shape) for j in range(m)]
                     for c, r in zip(cols, rows, strict=True)])  # fmt: skip
    assert not want[:, 2].any() and not shadowed[:, 2].any()  # head-on light: none
    assert want[:, 0].sum() > 50  # the grazing light casts a real shadow
    # agreement away from the shadow's edge (the mesh is piecewise linear): the edge is
    # what a 2-pixel dilation adds to or an erosion removes from the marched shadow
    edge = np.zeros_like(want)
    shifts = [(s, ax) for ax in (0, 1) for s in (-2, -1, 1, 2)]
    for j in range(2):
        img = want[:, j].reshape(size, size)
        grown = np.logical_or.reduce([np.roll(img, s, axis=ax) for s, ax in shifts]) | img
        eroded = np.logical_and.reduce([np.roll(img, s, axis=ax) for s, ax in shifts]) & img
        edge[:, j] = (grown & ~eroded).ravel()
    ok = ~edge
    assert np.mean(shadowed[ok] == want[ok]) > 0.99
    assert np.mean(shadowed == want) > 0.95


def test_height_field_mesh_triangles():
    d = np.array([[0.0, 1.0, np.nan], [2.0, 3.0, 4.0]])
    mesh = height_field_mesh(d, spacing=2.0, origin=(10.0, 20.0))
    assert mesh.vertices.shape == (5, 3)
    np.testing.assert_allclose(mesh.vertices[0], [10.0, 20.0, 0.0])
    np.testing.assert_allclose(mesh.vertices[4], [14.0, 22.0, 4.0])
    assert len(mesh.faces) == 3  # a full block (2) and a block of three (1)


def test_robust_shadows_recover_normals_in_cast_shadow():
    """A glossy Gaussian bump under 24 lights (25-65 degrees off the view) with true cast
    shadows (ray-marched, 2 % of the light): leaving out the samples the height field of
    the fitted normals shadows corrects the normals the shadows pulled off."""
    import warnings

    from lumitexel.brdf.lafortune import Lafortune, predict
    from lumitexel.photometric import PhotometricStereo, photometric_lumitexels
    from lumitexel.robust import fit_photometric

    brdf = Lafortune(np.array([0.5, 0.4, 0.3]), np.full((1, 3), -0.7), np.full((1, 3), 0.7),
                     np.full((1, 3), 25.0))  # fmt: skip
    size, k, amp, sigma = 28, 24, 7.0, 3.5
    rng = np.random.default_rng(0)
    xs, ys, z, n, shape = bump(size, amp, sigma)
    th, ph = np.radians(rng.uniform(25, 65, k)), rng.uniform(0, 2 * np.pi, k)
    lights = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)], 1)
    nn = n.reshape(-1, 3)
    imgs = np.zeros((k, size, size, 3))
    shadow = np.zeros((k, size * size), bool)
    for j in range(k):
        shadow[j] = [marched_shadow(c, r, lights[j], shape)
                     for c, r in zip(xs.ravel(), ys.ravel(), strict=True)]  # fmt: skip
        val = np.clip(predict(brdf.to_params(), np.broadcast_to(lights[j], nn.shape),
                              np.broadcast_to([0, 0, -1.0], nn.shape), nn), 0, None)  # fmt: skip
        val[shadow[j]] *= 0.02
        imgs[j] = val.reshape(size, size, 3)
    imgs *= 0.8 / imgs.max()
    imgs *= np.exp(rng.normal(0, 0.01, imgs.shape))
    ps = PhotometricStereo(np.clip(imgs, 0, 0.98).astype(np.float32), np.ones((size, size), bool),
                           lights, np.ones((k, 3)), n, "bump", 16)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lt = photometric_lumitexels(ps)
    pix = lt.texel[:, 1].astype(int) * size + lt.texel[:, 0].astype(int)
    gt = n.reshape(-1, 3)[pix]
    has = shadow[:, pix].any(axis=0)
    assert has.sum() > 50

    def err(sv):
        m = sv.normals.astype(np.float64)
        return np.degrees(np.arccos(np.clip(np.sum(m * gt, axis=1), -1, 1)))

    plain, _ = fit_photometric(lt, 1)
    fixed, info = fit_photometric(lt, 1, robust="off", shadows=True)
    e0, e1 = err(plain), err(fixed)
    assert e0[has].mean() > 1.0
    assert e1[has].mean() < 0.3 * e0[has].mean()
    assert e1[~has].mean() < 1.5 * e0[~has].mean() + 0.05
    # the samples left out are (about) the shadowed ones
    true_frac = shadow[lt.image, pix[lt.sample_lumitexel()]].mean()
    assert abs(info["cast_shadow"] - true_frac) < 0.5 * true_frac
