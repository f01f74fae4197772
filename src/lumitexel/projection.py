"""Per-lumitexel projection into basis BRDFs and principal function analysis (paper §8).

Every lumitexel ``L`` of cluster ``C`` gets its own BRDF as a non-negative blend of the
cluster's basis BRDFs, ``f_pi = t_1 f_1 + ... + t_m f_m`` (Eq. 11), with weights shared
by the three colour channels.  The weights solve the stacked system of Eq. 12 in the
least-squares sense of Eq. 6 (``min (A t - r)^T M (A t - r)``, ``t >= 0``; plain least
squares for ``s = 1``) by an exact Lawson–Hanson active-set NNLS on the ``m x m``
normal equations, in one numba kernel over all lumitexels of a cluster.

Fallback: a lumitexel with fewer samples than basis BRDFs, or whose system is rank
deficient (a column of ``A`` at an angle below ``1e-5`` rad to the span of the
previous ones: a Cholesky pivot of ``G = A^T M A`` below ``1e-10 G_kk``; or an active
subsystem of the NNLS that became singular), keeps the cluster BRDF alone with its
weight fitted by least squares (``t_1 = max(0, h_1 / G_11)``, other weights 0).  Both
cases are counted.

The initial basis of each cluster (§8.1, :func:`initial_bases`) holds, in this order
and truncated to ``basis_size`` BRDFs:

1. ``f_C``, the cluster BRDF;
2. ``f_C`` with ``rho_d`` and ``N`` multiplied by ``1 + variant``, and
3. by ``1 - variant`` (``variant = 0.2``);
4. then, alternating, the BRDFs of the spatially neighbouring clusters (clusters owning
   many of the ``neighbours`` nearest lumitexels, in 3-D position, of C's lumitexels;
   most shared neighbour pairs first) and of the clusters most similar in material
   (smallest sampled-BRDF distance :func:`brdf_distance`), each cluster at most once.

Principal function analysis (Eq. 13) then optimizes the basis of each cluster with
Levenberg–Marquardt, re-projecting every lumitexel into the trial basis before it is
scored (the accumulation kernel of :mod:`lumitexel.kernels.samples` with per-lumitexel
blend weights).  The kernels (NNLS, projection, LM) live in :mod:`lumitexel.kernels`.

Error chain (Table II), all as ``RMS = sqrt(sum over samples and channels of
(pred - obs)^2 / (3 S))``: ``1`` one average BRDF, ``C`` per-cluster BRDFs, ``P``
projection into the initial bases, ``F`` after PFA and re-projection.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .brdf import from_json
from .brdf.lafortune import Lafortune, bound_params, predict, stack_params
from .clustering import Clustering, highlight_scores, select_from_scores, select_lumitexels
from .constants import tol
from .errors import InputError
from .files import load_npy, read_json, save_npy, write_json
from .fitting import fit_brdf
from .kernels.lm import SharedShape, clamp_params, lm_solve, observed_fmax, sample_brdf_values
from .kernels.nnls import nnls
from .kernels.projection import (
    FEW_SAMPLES,
    RANK_DEFICIENT,
    normal_eqs_kernel,
    project_kernel,
    spacing_kernel,
)
from .kernels.samples import CHUNK, Problem, chunks, prepare
from .kernels.smooth import greedy_colours, regularized_weights, smooth_weights
from .kernels.varpro import KaufmanProblem
from .lumitexels import LumitexelSet, hemisphere_pairs
from .options import ProjectOptions, smoothness_value
from .tint import expand_tint
from .validation import heldout_images, split_samples

__all__ = [
    "SVBRDF",
    "SetOps",
    "albedo_unit",
    "brdf_distance",
    "choose_incidence",
    "cluster_scales",
    "coupled_weights",
    "initial_bases",
    "lobe_bounds",
    "neighbour_graph",
    "normal_equations",
    "prior_refit",
    "prior_traces",
    "prior_weights",
    "project",
    "project_weights",
    "project_with",
    "sampling_spacing",
    "incidence_sse",
    "validation_sse",
    "weights_in_bases",
]

#: ``split_samples``' ``by`` of each ``validation_split`` (the cluster prior's validation).
SPLIT_BY = {"views": "images", "angle": "angle"}
#: Relative coupling strengths (smoothness, cluster prior) tried by ``smoothness="auto"``.
SMOOTHNESS_GRID = (0.0, 0.03, 0.3, 3.0)
PRIOR_GRID = (0.0, 0.1, 1.0, 10.0)
#: Cluster-prior strengths tried by ``cluster_prior="auto"`` (a numeric smoothness).
PRIOR_AUTO_GRID = (0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 1e4)

#: ``lobe_incidence`` values ``"auto"`` tries, the first the unbounded PFA: a bound must lower
#: the validation error (the sum of squares) by :data:`INCIDENCE_MIN_GAIN` (relative) to be
#: chosen.  The gains measured: DiLiGenT ball 30-47 %, demo seed 0 14 %, both held-out
#: lights / views better; DiLiGenT reading at every 2nd pixel 3.6 %, its held-out lights
#: worse (0.981 -> 1.005x Lambertian), so 5 % (docs/projection.md).
INCIDENCE_GRID = (0.0, 10.0)
INCIDENCE_MIN_GAIN = 0.05
#: Lumitexels per cluster of the PFAs ``lobe_incidence="auto"`` validates (a selection of
#: the PFA's own, as the normal rounds' projections take ``round_pfa_lumitexels``).
INCIDENCE_LUMITEXELS = 5000

#: Lumitexels of a cluster whose sampling sets the lobe-exponent bound (:func:`lobe_bounds`).
BOUND_LUMITEXELS = 2000
#: A PFA lobe may be this many times as sharp as the start basis' sharpest (:func:`lobe_bounds`).
BASIS_N_FACTOR = 3.0

FORMAT = "lumitexel-svbrdf"
VERSION = 1


# ----------------------------------------------------------------------- projection
def project_weights(lumitexels: LumitexelSet, basis, indices=None, s: float = 1.0):
    """Non-negative projection of lumitexels into one basis of BRDFs (Eq. 11–12).

    Parameters
    ----------
    lumitexels : LumitexelSet
    basis : list of Lafortune, or (m, 3, pc) float array
    indices : (k,) int, optional
        Lumitexels to project (default all).
    s : float
        Intensity weight of Eq. 6.

    Returns
    -------
    weights : (k, m) float64
    errors : (k,) float64
        ``E_{f_pi}(L)`` (Eq. 6) of every projected lumitexel.
    status : (k,) int8
        0 solved, 1 fallback (fewer samples than basis BRDFs), 2 fallback (rank deficient).
    """
    lum, _ = prepare(lumitexels, indices)
    params = basis if isinstance(basis, np.ndarray) else stack_params(basis)
    params = np.ascontiguousarray(params, dtype=np.float64)
    k, m = lum.size, params.shape[0]
    weights = np.empty((k, m))
    err = np.empty(k)
    status = np.empty(k, dtype=np.int8)
    lt = lumitexels
    for a, b in chunks(k, CHUNK):
        project_kernel(
            lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, lum[a:b], params,
            float(s), weights[a:b], err[a:b], status[a:b],
        )  # fmt: skip
    return weights, err, status


def normal_equations(lumitexels: LumitexelSet, basis, indices=None, s: float = 1.0):
    """The projection's per-lumitexel normal equations (Eq. 12, Eq. 6 weighting).

    Returns ``G`` (k, m, m) ``= A^T M A``, ``h`` (k, m) ``= A^T M r`` and ``c`` (k,)
    ``= r^T M r``: the Eq. 6 error of weights ``t`` is ``t^T G t - 2 h^T t + c``.
    """
    lum, _ = prepare(lumitexels, indices)
    params = basis if isinstance(basis, np.ndarray) else stack_params(basis)
    params = np.ascontiguousarray(params, dtype=np.float64)
    k, m = lum.size, params.shape[0]
    g, h, c = np.empty((k, m, m)), np.empty((k, m)), np.empty(k)
    lt = lumitexels
    for a, b in chunks(k, CHUNK):
        normal_eqs_kernel(
            lt.offsets, lt.normal, lt.light, lt.view, lt.reflectance, lum[a:b], params,
            float(s), g[a:b], h[a:b], c[a:b],
        )  # fmt: skip
    return g, h, c


def neighbour_graph(position, labels, neighbours: int = 6):
    """Symmetric CSR graph of the ``neighbours`` nearest lumitexels (3-D position, scipy's
    cKDTree) with the same label: edges between clusters are dropped.

    Returns ``offsets`` (n + 1,) and ``indices`` int64, each list sorted.
    """
    pos = np.asarray(position, dtype=np.float64)
    labels = np.asarray(labels)
    n = pos.shape[0]
    kk = min(neighbours + 1, n)
    if kk < 2:
        return np.zeros(n + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    _, nb_idx = cKDTree(pos).query(pos, k=kk)
    nb_idx = np.asarray(nb_idx).reshape(n, kk)
    a = np.repeat(np.arange(n), kk)
    b = nb_idx.ravel()
    keep = (a != b) & (labels[a] == labels[b])
    a, b = a[keep], b[keep]
    pairs = np.unique(np.concatenate([a * n + b, b * n + a]))
    src, dst = pairs // n, pairs % n
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(src, minlength=n), out=offsets[1:])
    return offsets, dst.astype(np.int64)


def coupled_weights(g, h, start, graph, smoothness, prior=0.0, prior_weights=None,
                    sweeps=10):  # fmt: skip
    """Non-negative weights coupled to their neighbours' and to a prior (§8 extension).

    Minimizes ``sum_L E_L(t_L) + lam sum_{L~L'} |t_L - t_L'|^2 + mu sum_L |t_L - p|^2``
    (``E_L`` from the normal equations ``g``, ``h``; each edge of ``graph`` once) by
    ``sweeps`` colour-ordered block Gauss–Seidel sweeps from ``start``
    (:mod:`lumitexel.kernels.smooth`).  ``smoothness`` = ``lam`` and ``prior`` = ``mu``
    are absolute here; ``p`` defaults to ``e_1`` (the cluster BRDF alone).  A lumitexel
    with neither neighbours nor prior keeps its start weights, so ``lam = mu = 0``
    returns ``start`` unchanged.
    """
    g = np.ascontiguousarray(g, dtype=np.float64)
    h = np.ascontiguousarray(h, dtype=np.float64)
    k, m = h.shape
    t = np.array(start, dtype=np.float64).reshape(k, m)
    if smoothness <= 0.0 and prior <= 0.0:
        return t
    off, idx = (np.ascontiguousarray(a, dtype=np.int64) for a in graph)
    p = np.zeros(m) if prior_weights is None else np.asarray(prior_weights, dtype=np.float64)
    if prior_weights is None:
        p[0] = 1.0
    colour = greedy_colours(off, idx)
    order = np.argsort(colour, kind="stable").astype(np.int64)
    colour_off = np.zeros(int(colour.max()) + 2, dtype=np.int64)
    np.cumsum(np.bincount(colour), out=colour_off[1:])
    out = np.empty_like(t)
    smooth_weights(g, h, t, off, idx, order, colour_off, float(smoothness), float(prior), p,
                   int(sweeps), out)  # fmt: skip
    return out


def _scale(g):
    """The unit of the relative strengths: median over lumitexels of ``trace(G_L) / m``."""
    return _median_scale(_traces(g))


def _traces(g):
    """(k,) ``trace(G_L) / m`` of normal equations ``g`` (k, m, m)."""
    return np.einsum("kii->k", g) / g.shape[1]


def _median_scale(d):
    """:func:`_scale` from the lumitexels' ``trace(G_L) / m`` (``d``, any order: the median
    of the same values is the same number)."""
    med = float(np.median(d)) if d.size else 0.0
    return med if med > 0.0 else float(max(d.max(initial=0.0), 1.0))


def prior_traces(lt, labels, bases, s: float = 1.0) -> np.ndarray:
    """(n,) ``trace(G_L) / m`` of every lumitexel's normal equations in its cluster's basis
    (``labels`` (n,), ``bases`` per cluster; the terms of :func:`_scale`)."""
    labels = np.asarray(labels)
    d = np.zeros(lt.n_lumitexels)
    for c, basis in enumerate(bases):
        idx = np.flatnonzero(labels == c)
        if idx.size:
            d[idx] = _traces(normal_equations(lt, basis, idx, s)[0])
    return d


def cluster_scales(traces, labels, n_clusters: int) -> list:
    """Per cluster :func:`_scale` from the per-lumitexel ``traces`` (:func:`prior_traces`,
    gathered over blocks: the median does not depend on their order); None where a
    cluster has no lumitexel."""
    labels = np.asarray(labels)
    out = []
    for c in range(n_clusters):
        d = traces[labels == c]
        out.append(_median_scale(d) if d.size else None)
    return out


# ---------------------------------------------------------------------------- bases
def brdf_distance(brdfs) -> np.ndarray:
    """Sampled-BRDF distance between BRDFs (K, K).

    RMS over a fixed set of 576 local (light, view) pairs (24 Fibonacci directions
    with ``cos >= 0.1``, all pairs) and the three channels of the difference of the
    cosine-weighted values ``f u_z``, i.e. in reflectance-sample units.
    """
    u, v = hemisphere_pairs(24, 0.1)
    z = np.tile([0.0, 0.0, 1.0], (u.shape[0], 1))
    vals = np.stack([predict(b.to_params(), u, v, z).ravel() for b in brdfs])
    diff = vals[:, None, :] - vals[None, :, :]
    return np.sqrt(np.mean(diff**2, axis=2))


#: The last few :func:`cluster_adjacency` results, keyed by a digest of the positions,
#: labels and neighbour count: the normal fit's rounds project with the same labels
#: again and again, and the k-d tree query is the costly part ((K, K) each: no memory).
_ADJACENCY_CACHE: dict = {}
_ADJACENCY_CACHE_SIZE = 4
_ADJACENCY_LOCK = threading.Lock()


def _adjacency_key(pos, labels, neighbours) -> str:
    h = hashlib.blake2b(digest_size=20)
    for a in (pos, labels):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(memoryview(a).cast("B"))
    h.update(str(int(neighbours)).encode())
    return h.hexdigest()


def cluster_adjacency(lumitexels: LumitexelSet, labels, neighbours: int = 6) -> np.ndarray:
    """(K, K) counts of neighbouring lumitexel pairs with labels (i, j), i != j.

    Neighbours are the ``neighbours`` nearest lumitexels in 3-D position (scipy's
    cKDTree); the matrix is symmetric with a zero diagonal.  A call with the positions,
    labels and ``neighbours`` of one of the last few returns a copy of its result.
    """
    labels = np.asarray(labels)
    key = _adjacency_key(lumitexels.position, labels, neighbours)
    with _ADJACENCY_LOCK:
        hit = _ADJACENCY_CACHE.get(key)
    if hit is not None:
        return hit.copy()
    adj = _cluster_adjacency(lumitexels, labels, neighbours)
    with _ADJACENCY_LOCK:
        while len(_ADJACENCY_CACHE) >= _ADJACENCY_CACHE_SIZE:
            _ADJACENCY_CACHE.pop(next(iter(_ADJACENCY_CACHE)))
        _ADJACENCY_CACHE[key] = adj.copy()
    return adj


def _cluster_adjacency(lumitexels: LumitexelSet, labels, neighbours: int) -> np.ndarray:
    k = int(labels.max()) + 1
    n = lumitexels.n_lumitexels
    kk = min(neighbours + 1, n)
    pos = lumitexels.position.astype(np.float64)
    _, nb_idx = cKDTree(pos).query(pos, k=kk, workers=-1)  # each query alone: thread-free
    nb_idx = np.asarray(nb_idx).reshape(n, kk)[:, 1:]
    pair = np.repeat(labels.astype(np.int64), kk - 1) * k + labels[nb_idx.ravel()]
    adj = np.bincount(pair, minlength=k * k).reshape(k, k).astype(np.int64)
    adj = adj + adj.T
    np.fill_diagonal(adj, 0)
    return adj


def _variant(brdf: Lafortune, factor: float) -> Lafortune:
    p = brdf.to_params()
    p[:, 0] *= factor
    p[:, 3::3] *= factor
    return Lafortune.from_params(clamp_params(p))


def initial_bases(
    lumitexels: LumitexelSet,
    clustering: Clustering,
    basis_size: int = 4,
    variant: float = 0.2,
    neighbours: int = 6,
) -> list[list[Lafortune]]:
    """The initial basis BRDFs of every cluster (§8.1; order in the module docstring)."""
    if basis_size < 1:
        raise InputError(f"basis_size must be >= 1, got {basis_size}")
    brdfs = clustering.brdfs
    k = len(brdfs)
    adj = cluster_adjacency(lumitexels, clustering.labels, neighbours) if k > 1 else None
    dist = brdf_distance(brdfs) if k > 1 else None
    bases = []
    for c in range(k):
        basis = [brdfs[c], _variant(brdfs[c], 1.0 + variant), _variant(brdfs[c], 1.0 - variant)]
        if k > 1:
            near = [j for j in np.argsort(-adj[c], kind="stable") if j != c and adj[c, j] > 0]
            similar = [j for j in np.argsort(dist[c], kind="stable") if j != c]
            used = set()
            order = []
            for pair in itertools.zip_longest(near, similar):
                for j in pair:
                    if j is not None and j not in used:
                        used.add(j)
                        order.append(j)
            basis += [brdfs[j] for j in order]
        bases.append(basis[:basis_size])
    return bases


# --------------------------------------------------------------------------- SVBRDF
def parse_bases(obj: dict, path) -> list:
    """``obj["clusters"][c]["basis"]`` as lists of BRDFs, with errors naming ``path``."""
    clusters = obj.get("clusters")
    if not isinstance(clusters, list) or not clusters:
        raise InputError(f"{path}: 'clusters' must be a non-empty list")
    bases = []
    for i, c in enumerate(clusters):
        basis = c.get("basis") if isinstance(c, dict) else None
        if not isinstance(basis, list) or not basis:
            raise InputError(f"{path}: clusters[{i}].basis must be a non-empty list")
        bases.append(
            [from_json(b, f"{path}: clusters[{i}].basis[{j}]") for j, b in enumerate(basis)]
        )
    return bases


@dataclass
class SVBRDF:
    """A spatially varying BRDF: per lumitexel a blend of its cluster's basis BRDFs.

    Attributes
    ----------
    labels : (n,) int32
        Cluster of each lumitexel.
    bases : list of list of Lafortune
        Basis BRDFs per cluster (at most ``basis_size`` each).
    weights : (n, m) float32
        Blend weights into the lumitexel's own cluster's basis; unused slots are 0.
    rms : dict
        Error chain of Table II: keys ``"1"``, ``"C"``, ``"P"``, ``"F"`` (when run).
    fallback : dict
        Lumitexels projected with the fallback: ``{"few_samples": .., "rank_deficient": ..}``.
    normals : (n, 3) float32 or None
        Fitted normals (added by the normal-map stage).
    parameters : dict
    cluster_brdfs : list of Lafortune or None
        The per-cluster BRDFs the bases were built from (refitted after normal fitting).
    tint : (n, 3) float32 or None
        Per-lumitexel factor of the blend's diffuse albedo, channel by channel
        (:mod:`lumitexel.tint`; None: 1).
    """

    labels: np.ndarray
    bases: list
    weights: np.ndarray
    rms: dict = field(default_factory=dict)
    fallback: dict = field(default_factory=dict)
    normals: np.ndarray | None = None
    parameters: dict = field(default_factory=dict)
    cluster_brdfs: list | None = None
    tint: np.ndarray | None = None

    @property
    def basis_size(self) -> int:
        return int(self.weights.shape[1])

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "clusters": [
                {
                    "basis": [b.to_json() for b in basis],
                    "count": int(np.sum(self.labels == c)),
                    **({"brdf": self.cluster_brdfs[c].to_json()} if self.cluster_brdfs else {}),
                }
                for c, basis in enumerate(self.bases)
            ],
            "rms": {k: float(v) for k, v in self.rms.items()},
            "fallback": {k: int(v) for k, v in self.fallback.items()},
            "parameters": self.parameters,
        }

    def save(self, out_dir) -> Path:
        """Write ``svbrdf.json``, ``labels.npy`` (int32), ``weights.npy`` (float32), and
        ``normals.npy`` / ``tint.npy`` (float32) where present."""
        out = Path(out_dir)
        save_npy(out / "labels.npy", self.labels.astype(np.int32))
        save_npy(out / "weights.npy", self.weights.astype(np.float32))
        if self.normals is not None:
            save_npy(out / "normals.npy", self.normals.astype(np.float32))
        if self.tint is not None:
            save_npy(out / "tint.npy", self.tint.astype(np.float32))
        elif (out / "tint.npy").exists():  # an earlier fit's tint in this directory
            (out / "tint.npy").unlink()
        write_json(out / "svbrdf.json", self.to_json())
        return out

    @classmethod
    def load(cls, out_dir) -> SVBRDF:
        """Read a directory written by :meth:`save`, validating every field.

        ``labels.npy`` 1-D integers indexing the clusters; ``weights.npy`` (n, m) finite,
        ``>= 0``, ``m`` at least the largest basis, 0 in a lumitexel's unused slots;
        ``normals.npy`` (optional) (n, 3) finite unit vectors; ``tint.npy`` (optional)
        (n, 3) finite and ``>= 0``; ``rms`` and ``fallback``
        objects of numbers.  Errors name the file, the field and the first bad index.
        """
        out = Path(out_dir)
        path = out / "svbrdf.json"
        obj = read_json(path)
        bases = parse_bases(obj, path)
        cluster_brdfs = []
        for i, c in enumerate(obj["clusters"]):
            if "brdf" in c:
                cluster_brdfs.append(from_json(c["brdf"], f"{path}: clusters[{i}].brdf"))
        meta = {}
        for key, kind in (("rms", (int, float)), ("fallback", (int,)), ("parameters", None)):
            value = obj.get(key, {})
            if not isinstance(value, dict):
                raise InputError(f"{path}: '{key}' must be an object")
            for k, v in value.items() if kind else ():
                if isinstance(v, bool) or not isinstance(v, kind) or not np.isfinite(float(v)):
                    raise InputError(f"{path}: '{key}'.{k}: expected a finite number, got {v!r}")
            meta[key] = value

        def array(p, kinds, what):
            a = load_npy(p)
            if a.dtype.kind not in kinds:
                raise InputError(f"{p}: expected {what}, got {a.dtype}")
            return a

        def first(mask):
            return int(np.flatnonzero(mask)[0])

        lpath, wpath, npath = out / "labels.npy", out / "weights.npy", out / "normals.npy"
        labels = array(lpath, "iu", "a 1-D integer array")
        if labels.ndim != 1:
            raise InputError(f"{lpath}: expected a 1-D integer array, got shape {labels.shape}")
        bad = (labels < 0) | (labels >= len(bases))
        if np.any(bad):
            i = first(bad)
            raise InputError(f"{lpath}: labels[{i}] = {labels[i]} indexes no cluster")
        weights = array(wpath, "iuf", "a 2-D numeric array")
        m = max(len(b) for b in bases)
        if weights.ndim != 2 or weights.shape[0] != labels.size or weights.shape[1] < m:
            raise InputError(
                f"{wpath}: shape {weights.shape}, expected ({labels.size}, >= {m}) for "
                f"{labels.size} labels and bases of up to {m} BRDFs"
            )
        weights = weights.astype(np.float64)
        for test, what in ((~np.isfinite(weights), "is not finite"), (weights < 0, "is negative")):
            if np.any(test):
                i, k = np.unravel_index(first(test.ravel()), test.shape)
                raise InputError(f"{wpath}: weights[{i}, {k}] {what}")
        used = np.array([len(b) for b in bases])[labels.astype(np.int64)]
        spare = (np.arange(weights.shape[1]) >= used[:, None]) & (weights != 0)
        if np.any(spare):
            i, k = np.unravel_index(first(spare.ravel()), spare.shape)
            raise InputError(
                f"{wpath}: weights[{i}, {k}] = {weights[i, k]:g} but cluster {labels[i]} has "
                f"only {used[i]} basis BRDFs (unused slots must be 0)"
            )
        normals = None
        if npath.exists():
            normals = array(npath, "f", "a float array")
            if normals.shape != (labels.size, 3):
                raise InputError(f"{npath}: shape {normals.shape}, expected ({labels.size}, 3)")
            nrm = normals.astype(np.float64)
            length = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))
            bad = ~(np.abs(length - 1.0) <= tol.unit)  # NaN and inf are bad too
            if np.any(bad):
                i = first(bad)
                raise InputError(
                    f"{npath}: normals[{i}] is not a finite unit vector (length {length[i]:g})"
                )
            normals = normals.astype(np.float32)
        tint, tpath = None, out / "tint.npy"
        if tpath.exists():
            tint = array(tpath, "f", "a float array")
            if tint.shape != (labels.size, 3):
                raise InputError(f"{tpath}: shape {tint.shape}, expected ({labels.size}, 3)")
            bad = ~(tint.astype(np.float64) >= 0.0) | ~np.isfinite(tint)
            if np.any(bad):
                i, k = np.unravel_index(first(bad.ravel()), bad.shape)
                raise InputError(f"{tpath}: tint[{i}, {k}] = {tint[i, k]!r} is not a finite "
                                 "number >= 0")  # fmt: skip
            tint = tint.astype(np.float32)
        return cls(
            labels.astype(np.int32),
            bases,
            weights.astype(np.float32),
            meta["rms"],
            meta["fallback"],
            normals,
            meta["parameters"],
            cluster_brdfs if len(cluster_brdfs) == len(bases) else None,
            tint,
        )

    def lumitexel_brdfs(self, i: int) -> tuple[list, np.ndarray]:
        """Basis BRDFs and weights of lumitexel ``i``: ``f_pi = sum_k w_k f_k``."""
        basis = self.bases[int(self.labels[i])]
        return basis, self.weights[i, : len(basis)].astype(np.float64)

    def rms_error(self, lumitexels: LumitexelSet) -> float:
        """Plain RMS over all samples and channels of the blended prediction."""
        if lumitexels.n_lumitexels != self.labels.size:
            raise InputError(
                f"the set has {lumitexels.n_lumitexels} lumitexels, the SVBRDF {self.labels.size}"
            )
        sv = expand_tint(self)
        sse = SetOps(lumitexels).sse(sv.bases, sv.labels, sv.weights)
        return math.sqrt(sse / (3.0 * lumitexels.n_samples))


def _blend_sse(lt, idx, params, weights):
    """Sum over samples and channels of squared errors of blended predictions (s = 1)."""
    lum = np.ascontiguousarray(idx, dtype=np.int64)
    prob = Problem(lt, lum, np.ones(lum.size), 1.0, CHUNK, blend=np.asarray(weights, float))
    chi, *_ = prob.evaluate(params, 0)
    return chi


# ---------------------------------------------------------------------------- driver
def sampling_spacing(lt, lum, max_lumitexels: int = BOUND_LUMITEXELS) -> float:
    """Angular spacing (radians) of the lumitexels' samples in the lobe's variable.

    A lobe ``cos^N alpha`` (``alpha`` the angle between the light and the mirrored view)
    is a function of the half vector ``h``, ``alpha ~ 2 angle(h, n)``; per lumitexel the
    spacing is the median over its samples (both directions above the horizon) of twice
    the angle to the nearest other sample's half vector (one view: the angle between
    neighbouring lights).  Returned: the median over up to ``max_lumitexels`` lumitexels
    of ``lum`` (evenly spaced in ``lum``; those with fewer than 2 such samples skipped),
    or ``nan`` when none has two.
    """
    lum = np.asarray(lum, dtype=np.int64)
    if lum.size > max_lumitexels:
        lum = lum[np.linspace(0, lum.size - 1, max_lumitexels).astype(np.int64)]
    each = spacing_kernel(lt.offsets, lt.normal, lt.light, lt.view, np.ascontiguousarray(lum))
    each = each[np.isfinite(each)]
    return float(np.median(each)) if each.size else float("nan")


def albedo_unit(lt, lum, values=None) -> float:
    """The energy bound's unit: 1, or ``pi`` times the 90th percentile of the samples'
    BRDF values ``r / u_z`` (``u_z >= 0.1``) where that is larger (uncalibrated
    photographs, in which a matte surface's ``pi f`` already exceeds 1: the bound is then
    relative to the data's own white level; ``values``: those values, when already
    computed by :func:`lumitexel.kernels.lm.sample_brdf_values`)."""
    f = sample_brdf_values(lt, lum) if values is None else values
    if not f.size:
        return 1.0
    return max(1.0, math.pi * float(np.quantile(f, 0.9)))


def lobe_bounds(lt, lum, basis, values=None) -> dict:
    """The plausibility bounds of a cluster's PFA bases (:func:`bound_params`).

    ``n_max``: the larger of the sharpest lobe the lumitexels' angular sampling resolves
    (full width at half maximum of ``cos^N`` equal to :func:`sampling_spacing`, so a lobe
    anywhere is seen at >= half its peak by some sample: ``N = ln 0.5 / ln cos(d / 2)``)
    and :data:`BASIS_N_FACTOR` times the sharpest lobe of the start basis (the cluster
    BRDFs, fitted to the pooled samples of whole clusters, and the ``1 + variant``
    variant: PFA may sharpen a lobe that clustering broadened, to ``1 / sqrt 3`` of its
    width, but not to a spike no lumitexel's sampling resolves); ``albedo_max``: every
    lobe's directional albedo at most :func:`albedo_unit` (energy conservation).
    ``values``: the lumitexels' :func:`lumitexel.kernels.lm.sample_brdf_values`, when
    already computed.
    """
    spacing = sampling_spacing(lt, lum)
    n_basis = BASIS_N_FACTOR * float(max(float(np.max(b.n)) for b in basis))
    half = math.cos(0.5 * spacing) if math.isfinite(spacing) else 1.0
    if not (math.isfinite(spacing) and spacing > 0.0) or half >= 1.0:
        n_sampling = tol.n_max  # nothing measured (or no spacing): no sampling bound
    elif half <= 0.0:
        n_sampling = 0.0  # samples >= 180 deg apart resolve no lobe: the start basis's bound
    else:
        n_sampling = math.log(0.5) / math.log(half)
    return {
        "n_max": float(min(max(n_sampling, n_basis), tol.n_max)),
        "albedo_max": albedo_unit(lt, lum, values),
        "spacing_deg": math.degrees(spacing) if math.isfinite(spacing) else None,
        "n_sampling": float(n_sampling),
    }


def _pfa(lt, idx, basis, s, max_iter, active=False, bounded="on", step="fixed",
         shape="channel", incidence=0.0):  # fmt: skip
    """Principal function analysis of one cluster: LM on all basis BRDFs at once
    (``bounded``: every trial kept within :func:`lobe_bounds`, ``"on"``, and with
    ``incidence > 0`` within ``lobe_incidence``'s bound; ``"energy"``: the albedo bound
    alone; ``"off"``: the LM's own clamp only; ``step``: the Gauss–Newton matrix of the
    LM, ``"fixed"`` (the weights held) or ``"kaufman"`` (variable projection,
    :mod:`lumitexel.kernels.varpro`); ``shape``: ``lobe_shape``).

    Returns the bases (list of Lafortune), the objective after every accepted step and
    the iterations run."""
    lum, lum_w = prepare(lt, idx)
    params = clamp_params(stack_params(basis))
    kind = {"fixed": Problem, "kaufman": KaufmanProblem}[step]
    prob = kind(lt, lum, lum_w, s, CHUNK, blend=np.zeros((lum.size, params.shape[0])))
    values = sample_brdf_values(lt, lum)  # one pass for the peak and the energy bound
    prob.fmax = observed_fmax(lt, lum, values)
    params = clamp_params(params, prob.fmax)
    bound = None
    if bounded in ("on", "energy"):
        lim = lobe_bounds(lt, lum, basis, values)
        n_max = lim["n_max"] if bounded == "on" else None

        inc = float(incidence) if bounded == "on" and incidence > 0 else None

        def bound(p):
            return bound_params(p, n_max, lim["albedo_max"], inc)

        params = bound(params)

    def reproject(p):
        if bound is not None:
            # the LM's own clamp (kernels/lm.py) knows the lobe-peak bound only: the trial
            # it hands over is a fresh array, bounded here in place before it is scored
            p[...] = bound(p)
        # the Eq. 6 errors of the projection are the objective's terms (weight 1 / |L|
        # times the lumitexel's sum): chi = their sum, without a pass of its own
        prob.blend, err, _ = project_weights(lt, p, lum, s)
        return float(np.sum(err))

    history = []
    rp = SharedShape(params.shape) if shape == "shared" else None
    params, _, _, _, iterations, _ = lm_solve(
        prob, params, max_iter, 1e-9, 1e-8, history, reproject, active=active, shape=rp
    )
    if bound is not None:
        params = bound(params)  # idempotent on the bounded iterates
    return [Lafortune.from_params(p) for p in params], history, iterations


def _pfa_size(counts, lumitexels, samples):
    """Lumitexels of a cluster PFA runs on: at most ``lumitexels``, and with ``samples > 0``
    at most about ``samples`` samples (``samples`` over the mean count, at least 1)."""
    size = int(lumitexels)
    if samples > 0 and counts.size and int(counts.sum()) > samples:
        size = min(size, max(1, int(samples / float(np.mean(counts)))))
    return size


def project(
    lumitexels: LumitexelSet,
    clustering: Clustering,
    basis_size: int | None = None,
    pfa: bool | None = None,
    *,
    options: ProjectOptions | None = None,
    progress: Callable[[str], None] | None = None,
    start_bases: list | None = None,
    **overrides,
) -> SVBRDF:
    """Give every lumitexel its own BRDF as a blend of basis BRDFs (§8).

    Parameters
    ----------
    lumitexels : LumitexelSet
    clustering : Clustering
        Result of :func:`lumitexel.cluster` on the same set.
    options : ProjectOptions, optional
        All of the following (defaults and checks: :class:`lumitexel.options.ProjectOptions`);
        ``basis_size``, ``pfa`` and keyword arguments of the same names override its fields.
    basis_size : int
        Maximum number of basis BRDFs per cluster ``m`` (the paper uses 4–6).
    pfa : bool
        Optimize the bases by principal function analysis (Eq. 13) and re-project.
    s : float
        Intensity weight of Eq. 6 used by projection and PFA.
    variant : float
        Relative change of ``rho_d`` and ``N`` of the two variants of ``f_C``.
    neighbours : int
        Nearest lumitexels examined for cluster adjacency.
    pfa_iterations : int
        LM iterations of the PFA per cluster.
    pfa_lumitexels : int
        PFA runs on at most this many lumitexels per cluster (highlight-preferring
        selection as in §7.1, drawn from ``seed``); projection always uses all.
    pfa_samples : int
        With a value > 0 (default 0: off), PFA also takes at most about this many samples
        per cluster (``pfa_samples`` over the cluster's mean samples per lumitexel
        lumitexels): dense data (90 samples per lumitexel) then runs PFA on fewer
        lumitexels.
    progress : callable, optional
    start_bases : list of list of Lafortune, optional
        Start of the PFA per cluster (e.g. a previous PFA's bases for the same labels:
        :func:`lumitexel.fit_normals` warm-starts its rounds so); default the initial
        bases.  ``P`` is always that of the initial bases.

    Returns
    -------
    SVBRDF
        With the error chain ``rms = {"1", "C", "P", "F"}`` (empty with
        ``error_chain=False``: the normal fit's re-projections skip the initial
        projection, P-RMS and F-RMS as well, none of which they use).
    """
    if basis_size is not None:
        overrides["basis_size"] = basis_size
    if pfa is not None:
        overrides["pfa"] = pfa
    opts = ProjectOptions.resolve(options, overrides, where="project")
    labels = np.asarray(clustering.labels)
    if labels.shape != (lumitexels.n_lumitexels,):
        raise InputError(
            f"clustering has {labels.size} labels, the lumitexel set "
            f"{lumitexels.n_lumitexels} lumitexels"
        )
    return project_with(SetOps(lumitexels), clustering, opts, progress, start_bases)


def project_with(
    ops,
    clustering: Clustering,
    opts: ProjectOptions,
    progress: Callable[[str], None] | None = None,
    start_bases: list | None = None,
) -> SVBRDF:
    """The steps of :func:`project` with the per-lumitexel work done by ``ops``.

    ``ops`` is a :class:`SetOps` (a set in memory: :func:`project`) or an object with the
    same methods over another home of the lumitexels (:class:`lumitexel.scaleout.ChunkedOps`:
    a chunked store, the work as Dask tasks), so both run the same sequence of steps, the
    cluster prior's validation and refit included (:func:`_smoothing`).  Smoothing
    (``opts.smoothness`` other than 0: a neighbour graph over the whole set) needs a set
    in memory; ChunkedOps refuses it.
    """
    basis_size, pfa, s, variant = opts.basis_size, opts.pfa, opts.s, opts.variant
    neighbours, pfa_iterations = opts.neighbours, opts.pfa_iterations
    labels = np.asarray(clustering.labels)
    say = progress or (lambda msg: None)
    rms = {}
    if opts.error_chain:
        rms = {"1": ops.one_rms(), "C": ops.cluster_rms(clustering)}
        say(f"1-RMS {rms['1']:.5g}, C-RMS {rms['C']:.5g}")
    bases = initial_bases(ops.positions(), clustering, basis_size, variant, neighbours)
    if start_bases is not None and (
        len(start_bases) != len(bases)
        or any(len(a) != len(b) for a, b in zip(start_bases, bases, strict=True))
    ):
        raise InputError(
            f"start_bases: {[len(b) for b in start_bases]} basis BRDFs per cluster, the "
            f"initial bases have {[len(b) for b in bases]}"
        )
    chain = opts.error_chain
    if chain or not pfa:  # without the chain, PFA's result alone is needed
        weights, fallback = ops.weights(labels, bases, basis_size, s)
        result = SVBRDF(labels.astype(np.int32), bases, weights, rms, fallback)
        result.cluster_brdfs = list(clustering.brdfs)
    if chain:
        rms["P"] = ops.rms(bases, labels, weights)
        say(f"P-RMS {rms['P']:.5g} ({fallback['few_samples']} + {fallback['rank_deficient']} "
            "fallbacks)")  # fmt: skip
    if pfa:
        jobs = _pfa_jobs(ops, labels, bases, opts, start_bases)
        inc = _incidence(opts)
        if opts.lobe_incidence == "auto":
            say("lobe_incidence auto: no bound until the normal fit chooses it")
        if opts.lobe_bounds == "on":
            new_bases = ops.pfa(jobs, s, pfa_iterations, opts.pfa_active_set,
                                step=opts.pfa_step, shape=opts.lobe_shape,
                                incidence=inc)  # fmt: skip
        elif isinstance(ops, SetOps):
            new_bases = ops.pfa(jobs, s, pfa_iterations, opts.pfa_active_set, opts.lobe_bounds,
                                step=opts.pfa_step, shape=opts.lobe_shape,
                                incidence=inc)  # fmt: skip
        else:
            raise InputError("project.lobe_bounds: a chunked PFA always bounds the lobes")
        for c, (idx, _) in enumerate(jobs):
            say(f"PFA cluster {c}: {len(bases[c])} basis BRDFs on {idx.size} lumitexels")
        prior = clustering.brdfs if opts.few_sample_prior else None
        weights, fallback = ops.weights(labels, new_bases, basis_size, s, prior)
        result = SVBRDF(labels.astype(np.int32), new_bases, weights, rms, fallback)
        result.cluster_brdfs = list(clustering.brdfs)
        if chain:
            rms["F"] = ops.rms(new_bases, labels, weights)
    smoothing = None
    if opts.smoothness != "0" or opts.cluster_prior != "0":
        smoothing = _smoothing(ops, labels, result.bases, result.weights, opts, say,
                               clustering.brdfs, jobs if pfa else None)  # fmt: skip
        result.weights = smoothing.pop("weights")
        if chain:
            # the chain's F (P) stays the paper's independent projection (Table II);
            # the fit error of the regularized weights, the model's, is recorded here
            smoothing["fit_rms"] = ops.rms(result.bases, labels, result.weights)
            say(f"fit RMS with the prior / coupling {smoothing['fit_rms']:.5g}")
    result.parameters = opts.asdict()
    if smoothing is not None:
        result.parameters["smoothing"] = smoothing
        if opts.smoothness != "auto" and "candidates" in smoothing:
            # the chosen prior, not "auto", is what later projections of this SVBRDF reuse
            # (the normal fit's rounds: validated again there, the split's held-out views
            # would be judged under normals fitted to them)
            smoothing["requested"] = {"cluster_prior": opts.cluster_prior,
                                      "prior_kind": opts.prior_kind}  # fmt: skip
            result.parameters["cluster_prior"] = smoothness_value(smoothing["cluster_prior"])
            result.parameters["prior_kind"] = smoothing["prior_kind"]
    if pfa and chain:
        say(f"F-RMS {rms['F']:.5g}")
    return result


class SetOps:
    """The per-lumitexel work of :func:`project_with` on a set in memory.

    The same methods over a chunked store, as Dask tasks, are
    :class:`lumitexel.scaleout.ChunkedOps` (whose tasks call these on a block or a
    gathered subset of lumitexels, so both compute the same numbers).
    """

    def __init__(self, lumitexels: LumitexelSet):
        self.lumitexels = lumitexels
        self._split = None  # ((fraction, seed), Split) of the prior's validation
        self._scores = None  # the set's highlight scores, for select

    def validation_split(self, opts):
        """The prior's validation split (:func:`split_samples` with
        ``opts.validation_fraction``, ``opts.seed``): :meth:`validation_bases` draws it,
        :meth:`prior_validation` uses the same one and lets it go."""
        key = (opts.validation_fraction, opts.seed, SPLIT_BY[opts.validation_split])
        if self._split is None or self._split[0] != key:
            self._split = (key, split_samples(self.lumitexels, *key))
        return self._split[1]

    @property
    def counts(self) -> np.ndarray:
        """(n,) samples per lumitexel."""
        return self.lumitexels.counts

    def positions(self) -> LumitexelSet:
        """A set with the lumitexels' positions (:func:`initial_bases` reads no more)."""
        return self.lumitexels

    def one_rms(self) -> float:
        """The 1-RMS of the error chain (one BRDF fitted to all lumitexels)."""
        return _one_rms(self.lumitexels)

    def cluster_rms(self, clustering: Clustering) -> float:
        """The C-RMS of the error chain (every lumitexel its cluster's BRDF)."""
        return _cluster_rms(self.lumitexels, clustering)

    def sse(self, bases, labels, weights) -> float:
        """Sum over samples and channels of the squared errors of the blended predictions
        (``weights`` (n, m) into the basis of each lumitexel's cluster ``labels``)."""
        sse = 0.0
        for c, basis in enumerate(bases):
            idx = np.flatnonzero(labels == c)
            if idx.size:
                sse += _blend_sse(self.lumitexels, idx, stack_params(basis),
                                  weights[idx, : len(basis)])  # fmt: skip
        return sse

    def rms(self, bases, labels, weights) -> float:
        """Plain RMS of the blended predictions (:meth:`SVBRDF.rms_error`)."""
        return SVBRDF(np.asarray(labels), bases, weights).rms_error(self.lumitexels)

    def weights(self, labels, bases, basis_size, s, brdfs=None):
        """``(weights (n, basis_size) float32, fallback counts)``: every lumitexel
        projected into its cluster's basis (``brdfs``: the few-sample prior)."""
        return _project_all(self.lumitexels, labels, bases, basis_size, s, brdfs)

    def select(self, idx, size, seed) -> np.ndarray:
        """Positions in ``idx`` of ``size`` of its lumitexels (:func:`select_lumitexels`).

        The draw is :func:`select_from_scores` from the whole set's highlight scores,
        computed once: each lumitexel's score is of its own samples, so these are the
        scores of ``subset(idx)`` without copying its samples (the full-resolution
        DiLiGenT cat's fit copied and scored 24 such subsets before)."""
        idx = np.asarray(idx, dtype=np.int64)
        if size >= idx.size:
            return np.arange(idx.size, dtype=np.int64)
        if self._scores is None:
            self._scores = highlight_scores(self.lumitexels)
        return select_from_scores(self._scores[idx], size, seed)

    def prior_validation(self, labels, bases, priors, cands, opts):
        """``(sse (len(cands),), held-out samples, split summary)``: every
        ``(smoothness, prior, kind)`` candidate fitted on the training samples of
        :func:`split_samples` (``opts.validation_fraction``, ``opts.seed``) and its squared
        error summed over the held-out samples (:func:`validation_sse`); ``priors[c]``
        the cluster BRDF's blend of cluster ``c``'s basis (None: ``e_1``)."""
        split = self.validation_split(opts)
        self._split = None  # its last use: not kept through the refit on all samples
        sse = validation_sse(split.train, split.validation, labels[split.train_lumitexels],
                             split.validation_in_train, bases, priors, cands, opts)  # fmt: skip
        return sse, split.validation.n_samples, split.summary()

    def validation_bases(self, jobs, opts) -> list:
        """The PFA bases of ``jobs`` (``(indices, start basis)`` per cluster, as the
        projection ran them) fitted again on the training samples of the prior's
        validation split (:meth:`prior_validation`'s): lumitexels without training
        samples are left out of their job."""
        split = self.validation_split(opts)
        pos = np.full(self.lumitexels.n_lumitexels, -1, dtype=np.int64)
        pos[split.train_lumitexels] = np.arange(split.train_lumitexels.size)
        train_jobs = []
        for idx, start in jobs:
            rows = pos[np.arange(self.lumitexels.n_lumitexels) if idx is None else idx]
            train_jobs.append((rows[rows >= 0], start))
        return SetOps(split.train).pfa(train_jobs, opts.s, opts.pfa_iterations,
                                       opts.pfa_active_set, opts.lobe_bounds,
                                       step=opts.pfa_step, shape=opts.lobe_shape,
                                       incidence=_incidence(opts))  # fmt: skip

    def incidence_validation(self, jobs, cands, opts):
        """``(sse (len(jobs), len(cands)), held-out samples, split summary)``: the PFA of
        every job (``(indices, start basis)``) fitted without the images the prior's
        validation split holds out (:func:`lumitexel.validation.heldout_images` with
        ``opts.validation_fraction``, ``opts.seed``) once per ``lobe_incidence`` of
        ``cands``, and its squared error on the held-out samples of the job's lumitexels
        (:func:`incidence_sse`)."""
        lt = self.lumitexels
        if lt.image is None:
            raise InputError("split_samples: the lumitexel set has no per-sample image ids")
        held = heldout_images(np.unique(lt.image), opts.validation_fraction, opts.seed)
        rows = [incidence_sse(lt if idx is None else lt.subset(idx), start, held, cands, opts)
                for idx, start in jobs]  # fmt: skip
        sse = np.array([r[0] for r in rows]).reshape(len(jobs), len(cands))
        n_val = int(sum(r[1] for r in rows))
        return sse, n_val, {"heldout_images": [int(i) for i in held],
                            "validation_samples": n_val}  # fmt: skip

    def prior_refit(self, labels, bases, start, lam, mu, kind, priors, opts):
        """(n, m) weights of every lumitexel with the chosen smoothness ``lam``, cluster
        prior ``mu`` and ``kind`` on all its samples (:func:`prior_refit`)."""
        return prior_refit(self.lumitexels, labels, bases, start, lam, mu, kind, priors, opts)

    def pfa(self, jobs, s, max_iter, active=False, bounded="on", step="fixed",
            shape="channel", incidence=0.0) -> list:  # fmt: skip
        """The PFA bases of every ``(indices, start basis)`` of ``jobs`` (indices None:
        all lumitexels; ``active``: the active-set LM step; ``bounded``: the lobes kept
        within :func:`lobe_bounds`, ``on`` / ``energy`` / ``off`` as ``lobe_bounds``;
        ``step``: the LM's Gauss–Newton matrix, ``fixed`` / ``kaufman`` as ``pfa_step``;
        ``shape``: ``shared`` / ``channel`` as ``lobe_shape``; ``incidence``:
        ``lobe_incidence``)."""
        return [_pfa(self.lumitexels, idx, start, s, max_iter, active, bounded, step, shape,
                     incidence)[0] for idx, start in jobs]  # fmt: skip


def incidence_sse(lt, basis, held_images, cands, opts):
    """Validation of ``lobe_incidence`` on one PFA job.

    The samples of ``lt`` (the job's lumitexels) taken under the images ``held_images``
    are held out; for every value of ``cands`` the PFA runs from ``basis`` on the rest
    (``opts``' ``s``, ``pfa_iterations``, ``pfa_active_set``, ``pfa_step``,
    ``lobe_shape``; the lobes bounded), the lumitexels are projected into its bases on
    their training samples and predict their held-out ones.

    Returns ``(sse (len(cands),), held-out samples)``: sums over the held-out samples and
    channels of the squared errors (zeros and 0 where no held-out sample belongs to a
    lumitexel with training samples)."""
    val_mask = np.isin(lt.image, held_images)
    train, train_idx = lt.select_samples(~val_mask)
    position = np.full(lt.n_lumitexels, -1, dtype=np.int64)
    position[train_idx] = np.arange(train_idx.size)
    predictable = val_mask & (position >= 0)[lt.sample_lumitexel()]
    if not predictable.any():
        return np.zeros(len(cands)), 0
    val, val_idx = lt.select_samples(predictable)
    rows = position[val_idx]
    out = []
    for inc in cands:
        bases = _pfa(train, None, basis, opts.s, opts.pfa_iterations, opts.pfa_active_set,
                     "on", opts.pfa_step, opts.lobe_shape, float(inc))[0]  # fmt: skip
        params = stack_params(bases)
        w, _, _ = project_weights(train, params, None, opts.s)
        out.append(_blend_sse(val, np.arange(val.n_lumitexels), params, w[rows]))
    return np.asarray(out, dtype=np.float64), int(val.n_samples)


def _incidence(opts) -> float:
    """The ``lobe_incidence`` bound a projection's PFA takes: ``auto`` none until the normal
    fit chooses one (:func:`choose_incidence`)."""
    return 0.0 if opts.lobe_incidence == "auto" else float(opts.lobe_incidence)


def _pfa_jobs(ops, labels, bases, opts, start_bases=None) -> list:
    """``(indices, start basis)`` of every cluster's PFA: at most ``pfa_lumitexels`` (and
    ``pfa_samples``) of its lumitexels, a highlight-preferring draw (``ops.select``)."""
    counts, jobs = ops.counts, []
    for c, basis in enumerate(bases):
        idx = np.flatnonzero(labels == c)
        size = _pfa_size(counts[idx], opts.pfa_lumitexels, opts.pfa_samples)
        if idx.size > size:
            idx = idx[ops.select(idx, size, opts.seed)]
        jobs.append((idx, basis if start_bases is None else start_bases[c]))
    return jobs


def choose_incidence(ops, clustering: Clustering, opts: ProjectOptions, say=None):
    """``lobe_incidence = "auto"``: the bound chosen by held-out images.

    The normal fit calls it for its last projection, under the fitted normals
    (:func:`lumitexel.fit_normals`; the projections before it take no bound), and the fit's
    later projections hold the value (the robust rounds'): chosen at the first projection,
    under the start normals, it kept 0 on the DiLiGenT ball, whose held-out error the bound
    lowers (docs/projection.md).

    The clusters' PFA jobs are those :func:`project_with` makes for ``clustering``, each
    cut to at most :data:`INCIDENCE_LUMITEXELS` lumitexels; every value of
    :data:`INCIDENCE_GRID` is validated on them (:meth:`SetOps.incidence_validation`:
    fitted without the images :func:`lumitexel.validation.heldout_images` holds out,
    ``opts.validation_fraction`` and ``opts.seed``), and the lowest error summed over the
    clusters wins (a bound must gain :data:`INCIDENCE_MIN_GAIN`).

    Parameters
    ----------
    ops : SetOps or lumitexel.scaleout.ChunkedOps
        The lumitexels (with the normals to choose under).
    clustering : Clustering
    opts : ProjectOptions
    say : callable, optional

    Returns
    -------
    value : float
        The chosen ``lobe_incidence`` (the first of the grid without a split: no image ids,
        or one image).
    record : dict
        ``requested``, the split, and every candidate's validation RMS and per-cluster
        squared error.
    """
    say = say or (lambda msg: None)
    cands = INCIDENCE_GRID
    labels = np.asarray(clustering.labels)
    bases = initial_bases(ops.positions(), clustering, opts.basis_size, opts.variant,
                          opts.neighbours)  # fmt: skip
    small = []
    for idx, start in _pfa_jobs(ops, labels, bases, opts):
        if idx.size > INCIDENCE_LUMITEXELS:
            idx = idx[ops.select(idx, INCIDENCE_LUMITEXELS, opts.seed)]
        small.append((idx, start))
    try:
        sse, n_val, summary = ops.incidence_validation(small, cands, opts)
    except InputError as exc:  # no image ids, or a single image: nothing to hold out
        say(f"lobe_incidence {cands[0]:g} (no validation: {exc})")
        return float(cands[0]), {"requested": "auto", "validation": str(exc)}
    total = sse.sum(axis=0)
    best = 0
    for i in range(1, len(cands)):
        if total[i] < total[best] * (1.0 - INCIDENCE_MIN_GAIN):
            best = i
    rms = np.sqrt(total / max(3.0 * n_val, 1.0))
    record = {
        "requested": "auto", "validation": summary,
        "candidates": [
            {"lobe_incidence": float(c), "validation_rms": float(r),
             "cluster_sse": [float(x) for x in sse[:, i]]}
            for i, (c, r) in enumerate(zip(cands, rms, strict=True))
        ],
    }  # fmt: skip
    say("lobe_incidence " + f"{cands[best]:g} (by validation: " + ", ".join(
        f"{c:g} {r:.5g}" for c, r in zip(cands, rms, strict=True)) + ")")  # fmt: skip
    return float(cands[best]), record


def _one_rms(lt, samples=200000, seed=0):
    """RMS of one BRDF fitted to all lumitexels.  A set of more than ``samples`` samples is
    fitted first on a highlight-preferring subset of about that many (§7.1), whose BRDF
    starts the fit of all: the same optimum, with fewer iterations over all samples."""
    init = None
    if samples > 0 and lt.n_samples > 2 * samples:
        k = max(1, int(samples * lt.n_lumitexels / lt.n_samples))
        init = fit_brdf(lt, select_lumitexels(lt, k, seed)).brdf
    one = fit_brdf(lt, init=init)
    return math.sqrt(_blend_sse(lt, np.arange(lt.n_lumitexels), one.brdf.to_params()[None],
                                np.ones((lt.n_lumitexels, 1))) / (3.0 * lt.n_samples))  # fmt: skip


def _cluster_rms(lt, clustering):
    sse = 0.0
    for c, b in enumerate(clustering.brdfs):
        idx = np.flatnonzero(clustering.labels == c)
        if idx.size:
            sse += _blend_sse(lt, idx, b.to_params()[None], np.ones((idx.size, 1)))
    return math.sqrt(sse / (3.0 * lt.n_samples))


def weights_in_bases(lumitexels: LumitexelSet, labels, svbrdf: SVBRDF,
                     options: ProjectOptions | None = None, progress=None):  # fmt: skip
    """Every lumitexel's weights in its cluster's basis of ``svbrdf``, the bases held:
    the projection's NNLS (Eq. 12) with its few-sample prior (``options.few_sample_prior``,
    the cluster BRDFs ``svbrdf.cluster_brdfs``), then the cluster prior / coupling that
    ``svbrdf``'s projection chose (``svbrdf.parameters["smoothing"]``), not validated
    again.

    Parameters
    ----------
    lumitexels : LumitexelSet
    labels : (n,) int
        Each lumitexel's cluster (need not be ``svbrdf``'s: the rows are ``lumitexels``').
    svbrdf : SVBRDF
        Bases, cluster BRDFs and the recorded choice of the prior.
    options : ProjectOptions, optional
        ``s`` and ``few_sample_prior`` (default: those recorded in ``svbrdf.parameters``).

    Returns
    -------
    weights : (n, basis_size) float32
    fallback : dict
        Lumitexels projected with the fallback (few samples, rank deficient).
    """
    say = progress or (lambda msg: None)
    if options is None:
        options = ProjectOptions.resolve(None, ProjectOptions.pick(svbrdf.parameters),
                                         where="project")  # fmt: skip
    labels = np.asarray(labels, dtype=np.int64)
    if labels.shape != (lumitexels.n_lumitexels,):
        raise InputError(f"weights_in_bases: {labels.shape[0]} labels for "
                         f"{lumitexels.n_lumitexels} lumitexels")  # fmt: skip
    brdfs = svbrdf.cluster_brdfs if options.few_sample_prior else None
    w, fallback = _project_all(lumitexels, labels, svbrdf.bases, svbrdf.basis_size, options.s,
                               brdfs)  # fmt: skip
    sm = svbrdf.parameters.get("smoothing") or {}
    lam, mu = float(sm.get("smoothness", 0.0)), float(sm.get("cluster_prior", 0.0))
    if lam or mu:
        fixed = ProjectOptions.resolve(options, {
            "smoothness": smoothness_value(lam), "cluster_prior": smoothness_value(mu),
            "prior_kind": sm.get("prior_kind", "value")}, where="project")  # fmt: skip
        w = _smoothing(SetOps(lumitexels), labels, svbrdf.bases, w, fixed, say,
                       svbrdf.cluster_brdfs)["weights"]  # fmt: skip
    return np.asarray(w, dtype=np.float32), fallback


def _project_all(lt, labels, bases, basis_size, s, brdfs=None):
    """Weights of every lumitexel in its cluster's basis.  With the cluster BRDFs
    ``brdfs``, a lumitexel with fewer samples than basis BRDFs takes the basis blend
    closest to its cluster BRDF (:func:`cluster_prior_weights`) with the scale that fits
    its samples best, instead of the first basis BRDF alone (which PFA has moved)."""
    weights = np.zeros((lt.n_lumitexels, basis_size), dtype=np.float32)
    fallback = {"few_samples": 0, "rank_deficient": 0}
    for c, basis in enumerate(bases):
        idx = np.flatnonzero(labels == c)
        if idx.size == 0:
            continue
        w, _, status = project_weights(lt, basis, idx, s)
        few = idx[status == FEW_SAMPLES]
        if brdfs is not None and few.size:
            p = cluster_prior_weights(basis, brdfs[c])
            g, h, _ = normal_equations(lt, basis, few, s)
            den = np.einsum("i,kij,j->k", p, g, p)
            scale = np.where(den > 0, np.maximum(h @ p, 0.0) / np.where(den > 0, den, 1.0), 0.0)
            w[status == FEW_SAMPLES] = scale[:, None] * p[None, :]
        weights[idx, : len(basis)] = w
        fallback["few_samples"] += int(np.sum(status == FEW_SAMPLES))
        fallback["rank_deficient"] += int(np.sum(status == RANK_DEFICIENT))
    return weights, fallback


# ------------------------------------------------------------ coupled weights
def _subgraph(graph, nodes):
    """The graph restricted to ``nodes`` (sorted), renumbered 0..len(nodes)-1."""
    off, idx = graph
    n = off.size - 1
    local = np.full(n, -1, dtype=np.int64)
    local[nodes] = np.arange(nodes.size)
    counts = off[nodes + 1] - off[nodes]
    take = np.repeat(off[nodes] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    dst = local[idx[take + np.arange(counts.sum())]] if counts.sum() else np.zeros(0, np.int64)
    src_keep = dst >= 0
    src = np.repeat(np.arange(nodes.size), counts)[src_keep]
    dst = dst[src_keep]
    sub_off = np.zeros(nodes.size + 1, dtype=np.int64)
    np.cumsum(np.bincount(src, minlength=nodes.size), out=sub_off[1:])
    return sub_off, dst.astype(np.int64)


class _ClusterSystem:
    """One cluster's normal equations, start weights and neighbour graph in a set."""

    def __init__(self, lt, labels, graph, c, basis, s, start=None, scale=None):
        self.idx = np.flatnonzero(labels == c)
        self.g, self.h, _ = normal_equations(lt, basis, self.idx, s)
        self.start = project_weights(lt, basis, self.idx, s)[0] if start is None else start
        self.graph = _subgraph(graph, self.idx)
        # scale: the cluster's unit when the lumitexels here are a block of it (chunked)
        self.scale = _scale(self.g) if scale is None else float(scale)

    def solve(self, lam, mu, sweeps, prior=None, kind="value"):
        if lam <= 0.0:  # uncoupled: one regularized NNLS per lumitexel (mu 0: the start)
            return prior_weights(self.g, self.h, self.start, mu * self.scale, prior, kind)
        if kind != "value":
            raise InputError(f"cluster prior kind {kind!r} needs smoothness 0")
        return coupled_weights(self.g, self.h, self.start, self.graph, lam * self.scale,
                               mu * self.scale, prior, sweeps=sweeps)  # fmt: skip


def prior_weights(g, h, start, mu, prior=None, kind="value"):
    """Non-negative weights pulled towards the cluster prior ``p`` (uncoupled, §8 extension).

    ``kind = "value"``: minimizes ``E_L(t) + mu |t - p|^2`` (the cluster BRDF's blend with
    its own scale; :func:`coupled_weights` without neighbours); ``"shape"``: ``E_L(t) +
    mu |t - (p.t / p.p) p|^2``, the part of ``t`` off the direction of ``p``: the lumitexel
    keeps its own scale (albedo) and only its blend's shape is pulled to the cluster BRDF's.
    Each lumitexel is one exact NNLS (:func:`lumitexel.kernels.smooth.regularized_weights`);
    a singular one keeps its ``start`` weights.  ``mu = 0`` returns ``start``.
    """
    g = np.ascontiguousarray(g, dtype=np.float64)
    h = np.ascontiguousarray(h, dtype=np.float64)
    k, m = h.shape
    t0 = np.ascontiguousarray(np.array(start, dtype=np.float64).reshape(k, m))
    if mu <= 0.0:
        return t0
    p = np.eye(m)[0] if prior is None else np.asarray(prior, dtype=np.float64)
    if kind == "value":
        reg, rhs = mu * np.eye(m), mu * p
    elif kind == "shape":
        reg, rhs = mu * (np.eye(m) - np.outer(p, p) / float(p @ p)), np.zeros(m)
    else:
        raise InputError(f"cluster prior kind: 'value' or 'shape', got {kind!r}")
    out = np.empty_like(t0)
    regularized_weights(g, h, np.ascontiguousarray(reg), np.ascontiguousarray(rhs), t0, out)
    return out


def cluster_prior_weights(basis, brdf) -> np.ndarray:
    """Non-negative weights of ``basis`` that best reproduce ``brdf`` (``f u_z`` over the
    576 direction pairs of :func:`brdf_distance`): ``e_1`` while the first basis BRDF is
    the cluster BRDF, its best blend after PFA has moved the basis."""
    u, v = hemisphere_pairs(24, 0.1)
    z = np.tile([0.0, 0.0, 1.0], (u.shape[0], 1))
    cols = np.stack([predict(b.to_params(), u, v, z).ravel() for b in basis], axis=1)
    target = predict(brdf.to_params(), u, v, z).ravel()
    if np.allclose(cols[:, 0], target, rtol=1e-12, atol=0.0):
        return np.eye(len(basis))[0]
    return np.asarray(nnls(cols, target)[0], dtype=np.float64)


def _smoothing(ops, labels, bases, weights, opts, say, brdfs=None, jobs=None):
    """Coupled weights of every lumitexel (``opts.smoothness`` and ``opts.cluster_prior``
    numbers or ``"auto"``; ``smoothness`` auto chooses both on the grid, ``cluster_prior``
    auto alone chooses the prior (strength on :data:`PRIOR_AUTO_GRID`, and with smoothness
    0 its kind, ``opts.prior_kind`` auto) for the given smoothness).

    The per-lumitexel work is ``ops``' (:meth:`SetOps.prior_validation`: every
    candidate's validation error on a split; :meth:`SetOps.prior_refit`: the chosen
    candidate's weights on all samples; the same over a chunked store:
    :class:`lumitexel.scaleout.ChunkedOps`); the choice is made here
    (:func:`_choose_prior`)."""
    record = {}
    priors = [None if brdfs is None else cluster_prior_weights(b, brdfs[c])
              for c, b in enumerate(bases)]  # fmt: skip
    kinds = ("value", "shape") if opts.prior_kind == "auto" else (opts.prior_kind,)
    if opts.smoothness == "auto":
        cands = [(a, b, "value") for a in SMOOTHNESS_GRID for b in PRIOR_GRID]
    elif opts.cluster_prior == "auto":
        lam = float(opts.smoothness)
        kinds = kinds if lam == 0.0 else ("value",)
        cands = [(lam, 0.0, kinds[0])] + [(lam, b, kd) for kd in kinds
                                          for b in PRIOR_AUTO_GRID if b > 0.0]  # fmt: skip
    else:
        cands = None
    if cands is not None:
        vbases, vpriors = bases, priors
        if opts.validation_pfa and jobs is not None and not hasattr(ops, "validation_bases"):
            raise InputError("project.validation_pfa: not with --workers/--scheduler")
        if opts.validation_split != "views" and not hasattr(ops, "validation_split"):
            raise InputError(f"project.validation_split: {opts.validation_split!r} not "
                             "with --workers/--scheduler (a chunked split holds out "
                             "views)")  # fmt: skip
        try:
            if opts.validation_pfa and jobs is not None:
                # bases that have not seen the validation samples: PFA on the training split
                vbases = ops.validation_bases(jobs, opts)
                vpriors = [None if brdfs is None else cluster_prior_weights(b, brdfs[c])
                           for c, b in enumerate(vbases)]  # fmt: skip
            sse, n_val, summary = ops.prior_validation(labels, vbases, vpriors, cands, opts)
            lam, mu, kind, record = _choose_prior(cands, sse, n_val, summary)
        except InputError as exc:  # no image ids, or a single image: nothing to hold out
            lam, mu, kind = cands[0]
            record = {"validation": str(exc)}
        say(f"smoothness {lam:g}, cluster prior {mu:g} ({kind}; by validation)")
    else:
        lam, mu = float(opts.smoothness), float(opts.cluster_prior)
        kind = "value" if opts.prior_kind == "auto" else opts.prior_kind
    weights = ops.prior_refit(labels, bases, weights, lam, mu, kind, priors, opts)
    record.update({"smoothness": lam, "cluster_prior": mu, "prior_kind": kind,
                   "weights": weights})  # fmt: skip
    return record


def _NO_GRAPH(n):  # noqa: N802
    """The empty neighbour graph of ``n`` lumitexels (no coupling: the prior alone)."""
    return np.zeros(n + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)


def _choose_prior(cands, sse, n_validation, summary):
    """The candidate of ``cands`` with the lowest validation RMS ``sqrt(sse / (3 S_val))``
    (ties: the first, the weakest) and the record of every candidate's error."""
    rms = np.sqrt(np.asarray(sse, dtype=np.float64) / (3.0 * n_validation))
    best = int(np.argmin(rms))
    record = {
        "candidates": [
            {"smoothness": a, "cluster_prior": b, "prior_kind": kind, "validation_rms": float(r)}
            for (a, b, kind), r in zip(cands, rms, strict=True)
        ],  # fmt: skip
        "validation": summary,
    }
    return (*cands[best], record)


def validation_sse(tr, val, lab_tr, vin, bases, priors, cands, opts, scales=None):
    """(len(cands),) sums over held-out samples and channels of the squared errors of every
    ``(smoothness, prior, kind)`` candidate fitted on the training samples.

    ``tr``, ``val``: a split's training and held-out sets (:func:`split_samples`, or one
    block of each); ``lab_tr`` the training lumitexels' labels, ``vin`` the held-out
    lumitexels' rows in ``tr``.  Per cluster the training normal equations are computed
    once; without coupling (every smoothness 0) each candidate is one regularized NNLS
    per lumitexel, its held-out error ``t^T G_v t - 2 h_v^T t + c_v`` from the held-out
    samples' normal equations.  ``scales``: the clusters' units (:func:`cluster_scales`)
    when ``tr`` is a block of the training set, else those of ``tr``'s clusters."""
    coupled = any(a > 0.0 for a, _, _ in cands)
    graph = (neighbour_graph(tr.position, lab_tr, opts.neighbours) if coupled
             else _NO_GRAPH(tr.n_lumitexels))  # fmt: skip
    lab_val = lab_tr[vin]
    sse = np.zeros(len(cands))
    for c, basis in enumerate(bases):
        if not np.any(lab_tr == c):
            continue
        sysc = _ClusterSystem(tr, lab_tr, graph, c, basis, opts.s,
                              scale=None if scales is None else scales[c])  # fmt: skip
        vidx = np.flatnonzero(lab_val == c)
        if vidx.size == 0:
            continue
        gv, hv, cv = normal_equations(val, basis, vidx, opts.s)
        local = np.searchsorted(sysc.idx, vin[vidx])
        for j, (a, b, kind) in enumerate(cands):
            t = sysc.solve(a, b, opts.smoothing_sweeps, priors[c], kind)[local]
            e = np.einsum("ki,kij,kj->k", t, gv, t) - 2.0 * np.einsum("ki,ki->k", hv, t) + cv
            sse[j] += float(np.sum(np.maximum(e, 0.0)))
    return sse


def prior_refit(lt, labels, bases, start, lam, mu, kind, priors, opts, scales=None):
    """(n, m) weights of every lumitexel with smoothness ``lam`` and cluster prior ``mu`` of
    ``kind`` (relative strengths) on all its samples, from the projection's ``start``
    weights (float32 like them; a cluster's ``mu = lam = 0`` keeps them).  ``scales``:
    the clusters' units (:func:`cluster_scales`) when ``lt`` is a block of the set
    (``lam`` must then be 0: the coupling's graph spans blocks)."""
    labels = np.asarray(labels)
    graph = (neighbour_graph(lt.position, labels, opts.neighbours) if lam > 0.0
             else _NO_GRAPH(lt.n_lumitexels))  # fmt: skip
    weights = np.zeros_like(start)
    for c, basis in enumerate(bases):
        if not np.any(labels == c):
            continue
        own = start[labels == c, : len(basis)]
        sysc = _ClusterSystem(lt, labels, graph, c, basis, opts.s, own,
                              None if scales is None else scales[c])  # fmt: skip
        weights[sysc.idx, : len(basis)] = sysc.solve(lam, mu, opts.smoothing_sweeps, priors[c],
                                                     kind)  # fmt: skip
    return weights
