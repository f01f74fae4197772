"""lumitexel.report: the documented tone-mapping formulas, the AOV images, and one end-to-end
``write_report`` whose summary is recomputed independently (svbrdf.json, labels.npy, the
lumitexel file, and EXRs rendered by ``lumitexel render`` read back with OpenEXR)."""

import base64
import io
import json
from html.parser import HTMLParser

import numpy as np
import pytest

from lumitexel.report import auto_exposure, cluster_image, normal_image, tone_map, write_report


def _srgb_encode(x):
    """IEC 61966-2-1 sRGB transfer function (written out, not the module's)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _srgb_decode(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_auto_exposure_maps_p99_of_the_brightest_channel_to_0_9():
    # peaks 1..100 spread over two images, with zeros and NaNs (which do not count)
    peaks = np.arange(1.0, 101.0)
    rng = np.random.default_rng(0)
    imgs = []
    for part in (peaks[:37], peaks[37:]):
        im = np.zeros((len(part) + 5, 1, 3))
        im[: len(part), 0, :] = part[:, None] * rng.uniform(0.1, 1.0, (len(part), 3))
        im[np.arange(len(part)), 0, rng.integers(0, 3, len(part))] = part  # the brightest
        im[len(part), 0, 1] = np.nan
        imgs.append(im)
    # numpy's default (linear) percentile of 1..100 at 99 %: 1 + 0.99 * 99 = 99.01
    assert auto_exposure(imgs) == pytest.approx(0.9 / 99.01, rel=1e-12)
    assert auto_exposure([np.zeros((4, 4, 3))]) == 1.0  # nothing lit: exposure 1
    assert auto_exposure([np.full((2, 2, 3), np.nan)]) == 1.0


def test_tone_map_is_srgb_of_the_clipped_exposed_radiance():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 2.0, (40, 30, 3))
    x[0, 0] = [0.0, 1e-4, 0.0031308]  # both branches of the transfer function
    x[0, 1] = [-1.0, np.nan, 5.0]  # clipped; NaN as 0
    got = tone_map(x, exposure=0.7)
    assert got.dtype == np.uint8 and got.shape == x.shape
    want = np.rint(_srgb_encode(np.nan_to_num(x) * 0.7) * 255)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got[0, 1], [0, 0, 255])
    # known values: linear 0.5 -> sRGB 0.7354 -> 188; 0.18 (mid grey) -> 118
    np.testing.assert_array_equal(
        tone_map(np.array([[[0.5, 0.18, 1.0]]]), 1.0), [[[188, 118, 255]]]
    )
    # decoding the 8-bit value gives back the linear value within half a code step
    lin = np.clip(x * 0.7, 0, 1)[1:]
    c = got[1:] / 255.0
    lo, hi = _srgb_decode(np.clip(c - 0.5 / 255, 0, 1)), _srgb_decode(np.clip(c + 0.5 / 255, 0, 1))
    assert np.all((lin >= lo - 1e-12) & (lin <= hi + 1e-12))


def test_tone_map_default_exposure_is_auto_exposure_of_the_image():
    rng = np.random.default_rng(2)
    x = rng.gamma(2.0, 0.3, (50, 50, 3))
    x[:5] = 0.0
    e = auto_exposure([x])
    np.testing.assert_array_equal(tone_map(x), tone_map(x, e))
    # the p99 brightest-channel pixel lands at 0.9 before the transfer function
    peak = x.max(axis=2)
    p99 = np.percentile(peak[peak > 0], 99)
    assert e * p99 == pytest.approx(0.9, rel=1e-12)
    # after exposure about 1 % of the lit pixels clip to 1 (brightest channel >= 1/0.9 p99)
    frac = np.mean(e * peak[peak > 0] >= 1.0)
    assert 0.0 < frac < 0.01


def test_normal_image_known_values():
    n = np.array(
        [
            [[0, 0, 1.0], [1.0, 0, 0], [0, -1.0, 0]],
            [[np.nan, np.nan, np.nan], [0.6, 0.0, 0.8], [-1.0, 0, 0]],
        ]
    )
    img = normal_image(n)
    assert img.dtype == np.uint8 and img.shape == (2, 3, 3)
    # (n + 1) / 2 * 255 rounded: 0 -> 127.5 -> 128 (round half to even), 1 -> 255, -1 -> 0
    np.testing.assert_array_equal(img[0, 0], [128, 128, 255])
    np.testing.assert_array_equal(img[0, 1], [255, 128, 128])
    np.testing.assert_array_equal(img[0, 2], [128, 0, 128])
    np.testing.assert_array_equal(img[1, 0], [255, 255, 255])  # NaN: white
    np.testing.assert_array_equal(img[1, 1], [204, 128, 230])  # 1.6*127.5=204, 1.8*127.5=229.5
    np.testing.assert_array_equal(img[1, 2], [0, 128, 128])


def test_cluster_image_uses_the_tab10_colours_and_white_for_nan():
    from matplotlib import colormaps

    tab10 = np.rint(np.array(colormaps["tab10"].colors) * 255).astype(np.uint8)
    c = np.array([[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], [10, 13, np.nan, 0, 0]])
    img = cluster_image(c)
    assert img.dtype == np.uint8 and img.shape == (3, 5, 3)
    np.testing.assert_array_equal(img[:2].reshape(10, 3), tab10)
    np.testing.assert_array_equal(img[2, 0], tab10[0])  # colours repeat after 10
    np.testing.assert_array_equal(img[2, 1], tab10[3])
    np.testing.assert_array_equal(img[2, 2], [255, 255, 255])


# ---------------------------------------------------------------- end to end (slow)
@pytest.fixture(scope="module")
def reconstruction(tmp_path_factory):
    """A tiny studio sphere reconstructed by the pipeline (as in test_pipeline)."""
    from lumitexel.cli import main
    from lumitexel.pipeline import ReconstructConfig, reconstruct

    tmp = tmp_path_factory.mktemp("report")
    cap = tmp / "cap"
    assert main(["synth", "sphere", "-o", str(cap), "--views", "12", "--resolution", "128", "96",
                 "--materials", "2", "--heldout", "2", "-q"]) == 0  # fmt: skip
    work = tmp / "w"
    # refine_rounds 0: the report's tests (the default's refine stage: test_pipeline.py)
    reconstruct(cap, work, ReconstructConfig(materials=2, texture_size=64, report_views=2,
                                             refine_rounds=0))  # fmt: skip
    return cap, work


def _read_exr(path):
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGB" in ch:
            return np.asarray(ch["RGB"].pixels, dtype=np.float64)
        return np.stack([np.asarray(ch[c].pixels, dtype=np.float64) for c in "RGB"], axis=2)


def _rel_errors(got, ref):
    """Relative RMS and MAE over the object's pixels (any channel of the reference lit)."""
    obj = ref.max(axis=2) > 0
    d, r = got[obj] - ref[obj], ref[obj]
    return np.sqrt(np.sum(d**2) / np.sum(r**2)), np.sum(np.abs(d)) / np.sum(r)


class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs, self.headings, self._h2 = [], [], False

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.srcs.append(dict(attrs)["src"])
        self._h2 = tag == "h2"

    def handle_data(self, data):
        if self._h2:
            self.headings.append(data)
            self._h2 = False


@pytest.mark.slow
def test_write_report_summary_matches_an_independent_recomputation(reconstruction, tmp_path):
    from PIL import Image

    from lumitexel import LumitexelSet
    from lumitexel.cli import main

    cap, work = reconstruction
    out = tmp_path / "rep"
    ret = write_report(work, cap / "capture.json", out, views=2, embed_viewer=True)
    summary = json.loads((out / "summary.json").read_text())
    assert ret["heldout_rms_mean"] == summary["heldout_rms_mean"]
    per_view = list(summary["input_view_rms"].values())
    assert ret["input_view_rms_mean"] == pytest.approx(np.mean(per_view), rel=1e-15)

    # the error chain is the normal stage's svbrdf.json, the clusters its labels
    sv = json.loads((work / "normals" / "svbrdf.json").read_text())
    assert summary["error_chain"] == sv["rms"]
    assert list(summary["error_chain"]) == ["1", "C", "P", "F", "NF"]
    labels = np.load(work / "normals" / "labels.npy")
    assert summary["clusters"] == np.bincount(labels, minlength=2).tolist()
    # the clustering's sample weighting, as the cluster stage wrote it
    clus = json.loads((work / "cluster" / "clusters.json").read_text())
    assert summary["cluster_weighting"]["weighting"] == clus["parameters"]["weighting"]
    lt = LumitexelSet.load(work / "resample" / "lumitexels.npz")
    assert summary["lumitexels"] == lt.n_lumitexels == labels.size
    assert summary["samples"] == lt.n_samples
    assert summary["texture_size"] == 64
    capdoc = json.loads((cap / "capture.json").read_text())
    assert summary["views"] == len(capdoc["views"])
    # the validated cluster prior's fit error, where it pulled the weights: recomputed from
    # the projection stage's weights (SVBRDF.rms_error, a pass of its own)
    from lumitexel.projection import SVBRDF

    proj = json.loads((work / "project" / "svbrdf.json").read_text())["parameters"]
    sm = proj.get("smoothing") or {}
    if sm.get("cluster_prior"):
        fit = SVBRDF.load(work / "project").rms_error(lt)
        assert summary["prior_fit"]["fit_rms"] == pytest.approx(fit, rel=1e-9)
        assert summary["prior_fit"]["cluster_prior"] == sm["cluster_prior"]
    else:
        assert "prior_fit" not in summary
    nf = summary["normal_fit"]
    assert nf["fitted"] + nf["kept"] + nf["few_samples"] == lt.n_lumitexels

    # held-out and input-view errors, recomputed from EXRs written by `lumitexel render`
    # and read back with OpenEXR: float32 images, so agreement to ~1e-6 relative
    held = json.loads((cap / "truth" / "heldout.json").read_text())
    rend = tmp_path / "rend"
    assert main(["render", str(work / "model"), "--capture", str(cap / "truth" / "heldout.json"),
                 "-o", str(rend), "-q"]) == 0  # fmt: skip
    assert set(summary["heldout_rms"]) == {v["id"] for v in held["views"]}
    for v in held["views"]:
        ref = _read_exr(cap / "truth" / v["image"])
        rms, mae = _rel_errors(_read_exr(rend / f"{v['id']}.exr"), ref)
        assert summary["heldout_rms"][v["id"]] == pytest.approx(rms, rel=1e-5)
        assert summary["heldout_mae"][v["id"]] == pytest.approx(mae, rel=1e-5)
    assert summary["heldout_rms_mean"] == pytest.approx(
        np.mean(list(summary["heldout_rms"].values())), rel=1e-15
    )
    # views=2 of 12: the first and the last view
    ids = [v["id"] for v in capdoc["views"]]
    assert list(summary["input_view_rms"]) == [ids[0], ids[-1]]
    rend2 = tmp_path / "rend2"
    assert main(["render", str(work / "model"), "--capture", str(cap / "capture.json"),
                 "--view", ids[0], "--view", ids[-1], "-o", str(rend2), "-q"]) == 0  # fmt: skip
    for v in (capdoc["views"][0], capdoc["views"][-1]):
        rms, _ = _rel_errors(_read_exr(rend2 / f"{v['id']}.exr"), _read_exr(cap / v["image"]))
        assert summary["input_view_rms"][v["id"]] == pytest.approx(rms, rel=1e-5)

    # the page: every figure an embedded PNG that decodes, the sections in order
    parser = _Images()
    parser.feed((out / "report.html").read_text(encoding="utf-8"))
    assert len(parser.srcs) >= 15
    for src in parser.srcs:
        head, data = src.split(",", 1)
        assert head == "data:image/png;base64"
        with Image.open(io.BytesIO(base64.b64decode(data))) as im:
            im.verify()
    assert parser.headings[0] == "Error chain"
    for h in ("Held-out views (not in the capture)", "Normal map (before / after, Fig. 10)",
              "Time and memory per stage", "Viewer"):  # fmt: skip
        assert h in parser.headings
    # the viewer: its command for this model, and the embedded static bundle
    text = (out / "report.html").read_text(encoding="utf-8")
    assert f"lumitexel view {(work / 'model').resolve()}" in html_unescape(text)
    assert '<iframe id="lumitexel-viewer"' in text
    manifest = (out / "viewer" / "data" / "manifest.js").read_text()
    assert '"texture_size": 64' in manifest and (out / "viewer" / "index.html").is_file()
    # with the capture's photographs (12 views of 128 x 96: at most 256, so as they are)
    assert manifest.count('"blob": "photo') == 12 and '"width": 128' in manifest
    assert (out / "viewer" / "data" / "photo11.js").is_file()
    _embedded_photo_matches_the_renderer(out, work, cap / "capture.json", ids[-1])


def _embedded_photo_matches_the_renderer(out, work, capture_doc, vid):
    """In Chromium, the report's embedded viewer shows studio view ``vid`` beside the
    model seen from its camera under its light: the model pane within 2 % of
    ``ModelRenderer`` for that view (over every pixel the CPU ray hits), the photo pane
    the photograph tone-mapped (within 1 of 255)."""
    from test_viewer import _browser, _launch

    from lumitexel.capture import load_capture
    from lumitexel.model import Model
    from lumitexel.render import ModelRenderer

    cap = load_capture(capture_doc)
    v = next(x for x in cap.views if x.id == vid)
    camera = cap.cameras[v.camera]
    res = ModelRenderer(Model.load(work / "model")).render(
        camera, v.world_to_camera, v.light.position, v.light.intensity, aovs=("normal",)
    )
    ref, hit = res["radiance"], np.isfinite(res["normal"]).all(axis=2)
    h, w = ref.shape[:2]
    sync_playwright = _browser()
    with sync_playwright() as p:
        browser = _launch(p)
        pg = browser.new_page(viewport={"width": 1000, "height": 700})
        pg.goto((out / "report.html").as_uri())
        pg.wait_for_function("document.getElementById('lumitexel-viewer').src !== ''",
                             timeout=20000)  # fmt: skip
        frame = next(f for f in pg.frames if f.url.split("#")[0].endswith("index.html"))
        frame.wait_for_function("window.lumitexel && (window.lumitexel.ready || "
                                "window.lumitexel.error)", timeout=30000)  # fmt: skip
        assert frame.evaluate("window.lumitexel.error") is None
        frame.evaluate(f"location.hash = 'exposure=2&ui=0&photo={vid}'")
        frame.wait_for_function(f"window.lumitexel.photoShown === '{vid}'", timeout=20000)
        lin = np.frombuffer(base64.b64decode(frame.evaluate("window.lumitexel.renderLinear()")),
                            "<f4").reshape(h, w, 4)  # fmt: skip
        b64 = frame.evaluate("""() => { const c = document.getElementById('photo');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let s = ''; for (let i = 0; i < d.length; i += 32768)
              s += String.fromCharCode.apply(null, d.subarray(i, i + 32768));
            return btoa(s); }""")
        browser.close()
    mad = np.abs(lin[..., :3][hit] - ref[hit]).mean() / ref[hit].mean()
    print(f"\nreport viewer, studio view {vid}: model pane vs ModelRenderer {100 * mad:.2f} %")
    assert mad < 0.02
    assert np.sum((lin[..., 3] > 0) != hit) <= 0.01 * hit.sum()
    got = np.frombuffer(base64.b64decode(b64), np.uint8).reshape(h, w, 4)[..., :3].astype(int)
    photo = cap.read_image(v).astype(np.float16).astype(np.float32)
    assert np.abs(got - tone_map(photo, 2.0).astype(int)).max() <= 1


# ---------------------------------------------------------------- the viewer section
def test_viewer_section_names_the_command_and_embeds_the_bundle(tmp_path):
    """The section names ``lumitexel view MODEL_DIR``; with ``embed_dir`` the static bundle
    is written beside the page and the iframe loads it, from the page's own folder and from
    the pipeline's copy one level up (``work/report.html`` -> ``report/viewer/``), in
    headless Chromium from ``file://`` (skips without Chromium / Playwright)."""
    import shlex

    from test_viewer import _browser, _launch, _model

    from lumitexel.model import Model
    from lumitexel.report import viewer_section
    from lumitexel.viewer import ASSETS

    model = _model(size=32)
    mdir = tmp_path / "my model"
    model.save(mdir)
    title, body = viewer_section(mdir, model)
    assert title == "Viewer"
    assert html_unescape(body).count("lumitexel view " + shlex.quote(str(mdir.resolve()))) == 1
    assert "<iframe" not in body and not (tmp_path / "viewer").exists()

    work = tmp_path / "work"
    out = work / "report"
    out.mkdir(parents=True)
    title, body = viewer_section(mdir, Model.load(mdir), out)
    assert '<iframe id="lumitexel-viewer"' in body
    for name in (*ASSETS, "data/manifest.js", "data/mesh.js", "data/layer0.js"):
        assert (out / "viewer" / name).is_file(), name
    page = f"<!DOCTYPE html><html><head><meta charset='utf-8'></head><body>{body}</body></html>"
    (out / "report.html").write_text(page, encoding="utf-8")
    (work / "report.html").write_text(page, encoding="utf-8")  # the pipeline's copy

    sync_playwright = _browser()
    with sync_playwright() as p:
        browser = _launch(p)
        pg = browser.new_page(viewport={"width": 1000, "height": 700})
        for doc, want in ((out / "report.html", "viewer/index.html"),
                          (work / "report.html", "report/viewer/index.html")):  # fmt: skip
            pg.goto(doc.as_uri())
            pg.wait_for_function("document.getElementById('lumitexel-viewer').src !== ''",
                                 timeout=20000)  # fmt: skip
            src = pg.evaluate("document.getElementById('lumitexel-viewer').getAttribute('src')")
            assert src == want
            frame = next(f for f in pg.frames if f.url.split("#")[0].endswith("index.html"))
            frame.wait_for_function("window.lumitexel && (window.lumitexel.ready || "
                                    "window.lumitexel.error)", timeout=30000)  # fmt: skip
            assert frame.evaluate("window.lumitexel.error") is None
            # the page fills the iframe, and the object is on it
            assert frame.evaluate("window.lumitexel.state.resolution") == [960, 540]
            b64 = frame.evaluate("window.lumitexel.renderLinear()")
            img = np.frombuffer(base64.b64decode(b64), "<f4").reshape(540, 960, 4)
            assert np.mean(img[..., 3] > 0) > 0.02 and img[..., :3].max() > 0
        browser.close()


def html_unescape(s):
    import html

    return html.unescape(s)


def test_report_with_no_input_views(reconstruction, tmp_path):
    """``report_views = 0`` compares no input view: no mean of an empty list (a
    RuntimeWarning, an error under filterwarnings) and none in the summary."""
    cap, work = reconstruction
    ret = write_report(work, cap / "capture.json", tmp_path / "rep", views=0)
    assert ret["input_view_rms_mean"] is None
    summary = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert summary["input_view_rms"] == {}


def test_materials_section_names_the_tint_and_its_candidates():
    """The report's materials section: the tint's choice, every candidate's validation RMS
    and the fitted tint's spread (lumitexel.tint's record)."""
    from lumitexel import Lafortune
    from lumitexel.report import _clusters_section

    class View:
        id = "v0"

    rec = {"requested": "auto", "mode": "diffuse", "prior": 0.0, "spread": [0.05, 0.02, 0.1],
           "candidates": [{"mode": "off", "prior": 0.0, "validation_rms": 0.02},
                          {"mode": "diffuse", "prior": 0.0, "validation_rms": 0.015}]}  # fmt: skip
    b = Lafortune.modified_phong([0.2, 0.2, 0.2], [10.0])
    _, html = _clusters_section(View(), np.zeros((4, 4), np.int32), [16], [[b]], tint=rec)
    assert ("per-lumitexel diffuse tint (tint auto): diffuse, prior 0 (validation RMS on "
            "held-out images: off: 0.02, diffuse 0: 0.015); spread of the tint per channel "
            "0.050, 0.020, 0.100") in html  # fmt: skip
