"""Per-lumitexel diffuse colour: a tint of the blend's diffuse term.

The paper's blend gives a lumitexel one weight per basis BRDF, shared by the three colour
channels (Eq. 12: ``f = sum_k t_k f_k``), so its colour is a mix of its cluster's basis
colours. Real surfaces vary in colour within a material (a painted rock, a glazed pot),
which least-squares photometric stereo fits per pixel and the blend cannot: on the
psmImages rock that colour was most of the held-out error above Lambertian photometric
stereo's (docs/heldout.md). A tint ``tau`` (3,) per lumitexel scales the blend's diffuse
albedo channel by channel:

    f_c = sum_k t_k (tau_c rho_d,kc + lobes_kc)

and leaves the lobes (highlights of dielectrics are the light's colour) as they are.

Fit (:func:`solve_tint`, normals and weights held): with ``p`` the model's prediction of
every sample and ``d`` its diffuse part (``sum_k t_k rho_d,k u_z``), ``delta = tau - 1``
minimises, per lumitexel and channel,

    sum_s w_s (p_sc + delta_c d_sc - y_sc)^2 + lam delta_c^2,
    lam = mu * median_L (mean_c sum_s w_s d_sc^2),

a ridge towards no tint of strength ``mu`` (the prior) relative to the median
lumitexel's diffuse stiffness: a lumitexel whose diffuse part is well observed keeps its
colour, one seen in a few dim or grazing samples stays near ``tau = 1`` (on the demo's
seed 1, whose lumitexels have 1-7 samples: validation RMS 0.022 without a tint, 0.201
for ``chroma`` without a prior, 0.058 with ``mu = 1`` in each lumitexel's own units,
0.0217 with ``mu = 0.1`` in these). Mode ``diffuse``
takes that ``delta``; mode ``chroma`` the same under the constraint
``sum_c D_c delta_c = 0`` (``D_c = sum_s w_s d_sc^2``): the colour changes, the
lumitexel's diffuse brightness stays what the weights and the normal fit made it. ``tau``
is clamped at 0 (a non-negative albedo). ``w`` is the robust fit's loss on the final model
(the Cauchy weight of the relative residual, :mod:`lumitexel.robust`; samples below its
``LEAVE_OUT`` left out, at least 6 kept per lumitexel) so cast shadows and
interreflections do not colour a texel; with ``robust = off`` every sample has weight 1.

Choice (``tint = auto``, :func:`choose_tint`; :func:`lumitexel.robust.fit_tint` runs it on
a fit): the images of the normal fit's validation split
(:func:`lumitexel.validation.heldout_images`) are held out; each candidate of
:data:`CANDIDATES` is fitted on the other images' samples and scored by the summed squared
error of the held-out images' samples under a model refitted without them (``refit``:
``fit_tint`` solves the weights again, over the lumitexels that solve determines; the
fit's own weights had fitted those images' brightness, and under them the choice
preferred ``chroma`` where ``diffuse`` generalized better); ``off`` stays unless a
candidate gains :data:`MIN_GAIN`. The chosen tint is then fitted on all samples under the
fit's own weights.

Everything downstream sees an ordinary SVBRDF: :func:`expand_tint` writes a tinted
SVBRDF as an untinted one with the same predictions, per cluster the basis BRDFs, their
lobes alone (``rho_d = 0``) and three one-channel Lambertian BRDFs of albedo 1, every
weight non-negative (the tint's departure from the untinted blend on the last ones). The
model's textures, the renderer, the viewer and the glTF export take that form
(:func:`lumitexel.build_model`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .brdf.lafortune import Lafortune
from .errors import InputError
from .validation import heldout_images

__all__ = ["CANDIDATES", "MIN_GAIN", "MODES", "choose_tint", "diffuse_part", "expand_tint",
           "solve_tint", "stiffness", "tint_value"]  # fmt: skip

#: Tint modes (module docstring).
MODES = ("chroma", "diffuse")
#: Priors a given mode is validated over (``tint = chroma`` / ``diffuse``).
PRIORS = (0.0, 0.1, 1.0)
#: (mode, prior mu) candidates of ``tint = auto``, ``("off", 0)`` first.
CANDIDATES = (("off", 0.0), *((m, mu) for m in ("chroma", "diffuse") for mu in PRIORS))
#: Relative decrease of the held-out sum of squares a tint must bring over ``off``.
MIN_GAIN = 0.01


def tint_value(value, label: str = "tint") -> str:
    """Canonical ``tint`` option: ``auto``, ``off``, ``chroma`` or ``diffuse``."""
    text = str(value).strip().lower()
    if text not in ("auto", "off", *MODES):
        raise InputError(f"{label}: 'auto', 'off', 'chroma' or 'diffuse', got {value!r}")
    return text


#: ``rho_d`` of the three one-channel diffuse BRDFs of :func:`expand_tint`: ``1 / pi``, an
#: albedo of 1 (glTF's base colour 1, so the export's per-basis fits, bounded to [0, 1],
#: blend to the tinted albedo; the weights carry ``pi`` times the albedo term).
COLOUR_RHO = 1.0 / np.pi


def _colour_bases(lobes: int) -> list:
    """Three one-channel Lambertian BRDFs (``rho_d`` :data:`COLOUR_RHO` in one channel;
    lobes of zero magnitude, ``N = 1``: a value of 0 everywhere)."""
    zero = np.zeros((lobes, 3))
    return [Lafortune(COLOUR_RHO * np.eye(3)[c], zero, zero, np.ones((lobes, 3)))
            for c in range(3)]  # fmt: skip


def _lobes_alone(b: Lafortune) -> Lafortune:
    return Lafortune(np.zeros(3), b.cx, b.cz, b.n)


def diffuse_part(svbrdf):
    """The SVBRDF with every basis BRDF's lobes removed (its diffuse terms alone), untinted."""
    zero = [[Lafortune(b.rho_d, np.zeros_like(b.cx), np.zeros_like(b.cz), b.n) for b in basis]
            for basis in svbrdf.bases]  # fmt: skip
    return replace(svbrdf, bases=zero, tint=None)


def expand_tint(svbrdf):
    """An untinted SVBRDF with the predictions of the tinted ``svbrdf`` (module docstring);
    ``svbrdf`` itself where it has no tint.

    With ``s = min(1, min_c tau_c)`` per lumitexel,

        sum_k t_k (lobes_k + tau rho_d,k)
            = sum_k s t_k f_k + sum_k (1 - s) t_k lobes_k + sum_c (tau_c - s) D_c e_c

    (``D = sum_k t_k rho_d,k``): cluster ``c``'s basis becomes its ``m_c`` BRDFs, their
    lobes alone, then three one-channel diffuse BRDFs of albedo 1 (``rho_d``
    :data:`COLOUR_RHO`), every weight ``>= 0``. A lumitexel with ``tau = 1`` keeps its
    own weights on its own basis BRDFs (so the glTF export's per-basis fits see the
    untinted blend there), and the colour BRDFs carry only the tint's departure from it.
    """
    tau = svbrdf.tint
    if tau is None:
        return svbrdf
    labels = svbrdf.labels.astype(np.int64)
    m = max(len(b) for b in svbrdf.bases)
    w = np.zeros((labels.size, max(2 * m + 3, svbrdf.weights.shape[1])), dtype=np.float32)
    tau = np.asarray(tau, dtype=np.float64)
    s = np.minimum(1.0, tau.min(axis=1))[:, None]
    bases = []
    for c, basis in enumerate(svbrdf.bases):
        k = len(basis)
        bases.append(list(basis) + [_lobes_alone(b) for b in basis]
                     + _colour_bases(basis[0].lobes))  # fmt: skip
        mine = np.flatnonzero(labels == c)
        t = svbrdf.weights[mine, :k].astype(np.float64)
        albedo = t @ np.stack([b.rho_d for b in basis])  # (., 3)
        w[mine, :k] = s[mine] * t
        w[mine, k : 2 * k] = (1.0 - s[mine]) * t
        w[mine, 2 * k : 2 * k + 3] = np.maximum((tau[mine] - s[mine]) * albedo, 0.0) / COLOUR_RHO
    return replace(svbrdf, bases=bases, weights=w, tint=None)


def _seg_sums(x, offsets) -> np.ndarray:
    """Per lumitexel sums of the rows of ``x`` (S, 3) over its samples, each in sample
    order (the same sums however the lumitexels are cut into blocks); 0 for none."""
    offsets = np.asarray(offsets, dtype=np.int64)
    out = np.zeros((offsets.size - 1, x.shape[1]))
    full = offsets[1:] > offsets[:-1]
    if full.any():
        out[full] = np.add.reduceat(x, offsets[:-1][full], axis=0)
    return out


def _median_stiffness(dd) -> float:
    """The median over lumitexels with a diffuse signal of ``mean_c D_c`` (0 if none)."""
    m = dd.mean(axis=1)
    m = m[m > 0.0]
    return float(np.median(m)) if m.size else 0.0


def stiffness(offsets, diffuse, weights=None) -> float:
    """The prior's unit: the median over lumitexels of ``mean_c sum_s w_s d_sc^2``."""
    d = np.asarray(diffuse, dtype=np.float64)
    w = 1.0 if weights is None else np.asarray(weights, dtype=np.float64)[:, None]
    return _median_stiffness(_seg_sums(w * d * d, offsets))


def solve_tint(offsets, obs, pred, diffuse, mode: str, prior: float, weights=None,
               scale: float | None = None):  # fmt: skip
    """The tint of every lumitexel (module docstring).

    Parameters
    ----------
    offsets : (n + 1,) int
        The set's CSR offsets.
    obs, pred, diffuse : (S, 3) float
        Observed samples, the model's prediction and its diffuse part.
    mode : {"chroma", "diffuse"}
    prior : float
        The ridge's relative strength ``mu >= 0``.
    weights : (S,) float, optional
        Per-sample weights (0: left out).
    scale : float, optional
        The stiffness the prior is relative to (default: :func:`stiffness` of these
        lumitexels).

    Returns
    -------
    tau : (n, 3) float64
        1 where a lumitexel has no diffuse signal.
    """
    if mode not in MODES:
        raise InputError(f"tint mode must be one of {', '.join(MODES)}, got {mode!r}")
    if not prior >= 0.0:
        raise InputError(f"tint prior must be >= 0, got {prior!r}")
    d = np.asarray(diffuse, dtype=np.float64)
    res = np.asarray(obs, dtype=np.float64) - np.asarray(pred, dtype=np.float64)
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)[:, None]
        dd, dr = _seg_sums(w * d * d, offsets), _seg_sums(w * d * res, offsets)
    else:
        dd, dr = _seg_sums(d * d, offsets), _seg_sums(d * res, offsets)
    lam = prior * (_median_stiffness(dd) if scale is None else float(scale))
    den = dd + lam
    ok = den > 0.0
    delta = np.where(ok, dr / np.where(ok, den, 1.0), 0.0)
    if mode == "chroma":  # least squares under sum_c D_c delta_c = 0 (metric D_c + lam)
        q = np.where(ok, dd * dd / np.where(ok, den, 1.0), 0.0).sum(axis=1, keepdims=True)
        kappa = np.where(q > 0.0, -(dd * delta).sum(axis=1, keepdims=True)
                         / np.where(q > 0.0, q, 1.0), 0.0)  # fmt: skip
        delta = delta + kappa * np.where(ok, dd / np.where(ok, den, 1.0), 0.0)
    return np.maximum(1.0 + delta, 0.0)


def choose_tint(lumitexels, pred, diffuse, weights, tint: str = "auto",
                fraction: float = 0.2, seed: int = 0, refit=None):  # fmt: skip
    """The tint of every lumitexel, its mode and prior chosen on held-out images (module
    docstring; :func:`lumitexel.robust.fit_tint` computes the inputs from a fit).

    Parameters
    ----------
    lumitexels : LumitexelSet
        The samples (``reflectance``, ``offsets``; ``image`` ids for a validated choice).
    pred, diffuse : (S, 3) float
        The untinted model's prediction of every sample and its diffuse part.
    weights : (S,) float
        Per-sample weights of the fit (0: left out).
    tint : {"auto", "off", "chroma", "diffuse"}
    fraction, seed : float, int
        The validation split of the images (:func:`lumitexel.validation.heldout_images`).
    refit : callable, optional
        ``refit(held) -> (pred, diffuse, scored)``: the predictions of a model refitted
        without the samples ``held`` (S,) bool, on which the candidates are scored, and
        the lumitexels (n,) bool whose held-out samples are scored (those the refit could
        determine; default: the model's ``pred`` and ``diffuse``, every lumitexel).

    Returns
    -------
    tau : (n, 3) float64 or None
        None where ``off`` is asked for or chosen.
    record : dict
        ``requested``, ``mode``, ``prior``, every candidate's ``validation_rms`` (RMS of
        the held-out samples), ``spread`` (standard deviation of ``tau`` per channel).
    """
    mode = tint_value(tint)
    record = {"requested": mode}
    if mode == "off":
        return None, {**record, "mode": "off"}
    lt = lumitexels
    obs = lt.reflectance.astype(np.float64)
    w = np.asarray(weights, dtype=np.float64)
    cands = CANDIDATES if mode == "auto" else tuple((mode, mu) for mu in PRIORS)
    images = None if lt.image is None else np.unique(lt.image)
    if images is not None and images.size >= 2:
        held = np.isin(lt.image, heldout_images(images, fraction, seed))
        vp, vd, scored = (pred, diffuse, None) if refit is None else refit(held)
        owner = lt.sample_lumitexel()
        sel = held if scored is None else held & np.asarray(scored)[owner]
        owner = owner[sel]
        scores = []
        for m, mu in cands:
            r = vp[sel] - obs[sel]
            if m != "off":
                tau = solve_tint(lt.offsets, obs, vp, vd, m, mu, np.where(held, 0.0, w))
                r = r + (tau[owner] - 1.0) * vd[sel]
            scores.append(float(np.sum(r * r)))
        best = int(np.argmin(scores))
        if cands[0][0] == "off" and scores[best] > (1.0 - MIN_GAIN) * scores[0]:
            best = 0
        n_held = max(1, 3 * int(sel.sum()))
        record["candidates"] = [
            {"mode": m, "prior": mu, "validation_rms": float(np.sqrt(sc / n_held))}
            for (m, mu), sc in zip(cands, scores, strict=True)
        ]
        record["validation_images"] = int(np.unique(lt.image[held]).size)
        record["validation_samples"] = int(sel.sum())
        chosen = cands[best]
    elif mode == "auto":  # nothing to hold out: no evidence for a tint
        chosen = ("off", 0.0)
        record["note"] = "a single image: nothing to validate on"
    else:
        chosen = (mode, PRIORS[-1])
        record["note"] = "a single image: the prior not validated"
    record.update({"mode": chosen[0], "prior": chosen[1]})
    if chosen[0] == "off":
        return None, record
    tau = solve_tint(lt.offsets, obs, pred, diffuse, chosen[0], chosen[1], w)
    record["spread"] = [float(x) for x in np.std(tau, axis=0)]
    return tau, record
