import numpy as np
import pytest

from lumitexel import InputError, LumitexelSet, tangent_frame, to_local
from lumitexel.lumitexels import REQUIRED


def test_tangent_frame_orthonormal_right_handed():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(1000, 3))
    n = np.vstack([n, [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 1e-9]]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t, b = tangent_frame(n)
    for a, c in ((t, b), (t, n), (b, n)):
        np.testing.assert_allclose(np.einsum("ij,ij->i", a, c), 0.0, atol=1e-12)
    for a in (t, b):
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(t, b), n, atol=1e-12)


def test_tangent_frame_continuous_in_upper_hemisphere():
    # a small change of the normal gives a small change of the frame (away from z = 0)
    rng = np.random.default_rng(1)
    n = rng.normal(size=(500, 3))
    n[:, 2] = np.abs(n[:, 2]) + 0.2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    m = n + 1e-6 * rng.normal(size=n.shape)
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    t0, b0 = tangent_frame(n)
    t1, b1 = tangent_frame(m)
    assert np.max(np.linalg.norm(t1 - t0, axis=1)) < 1e-4
    assert np.max(np.linalg.norm(b1 - b0, axis=1)) < 1e-4


def test_to_local_maps_normal_to_z():
    rng = np.random.default_rng(2)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(to_local(n, n), np.tile([0.0, 0.0, 1.0], (50, 1)), atol=1e-12)
    d = rng.normal(size=(50, 3))
    loc = to_local(d, n)
    np.testing.assert_allclose(np.linalg.norm(loc, axis=1), np.linalg.norm(d, axis=1))
    np.testing.assert_allclose(loc[:, 2], np.einsum("ij,ij->i", d, n), atol=1e-12)


def test_dtypes_and_counts(small_set):
    s = small_set
    assert s.offsets.dtype == np.int64
    for name in ("position", "normal", "light", "view", "reflectance"):
        assert getattr(s, name).dtype == np.float32
        assert getattr(s, name).flags.c_contiguous
    assert s.n_lumitexels == 300 and s.n_samples == 3000
    assert np.all(s.counts == 10)
    u, v = s.local_directions()
    nrm = np.repeat(s.normal, s.counts, axis=0).astype(np.float64)
    np.testing.assert_allclose(u[:, 2], np.einsum("ij,ij->i", s.light, nrm), atol=1e-6)
    np.testing.assert_allclose(v[:, 2], np.einsum("ij,ij->i", s.view, nrm), atol=1e-6)


def test_save_load_roundtrip(tmp_path, small_set):
    s = small_set
    s.image = np.arange(s.n_samples, dtype=np.int32) % 7
    s.texel = np.random.default_rng(0).random((s.n_lumitexels, 2)).astype(np.float32)
    path = s.save(tmp_path / "set.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set.npz"]  # no temp file left
    with np.load(path) as npz:
        assert set(npz.files) == set(REQUIRED) | {"image", "texel"}
    t = LumitexelSet.load(path)
    for name in ("offsets", "position", "normal", "light", "view", "reflectance", "image", "texel"):
        np.testing.assert_array_equal(getattr(t, name), getattr(s, name))
    assert t.origin is None


def test_subset(small_set):
    idx = np.array([5, 0, 299, 17])
    sub = small_set.subset(idx)
    assert sub.n_lumitexels == 4
    for j, i in enumerate(idx):
        a, b = small_set.offsets[i], small_set.offsets[i + 1]
        c, d = sub.offsets[j], sub.offsets[j + 1]
        np.testing.assert_array_equal(sub.reflectance[c:d], small_set.reflectance[a:b])
        np.testing.assert_array_equal(sub.light[c:d], small_set.light[a:b])
    with pytest.raises(InputError, match="out of range"):
        small_set.subset([300])


def test_select_samples(small_set):
    mask = np.random.default_rng(3).random(small_set.n_samples) < 0.3
    sel, keep = small_set.select_samples(mask)
    # independently: per lumitexel, the masked samples in their order; empty ones dropped
    parts = [(i, small_set.reflectance[small_set.offsets[i] : small_set.offsets[i + 1]][
        mask[small_set.offsets[i] : small_set.offsets[i + 1]]]) for i in range(300)]  # fmt: skip
    parts = [(i, r) for i, r in parts if len(r)]
    np.testing.assert_array_equal(keep, [i for i, _ in parts])
    np.testing.assert_array_equal(sel.counts, [len(r) for _, r in parts])
    np.testing.assert_array_equal(sel.reflectance, np.concatenate([r for _, r in parts]))
    np.testing.assert_array_equal(sel.position, small_set.position[keep])
    with pytest.raises(InputError, match="no sample selected"):
        small_set.select_samples(np.zeros(small_set.n_samples, bool))
    with pytest.raises(InputError, match="mask of shape"):
        small_set.select_samples(mask[:-1])


def _arrays(s):
    return {k: np.array(v) for k, v in s.arrays().items()}


def test_empty_set_rejected():
    z = np.zeros((0, 3), np.float32)
    with pytest.raises(InputError, match="empty"):
        LumitexelSet(offsets=[0], position=z, normal=z, light=z, view=z, reflectance=z)


def test_lumitexel_without_samples_rejected(small_set):
    a = _arrays(small_set)
    a["offsets"][3] = a["offsets"][2]  # lumitexel 2 empty (and 3 gets 20 samples)
    with pytest.raises(InputError, match=r"lumitexel 2 has no samples"):
        LumitexelSet(**a)


def test_nan_reflectance_named(small_set):
    a = _arrays(small_set)
    a["reflectance"][123, 1] = np.nan
    with pytest.raises(InputError, match=r"'reflectance' is not finite at index \[123, 1\]"):
        LumitexelSet(**a)


@pytest.mark.parametrize("block", [1 << 20, 16])
def test_non_unit_direction_named(small_set, block, monkeypatch):
    """The unit test runs in blocks of rows (16: the bad row in a later block, the first
    of two bad rows reported)."""
    import lumitexel.lumitexels as lumitexels_mod

    monkeypatch.setattr(lumitexels_mod, "VALIDATE_BLOCK", block)
    a = _arrays(small_set)
    a["light"][42] *= 1.01
    a["light"][77] *= 1.01
    with pytest.raises(InputError, match=r"'light'\[42\] is not a unit vector"):
        LumitexelSet(**a)
    a = _arrays(small_set)
    a["normal"][7] = 0.0
    with pytest.raises(InputError, match=r"'normal'\[7\]"):
        LumitexelSet(**a)


def test_bad_offsets_and_shapes(small_set):
    a = _arrays(small_set)
    a["offsets"][10] = a["offsets"][11] + 1
    with pytest.raises(InputError, match="non-decreasing"):
        LumitexelSet(**a)
    a = _arrays(small_set)
    a["view"] = a["view"][:-1]
    with pytest.raises(InputError, match=r"'view' has shape \(2999, 3\)"):
        LumitexelSet(**a)
    a = _arrays(small_set)
    a["offsets"] = a["offsets"] + 1
    with pytest.raises(InputError, match=r"offsets'\[0\] must be 0"):
        LumitexelSet(**a)


def test_load_errors_name_file_and_array(tmp_path, small_set):
    with pytest.raises(InputError, match="no such lumitexel file"):
        LumitexelSet.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="junk.npz: not a readable"):
        LumitexelSet.load(junk)
    a = _arrays(small_set)
    del a["view"]
    np.savez(tmp_path / "noview.npz", **a)
    with pytest.raises(InputError, match=r"noview.npz: missing array\(s\) 'view'"):
        LumitexelSet.load(tmp_path / "noview.npz")
    a = _arrays(small_set)
    a["offsets"] = a["offsets"].astype(np.float64)
    np.savez(tmp_path / "floatoff.npz", **a)
    with pytest.raises(InputError, match="'offsets' has dtype float64"):
        LumitexelSet.load(tmp_path / "floatoff.npz")
    a = _arrays(small_set)
    a["reflectance"][5, 0] = np.inf
    np.savez(tmp_path / "inf.npz", **a)
    with pytest.raises(InputError, match=r"inf.npz: 'reflectance' is not finite at index \[5, 0\]"):
        LumitexelSet.load(tmp_path / "inf.npz")


def test_unknown_array_warns(tmp_path, small_set):
    a = _arrays(small_set)
    a["extra"] = np.zeros(3)
    np.savez(tmp_path / "extra.npz", **a)
    with pytest.warns(UserWarning, match="extra"):
        LumitexelSet.load(tmp_path / "extra.npz")


def test_out_of_range_values_are_refused_not_wrapped(tmp_path, small_set):
    a = _arrays(small_set)
    a["image"] = np.zeros(small_set.n_samples, np.int64)
    a["image"][7] = 2**32 + 5  # int32 would wrap this to 5
    np.savez(tmp_path / "wrap.npz", **a)
    with pytest.raises(
        InputError, match=r"wrap.npz: 'image' is out of the int32 range at index \[7\]"
    ):
        LumitexelSet.load(tmp_path / "wrap.npz")
    a = _arrays(small_set)
    a["reflectance"] = a["reflectance"].astype(np.float64)
    a["reflectance"][3, 2] = 1e300  # float32 overflow: inf, refused without a RuntimeWarning
    np.savez(tmp_path / "big.npz", **a)
    with pytest.raises(InputError, match=r"'reflectance' is not finite at index \[3, 2\]"):
        LumitexelSet.load(tmp_path / "big.npz")
    a = _arrays(small_set)
    a["offsets"] = a["offsets"].astype(np.uint64)
    a["offsets"][-1] = 2**64 - 1
    np.savez(tmp_path / "u64.npz", **a)
    with pytest.raises(InputError, match=r"'offsets' is out of the int64 range at index \[300\]"):
        LumitexelSet.load(tmp_path / "u64.npz")
