"""Command-line interface (thin: parsing, progress and error reporting only)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from ._version import __version__
from .errors import InputError


@contextmanager
def _progress(quiet: bool, verbose: bool = True, bar: bool = False):
    """Yield a ``say(msg)`` callback: on a terminal a live status line (with ``bar``, a
    progress bar over the stages of the pipeline's :func:`~lumitexel.pipeline.plan`,
    advanced by its ``done`` / ``skipped`` events), otherwise plain lines on stderr.
    Without ``verbose`` only the stages' one-line summaries are kept as lines."""

    def kind(msg):
        return getattr(msg, "kind", "message")

    def keep(msg):
        return verbose or kind(msg) in ("done", "skipped", "finished")

    if quiet:
        yield lambda msg: None
        return
    if sys.stderr.isatty():
        from rich.console import Console

        console = Console(stderr=True)
        if bar:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            cols = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}"
                    "/{task.fields[planned]} stages"), TimeElapsedColumn())  # fmt: skip
            with Progress(*cols, console=console, transient=True) as progress:
                task = progress.add_task("starting", total=None, planned="?")

                def say(msg):
                    total = getattr(msg, "total", 0)
                    if total:
                        progress.update(task, total=total, planned=total)
                    progress.update(task, description=msg[:60])
                    if kind(msg) in ("done", "skipped"):
                        progress.advance(task)
                    if keep(msg):
                        console.log(msg)

                yield say
            return
        with console.status("starting") as status:

            def say(msg):
                status.update(msg)
                if keep(msg):
                    console.log(msg)

            yield say
    else:

        def say(msg):
            if keep(msg):
                print(msg, file=sys.stderr, flush=True)

        yield say


# ------------------------------------------------------- options from the dataclasses
def _option_fields(*classes) -> dict:
    """Public name -> (field, class) of the command-line fields of ``classes``; a name
    several classes share (``s``, ``seed``) is one flag, described by the first."""
    out = {}
    for cls in classes:
        for name, f in cls.public_fields().items():
            out.setdefault(name, (f, cls))
    return out


def _show(value) -> str:
    if isinstance(value, tuple):
        return " ".join(str(v) for v in value)
    return ("yes" if value else "no") if isinstance(value, bool) else str(value)


def _cli_type(tp):
    """``T`` of an optional ``T | None`` field type, else ``tp``."""
    import types
    import typing

    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def _add_options(parser, *classes, require: bool = True) -> None:
    """One flag per public option of ``classes`` (:mod:`lumitexel.options`): ``--kebab-name``
    (and the short alias), the field's type and choices, bools as ``--x / --no-x``, the
    default in the help; a tuple field takes as many values.  The parsed value is None
    where the flag is not given, so that the dataclass (or a config file) supplies it; the
    values are checked (bounds, finiteness) by the dataclass (:func:`_options`, run by
    :func:`main` before the command)."""
    import typing

    from .options import describe_bounds

    for name, (f, cls) in _option_fields(*classes).items():
        meta = f.metadata
        tp = _cli_type(typing.get_type_hints(cls)[f.name])
        flags = [f"--{name.replace('_', '-')}", *meta.get("aliases", ()),
                 *([meta["short"]] if meta["short"] else [])]  # fmt: skip
        need = require and meta["required"]
        note = None if f.default is None else f"default: {_show(f.default)}"
        if meta["required"]:
            note = "required" if require else "required, here or in --config"
        if meta["low"] is not None or meta["high"] is not None:
            note = ", ".join(x for x in (note, describe_bounds(meta)) if x)
        text = f"{meta['help']} ({note})" if note else meta["help"]
        kw = {"dest": name, "default": None, "help": text.replace("%", "%%")}
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(tp) is tuple:
            kw["type"], kw["nargs"] = typing.get_args(tp)[0], len(typing.get_args(tp))
        else:
            kw["type"] = tp
            if meta["choices"]:
                kw["choices"] = meta["choices"]
        if meta.get("metavar"):
            kw["metavar"] = meta["metavar"]
        parser.add_argument(*flags, required=need, **kw)
    if require:
        known = parser.get_default("_option_classes") or ()
        parser.set_defaults(_option_classes=(*known, *classes))


def _given(args, *classes) -> dict:
    """The options of ``classes`` given on the command line, by public name."""
    return {n: getattr(args, n) for n in _option_fields(*classes)
            if getattr(args, n, None) is not None}  # fmt: skip


def _options(args, cls):
    """The ``cls`` options of a command: the flags given, defaults otherwise; errors name
    the flag."""
    return cls.from_public(_given(args, cls), cls._where, flags=True)


def _cluster(lt, args, say):
    """Run the clustering with the options of the ``cluster`` command."""
    from .clustering import cluster
    from .options import ClusterOptions

    return cluster(lt, options=_options(args, ClusterOptions), progress=say)


def _cmd_cluster(args) -> int:
    from .lumitexels import LumitexelSet

    lt = LumitexelSet.load(args.lumitexels)
    t0 = time.perf_counter()
    with _progress(args.quiet) as say:
        say(f"loaded {lt!r}")
        result = _cluster(lt, args, say)
    out = result.save(args.output)
    if not args.quiet:
        print(
            f"{result.n_clusters} clusters from {lt.n_lumitexels} lumitexels in "
            f"{time.perf_counter() - t0:.1f} s -> {out / 'clusters.json'}, {out / 'labels.npy'}"
        )
    return 0


def _fit_options(args) -> tuple:
    """``(ClusterOptions, ProjectOptions, NormalOptions)`` of ``lumitexel fit``."""
    from .options import ClusterOptions, NormalOptions, ProjectOptions

    return tuple(_options(args, cls) for cls in (ClusterOptions, ProjectOptions, NormalOptions))


def _cmd_fit(args) -> int:
    from .clustering import cluster
    from .lumitexels import LumitexelSet
    from .projection import project

    co, po, no = _fit_options(args)
    lt = LumitexelSet.load(args.lumitexels)
    t0 = time.perf_counter()
    with _progress(args.quiet) as say:
        say(f"loaded {lt!r}")
        clusters = cluster(lt, options=co, progress=say)
        svbrdf = project(lt, clusters, options=po, progress=say)
        if args.normals:
            from .robust import fit_normals_robust  # robust "off": fit_normals

            svbrdf, _ = fit_normals_robust(lt, svbrdf, no, clustering=clusters.parameters,
                                           progress=say)  # fmt: skip
    svbrdf.parameters["clustering"] = clusters.parameters
    out = svbrdf.save(args.output)
    if not args.quiet:
        chain = ", ".join(f"{k}-RMS {v:.5f}" for k, v in svbrdf.rms.items())
        used = max(len(b) for b in svbrdf.bases)
        basis = f"basis {used}"
        if used != po.basis_size:
            basis += f" (of {po.basis_size} asked: at most 3 + (clusters - 1) candidates)"
        print(
            f"{len(svbrdf.bases)} clusters, {basis}: {chain}; "
            f"{time.perf_counter() - t0:.1f} s -> {out / 'svbrdf.json'}"
        )
    return 0


def _cmd_baseline(args) -> int:
    import numpy as np

    from . import baselines
    from .files import save_npy
    from .lumitexels import LumitexelSet
    from .options import BaselineOptions

    o = _options(args, BaselineOptions)
    lt = LumitexelSet.load(args.lumitexels)
    if o.method == "woodham":
        normals, _, ok = baselines.woodham(lt)
    else:
        normals, _, ok = baselines.rushmeier(lt, discard=o.discard)
    out = Path(args.output)
    if out.suffix != ".npy":
        out = out.with_name(out.name + ".npy")
    save_npy(out, normals.astype(np.float32))
    if not args.quiet:
        print(
            f"{o.method}: {int(ok.sum())} of {lt.n_lumitexels} lumitexels solved "
            f"(others keep their normal) -> {out}"
        )
    return 0


def _cmd_resample(args) -> int:
    from .capture import load_capture
    from .photometric import load_photometric_stereo, photometric_lumitexels

    native = args.capture.name == "capture.json" or (args.capture / "capture.json").is_file()
    if native:
        from .options import ResampleOptions
        from .resample import resample, write_resampled

        opts = _options(args, ResampleOptions)
        cap = load_capture(args.capture)
        with _progress(args.quiet) as say:
            lt, summary = resample(cap, options=opts, progress=say)
        path = write_resampled(args.output, lt, summary)
        if not args.quiet:
            print(f"{len(cap.views)} views: {lt!r} -> {path}; dropped {summary.dropped}")
        return 0
    from .options import PhotometricOptions

    po = _options(args, PhotometricOptions)
    ps = load_photometric_stereo(args.capture, quantization=po.quantization)
    lt = photometric_lumitexels(
        ps, normals=po.normals, min_samples=po.min_samples, min_code=po.min_code
    )
    path = lt.save(args.output)
    if not args.quiet:
        print(
            f"{ps.name}: {ps.images.shape[0]} images {ps.images.shape[2]}x{ps.images.shape[1]}, "
            f"{lt!r} -> {path}"
        )
    return 0


def _cmd_model(args) -> int:
    import numpy as np

    from .geometry import atlas_uvs, load_mesh, read_obj
    from .lumitexels import LumitexelSet
    from .model import build_model
    from .normals import normal_filter_setting
    from .options import ModelOptions, NormalOptions
    from .projection import SVBRDF

    opts = _options(args, ModelOptions)
    size = opts.texture_size
    lt = LumitexelSet.load(args.lumitexels)
    svbrdf = SVBRDF.load(args.fit)
    if args.mesh is not None:
        mesh = load_mesh(args.mesh)
        mesh.face_uvs = atlas_uvs(mesh)
        size = size or 1024
    else:
        atlas = args.atlas or args.lumitexels.with_suffix(".atlas.obj")
        if not atlas.is_file():
            raise InputError(
                f"{atlas}: no atlas beside the lumitexel set (written by `lumitexel resample` "
                "with texel sampling); pass --atlas MESH_WITH_UVS or --mesh MESH"
            )
        mesh = read_obj(atlas)
        if mesh.face_uvs is None:
            raise InputError(f"{atlas}: the mesh has no UVs")
        if size is None:
            from .files import read_json

            summ = args.lumitexels.with_suffix(".summary.json")
            size = read_json(summ).get("texture_size") if summ.is_file() else None
            if size is None:
                raise InputError(f"{summ}: no texture_size; pass --texture-size")
            size = ModelOptions.check("texture_size", size, f"{summ}: texture_size")
    prov = {"lumitexels": str(args.lumitexels.resolve()), "fit": str(args.fit.resolve()),
            "parameters": svbrdf.parameters}  # fmt: skip
    try:  # the fit's own normal-fit options, as it recorded them
        fit_opts = NormalOptions(**NormalOptions.pick(svbrdf.parameters.get("normal_fit") or {}))
    except InputError:  # recorded by another version: the defaults
        fit_opts = NormalOptions()
    sigma, how = normal_filter_setting(
        opts.normal_filter, svbrdf,
        lambda k: lt.subset(np.arange(k)),
        fit_opts,
    )  # fmt: skip
    prov["normal_filter"] = how
    model = build_model(lt, svbrdf, mesh, size, provenance=prov, normal_filter=sigma)
    out = model.save(args.output)
    if not args.quiet:
        cov = model.to_json()["coverage"]
        print(
            f"model {size}x{size}, {len(model.bases)} clusters x {model.basis_size} bases, "
            f"{cov['covered']} texels covered, {cov['filled']} filled -> {out / 'model.json'}"
        )
    return 0


def _write_png(path, rgb, exposure=None):
    import io

    from PIL import Image

    from .files import atomic_write
    from .report import tone_map

    buf = io.BytesIO()
    Image.fromarray(tone_map(rgb, exposure)).save(buf, format="PNG")
    atomic_write(path, lambda fh: fh.write(buf.getvalue()))


def _render_outputs(out: Path, vid: str, o) -> dict:
    """The files a rendered view is written to, each inside ``out``
    (:func:`lumitexel.files.output_path` refuses view ids that would leave it)."""
    from .files import output_path

    paths = {"radiance": output_path(out, vid, ".exr")}
    if o.png:
        paths["png"] = output_path(out, vid, ".png")
    for a in o.aovs():
        paths[a] = output_path(out, f"{vid}_{a}", ".exr")
    return paths


def _cmd_render(args) -> int:
    import numpy as np

    from .capture import Camera
    from .imageio import write_exr, write_exr_channels
    from .model import Model
    from .options import RenderOptions

    o = _options(args, RenderOptions)
    aovs = o.aovs()
    model = Model.load(args.model)
    jobs = []
    if args.capture is not None:
        from .capture import load_capture

        cap = load_capture(args.capture, require_images=False)
        wanted = set(args.view or [])
        unknown = wanted - {v.id for v in cap.views}
        if unknown:
            raise InputError(f"{args.capture}: no view {sorted(unknown)[0]!r}")
        for v in cap.views:
            if wanted and v.id not in wanted:
                continue
            if v.world_to_camera is None or v.light.position is None or v.light.intensity is None:
                raise InputError(f"{args.capture}: view {v.id!r} is not calibrated")
            jobs.append((v.id, cap.cameras[v.camera], v.world_to_camera, v.light.position,
                         v.light.intensity))  # fmt: skip
    else:
        if o.eye is None or o.light is None:
            raise InputError("give --capture CAPTURE.json, or --eye X Y Z and --light X Y Z")
        from .studio import look_at

        w, h = o.resolution
        f = 0.5 * w / np.tan(np.radians(o.fov) / 2)
        cam = Camera("PINHOLE", w, h, f, f, (w - 1) / 2, (h - 1) / 2)
        eye = np.asarray(o.eye, dtype=np.float64)
        target = np.asarray(o.target if o.target is not None else model.mesh.vertices.mean(axis=0))
        if np.linalg.norm(eye - target) <= 1e-9 * max(1.0, float(np.abs(eye).max())):
            raise InputError(f"--eye {_show(o.eye)} is the look-at point (--target, default "
                             "the mesh's centre): the camera has no viewing direction")  # fmt: skip
        jobs.append(("render", cam, look_at(eye, target), np.asarray(o.light),
                     np.full(3, o.intensity)))  # fmt: skip
    out = Path(args.output)
    # every output path is checked before anything is rendered or written
    paths = [_render_outputs(out, job[0], o) for job in jobs]
    from .render import ModelRenderer, check_render_size

    for job in jobs:  # and every camera's size (a capture's too)
        check_render_size(job[1], o.spp)

    renderer = ModelRenderer(model, mipmap=o.mipmap)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for (_, cam, w2c, lp, inten), files in zip(jobs, paths, strict=True):
        res = renderer.render(cam, w2c, lp, inten, aovs=aovs, spp=o.spp, points=o.points)
        write_exr(files["radiance"], res["radiance"])
        if o.png:
            _write_png(files["png"], res["radiance"], o.exposure)
        for a in aovs:
            arr = res[a]
            if arr.ndim == 2:
                write_exr_channels(files[a], {"Y": arr})
            elif arr.shape[2] == 3:
                write_exr(files[a], arr)
            else:
                chans = {f"w{k}": arr[:, :, k] for k in range(arr.shape[2])}
                write_exr_channels(files[a], chans)
    if not args.quiet:
        print(f"rendered {len(jobs)} view(s) in {time.perf_counter() - t0:.1f} s -> {out}")
    return 0


def _cmd_export(args) -> int:
    from .export import export_gltf
    from .model import Model
    from .options import ExportOptions

    model = Model.load(args.model)
    path = export_gltf(model, args.gltf, _options(args, ExportOptions).approximation)
    if not args.quiet:
        print(f"glTF: {len(model.mesh.faces)} triangles, {model.texture_size}^2 textures -> {path}")
    return 0


def _reconstruct_classes() -> tuple:
    """The option classes of ``lumitexel reconstruct``, in the order of its flags."""
    from .options import (
        BakeOptions,
        ClusterOptions,
        HeldoutOptions,
        NormalOptions,
        PhotometricReadOptions,
        ProjectOptions,
        ReconstructConfig,
        RefineOptions,
        ReportOptions,
        ResampleOptions,
    )

    return (ClusterOptions, ProjectOptions, ReconstructConfig, NormalOptions, RefineOptions,
            ResampleOptions, PhotometricReadOptions, HeldoutOptions, BakeOptions,
            ReportOptions)  # fmt: skip


def _reconstruct_config(args):
    from .options import ReconstructConfig, load_config

    opts = load_config(args.config) if args.config else {}
    opts.update(_given(args, *_reconstruct_classes()))
    where = str(args.config) if args.config else "options"
    cfg = ReconstructConfig.from_json(opts, where)
    if "materials" not in opts:
        raise InputError("give --materials K (or 'materials' in the config file)")
    return cfg


def _cmd_reconstruct(args) -> int:
    cfg = _reconstruct_config(args)
    from .options import ScaleOutOptions
    from .pipeline import reconstruct

    scale = _options(args, ScaleOutOptions)
    t0 = time.perf_counter()
    with _progress(args.quiet, args.verbose, bar=True) as say:
        summary = reconstruct(args.capture, args.output, cfg, force=args.force, progress=say,
                              scale=scale)  # fmt: skip
    if not args.quiet:
        _print_headline(summary, Path(args.output), time.perf_counter() - t0)
    return 0


def _cmd_batch(args) -> int:
    """``lumitexel batch``: a bar over the captures on a terminal (plain lines otherwise);
    exit code 0 when every capture is reconstructed, 2 when some failed on their input,
    1 when some failed otherwise."""
    from .batch import run_batch
    from .options import BatchOptions

    cfg = _reconstruct_config(args)
    opts = _options(args, BatchOptions)

    def keep(ev):
        return not args.quiet and (args.verbose or ev.kind != "stage")

    if sys.stderr.isatty() and not args.quiet:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        console = Console(stderr=True)
        cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("captures"), TimeElapsedColumn())  # fmt: skip
        with Progress(*cols, console=console, transient=True) as bar:
            task = bar.add_task("starting", total=len(args.captures))

            def say(ev):
                bar.update(task, description=ev[:60], completed=ev.finished)
                if keep(ev):
                    console.log(ev)

            doc = run_batch(args.captures, args.output, cfg, opts, force=args.force,
                            progress=say)  # fmt: skip
    else:

        def say(ev):
            if keep(ev):
                print(ev, file=sys.stderr, flush=True)

        doc = run_batch(args.captures, args.output, cfg, opts, force=args.force, progress=say)
    failed = [e for e in doc["captures"] if e["status"] == "failed"]
    if not failed:
        return 0
    return 2 if all(e["error_kind"] == "input" for e in failed) else 1


def _print_headline(summary, work, seconds, extra=()):
    chain = " / ".join(f"{v:.4f}" for v in summary["error_chain"].values())
    keys = "/".join(summary["error_chain"])
    lines = [
        f"reconstructed {summary['lumitexels']} lumitexels ({summary['samples']} samples) "
        f"into {len(summary['clusters'])} clusters in {seconds:.0f} s",
        f"  error chain {keys}-RMS: {chain}",
    ]
    if summary.get("heldout_rms_mean") is not None:
        lines.append(
            f"  held-out relighting error: relative RMS {summary['heldout_rms_mean']:.1%}, "
            f"relative mean absolute {summary['heldout_mae_mean']:.1%}"
        )
    stages = summary.get("heldout_chain", {}).get("stages")
    if stages:
        keys = "/".join(st["stage"] for st in stages)
        fitted = " / ".join(f"{st['train']['relative_rms']:.1%}" for st in stages)
        held = " / ".join(f"{st['heldout']['relative_rms']:.1%}" for st in stages)
        lines.append(f"  {keys} relative RMS, fitted {fitted}; held-out views {held}")
        if summary.get("model_stage"):
            lines.append(f"  model built from stage {summary['model_stage']} (the best on the "
                         "held-out views)")  # fmt: skip
    lines += list(extra)
    lines += [f"  model:  {work / 'model'}", f"  report: {work / 'report.html'}"]
    print("\n".join(lines))


def _cmd_calibrate(args) -> int:
    from .calibrate import calibrate_capture
    from .options import CalibrateOptions

    o = _options(args, CalibrateOptions)
    out = args.output or (args.capture if args.capture.is_dir() else args.capture.parent)
    if args.output is None:
        out = out / "calibrated"
    t0 = time.perf_counter()
    with _progress(args.quiet) as say:
        rep = calibrate_capture(args.capture, out, response_method=o.response,
                                dark_scaling=o.dark_scaling, progress=say)  # fmt: skip
    if not args.quiet:
        steps = ", ".join(rep) or "nothing to calibrate"
        print(f"calibrated ({steps}) in {time.perf_counter() - t0:.1f} s -> {out / 'capture.json'}")
    return 0


def _cmd_import(args) -> int:
    from .importers import import_capture
    from .options import ImportOptions

    kind, *xyz = args.light
    if kind not in ("flash", "fixed"):
        raise InputError(f"--light: 'flash' or 'fixed X Y Z', got {kind!r}")
    if (kind == "fixed") != bool(xyz) or (xyz and len(xyz) != 3):
        raise InputError("--light: 'flash' takes no numbers, 'fixed' takes three numbers X Y Z")
    try:
        xyz = tuple(float(x) for x in xyz) or None
    except ValueError:
        raise InputError(f"--light fixed: three numbers X Y Z, got {xyz}") from None
    extra = {"light": "table" if args.lights else kind, "light_position": xyz,
             "lights": str(args.lights or "")}  # fmt: skip
    if args.flash_offset is not None:
        extra["flash_offset"] = tuple(args.flash_offset)
    opts = ImportOptions.resolve(_options(args, ImportOptions), extra, "import")
    _, summary = import_capture(args.format, args.source, args.output, mesh=args.mesh,
                                images=args.images, options=opts)  # fmt: skip
    if not args.quiet:
        print(summary)
    return 0


def _cmd_demo(args) -> int:
    from .options import DemoOptions

    o = _options(args, DemoOptions)
    from .demo import run_demo

    t0 = time.perf_counter()
    with _progress(args.quiet, verbose=False, bar=True) as say:
        summary, extra = run_demo(args.output, quick=o.quick, seed=o.seed, flash=o.flash,
                                  heldout=o.heldout, progress=say,
                                  overrides={"refine_rounds": o.refine_rounds})  # fmt: skip
    if not args.quiet:
        work = Path(args.output) / ("work-flash" if o.flash else "work")
        _print_headline(summary, work, time.perf_counter() - t0, extra)
    return 0


def _cmd_synth(args) -> int:
    from .options import SynthOptions

    o = _options(args, SynthOptions)
    from .studio import builtin_scene, studio_capture, write_truth

    scene = builtin_scene(args.object, o.materials, ggx=o.ggx, drift=o.drift,
                          transition=o.transition, dust=o.dust, seed=o.seed)  # fmt: skip
    w, h = o.resolution
    cap = studio_capture(
        args.output, scene, n_views=o.views, width=w, height=h, focal=1.15 * w,
        noise=o.noise, heldout=o.heldout, seed=o.seed, lights=o.lights,
        raw=o.raw, raw_poses=o.poses, flash_offset=o.flash_offset,
    )  # fmt: skip
    truth = write_truth(args.output, scene)
    if not args.quiet:
        print(
            f"{args.object}: {len(scene.mesh.faces)} triangles, {len(scene.materials)} materials, "
            f"{len(cap.views)} views {w}x{h} -> {cap.root / 'capture.json'}, truth in {truth}"
        )
    return 0


def _cmd_synthetic(args) -> int:
    from .options import SyntheticOptions

    o = _options(args, SyntheticOptions)
    from .clustering import Clustering
    from .synthetic import paper_five_materials

    syn = paper_five_materials(seed=o.seed, noise=o.noise, n_lumitexels=o.lumitexels)
    path = syn.lumitexels.save(args.output)
    if args.truth:
        import numpy as np

        truth = Clustering(
            labels=syn.labels,
            brdfs=syn.brdfs,
            errors=np.zeros(len(syn.brdfs)),
            counts=np.bincount(syn.labels, minlength=len(syn.brdfs)),
            parameters={"source": "lumitexel synthetic (paper §11)", "seed": o.seed},
        )
        truth.save(args.truth)
    if not args.quiet:
        print(f"wrote {syn.lumitexels!r} to {path}")
    return 0


def _build_cluster(sub):
    from .options import ClusterOptions

    c = sub.add_parser("cluster", help="cluster lumitexels into materials (§7)",
                       epilog="example: lumitexel cluster lt.npz -k 3 -o clusters/")  # fmt: skip
    c.add_argument("lumitexels", type=Path, help="lumitexel set (.npz)")
    c.add_argument("-o", "--output", type=Path, required=True, help="output directory")
    _add_options(c, ClusterOptions)
    c.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    c.set_defaults(func=_cmd_cluster)


def _build_fit(sub):
    from .options import ClusterOptions, NormalOptions, ProjectOptions

    f = sub.add_parser("fit", help="cluster, project into basis BRDFs and run PFA (§7, §8)",
                       epilog="example: lumitexel fit lt.npz -k 3 --normals -o fit/")  # fmt: skip
    f.add_argument("lumitexels", type=Path, help="lumitexel set (.npz)")
    f.add_argument("-o", "--output", type=Path, required=True, help="output directory")
    f.add_argument("--normals", action="store_true", help="fit a normal per lumitexel (§9)")
    _add_options(f, ClusterOptions, ProjectOptions, NormalOptions)
    f.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    f.set_defaults(func=_cmd_fit)


def _build_baseline(sub):
    from .options import BaselineOptions

    b = sub.add_parser("normals-baseline", help="Lambertian photometric-stereo normals (§3.4)",
                       epilog="example: lumitexel normals-baseline lt.npz --method rushmeier "
                              "-o rushmeier.npy")  # fmt: skip
    b.add_argument("lumitexels", type=Path, help="lumitexel set (.npz)")
    b.add_argument("-o", "--output", type=Path, required=True, help="output normals (.npy)")
    _add_options(b, BaselineOptions)
    b.add_argument("--quiet", "-q", action="store_true")
    b.set_defaults(func=_cmd_baseline)


def _build_resample(sub):
    from .options import PhotometricOptions, ResampleOptions

    r = sub.add_parser(
        "resample",
        help="build a lumitexel set from a capture (capture.json) or a photometric-stereo folder",
        epilog="examples: lumitexel resample cap/ -o lt.npz\n"
        "          lumitexel resample ../shared/data/psmImages/cat.txt -o cat.npz",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument(
        "capture", type=Path,
        help="capture directory / capture.json, psmImages OBJ.txt or a DiLiGenT-layout folder",
    )  # fmt: skip
    r.add_argument("-o", "--output", type=Path, required=True, help="output lumitexel set (.npz)")
    _add_options(r, ResampleOptions, PhotometricOptions)
    r.add_argument("--quiet", "-q", action="store_true")
    r.set_defaults(func=_cmd_resample)


def _build_model(sub):
    from .options import ModelOptions

    mo = sub.add_parser(
        "model", help="bake a fit into a model directory: mesh, atlas, EXR textures (§10)",
        epilog="example: lumitexel model lt.npz fit/ -o model/",
    )  # fmt: skip
    mo.add_argument("lumitexels", type=Path, help="lumitexel set (.npz) the fit was made from")
    mo.add_argument("fit", type=Path, help="fit directory (svbrdf.json, from `lumitexel fit`)")
    mo.add_argument("-o", "--output", type=Path, required=True, help="model directory")
    mo.add_argument("--atlas", type=Path, help="mesh with the sampled UVs (default: LT.atlas.obj)")
    mo.add_argument("--mesh", type=Path, help="mesh to generate an atlas for (pixel sampling)")
    _add_options(mo, ModelOptions)
    mo.add_argument("--quiet", "-q", action="store_true")
    mo.set_defaults(func=_cmd_model)


def _build_render(sub):
    from .options import RenderOptions

    rn = sub.add_parser(
        "render", help="render a model for the views of a capture, or one camera (§10)",
        epilog="examples: lumitexel render model/ --capture cap/truth/heldout.json -o out/ "
               "--aov normal,cluster --png\n"
               "          lumitexel render model/ --eye 3 0 1 --light 3 1 2 -o out/ --png",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    rn.add_argument("model", type=Path, help="model directory")
    rn.add_argument("-o", "--output", type=Path, required=True, help="output directory")
    rn.add_argument("--capture", type=Path, help="capture.json with the views (images optional)")
    rn.add_argument("--view", action="append", help="only this view id (repeatable)")
    _add_options(rn, RenderOptions)
    rn.add_argument("--quiet", "-q", action="store_true")
    rn.set_defaults(func=_cmd_render)


def _build_export(sub):
    from .options import ExportOptions

    ex = sub.add_parser("export", help="export a model as glTF 2.0 binary",
                        epilog="example: lumitexel export model/ --gltf model.glb")  # fmt: skip
    ex.add_argument("model", type=Path, help="model directory")
    ex.add_argument("--gltf", type=Path, required=True, help="output .glb")
    _add_options(ex, ExportOptions)
    ex.add_argument("--quiet", "-q", action="store_true")
    ex.set_defaults(func=_cmd_export)


def _build_reconstruct(sub):
    from .options import STAGES

    rc = sub.add_parser(
        "reconstruct",
        help="capture -> lumitexels -> materials -> SVBRDF -> normals -> model -> report",
        description="Run every stage (resumable: finished stages are skipped on a rerun).\n"
                    "The options can also be given in a --config file (the same names with\n"
                    "underscores: materials = 3, normal_iterations = 2); the command line wins.",
        epilog="examples:\n  lumitexel reconstruct cap/ -o work/ --materials 3\n"
               "  lumitexel reconstruct cap/ -o work/ --config recon.toml --force normals\n"
               "  lumitexel reconstruct cap/ -o work/ --materials 3 --workers 2 "
               "--memory-budget 512",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    rc.add_argument("capture", type=Path, help="capture directory or capture.json")
    rc.add_argument("-o", "--output", type=Path, required=True, help="work directory")
    rc.add_argument("--config", type=Path, help="TOML or JSON file with these options")
    _add_options(rc, *_reconstruct_classes(), require=False)
    from .options import ScaleOutOptions

    _add_options(rc, ScaleOutOptions)
    rc.add_argument("--force", metavar="STAGE",
                    help=f"redo this stage and the later ones ({', '.join(STAGES)})")  # fmt: skip
    rc.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    rc.add_argument("--verbose", "-v", action="store_true", help="progress of every step")
    rc.set_defaults(func=_cmd_reconstruct)


def _build_calibrate(sub):
    from .options import CalibrateOptions

    ca = sub.add_parser(
        "calibrate", help="raw capture -> calibrated capture.json (HDR, intrinsics, poses, "
                          "light positions and intensity; §4)",
        epilog="example: lumitexel calibrate cap/   (writes cap/calibrated/capture.json)",
    )  # fmt: skip
    ca.add_argument("capture", type=Path, help="capture directory or capture.json with raw fields")
    ca.add_argument("-o", "--output", type=Path,
                    help="output directory (default CAPTURE/calibrated)")  # fmt: skip
    _add_options(ca, CalibrateOptions)
    ca.add_argument("--quiet", "-q", action="store_true")
    ca.set_defaults(func=_cmd_calibrate)


def _build_import(sub):
    from .options import IMPORT_FORMATS, ImportOptions

    im = sub.add_parser(
        "import", help="a COLMAP, Metashape or nerfstudio registration -> capture.json",
        description="Write a capture document from another tool's registration (images are\n"
                    "referenced, not copied).  Conventions: docs/capture-format.md.",
        epilog="examples:\n  lumitexel import colmap sparse/0 --images photos/ --mesh scan.ply "
               "-o cap/capture.json\n  lumitexel import metashape cameras.xml --images photos/ "
               "--mesh scan.ply -o cap/capture.json --light fixed 0.5 -1 2",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    im.add_argument("format", choices=IMPORT_FORMATS, help="the registration's tool")
    im.add_argument("source", type=Path, help="COLMAP model directory (sparse/0, text or "
                    "binary), Metashape camera XML, or transforms.json")  # fmt: skip
    im.add_argument("--images", type=Path, help="directory the registered image names are "
                    "relative to (nerfstudio: default the transforms.json directory)")  # fmt: skip
    im.add_argument("--mesh", type=Path, required=True,
                    help="the object's mesh, in the registration's frame and units")  # fmt: skip
    im.add_argument("-o", "--output", type=Path, required=True, help="capture.json to write")
    im.add_argument("--light", nargs="+", default=["flash"], metavar=("KIND", "X Y Z"),
                    help="flash (a light fixed to the camera) or fixed X Y Z (one lamp, "
                         "registration frame and units) (default: flash)")  # fmt: skip
    im.add_argument("--flash-offset", type=float, nargs=3, metavar=("X", "Y", "Z"),
                    help="the flash in the camera frame, metres (default: 0 0 0, "
                         "co-located)")  # fmt: skip
    im.add_argument("--lights", type=Path, metavar="CSV",
                    help="per-view lights: view, x, y, z[, intensity | , r, g, b]")  # fmt: skip
    _add_options(im, ImportOptions)
    im.add_argument("--quiet", "-q", action="store_true")
    im.set_defaults(func=_cmd_import)


def _build_demo(sub):
    from .options import DemoOptions

    dm = sub.add_parser(
        "demo", help="virtual-studio capture -> reconstruction -> report, in a few minutes",
        epilog="example: lumitexel demo -o demo/",
    )  # fmt: skip
    dm.add_argument("-o", "--output", type=Path, default=Path("lumitexel-demo"),
                    help="directory (default ./lumitexel-demo)")  # fmt: skip
    _add_options(dm, DemoOptions)
    dm.add_argument("--quiet", "-q", action="store_true")
    dm.set_defaults(func=_cmd_demo)


def _build_synth(sub):
    from .options import SynthOptions

    y = sub.add_parser("synth", help="render a virtual-studio capture with ground truth",
                       epilog="example: lumitexel synth torus -o cap/ --views 16 "
                              "--materials 3")  # fmt: skip
    y.add_argument(
        "object",
        help="sphere, bumpy (sphere with bumps, smooth scan), bust (figure with concave neck, "
        "fine bumps, coarse scan), torus, or a mesh file",
    )
    y.add_argument("-o", "--output", type=Path, required=True, help="capture directory")
    _add_options(y, SynthOptions)
    y.add_argument("--quiet", "-q", action="store_true")
    y.set_defaults(func=_cmd_synth)


def _build_synthetic(sub):
    from .options import SyntheticOptions

    s = sub.add_parser("synthetic", help="write the paper's five-material synthetic set (§11)",
                       epilog="example: lumitexel synthetic -o five.npz "
                              "--truth truth/")  # fmt: skip
    s.add_argument("-o", "--output", type=Path, required=True, help="output .npz")
    s.add_argument("--truth", type=Path, help="also write the ground truth clustering here")
    _add_options(s, SyntheticOptions)
    s.add_argument("--quiet", "-q", action="store_true")
    s.set_defaults(func=_cmd_synthetic)


def _cmd_view(args) -> int:
    from .model import Model
    from .options import ViewOptions
    from .viewer import build_bundle, capture_photos, export_bundle, serve

    o = _options(args, ViewOptions)
    model = Model.load(args.model)
    photos = []
    if o.photos:
        cap = o.capture
        if cap is None:  # the capture the model was made from, where it still exists
            rec = model.provenance.get("capture")
            cap = rec if isinstance(rec, str) and Path(rec).exists() else None
        if cap is not None:
            photos = capture_photos(cap, o.photo_size)
            if not args.quiet:
                print(f"{len(photos)} photographs of {cap}", file=sys.stderr)
    bundle = build_bundle(model, title=Path(args.model).resolve().name, photos=photos)
    if o.export is not None:
        index = export_bundle(bundle, o.export)
        if not args.quiet:
            print(f"wrote the viewer to {index} (open it in a browser, or serve the directory)")
        return 0

    def ready(url):
        print(url, flush=True)
        if not args.quiet:
            print("serving on 127.0.0.1 only; Ctrl-C stops", file=sys.stderr, flush=True)

    serve(bundle, port=o.port or 0, on_ready=ready)
    return 0


def _build_view(sub):
    from .options import ViewOptions

    vw = sub.add_parser("view", help="interactive relighting viewer of a model (WebGL2, local)",
                        epilog="examples: lumitexel view model/   (prints the URL to open)\n"
                               "          lumitexel view model/ --export site/\n"
                               "          lumitexel view model/ --capture cap/capture.json",
                        formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    vw.add_argument("model", type=Path, help="model directory")
    _add_options(vw, ViewOptions)
    vw.add_argument("--quiet", "-q", action="store_true")
    vw.set_defaults(func=_cmd_view)


def _build_batch(sub):
    from .options import STAGES, BatchOptions

    bt = sub.add_parser(
        "batch",
        help="a collection: one resumable reconstruct per capture, as Dask tasks",
        description="Reconstruct every capture into OUT_DIR/<name>/ (the capture folder's\n"
                    "name, made safe and unique), exactly as `lumitexel reconstruct` would,\n"
                    "one Dask task per capture: local worker processes (--workers) or a\n"
                    "running scheduler (--scheduler).  A failing capture is reported and the\n"
                    "others go on; OUT_DIR/batch.json and OUT_DIR/index.html summarize the\n"
                    "collection.  Rerunning skips finished captures.  See docs/batch.md.",
        epilog="examples:\n  lumitexel batch caps/* -o out/ --materials 3 --workers 2\n"
               "  lumitexel batch caps/* -o out/ --config recon.toml --scheduler "
               "tcp://head:8786",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    bt.add_argument("captures", nargs="+", type=Path, metavar="CAPTURE",
                    help="capture directories or capture.json files")  # fmt: skip
    bt.add_argument("-o", "--output", type=Path, required=True, metavar="OUT_DIR",
                    help="one work directory per capture, batch.json, index.html")  # fmt: skip
    _add_options(bt, BatchOptions)
    bt.add_argument("--config", type=Path, help="TOML or JSON file with reconstruct's options")
    _add_options(bt, *_reconstruct_classes(), require=False)
    bt.add_argument("--force", metavar="STAGE", help="redo this stage and the later ones in "
                    f"every capture ({', '.join(STAGES)})")  # fmt: skip
    bt.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    bt.add_argument("--verbose", "-v", action="store_true",
                    help="also every capture's finished stages")  # fmt: skip
    bt.set_defaults(func=_cmd_batch)


#: The commands, in the order of ``lumitexel --help``: capture, the stages, the model,
#: the whole pipeline, then the data makers.
_BUILDERS = (_build_import, _build_calibrate, _build_resample, _build_cluster, _build_fit,
             _build_baseline, _build_model, _build_render, _build_view, _build_export,
             _build_reconstruct, _build_batch, _build_demo, _build_synth,
             _build_synthetic)  # fmt: skip


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line, ``lumitexel: error: ...`` (exit code 2)."""

    def error(self, message):
        self.exit(2, f"lumitexel: error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="lumitexel",
        description="Reconstruct spatially varying BRDFs from photographs (Lensch et al. 2003).",
    )
    p.add_argument("--version", action="version", version=f"lumitexel {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for build in _BUILDERS:
        build(sub)
    return p


def reference_markdown() -> str:
    """The CLI reference (docs/cli.md): every command's ``--help`` at 100 columns."""
    import os

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"
    try:
        parser = build_parser()
        subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        out = ["# Command-line reference", "",
               "Generated from `lumitexel COMMAND --help` (`lumitexel.cli.reference_markdown`).",
               "", "```", parser.format_help().rstrip(), "```", ""]  # fmt: skip
        for name, sp in subs.choices.items():
            out += [f"## lumitexel {name}", "", "```", sp.format_help().rstrip(), "```", ""]
        return "\n".join(out)
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def _error(msg) -> None:
    text = " ".join(str(msg).split())
    print(f"lumitexel: error: {text}", file=sys.stderr)


def main(argv=None) -> int:
    """Run a command; errors are one line on stderr (``lumitexel: error: ...``): bad input
    and options exit with 2, files that cannot be read or written and a lack of memory
    with 1; any other failure is reported as an internal error (exit code 1; its
    traceback only with ``LUMITEXEL_DEBUG=1``)."""
    import os

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        for cls in getattr(args, "_option_classes", ()):  # every option checked first
            _options(args, cls)
        return args.func(args)
    except InputError as exc:
        _error(exc)
        return 2
    except UnicodeDecodeError as exc:  # a binary file where a text file was expected
        _error(f"an input file is not text (UTF-8): {exc}")
        return 2
    except MemoryError:
        _error(f"out of memory running `lumitexel {args.command}` (smaller images, textures "
               "or data)")  # fmt: skip
        return 1
    except (OSError, json.JSONDecodeError) as exc:
        _error(exc)
        return 1
    except KeyboardInterrupt:
        print("lumitexel: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if os.environ.get("LUMITEXEL_DEBUG"):
            raise
        _error(f"internal error in `lumitexel {args.command}`: {type(exc).__name__}: {exc} "
               "(please report it; LUMITEXEL_DEBUG=1 shows the traceback)")  # fmt: skip
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
