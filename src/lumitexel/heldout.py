"""Held-out error per stage: the error chain of Table II measured on samples left out.

The error chain (``1``, ``C``, ``P``, ``F``, ``NF``; §11, Table II) measures how well each
stage fits the samples it was fitted to; it falls with every stage whether or not the
model generalizes.  :func:`heldout_chain` holds out whole images (views of a multi-view
capture, lights of a single-view set: :func:`lumitexel.validation.split_samples`), runs
the same stages with the same options on the remaining samples, and measures every stage
of *that* fit on both its training samples and the held-out ones:

========  ==========================================================================
stage     prediction of a held-out sample of lumitexel ``i``
========  ==========================================================================
``1``     one BRDF fitted to every training sample, under the mesh normal
``C``     the BRDF of ``i``'s cluster (§7), under the mesh normal
``P``     ``i``'s blend of the initial basis BRDFs (§8.1), under the mesh normal
``F``     ``i``'s blend of the PFA-optimized bases (§8.2), under the mesh normal
``NF``    ``i``'s blend after the normal fit (§9), under ``i``'s fitted normal
========  ==========================================================================

(With PFA on, the default, ``P`` is a projection of its own: the same options without
PFA, its cluster prior validated anew.  PFA fits the bases to the training samples, and
on sparse captures that can lose more on new views than it gains: ``P`` is then the
better model.)  A stage that lowers the training error but raises the held-out one
overfits: the report shows both columns side by side, so a user sees where
generalization is lost, and :func:`select_stage` picks the stage whose model predicts
the held-out images best (the pipeline then builds the model from that stage of the fit
on all samples).
Held-out samples of lumitexels that kept no training sample are predicted by no model
and are counted, not scored.

Three measures per stage: the chain's plain RMS, ``sqrt(sum (pred - obs)^2 / 3S)`` over
samples and channels (comparable with the error chain), the relative RMS
``sqrt(sum (pred - obs)^2 / sum obs^2)`` and the relative mean absolute error
``sum |pred - obs| / sum |obs|`` (comparable with the report's image errors; the RMS is
dominated by the few brightest samples, highlights, the mean absolute error is not).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from .brdf.lafortune import predict
from .clustering import cluster, select_lumitexels
from .fitting import fit_brdf
from .lumitexels import LumitexelSet
from .normals import replace_normals
from .options import ClusterOptions, NormalOptions, ProjectOptions
from .projection import SVBRDF, project
from .robust import fit_normals_robust
from .tint import expand_tint
from .validation import split_samples

__all__ = [
    "STAGE_NAMES",
    "SplitOps",
    "cluster_svbrdf",
    "heldout_chain",
    "heldout_with",
    "measure_sums",
    "measures_from_sums",
    "select_stage",
    "stage_sums",
]

#: Samples of the subset fit that starts the one-BRDF fit of a large set.
ONE_START_SAMPLES = 200_000

#: What each stage of the held-out chain predicts with (the report's row labels).
STAGE_NAMES = {
    "1": "one BRDF",
    "C": "cluster BRDFs",
    "P": "projection (initial bases)",
    "F": "projection after PFA",
    "NF": "fitted normals",
    "NF0": "fitted normals, robust loss off",
}


def _blend(lt: LumitexelSet, labels, bases, weights) -> np.ndarray:
    """Predicted samples (S, 3): lumitexel ``i``'s blend ``sum_k weights[i, k] f_k u_z`` of
    its cluster's ``bases[labels[i]]``, under the set's normals."""
    owner = lt.sample_lumitexel()
    pred = np.zeros((lt.n_samples, 3))
    for c, basis in enumerate(bases):
        sel = np.flatnonzero(labels[owner] == c)
        if sel.size == 0:
            continue
        light, view, normal = lt.light[sel], lt.view[sel], lt.normal[owner[sel]]
        for k, b in enumerate(basis):
            pred[sel] += weights[owner[sel], k : k + 1] * predict(b.to_params(), light, view,
                                                                  normal)  # fmt: skip
    return pred


def measure_sums(pred: np.ndarray, lt: LumitexelSet) -> np.ndarray:
    """``(sse, sum obs^2, sum |pred - obs|, sum |obs|, samples)`` of ``pred`` (S, 3): the
    sums of :func:`measures_from_sums` (added over blocks of a chunked store)."""
    obs = lt.reflectance.astype(np.float64)
    res = pred - obs
    sse, energy = float(np.einsum("ij,ij->", res, res)), float(np.einsum("ij,ij->", obs, obs))
    return np.array([sse, energy, float(np.abs(res).sum()), float(np.abs(obs).sum()),
                     float(lt.n_samples)])  # fmt: skip


def measures_from_sums(sums) -> dict:
    """The three measures of :func:`measure_sums`'s sums."""
    sse, energy, abs_res, absolute, n_samples = (float(x) for x in sums)
    return {
        "rms": math.sqrt(sse / (3.0 * n_samples)),
        "relative_rms": math.sqrt(sse / energy) if energy > 0 else None,
        "relative_mae": abs_res / absolute if absolute > 0 else None,
    }


def stage_sums(lt: LumitexelSet, labels, bases, weights, normals=None) -> np.ndarray:
    """:func:`measure_sums` of a stage's blend on ``lt`` (under ``normals`` (n, 3) when
    given: a held-out sample is seen under the normal its lumitexel was given in the
    fit)."""
    if normals is not None:
        lt = replace_normals(lt, normals)
    return measure_sums(_blend(lt, labels, bases, weights), lt)


def _single(labels, brdfs):
    """Per-cluster BRDFs as one-BRDF bases with weight 1."""
    return [[b] for b in brdfs], np.ones((labels.size, 1))


def heldout_chain(
    lumitexels: LumitexelSet,
    cluster_options: ClusterOptions | None = None,
    project_options: ProjectOptions | None = None,
    normal_options: NormalOptions | None = None,
    *,
    normals: bool = True,
    fraction: float = 0.2,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    images=None,
) -> dict:
    """Fit the stages on a training split and measure each on the held-out images.

    Parameters
    ----------
    lumitexels : LumitexelSet
        With per-sample image ids (``image``) of at least two images.
    cluster_options, project_options, normal_options : options dataclasses, optional
        The stages' options (defaults: the dataclasses' defaults), as for the full fit.
    normals : bool
        Run the normal fit (§9) and measure ``NF``.
    fraction : float
        Share of the images held out (:func:`lumitexel.validation.split_samples`).
    seed : int
        Seed of the split.
    progress : callable, optional
    images : (k,) int, optional
        The image ids to hold out instead of a seeded draw
        (:func:`lumitexel.validation.split_samples`).

    Returns
    -------
    dict
        ``split`` (held-out image ids, sample counts), ``stages``: a list of
        ``{"stage", "name", "train": {"rms", "relative_rms", "relative_mae"},
        "heldout": {...}}`` in chain order (``F`` / ``P`` and ``NF`` also ``choices``: the
        cluster prior the projection chose by validation, every candidate's validation
        RMS, the lobe bounds; the name says the choice), and ``seconds``.

    Raises
    ------
    InputError
        The set has no image ids, a single image, or no held-out sample of a training
        lumitexel.
    """
    t0 = time.perf_counter()
    split = split_samples(lumitexels, fraction, seed, images=images)
    out = heldout_with(SplitOps(split), cluster_options, project_options, normal_options,
                       normals=normals, fraction=fraction, seed=seed, progress=progress,
                       t0=t0)  # fmt: skip
    if images is not None:  # no draw: the fraction and seed were not used
        out["split"]["given"] = True
    return out


class SplitOps:
    """The work of :func:`heldout_with` on a split in memory
    (:func:`lumitexel.validation.split_samples`); over chunked stores of the two sides:
    :class:`lumitexel.scaleout.ChunkedSplit`, whose stages are the chunked ones."""

    def __init__(self, split):
        self.split = split
        self.train, self.validation = split.train, split.validation
        self.rows = split.validation_in_train
        self.n_train = split.train.n_lumitexels
        self.plain = None  # the last robust normal fit's plain first step

    def summary(self) -> dict:
        return self.split.summary()

    def one_brdf(self):
        """One BRDF fitted to every training sample: as the chain's 1-RMS, a large set is
        fitted first on a highlight-preferring subset of about ``ONE_START_SAMPLES``
        samples, whose BRDF starts the fit of all (same optimum)."""
        tr, init = self.train, None
        if tr.n_samples > 2 * ONE_START_SAMPLES:
            k = max(1, int(ONE_START_SAMPLES * tr.n_lumitexels / tr.n_samples))
            init = fit_brdf(tr, select_lumitexels(tr, k, 0)).brdf
        return fit_brdf(tr, init=init).brdf

    def cluster(self, options):
        return cluster(self.train, options=options)

    def project(self, clustering, options):
        return project(self.train, clustering, options=options)

    def fit_normals(self, svbrdf, options, clustering):
        # the normals stage's fit, robust outer loop included when the options ask for it;
        # its first step, the plain fit, is kept for the NF0 stage
        sv, info = fit_normals_robust(self.train, svbrdf, options, clustering=clustering)
        self.plain = info.get("plain")
        return sv

    def plain_normals(self):
        """The plain normal fit of the last :meth:`fit_normals` that ran the robust loss
        (its step 1), else None."""
        return self.plain

    def measure(self, labels, bases, weights, normals=None):
        """``(train sums, held-out sums)`` (:func:`stage_sums`) of a stage's model."""
        rows = self.rows
        return (stage_sums(self.train, labels, bases, weights, normals),
                stage_sums(self.validation, labels[rows], bases, weights[rows],
                           None if normals is None else normals[rows]))  # fmt: skip


def heldout_with(
    ops,
    cluster_options: ClusterOptions | None = None,
    project_options: ProjectOptions | None = None,
    normal_options: NormalOptions | None = None,
    *,
    normals: bool = True,
    fraction: float = 0.2,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    t0: float | None = None,
) -> dict:
    """The steps of :func:`heldout_chain` on a split held by ``ops`` (:class:`SplitOps`,
    in memory, or :class:`lumitexel.scaleout.ChunkedSplit`: the same stages chunked)."""
    say = progress or (lambda msg: None)
    t0 = time.perf_counter() if t0 is None else t0
    cl_opts = cluster_options or ClusterOptions()
    pr_opts = project_options or ProjectOptions()
    summary = ops.summary()
    say(
        f"held-out chain: {len(summary['heldout_images'])} image(s) held out, "
        f"{summary['train_samples']} training / {summary['validation_samples']} held-out "
        "samples"
    )
    stages = []

    def add(stage, labels, bases, weights, fitted_normals=None, choices=None):
        """Score a stage's model on its training samples and on the held-out ones."""
        train, held = ops.measure(labels, bases, weights, fitted_normals)
        stages.append({"stage": stage,
                       "name": STAGE_NAMES[stage] + (_choice_note(choices) if choices else ""),
                       "train": measures_from_sums(train),
                       "heldout": measures_from_sums(held),
                       **({"choices": choices} if choices else {})})  # fmt: skip
        say(f"held-out {stage}: relative RMS {stages[-1]['heldout']['relative_rms']:.4g} "
            f"(fitted {stages[-1]['train']['relative_rms']:.4g})")  # fmt: skip

    one = ops.one_brdf()
    zeros = np.zeros(ops.n_train, dtype=np.int64)
    add("1", zeros, *_single(zeros, [one]))
    clus = ops.cluster(cl_opts)
    add("C", clus.labels, *_single(clus.labels, clus.brdfs))
    # the chain's 1-/C-RMS of the training fit are the rows above: not computed again
    if pr_opts.pfa:  # the initial bases as well: PFA trades flexibility against noise
        sv_p = ops.project(clus, replace(pr_opts, error_chain=False, pfa=False))
        add("P", sv_p.labels, sv_p.bases, sv_p.weights, choices=_choices(sv_p))
        del sv_p
    sv = ops.project(clus, replace(pr_opts, error_chain=False))
    choices = _choices(sv)
    add("F" if pr_opts.pfa else "P", sv.labels, sv.bases, sv.weights, choices=choices)
    if normals:
        sv_n = ops.fit_normals(sv, normal_options, clus.parameters)
        tinted = expand_tint(sv_n)  # a tint (lumitexel.tint) as its untinted equivalent
        add("NF", tinted.labels, tinted.bases, tinted.weights, sv_n.normals,
            choices=_tint_choice(choices, sv_n))  # fmt: skip
        plain = ops.plain_normals()
        if plain is not None:  # the robust fit's step 1: scored at the cost of its sums
            add("NF0", plain.labels, plain.bases, plain.weights, plain.normals,
                choices=choices)  # fmt: skip
    return {
        "split": {**summary, "fraction": float(fraction), "seed": int(seed)},
        "stages": stages,
        "seconds": round(time.perf_counter() - t0, 3),
    }


def _choices(sv) -> dict | None:
    """The projection's choices by validation (its ``parameters.smoothing``: cluster prior,
    smoothness, every candidate's validation RMS) and its lobe bounds, for the report."""
    rec = sv.parameters.get("smoothing")
    if not rec:
        return None
    out = {k: rec[k] for k in ("smoothness", "cluster_prior", "prior_kind") if k in rec}
    out["lobe_bounds"] = sv.parameters.get("lobe_bounds")
    if "candidates" in rec:
        out["candidates"] = rec["candidates"]
    elif "validation" in rec:
        out["validation"] = rec["validation"]
    return out


def _tint_choice(choices, sv) -> dict | None:
    """The projection's choices with the normal fit's tint choice (``tint``) added."""
    rec = sv.parameters.get("tint")
    if not rec:
        return choices
    return {**(choices or {}), "tint": {k: rec[k] for k in ("mode", "prior") if k in rec}}


def _choice_note(ch: dict) -> str:
    """`` (cluster prior 1e+04 value, by validation of 21)``: the choice in a stage's name."""
    tint = ch.get("tint")
    tint = (
        ""
        if not tint
        else (f"tint {tint['mode']}" + (f" {tint['prior']:g}" if tint["mode"] != "off" else ""))
    )
    if "lobe_bounds" not in ch:  # the tint alone (a projection without choices)
        return f" ({tint})"
    how = f"by validation of {len(ch['candidates'])}" if "candidates" in ch else "no validation"
    lam = f"smoothness {ch['smoothness']:g}, " if ch.get("smoothness") else ""
    return (
        f" ({lam}cluster prior {ch.get('cluster_prior', 0.0):g} "
        f"{ch.get('prior_kind', 'value')}, {how}; lobe bounds {ch.get('lobe_bounds')}"
        + (f"; {tint})" if tint else ")")
    )


#: The stages a model can be built from, most complete first (ties go to the first).
MODEL_STAGES = ("NF", "NF0", "F", "P", "C")


def select_stage(result: dict) -> tuple[str, dict]:
    """The stage of a :func:`heldout_chain` result with the lowest held-out relative RMS.

    Candidates are the stages a model can be built from (``C``, ``P``/``F``, ``NF``, and
    ``NF0``, the plain normal fit where the robust loss ran; not the single average BRDF);
    on a tie the more complete model (later stage; the robust fit over the plain) wins.

    Returns
    -------
    stage : str
    errors : dict
        Held-out relative RMS of every candidate.
    """
    errors = {
        st["stage"]: st["heldout"]["relative_rms"]
        for st in result["stages"]
        if st["stage"] in MODEL_STAGES and st["heldout"]["relative_rms"] is not None
    }
    if not errors:
        raise ValueError("select_stage: the result measures no model stage")
    order = [s for s in MODEL_STAGES if s in errors]
    best = min(order, key=lambda s: (errors[s], order.index(s)))
    return best, errors


def cluster_svbrdf(clustering, rms: dict | None = None) -> SVBRDF:
    """The ``C`` stage as an SVBRDF: every lumitexel its cluster's BRDF with weight 1
    (a basis of one BRDF per cluster), under the mesh normals."""
    labels = np.asarray(clustering.labels, dtype=np.int32)
    return SVBRDF(
        labels,
        [[b] for b in clustering.brdfs],
        np.ones((labels.size, 1), dtype=np.float32),
        rms=dict(rms or {}),
        cluster_brdfs=list(clustering.brdfs),
        parameters={"stage": "C"},
    )
