"""Small file helpers: atomic writes and validated reads of JSON and ``.npy`` files."""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = [
    "SAFE_ID",
    "atomic_write",
    "check_id",
    "load_npy",
    "output_path",
    "read_json",
    "replace_dir",
    "save_npy",
    "write_json",
]

#: Identifiers that become file names (view ids): a letter, digit or ``_`` first, then
#: letters, digits, ``_``, ``-`` and ``.``; no separators, no ``..``, at most 128.
SAFE_ID = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")


def check_id(value, where: str) -> str:
    """``value`` if it is a safe identifier (:data:`SAFE_ID`), else :class:`InputError`
    naming ``where``.  Identifiers checked here can be used as file names."""
    if not isinstance(value, str) or not SAFE_ID.fullmatch(value) or ".." in value:
        raise InputError(
            f"{where}: {value!r} is not a valid id (letters, digits, '_', '-', '.'; "
            "starting with a letter, digit or '_'; no '..'; at most 128 characters)"
        )
    return value


def output_path(directory, name: str, suffix: str = "") -> Path:
    """``directory / (name + suffix)``, refusing any ``name`` that would leave
    ``directory`` (separators, ``..``, absolute paths; see :func:`check_id`).

    Every output file named after user data (view ids) is built through this helper.
    """
    directory = Path(directory)
    check_id(name, f"output name in {directory}")
    path = directory / f"{name}{suffix}"
    if path.resolve().parent != directory.resolve():
        raise InputError(f"{path}: refusing to write outside {directory}")
    return path


def _create_temp(directory: Path, name: str) -> tuple[int, str]:
    """Open a new temporary file beside ``name`` with mode ``0o666`` less the *current*
    umask (as :func:`open` would; ``mkstemp`` makes 0600)."""
    for _ in range(100):
        tmp = directory / f".{name}.{secrets.token_hex(6)}.tmp"
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), str(tmp)
        except FileExistsError:
            continue
    raise FileExistsError(f"{directory}: cannot create a temporary file for {name}")


def atomic_write(path, write: Callable) -> Path:
    """Call ``write(fh)`` on a temporary file beside ``path``, then rename it over ``path``.

    An interrupted write never leaves a truncated file; the directory is created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temp(path.parent, path.name)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def replace_dir(tmp, path, old=None) -> Path:
    """Put the finished directory ``tmp`` in the place of ``path`` (which may exist): the
    old one is renamed to ``old`` (default ``path.old``) first and removed after, so that
    a crash leaves either the old or the new directory in place (and at most the ``old``
    one to discard)."""
    tmp, path = Path(tmp), Path(path)
    old = path.with_name(path.name + ".old") if old is None else Path(old)
    if old.exists():
        shutil.rmtree(old)
    if path.exists():
        path.rename(old)
    tmp.rename(path)
    if old.exists():
        shutil.rmtree(old)
    return path


def save_npy(path, array) -> Path:
    """Write one array as ``.npy``, atomically."""
    arr = np.asarray(array)
    return atomic_write(path, lambda fh: np.save(fh, arr))


def write_json(path, obj, *, default=None) -> Path:
    """Write ``obj`` as indented JSON (UTF-8), atomically (:func:`atomic_write`).

    ``default`` is passed to :func:`json.dumps` (e.g. ``str`` for paths).
    """
    text = json.dumps(obj, indent=2, default=default).encode()
    return atomic_write(path, lambda fh: fh.write(text))


def read_json(path) -> dict:
    """Parse a JSON object; errors name the file."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise InputError(f"{path}: expected a JSON object")
    return obj


def load_npy(path) -> np.ndarray:
    """Load a ``.npy`` file without pickles; errors name the file."""
    path = Path(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(f"{path}: not found") from None
    except MemoryError:
        raise InputError(f"{path}: declares an array too large to allocate") from None
    except Exception as exc:  # numpy's header parser raises many kinds (Value, EOF, Syntax..)
        raise InputError(f"{path}: not a readable .npy file ({exc!r})") from None
    if not isinstance(arr, np.ndarray):  # an .npz archive under a .npy name
        arr.close()
        raise InputError(f"{path}: expected a .npy array, got an .npz archive")
    return arr
