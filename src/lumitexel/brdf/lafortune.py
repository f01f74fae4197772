"""Isotropic Lafortune BRDF with any number of lobes, per RGB channel (paper §6.1, Eq. 7).

.. math::

    f(u, v) = \\rho_d
        + \\sum_i \\max\\bigl(0, C_{x,i}(u_x v_x + u_y v_y) + C_{z,i} u_z v_z\\bigr)^{N_i}

=========  ==================  ==========================================================
parameter  range               meaning
=========  ==================  ==========================================================
rho_d      >= 0                diffuse albedo / pi (the constant term), per channel
Cx         any real            tangential lobe coefficient; < 0 forward (specular),
                               > 0 retro-reflective
Cz         > 0                 normal lobe coefficient; the ratio Cx/Cz sets off-specularity
N          [1, 1e4]            lobe exponent (sharpness)
=========  ==================  ==========================================================

Parameter layout used by every kernel: a ``(3, 1 + 3L)`` float64 array, one row per
colour channel, ``[rho_d, Cx_0, Cz_0, N_0, Cx_1, Cz_1, N_1, ...]``; the flat fit
vector is that array in row-major (channel-major) order.

The model is isotropic, so it only depends on ``u_z = u.n``, ``v_z = v.n`` and
``u.v``: ``u_x v_x + u_y v_y = u.v - u_z v_z``.  The kernels use this frame-free
form, which equals the local-frame form of Eq. 7 for any tangent frame and gives the
derivative with respect to the normal in closed form.

The predicted reflectance sample is ``f(u, v) u_z`` (§5: the cosine is part of the
sample); it is 0 where the light or the viewer is below the horizon.

JSON form::

    {"model": "lafortune", "rho_d": [r, g, b],
     "lobes": [{"Cx": [r, g, b], "Cz": [r, g, b], "N": [r, g, b]}, ...]}

References
----------
E. Lafortune, S. Foo, K. Torrance, D. Greenberg. Non-linear approximation of
reflectance functions. SIGGRAPH 1997.
H. Lensch et al. Image-based reconstruction of spatial appearance and geometric
detail. ACM TOG 22(2), 2003, §6.1 Eq. 7 and §11 (modified Phong form).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from ..constants import tol
from ..errors import InputError

__all__ = [
    "Lafortune",
    "bound_params",
    "evaluate_local",
    "lobe_albedo_bound",
    "normal_gradient",
    "param_jacobian",
    "predict",
    "stack_params",
]

MODEL = "lafortune"
_EXP_MAX = tol.exp_max


@dataclass(eq=False)
class Lafortune:
    """A Lafortune BRDF, parameters per RGB channel.

    Attributes
    ----------
    rho_d : (3,) float64
        Diffuse term per channel.
    cx, cz, n : (L, 3) float64
        Per lobe and channel: ``Cx``, ``Cz`` and exponent ``N``.
    """

    rho_d: np.ndarray
    cx: np.ndarray
    cz: np.ndarray
    n: np.ndarray

    def __post_init__(self):
        self.rho_d = np.asarray(self.rho_d, dtype=np.float64).reshape(3)
        self.cx = np.asarray(self.cx, dtype=np.float64).reshape(-1, 3)
        self.cz = np.asarray(self.cz, dtype=np.float64).reshape(-1, 3)
        self.n = np.asarray(self.n, dtype=np.float64).reshape(-1, 3)
        if not (self.cx.shape == self.cz.shape == self.n.shape):
            raise InputError("Lafortune: Cx, Cz and N need the same number of lobes")

    # ---------------------------------------------------------------- layout
    @property
    def lobes(self) -> int:
        """Number of lobes ``L``."""
        return int(self.cx.shape[0])

    @property
    def n_params(self) -> int:
        """Length of the flat parameter vector, ``3 (1 + 3L)``."""
        return 3 * (1 + 3 * self.lobes)

    def to_params(self) -> np.ndarray:
        """(3, 1 + 3L) float64 kernel parameter array (see module docstring)."""
        p = np.empty((3, 1 + 3 * self.lobes), dtype=np.float64)
        p[:, 0] = self.rho_d
        p[:, 1::3] = self.cx.T
        p[:, 2::3] = self.cz.T
        p[:, 3::3] = self.n.T
        return p

    @classmethod
    def from_params(cls, params) -> Lafortune:
        """Inverse of :meth:`to_params`; accepts the flat vector too."""
        p = np.asarray(params, dtype=np.float64).reshape(3, -1)
        if (p.shape[1] - 1) % 3:
            raise InputError(f"Lafortune: parameter rows of length {p.shape[1]} are not 1 + 3L")
        return cls(p[:, 0].copy(), p[:, 1::3].T.copy(), p[:, 2::3].T.copy(), p[:, 3::3].T.copy())

    @classmethod
    def modified_phong(cls, rho_d, exponents, ks=1.0) -> Lafortune:
        """Lafortune lobes equal to the energy-normalized modified Phong model (§11).

        ``Cx = -Cz``, ``Cz = (ks (N + 2) / 2 pi)^(1/N)``, so that each lobe equals
        ``ks (N + 2) / (2 pi) cos^N(alpha)`` with alpha the angle between the light and
        the mirrored view direction.

        Parameters
        ----------
        rho_d : (3,) float
        exponents : float or (L,) or (L, 3) float
        ks : float or (L,) or (L, 3) float
            Specular albedo factor per lobe (1 = normalized).
        """
        n = np.asarray(exponents, dtype=np.float64)
        if n.ndim <= 1:
            n = np.repeat(n.reshape(-1, 1), 3, axis=1)
        ks = np.asarray(ks, dtype=np.float64)
        ks = np.broadcast_to(ks.reshape(-1, 1) if ks.ndim <= 1 else ks, n.shape)
        cz = (ks * (n + 2.0) / (2.0 * math.pi)) ** (1.0 / n)
        return cls(rho_d, -cz, cz, n.copy())

    def copy(self) -> Lafortune:
        return Lafortune(self.rho_d.copy(), self.cx.copy(), self.cz.copy(), self.n.copy())

    # ------------------------------------------------------------------ JSON
    def to_json(self) -> dict:
        """The JSON form (see module docstring)."""
        return {
            "model": MODEL,
            "rho_d": [float(x) for x in self.rho_d],
            "lobes": [
                {
                    "Cx": [float(x) for x in self.cx[i]],
                    "Cz": [float(x) for x in self.cz[i]],
                    "N": [float(x) for x in self.n[i]],
                }
                for i in range(self.lobes)
            ],
        }

    @classmethod
    def from_json(cls, obj, where: str = "brdf") -> Lafortune:
        """Parse the JSON form; errors name the JSON path (e.g. ``brdf.lobes[0].N``)."""
        if not isinstance(obj, dict):
            raise InputError(f"{where}: expected an object, got {type(obj).__name__}")
        if obj.get("model") != MODEL:
            raise InputError(f"{where}.model: expected 'lafortune', got {obj.get('model')!r}")

        def rgb(value, path):
            if not isinstance(value, list | tuple) or len(value) != 3:
                raise InputError(f"{path}: expected a list of 3 numbers, got {value!r}")
            try:
                arr = np.array([float(x) for x in value])
            except (TypeError, ValueError):
                raise InputError(f"{path}: expected numbers, got {value!r}") from None
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{path}: values must be finite, got {value!r}")
            return arr

        if "rho_d" not in obj:
            raise InputError(f"{where}.rho_d: missing")
        rho = rgb(obj["rho_d"], f"{where}.rho_d")
        lobes = obj.get("lobes")
        if not isinstance(lobes, list):
            raise InputError(f"{where}.lobes: expected a list of lobes")
        cx, cz, n = [], [], []
        for i, lobe in enumerate(lobes):
            p = f"{where}.lobes[{i}]"
            if not isinstance(lobe, dict):
                raise InputError(f"{p}: expected an object")
            for key, dst in (("Cx", cx), ("Cz", cz), ("N", n)):
                if key not in lobe:
                    raise InputError(f"{p}.{key}: missing")
                dst.append(rgb(lobe[key], f"{p}.{key}"))
            if np.any(n[-1] <= 0):
                raise InputError(f"{p}.N: exponents must be positive, got {lobe['N']!r}")
        shape = (len(lobes), 3)
        return cls(rho, np.reshape(cx, shape), np.reshape(cz, shape), np.reshape(n, shape))

    # ------------------------------------------------------------ evaluation
    def evaluate_local(self, u, v) -> np.ndarray:
        """BRDF value ``f(u, v)`` for local directions (z along the normal).

        Parameters
        ----------
        u, v : (m, 3) float
            Local light and view directions.

        Returns
        -------
        f : (m, 3) float64
        """
        return evaluate_local(self.to_params(), u, v)

    def predict(self, light, view, normal) -> np.ndarray:
        """Predicted reflectance samples ``f u_z`` for world-space directions (m, 3)."""
        return predict(self.to_params(), light, view, normal)


# --------------------------------------------------------------------------- kernels
@nb.njit(cache=True, inline="always")
def geometry(light, view, normal, i, l):
    """Frame-free quantities ``(u.n, v.n, u.v)`` of sample ``i`` with normal row ``l``."""
    uz = 0.0
    vz = 0.0
    uv = 0.0
    for d in range(3):
        a = np.float64(light[i, d])
        b = np.float64(view[i, d])
        n = np.float64(normal[l, d])
        uz += a * n
        vz += b * n
        uv += a * b
    return uz, vz, uv


@nb.njit(cache=True, inline="always")
def lobe_terms(cx, cz, n, uz, vz, uv):
    """Lobe value and its partials ``(l, dl/dCx, dl/dCz, dl/dN)`` for one channel."""
    dxy = uv - uz * vz
    zz = uz * vz
    b = cx * dxy + cz * zz
    if b <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    lb = math.log(b)
    e = n * lb
    if e > _EXP_MAX:
        e = _EXP_MAX
    val = math.exp(e)
    nl_b = n * val / b
    return val, nl_b * dxy, nl_b * zz, val * lb


@nb.njit(cache=True, inline="always")
def channel_value(params, c, uz, vz, uv):
    """``f`` for channel ``c`` from the frame-free quantities (no cosine factor)."""
    f = params[c, 0]
    nl = (params.shape[1] - 1) // 3
    for k in range(nl):
        val, _, _, _ = lobe_terms(
            params[c, 1 + 3 * k], params[c, 2 + 3 * k], params[c, 3 + 3 * k], uz, vz, uv
        )
        f += val
    return f


@nb.njit(cache=True, inline="always")
def channel_jacobian(params, c, uz, vz, uv, jac):
    """Predicted sample ``f u_z`` of channel ``c``; writes d/dparams[c, :] into ``jac``."""
    if uz <= 0.0 or vz <= 0.0:
        for k in range(jac.shape[0]):
            jac[k] = 0.0
        return 0.0
    f = params[c, 0]
    jac[0] = uz
    nl = (params.shape[1] - 1) // 3
    for k in range(nl):
        val, dcx, dcz, dn = lobe_terms(
            params[c, 1 + 3 * k], params[c, 2 + 3 * k], params[c, 3 + 3 * k], uz, vz, uv
        )
        f += val
        jac[1 + 3 * k] = dcx * uz
        jac[2 + 3 * k] = dcz * uz
        jac[3 + 3 * k] = dn * uz
    return f * uz


@nb.njit(cache=True, inline="always")
def channel_predict(params, c, uz, vz, uv):
    """Predicted sample ``f u_z`` of channel ``c`` (0 below either horizon)."""
    if uz <= 0.0 or vz <= 0.0:
        return 0.0
    return channel_value(params, c, uz, vz, uv) * uz


@nb.njit(cache=True, parallel=True)
def _evaluate_local_kernel(params, u, v, out):
    for i in nb.prange(u.shape[0]):
        uz = np.float64(u[i, 2])
        vz = np.float64(v[i, 2])
        uv = np.float64(u[i, 0]) * v[i, 0] + np.float64(u[i, 1]) * v[i, 1] + uz * vz
        for c in range(3):
            out[i, c] = channel_value(params, c, uz, vz, uv)


@nb.njit(cache=True, parallel=True)
def _predict_kernel(params, light, view, normal, out):
    for i in nb.prange(light.shape[0]):
        uz, vz, uv = geometry(light, view, normal, i, i)
        for c in range(3):
            out[i, c] = channel_predict(params, c, uz, vz, uv)


@nb.njit(cache=True, parallel=True)
def _param_jacobian_kernel(params, light, view, normal, out):
    pc = params.shape[1]
    for i in nb.prange(light.shape[0]):
        jac = np.empty(pc)
        uz, vz, uv = geometry(light, view, normal, i, i)
        for c in range(3):
            channel_jacobian(params, c, uz, vz, uv, jac)
            for k in range(pc):
                out[i, c, k] = jac[k]


@nb.njit(cache=True, inline="always")
def channel_normal_gradient(params, c, light, view, uz, vz, uv, grad):
    """Predicted sample of channel ``c`` and its gradient w.r.t. the normal (world, 3).

    ``b = Cx (u.v) + (Cz - Cx) u_z v_z`` so ``db/dn = (Cz - Cx)(v_z u + u_z v)`` and
    ``d u_z / dn = u``; the normal is treated as a free 3-vector (no renormalization).
    """
    for d in range(3):
        grad[d] = 0.0
    if uz <= 0.0 or vz <= 0.0:
        return 0.0
    f = params[c, 0]
    dfdz = 0.0  # coefficient of (v_z u + u_z v)
    nl = (params.shape[1] - 1) // 3
    for k in range(nl):
        cx = params[c, 1 + 3 * k]
        cz = params[c, 2 + 3 * k]
        val, _, _, _ = lobe_terms(cx, cz, params[c, 3 + 3 * k], uz, vz, uv)
        if val > 0.0:
            b = cx * (uv - uz * vz) + cz * uz * vz
            f += val
            dfdz += params[c, 3 + 3 * k] * val / b * (cz - cx)
    for d in range(3):
        grad[d] = f * light[d] + uz * dfdz * (vz * light[d] + uz * view[d])
    return f * uz


@nb.njit(cache=True, parallel=True)
def _normal_gradient_kernel(params, light, view, normal, value, grad):
    for i in nb.prange(light.shape[0]):
        g = np.empty(3)
        lt = np.empty(3)
        vw = np.empty(3)
        uz = 0.0
        vz = 0.0
        uv = 0.0
        for d in range(3):
            lt[d] = light[i, d]
            vw[d] = view[i, d]
            uz += lt[d] * normal[i, d]
            vz += vw[d] * normal[i, d]
            uv += lt[d] * vw[d]
        for c in range(3):
            value[i, c] = channel_normal_gradient(params, c, lt, vw, uz, vz, uv, g)
            for d in range(3):
                grad[i, c, d] = g[d]


# ------------------------------------------------------------------------ wrappers
def _dirs(a, name, m=None):
    a = np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(-1, 3))
    if m is not None and a.shape[0] != m:
        a = np.ascontiguousarray(np.broadcast_to(a, (m, 3)))
    return a


def _params(params):
    p = np.ascontiguousarray(np.asarray(params, dtype=np.float64))
    if p.ndim != 2 or p.shape[0] != 3 or (p.shape[1] - 1) % 3:
        raise InputError(f"Lafortune parameters must have shape (3, 1 + 3L), got {p.shape}")
    return p


def evaluate_local(params, u, v) -> np.ndarray:
    """``f(u, v)`` (m, 3) for local directions ``u, v`` (m, 3), Eq. 7."""
    u = _dirs(u, "u")
    v = _dirs(v, "v", u.shape[0])
    out = np.empty((u.shape[0], 3))
    _evaluate_local_kernel(_params(params), u, v, out)
    return out


def predict(params, light, view, normal) -> np.ndarray:
    """Predicted reflectance samples ``f u_z`` (m, 3) for world directions (m, 3)."""
    light = _dirs(light, "light")
    m = light.shape[0]
    out = np.empty((m, 3))
    _predict_kernel(_params(params), light, _dirs(view, "view", m), _dirs(normal, "normal", m), out)
    return out


def param_jacobian(params, light, view, normal) -> np.ndarray:
    """d(f u_z)/d params: (m, 3, 1 + 3L), channel ``c`` depends on ``params[c]`` only."""
    p = _params(params)
    light = _dirs(light, "light")
    m = light.shape[0]
    out = np.empty((m, 3, p.shape[1]))
    _param_jacobian_kernel(p, light, _dirs(view, "view", m), _dirs(normal, "normal", m), out)
    return out


def normal_gradient(params, light, view, normal):
    """Predicted sample ``f u_z`` (m, 3) and its gradient w.r.t. the normal (m, 3, 3).

    ``grad[i, c, :]`` is ``d pred[i, c] / d normal``, treating the normal as a free
    3-vector; project it onto the tangent plane for a unit-normal parametrization.
    """
    light = _dirs(light, "light")
    m = light.shape[0]
    value = np.empty((m, 3))
    grad = np.empty((m, 3, 3))
    _normal_gradient_kernel(
        _params(params), light, _dirs(view, "view", m), _dirs(normal, "normal", m), value, grad
    )
    return value, grad


def directional_albedo(brdf: Lafortune, theta, n_theta: int = 256, n_phi: int = 512) -> np.ndarray:
    """Directional-hemispherical reflectance for light at zenith angle ``theta``.

    ``a(u) = integral over the hemisphere of f(u, v) v_z dv``, by the midpoint rule in
    ``(cos theta_v, phi)`` (exact measure ``d(cos theta) d phi``).

    Returns
    -------
    albedo : (3,) float64
    """
    mu = (np.arange(n_theta) + 0.5) / n_theta
    phi = (np.arange(n_phi) + 0.5) / n_phi * 2.0 * math.pi
    mu, phi = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1.0 - mu**2)
    v = np.stack([s * np.cos(phi), s * np.sin(phi), mu], axis=-1).reshape(-1, 3)
    u = np.array([math.sin(theta), 0.0, math.cos(theta)])
    f = evaluate_local(brdf.to_params(), np.broadcast_to(u, v.shape), v)
    w = (1.0 / n_theta) * (2.0 * math.pi / n_phi)
    return (f * v[:, 2:3]).sum(axis=0) * w


def lobe_albedo_bound(params) -> np.ndarray:
    """Upper bound of every lobe's directional albedo, over all incidence directions.

    For a unit light direction ``u`` at zenith angle ``theta`` the lobe is
    ``max(0, w . v)^N`` with ``w = (Cx u_x, Cx u_y, Cz u_z)``, ``|w|^2 = Cx^2 sin^2 theta +
    Cz^2 cos^2 theta``, tilted by ``beta`` from the normal (``cos beta = Cz cos theta /
    |w|``).  Its albedo is ``|w|^N J(N, beta)``, ``J = integral over the upper hemisphere of
    max(0, w^ . v)^N v_z dv``.  Splitting ``v_z = cos beta (w^ . v) + sin beta (e . v)``
    (``e`` the unit vector towards the normal, orthogonal to ``w^``) gives

        J <= 2 pi cos beta / (N + 2) + 2 K(N) sin beta,
        K(N) = integral_0^(pi/2) cos^N t sin^2 t dt = B((N + 1) / 2, 3 / 2) / 2

    (the first term is the whole lobe's cosine-weighted integral, the second bounds what
    the horizon cuts off), and ``J <= 2 pi / (N + 1)`` (``v_z <= 1``).  The bound returned is
    the maximum over ``theta`` (a grid of 91 angles) of ``|w|^N`` times the smaller of the
    two.  At normal incidence it equals the albedo of a lobe around the normal,
    ``|w|^N 2 pi / (N + 2)``: 1 for the normalized modified Phong lobe
    (:meth:`Lafortune.modified_phong`, ``ks = 1``), whose bound over all incidences is at
    most 1.5 % above 1 for ``N >= 5``.  Scaling ``Cx`` and ``Cz`` by ``c`` scales the lobe,
    and the bound, by ``c^N`` exactly.  The tests check it against
    :func:`directional_albedo` integrated numerically.

    Parameters
    ----------
    params : (..., 3, 1 + 3L) float

    Returns
    -------
    (..., 3, L) float64
    """
    from scipy.special import betaln

    p = np.asarray(params, dtype=np.float64)
    cx, cz, n = p[..., 1::3, None], p[..., 2::3, None], p[..., 3::3, None]
    theta = np.linspace(0.0, 0.5 * math.pi, 91)
    st, ct = np.sin(theta), np.cos(theta)
    w = np.sqrt(cx**2 * st**2 + cz**2 * ct**2)
    cosb = np.where(w > 0, np.maximum(cz, 0.0) * ct / np.where(w > 0, w, 1.0), 1.0)
    sinb = np.sqrt(np.maximum(1.0 - cosb**2, 0.0))
    k = 0.5 * np.exp(betaln(0.5 * (n + 1.0), 1.5))
    j = np.minimum(2.0 * math.pi * cosb / (n + 2.0) + 2.0 * k * sinb, 2.0 * math.pi / (n + 1.0))
    e = np.minimum(n * np.log(np.maximum(w, 1e-300)), _EXP_MAX)
    return np.max(np.exp(e) * j, axis=-1)


def bound_params(params, n_max=None, albedo_max=None, incidence_max=None) -> np.ndarray:
    """Keep lobes physically plausible: ``N <= n_max`` and every lobe's directional albedo
    (:func:`lobe_albedo_bound`) ``<= albedo_max`` (energy conservation).

    The exponent is clipped first; a lobe above the albedo bound then has ``Cx`` and ``Cz``
    scaled together by ``(albedo_max / bound)^(1 / N)`` (its shape kept, only its magnitude
    reduced; the bound scales with the ``N``-th power), so it meets the bound exactly.  At
    normal incidence that gives ``Cz <= (albedo_max (N + 2) / 2 pi)^(1 / N)``, with
    ``albedo_max = 1`` at most 1.07 for any ``N >= 1``: the bound on ``Cz``; ``|Cx|`` is
    bounded alike by the grazing incidences (less tightly: a lobe tilted to the horizon
    loses energy below it).  ``rho_d >= 0`` and ``Cz >= tol.cz_min`` as in the LM's clamp.

    Parameters
    ----------
    params : (..., 3, 1 + 3L) float
        Not modified.
    n_max : float, optional
        Largest lobe exponent (None: ``tol.n_max``).
    albedo_max : float, optional
        Largest directional albedo of a lobe, in the units of the samples (None: no bound).
    incidence_max : float, optional
        Largest ratio of a lobe's peak at normal incidence, ``Cz^N`` (light and view along
        the normal), to its peak towards grazing incidence, ``|Cx|^N``: ``Cz`` is lowered
        to ``|Cx| incidence_max^(1 / N)`` where it is above (applied last; None: no bound).
        A lobe with ``Cz > |Cx|`` and a large ``N`` is a spike at normal incidence that
        only texels seen and lit head-on show (docs/projection.md).

    Returns
    -------
    (..., 3, 1 + 3L) float64
        The bounded copy.
    """
    p = np.array(params, dtype=np.float64)
    np.maximum(p[..., 0], 0.0, out=p[..., 0])
    np.maximum(p[..., 2::3], tol.cz_min, out=p[..., 2::3])
    top = tol.n_max if n_max is None else min(float(n_max), tol.n_max)
    np.clip(p[..., 3::3], tol.n_min, max(top, tol.n_min), out=p[..., 3::3])
    if albedo_max is not None:
        cx, cz, n = p[..., 1::3], p[..., 2::3], p[..., 3::3]
        excess = np.log(np.maximum(lobe_albedo_bound(p), 1e-300)) - math.log(float(albedo_max))
        scale = np.exp(-np.maximum(excess, 0.0) / n)
        p[..., 1::3] = cx * scale
        p[..., 2::3] = np.maximum(cz * scale, tol.cz_min)
    if incidence_max is not None:
        # the lobe's peak at normal incidence, Cz^N, at most incidence_max times its peak
        # towards grazing incidence, |Cx|^N: Cz <= |Cx| incidence_max^(1 / N)
        cx, cz, n = p[..., 1::3], p[..., 2::3], p[..., 3::3]
        lim = np.abs(cx) * np.exp(math.log(float(incidence_max)) / n)
        p[..., 2::3] = np.maximum(np.minimum(cz, lim), tol.cz_min)
    return p


def predict_each(params, light, view, normal) -> np.ndarray:
    """``f u_z`` (m, 3) with a different BRDF per row: ``params`` is (m, 3, 1 + 3L).

    Vectorized numpy (no kernel): meant for ground truth and checks, not hot loops.
    """
    p = np.asarray(params, dtype=np.float64)
    light = np.asarray(light, dtype=np.float64).reshape(-1, 3)
    view = np.asarray(view, dtype=np.float64).reshape(-1, 3)
    normal = np.broadcast_to(np.asarray(normal, dtype=np.float64).reshape(-1, 3), light.shape)
    uz = np.einsum("ij,ij->i", light, normal)
    vz = np.einsum("ij,ij->i", view, normal)
    uv = np.einsum("ij,ij->i", light, view)
    dxy = (uv - uz * vz)[:, None]
    zz = (uz * vz)[:, None]
    f = p[:, :, 0].copy()
    for k in range((p.shape[2] - 1) // 3):
        b = p[:, :, 1 + 3 * k] * dxy + p[:, :, 2 + 3 * k] * zz
        pos = b > 0
        with np.errstate(divide="ignore"):
            lb = np.log(np.where(pos, b, 1.0))
        f += np.where(pos, np.exp(np.minimum(p[:, :, 3 + 3 * k] * lb, _EXP_MAX)), 0.0)
    visible = ((uz > 0) & (vz > 0))[:, None]
    return np.where(visible, f * uz[:, None], 0.0)


def stack_params(brdfs) -> np.ndarray:
    """The parameter arrays of several Lafortune BRDFs as one C-contiguous stack.

    Parameters
    ----------
    brdfs : sequence of Lafortune
        At least one, all with the same number of lobes ``L``.

    Returns
    -------
    params : (m, 3, 1 + 3L) float64
        ``params[j] = brdfs[j].to_params()``.
    """
    brdfs = list(brdfs)
    if not brdfs:
        raise InputError("empty basis")
    if len({b.lobes for b in brdfs}) != 1:
        raise InputError("all basis BRDFs need the same number of lobes")
    return np.ascontiguousarray(np.stack([b.to_params() for b in brdfs]))
