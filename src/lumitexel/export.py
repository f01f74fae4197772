"""Export of a reconstructed model to glTF 2.0 binary (``.glb``).

What ordinary viewers show (core glTF, metallic-roughness):

- ``baseColorTexture`` (sRGB), ``metallicRoughnessTexture`` (G roughness, metallic 0) and
  ``KHR_materials_specular`` (specular colour, sRGB; specular in A): per basis BRDF a
  robust least-squares fit of glTF's BRDF as three.js renders it for a point light
  (:func:`gltf_brdf` with the multiple-scattering factor, :func:`fit_gltf`) over the
  light/view pairs a camera with a point light sees (:func:`_image_directions`), or the
  closed form where that is closer, blended per texel by the weights
  (:func:`material_maps`; docs/model-format.md has the details and the error measured
  in three.js);
- ``normalTexture``: the model's tangent-space normal map in glTF's +Y-up convention
  (``y`` and the ``TANGENT`` handedness flipped: the same world normal), with a
  ``TANGENT`` attribute from the model's UV tangent frames (``lumitexel.model``).

Closed-form mapping (``approximation="closed-form"``, :func:`closed_form_maps`, core
material only): a Lafortune lobe with ``C_x = -C_z`` is a Phong lobe; Phong ``N`` ~
Blinn-Phong ``4N`` ~ Beckmann ``alpha = sqrt(2 / (4N + 2))`` (Walter et al. 2007, Eq. 25
inverted); roughness ``sqrt(alpha)``, weighted per texel by the lobes' strength.

Exact data (vendor extension ``LUMITEXEL_lafortune_svbrdf`` on the material, listed in
``extensionsUsed``, not required): the basis table (Lafortune JSON per cluster), the
weight texture (float32, ``S x S x C*m`` row-major, channel ``c*m + k``), the
tangent-space normal map (float32, ``S x S x 3``) and the cluster index texture (int32,
``S x S``), each as a ``bufferView`` of the binary chunk, plus the error chain.  Texture
coordinates are the model's UVs unchanged (glTF's origin is the top-left texel, which is
the model's row 0, ``v = 0``).
"""

from __future__ import annotations

import functools
import io
import json
import math
import struct
from pathlib import Path

import numpy as np
from PIL import Image

from ._version import __version__
from .brdf.lafortune import Lafortune
from .errors import InputError
from .files import atomic_write
from .imageio import srgb_encode
from .lumitexels import tangent_frame
from .model import Model, corner_tangents
from .options import ExportOptions

__all__ = ["EXTENSION", "closed_form_maps", "export_gltf", "fit_gltf", "gltf_brdf",
           "lobe_roughness", "material_maps"]  # fmt: skip

EXTENSION = "LUMITEXEL_lafortune_svbrdf"
_LUMA = np.array([0.2126, 0.7152, 0.0722])
#: Bound on the log of a lobe's strength in the roughness average (finite sums of weights).
_MAX_LOG_STRENGTH = 200.0


def lobe_roughness(exponent) -> np.ndarray:
    """glTF roughness for Lafortune (Phong) lobe exponents ``N`` (see the module doc)."""
    n = np.maximum(np.asarray(exponent, dtype=np.float64), 0.0)
    alpha = np.sqrt(2.0 / (4.0 * n + 2.0))
    return np.sqrt(alpha)


def _png(rgb8) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb8)).save(buf, format="PNG")
    return buf.getvalue()


def _basis_summary(brdf: Lafortune):
    """Diffuse albedo (3,), first-lobe exponent, and its specular strength."""
    albedo = math.pi * brdf.rho_d
    if brdf.lobes == 0:
        return albedo, 1.0, 0.0
    n = float(_LUMA @ brdf.n[0])
    cz = float(_LUMA @ brdf.cz[0])
    # lobe value at normal incidence/reflection: Cz^N; energy ~ Cz^N 2 pi / (N + 2),
    # in log space and bounded (Cz > 1 with a large N would overflow: a weight, not a value)
    if cz <= 0.0:
        return albedo, n, 0.0
    log_s = min(n * math.log(cz), _MAX_LOG_STRENGTH)
    strength = math.exp(log_s) * 2.0 * math.pi / (n + 2.0)
    return albedo, n, strength


def closed_form_maps(model: Model):
    """Base colour (S, S, 3) linear, roughness (S, S) by the closed-form mapping (the
    export before the least-squares fit; kept for comparison)."""
    m = model.basis_size
    alb = np.zeros((len(model.bases) * m, 3))
    logn = np.zeros(len(model.bases) * m)
    spec = np.zeros(len(model.bases) * m)
    for c, basis in enumerate(model.bases):
        for k, b in enumerate(basis):
            a, n, s = _basis_summary(b)
            alb[c * m + k], logn[c * m + k], spec[c * m + k] = a, math.log(max(n, 1.0)), s
    w = model.weights.astype(np.float64)
    base = w @ alb
    ws = w * spec
    tot = ws.sum(axis=2)
    mean_log = np.where(tot > 0, (ws @ logn) / np.where(tot > 0, tot, 1.0), 0.0)
    rough = np.where(tot > 0, lobe_roughness(np.exp(mean_log)), 1.0)
    return base, rough


# ---------------------------------------------------------------- glTF BRDF fit
#: glTF's lower roughness bound as three.js applies it (punctual lights)
MIN_ROUGHNESS = 0.045
#: Bound on the reflectance samples the fit sees (a lobe Cz^N can overflow a float)
_MAX_TARGET = 1e6
#: View directions of the fit (cosine-distributed Fibonacci set)
_FIT_VIEWS = 48
#: Angles between light and view in the fit (uniform in [0, 90°])
_PHASES = 8
#: Light azimuths around the view per angle
_AZIMUTHS = 8
#: Roughness values of the fit's first search (log-spaced in [0.045, 1])
_ROUGHNESS_GRID = 10


def gltf_brdf(base, f0, f90, roughness, u, v, multiscatter: bool = False) -> np.ndarray:
    """glTF 2.0's dielectric BRDF (spec Appendix B with KHR_materials_specular, Fresnel per
    channel as three.js evaluates it) for local unit directions ``u, v`` (z the normal):
    ``(1 - F) base / pi + F D V`` with GGX ``D``, height-correlated Smith-GGX ``V``
    and Schlick ``F = f0 + (f90 - f0)(1 - v.h)^5``; ``alpha = roughness^2``.  With
    ``multiscatter`` the specular term is scaled as three.js (0.187) scales it for point
    lights: ``1 + f0 (1 / E(roughness, v_z) - 1)`` with ``E`` the directional albedo of
    ``D V`` (:func:`ggx_albedo`; Turquin 2019, Eq. 16).

    ``base, f0`` (3,), ``f90``, ``roughness`` scalars; returns (n, 3), 0 below the
    horizon."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    uz, vz = u[:, 2], v[:, 2]
    dv, s5 = _ggx_terms(roughness, u, v)
    f0 = np.asarray(f0, np.float64)[None]
    f = f0 + (float(f90) - f0) * s5[:, None]
    spec = f * dv[:, None]
    if multiscatter:
        spec = spec * (1.0 + f0 * (1.0 / ggx_albedo(roughness, vz)[:, None] - 1.0))
    out = (1.0 - f) * np.asarray(base, np.float64)[None] / math.pi + spec
    return np.where(((uz > 0) & (vz > 0))[:, None], out, 0.0)


#: cosines of the view direction at which :func:`ggx_albedo` is tabulated
_ALBEDO_MU = np.linspace(0.0, 1.0, 17)


@functools.lru_cache(maxsize=256)
def _albedo_table(roughness: float) -> np.ndarray:
    a = max(roughness, MIN_ROUGHNESS) ** 2
    a2 = a * a
    n = 48
    xi = (np.arange(n) + 0.5) / n
    th = np.arctan(a * np.sqrt(xi / (1.0 - xi)))  # GGX half vectors: pdf D cos(theta_h)
    ph = (np.arange(n) + 0.5) / n * 2.0 * math.pi
    tt, pp = np.meshgrid(th, ph, indexing="ij")
    h = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1).reshape(-1, 3)
    out = np.empty(_ALBEDO_MU.size)
    for i, mu in enumerate(np.maximum(_ALBEDO_MU, 1e-3)):
        v = np.array([math.sqrt(1.0 - mu * mu), 0.0, mu])
        vh = h @ v
        nl = 2.0 * vh * h[:, 2] - mu
        ok = (nl > 0) & (vh > 0)
        nl = np.where(ok, nl, 1.0)
        vis = 0.5 / (nl * math.sqrt(a2 + (1 - a2) * mu * mu) + mu * np.sqrt(a2 + (1 - a2) * nl**2))
        out[i] = np.mean(np.where(ok, vis * nl * 4.0 * vh / h[:, 2], 0.0))
    return out


def ggx_albedo(roughness, mu) -> np.ndarray:
    """Directional albedo ``E = int D V (n.l) dl`` (``F = 1``) of :func:`gltf_brdf`'s
    specular term for view cosines ``mu`` (n,): quadrature over GGX-distributed half
    vectors (48 x 48), tabulated over ``mu`` (17 values, linear interpolation); three.js
    reads the same quantity from its 16 x 16 DFG table (Monte Carlo: within 0.012 for
    ``mu >= 0.15``, tests/test_export.py)."""
    r = round(max(float(roughness), MIN_ROUGHNESS), 6)
    return np.interp(np.clip(np.asarray(mu, np.float64), 0.0, 1.0), _ALBEDO_MU, _albedo_table(r))


def _image_directions():
    """Light/view pairs as a camera with a point light sees them on a convex object: the
    angle between light and view uniform in [0, 90°] (:data:`_PHASES` values), the view
    cosine-distributed over the hemisphere (its share of the image: the projected area,
    :data:`_FIT_VIEWS` Fibonacci directions), the light on the cone around the view
    (:data:`_AZIMUTHS` azimuths); pairs with the light below the horizon (unlit on every
    renderer) left out.  Equal weights: each pair stands for the same image area."""
    i = np.arange(_FIT_VIEWS) + 0.5
    z = np.sqrt(1.0 - i / _FIT_VIEWS)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    v = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    a, b = tangent_frame(v)
    g = (np.arange(_PHASES) + 0.5) / _PHASES * (0.5 * math.pi)
    psi = (np.arange(_AZIMUTHS) + 0.5) / _AZIMUTHS * 2.0 * math.pi
    gg, pp = np.meshgrid(g, psi, indexing="ij")
    gg, pp = gg.ravel(), pp.ravel()
    side = np.cos(pp)[None, :, None] * a[:, None] + np.sin(pp)[None, :, None] * b[:, None]
    u = np.cos(gg)[None, :, None] * v[:, None] + np.sin(gg)[None, :, None] * side
    vv = np.broadcast_to(v[:, None], u.shape)
    u, vv = u.reshape(-1, 3), vv.reshape(-1, 3)
    keep = u[:, 2] > 1e-3
    return u[keep], np.ascontiguousarray(vv[keep])


def _ggx_terms(roughness, u, v):
    """``D V`` (n,) and ``(1 - v.h)^5`` (n,) of :func:`gltf_brdf`."""
    h = u + v
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-300)
    nh = np.clip(h[:, 2], 0.0, 1.0)
    vh = np.clip(np.einsum("ij,ij->i", v, h), 0.0, 1.0)
    a2 = max(float(roughness), MIN_ROUGHNESS) ** 4
    d = a2 / (math.pi * (nh * nh * (a2 - 1.0) + 1.0) ** 2)
    cu, cv = np.clip(u[:, 2], 0.0, 1.0), np.clip(v[:, 2], 0.0, 1.0)
    vis = 0.5 / np.maximum(cu * np.sqrt(a2 + (1 - a2) * cv * cv)
                           + cv * np.sqrt(a2 + (1 - a2) * cu * cu), 1e-12)  # fmt: skip
    return d * vis, (1.0 - vh) ** 5


def _solve_at(roughness, u, v, target, x0, scale):
    """Best ``base (3), t (3), f90`` (``f0 = t f90``; all in [0, 1]) at a fixed roughness:
    bounded robust least squares (``soft_l1`` with ``f_scale = scale``: about the mean
    absolute error, which the image comparison measures) of :func:`gltf_brdf` with
    three.js's multiple-scattering factor, analytic Jacobian.  Returns the solution and
    its cost."""
    from scipy.optimize import least_squares

    dv, s5 = _ggx_terms(roughness, u, v)
    kk = 1.0 / ggx_albedo(roughness, v[:, 2]) - 1.0
    uz = u[:, 2]
    g = dv * uz  # D V u_z

    def parts(x):
        b, t, f90 = x[0:3], x[3:6], x[6]
        q = t[None] + (1.0 - t[None]) * s5[:, None]  # F / f90
        fr = f90 * q
        m = 1.0 + f90 * t[None] * kk[:, None]
        return b, t, f90, q, fr, m

    def resid(x):
        b, _, _, _, fr, m = parts(x)
        pred = (1.0 - fr) * b[None] / math.pi * uz[:, None] + fr * g[:, None] * m
        return (pred - target).ravel()

    def jac(x):
        b, t, f90, q, fr, m = parts(x)
        n = uz.size
        jm = np.zeros((n, 3, 7))
        for c in range(3):
            spec = g * m[:, c] - b[c] / math.pi * uz
            jm[:, c, c] = (1.0 - fr[:, c]) * uz / math.pi
            jm[:, c, 3 + c] = f90 * (1.0 - s5) * spec + fr[:, c] * g * f90 * kk
            jm[:, c, 6] = q[:, c] * spec + fr[:, c] * g * t[c] * kk
        return jm.reshape(3 * n, 7)

    sol = least_squares(resid, x0, jac=jac, bounds=(0.0, 1.0), loss="soft_l1", f_scale=scale,
                        xtol=1e-6, ftol=1e-8, max_nfev=200, tr_solver="lsmr")  # fmt: skip
    return sol.x, float(sol.cost)


def _image_error(params, brdf_target, u, v) -> float:
    """Mean |glTF - Lafortune| / mean Lafortune (of ``f u_z``) over the image pairs, with
    three.js's multiple-scattering factor: the measure :func:`fit_gltf` chooses by."""
    pred = gltf_brdf(params["base"], params["f0"], params["f90"], params["roughness"], u, v,
                     multiscatter=True) * u[:, 2:3]  # fmt: skip
    den = float(np.mean(brdf_target))
    return float(np.mean(np.abs(pred - brdf_target)) / den) if den > 0 else 0.0


def _closed_form_params(brdf: Lafortune) -> dict:
    """The closed-form mapping of one basis BRDF as glTF parameters (core material:
    ``f0 = 0.04``, ``f90 = 1``)."""
    albedo, n, strength = _basis_summary(brdf)
    rough = float(lobe_roughness(n)) if strength > 0 else 1.0
    return {"base": np.clip(albedo, 0.0, 1.0), "f0": np.full(3, 0.04), "f90": 1.0,
            "roughness": rough}  # fmt: skip


def fit_gltf(brdf: Lafortune) -> dict:
    """glTF parameters ``base`` (3,), ``f0`` (3,), ``f90``, ``roughness`` of one Lafortune
    BRDF (see the module doc): robust least squares of :func:`gltf_brdf` (with three.js's
    multiple-scattering factor) to the reflectance samples ``f u_z`` over the pairs a
    camera and a point light see (:func:`_image_directions`); bounded to what glTF holds
    (``base, f90`` in [0, 1], ``f0 <= f90``, roughness in [0.045, 1]).  Roughness: the
    best of a log grid, refined by a bounded scalar search between its neighbours.  The
    result is the fit or, where it is lower, the closed-form mapping
    (:func:`_closed_form_params`), by the mean absolute error of each
    (:func:`_image_error`); ``error`` and ``closed_form_error`` are those errors,
    ``source`` says which was taken."""
    from scipy.optimize import minimize_scalar

    u, v = _image_directions()
    with np.errstate(over="ignore", invalid="ignore"):  # Cz > 1 with a large N: bounded
        target = brdf.evaluate_local(u, v) * u[:, 2:3]
    target = np.clip(np.nan_to_num(target, nan=0.0, posinf=_MAX_TARGET), 0.0, _MAX_TARGET)
    closed = _closed_form_params(brdf)
    closed_err = _image_error(closed, target, u, v)
    scale = max(0.1 * float(np.mean(target)), 1e-12)
    x0 = np.concatenate([closed["base"], [0.5] * 3, [0.5]])
    grid = np.geomspace(MIN_ROUGHNESS, 1.0, _ROUGHNESS_GRID)
    costs = [_solve_at(r, u, v, target, x0, scale)[1] for r in grid]
    i = int(np.argmin(costs))
    lo, hi = math.log(grid[max(i - 1, 0)]), math.log(grid[min(i + 1, grid.size - 1)])
    best = minimize_scalar(lambda lr: _solve_at(math.exp(lr), u, v, target, x0, scale)[1],
                           bounds=(lo, hi), method="bounded",
                           options={"xatol": 0.02, "maxiter": 12})  # fmt: skip
    r = float(math.exp(best.x)) if best.fun < costs[i] else float(grid[i])
    x, _ = _solve_at(r, u, v, target, x0, scale)
    fit = {"base": x[0:3], "f0": x[3:6] * x[6], "f90": float(x[6]), "roughness": r}
    fit_err = _image_error(fit, target, u, v)
    out = fit if fit_err <= closed_err else closed
    return dict(
        out,
        error=min(fit_err, closed_err),
        closed_form_error=closed_err,
        fit_error=fit_err,
        source="fit" if fit_err <= closed_err else "closed-form",
    )


def material_maps(model: Model) -> dict:
    """Per-texel glTF maps from the least-squares fits of the basis BRDFs
    (:func:`fit_gltf`): ``base`` (S, S, 3) linear, ``f0`` (S, S, 3), ``f90`` (S, S)
    blended linearly by the weights (exact for the diffuse and Fresnel terms of bases with
    one roughness), ``roughness`` (S, S) the weights-times-``f90``-weighted mean of the
    bases' roughness (1 where no basis has a specular term), and ``fits`` per basis."""
    fits = [fit_gltf(b) for basis in model.bases for b in basis]
    w = model.weights.astype(np.float64)
    base = w @ np.array([f["base"] for f in fits])
    f0 = w @ np.array([f["f0"] for f in fits])
    f90s = np.array([f["f90"] for f in fits])
    f90 = w @ f90s
    ws = w * f90s
    tot = ws.sum(axis=2)
    rough = np.where(tot > 0, (ws @ np.array([f["roughness"] for f in fits]))
                     / np.where(tot > 0, tot, 1.0), 1.0)  # fmt: skip
    return {"base": np.clip(base, 0, 1), "f0": np.clip(f0, 0, 1), "f90": np.clip(f90, 0, 1),
            "roughness": np.clip(rough, 0, 1), "fits": fits}  # fmt: skip


class _Bin:
    """The binary chunk: bufferViews appended 4-byte aligned."""

    def __init__(self):
        self.data = bytearray()
        self.views = []

    def add(self, payload: bytes, target=None) -> int:
        while len(self.data) % 4:
            self.data.append(0)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(payload)}
        if target is not None:
            view["target"] = target
        self.data += payload
        self.views.append(view)
        return len(self.views) - 1


def _check_finite(model: Model) -> None:
    """:class:`InputError` for a model with non-finite texture or basis values (which would
    make the 8-bit textures undefined)."""
    arrays = {"weights": model.weights, "normal": model.normal, "mesh vertices":
              model.mesh.vertices, "UVs": model.mesh.face_uvs}  # fmt: skip
    for name, arr in arrays.items():
        if arr is not None and not np.isfinite(np.asarray(arr, dtype=np.float64)).all():
            raise InputError(f"model: the {name} hold non-finite values (NaN or inf)")
    for c, basis in enumerate(model.bases):
        for k, b in enumerate(basis):
            if not np.isfinite(b.to_params()).all():
                raise InputError(f"model: basis BRDF {k} of cluster {c} is not finite")


def export_gltf(model: Model, path, approximation: str | None = None) -> Path:
    """Write ``model`` as a glTF 2.0 binary file (atomically); returns the path.

    ``approximation``: ``"fit"`` (the default: least squares to glTF's BRDF as three.js
    renders it, KHR_materials_specular; lower error than the closed form on every
    material of the three.js comparison, docs/model-format.md) or ``"closed-form"``
    (core material only); the default and the choices are
    :class:`lumitexel.options.ExportOptions`'.

    :class:`~lumitexel.errors.InputError` for a model holding NaN or inf values."""
    approximation = ExportOptions.resolve(
        None, {} if approximation is None else {"approximation": approximation}, "export_gltf"
    ).approximation
    _check_finite(model)
    mesh = model.mesh
    tan, sign = corner_tangents(mesh)
    uv = mesh.face_uvs.reshape(-1, 2)
    key = np.concatenate([mesh.faces.reshape(-1, 1).astype(np.float64), np.round(uv, 9)], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    corner_vertex = mesh.faces.reshape(-1)[first]
    pos = mesh.vertices[corner_vertex].astype(np.float32)
    nrm = mesh.vertex_normals[corner_vertex].astype(np.float32)
    texc = uv[first].astype(np.float32)
    tng = np.concatenate([tan.reshape(-1, 3)[first], sign.reshape(-1)[first, None]], axis=1)
    bad = np.linalg.norm(tng[:, :3], axis=1) < 0.5
    if bad.any():
        tng[bad, :3] = tangent_frame(nrm[bad])[0]
    idx = inverse.astype(np.uint32)

    binc = _Bin()
    accessors = []

    def accessor(arr, kind, target, minmax=False, ctype=5126):
        view = binc.add(np.ascontiguousarray(arr).tobytes(), target)
        acc = {"bufferView": view, "componentType": ctype, "count": int(arr.shape[0]),
               "type": kind}  # fmt: skip
        if minmax:
            acc["min"] = arr.min(axis=0).tolist()
            acc["max"] = arr.max(axis=0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    a_pos = accessor(pos, "VEC3", 34962, minmax=True)
    a_nrm = accessor(nrm, "VEC3", 34962)
    material = {"name": "lumitexel_svbrdf"}
    if approximation == "closed-form":
        base, rough = closed_form_maps(model)
        spec = None
    elif approximation == "fit":
        maps = material_maps(model)
        base, rough = maps["base"], maps["roughness"]
        spec = maps
    else:
        raise InputError(f"unknown approximation {approximation!r} (fit, closed-form)")
    base8 = np.rint(srgb_encode(base) * 255).astype(np.uint8)
    mr = np.zeros(rough.shape + (3,), np.uint8)
    mr[..., 1] = np.rint(np.clip(rough, 0, 1) * 255).astype(np.uint8)
    # glTF's tangent-space convention: +Y is up in the image (decreasing v), i.e. the
    # bitangent cross(N, T) w points along -dp/dv; the model's B points along +dp/dv,
    # so both the handedness and the normal's y flip (same world normal)
    tng[:, 3] *= -1.0
    nm = np.clip(model.normal, -1, 1) * np.array([1.0, -1.0, 1.0])
    nmap = np.rint((nm + 1.0) * 127.5).astype(np.uint8)
    sources = [(base8, "base_color"), (mr, "metallic_roughness"), (nmap, "normal")]
    spec_ext = None
    if spec is not None:
        f90 = spec["f90"]
        t = np.where(f90[..., None] > 0, spec["f0"] / np.maximum(f90[..., None], 1e-12), 0.0)
        colour = 25.0 * np.clip(t, 0, 1)  # F0 = min(0.04 specularColor, 1) specular
        factor = np.maximum(colour.reshape(-1, 3).max(axis=0), 1e-6)
        col8 = np.rint(srgb_encode(colour / factor) * 255).astype(np.uint8)
        int8 = np.zeros(f90.shape + (4,), np.uint8)
        int8[..., 3] = np.rint(np.clip(f90, 0, 1) * 255).astype(np.uint8)
        sources += [(col8, "specular_color"), (int8, "specular")]
        spec_ext = {"specularFactor": 1.0, "specularTexture": {"index": 4},
                    "specularColorFactor": [float(x) for x in factor],
                    "specularColorTexture": {"index": 3}}  # fmt: skip
    tng = tng.astype(np.float32)
    a_tng = accessor(tng, "VEC4", 34962)
    a_uv = accessor(texc, "VEC2", 34962)
    a_idx = accessor(idx, "SCALAR", 34963, ctype=5125)
    images = [{"bufferView": binc.add(_png(a)), "mimeType": "image/png", "name": name}
              for a, name in sources]  # fmt: skip
    textures = [{"sampler": 0, "source": i} for i in range(len(images))]
    s = model.texture_size
    ext = {
        "version": 1,
        "brdfModel": "lafortune",
        "lobes": model.lobes,
        "basisSize": model.basis_size,
        "textureSize": s,
        "clusters": [{"basis": [b.to_json() for b in basis]} for basis in model.bases],
        "weights": {
            "bufferView": binc.add(model.weights.astype("<f4").tobytes()),
            "componentType": "float32",
            "shape": [s, s, int(model.weights.shape[2])],
            "channels": model.channel_names(),
        },
        "normal": {
            "bufferView": binc.add(model.normal.astype("<f4").tobytes()),
            "componentType": "float32",
            "shape": [s, s, 3],
            "space": "tangent",
        },
        "cluster": {
            "bufferView": binc.add(model.cluster.astype("<i4").tobytes()),
            "componentType": "int32",
            "shape": [s, s],
        },
        "rms": {k: float(v) for k, v in model.rms.items()},
    }
    material.update({
        "pbrMetallicRoughness": {"baseColorTexture": {"index": 0},
                                 "metallicRoughnessTexture": {"index": 1},
                                 "metallicFactor": 0.0, "roughnessFactor": 1.0},
        "normalTexture": {"index": 2},
        "extensions": {EXTENSION: ext},
    })  # fmt: skip
    used = [EXTENSION]
    if spec_ext is not None:
        material["extensions"]["KHR_materials_specular"] = spec_ext
        used.append("KHR_materials_specular")
    doc = {
        "asset": {"version": "2.0", "generator": f"lumitexel {__version__}"},
        "extensionsUsed": used,
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "lumitexel_model"}],
        "meshes": [{
            "name": "lumitexel_model",
            "primitives": [{
                "attributes": {"POSITION": a_pos, "NORMAL": a_nrm, "TANGENT": a_tng,
                               "TEXCOORD_0": a_uv},
                "indices": a_idx,
                "material": 0,
                "mode": 4,
            }],
        }],
        "materials": [material],
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}],
        "textures": textures,
        "images": images,
        "accessors": accessors,
        "bufferViews": binc.views,
        "buffers": [{"byteLength": len(binc.data)}],
    }  # fmt: skip
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    bin_data = bytes(binc.data) + b"\0" * (-len(binc.data) % 4)
    total = 12 + 8 + len(js) + 8 + len(bin_data)
    blob = (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A)
            + js + struct.pack("<II", len(bin_data), 0x004E4942) + bin_data)  # fmt: skip
    return atomic_write(Path(path), lambda fh: fh.write(blob))
