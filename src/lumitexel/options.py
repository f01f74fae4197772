"""Each stage's options, declared once.

Every parameter of a stage is one field of that stage's dataclass, with its default and,
in the field's metadata (:func:`option`), its help text, choices, bounds and command-line
spelling.  Everything else is derived from these declarations:

- the library functions (:func:`lumitexel.cluster`, :func:`lumitexel.project`,
  :func:`lumitexel.fit_normals`, :func:`lumitexel.normals.normal_fit`) take
  ``options=`` and/or the same keyword arguments, merged by :meth:`Options.resolve`;
- :class:`lumitexel.pipeline.ReconstructConfig` is composed of these dataclasses, its
  flat TOML/JSON keys are the fields' public names (:func:`public_name`);
- the command-line flags of ``cluster``, ``fit``, ``resample`` and ``reconstruct`` are
  generated from them (``lumitexel.cli``), defaults shown automatically.

A public name shared by several stages (``s``, ``seed``) is one flag / config key that
sets the field in each of them.  Fields with ``cli=False`` are library-only.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError
from .files import read_json

__all__ = [
    "AOVS",
    "STAGES",
    "BaselineOptions",
    "BatchOptions",
    "CalibrateOptions",
    "DemoOptions",
    "BakeOptions",
    "ModelOptions",
    "PhotometricOptions",
    "PhotometricReadOptions",
    "RenderOptions",
    "SynthOptions",
    "SyntheticOptions",
    "VERSION",
    "ClusterOptions",
    "HeldoutOptions",
    "RefineOptions",
    "NormalOptions",
    "Options",
    "ProjectOptions",
    "ReconstructConfig",
    "ReportOptions",
    "ResampleOptions",
    "ScaleOutOptions",
    "load_config",
    "option",
    "public_name",
]

#: Largest texture side (texels) of the resampling and the model.
MAX_TEXTURE_SIZE = 16384
#: Largest image side (pixels) and pixel count of a rendered image.
MAX_IMAGE_SIDE = 16384
MAX_PIXELS = 1 << 24
#: Largest basis per cluster: the paper uses 4-6, a cluster has 3 + (clusters - 1)
#: candidates (§8.1), and the weight textures grow with the basis.
MAX_BASIS_SIZE = 16
#: The render AOVs (:meth:`lumitexel.render.ModelRenderer.render`).
AOVS = ("normal", "cluster", "weights")

#: Version of :meth:`Options.to_json`.
VERSION = 1
#: The stages of :func:`lumitexel.pipeline.reconstruct`, in order.
STAGES = (
    "calibrate",
    "refine",
    "resample",
    "cluster",
    "project",
    "normals",
    "heldout",
    "model",
    "report",
)


def option(
    default,
    help: str,
    *,
    choices=None,
    low=None,
    high=None,
    low_open: bool = False,
    high_open: bool = False,
    name: str | None = None,
    short: str | None = None,
    aliases: tuple = (),
    metavar=None,
    cli: bool = True,
    required: bool = False,
):
    """A dataclass field with its help text and checks in the metadata.

    ``low`` / ``high`` bound the value (inclusive; ``low_open`` / ``high_open``:
    exclusive; for a tuple field, each element); float values must be finite; ``name`` is
    the public name (config key, ``--kebab-flag``) when it differs from the field's;
    ``short`` a short flag (``"-k"``), ``aliases`` other long flags (``"--camera"``),
    ``metavar`` the argument's name(s) in the help; ``cli=False`` keeps the field
    library-only; ``required``: the stage commands (``cluster``, ``fit``) require the flag.
    A ``tuple[int, int]`` field is a flag with two values.
    """
    meta = {"help": help, "choices": tuple(choices) if choices else None, "low": low,
            "high": high, "low_open": low_open, "high_open": high_open, "name": name,
            "short": short, "aliases": tuple(aliases), "metavar": metavar, "cli": cli,
            "required": required}  # fmt: skip
    return field(default=default, metadata=meta)


def public_name(f: dataclasses.Field) -> str:
    """Config key and (kebab-cased) command-line flag of a field."""
    return f.metadata.get("name") or f.name


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _type_name(tp) -> str:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    return "None" if tp is type(None) else getattr(tp, "__name__", str(tp))


_MISMATCH = object()


def _coerce(tp, v):
    """``v`` as type ``tp`` (ints accepted for floats, bools never for numbers), or
    ``_MISMATCH``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        for a in typing.get_args(tp):
            out = _coerce(a, v)
            if out is not _MISMATCH:
                return out
        return _MISMATCH
    if tp is type(None):
        return None if v is None else _MISMATCH
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if not isinstance(v, list | tuple) or len(v) != len(args):
            return _MISMATCH
        out = tuple(_coerce(a, x) for a, x in zip(args, v, strict=True))
        return _MISMATCH if any(x is _MISMATCH for x in out) else out
    if tp is bool:
        return v if isinstance(v, bool) else _MISMATCH
    if isinstance(v, bool):
        return _MISMATCH
    if tp is int:
        return int(v) if isinstance(v, numbers.Integral) else _MISMATCH
    if tp is float:
        return float(v) if isinstance(v, numbers.Real) else _MISMATCH
    return v if isinstance(v, tp) else _MISMATCH


def describe_bounds(meta) -> str:
    """The bounds in a field's metadata as text (``in [1, 16384]``, ``> 0``), for messages
    and the generated help."""
    low, high, lo, ho = meta["low"], meta["high"], meta["low_open"], meta.get("high_open")
    if low is not None and high is not None:
        return f"in {'(' if lo else '['}{low}, {high}{')' if ho else ']'}"
    if low is not None:
        return f"{'>' if lo else '>='} {low}"
    return f"{'<' if ho else '<='} {high}"


def _out_of_bounds(meta, v) -> bool:
    low, high = meta["low"], meta["high"]
    return (low is not None and (v <= low if meta["low_open"] else v < low)) or (
        high is not None and (v >= high if meta.get("high_open") else v > high)
    )


def _versioned(obj, where: str, version: int, what: str) -> dict:
    """A copy of the JSON object ``obj`` without its ``version`` (default ``version``),
    refusing anything but an object and other versions, naming ``where``."""
    if not isinstance(obj, dict):
        raise InputError(f"{where}: expected {what}, got {type(obj).__name__}")
    obj = dict(obj)
    got = obj.pop("version", version)
    if got != version:
        raise InputError(f"{where}.version: expected {version}, got {got!r}")
    return obj


class Options:
    """Base of the stage dataclasses: checks, merging, JSON."""

    #: Prefix of the error messages of directly constructed instances.
    _where = "options"

    def __post_init__(self):
        self.validate(self._where)

    @classmethod
    def fields(cls) -> tuple:
        return dataclasses.fields(cls)

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def check(cls, name: str, value, label: str):
        """``value`` of field ``name`` checked (type, choices, bounds) and coerced (an int
        for a float field becomes a float); :class:`InputError` naming ``label``."""
        f = next(f for f in dataclasses.fields(cls) if f.name == name)
        tp = _hints(cls)[name]
        v = _coerce(tp, value)
        if v is _MISMATCH:
            raise InputError(f"{label}: expected {_type_name(tp)}, got {value!r}")
        meta = f.metadata
        if v is None:
            return v
        for x in v if isinstance(v, tuple) else (v,):
            if isinstance(x, float) and not math.isfinite(x):
                raise InputError(f"{label}: must be a finite number, got {value!r}")
        if not meta:
            return v
        if meta["choices"] and v not in meta["choices"]:
            opts = [repr(c) for c in meta["choices"]]
            opts = " or ".join([", ".join(opts[:-1]), opts[-1]] if len(opts) > 1 else opts)
            raise InputError(f"{label}: {opts}, got {v!r}")
        if any(_out_of_bounds(meta, x) for x in (v if isinstance(v, tuple) else (v,))):
            each = "each value " if isinstance(v, tuple) else ""
            raise InputError(f"{label}: {each}must be {describe_bounds(meta)}, got {value!r}")
        return v

    def validate(self, where: str | None = None):
        """Check (and coerce) every field; errors name ``where.field``."""
        where = where or self._where
        for f in dataclasses.fields(self):
            setattr(self, f.name, self.check(f.name, getattr(self, f.name), f"{where}.{f.name}"))
        return self

    @classmethod
    def _build(cls, values: dict, where: str):
        obj = cls.__new__(cls)
        for f in dataclasses.fields(cls):
            setattr(obj, f.name, values[f.name] if f.name in values else f.default)
        return obj.validate(where)

    @classmethod
    def resolve(cls, options=None, overrides=None, where: str | None = None):
        """``options`` (default: the defaults) with the keyword ``overrides`` applied,
        validated.  An unknown keyword is a ``TypeError`` (as for any function)."""
        where = where or cls._where
        if options is None:
            base = {}
        elif isinstance(options, cls):
            base = {f.name: getattr(options, f.name) for f in dataclasses.fields(cls)}
        else:
            raise TypeError(f"{where}: options must be a {cls.__name__}, got "
                            f"{type(options).__name__}")  # fmt: skip
        overrides = dict(overrides or {})
        unknown = sorted(set(overrides) - set(cls.names()))
        if unknown:
            raise TypeError(f"{where}() got unexpected keyword argument(s) {unknown} "
                            f"(options: {cls.names()})")  # fmt: skip
        return cls._build({**base, **overrides}, where)

    @classmethod
    def from_public(cls, values: dict, where: str, base=None, flags: bool = False):
        """``base`` (default: the defaults) with the command-line fields whose public name
        (:func:`public_name`) is a key of ``values`` set from it; errors name
        ``where.public_name`` (with ``flags``: the command-line flag, ``--public-name``).
        Other keys of ``values`` are ignored."""
        out = {} if base is None else {f.name: getattr(base, f.name) for f in cls.fields()}
        for f in cls.fields():
            key = public_name(f)
            if f.metadata.get("cli") and key in values:
                label = f"--{key.replace('_', '-')}" if flags else f"{where}.{key}"
                out[f.name] = cls.check(f.name, values[key], label)
        return cls._build(out, where)

    @classmethod
    def public_fields(cls) -> dict:
        """Public name -> field, of the fields on the command line and in config files."""
        return {public_name(f): f for f in cls.fields() if f.metadata.get("cli")}

    @classmethod
    def pick(cls, mapping: dict) -> dict:
        """The entries of ``mapping`` that are fields of ``cls``."""
        names = set(cls.names())
        return {k: v for k, v in mapping.items() if k in names}

    def asdict(self) -> dict:
        """The fields as a plain dict (the ``parameters`` a stage records)."""
        return dataclasses.asdict(self)

    def to_json(self) -> dict:
        return {"version": VERSION, **dataclasses.asdict(self)}

    @classmethod
    def from_json(cls, obj: dict, where: str | None = None):
        """Inverse of :meth:`to_json` (missing keys take the defaults; unknown keys and
        other versions are rejected)."""
        where = where or cls._where
        obj = _versioned(obj, where, VERSION, "an object")
        unknown = sorted(set(obj) - set(cls.names()))
        if unknown:
            raise InputError(f"{where}: unknown option(s) {unknown} (known: {cls.names()})")
        return cls._build(obj, where)


# ----------------------------------------------------------------------------- stages
@dataclass
class ResampleOptions(Options):
    """Resampling the images into lumitexels (§5)."""

    _where = "resample"

    sampling: str = option("texels", "a lumitexel per atlas texel, or per best-view pixel "
                           "(§5.1)", choices=("texels", "pixels"))  # fmt: skip
    texture_size: int = option(1024, "largest texture size (texels)", low=1, high=MAX_TEXTURE_SIZE)
    max_code_saturated: bool = option(
        True, "count a pixel at the maximum code of a 16-bit PNG/TIFF image as saturated "
        "(clipped) and drop the samples that interpolate it")  # fmt: skip
    filter_size: int = option(5, "box filter (pixels) of the depth and shadow-edge tests (§5.2)",
                              low=1, cli=False)  # fmt: skip
    depth_step: float | None = option(None, "depth discontinuity threshold, scene units "
                                      "(default 2 % of the mesh size)", low=0.0, low_open=True,
                                      cli=False)  # fmt: skip
    shadow_filter: bool = option(True, "discard samples at shadow edges (§5.2)", cli=False)
    depth_filter: bool = option(True, "discard samples at depth discontinuities (§5.2)",
                                cli=False)  # fmt: skip
    saturation: float | None = option(None, "radiance at or above which a pixel counts as "
                                      "saturated (default: none)", low=0.0, low_open=True,
                                      cli=False)  # fmt: skip
    visibility_tol: float = option(1e-3, "relative depth tolerance of the visibility test",
                                   low=0.0, cli=False)  # fmt: skip
    min_samples: int = option(1, "drop lumitexels with fewer samples", low=1, cli=False)


@dataclass
class ClusterOptions(Options):
    """Split–recluster–fit clustering into materials (§7); see :func:`lumitexel.cluster`."""

    _where = "cluster"

    materials: int = option(2, "number of materials |M| (§7.4)", low=1, short="-k",
                            required=True)  # fmt: skip
    lobes: int = option(1, "Lafortune lobes per BRDF", low=1)
    seed: int = option(0, "seed of every random choice (the lumitexel subsets)", low=0)
    s: float = option(1.0, "intensity weight of Eq. 6 (s < 1 stresses colour)", low=0.0,
                      high=1.0, low_open=True)  # fmt: skip
    weighting: str = option(
        "uniform", "sample weighting of the fits: uniform (the paper's Eq. 6), relative "
        "(residual / predicted intensity: separates materials better on clean studio data, "
        "docs/fitting.md, but is 5x slower and worse on 8-bit photographs with shadows) or "
        "auto (cluster uniform, then relative where a likelihood test of the residuals "
        "prefers that noise model)",
        choices=("uniform", "relative", "auto"),
    )  # fmt: skip
    extra_clusters: int = option(0, "splits beyond --materials (§7.4, to absorb noise)", low=0)
    subset: int = option(4000, "lumitexels used while splitting (§7.1)", low=1)
    split_step: float = option(0.2, "largest relative parameter change of a split (Eq. 9)",
                               low=0.0, low_open=True, cli=False)  # fmt: skip
    split_candidates: int = option(2, "leading eigenvectors tried per split", low=1, cli=False)
    covariance: str = option("robust", "covariance of the split direction",
                             choices=("robust", "classic"), cli=False)  # fmt: skip
    max_local_iterations: int = option(20, "recluster-fit iterations after a split (§7.3)",
                                       low=0, cli=False)  # fmt: skip
    max_global_rounds: int = option(10, "global reclustering rounds (Eq. 10)", low=0,
                                    cli=False)  # fmt: skip
    epsilon: float = option(1e-3, "global reclustering stops below this fraction changed",
                            low=0.0, cli=False)  # fmt: skip
    min_cluster_size: int = option(10, "smaller clusters are dissolved, splits making one "
                                   "rejected", low=1, cli=False)  # fmt: skip
    fit_iterations: int = option(30, "LM iterations of the intermediate fits", low=1, cli=False)
    subset_samples: int = option(0, "the splitting subset holds at most about this many "
                                 "samples (0: no bound; binds on dense data)", low=0,
                                 cli=False)  # fmt: skip


@dataclass
class ProjectOptions(Options):
    """Basis BRDFs, projection and PFA (§8); see :func:`lumitexel.project`."""

    _where = "project"

    basis_size: int = option(
        4, "basis BRDFs per cluster (the paper: 4-6; a cluster has at most 3 + (clusters - 1) "
        "candidates, so fewer may be used)", low=1, high=MAX_BASIS_SIZE, name="basis",
        short="-m",
    )  # fmt: skip
    pfa: bool = option(True, "principal function analysis of the bases (§8.1)")
    s: float = option(1.0, "intensity weight of Eq. 6", low=0.0, high=1.0, low_open=True)
    variant: float = option(0.2, "relative change of rho_d and N of the two variants of f_C",
                            low=0.0, cli=False)  # fmt: skip
    neighbours: int = option(6, "nearest lumitexels examined for cluster adjacency", low=1,
                             cli=False)  # fmt: skip
    pfa_iterations: int = option(30, "LM iterations of the PFA per cluster", low=0, cli=False)
    pfa_lumitexels: int = option(20000, "PFA runs on at most this many lumitexels per "
                                 "cluster", low=1, cli=False)  # fmt: skip
    pfa_active_set: bool = option(False, "the PFA's LM holds basis parameters at a bound out "
                                  "of the step (as fit_brdf's active_set) instead of "
                                  "clamping the step", cli=False)  # fmt: skip
    pfa_step: str = option(
        "fixed", "Gauss-Newton matrix of the PFA's LM: fixed (the lumitexels' weights held, "
        "J^T J) or kaufman (variable projection, J^T J - B^T G^-1 B: reaches the fixed "
        "step's 30-iteration objective in 12-14 iterations on the DiLiGenT cat, but the "
        "held-out error is worse at 12 or 30 iterations: docs/performance.md, round 4)",
        choices=("fixed", "kaufman"), cli=False)  # fmt: skip
    pfa_samples: int = option(0, "PFA runs on lumitexels holding at most about this "
                              "many samples per cluster (0: no bound; 200000 on the DiLiGenT "
                              "cat: 286 -> 154 s, normal error 7.01 -> 7.40 deg)", low=0,
                              cli=False)  # fmt: skip
    seed: int = option(0, "seed of the PFA's lumitexel selection and of the validation "
                       "split", low=0)  # fmt: skip
    smoothness: str = option(
        "0", "coupling of each lumitexel's weights to its neighbours' in the same cluster "
        "(relative to the median trace of the normal equations): a number >= 0 (0: the "
        "paper's independent projection) or auto (chosen by held-out views)",
    )  # fmt: skip
    cluster_prior: str = option(
        "auto", "pull of the weights towards the cluster BRDF (relative as smoothness; "
        "strongest where a lumitexel has few samples): a number >= 0 (0: none, the paper) or "
        "auto (chosen by held-out views from a few strengths, cheaply: with smoothness 0 every "
        "lumitexel's solve is one NNLS; with smoothness auto both are chosen together)",
    )  # fmt: skip
    prior_kind: str = option(
        "auto", "what the cluster prior pulls: value (the weights towards the cluster BRDF's "
        "blend), shape (only the blend's shape; each lumitexel keeps its own scale: albedo "
        "drift) or auto (cluster_prior auto with smoothness 0 tries both)",
        choices=("auto", "value", "shape"), cli=False)  # fmt: skip
    lobe_bounds: str = option(
        "on", "keep the PFA bases physically plausible: on (every lobe's directional albedo "
        "<= 1, in the data's units when uncalibrated, and N no sharper than the angular "
        "sampling resolves or the cluster BRDFs' lobes), energy (the albedo bound alone) or "
        "off (docs/projection.md)", choices=("on", "energy", "off"))  # fmt: skip
    lobe_shape: str = option(
        "channel", "the PFA bases' lobe shape: channel (each channel its own lobe, the paper) "
        "or shared (one exponent N and one direction of (Cx, Cz) for the three channels, a "
        "magnitude per channel: a lobe's shape is the surface's microgeometry, its colour the "
        "Fresnel term and albedo; on DiLiGenT better on some objects and worse on others, "
        "docs/projection.md)",
        choices=("channel", "shared"))  # fmt: skip
    lobe_incidence: str = option(
        "0", "with lobe_bounds on, every PFA basis lobe's peak at normal incidence (Cz^N) at "
        "most this many times its peak towards grazing incidence (|Cx|^N): no spike that only "
        "the texels seen and lit head-on show; 0: no bound; auto: 0 or 10, whichever "
        "predicts held-out views (lights) better (10 by 5 %) under the fitted normals, "
        "chosen at the normal fit's last projection (before it: 0) and held by a robust "
        "fit's rounds (DiLiGenT ball at full resolution: held-out error 1.10 -> 0.73x "
        "Lambertian's, at every 2nd pixel 0.88 -> 1.13x; docs/projection.md)")  # fmt: skip
    validation_fraction: float = option(0.2, "share of the views (lights of a single-view "
                                        "set) held out to choose smoothness auto", low=0.0,
                                        high=1.0, low_open=True, high_open=True,
                                        cli=False)  # fmt: skip
    validation_split: str = option(
        "views", "what the cluster prior's (and smoothness auto's) validation holds out: views "
        "(whole views, lights of a single-view set, drawn with the seed) or angle (the "
        "samples whose light and view directions are furthest apart: a relighting from a "
        "new light-camera geometry: benchmarks/relighting.py held-out views 3.32 -> 2.05 %, "
        "but DiLiGenT reading's held-out lights 0.98 -> 1.60x Lambertian's, "
        "docs/projection.md; in memory only)", choices=("views", "angle"))  # fmt: skip
    smoothing_sweeps: int = option(10, "block Gauss-Seidel sweeps of the coupled solve", low=1,
                                   cli=False)  # fmt: skip
    validation_pfa: bool = option(
        False, "the cluster prior's validation fits the PFA bases again on the split's "
        "training samples (the bases fitted to all samples have seen the held-out ones, "
        "which favours a weak prior); one PFA more per projection that validates")  # fmt: skip
    few_sample_prior: bool = option(
        False, "after PFA, a lumitexel with fewer samples than basis BRDFs gets the scaled "
        "basis blend closest to its cluster BRDF instead of the first basis BRDF alone (which "
        "PFA moved); measured: quick demo held-out 62.7 -> 54.6 %, benchmarks/relighting.py "
        "3.27 -> 3.29 %, so off by default (docs/projection.md)")  # fmt: skip
    error_chain: bool = option(
        True, "compute the error chain of Table II (1-RMS: a one-BRDF fit, C-, P-, F-RMS; with "
        "PFA the projection into the initial bases is only made for P); the normal fit's "
        "re-projections skip it (their chain is the input's)",
        cli=False)  # fmt: skip

    @classmethod
    def check(cls, name: str, value, label: str):
        if name == "lobe_incidence":
            return incidence_value(value, label)
        if name not in ("smoothness", "cluster_prior"):
            return super().check(name, value, label)
        return smoothness_value(value, label)


def incidence_value(value, label: str = "lobe_incidence") -> str:
    """``value`` of ``lobe_incidence`` ("auto", 0 or a number >= 1, or its text) as the
    option's canonical text."""
    try:
        text = smoothness_value(value, label) if not isinstance(value, bool) else None
    except InputError:
        text = None
    if text is None or (text not in ("auto", "0") and float(text) < 1.0):
        raise InputError(f"{label}: 'auto', 0 (off) or a number >= 1, got {value!r}")
    return text


def smoothness_value(value, label: str = "smoothness") -> str:
    """``value`` ("auto", a number or its text) as the canonical text of the option."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    try:
        x = float(value) if not isinstance(value, bool) else math.nan
    except (TypeError, ValueError):
        x = math.nan
    if not (math.isfinite(x) and x >= 0.0):
        raise InputError(f"{label}: 'auto' or a finite number >= 0, got {value!r}")
    return repr(x) if x != 0.0 else "0"


@dataclass
class NormalOptions(Options):
    """Normal fit, cluster refit and re-projection (§9); see :func:`lumitexel.fit_normals`."""

    _where = "fit_normals"

    iterations: int = option(3, "rounds of normal fit, cluster refit and projection (the "
                             "paper: 1)", low=1, name="normal_iterations")  # fmt: skip
    s: float = option(1.0, "intensity weight of Eq. 6", low=0.0, high=1.0, low_open=True)
    weighting: str = option("uniform", "sample weighting of the normal fit: uniform (the "
                            "paper's Eq. 6) or observed (1 / observed intensity squared)",
                            choices=("uniform", "observed"), cli=False)  # fmt: skip
    refit_weighting: str = option("uniform", "sample weighting of the cluster refits",
                                  choices=("uniform", "relative"), cli=False)  # fmt: skip
    penalty: float = option(1.0, "model-selection penalty for keeping a fitted normal (1: "
                            "Akaike; 0: any improvement)", low=0.0, cli=False)  # fmt: skip
    min_samples: int = option(3, "lumitexels with fewer samples keep their normal", low=1,
                              cli=False)  # fmt: skip
    max_angle: float = option(30.0, "largest deviation of a fitted normal from the mesh "
                              "normal (degrees)", low=0.0, high=90.0, low_open=True,
                              name="max_normal_angle")  # fmt: skip
    max_iter: int = option(30, "LM iterations per lumitexel", low=1, cli=False)
    ftol: float = option(1e-5, "LM stops below this relative error decrease", low=0.0,
                         cli=False)  # fmt: skip
    xtol: float = option(1e-3, "LM stops below this normal step (radians)", low=0.0, cli=False)
    pfa: bool | None = option(None, "PFA in the re-projection (None: as the input SVBRDF)",
                              cli=False)  # fmt: skip
    starts: str | None = option(None, "photometric-stereo normals as extra start candidates",
                                choices=("rushmeier", "woodham"), cli=False)  # fmt: skip
    cluster_normals: str = option(
        "auto", "normals the materials are clustered under before the normal fit: mesh (the "
        "paper), rushmeier, or auto (cluster again under the Rushmeier et al. normals and "
        "keep that where its F-RMS is >= 25 % lower)", choices=("mesh", "rushmeier", "auto"),
    )  # fmt: skip
    recluster: bool = option(False, "after each normal fit cluster again under the fitted "
                             "normals instead of refitting the clusters with fixed labels "
                             "(the paper)")  # fmt: skip
    robust: str = option(
        "auto", "robust loss of the fit (lumitexel.robust): samples the model cannot explain "
        "(cast shadow, interreflection, the scan's missing detail) are found by iteratively "
        "reweighted fitting with a Tukey or Cauchy weight of the relative residual and left "
        "out / down-weighted; off (plain least squares: 2-3x faster), auto (cauchy, which "
        "lowered held-out error on 3 multi-view studio captures and 4 of 5 DiLiGenT objects, "
        "docs/robust-fitting.md; chunked in a --workers/--scheduler run)",
        choices=("off", "tukey", "cauchy", "auto"),
    )  # fmt: skip
    robust_rounds: int = option(3, "reweighting rounds of the robust fit (each: cluster, "
                                "project, normal fit again; 3 against 2: DiLiGenT's mean "
                                "angular error 7.65 -> 7.21 deg, the demo's held-out error "
                                "7.33 -> 6.84 %, docs/robust-fitting.md)", low=0,
                                high=10)  # fmt: skip
    robust_clustering: str = option("auto", "clustering of each robust round's kept "
                                    "samples: warm (from the previous fit's labels and "
                                    "cluster BRDFs: refit and global reclustering, no "
                                    "splitting), fresh (split-recluster-fit from scratch) or "
                                    "auto (warm on single-view photometric-stereo sets, "
                                    "fresh on multi-view captures: the held-out error of "
                                    "each, docs/robust-fitting.md)",
                                    choices=("auto", "warm", "fresh"))  # fmt: skip
    robust_iterations: int = option(0, "rounds of normal fit, cluster refit and projection "
                                    "in each robust round (0: normal_iterations)", low=0,
                                    high=20)  # fmt: skip
    auto_samples: int = option(200000, "cluster_normals auto decides on a random subset of "
                               "lumitexels with about this many samples (the same F-RMS test "
                               "on both clusterings; the full run follows only when it picks "
                               "the Rushmeier normals; 0: on all)", low=0,
                               cli=False)  # fmt: skip
    round_pfa_lumitexels: int = option(
        5000, "PFA lumitexels per cluster (at most pfa_lumitexels) in the projections whose "
        "result only feeds the next normal fit: every normal round's but the last, the "
        "cluster_normals test's under Rushmeier normals, and each robust round's first "
        "(0: pfa_lumitexels; the demo over 3 seeds: normals stage about "
        "1/3 faster, held-out error within the noise of 19000, docs/performance.md)", low=0,
        cli=False,
    )  # fmt: skip
    pfa_warm_start: bool = option(False, "the rounds' PFA starts from the previous round's "
                                  "bases (same labels) instead of the initial bases (lower "
                                  "fit error, but the demo's held-out error 22.8 -> 43.1 %)",
                                  cli=False)  # fmt: skip
    warm_pfa_iterations: int = option(30, "LM iterations of a warm-started round's PFA (a "
                                      "cold start: the projection's pfa_iterations)", low=0,
                                      cli=False)  # fmt: skip
    robust_shadows: bool = option(
        False, "single-view data: each robust round integrates the fitted normals into a "
        "height field (lumitexel.depth) and leaves out the samples whose light it blocks "
        "(cast shadow)",
    )  # fmt: skip
    normal_smoothness: str = option(
        "0", "coupling of each fitted normal's deviation from the mesh normal to its "
        "neighbours' in the same cluster (relative to the median stiffness of a lumitexel's "
        "data term): a number >= 0 (0: independent per-lumitexel fits, the paper; 0.03 "
        "lowered the normal-map error on every benchmark of docs/normals.md) or auto "
        "(chosen by held-out views)",
    )  # fmt: skip
    normal_prior: float = option(0.0, "pull of each fitted normal towards its mesh normal in "
                                 "the coupled fit (relative as normal_smoothness)",
                                 low=0.0)  # fmt: skip
    normal_neighbours: int = option(6, "nearest lumitexels (3-D position, same cluster) a "
                                    "normal is coupled to", low=1, cli=False)  # fmt: skip
    normal_sweeps: int = option(8, "block Gauss-Seidel sweeps of the coupled normal fit",
                                low=1, cli=False)  # fmt: skip
    few_sample_normals: str = option(
        "auto", "normals of the lumitexels with fewer samples than basis BRDFs (their "
        "weights are not determined): fitted with the weights held and a pull towards the "
        "mesh normal of this strength (relative as normal_smoothness), auto (the strength "
        "chosen by held-out views, or off), or off (as the rounds leave them: the mesh "
        "normal below min_samples, else the free fit; before 2026-12-24)",
    )  # fmt: skip
    tint: str = option(
        "auto", "per-lumitexel diffuse colour (lumitexel.tint), fitted after the normals "
        "with them and the weights held: a factor per channel of the blend's diffuse "
        "albedo; chroma (the colour alone, the brightness stays), diffuse (colour and "
        "brightness), auto (off, chroma or diffuse and the prior's strength chosen by "
        "held-out views, or lights of a single-view set; on psmImages it lowered the "
        "held-out error of 9 of 12 splits, the mean 1.025 -> 0.990x Lambertian's, "
        "docs/heldout.md) or off (the paper's blend)",
        choices=("auto", "off", "chroma", "diffuse"),
    )  # fmt: skip
    normal_validation_fraction: float = option(
        0.2, "share of the views (lights of a single-view set) held out to choose "
        "normal_smoothness, few_sample_normals and tint auto", low=0.0, high=1.0, low_open=True,
        high_open=True, cli=False,
    )  # fmt: skip
    normal_seed: int = option(0, "seed of the validation split of normal_smoothness auto",
                              low=0, cli=False)  # fmt: skip
    fit_lumitexels: int = option(
        250000, "a set in memory with more than twice this many lumitexels runs the fit's "
        "rounds (normal fits, cluster refits, projections, the robust rounds) on a seeded "
        "draw of this many, "
        "then gives every lumitexel its cluster, weights and normal under the draw's bases "
        "in one pass (0: every round on every lumitexel, as a chunked --workers run and "
        "--robust-shadows do; lumitexel.robust, docs/performance.md)",
        low=0,
    )  # fmt: skip
    fit_samples: int = option(
        0, "the same draw for a set with more than twice this many samples (dense "
        "photometric data): the rounds on the lumitexels that hold about this many (the "
        "smaller draw where both bounds hold; 0: no bound by samples, the default). "
        "1700000 on the DiLiGenT cat (45200 pixels, 4.1 M samples): fit 139 -> 114 s, "
        "normals 5.51 -> 4.95 deg, but held-out relighting 0.699 -> 0.715 x Lambertian "
        "(mean of 3 seeds); pot1 138 -> 104 s, 6.21 -> 5.86 deg, 0.892 -> 0.890 x "
        "(docs/performance.md)",
        low=0,
    )  # fmt: skip
    final_pass: bool = option(
        False, "after the rounds, every lumitexel's cluster, weights and normal once more "
        "under the final bases: the plain normal fit from the input normals, then the "
        "robust rounds' normal fits (as a fit_lumitexels draw always does; the demo, seeds "
        "0-2: held-out RMS 6.84 -> 6.61 %, MAE 3.41 -> 3.26 %, normal map 1.238 -> 1.232 deg; "
        "but the studio bust 9.07 -> 9.73 % and the DiLiGenT ball 1.79 -> 1.88 deg; not "
        "with --workers; docs/performance.md)",
    )  # fmt: skip

    @classmethod
    def check(cls, name: str, value, label: str):
        if name == "few_sample_normals":
            if isinstance(value, str) and value.strip().lower() == "off":
                return "off"
            try:
                text = smoothness_value(value, label)
            except InputError:
                text = "0"
            if text == "0":
                raise InputError(f"{label}: 'auto', 'off' or a number > 0, got {value!r}")
            return text
        if name != "normal_smoothness":
            return super().check(name, value, label)
        return smoothness_value(value, label)


@dataclass
class ReportOptions(Options):
    """The report (§11)."""

    _where = "report"

    views: int = option(3, "input views compared with re-renderings in the report", low=0,
                        name="report_views")  # fmt: skip
    embed_viewer: bool = option(False, "also write the viewer's static bundle to "
                                "report/viewer/ and embed it in report.html (the page always "
                                "names the lumitexel view command)")  # fmt: skip


@dataclass
class RefineOptions(Options):
    """Geometry refinement of a multi-view capture's mesh (:mod:`lumitexel.refine`,
    docs/refine.md): a first fit's normal map integrated into a subdivided, displaced
    mesh, on which the capture is resampled and fitted again."""

    _where = "refine"

    rounds: int = option(1, "rounds of geometry refinement: each fits normals on the current "
                         "mesh and displaces a subdivided copy of it to them where their "
                         "deviation from it is coherent relief, not noise (0: the scan mesh "
                         "as given; 1 halved the demo's held-out error and lowered the "
                         "studio bust's at about 1.35x the time, docs/refine.md; texel "
                         "sampling in one process only)", low=0, high=4,
                         name="refine_rounds")  # fmt: skip
    subdivisions: int = option(-1, "midpoint subdivisions of the mesh before it is displaced "
                               "(-1: until its edges are at most four texels long)", low=-1,
                               high=6, name="refine_subdivisions")  # fmt: skip
    wavelength: float = option(1.0, "relief longer than this (times the mesh's bounding-box "
                               "diagonal) stays with the scan, shorter relief follows the "
                               "normals", low=0.0, low_open=True, high=100.0,
                               name="refine_wavelength")  # fmt: skip
    min_samples: int = option(3, "lumitexels with fewer samples give the displacement no "
                              "target normal", low=1, name="refine_min_samples")  # fmt: skip
    first_fit: str = option("plain", "the fit of each refinement round: the run's own "
                            "options (full), or without the robust rounds and the "
                            "few-sample normals (plain; with them the studio bust's "
                            "held-out error rose 9.8 -> 10.5 %, docs/normals.md); the fit "
                            "on the refined mesh always takes the run's options",
                            choices=("full", "plain"), name="refine_fit")  # fmt: skip


@dataclass
class HeldoutOptions(Options):
    """The held-out error per stage (:func:`lumitexel.heldout.heldout_chain`)."""

    _where = "heldout"

    enabled: bool = option(True, "measure every stage on held-out views (lights of single-view "
                           "data): a second fit without them, in the report beside the error "
                           "chain", name="heldout")  # fmt: skip
    fraction: float = option(0.2, "share of the views (lights) held out of that fit",
                             low=0.0, high=1.0, low_open=True, high_open=True,
                             name="heldout_fraction")  # fmt: skip
    seed: int = option(0, "seed of the held-out split", low=0)
    select: bool = option(True, "build the model from the stage (cluster BRDFs, projection, "
                          "normals) whose fit predicts the held-out views best, instead of "
                          "from the last stage", name="select_by_heldout")  # fmt: skip


# ------------------------------------------------------------ the other commands
_XYZ = ("X", "Y", "Z")
_RES = f"at most {MAX_IMAGE_SIDE} per side and {MAX_PIXELS} pixels"


def _check_pixels(resolution, where: str) -> None:
    w, h = resolution
    if w * h > MAX_PIXELS:
        raise InputError(f"{where}: {w} x {h} = {w * h} pixels is more than {MAX_PIXELS} "
                         f"(e.g. 4096 x 4096)")  # fmt: skip


@dataclass
class RenderOptions(Options):
    """``lumitexel render``: a model for the views of a capture, or one camera (§10)."""

    _where = "render"

    aov: str | None = option(None, "comma-separated AOVs: " + ",".join(AOVS))
    spp: int = option(1, "samples per pixel (n x n grid, n = round(sqrt(spp)))", low=1,
                      high=1024)  # fmt: skip
    points: bool = option(False, "point-based rendering of texels")
    mipmap: bool = option(True, "mip-mapped texture lookup (--no-mipmap: always level 0)")
    png: bool = option(False, "also write tone-mapped sRGB PNGs")
    exposure: float | None = option(None, "PNG exposure (default: p99 -> 0.9)", low=0.0,
                                    low_open=True)  # fmt: skip
    eye: tuple[float, float, float] | None = option(
        None, "quick form: camera position", aliases=("--camera",), metavar=_XYZ
    )
    target: tuple[float, float, float] | None = option(
        None, "quick form: look-at point (default: the mesh's centre)", metavar=_XYZ
    )
    light: tuple[float, float, float] | None = option(None, "quick form: light position",
                                                      metavar=_XYZ)  # fmt: skip
    intensity: float = option(10.0, "quick form: light intensity", low=0.0, low_open=True)
    resolution: tuple[int, int] = option(
        (512, 512), f"quick form: image size ({_RES})", low=1, high=MAX_IMAGE_SIDE,
        metavar=("W", "H"),
    )  # fmt: skip
    fov: float = option(40.0, "quick form: horizontal field of view (degrees)", low=0.0,
                        high=180.0, low_open=True, high_open=True)  # fmt: skip

    def validate(self, where: str | None = None):
        where = where or self._where
        super().validate(where)
        _check_pixels(self.resolution, f"{where}: --resolution")
        for a in self.aovs():
            if a not in AOVS:
                raise InputError(f"{where}: --aov: unknown AOV {a!r} (known: {', '.join(AOVS)})")
        if self.eye is not None and self.target is not None and self.eye == self.target:
            raise InputError(f"{where}: --eye and --target are the same point {self.eye}")
        return self

    def aovs(self) -> list[str]:
        return [a for a in (self.aov.split(",") if self.aov else []) if a]


#: Largest standard deviation (lumitexel spacings) of the model's normal filter.
MAX_NORMAL_FILTER = 3.0


@dataclass
class BakeOptions(Options):
    """The model stage of ``lumitexel reconstruct``: baking the fit into textures (§10)."""

    _where = "model"

    normal_filter: str = option(
        "auto", "Gaussian filter of the normal map's detail over the surface "
        "(lumitexel.geometry.filter_normals): its standard deviation in lumitexel spacings "
        "(texels, or pixels of single-view data; 0: each texel its own fitted normal, "
        "before 2026-12-24), or auto (chosen by held-out views among 0, 0.5, 1 and 1.5: "
        "each texel's normal is fitted from its own few samples, and their scatter shows "
        "as speckle in re-rendered highlights; docs/normals.md)",
    )  # fmt: skip

    @classmethod
    def check(cls, name: str, value, label: str):
        if name != "normal_filter":
            return super().check(name, value, label)
        value = smoothness_value(value, label)
        if value != "auto" and float(value) > MAX_NORMAL_FILTER:
            raise InputError(f"{label}: at most {MAX_NORMAL_FILTER:g}, got {value}")
        return value


@dataclass
class ModelOptions(BakeOptions):
    """``lumitexel model``: baking a fit into textures (§10)."""

    _where = "model"

    texture_size: int | None = option(None, "texture size (default: the resampling's; 1024 "
                                      "with --mesh)", low=1, high=MAX_TEXTURE_SIZE)  # fmt: skip


@dataclass
class BaselineOptions(Options):
    """``lumitexel normals-baseline``: Lambertian photometric stereo (§3.4)."""

    _where = "normals-baseline"

    method: str = option("woodham", "photometric stereo", choices=("woodham", "rushmeier"))
    discard: float = option(0.25, "rushmeier: brightest fraction of the samples discarded",
                            low=0.0, high=1.0, high_open=True)  # fmt: skip


@dataclass
class PhotometricReadOptions(Options):
    """How a photometric-stereo data set becomes lumitexels (``lumitexel resample`` and
    ``lumitexel reconstruct`` of a psmImages index or a DiLiGenT-layout folder)."""

    _where = "photometric"

    min_samples: int = option(3, "photometric stereo: drop pixels with fewer samples", low=1)
    min_code: float = option(0.0, "photometric stereo: drop samples darker than this many "
                             "codes of the images' bit depth (coarse 8-bit dark samples, "
                             "mostly shadow; 0 keeps all)", low=0.0)  # fmt: skip
    quantization: str = option("auto", "photometric stereo: how the integer codes were made "
                               "(round: a camera's rounding, c / (2^b - 1); floor: truncated "
                               "from a deeper original, (c + 1/2) / 2^b; auto: floor for "
                               "8-bit images in a DiLiGenT folder, whose originals are "
                               "16-bit, round otherwise)",
                               choices=("auto", "round", "floor"))  # fmt: skip


@dataclass
class PhotometricOptions(PhotometricReadOptions):
    """``lumitexel resample`` of a photometric-stereo data set."""

    _where = "resample"

    normals: str = option(
        "woodham",
        "photometric stereo: initial normals (baseline or facing the camera)",
        choices=("woodham", "rushmeier", "flat"),
    )


@dataclass
class CalibrateOptions(Options):
    """``lumitexel calibrate``: raw capture -> calibrated capture (§4)."""

    _where = "calibrate"

    response: str = option("debevec", "camera response recovery for 8-bit brackets: "
                           "Debevec & Malik's least squares (ours, float64), OpenCV's "
                           "Robertson, or OpenCV's Debevec (the same system by a float32 "
                           "SVD, ~20x slower)",
                           choices=("debevec", "robertson", "opencv-debevec"))  # fmt: skip
    dark_scaling: str = option("none", "scale dark frames by minimum entropy (Goesele et al. "
                               "2001)", choices=("none", "entropy"))  # fmt: skip


@dataclass
class DemoOptions(Options):
    """``lumitexel demo``."""

    _where = "demo"

    quick: bool = option(False, "a smaller capture (under a minute)")
    seed: int = option(0, "seed of the capture and the reconstruction", low=0)
    flash: bool = option(False, "a flash on the camera (calibrated capture, light at each "
                         "camera: the setup of Nam et al. 2018) instead of the raw lab "
                         "with lamps beside the cameras")  # fmt: skip
    heldout: bool = option(False, "also measure every stage on views a second fit leaves out "
                           "(doubles the fit time; the demo's true held-out views are "
                           "compared in any case)")  # fmt: skip
    refine_rounds: int = option(1, "rounds of geometry refinement (reconstruct's "
                                "--refine-rounds: the normal map integrated into the mesh "
                                "before the final fit; 1 about halves the held-out error at "
                                "about 1.35x the time; 0: the scan as given)", low=0,
                                high=4)  # fmt: skip


@dataclass
class SynthOptions(Options):
    """``lumitexel synth``: a virtual-studio capture with ground truth."""

    _where = "synth"

    views: int = option(16, "views of the capture", low=1, high=1000)
    resolution: tuple[int, int] = option((256, 192), f"image size ({_RES})", low=1,
                                         high=MAX_IMAGE_SIDE, metavar=("W", "H"))  # fmt: skip
    materials: int = option(2, "materials (azimuthal sectors)", low=1, high=64)
    ggx: bool = option(False, "material 2 is a GGX BRDF (model mismatch)")
    drift: float = option(0.0, "within-material variation (e.g. 0.2)", low=0.0, high=1.0)
    transition: float = option(0.0, "smooth material borders, width in sectors (e.g. 0.15)",
                               low=0.0, high=1.0)  # fmt: skip
    dust: float = option(0.0, "dust / imperfection patches (e.g. 0.5)", low=0.0, high=1.0)
    noise: float = option(0.02, "multiplicative noise bound", low=0.0, high=1.0, high_open=True)
    heldout: int = option(4, "held-out views in truth/heldout.json", low=0, high=1000)
    lights: str = option("varied", "light offsets from the cameras, or a flash on each camera",
                         choices=("varied", "fixed", "flash"))  # fmt: skip
    flash_offset: tuple[float, float, float] = option(
        (0.0, 0.0, 0.0), "with --lights flash: the flash in the camera frame (metres; 0: "
        "co-located)", metavar=("X", "Y", "Z"))  # fmt: skip
    raw: bool = option(False, "raw acquisition: brackets, dark frames, spheres, silhouettes, "
                       "checkerboards, gray card (run `lumitexel calibrate`)")  # fmt: skip
    poses: bool = option(True, "with --raw: world_to_camera in the capture (--no-poses: "
                         "register from silhouettes)")  # fmt: skip
    seed: int = option(0, "seed of the capture", low=0)

    def validate(self, where: str | None = None):
        where = where or self._where
        super().validate(where)
        _check_pixels(self.resolution, f"{where}: --resolution")
        return self


@dataclass
class SyntheticOptions(Options):
    """``lumitexel synthetic``: the paper's five-material set (§11)."""

    _where = "synthetic"

    seed: int = option(0, "seed of the set", low=0)
    noise: float = option(0.05, "multiplicative noise bound", low=0.0, high=1.0, high_open=True)
    lumitexels: int = option(4200, "lumitexels in the set", low=5, high=10_000_000)


# ------------------------------------------------------------ the whole pipeline
CONFIG_VERSION = 1


#: The stages' option classes, by attribute of :class:`ReconstructConfig`.
STAGE_OPTIONS = {
    "resample": ResampleOptions,
    "photometric": PhotometricReadOptions,
    "cluster": ClusterOptions,
    "project": ProjectOptions,
    "normal_fit": NormalOptions,
    "refine": RefineOptions,
    "heldout_chain": HeldoutOptions,
    "model": BakeOptions,
    "report": ReportOptions,
}


@dataclass(init=False)
class ReconstructConfig(Options):
    """Options of every stage: one :mod:`lumitexel.options` dataclass per stage, and
    whether normals are fitted.

    Constructed, and read from / written to TOML/JSON (``config.json``, version 1), by
    the stages' *public* names (:meth:`keys`, the command-line flags of ``lumitexel
    reconstruct``): ``materials``, ``lobes``, ``basis``, ``s``, ``subset``, ``weighting``,
    ``pfa``, ``normals``, ``normal_iterations``, ``max_normal_angle``,
    ``cluster_normals``, ``recluster``, ``sampling``, ``texture_size``, ``seed``,
    ``report_views``, ``embed_viewer``; for a photometric-stereo data set
    ``quantization``, ``min_code`` and ``min_samples`` (:class:`PhotometricReadOptions`,
    which a multi-view capture does not use, as a photometric set does not use
    ``resample``'s).  A name shared by stages (``s``, ``seed``) sets
    each of them; the names read as attributes too (``config.basis`` is
    ``config.project.basis_size``).
    Stage objects may be given whole (``ReconstructConfig(cluster=ClusterOptions(...))``)
    for the library-only fields.
    """

    resample: ResampleOptions = field(default_factory=ResampleOptions)
    photometric: PhotometricReadOptions = field(default_factory=PhotometricReadOptions)
    cluster: ClusterOptions = field(default_factory=ClusterOptions)
    project: ProjectOptions = field(default_factory=ProjectOptions)
    normal_fit: NormalOptions = field(default_factory=NormalOptions)
    refine: RefineOptions = field(default_factory=RefineOptions)
    heldout_chain: HeldoutOptions = field(default_factory=HeldoutOptions)
    model: BakeOptions = field(default_factory=BakeOptions)
    report: ReportOptions = field(default_factory=ReportOptions)
    normals: bool = option(True, "fit a normal map (§9)")

    _where = "config"

    def __init__(self, **options):
        self._assign(options, "config")

    @classmethod
    def keys(cls) -> dict:
        """Public name -> ``[(stage attribute or None, field name), ...]``."""
        keys = {}
        for attr, ocls in STAGE_OPTIONS.items():
            for key, f in ocls.public_fields().items():
                keys.setdefault(key, []).append((attr, f.name))
        for key, f in cls.public_fields().items():
            keys.setdefault(key, []).append((None, f.name))
        return keys

    def _assign(self, values: dict, where: str):
        values = dict(values)
        stages = {attr: values.pop(attr, None) for attr in STAGE_OPTIONS}
        keys = self.keys()
        unknown = sorted(set(values) - set(keys))
        if unknown:
            raise InputError(f"{where}: unknown option(s) {unknown} (known: {sorted(keys)})")
        for attr, ocls in STAGE_OPTIONS.items():
            base = stages[attr]
            if base is not None and not isinstance(base, ocls):
                raise InputError(f"{where}.{attr}: expected {ocls.__name__}, got {base!r}")
            setattr(self, attr, ocls.from_public(values, where, base))
        self.normals = values.get("normals", type(self).__dataclass_fields__["normals"].default)
        self.validate(where)

    def __getattr__(self, name):
        targets = type(self).keys().get(name)
        if not targets or targets[0][0] is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        attr, fname = targets[0]
        return getattr(object.__getattribute__(self, attr), fname)

    def validate(self, where: str | None = None):
        """Check every stage's options and the flag; errors name ``where.key``."""
        where = where or self._where
        for key, targets in self.keys().items():
            for attr, fname in targets:
                owner = self if attr is None else getattr(self, attr)
                setattr(owner, fname, owner.check(fname, getattr(owner, fname), f"{where}.{key}"))
        for attr in STAGE_OPTIONS:
            getattr(self, attr).validate(f"{where}.{attr}")
        return self

    def to_json(self) -> dict:
        """``{"version": 1, key: value, ...}`` by public name."""
        out = {"version": CONFIG_VERSION}
        for key, [(attr, fname), *_] in self.keys().items():
            out[key] = getattr(self if attr is None else getattr(self, attr), fname)
        return out

    @classmethod
    def from_json(cls, obj: dict, where: str = "config") -> ReconstructConfig:
        obj = _versioned(obj, where, CONFIG_VERSION, "a table of options")
        cfg = cls.__new__(cls)
        cfg._assign(obj, where)
        return cfg


def load_config(path) -> dict:
    """Options from a TOML (``.toml``) or JSON file, as a dict (validated when merged)."""
    path = Path(path)
    if path.suffix == ".toml":
        try:
            with open(path, "rb") as fh:
                return tomllib.load(fh)
        except FileNotFoundError:
            raise InputError(f"{path}: not found") from None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise InputError(f"{path}: not valid TOML ({exc})") from None
    return read_json(path)


# ------------------------------------------------------------------- import (issue 19)
IMPORT_FORMATS = ("colmap", "metashape", "nerfstudio")
LIGHT_SETUPS = ("flash", "fixed", "table")


def _triple(value, label: str) -> tuple:
    if (not isinstance(value, tuple | list) or len(value) != 3
            or not all(isinstance(x, numbers.Real) and not isinstance(x, bool) for x in value)
            or not all(abs(x) < float("inf") for x in value)):  # fmt: skip
        raise InputError(f"{label}: expected three finite numbers X Y Z, got {value!r}")
    return tuple(float(x) for x in value)


@dataclass
class ImportOptions(Options):
    """``lumitexel import``: a registration from another tool -> ``capture.json``
    (:func:`lumitexel.importers.import_capture`)."""

    _where = "import"

    scale: float = option(1.0, "registration units -> metres (the cameras, the mesh and the "
                          "light positions of the registration are multiplied by it)", low=0.0,
                          low_open=True)  # fmt: skip
    intensity: float = option(1.0, "radiant intensity of the light in every channel (the "
                              "format needs one; uncalibrated: reflectances are relative)",
                              low=0.0, low_open=True)  # fmt: skip
    image_ext: str = option("", "replace the registered images' extension by this one (e.g. "
                            ".exr: registered JPEGs, linear EXRs with the same names)")  # fmt: skip
    far_ratio: float = option(20.0, "warn when the median camera distance from the mesh "
                              "centre exceeds this many mesh radii", low=1.0)  # fmt: skip
    light: str = option("flash", "light setup: a flash fixed to the camera, one fixed lamp, "
                        "or a per-view table", choices=LIGHT_SETUPS, cli=False)  # fmt: skip
    flash_offset: tuple = option((0.0, 0.0, 0.0), "flash position in the camera frame "
                                 "(metres; 0: co-located)", cli=False)  # fmt: skip
    light_position: tuple | None = option(None, "the fixed lamp, in the registration's frame "
                                          "and units", cli=False)  # fmt: skip
    lights: str = option("", "per-view light table (CSV: view, x, y, z[, intensity | r, g, "
                         "b]; registration frame and units)", cli=False)  # fmt: skip
    response: str = option("", "the response of 8-bit images: srgb (inverse sRGB transfer) or "
                           "a response file (calibration.json of `lumitexel calibrate`); "
                           "8-bit images are refused without one")  # fmt: skip
    white_balance: tuple[float, float, float] | None = option(
        None, "camera raw white-balance multipliers (default: each file's as-shot)",
        low=0.0, low_open=True, metavar=("R", "G", "B"))  # fmt: skip

    def validate(self, where: str | None = None):
        super().validate(where)
        where = where or self._where
        self.flash_offset = _triple(self.flash_offset, f"{where}.flash_offset")
        if self.light_position is not None:
            self.light_position = _triple(self.light_position, f"{where}.light_position")
        if self.light == "fixed" and self.light_position is None:
            raise InputError(f"{where}.light: 'fixed' needs the lamp position X Y Z")
        if self.light == "table" and not self.lights:
            raise InputError(f"{where}.light: 'table' needs a lights CSV file")
        if self.image_ext and not self.image_ext.startswith("."):
            self.image_ext = "." + self.image_ext
        return self


# ------------------------------------------------------------------ lumitexel view
@dataclass
class ViewOptions(Options):
    """``lumitexel view``: the WebGL2 relighting viewer of a model (docs/viewer.md)."""

    _where = "view"

    port: int | None = option(None, "port on 127.0.0.1 (default: a free one)", low=1,
                              high=65535)  # fmt: skip
    export: str | None = option(None, "write a static bundle (HTML + JS + data, opens from "
                                "disk or any web server) to this directory instead of "
                                "serving", metavar="DIR")  # fmt: skip
    capture: str | None = option(None, "capture.json whose input photographs the page shows "
                                 "beside the model from their cameras and lights (default: "
                                 "the capture the model records, where it exists)",
                                 metavar="CAPTURE")  # fmt: skip
    photos: bool = option(True, "put the capture's photographs into the page (--no-photos: "
                          "the model only)")  # fmt: skip
    photo_size: int = option(512, "longer side of the photographs in the page at most (each "
                             "downscaled by an integer factor)", low=16, high=8192)  # fmt: skip


# -------------------------------------------------------------------- batch (issue 21)
def _workers_or_scheduler(opts, where: str) -> None:
    """Local workers or a scheduler address (Dask), not both."""
    if opts.scheduler and opts.workers:
        raise InputError(f"{where}: give either a scheduler address or a number of local "
                         "workers, not both")  # fmt: skip


@dataclass
class BatchOptions(Options):
    """``lumitexel batch``: where the reconstructions of a collection run
    (:func:`lumitexel.batch.run_batch`); the reconstruction itself takes a
    :class:`ReconstructConfig`."""

    _where = "batch"

    workers: int = option(0, "local Dask worker processes, one thread each (0: one per CPU "
                          "core, at most one per capture to run)", low=0)  # fmt: skip
    scheduler: str = option("", "address of a running Dask scheduler (tcp://HOST:8786) "
                            "instead of local workers; its workers must reach the captures "
                            "and OUT_DIR at the same paths", metavar="ADDRESS")  # fmt: skip

    def validate(self, where: str | None = None):
        super().validate(where)
        _workers_or_scheduler(self, where or self._where)
        return self


@dataclass
class ScaleOutOptions(Options):
    """``lumitexel reconstruct`` on Dask workers (:mod:`lumitexel.scaleout`,
    docs/scale-out.md): the lumitexels in a chunked Zarr store, projection and normal
    fitting per block of lumitexels as tasks.  Neither ``workers`` nor ``scheduler``:
    the single-process run, unchanged."""

    _where = "scale-out"

    workers: int = option(0, "run the stages on this many local Dask worker processes, one "
                          "thread each, over a chunked lumitexel store (0: in this process, "
                          "the default)", low=0)  # fmt: skip
    scheduler: str = option("", "address of a running Dask scheduler (tcp://HOST:8786) whose "
                            "workers run the stages; they must reach the capture and the work "
                            "directory at the same paths", metavar="ADDRESS")  # fmt: skip
    memory_budget: float | None = option(
        None, "MiB of lumitexel data one task may hold: sets the lumitexels per block task, "
        "and a cluster refit larger than it runs chunk by chunk (default: 1 GiB blocks); "
        "with --workers also Dask's memory limit of each worker (the budget + 768 MiB)",
        low=0.0, low_open=True, metavar="MIB")  # fmt: skip
    block: int | None = option(None, "lumitexels per block task (default: from the memory "
                               "budget)", low=1)  # fmt: skip

    @property
    def active(self) -> bool:
        return bool(self.workers or self.scheduler)

    def validate(self, where: str | None = None):
        super().validate(where)
        _workers_or_scheduler(self, where or self._where)
        return self


# ---------------------------------------------------------------- lumitexel export
@dataclass
class ExportOptions(Options):
    """``lumitexel export``: glTF 2.0 binary (docs/model-format.md)."""

    _where = "export"

    approximation: str = option(
        "fit", "metallic-roughness approximation of the Lafortune bases: fit (robust least "
        "squares to glTF's BRDF as three.js renders it, with KHR_materials_specular; per "
        "basis the closed form where that is closer) or closed-form (Phong -> Beckmann "
        "roughness, core material only); in three.js 28.9 vs 38.7 % mean error over a "
        "2-material test object, better on each material (docs/model-format.md)",
        choices=("closed-form", "fit"))  # fmt: skip
