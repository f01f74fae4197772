"""lumitexel.files: atomic writes, validated JSON / ``.npy`` reads (what the docstrings promise)."""

import json
import os
import re
import stat

import numpy as np
import pytest

from lumitexel.errors import InputError
from lumitexel.files import atomic_write, load_npy, output_path, read_json, save_npy, write_json


def _current_umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


def test_atomic_write_replaces_and_creates_the_directory(tmp_path):
    target = tmp_path / "a" / "b" / "out.bin"
    assert atomic_write(target, lambda fh: fh.write(b"first")) == target
    assert target.read_bytes() == b"first"
    atomic_write(target, lambda fh: fh.write(b"second, longer"))
    assert target.read_bytes() == b"second, longer"
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.bin"]  # no temp file left


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_interrupted_write_keeps_the_old_content_and_leaves_no_temp_file(tmp_path, exc):
    target = tmp_path / "out.json"
    target.write_bytes(b'{"old": true}')

    def writer(fh):
        fh.write(b'{"new": ')  # half written when the writer fails
        fh.flush()
        raise exc

    with pytest.raises(type(exc)):
        atomic_write(target, writer)
    assert target.read_bytes() == b'{"old": true}'
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_interrupted_first_write_leaves_nothing(tmp_path):
    def writer(fh):
        fh.write(b"partial")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(tmp_path / "new.npy", writer)
    assert list(tmp_path.iterdir()) == []


def test_permissions_follow_the_umask(tmp_path):
    # mkstemp creates 0600; the module promises the usual 0666 & ~umask (what open() gives)
    target = atomic_write(tmp_path / "x.txt", lambda fh: fh.write(b"x"))
    plain = tmp_path / "plain.txt"
    plain.write_bytes(b"x")
    mode = stat.S_IMODE(target.stat().st_mode)
    assert mode == 0o666 & ~_current_umask()
    assert mode == stat.S_IMODE(plain.stat().st_mode)


def test_permissions_follow_a_umask_changed_after_import(tmp_path):
    old = os.umask(0o077)
    try:
        target = atomic_write(tmp_path / "x.txt", lambda fh: fh.write(b"x"))
    finally:
        os.umask(old)
    assert stat.S_IMODE(target.stat().st_mode) == 0o600


def test_json_round_trip(tmp_path):
    obj = {"a": 1, "b": [1.5, -2e-300, None, True], "c": {"d": "ünïcode ✓"}, "e": 2**60}
    path = write_json(tmp_path / "sub" / "x.json", obj)
    assert read_json(path) == obj
    text = path.read_text(encoding="utf-8")
    assert json.loads(text) == obj and "\n  " in text  # indented
    # ``default`` is passed to json.dumps
    write_json(tmp_path / "p.json", {"p": tmp_path}, default=str)
    assert read_json(tmp_path / "p.json") == {"p": str(tmp_path)}
    with pytest.raises(TypeError):
        write_json(tmp_path / "q.json", {"p": tmp_path})
    assert not (tmp_path / "q.json").exists()


def test_read_json_errors_name_the_file(tmp_path):
    missing = tmp_path / "missing.json"
    with pytest.raises(InputError, match=r"missing\.json: not found"):
        read_json(missing)
    bad = tmp_path / "bad.json"
    bad.write_text('{"a": 1,')
    with pytest.raises(InputError, match=r"bad\.json: not valid JSON"):
        read_json(bad)
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError, match=r"binary\.json"):
        read_json(binary)
    for name, text in (("list.json", "[1, 2]"), ("num.json", "3"), ("null.json", "null")):
        (tmp_path / name).write_text(text)
        pattern = re.escape(name) + ": expected a JSON object"
        with pytest.raises(InputError, match=pattern):
            read_json(tmp_path / name)


@pytest.mark.parametrize(
    "array",
    [
        np.arange(12, dtype=np.float32).reshape(3, 4),
        np.array([[np.nan, np.inf], [-0.0, 1e-45]], dtype=np.float64),
        np.arange(10, dtype=np.int64)[::3],  # non-contiguous view
        np.zeros((0, 3), dtype=np.int32),
        np.array([True, False]),
        np.asfortranarray(np.arange(6, dtype=np.uint16).reshape(2, 3)),
    ],
)
def test_save_npy_round_trip(tmp_path, array):
    path = save_npy(tmp_path / "a.npy", array)
    got = load_npy(path)
    assert got.dtype == array.dtype and got.shape == array.shape
    np.testing.assert_array_equal(got, array)
    # the bytes are what numpy itself writes (another reader: np.load)
    np.testing.assert_array_equal(np.load(path), array)
    assert [p.name for p in tmp_path.iterdir()] == ["a.npy"]


def test_load_npy_refuses_pickles_and_names_the_file(tmp_path):
    path = tmp_path / "objects.npy"
    np.save(path, np.array([{"evil": 1}, None], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match=r"objects\.npy: not a readable \.npy file"):
        load_npy(path)
    with pytest.raises(InputError, match=r"nothere\.npy: not found"):
        load_npy(tmp_path / "nothere.npy")
    junk = tmp_path / "junk.npy"
    junk.write_bytes(b"this is not an npy file")
    with pytest.raises(InputError, match=r"junk\.npy"):
        load_npy(junk)
    trunc = tmp_path / "trunc.npy"
    save_npy(trunc, np.arange(100.0))
    trunc.write_bytes(trunc.read_bytes()[:-40])
    with pytest.raises(InputError, match=r"trunc\.npy"):
        load_npy(trunc)


@pytest.mark.parametrize("bad", ["../a", "../../x", "/etc/passwd", "a/b", "a\\b", "..", ".x", "",
                                 "a..b", "x" * 129, "v\x00"])  # fmt: skip
def test_output_path_refuses_names_that_leave_the_directory(tmp_path, bad):
    with pytest.raises(InputError, match="not a valid id"):
        output_path(tmp_path, bad, ".exr")


@pytest.mark.parametrize("good", ["v00", "view_1", "001", "h-03.left", "_x", "x" * 128])
def test_output_path_keeps_safe_names_inside(tmp_path, good):
    path = output_path(tmp_path, good, ".exr")
    assert path == tmp_path / f"{good}.exr" and path.resolve().parent == tmp_path.resolve()


def test_replace_dir_swaps_in_the_new_directory(tmp_path):
    from lumitexel.files import replace_dir

    final, new = tmp_path / "stage", tmp_path / ".stage.partial"
    final.mkdir()
    (final / "a.txt").write_text("old")
    new.mkdir()
    (new / "b.txt").write_text("new")
    assert replace_dir(new, final, old=tmp_path / ".stage.old") == final
    assert sorted(p.name for p in final.iterdir()) == ["b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stage"]
    # a stale old directory from a crash is discarded; a missing target is fine
    (tmp_path / "other.old").mkdir()
    (tmp_path / "tmp2").mkdir()
    replace_dir(tmp_path / "tmp2", tmp_path / "other")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other", "stage"]
