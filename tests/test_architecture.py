"""The package's layering (docs/architecture.md), checked on the source and at run time.

Static: every intra-package import goes to the same or a lower layer, the import graph
has no cycles, and no module imports another module's private (``_``) names.  Dynamic:
following a lumitexel set through :func:`lumitexel.fit_normals`, a stage module calls a
sibling stage only through its public functions; the shared per-sample work is reached
in the kernel layer below.
"""

from __future__ import annotations

import ast
import sys
from collections import Counter
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "lumitexel"

#: Layers, lowest first (the table in docs/architecture.md).  A module may import from
#: its own layer or lower ones; inside the stage layer only in the listed order.
LAYERS = [
    ["errors", "_version", "constants", "files"],
    ["lumitexels", "store", "options", "imageio", "geometry", "brdf", "brdf.lafortune",
     "brdf.ggx"],
    ["kernels", "kernels.vecmath", "kernels.samples", "kernels.nnls", "kernels.lm",
     "kernels.projection", "kernels.normal_fit", "kernels.smooth", "kernels.normal_coupling",
     "kernels.varpro"],
    ["capture", "importers", "baselines", "synthetic", "validation", "depth", "refine",
     "tint"],
    ["fitting", "clustering", "projection", "normals", "resample", "photometric"],
    ["model", "render", "export", "report", "studio", "viewer", "robust", "heldout",
     "calibrate",
     "calibrate.hdr", "calibrate.intrinsics", "calibrate.registration", "calibrate.spheres"],
    ["pipeline", "demo", "batch", "scaleout"],
    ["cli", "__main__", ""],
]  # fmt: skip
LAYER = {m: i for i, names in enumerate(LAYERS) for m in names}
#: The stages, in the order of the paper: each may call the earlier ones.
STAGE_ORDER = ["fitting", "clustering", "projection", "normals"]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports():
    """{module: [(imported module, [names], line)]} for every intra-package import."""
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        mod = _module_name(path)
        pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        if mod == "":
            pkg = []
        deps = []
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom) or not node.level:
                continue
            base = pkg[: len(pkg) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
            names = [a.name for a in node.names]
            if node.module is None:  # from . import x: x is a module
                deps += [(f"{target}.{n}".lstrip("."), [], node.lineno) for n in names]
            else:
                deps.append((target, names, node.lineno))
        out[mod] = deps
    assert len(out) > 30, f"{SRC}: expected the package's modules"
    return out


def _owner(module: str) -> str:
    """The module in :data:`LAYER` that ``module`` (or the name it was imported as) is."""
    while module and module not in LAYER:
        module = module.rpartition(".")[0]
    return module


def test_every_module_has_a_layer():
    missing = sorted(m for m in _imports() if m not in LAYER)
    assert not missing, f"add these modules to LAYERS (and docs/architecture.md): {missing}"


def test_imports_go_down_the_layers():
    bad = []
    for mod, deps in _imports().items():
        for target, _, line in deps:
            t = _owner(target)
            if t == mod or t.startswith(f"{mod}.") or mod.startswith(f"{t}."):
                continue  # a package and its own submodules
            if LAYER[t] > LAYER[mod]:
                bad.append(f"{mod}:{line} imports {target} (layer {LAYER[t]} > {LAYER[mod]})")
            if mod in STAGE_ORDER and t in STAGE_ORDER:
                if STAGE_ORDER.index(t) > STAGE_ORDER.index(mod):
                    bad.append(f"{mod}:{line} imports the later stage {t}")
    assert not bad, "\n".join(bad)


def test_kernels_import_no_stage():
    for mod, deps in _imports().items():
        if mod.startswith("kernels"):
            for target, _, line in deps:
                assert LAYER[_owner(target)] <= LAYER["kernels"], f"{mod}:{line} -> {target}"


def test_no_private_names_across_modules():
    bad = [
        f"{mod}:{line} imports {name} from {target}"
        for mod, deps in _imports().items()
        for target, names, line in deps
        for name in names
        if name.startswith("_") and name != "__version__" and _owner(target) != mod
    ]
    assert not bad, "\n".join(bad)


def test_import_graph_is_acyclic():
    graph = {m: {_owner(t) for t, _, _ in deps} - {m} for m, deps in _imports().items()}
    state = {}

    def visit(m, path):
        if state.get(m) == 1:
            raise AssertionError("import cycle: " + " -> ".join([*path, m]))
        if state.get(m) == 2:
            return
        state[m] = 1
        for t in graph.get(m, ()):
            if t.startswith(f"{m}.") or m.startswith(f"{t}."):
                continue  # package <-> submodule
            visit(t, [*path, m])
        state[m] = 2

    for m in graph:
        visit(m, [])


def test_fit_normals_calls_sibling_stages_only_through_public_functions():
    """Trace every call between lumitexel modules during one normal-fit round.

    Before the kernel layer, projection called 348 private functions of fitting and
    fitting called back 93 times (600 lumitexels, one round); now the only calls from
    one stage module into another are public entry points (fit_brdf, project, ...).
    """
    from lumitexel import cluster, fit_normals, project
    from lumitexel.synthetic import paper_five_materials

    lt = paper_five_materials(seed=0, noise=0.05, n_lumitexels=300).lumitexels
    sv = project(lt, cluster(lt, 2, seed=0), basis_size=3, pfa_iterations=3)
    stages = {f"lumitexel.{s}" for s in STAGE_ORDER}
    calls = Counter()

    def profile(frame, event, arg):
        if event != "call" or frame.f_back is None:
            return
        callee = frame.f_globals.get("__name__", "")
        caller = frame.f_back.f_globals.get("__name__", "")
        if callee in stages and caller in stages and callee != caller:
            calls[(caller, callee, frame.f_code.co_name)] += 1

    # compile (or load) the kernels first: numba's compiler is Python, and under the
    # profile hook a cold compile takes minutes (a fresh clone has no kernel cache)
    fit_normals(lt, sv, iterations=1, cluster_normals="mesh")
    sys.setprofile(profile)
    try:
        fit_normals(lt, sv, iterations=1, cluster_normals="mesh")
    finally:
        sys.setprofile(None)
    private = {k: v for k, v in calls.items() if k[2].startswith("_") and not k[2].endswith("__")}
    assert calls, "the trace saw no call between stages (fit_normals refits and projects)"
    assert not private, private
    # the calls that remain are the stages' public entry points and their result types
    allowed = {"fit_brdf", "project", "cluster", "lumitexel_errors", "rms_error", "initial_brdf",
               "initial_bases", "select_lumitexels", "brdf_distance", "cluster_adjacency",
               "choose_incidence",
               "__init__", "__post_init__", "n_clusters", "basis_size"}  # fmt: skip
    unexpected = {k: v for k, v in calls.items() if k[2] not in allowed}
    assert not unexpected, unexpected


@pytest.mark.parametrize("module", ["lumitexel", "lumitexel.cli", "lumitexel.options"])
def test_light_modules_do_not_load_numba(module):
    """``import lumitexel`` and ``lumitexel --help`` load neither numba nor scipy."""
    import subprocess

    code = f"import sys, {module}; print('numba' in sys.modules, 'scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()  # fmt: skip
    assert out == ["False", "False"]


def test_every_benchmark_help_text_formats():
    """argparse formats each help text with ``%``: a bare ``%`` (e.g. ``row % K``) makes
    ``--help`` raise ValueError.  Every ``help=`` string constant of every benchmark
    script must survive the same formatting."""
    fields = {"default": 0, "prog": "x", "dest": "x", "type": None, "choices": None,
              "metavar": None, "required": False, "nargs": None, "const": None,
              "option_strings": []}  # fmt: skip
    checked = 0
    for path in sorted((SRC.parents[1] / "benchmarks").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not (
                isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument"
            ):
                continue
            for kw in node.keywords:
                if kw.arg == "help" and isinstance(kw.value, ast.Constant):
                    try:
                        kw.value.value % fields
                    except (ValueError, KeyError, TypeError) as exc:
                        pytest.fail(f"{path.name}:{kw.value.lineno}: help text {exc}")
                    checked += 1
    assert checked > 30  # 43 when written
