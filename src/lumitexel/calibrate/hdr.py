"""HDR assembly from exposure brackets, with dark-frame subtraction (paper §4).

The sensor model (also the virtual studio's, ``docs/studio.md``): a pixel records
``z = f(clip(E t + D + noise))`` with ``E`` the radiance in image units, ``t`` the
exposure time, ``D`` the dark signal (bias and fixed pattern, the same in every
bracket), and ``f`` the camera response.  With the inverse response ``g = f^-1``
(recovered once per session from all brackets by Debevec & Malik 1997's least squares,
:func:`debevec_log_response`, or OpenCV's Robertson et al. 1999 calibration for 8-bit
images; linear for 16-bit or declared-linear input) and a dark frame ``z_D`` (lens
capped), each bracket gives ``x_k = g(z_k) - g(z_D) ~ E t_k``; the merge is the
weighted least-squares estimate

.. math::  E = \\sum_k w(z_k) x_k / \\sum_k w(z_k) t_k

with the hat weight ``w(z) = min(z - z_lo, z_hi - z)`` that vanishes at the noise
floor ``z_lo`` and at saturation ``z_hi`` (multiplying by ``t_k`` in the denominator
weights long exposures more, as photon noise makes their relative error smaller).

With ``dark_scaling="entropy"`` the dark frame is scaled per bracket before the
subtraction by the factor that minimizes the entropy of the difference image's
histogram (Goesele et al. 2001): dark current grows with exposure time and
temperature, and the right amount of the fixed pattern is the one that leaves the
least structure behind.

References
----------
M. Goesele, W. Heidrich, H.-P. Seidel. Entropy-based dark frame subtraction. PICS 2001.
P. Debevec, J. Malik. Recovering high dynamic range radiance maps from photographs.
SIGGRAPH 1997.  M. Robertson, S. Borman, R. Stevenson. Dynamic range improvement
through multiple exposures. ICIP 1999.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError

__all__ = [
    "debevec_log_response",
    "debevec_weights",
    "entropy_dark_scale",
    "merge_brackets",
    "read_bracket_image",
    "recover_response",
]

#: What :func:`recover_response` can run.
RESPONSE_METHODS = ("debevec", "robertson", "opencv-debevec")
#: Weight of the codes 0 and 255 in Debevec & Malik's system (OpenCV's value): they
#: bound the curve's ends through the smoothness rows, not the data.
DEBEVEC_END_WEIGHT = 1e-6


def read_bracket_image(path) -> np.ndarray:
    """An 8- or 16-bit LDR image as (H, W, 3) in RGB order (dtype kept)."""

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image not found")
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise InputError(f"{path}: cannot read image")
    if arr.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: brackets must be 8- or 16-bit, got {arr.dtype}")
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    return np.ascontiguousarray(arr[:, :, :3][:, :, ::-1])


def _sample_strip(imgs, samples, rng):
    """The pixels the response is recovered from, as a (1, n, 3) strip per bracket:
    stratified over the middle bracket's intensity, so that every part of the curve is
    constrained (OpenCV samples uniformly in the image, which on a dark background
    constrains almost nothing)."""
    mid = imgs[len(imgs) // 2].mean(axis=2).ravel()
    bins = np.minimum((mid / 256.0 * 16).astype(int), 15)
    per = max(samples // 16, 1)
    pick = []
    for b in range(16):
        idx = np.flatnonzero(bins == b)
        if idx.size:
            pick.append(rng.choice(idx, size=min(per, idx.size), replace=False))
    pick = np.sort(np.concatenate(pick))
    return [np.ascontiguousarray(im.reshape(-1, 3)[pick][None]) for im in imgs]


def debevec_weights() -> np.ndarray:
    """(256,) the hat weight of Debevec & Malik's Eq. 3, ``w(z) = min(z, 255 - z)``, with
    :data:`DEBEVEC_END_WEIGHT` at ``z = 0`` and ``z = 255`` (as OpenCV's)."""
    z = np.arange(256, dtype=np.float64)
    w = np.minimum(z, 255.0 - z)
    w[[0, 255]] = DEBEVEC_END_WEIGHT
    return w


def debevec_log_response(codes, log_times, smoothness: float = 100.0) -> np.ndarray:
    """The log inverse response ``g(z) = ln E + ln t`` of one channel (Debevec & Malik 1997).

    Minimizes their Eq. 3,
    ``sum_ij [w(Z_ij) (g(Z_ij) - ln E_i - ln t_j)]^2 + lambda^2 sum_z [w(z) g''(z)]^2``
    with ``g(128) = 0``, over ``g`` and the pixels' log radiances ``ln E_i`` (the
    system OpenCV's ``CalibrateDebevec`` solves by a dense float32 SVD, ``(n P + 255) x
    (256 + n)``).  Here the normal equations are formed in float64 and ``ln E`` is
    eliminated (each ``ln E_i`` is the weighted mean of ``g(Z_ij) - ln t_j``): a 256 x
    256 symmetric system, whatever the number of pixels.

    Parameters
    ----------
    codes : (n, P) uint8
        Code of pixel ``i`` in exposure ``j``.
    log_times : (P,) float
        ``ln t_j``.
    smoothness : float
        ``lambda``.

    Returns
    -------
    (256,) float64
        ``g``, with ``g(128) = 0``.
    """
    z = np.asarray(codes)
    lt = np.asarray(log_times, dtype=np.float64)
    if z.ndim != 2 or lt.shape != (z.shape[1],):
        raise InputError(f"codes {z.shape} and log_times {lt.shape}: expected (n, P) and (P,)")
    zi = z.astype(np.int64)
    n = zi.shape[0]
    w = debevec_weights()
    a = w[zi] ** 2  # (n, P) weights of the data rows' squares
    d = a.sum(axis=1)  # (n,) the ln E_i block of the normal equations (diagonal)
    at = a * lt[None, :]
    # data rows: G += sum a e_z e_z^T, C[z, i] -= a, rhs_g += a ln t, rhs_E[i] -= sum a ln t
    gmat = np.diag(np.bincount(zi.ravel(), weights=a.ravel(), minlength=256))
    cmat = np.zeros((256, n))
    np.add.at(cmat, (zi, np.repeat(np.arange(n)[:, None], zi.shape[1], axis=1)), -a)
    rhs_g = np.bincount(zi.ravel(), weights=at.ravel(), minlength=256)
    rhs_e = -at.sum(axis=1)
    gmat[128, 128] += 1.0  # g(128) = 0
    # smoothness rows lambda w(k) (g(k-1) - 2 g(k) + g(k+1)), k = 1 .. 254
    k = np.arange(1, 255)
    row = np.array([1.0, -2.0, 1.0])
    lw2 = (smoothness * w[k]) ** 2
    for p in range(3):
        for q in range(3):
            gmat[k - 1 + p, k - 1 + q] += lw2 * row[p] * row[q]
    inv_d = np.where(d > 0.0, 1.0 / np.where(d > 0.0, d, 1.0), 0.0)
    schur = gmat - (cmat * inv_d[None, :]) @ cmat.T
    rhs = rhs_g - cmat @ (rhs_e * inv_d)
    return np.linalg.solve(schur, rhs)


def recover_response(stacks, times, method: str = "debevec", samples: int = 400,
                     smoothness: float = 100.0, seed: int = 0) -> np.ndarray:  # fmt: skip
    """Inverse camera response ``g`` (256, 3) of 8-bit brackets, normalized to ``g(255) = 1``.

    Parameters
    ----------
    stacks : list of list of (H, W, 3) uint8
        Brackets of one or more views (one list per view, same camera).
    times : list of list of float
        Exposure times (seconds) per image.
    method : str
        ``"debevec"`` (:func:`debevec_log_response`), ``"robertson"`` (OpenCV) or
        ``"opencv-debevec"`` (OpenCV's ``CalibrateDebevec``, the same system solved by a
        float32 dense SVD: about 20x slower, the baseline of ``benchmarks/calibration.py``).
    """

    if method not in RESPONSE_METHODS:
        raise InputError(f"response method must be one of {', '.join(RESPONSE_METHODS)}, "
                         f"got {method!r}")  # fmt: skip
    curves = []
    rng = np.random.default_rng(seed)
    for imgs, ts in zip(stacks, times, strict=True):
        if any(im.dtype != np.uint8 for im in imgs):
            raise InputError("response recovery needs 8-bit brackets")
        strip = _sample_strip(imgs, samples, rng)
        t = np.asarray(ts, dtype=np.float32)
        if method == "debevec":
            codes = np.stack([im[0] for im in strip], axis=1)  # (n, P, 3)
            log_t = np.log(t.astype(np.float64))
            curves.append(np.exp(np.stack(
                [debevec_log_response(codes[:, :, c], log_t, smoothness) for c in range(3)],
                axis=1)))  # fmt: skip
        else:
            bgr = [np.ascontiguousarray(im[:, :, ::-1]) for im in strip]
            if method == "robertson":
                cal = cv2.createCalibrateRobertson()
            else:
                cal = cv2.createCalibrateDebevec(samples=strip[0].shape[1], lambda_=smoothness,
                                                 random=False)  # fmt: skip
            curves.append(cal.process(bgr, t).reshape(256, 3)[:, ::-1].astype(np.float64))
    if not all(np.all(np.isfinite(c)) and np.all(c > 0) for c in curves):
        raise InputError(f"response recovery ({method}) failed on these brackets; try 'debevec'")
    # one curve per session: geometric mean of the per-view curves (each up to scale)
    logs = [np.log(np.maximum(c, 1e-12)) - np.log(max(c[-1].mean(), 1e-12)) for c in curves]
    g = np.exp(np.mean(logs, axis=0))
    g = np.maximum.accumulate(g, axis=0)  # a response is monotone
    return g / g[-1]


def _entropy(x, bins):
    h, _ = np.histogram(x, bins=bins)
    p = h[h > 0] / h.sum()
    return float(-(p * np.log(p)).sum())


def entropy_dark_scale(image, dark, scales=None, bins: int = 256) -> float:
    """Scale ``k`` of a dark frame minimizing the histogram entropy of ``image - k dark``
    (linear images; Goesele et al. 2001), searched on a grid then refined by a golden
    section search."""
    x = np.asarray(image, dtype=np.float64).ravel()
    d = np.asarray(dark, dtype=np.float64).ravel()
    lo, hi = float(np.percentile(x - 3 * d, 0.5)), float(np.percentile(x, 99.5))
    edges = np.linspace(lo, hi, bins + 1)
    grid = np.linspace(0.0, 3.0, 61) if scales is None else np.asarray(scales, float)
    ent = [_entropy(x - k * d, edges) for k in grid]
    i = int(np.argmin(ent))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    g = (math.sqrt(5) - 1) / 2
    for _ in range(30):
        c, e = b - g * (b - a), a + g * (b - a)
        if _entropy(x - c * d, edges) < _entropy(x - e * d, edges):
            b = e
        else:
            a = c
    return 0.5 * (a + b)


def merge_brackets(images, times, response=None, dark=None, *, floor: float = 0.02,
                   saturation: float = 0.98, dark_scaling: str = "none",
                   where: str = "brackets") -> np.ndarray:  # fmt: skip
    """Merge exposure brackets into linear radiance (see the module docstring).

    Parameters
    ----------
    images : list of (H, W, 3) uint8 or uint16
    times : list of float
        Exposure times (seconds).
    response : (256, 3) or None
        Inverse response ``g`` for 8-bit input; None for linear (16-bit) input.
    dark : (H, W, 3) or None
        Dark frame (same bit depth), subtracted in the linear domain.
    dark_scaling : str
        ``"none"`` or ``"entropy"`` (per-bracket scale of the dark frame, Goesele 2001).
    floor, saturation : float
        Noise floor and saturation as fractions of the full code range.
    where : str
        Names the view in error messages.

    Returns
    -------
    (H, W, 3) float32
        Radiance ``E`` in units of ``g`` per second.

    Raises
    ------
    InputError
        If a pixel is saturated in every bracket, or the brackets disagree in shape.
    """
    if len(images) == 0 or len(images) != len(times):
        raise InputError(f"{where}: need one exposure time per image")
    depth = images[0].dtype
    full = 255 if depth == np.uint8 else 65535
    if any(im.dtype != depth or im.shape != images[0].shape for im in images):
        raise InputError(f"{where}: brackets differ in size or bit depth")
    if depth == np.uint8:
        if response is None:
            raise InputError(f"{where}: 8-bit brackets need a response curve")
        g = np.asarray(response, dtype=np.float64).reshape(256, 3)
    else:
        g = None

    def lin(z):
        if g is None:
            return z.astype(np.float64) / full
        return np.stack([g[z[..., c], c] for c in range(3)], axis=-1)

    d = lin(dark) if dark is not None else 0.0
    num = np.zeros(images[0].shape)
    den = np.zeros(images[0].shape)
    lo, hi = floor * full, saturation * full
    usable = np.zeros(images[0].shape, bool)
    if dark_scaling not in ("none", "entropy"):
        raise InputError(f"{where}: dark_scaling must be 'none' or 'entropy', got {dark_scaling!r}")
    for z, t in zip(images, times, strict=True):
        zf = z.astype(np.float64)
        x = lin(z)
        k = 1.0
        if dark is not None and dark_scaling == "entropy":
            k = entropy_dark_scale(x, d)
        w = np.clip(np.minimum(zf - lo, hi - zf), 0.0, None) / full
        ok = zf < hi
        usable |= ok
        w = np.where(ok, np.maximum(w, 1e-6), 0.0)  # below the floor: tiny weight, not none
        num += w * (x - k * d)
        den += w * float(t)
    bad = ~usable.all(axis=2)
    if bad.any():
        raise InputError(
            f"{where}: {int(bad.sum())} pixel(s) saturated in every bracket (shortest exposure "
            f"{min(times)} s): add a shorter exposure"
        )
    return (np.maximum(num, 0.0) / den).astype(np.float32)
