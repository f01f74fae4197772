"""The chunked Zarr lumitexel store: round trip against the in-memory set, lazy blocks and
gathers against LumitexelSet.subset, the view-by-view resample writer bit-identical to
the in-memory resample, errors naming the store."""

import numpy as np
import pytest
from conftest import make_set

from lumitexel.brdf.lafortune import Lafortune
from lumitexel.capture import load_capture
from lumitexel.cli import main
from lumitexel.errors import InputError
from lumitexel.lumitexels import LumitexelSet
from lumitexel.resample import resample
from lumitexel.store import StoreWriter, open_store, write_store


def _equal_sets(a: LumitexelSet, b: LumitexelSet):
    assert a.arrays().keys() == b.arrays().keys()
    for name, x in a.arrays().items():
        y = getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name


@pytest.fixture(scope="module")
def ragged():
    lt = make_set(Lafortune.modified_phong([0.2, 0.3, 0.1], [15.0]), n=300, k=6, seed=4)
    keep = np.random.default_rng(1).random(lt.n_samples) < 0.7  # ragged sample lists
    sub, _ = lt.select_samples(keep)
    rng = np.random.default_rng(2)
    return LumitexelSet(offsets=sub.offsets, position=sub.position, normal=sub.normal,
                        light=sub.light, view=sub.view, reflectance=sub.reflectance,
                        image=rng.integers(0, 9, sub.n_samples),
                        texel=rng.random((sub.n_lumitexels, 2)),
                        origin=rng.integers(0, 50, (sub.n_lumitexels, 3)))  # fmt: skip


def test_round_trip_blocks_and_take_equal_the_in_memory_set(ragged, tmp_path):
    path = write_store(ragged, tmp_path / "set.zarr", block=37)
    st = open_store(path)
    assert (st.n_lumitexels, st.n_samples, st.block) == (ragged.n_lumitexels,
                                                         ragged.n_samples, 37)  # fmt: skip
    _equal_sets(st.load(), ragged)
    for a, b in st.blocks():
        _equal_sets(st.read(a, b), ragged.subset(np.arange(a, b)))
    idx = np.sort(np.random.default_rng(3).choice(ragged.n_lumitexels, 41, replace=False))
    _equal_sets(st.take(idx), ragged.subset(idx))
    # the per-sample chunks follow the lumitexel blocks: a block reads about two chunks
    chunk = st.arrays["light"].chunks[0]
    assert abs(chunk - 37 * ragged.n_samples / ragged.n_lumitexels) <= 1
    assert not (tmp_path / "set.zarr.partial").exists()
    # the model stage's view: the per-lumitexel arrays alone, equal to the set's
    pts = st.points()
    assert pts.n_lumitexels == ragged.n_lumitexels
    for name in ("position", "normal", "texel", "counts"):
        np.testing.assert_array_equal(getattr(pts, name), getattr(ragged, name))


def test_a_store_read_by_zarr_itself_holds_the_npz_arrays(ragged, tmp_path):
    import zarr

    write_store(ragged, tmp_path / "s.zarr", block=64)
    g = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")
    assert g.attrs["format"] == "lumitexel-store" and g.metadata.zarr_format == 3
    for name, x in ragged.arrays().items():
        assert np.array_equal(g[name][:], x), name


def test_bad_stores_are_refused_with_the_path_and_array(ragged, tmp_path):
    import zarr

    with pytest.raises(InputError, match="no such lumitexel store"):
        open_store(tmp_path / "none.zarr")
    path = write_store(ragged, tmp_path / "b.zarr", block=64)
    g = zarr.open_group(str(path), mode="r+")
    g["light"][5] = [0.0, 0.0, 2.0]
    bad = r"b.zarr \(lumitexels 0:64\).*'light'\[\d+\] is not a unit"
    with pytest.raises(InputError, match=bad):
        open_store(path).read(0, 64)
    g.attrs["format"] = "other"
    with pytest.raises(InputError, match="format 'other'"):
        open_store(path)


def test_writer_orders_view_by_view_samples_as_a_stable_sort(tmp_path):
    rng = np.random.default_rng(0)
    n, views = 50, 4
    w = StoreWriter(tmp_path / "w.zarr", n, block=8)
    all_parts = []
    for j in range(views):
        owner = np.sort(rng.choice(n, rng.integers(5, 40), replace=False))
        d = rng.normal(size=(owner.size, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d[:, 2] = np.abs(d[:, 2])
        parts = (owner, d, d[:, [1, 2, 0]], rng.random((owner.size, 3)),
                 np.full(owner.size, j, np.int32))  # fmt: skip
        all_parts.append(parts)
        w.add_view(j, *parts)
    pos = rng.random((n, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (n, 1))
    st, counts = w.finish(pos, nrm, min_samples=2)
    owner = np.concatenate([p[0] for p in all_parts])
    order = np.argsort(owner, kind="stable")
    c = np.bincount(owner, minlength=n)
    alive = c >= 2
    keep = alive[owner[order]]
    got = st.load()
    assert np.array_equal(counts, c[alive]) and np.array_equal(got.counts, c[alive])
    for k, name in enumerate(("light", "view", "reflectance", "image")):
        ref = np.concatenate([p[k + 1] for p in all_parts])[order][keep]
        assert np.array_equal(getattr(got, name), ref.astype(getattr(got, name).dtype)), name
    assert np.array_equal(got.position, pos[alive].astype(np.float32))
    assert not (tmp_path / "w.zarr.spool").exists()


@pytest.mark.parametrize("sampling", ["texels", "pixels"])
def test_resample_into_a_store_is_bit_identical_to_the_in_memory_set(tmp_path, sampling):
    cap = tmp_path / "cap"
    assert main(["synth", "sphere", "-o", str(cap), "--views", "6", "--resolution", "64", "48",
                 "--materials", "2", "--seed", "3", "-q"]) == 0  # fmt: skip
    capture = load_capture(cap)
    lt, s1 = resample(capture, sampling=sampling, texture_size=48)
    st, s2 = resample(capture, sampling=sampling, texture_size=48, store=tmp_path / "r.zarr",
                      block=29)  # fmt: skip
    assert st.block == 29 and st.n_lumitexels == lt.n_lumitexels > 100
    _equal_sets(st.load(), lt)
    assert s1.to_json() == s2.to_json()


def test_set_appender_writes_consecutive_blocks_as_one_store(ragged, tmp_path):
    """Blocks appended in order (with arrays made for larger bounds and shrunk on close)
    give the store of the whole set; the ids, texels and origins travel along."""
    from lumitexel.store import SetAppender

    names = [k for k in ragged.arrays() if k != "offsets"]
    app = SetAppender(tmp_path / "a.zarr", names, 2 * ragged.n_lumitexels,
                      3 * ragged.n_samples, block=50)  # fmt: skip
    for a in range(0, ragged.n_lumitexels, 71):  # blocks not aligned with the chunks
        app.add(ragged.subset(np.arange(a, min(a + 71, ragged.n_lumitexels))))
    st = open_store(app.close())
    assert (st.n_lumitexels, st.n_samples) == (ragged.n_lumitexels, ragged.n_samples)
    assert not (tmp_path / "a.zarr.partial").exists()
    _equal_sets(st.load(), ragged)
    with pytest.raises(InputError, match="no lumitexel written"):
        SetAppender(tmp_path / "b.zarr", names, 10, 10).close()
