"""Stage options declared once: checks, JSON, and one default for library, CLI and config."""

import dataclasses
import inspect

import pytest

from lumitexel.cli import _fit_options, _given, _options, _reconstruct_classes, build_parser
from lumitexel.errors import InputError
from lumitexel.options import (
    STAGE_OPTIONS,
    BakeOptions,
    ClusterOptions,
    NormalOptions,
    Options,
    ProjectOptions,
    ReconstructConfig,
    ReportOptions,
    ResampleOptions,
    public_name,
)

ALL = (ResampleOptions, ClusterOptions, ProjectOptions, NormalOptions, BakeOptions, ReportOptions)


def test_validation_errors_name_the_field():
    with pytest.raises(InputError, match=r"cluster\.s: must be in \(0\.0, 1\.0\], got 2\.0"):
        ClusterOptions(s=2.0)
    with pytest.raises(InputError, match=r"cluster\.materials: expected int, got True"):
        ClusterOptions(materials=True)  # a bool is no int
    with pytest.raises(InputError, match=r"project\.basis_size: must be in \[1, 16\]"):
        ProjectOptions(basis_size=0)
    with pytest.raises(InputError, match=r"fit_normals\.cluster_normals: 'mesh', 'rushmeier' or"):
        NormalOptions(cluster_normals="woodham")
    with pytest.raises(InputError, match=r"f\.json\.iterations: expected int, got 1\.5"):
        NormalOptions.from_json({"iterations": 1.5}, "f.json")
    assert ProjectOptions(s=1).s == 1.0 and isinstance(ProjectOptions(s=1).s, float)


def test_optional_fields():
    assert NormalOptions().starts is None and NormalOptions().pfa is None
    assert NormalOptions(starts="woodham", pfa=False).starts == "woodham"
    with pytest.raises(InputError, match=r"fit_normals\.starts: expected str or None, got 3"):
        NormalOptions(starts=3)
    with pytest.raises(InputError, match=r"fit_normals\.starts: 'rushmeier' or 'woodham'"):
        NormalOptions(starts="mesh")
    with pytest.raises(InputError, match=r"fit_normals\.pfa: expected bool or None"):
        NormalOptions(pfa="yes")


def test_json_round_trip_and_unknown_keys():
    for cls in ALL:
        assert cls.from_json(cls().to_json()) == cls()
    opts = NormalOptions(iterations=1, cluster_normals="mesh", starts="rushmeier")
    assert NormalOptions.from_json(opts.to_json()) == opts
    with pytest.raises(InputError, match=r"x\.json: unknown option\(s\) \['basiz'\] \(known: "):
        ProjectOptions.from_json({"basiz": 2}, "x.json")
    with pytest.raises(InputError, match=r"version: expected 1"):
        ProjectOptions.from_json({"version": 9})
    with pytest.raises(TypeError, match=r"cluster\(\) got unexpected keyword argument"):
        ClusterOptions.resolve(None, {"materialz": 2}, "cluster")


def test_every_field_is_declared_with_help():
    for cls in (*ALL, ReconstructConfig):
        assert issubclass(cls, Options)
        for f in dataclasses.fields(cls):
            if cls is ReconstructConfig and f.name in STAGE_OPTIONS:
                continue
            assert f.metadata.get("help"), f"{cls.__name__}.{f.name}"


def test_library_signatures_have_no_second_default():
    from lumitexel.clustering import cluster
    from lumitexel.normals import fit_normals, normal_fit
    from lumitexel.projection import project

    for fn, cls in ((cluster, ClusterOptions), (project, ProjectOptions),
                    (fit_normals, NormalOptions), (normal_fit, NormalOptions)):  # fmt: skip
        params = inspect.signature(fn).parameters
        for name in set(params) & set(cls.names()):
            assert params[name].default is None, (fn.__name__, name)  # None: "from options"
        assert "options" in params and any(p.kind is p.VAR_KEYWORD for p in params.values())


def test_shared_public_names_have_one_default():
    seen = {}
    for cls in ALL:
        for name, f in cls.public_fields().items():
            if name in seen:
                assert f.default == seen[name].default and f.type == seen[name].type, name
            seen[name] = f


def test_fit_command_defaults_are_the_dataclass_defaults():
    args = build_parser().parse_args(["fit", "lt.npz", "-k", "3", "-o", "x"])
    co, po, no = _fit_options(args)
    assert co == ClusterOptions(materials=3)
    assert po == ProjectOptions() and no == NormalOptions()
    assert no.iterations == 3 and no.cluster_normals == "auto"  # THE defaults (were 1, mesh)
    args = build_parser().parse_args(["fit", "lt.npz", "-k", "3", "-o", "x", "--no-pfa",
                                      "--s", "0.5", "--seed", "4", "-m", "6",
                                      "--normal-iterations", "1", "--recluster"])  # fmt: skip
    co, po, no = _fit_options(args)
    assert (co.s, co.seed, po.s, po.seed, no.s) == (0.5, 4, 0.5, 4, 0.5)
    assert (po.basis_size, po.pfa, no.iterations, no.recluster) == (6, False, 1, True)
    args = build_parser().parse_args(["resample", "cap", "-o", "x"])
    assert _options(args, ResampleOptions) == ResampleOptions()
    args = build_parser().parse_args(["cluster", "lt.npz", "-k", "2", "-o", "x", "--s", "3"])
    with pytest.raises(InputError, match=r"--s: must be in"):
        _options(args, ClusterOptions)


def test_reconstruct_command_and_config_defaults():
    args = build_parser().parse_args(["reconstruct", "cap", "-o", "w", "-k", "3"])
    given = _given(args, *_reconstruct_classes())
    assert given == {"materials": 3}
    cfg = ReconstructConfig.from_json(given)
    assert cfg == ReconstructConfig(materials=3)
    assert cfg.cluster == ClusterOptions(materials=3) and cfg.normal_fit == NormalOptions()
    assert cfg.project == ProjectOptions() and cfg.normals is True
    argv = ["reconstruct", "cap", "-o", "w", "--no-normals", "--no-pfa", "--recluster",
            "--report-views", "1"]  # fmt: skip
    args = build_parser().parse_args(argv)
    cfg = ReconstructConfig.from_json(_given(args, *_reconstruct_classes()))
    assert (cfg.normals, cfg.project.pfa, cfg.normal_fit.recluster, cfg.report.views) == (
        False, False, True, 1)  # fmt: skip


def test_reconstruct_config_flat_keys_and_round_trip():
    old = {"version": 1, "materials": 3, "lobes": 1, "basis": 2, "s": 0.5, "subset": 500,
           "weighting": "relative", "pfa": False, "normals": True, "normal_iterations": 2,
           "max_normal_angle": 20, "cluster_normals": "mesh", "recluster": True,
           "sampling": "pixels", "texture_size": 256, "seed": 7, "report_views": 1}  # fmt: skip
    cfg = ReconstructConfig.from_json(old, "old.json")
    assert cfg.project.basis_size == 2 and cfg.normal_fit.max_angle == 20.0
    assert cfg.cluster.s == cfg.project.s == cfg.normal_fit.s == 0.5
    assert cfg.cluster.seed == cfg.project.seed == 7 and cfg.report.views == 1
    assert (cfg.basis, cfg.max_normal_angle, cfg.report_views) == (2, 20.0, 1)
    assert ReconstructConfig.from_json(cfg.to_json()) == cfg
    assert {k: v for k, v in cfg.to_json().items() if k in old} == {**old, "max_normal_angle": 20.0}
    assert ReconstructConfig(**{k: v for k, v in old.items() if k != "version"}) == cfg
    # every public name of a stage is a config key and a flag of `reconstruct`
    flags = {a.dest for a in _subparser("reconstruct")._actions}
    for cls in ALL:
        for f in cls.fields():
            if f.metadata["cli"]:
                assert public_name(f) in ReconstructConfig.keys() and public_name(f) in flags
    with pytest.raises(InputError, match=r"old\.json\.report_views: must be >= 0"):
        ReconstructConfig.from_json({**old, "report_views": -1}, "old.json")


def _subparser(name):
    import argparse

    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def test_plan_and_events(tmp_path):
    from lumitexel.pipeline import Event, plan

    with pytest.raises(InputError, match="capture document"):
        plan(tmp_path)
    (tmp_path / "light_directions.txt").write_text("0 0 1\n")  # a photometric-stereo folder
    assert plan(tmp_path) == ["resample", "cluster", "project", "normals", "heldout", "model",
                              "report"]  # fmt: skip
    assert "normals" not in plan(tmp_path, ReconstructConfig(normals=False))
    assert "heldout" not in plan(tmp_path, ReconstructConfig(heldout=False))
    ev = Event("cluster: done in 1 s", "cluster", "done", 3, 6)
    assert ev == "cluster: done in 1 s" and ev.startswith("cluster") and ev.kind == "done"
    assert (ev.stage, ev.index, ev.total, ev.message) == ("cluster", 3, 6, str(ev))
    with pytest.raises(ValueError):
        Event("x", kind="bogus")


def test_command_options_bounds_and_cross_checks():
    from lumitexel.options import (
        MAX_PIXELS,
        ModelOptions,
        RenderOptions,
        SyntheticOptions,
        SynthOptions,
    )

    assert RenderOptions().resolution == (512, 512) and RenderOptions().mipmap is True
    bad = [
        ({"resolution": (0, 0)}, r"render\.resolution: each value must be in \[1, 16384\]"),
        ({"resolution": (100000, 100000)}, "must be in"),
        ({"resolution": (16384, 16384)}, f"more than {MAX_PIXELS}"),
        ({"resolution": (4, 4, 4)}, "expected tuple"),
        ({"spp": -2}, r"spp: must be in \[1, 1024\]"),
        ({"fov": 0.0}, r"fov: must be in \(0\.0, 180\.0\)"),
        ({"fov": 180}, r"fov: must be in \(0\.0, 180\.0\)"),
        ({"intensity": -5.0}, r"intensity: must be > 0\.0"),
        ({"intensity": float("inf")}, "finite"),
        ({"eye": (float("nan"), 0.0, 0.0)}, r"eye: must be a finite number"),
        ({"eye": (1, 2, 3), "target": (1, 2, 3)}, "same point"),
        ({"aov": "normal,albedo"}, "unknown AOV 'albedo'"),
    ]
    for kw, msg in bad:
        with pytest.raises(InputError, match=msg):
            RenderOptions(**kw)
    assert RenderOptions(eye=(1, 2, 3)).eye == (1.0, 2.0, 3.0)  # ints coerced to floats
    assert RenderOptions(resolution=(4096, 4096)).resolution == (4096, 4096)
    for cls, kw in ((ModelOptions, {"texture_size": -3}), (ModelOptions, {"texture_size": 16385}),
                    (ResampleOptions, {"texture_size": 0}), (ProjectOptions, {"basis_size": 100}),
                    (SynthOptions, {"views": 0}), (SyntheticOptions, {"lumitexels": 0}),
                    (ClusterOptions, {"seed": -1})):  # fmt: skip
        with pytest.raises(InputError, match="must be"):
            cls(**kw)


def test_command_flags_are_generated_from_the_dataclasses():
    from lumitexel.options import RenderOptions, SynthOptions

    argv = ["render", "m", "-o", "o", "--camera", "1", "2", "3", "--no-mipmap", "--png",
            "--resolution", "64", "48"]  # fmt: skip
    args = build_parser().parse_args(argv)
    o = _options(args, RenderOptions)
    assert (o.eye, o.mipmap, o.png, o.resolution, o.spp) == ((1.0, 2.0, 3.0), False, True,
                                                             (64, 48), 1)  # fmt: skip
    assert _options(build_parser().parse_args(["render", "m", "-o", "o"]), RenderOptions) == (
        RenderOptions()
    )
    args = build_parser().parse_args(["synth", "sphere", "-o", "c", "--raw", "--no-poses"])
    assert _options(args, SynthOptions) == SynthOptions(raw=True, poses=False)
    args = build_parser().parse_args(["render", "m", "-o", "o", "--spp", "-2"])
    with pytest.raises(InputError, match=r"^--spp: must be in \[1, 1024\], got -2$"):
        _options(args, RenderOptions)
