"""The reconstruction report: one self-contained HTML page and ``summary.json``.

What a person checks after a reconstruction (every image is embedded as a PNG data
URI, so the page can be mailed or archived as one file):

- the error chain of Table II (1/C/P/F/NF-RMS) as a table and a bar plot (§11);
- the capture: thumbnails of the input views with their light positions;
- the clustering: an input view rendered with cluster colours (Fig. 8);
- per cluster, the basis BRDFs as a parameter table and as polar plots of the BRDF in
  the plane of incidence for 30° and 60° incidence;
- for some input views photograph, re-rendering and 4x difference side by side with
  the relative RMS (Fig. 12-13), and the same for the held-out views of a virtual
  studio capture (``truth/heldout.json`` beside the capture);
- the normal map: rendered normals of the mesh and of the fitted normal map, and the
  angle between them (Fig. 10);
- samples per lumitexel (histogram) and samples discarded per rule (§5.2);
- seconds and peak memory per stage;
- the viewer: the ``lumitexel view`` command for the model and, with
  ``embed_viewer``, its static bundle in ``viewer/`` beside the page, embedded as an
  iframe (docs/viewer.md).

``summary.json`` carries the same figures, machine-readable.
"""

from __future__ import annotations

import base64
import html
import io
import math
import shlex
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from PIL import Image

from ._version import __version__
from .brdf.lafortune import evaluate_local
from .calibrate.hdr import read_bracket_image
from .capture import load_capture
from .files import atomic_write, read_json, write_json
from .imageio import srgb_encode
from .model import Model
from .projection import SVBRDF
from .refine import MIN_COHERENCE
from .render import ModelRenderer

__all__ = ["write_report"]

_LUMA = np.array([0.2126, 0.7152, 0.0722])
_COLOURS = np.array([
    [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207],
], dtype=np.uint8)  # fmt: skip


def normal_image(normals) -> np.ndarray:
    """8-bit RGB of unit normals (H, W, 3): ``(n + 1) / 2``, white where NaN."""
    img = np.full(normals.shape, 255, np.uint8)
    m = ~np.isnan(normals[..., 0])
    img[m] = np.rint((normals[m] + 1) * 127.5).astype(np.uint8)
    return img


def cluster_image(cluster) -> np.ndarray:
    """8-bit RGB of a cluster AOV (H, W): one colour per cluster, white where NaN."""
    img = np.full(cluster.shape + (3,), 255, np.uint8)
    ok = ~np.isnan(cluster)
    img[ok] = _COLOURS[cluster[ok].astype(int) % len(_COLOURS)]
    return img


def flat_normals(model):
    """The model with its normal map replaced by the mesh normals."""

    flat = np.tile(np.array([0, 0, 1], np.float32), model.normal.shape[:2] + (1,))
    return Model(model.mesh, model.bases, model.weights, model.cluster, flat, model.coverage)


def _uri_png(rgb8) -> str:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb8)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _uri_fig(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=96, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _figure(w=5.0, h=3.0):
    return Figure(figsize=(w, h))


def _img(uri, caption="", width=None) -> str:
    style = f' style="width:{width}px"' if width else ""
    cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
    return f'<figure><img src="{uri}"{style} alt="{html.escape(caption)}">{cap}</figure>'


def _table(header, rows) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def auto_exposure(images) -> float:
    """The exposure that maps the 99th percentile of the non-zero pixels' brightest
    channel, over ``images`` (list of (H, W, 3)), to 0.9."""
    peaks = np.concatenate([np.nan_to_num(im).max(axis=2).ravel() for im in images])
    nz = peaks[peaks > 0]
    return float(0.9 / np.percentile(nz, 99)) if nz.size else 1.0


def tone_map(rgb, exposure=None) -> np.ndarray:
    """8-bit sRGB of linear radiance: ``srgb(clip(exposure L, 0, 1))``, by default with
    :func:`auto_exposure` of the image (the PNGs of ``lumitexel render --png``)."""

    x = np.nan_to_num(np.asarray(rgb, dtype=np.float64))
    e = auto_exposure([x]) if exposure is None else exposure
    return np.rint(srgb_encode(x * e) * 255).astype(np.uint8)


def _object(ref, mask=None):
    return (ref.max(axis=2) > 0) if mask is None else (mask & (ref.max(axis=2) > 0))


def _rel_mae(img, ref, mask=None):
    obj = _object(ref, mask)
    if not obj.any():
        return float("nan")
    return float(np.mean(np.abs(img[obj] - ref[obj])) / np.mean(ref[obj]))


def _rel_rms(img, ref, mask=None):
    obj = _object(ref, mask)
    if not obj.any():
        return float("nan")
    return float(np.sqrt(np.mean((img[obj] - ref[obj]) ** 2) / np.mean(ref[obj] ** 2)))


def _thumb(rgb8, width=220):
    im = Image.fromarray(rgb8)
    if im.width > width:
        im = im.resize((width, max(1, round(im.height * width / im.width))), Image.LANCZOS)
    return np.asarray(im)


def _polar(basis, title):
    fig = _figure(3.2, 2.4)
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_thetamin(-90)
    ax.set_thetamax(90)
    t = np.radians(np.linspace(-89.5, 89.5, 359))
    v = np.stack([np.sin(t), np.zeros_like(t), np.cos(t)], axis=1)
    for k, b in enumerate(basis):
        for ti, ls in ((30.0, "-"), (60.0, "--")):
            a = math.radians(ti)
            u = np.tile([-math.sin(a), 0.0, math.cos(a)], (t.size, 1))
            f = evaluate_local(b.to_params(), u, v) @ _LUMA
            ax.plot(t, f, ls, color=_COLOURS[k % 10] / 255, lw=1,
                    label=f"basis {k}, {ti:.0f}°" if ti == 30.0 else None)  # fmt: skip
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=6)
    ax.legend(fontsize=6, loc="lower left", bbox_to_anchor=(-0.2, -0.25))
    return _uri_fig(fig)


def write_report(work_dir, capture_doc, out_dir, *, views: int = 3, manifests=None,
                 truth_dir=None, heldout=None, svbrdf=None, progress=None,
                 embed_viewer: bool = False) -> dict:  # fmt: skip
    """Write ``report.html`` and ``summary.json`` for a reconstruction work directory.

    Parameters
    ----------
    work_dir : Path
        With ``resample/``, ``cluster/``, ``project/``, optionally ``normals/`` and
        ``model/`` (the pipeline's layout).
    capture_doc : Path
        The (calibrated) capture the reconstruction was made from.
    out_dir : Path
        Where ``report.html`` and ``summary.json`` go.
    views : int
        Input views shown as photograph / re-rendering / difference.
    truth_dir : Path, optional
        A virtual-studio ``truth/`` directory (default: beside ``capture_doc``); its
        ``heldout.json`` views are rendered and compared too.
    heldout : Path, optional
        A ``heldout.json`` of :func:`lumitexel.heldout.heldout_chain` (the pipeline's
        ``heldout/``): its per-stage training and held-out errors go beside the error
        chain (``summary["heldout_chain"]``).
    svbrdf : SVBRDF, optional
        The fit the model was built from (default: ``normals/`` if present, else
        ``project/``); its ``parameters["model_stage"]``, when set, is reported.
    embed_viewer : bool
        Also write the viewer's static bundle to ``out_dir/viewer`` and embed it in the
        page (an iframe); without it the page names the ``lumitexel view`` command only.

    Returns
    -------
    dict
        The summary.
    """
    say = progress or (lambda msg: None)
    work, out = Path(work_dir), Path(out_dir)
    manifests = _manifests(work, manifests)
    cap = load_capture(capture_doc)
    if svbrdf is None:
        normals = work / "normals" / "svbrdf.json"
        svbrdf = SVBRDF.load(work / "normals" if normals.is_file() else work / "project")
    sv = svbrdf
    model = Model.load(work / "model")
    res_summary = read_json(work / "resample" / "lumitexels.summary.json")
    rend = ModelRenderer(model)
    summary = {
        "software": f"lumitexel {__version__}",
        "capture": str(capture_doc),
        "views": len(cap.views),
        "lumitexels": res_summary.get("lumitexels"),
        "samples": res_summary.get("samples"),
        "dropped": res_summary.get("dropped", {}),
        "error_chain": {k: float(v) for k, v in sv.rms.items()},
        "clusters": [int(np.sum(sv.labels == c)) for c in range(len(sv.bases))],
        "texture_size": model.texture_size,
        "coverage": model.to_json()["coverage"],
    }
    sections = []
    say("report: error chain")
    prior = _prior_fit(work / "project" / "svbrdf.json")
    if prior is not None:
        summary["prior_fit"] = prior
    sections.append(_error_chain_section(summary["error_chain"], prior))
    if heldout is not None and Path(heldout).is_file():
        ho = read_json(heldout)
        summary["heldout_chain"] = {k: ho[k] for k in ("split", "stages", "skipped") if k in ho}
        if sv.parameters.get("model_stage"):
            summary["model_stage"] = sv.parameters["model_stage"]
        sections.append(_heldout_chain_section(ho, summary["error_chain"],
                                               summary.get("model_stage")))  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    if embed_viewer:
        say("report: viewer bundle")
    sections.append(viewer_section(work / "model", model, out if embed_viewer else None,
                                   capture=cap))  # fmt: skip
    say("report: capture")
    photos = [cap.read_image(v) for v in cap.views]
    expo = auto_exposure(photos)
    sections.append(_capture_section(cap, photos, expo))
    say("report: clusters")
    v0 = cap.views[0]
    cam0 = cap.cameras[v0.camera]
    res0 = rend.render(cam0, v0.world_to_camera, v0.light.position, v0.light.intensity,
                       aovs=("cluster", "normal"))  # fmt: skip
    cw = sv.parameters.get("clustering") or {}
    summary["cluster_weighting"] = {"weighting": cw.get("weighting", "uniform"),
                                    **({"test": cw["weighting_test"]}
                                       if "weighting_test" in cw else {})}  # fmt: skip
    inc = sv.parameters.get("incidence_choice")
    if inc is not None:  # lobe_incidence auto: the bound and every candidate's error
        summary["lobe_incidence"] = {"value": float(sv.parameters["lobe_incidence"]), **inc}
    if sv.parameters.get("tint"):  # the per-lumitexel tint: its choice, the candidates
        summary["tint"] = dict(sv.parameters["tint"])
    sections.append(_clusters_section(v0, res0["cluster"], summary["clusters"], sv.bases,
                                      summary["cluster_weighting"],
                                      summary.get("lobe_incidence"),
                                      summary.get("tint")))  # fmt: skip
    say("report: re-renderings")
    pick = np.unique(np.linspace(0, len(cap.views) - 1, max(1, views)).round().astype(int))
    chosen = [int(i) for i in pick[: max(views, 0)]]
    rows_html, per_view, _ = _compare(rend, expo, cap, [cap.views[i] for i in chosen],
                                      [photos[i] for i in chosen], "photograph")  # fmt: skip
    summary["input_view_rms"] = per_view
    sections.append(("Input views: photograph, re-rendering, difference", "".join(rows_html)))
    truth = Path(truth_dir or Path(capture_doc).parent / "truth") / "heldout.json"
    if truth.is_file():
        say("report: held-out views")
        sections.append(_heldout_section(rend, expo, load_capture(truth), summary))
    say("report: normals")
    # the mesh normals: the same renderer (its ray-casting scene) with a flat normal map
    n_mesh = rend.with_normal_map(flat_normals(model).normal).render(
        cam0, v0.world_to_camera, v0.light.position, v0.light.intensity, aovs=("normal",)
    )["normal"]
    params = sv.parameters
    if "normal_fit" not in params and (work / "normals" / "svbrdf.json").is_file():
        # the model was built from an earlier stage: report the normal fit that was run
        params = {**SVBRDF.load(work / "normals").parameters, "normals_unused": True}
    filt = model.provenance.get("normal_filter")
    sections.append(_normals_section(n_mesh, res0["normal"], params, summary, filt))
    hist = res_summary.get("samples_per_lumitexel_histogram", [])
    sections.append(_samples_section(hist, summary["dropped"]))
    rounds_doc = work / "refine" / "rounds.json"
    if rounds_doc.is_file():  # the refine stage ran (docs/refine.md)
        refine = read_json(rounds_doc)
        summary["refine"] = refine
        sections.append(_refine_section(refine, len(model.mesh.faces)))
    if "robust" in params:  # the robust fit's left-out fractions (lumitexel.robust)
        summary["robust"] = params["robust"]
    summary["stages"] = {k: {"seconds": m.get("seconds"), "peak_rss_mib": m.get("peak_rss_mib")}
                         for k, m in manifests.items()}  # fmt: skip
    sections.append(_stages_section(summary["stages"]))
    page = _page(summary, capture_doc, len(sv.bases), model.texture_size, sections)
    out.mkdir(parents=True, exist_ok=True)
    data = page.encode()
    atomic_write(out / "report.html", lambda fh: fh.write(data))
    write_json(out / "summary.json", summary)
    return {
        "heldout_rms_mean": summary.get("heldout_rms_mean"),
        "heldout_mae_mean": summary.get("heldout_mae_mean"),
        "input_view_rms_mean": (
            float(np.mean(list(summary["input_view_rms"].values())))
            if summary["input_view_rms"]
            else None
        ),  # report_views = 0
    }


#: the embedded viewer: the bundle is ``viewer/`` beside the page; the pipeline's copy of
#: the page one level up (``work/report.html``) finds it in ``report/viewer/``
_VIEWER_DIRS = ("viewer/", "report/viewer/")


#: longer side of the input photographs in the embedded viewer
VIEWER_PHOTO_SIZE = 256


def viewer_section(model_dir, model, embed_dir=None, capture=None):
    """The report's viewer section: the ``lumitexel view`` command for ``model_dir`` and,
    with ``embed_dir``, the static bundle of ``model`` written to ``embed_dir/viewer``
    (:func:`lumitexel.viewer.export_bundle`; with ``capture``, its photographs at most
    :data:`VIEWER_PHOTO_SIZE` pixels, shown beside the model) and embedded as an iframe.
    The page looks for the bundle beside itself, then in ``report/viewer/`` (a script
    that loads the bundle's ``data/manifest.js`` decides: it works from ``file://`` too).

    Returns ``(title, html)``."""
    cmd = "lumitexel view " + shlex.quote(str(Path(model_dir).resolve()))
    parts = [f"<p>Turn the object and move the light in the browser: "
             f"<code>{html.escape(cmd)}</code> (prints a local URL; <code>--export DIR</code> "
             f"writes a static bundle instead).</p>"]  # fmt: skip
    if embed_dir is not None:
        from .viewer import build_bundle, capture_photos, export_bundle

        photos = [] if capture is None else capture_photos(capture, VIEWER_PHOTO_SIZE)
        export_bundle(build_bundle(model, title=Path(model_dir).resolve().name, photos=photos),
                      Path(embed_dir) / "viewer")  # fmt: skip
        dirs = ", ".join(f'"{d}"' for d in _VIEWER_DIRS)
        parts.append(
            '<p><a id="lumitexel-viewer-link" href="viewer/index.html">open the viewer on its '
            'own page</a></p><iframe id="lumitexel-viewer" title="lumitexel viewer" '
            'width="960" height="540" style="border:1px solid #ccc"></iframe>'
            "<script>(function () { var dirs = [" + dirs + "];"
            ' var frame = document.getElementById("lumitexel-viewer");'
            ' var link = document.getElementById("lumitexel-viewer-link");'
            " function probe(i) { if (i >= dirs.length) return;"
            ' var s = document.createElement("script"); s.src = dirs[i] + "data/manifest.js";'
            ' s.onload = function () { s.remove(); frame.src = dirs[i] + "index.html";'
            ' link.href = dirs[i] + "index.html"; };'
            " s.onerror = function () { s.remove(); probe(i + 1); };"
            " document.head.appendChild(s); } probe(0); })();</script>"
        )
    return ("Viewer", "".join(parts))


def _manifests(work, manifests):
    """``manifests`` completed by the stages' ``manifest.json`` files in ``work``."""
    manifests = dict(manifests or {})
    for st in ("calibrate", "resample", "cluster", "project", "normals", "heldout", "model"):
        mp = work / st / "manifest.json"
        if st not in manifests and mp.is_file():
            manifests[st] = read_json(mp)
    return manifests


def _prior_fit(path) -> dict | None:
    """The projection stage's validated cluster prior and the fit RMS of its regularized
    weights (``parameters.smoothing`` of ``project/svbrdf.json``), when it pulled them."""
    if not Path(path).is_file():
        return None
    sm = (read_json(path).get("parameters") or {}).get("smoothing") or {}
    if not (sm.get("cluster_prior") or sm.get("smoothness")) or "fit_rms" not in sm:
        return None
    return {k: sm[k] for k in ("cluster_prior", "prior_kind", "smoothness", "fit_rms") if k in sm}


def _error_chain_section(chain, prior=None):
    """The error chain of Table II as a table and a bar plot; with a validated cluster
    prior (``prior``) a note that F is the paper's projection and the model's weights fit
    at ``prior["fit_rms"]`` (the NF stage is measured with them)."""
    fig = _figure(4.0, 2.4)
    ax = fig.add_subplot()
    ax.bar([f"{k}-RMS" for k in chain], list(chain.values()), color="#4477aa")
    ax.set_ylabel("RMS (reflectance units)")
    ax.set_title("error chain (Table II)", fontsize=10)
    note = ""
    if prior is not None:
        note = (
            "<p>F-RMS is the paper's independent projection (Table II). The model's weights are "
            f"pulled towards the cluster BRDFs (cluster prior {prior['cluster_prior']:g} "
            f"{html.escape(str(prior.get('prior_kind', '')))}, chosen on held-out views: "
            f"docs/projection.md) and fit the same samples at RMS {prior['fit_rms']:.5f}; "
            "NF-RMS is measured with those weights.</p>"
        )
    return ("Error chain", _table(["", *[f"{k}-RMS" for k in chain]],
                                  [["this capture", *[f"{v:.5f}" for v in chain.values()]]])
            + note + _img(_uri_fig(fig)))  # fmt: skip


def _heldout_chain_section(ho, chain, model_stage=None):
    """Every stage's error on the views (lights) a second fit left out, beside its error
    on the samples it was fitted to (:mod:`lumitexel.heldout`)."""
    if "stages" not in ho:
        return ("Held-out error per stage", f"<p>Not measured: {html.escape(ho['skipped'])}</p>")
    sp = ho["split"]

    def pct(x):
        return "–" if x is None else f"{x:.2%}"

    rows = [[f"{st['stage']}-RMS", st["name"],
             f"{chain[st['stage']]:.5f}" if st["stage"] in chain else "–",
             f"{st['train']['rms']:.5f}", f"{st['heldout']['rms']:.5f}",
             pct(st["train"]["relative_rms"]), pct(st["heldout"]["relative_rms"]),
             pct(st["train"]["relative_mae"]), pct(st["heldout"]["relative_mae"])]
            for st in ho["stages"]]  # fmt: skip
    fig = _figure(4.0, 2.4)
    ax = fig.add_subplot()
    x = np.arange(len(ho["stages"]))
    ax.bar(x - 0.2, [st["train"]["relative_rms"] or 0.0 for st in ho["stages"]], 0.4,
           color="#4477aa", label="fitted samples")  # fmt: skip
    ax.bar(x + 0.2, [st["heldout"]["relative_rms"] or 0.0 for st in ho["stages"]], 0.4,
           color="#ee6677", label="held out")  # fmt: skip
    ax.set_xticks(x, [f"{st['stage']}" for st in ho["stages"]])
    ax.set_ylabel("relative RMS")
    ax.legend(fontsize=7)
    ax.set_title("held-out error per stage", fontsize=10)
    note = (f"<p>A second fit with the same options on {sp['train_samples']} samples, "
            f"without image(s) {', '.join(str(i) for i in sp['heldout_images'])} "
            f"({sp['validation_samples']} held-out samples; {sp['unpredictable_samples']} more "
            "belong to lumitexels with no fitted sample and are not scored). A stage whose "
            "held-out error rises while its fitted error falls overfits.</p>")  # fmt: skip
    if model_stage:
        note += (f"<p><b>The model is built from stage {html.escape(model_stage)}</b> of the "
                 "fit on all samples: its fit predicts the held-out views best "
                 "(<code>--no-select-by-heldout</code>: always the last stage).</p>")  # fmt: skip
    table = _table(["stage", "predicts with", "chain (all samples)", "fitted RMS",
                    "held-out RMS", "fitted rel. RMS", "held-out rel. RMS", "fitted rel. MAE",
                    "held-out rel. MAE"], rows)  # fmt: skip
    return ("Held-out error per stage", note + table + _img(_uri_fig(fig)))


def _capture_section(cap, photos, expo):
    """Thumbnails of the first 12 input views with their light positions."""
    thumbs = "".join(
        _img(_uri_png(_thumb(tone_map(im, expo))),
             f"{v.id}: light at ({', '.join(f'{x:.2f}' for x in v.light.position)})")
        for v, im in list(zip(cap.views, photos, strict=True))[:12]
    )  # fmt: skip
    return (f"Capture ({len(cap.views)} views)", f'<div class="row">{thumbs}</div>')


def _tint_name(c) -> str:
    """``off`` or ``chroma 0``: a tint candidate (mode and prior)."""
    return c["mode"] if c["mode"] == "off" else f"{c['mode']} {c['prior']:g}"


def _clusters_section(view, cluster, counts, bases, weighting=None, incidence=None,
                      tint=None):  # fmt: skip
    """A view in cluster colours (Fig. 8), the clustering's sample weighting (with the
    likelihood test of ``weighting="auto"``), the basis lobes' normal-incidence bound
    chosen by ``lobe_incidence="auto"`` (``incidence``: the value and the choice's record),
    the per-lumitexel diffuse tint (``tint``: :func:`lumitexel.robust.fit_tint`'s record)
    and per cluster its basis BRDFs as a parameter table and polar plots."""
    cimg = cluster_image(cluster)
    legend = "".join(
        f'<span class="sw" style="background:rgb{tuple(int(x) for x in _COLOURS[c % 10])}">'
        f"</span> cluster {c}: {n} lumitexels &nbsp; "
        for c, n in enumerate(counts)
    )
    parts = [_img(_uri_png(_thumb(cimg, 320)), f"view {view.id} in cluster colours"),
             f"<p>{legend}</p>"]  # fmt: skip
    if weighting:
        line = f"sample weighting of the clustering: {html.escape(weighting['weighting'])}"
        ll = (weighting.get("test") or {}).get("log_likelihood") or {}
        if ll:
            line += (
                " (weighting auto: log-likelihood per value of the uniform clustering's "
                f"residuals {ll['uniform']:.4f} uniform, {ll['relative']:.4f} relative)"
            )
        parts.append(f"<p>{line}</p>")
    if incidence:
        value = incidence["value"]
        line = ("normal-incidence bound of the basis lobes (lobe_incidence auto): "
                + (f"peak at normal incidence at most {value:g} times the grazing one"
                   if value > 0 else "none"))  # fmt: skip
        cands = incidence.get("candidates") or []
        if cands:
            line += (
                " (validation RMS on held-out images: "
                + ", ".join(f"{c['lobe_incidence']:g}: {c['validation_rms']:.5g}" for c in cands)
                + ")"
            )
        else:
            line += f" (no validation: {html.escape(str(incidence.get('validation', '')))})"
        parts.append(f"<p>{line}</p>")
    if tint:
        mode = tint.get("mode", "off")
        line = (f"per-lumitexel diffuse tint (tint {html.escape(tint.get('requested', ''))}): "
                + (f"{mode}, prior {tint['prior']:g}" if mode != "off" else "none"))  # fmt: skip
        cands = tint.get("candidates") or []
        if cands:
            line += (
                " (validation RMS on held-out images: "
                + ", ".join(_tint_name(c) + f": {c['validation_rms']:.5g}" for c in cands)
                + ")"
            )  # fmt: skip
        elif tint.get("note"):
            line += f" ({html.escape(tint['note'])})"
        if tint.get("spread"):
            line += "; spread of the tint per channel " + ", ".join(
                f"{x:.3f}" for x in tint["spread"])  # fmt: skip
        parts.append(f"<p>{line}</p>")
    for c, basis in enumerate(bases):
        rows = []
        for k, b in enumerate(basis):
            for lobe in range(b.lobes):
                rows.append([f"{k}" if lobe == 0 else "", ", ".join(f"{x:.4f}" for x in b.rho_d)
                             if lobe == 0 else "", lobe,
                             ", ".join(f"{x:.3f}" for x in b.cx[lobe]),
                             ", ".join(f"{x:.3f}" for x in b.cz[lobe]),
                             ", ".join(f"{x:.1f}" for x in b.n[lobe])])  # fmt: skip
        parts.append(f"<h3>cluster {c}</h3><div class='row'>"
                     + _table(["basis", "rho_d (RGB)", "lobe", "Cx", "Cz", "N"], rows)
                     + _img(_polar(basis, f"cluster {c}: f in the plane of incidence"))
                     + "</div>")  # fmt: skip
    return ("Materials (clusters and basis BRDFs)", "".join(parts))


def _compare(rend, expo, doc, views_, images, label):
    """Re-render views, compare with their images: rows of HTML, RMS and MAE per view."""
    rows, rms, mae = [], {}, {}
    for v, ref in zip(views_, images, strict=True):
        got = rend.render(doc.cameras[v.camera], v.world_to_camera, v.light.position,
                          v.light.intensity)["radiance"]  # fmt: skip
        mask = None
        if v.mask is not None:  # photographs: only the object's pixels count
            mask = read_bracket_image(v.mask).max(axis=2) > 0
        rms[v.id], mae[v.id] = _rel_rms(got, ref, mask), _rel_mae(got, ref, mask)
        rows.append(
            "<div class='row'>"
            + _img(_uri_png(_thumb(tone_map(ref, expo))), f"{v.id}: {label}")
            + _img(
                _uri_png(_thumb(tone_map(got, expo))),
                f"re-rendering (relative RMS {rms[v.id]:.2%})",
            )  # fmt: skip
            + _img(_uri_png(_thumb(tone_map(4 * np.abs(got - ref), expo))), "4x |difference|")
            + "</div>"
        )
    return rows, rms, mae


def _heldout_section(rend, expo, held, summary):
    """The held-out views of a virtual-studio capture compared like the input views
    (their RMS and MAE go into ``summary``)."""
    rows_html, per_view, mae = _compare(rend, expo, held, held.views,
                                        [held.read_image(v) for v in held.views],
                                        "true image (held out)")  # fmt: skip
    summary["heldout_rms"] = per_view
    summary["heldout_rms_mean"] = float(np.mean(list(per_view.values())))
    summary["heldout_mae"] = mae
    summary["heldout_mae_mean"] = float(np.mean(list(mae.values())))
    return ("Held-out views (not in the capture)", "".join(rows_html))


def _normals_section(n_mesh, n_fit, parameters, summary, normal_filter=None):
    """Mesh normals, fitted normal map and the angle between them (Fig. 10); the angle's
    statistics and the normal fit's counts go into ``summary`` (and the model's normal
    filter, its ``provenance.normal_filter``, into ``summary["normal_filter"]``)."""
    ang = np.degrees(np.arccos(np.clip(np.sum(n_mesh * n_fit, axis=2), -1, 1)))
    okn = ~np.isnan(ang)

    amax = max(float(np.percentile(ang[okn], 99)), 1e-3) if okn.any() else 1.0
    aimg = np.full(ang.shape + (3,), 255, np.uint8)
    aimg[okn] = np.rint(np.clip(ang[okn] / amax, 0, 1)[:, None] * [[255, 60, 0]]).astype(np.uint8)
    summary["normal_deviation_deg"] = {
        "mean": float(ang[okn].mean()) if okn.any() else 0.0,
        "p99": float(np.percentile(ang[okn], 99)) if okn.any() else 0.0,
    }
    nf = dict(parameters.get("normal_fit") or {})
    nfc = parameters.get("normal_fit_clustering")
    if nfc:
        nf["clustering_normals"] = nfc["normals"]
    note = ""
    if nf:
        summary["normal_fit"] = nf
        note = (f"<p>{nf.get('iterations', 1)} round(s) of normal fit; lumitexels fitted "
                f"{nf.get('fitted', 0)}, kept at the mesh normal {nf.get('kept', 0)}, too few "
                f"samples {nf.get('few_samples', 0)}"
                + (f", fit failed (start normal kept) {nf['failed']}" if nf.get("failed") else "")
                + (f"; materials clustered under the {html.escape(nf['clustering_normals'])} "
                   "normals" if "clustering_normals" in nf else "")
                + ".</p>")  # fmt: skip
        if normal_filter:
            summary["normal_filter"] = normal_filter
            sigma = float(normal_filter.get("sigma", 0.0))
            how = normal_filter.get("chosen_by", "")
            cands = normal_filter.get("candidates") or []
            note += ("<p>The model's normal map: "
                     + (f"filtered over the surface with a Gaussian of {sigma:g} lumitexel "
                        "spacings" if sigma > 0 else "each texel's own fitted normal (no "
                        "filter)")
                     + (" (chosen by held-out views; validation relative RMS "
                        + ", ".join(f"{c['sigma']:g}: {c['validation_relative_rms']:.4f}"
                                    for c in cands) + ")" if how == "validation" and cands
                        else f" ({html.escape(how)})" if how else "")
                     + ".</p>")  # fmt: skip
        if parameters.get("normals_unused"):
            nf["used_by_model"] = False
            note += ("<p>The model does not use the fitted normal map: the fit without it "
                     "predicts the held-out views better (see the held-out error per stage); "
                     "the map shown is the model's, the mesh normals.</p>")  # fmt: skip
    return ("Normal map (before / after, Fig. 10)", note + "<div class='row'>"
            + _img(_uri_png(_thumb(normal_image(n_mesh), 300)), "mesh normals")
            + _img(_uri_png(_thumb(normal_image(n_fit), 300)), "fitted normal map")
            + _img(_uri_png(_thumb(aimg, 300)),
                   f"angle between them, 0 to {amax:.1f}° "
                   f"(mean {summary['normal_deviation_deg']['mean']:.2f}°)")
            + "</div>")  # fmt: skip


def _samples_section(hist, dropped):
    """Histogram of samples per lumitexel and samples discarded per rule (§5)."""
    fig = _figure(4.2, 2.4)
    ax = fig.add_subplot()
    ax.bar(np.arange(len(hist)), hist, color="#66aa55")
    ax.set_xlabel("samples per lumitexel")
    ax.set_ylabel("lumitexels")
    fig2 = _figure(4.2, 2.4)
    ax2 = fig2.add_subplot()
    ax2.barh(list(dropped), list(dropped.values()), color="#cc6677")
    ax2.set_xlabel("samples discarded")
    return ("Samples (§5)", "<div class='row'>" + _img(_uri_fig(fig))
            + _img(_uri_fig(fig2)) + "</div>")  # fmt: skip


def _refine_section(refine: dict, model_faces: int):
    """The refine stage's rounds (``refine/rounds.json``): coherence of the fitted
    normals' deviation, whether the mesh was displaced, its size and heights."""
    rows = []
    for k, r in enumerate(refine.get("rounds", [])):
        rho = r.get("coherence")
        shown = r.get("displaced", True)
        mesh = ["", "", "", ""]
        if shown:
            mesh = [r["levels"], r["faces"], f"{r['height_rms']:.3g} / {r['height_max']:.3g}",
                    f"{r['residual_before']:.3g} -> {r['residual_after']:.3g}"]  # fmt: skip
        rows.append([k + 1, "" if rho is None else f"{rho:.3f}", r.get("pairs", ""),
                     "yes" if shown else "no", *mesh])  # fmt: skip
    kept = refine.get("refined", True)
    text = (f"<p>The model's mesh: {'the refined one' if kept else 'the scan'} "
            f"({model_faces} faces). A round displaces the mesh only where the fitted "
            "normals' deviation from it is coherent between neighbouring texels (relief, "
            f"not noise: coherence at least {MIN_COHERENCE}).</p>")  # fmt: skip
    return ("Geometry refinement", text + _table(
        ["round", "coherence", "texel pairs", "displaced", "subdivisions", "faces",
         "heights RMS / max", "edge residual"], rows))  # fmt: skip


def _stages_section(stages):
    """Seconds and peak memory per stage."""
    return ("Time and memory per stage", _table(
        ["stage", "seconds", "peak RSS of the process so far (MiB)"],
        [[k, v["seconds"], v["peak_rss_mib"]] for k, v in stages.items()]))  # fmt: skip


def _page(summary, capture_doc, clusters, texture_size, sections) -> str:
    """The self-contained HTML page of the ``(title, html)`` sections."""
    body = "".join(f"<h2>{html.escape(t)}</h2>{c}" for t, c in sections)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>lumitexel reconstruction report</title>
<style>
body{{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}}
table{{border-collapse:collapse;margin:.5em 1em .5em 0}}
td,th{{border:1px solid #ccc;padding:2px 8px;font-size:13px;text-align:right}}
figure{{display:inline-block;margin:4px;vertical-align:top}}
figcaption{{font-size:12px;color:#555;max-width:320px}}
.row{{display:flex;flex-wrap:wrap;align-items:flex-start}}
.sw{{display:inline-block;width:12px;height:12px}}
</style></head><body>
<h1>lumitexel reconstruction report</h1>
<p>{html.escape(summary["software"])} &middot; capture {html.escape(str(capture_doc))}
&middot; {summary["lumitexels"]} lumitexels, {summary["samples"]} samples
&middot; {clusters} clusters &middot; texture {texture_size}&sup2;</p>
{body}
</body></html>
"""
