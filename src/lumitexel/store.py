"""The lumitexel set as a chunked Zarr store, read a block of lumitexels at a time
(issue 21; docs/lumitexel-format.md, "Chunked store").

A ``.zarr`` directory (Zarr format 3) holds the arrays of the ``.npz`` interchange file
under the same names, dtypes and shapes: per lumitexel ``offsets`` (n + 1), ``position``,
``normal`` and the optional ``texel`` / ``origin``, chunked by ``block`` lumitexels; per
sample ``light``, ``view``, ``reflectance`` and the optional ``image``, chunked by
``sample_chunk`` samples (``block`` times the mean samples per lumitexel, so that a block
of lumitexels touches about two chunks).  The group's attributes carry ``format``
(``"lumitexel-store"``), ``version`` (1), ``n_lumitexels``, ``n_samples`` and ``block``.

:class:`LumitexelStore` reads ``offsets`` whole ((n + 1) int64, 8 bytes a lumitexel) and
everything else lazily: :meth:`~LumitexelStore.read` gives lumitexels ``a:b`` as a
validated :class:`~lumitexel.lumitexels.LumitexelSet`, reading only the chunks they
lie in; :meth:`~LumitexelStore.take` gathers any list of lumitexels (orthogonal
indexing, again chunk by chunk).

:class:`StoreWriter` builds a store from samples that arrive view by view, as
:func:`lumitexel.resample.resample` makes them (``sink=``), without holding the
samples of all views: each view's samples are appended to a spool (one Zarr group per
view, in the view's owner order), and :meth:`~StoreWriter.finish` then writes the
lumitexel-ordered set block by block, gathering from every view the contiguous run of
samples whose owners fall in the block (each view has at most one sample per point, in
increasing point order) and ordering them by owner with a stable sort, as
:func:`~lumitexel.resample.resample` does for the whole set at once: the arrays are the
same, bit for bit (``tests/test_store.py``).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .files import replace_dir
from .lumitexels import OPTIONAL, REQUIRED, LumitexelSet

__all__ = [
    "BLOCK",
    "LumitexelPoints",
    "LumitexelStore",
    "SetAppender",
    "StoreWriter",
    "open_store",
    "write_store",
]

FORMAT = "lumitexel-store"
VERSION = 1
#: Default lumitexels per chunk of the per-lumitexel arrays (and per read block).
BLOCK = 16384
#: Samples per chunk of a view's spool arrays.
SPOOL_CHUNK = 1 << 16
PER_LUMITEXEL = ("position", "normal", "texel", "origin")
PER_SAMPLE = ("light", "view", "reflectance", "image")
DTYPES = {"offsets": np.int64, "position": np.float32, "normal": np.float32,
          "light": np.float32, "view": np.float32, "reflectance": np.float32,
          "image": np.int32, "texel": np.float32, "origin": np.int32}  # fmt: skip


def _zarr():
    import zarr

    return zarr


def _trailing(name):
    return {**REQUIRED, **OPTIONAL}[name][0]


def _sample_chunk(block, n, s):
    return int(max(1, min(s, round(block * s / max(n, 1)))))


class _Appender:
    """Rows appended to a Zarr array in order, written a whole chunk at a time."""

    def __init__(self, arr):
        self.arr, self.chunk, self.at, self.parts, self.held = arr, arr.chunks[0], 0, [], 0

    def add(self, rows):
        if len(rows):
            self.parts.append(rows)
            self.held += len(rows)
        if self.held >= self.chunk:
            self._write(self.held - self.held % self.chunk)

    def _write(self, count):
        data = np.concatenate(self.parts) if len(self.parts) > 1 else self.parts[0]
        self.arr[self.at : self.at + count] = data[:count]
        self.at += count
        rest = data[count:]
        self.parts, self.held = ([rest] if len(rest) else []), len(rest)

    def close(self, exact: bool = True):
        if self.held:
            self._write(self.held)
        if exact and self.at != self.arr.shape[0]:
            raise RuntimeError(f"{self.arr.name}: wrote {self.at} rows of {self.arr.shape[0]}")


def _create(group, name, rows, chunk):
    tail = _trailing(name)
    return group.create_array(name, shape=(rows, *tail), chunks=(chunk, *tail), dtype=DTYPES[name])


def _new_group(path: Path, n, s, block, names):
    zarr = _zarr()
    g = zarr.open_group(str(path), mode="w")
    g.attrs.update({"format": FORMAT, "version": VERSION, "n_lumitexels": int(n),
                    "n_samples": int(s), "block": int(block)})  # fmt: skip
    schunk = _sample_chunk(block, n, s)
    arrays = {"offsets": g.create_array("offsets", shape=(n + 1,), chunks=(block,),
                                        dtype=np.int64)}  # fmt: skip
    for name in names:
        per_sample = name in PER_SAMPLE
        arrays[name] = _create(g, name, s if per_sample else n, schunk if per_sample else block)
    return g, arrays


def write_store(lumitexels: LumitexelSet, path, block: int = BLOCK) -> Path:
    """Write a set as a chunked store (``path``, a ``.zarr`` directory), block by block.

    Written into ``path.partial`` and renamed into place, so an interrupted write leaves
    no half store at ``path``.
    """
    lt = lumitexels
    path = Path(path)
    block = int(block)
    if block < 1:
        raise InputError(f"block must be >= 1 lumitexels, got {block}")
    tmp = path.with_name(path.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    names = [k for k in lt.arrays() if k != "offsets"]
    _, arrays = _new_group(tmp, lt.n_lumitexels, lt.n_samples, block, names)
    arrays["offsets"][:] = lt.offsets
    for name in names:
        arrays[name][:] = getattr(lt, name)
    replace_dir(tmp, path)
    return path


class SetAppender:
    """Write a store from consecutive sets (blocks of lumitexels, in order; e.g. the two
    sides of a validation split made block by block, :mod:`lumitexel.scaleout`) holding
    at most ``n_max`` lumitexels and ``s_max`` samples in all: the arrays are created with
    those bounds, filled a whole chunk at a time and shrunk to what was written by
    :meth:`close` (which renames ``path.partial`` into place)."""

    def __init__(self, path, names, n_max: int, s_max: int, block: int = BLOCK):
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".partial")
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.names = [k for k in names if k != "offsets"]
        self.group, self.arrays = _new_group(self.tmp, max(int(n_max), 1), max(int(s_max), 1),
                                             int(block), self.names)  # fmt: skip
        self.out = {k: _Appender(a) for k, a in self.arrays.items()}
        self.n = self.s = 0

    def add(self, lumitexels: LumitexelSet):
        """Append the lumitexels of a set (with the arrays ``names``)."""
        lt = lumitexels
        self.out["offsets"].add(lt.offsets[:-1] + self.s)
        for k in self.names:
            self.out[k].add(np.asarray(getattr(lt, k)).astype(DTYPES[k], copy=False))
        self.n += lt.n_lumitexels
        self.s += lt.n_samples

    def close(self) -> Path:
        """Finish the store (the arrays shrunk to what was added) and move it into place."""
        if self.n == 0:
            raise InputError(f"{self.path}: no lumitexel written")
        self.out["offsets"].add(np.array([self.s], dtype=np.int64))
        for app in self.out.values():
            app.close(exact=False)  # the arrays were made for the bounds
        self.arrays["offsets"].resize((self.n + 1,))
        for k in self.names:
            rows = self.s if k in PER_SAMPLE else self.n
            self.arrays[k].resize((rows, *self.arrays[k].shape[1:]))
        self.group.attrs.update({"n_lumitexels": int(self.n), "n_samples": int(self.s)})
        replace_dir(self.tmp, self.path)
        return self.path


@dataclass(frozen=True)
class LumitexelPoints:
    """The per-lumitexel arrays of a set without its samples: what baking a model over
    the atlas reads (:func:`lumitexel.model.build_model`), so a chunked run's model stage
    holds no sample in memory.

    Attributes
    ----------
    position : (n, 3) float32
    normal : (n, 3) float32
    texel : (n, 2) float32 or None
    counts : (n,) int64
        Samples per lumitexel.
    """

    position: np.ndarray
    normal: np.ndarray
    texel: np.ndarray | None
    counts: np.ndarray

    @property
    def n_lumitexels(self) -> int:
        return int(self.counts.size)


class LumitexelStore:
    """A chunked lumitexel store opened for reading (see the module docstring).

    Attributes
    ----------
    path : Path
    offsets : (n + 1,) int64
        Read whole when opened.
    block : int
        Lumitexels per chunk of the per-lumitexel arrays.
    names : list of str
        The arrays present (``offsets`` and the required ones first).
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise InputError(f"{self.path}: no such lumitexel store (a .zarr directory)")
        zarr = _zarr()
        try:
            self.group = zarr.open_group(str(self.path), mode="r")
            attrs = dict(self.group.attrs)
        except Exception as exc:  # not a Zarr group of any kind
            raise InputError(f"{self.path}: not a readable Zarr lumitexel store ({exc})") from exc
        if attrs.get("format") != FORMAT:
            raise InputError(f"{self.path}: format {attrs.get('format')!r}, expected {FORMAT!r}")
        if attrs.get("version") != VERSION:
            raise InputError(f"{self.path}: version {attrs.get('version')!r}, expected {VERSION}")
        present = set(self.group.array_keys())
        missing = [k for k in REQUIRED if k not in present]
        if missing:
            raise InputError(f"{self.path}: missing array(s) {', '.join(map(repr, missing))}")
        self.names = [k for k in (*REQUIRED, *OPTIONAL) if k in present]
        self.arrays = {k: self.group[k] for k in self.names}
        for name, arr in self.arrays.items():
            if np.dtype(arr.dtype) != np.dtype(DTYPES[name]):
                raise InputError(f"{self.path}: array '{name}' has dtype {arr.dtype}, expected "
                                 f"{np.dtype(DTYPES[name])}")  # fmt: skip
        self.offsets = np.asarray(self.arrays["offsets"][:])
        n, s = self.offsets.size - 1, int(self.offsets[-1]) if self.offsets.size else 0
        if n < 1 or self.offsets[0] != 0 or np.any(np.diff(self.offsets) <= 0):
            raise InputError(f"{self.path}: 'offsets' must start at 0 and increase strictly "
                             "(every lumitexel has a sample)")  # fmt: skip
        for name, arr in self.arrays.items():
            rows = n + 1 if name == "offsets" else s if name in PER_SAMPLE else n
            shape = (rows, *(() if name == "offsets" else _trailing(name)))
            if tuple(arr.shape) != shape:
                raise InputError(f"{self.path}: '{name}' has shape {tuple(arr.shape)}, expected "
                                 f"{shape} (n = {n}, S = {s} from 'offsets')")  # fmt: skip
        self.block = int(attrs.get("block", BLOCK))

    @property
    def n_lumitexels(self) -> int:
        return int(self.offsets.size - 1)

    @property
    def n_samples(self) -> int:
        return int(self.offsets[-1])

    @property
    def counts(self) -> np.ndarray:
        """(n,) int64 samples per lumitexel."""
        return np.diff(self.offsets)

    def __len__(self) -> int:
        return self.n_lumitexels

    def __repr__(self) -> str:
        return (f"LumitexelStore({str(self.path)!r}, n_lumitexels={self.n_lumitexels}, "
                f"n_samples={self.n_samples}, block={self.block})")  # fmt: skip

    def blocks(self, size: int | None = None) -> list[tuple[int, int]]:
        """``(a, b)`` ranges of at most ``size`` lumitexels (default: the store's block)."""
        size = int(size or self.block)
        return [(a, min(a + size, self.n_lumitexels)) for a in range(0, self.n_lumitexels, size)]

    def per_lumitexel(self, name: str) -> np.ndarray | None:
        """A whole per-lumitexel array (``position``, ``normal``, ``texel``, ``origin``)."""
        if name not in PER_LUMITEXEL:
            raise InputError(f"{name!r} is not a per-lumitexel array ({', '.join(PER_LUMITEXEL)})")
        return np.asarray(self.arrays[name][:]) if name in self.arrays else None

    def points(self) -> LumitexelPoints:
        """The per-lumitexel arrays (positions, normals, texels), no samples read."""
        return LumitexelPoints(self.per_lumitexel("position"), self.per_lumitexel("normal"),
                               self.per_lumitexel("texel"), self.counts)  # fmt: skip

    def read(self, a: int, b: int, normals=None) -> LumitexelSet:
        """Lumitexels ``a:b`` as a validated set (only the chunks they lie in are read);
        ``normals`` (b - a, 3), when given, replace the stored normals (renormalized)."""
        n = self.n_lumitexels
        if not 0 <= a < b <= n:
            raise InputError(f"{self.path}: block {a}:{b} outside [0, {n}]")
        s0, s1 = int(self.offsets[a]), int(self.offsets[b])
        kw = {name: np.asarray(self.arrays[name][s0:s1] if name in PER_SAMPLE
                               else self.arrays[name][a:b])
              for name in self.names if name != "offsets"}  # fmt: skip
        return self._set(self.offsets[a : b + 1] - s0, kw, normals, f"lumitexels {a}:{b}")

    def take(self, indices, normals=None) -> LumitexelSet:
        """The lumitexels ``indices`` (sorted, unique) as a validated set, reading only the
        chunks that hold them; ``normals`` (k, 3) as in :meth:`read`."""
        idx = np.asarray(indices, dtype=np.int64).ravel()
        if idx.size == 0 or idx.min() < 0 or idx.max() >= self.n_lumitexels:
            raise InputError(f"{self.path}: lumitexel indices outside [0, {self.n_lumitexels})")
        if np.any(np.diff(idx) <= 0):
            raise InputError(f"{self.path}: take() needs sorted, unique lumitexel indices")
        counts = self.counts[idx]
        first = self.offsets[idx]
        sidx = np.repeat(first - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
        sidx += np.arange(int(counts.sum()))
        kw = {}
        for name in self.names:
            if name == "offsets":
                continue
            arr = self.arrays[name]
            rows = sidx if name in PER_SAMPLE else idx
            sel = (rows,) + (slice(None),) * (arr.ndim - 1)
            kw[name] = np.asarray(arr.get_orthogonal_selection(sel))
        offsets = np.zeros(idx.size + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        return self._set(offsets, kw, normals, f"{idx.size} lumitexels")

    def load(self) -> LumitexelSet:
        """The whole set in memory (what ``LumitexelSet.load`` of the ``.npz`` gives)."""
        return self.read(0, self.n_lumitexels)

    def _set(self, offsets, kw, normals, what):
        if normals is not None:
            nrm = np.asarray(normals, dtype=np.float64)
            kw["normal"] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        try:
            return LumitexelSet(offsets=offsets, **kw)
        except InputError as exc:
            raise InputError(f"{self.path} ({what}): {exc}") from None


def open_store(path) -> LumitexelStore:
    """Open a store written by :func:`write_store` or :class:`StoreWriter`."""
    return LumitexelStore(path)


def spool_view(spool_path, j, owner, light, view, reflectance, image, n_points, edges):
    """Write view ``j``'s samples into the spool of a :class:`StoreWriter` (group
    ``view<j>``; any process that reaches the path may do it).  Returns the samples per
    point ``(n_points,)`` and, per point block of ``edges``, where the view's samples of
    that block start (``owner`` increasing)."""
    zarr = _zarr()
    owner = np.asarray(owner, dtype=np.int64)
    if owner.size and np.any(np.diff(owner) <= 0):
        raise InputError(f"view {j}: sample owners must increase strictly")
    g = zarr.open_group(str(spool_path), mode="a").create_group(f"view{j}")
    k = owner.size
    if k:
        chunk = min(SPOOL_CHUNK, k)
        for key, a in (("owner", owner), ("light", light), ("view", view),
                       ("reflectance", reflectance), ("image", image)):  # fmt: skip
            tail = () if key in ("owner", "image") else (3,)
            dtype = np.int64 if key == "owner" else DTYPES[key]
            arr = g.create_array(key, shape=(k, *tail), chunks=(chunk, *tail), dtype=dtype)
            arr[:] = np.asarray(a).astype(dtype, copy=False)
    return np.bincount(owner, minlength=int(n_points)), np.searchsorted(owner, edges)


class StoreWriter:
    """Build a store from samples that arrive view by view (see the module docstring).

    Parameters
    ----------
    path : path
        The ``.zarr`` directory to write (through ``path.partial``; the spool lives in
        ``path.spool`` until :meth:`finish`).
    n_points : int
        Candidate surface points (lumitexels before the ``min_samples`` rule).
    block : int
        Lumitexels per chunk of the store and per pass of :meth:`finish`.
    """

    def __init__(self, path, n_points: int, block: int = BLOCK):
        zarr = _zarr()
        self.path = Path(path)
        self.n, self.block = int(n_points), int(block)
        if self.block < 1:
            raise InputError(f"block must be >= 1 lumitexels, got {block}")
        self.spool_path = self.path.with_name(self.path.name + ".spool")
        if self.spool_path.exists():
            shutil.rmtree(self.spool_path)
        self.spool = zarr.open_group(str(self.spool_path), mode="w")
        self.counts = np.zeros(self.n, dtype=np.int64)
        self.edges = np.arange(0, self.n + self.block, self.block).clip(max=self.n)
        self.views = {}  # view index -> its sample ranges per point block

    def add_view(self, j, owner, light, view, reflectance, image):
        """Spool view ``j``'s samples (``owner`` increasing: the points they belong to)."""
        counts, ranges = spool_view(self.spool_path, j, owner, light, view, reflectance, image,
                                    self.n, self.edges)  # fmt: skip
        self.add_spooled(j, counts, ranges)

    def add_spooled(self, j, counts, ranges):
        """Count in view ``j`` spooled elsewhere (:func:`spool_view`, e.g. on a worker)."""
        if j in self.views:
            raise InputError(f"view {j} spooled twice")
        self.counts += counts
        self.views[j] = ranges

    def finish(self, position, normal, origin=None, texel=None, min_samples: int = 1):
        """Write the store: points with at least ``min_samples`` samples, in point order,
        their samples grouped by point (view order inside).  Returns the store and the
        samples per kept lumitexel."""
        alive = self.counts >= int(min_samples)
        counts = self.counts[alive]
        n, s = int(alive.sum()), int(counts.sum())
        if n == 0:
            raise InputError(f"no lumitexel keeps {min_samples} sample(s)")
        tmp = self.path.with_name(self.path.name + ".partial")
        if tmp.exists():
            shutil.rmtree(tmp)
        names = ["position", "normal", *(["texel"] if texel is not None else []),
                 *(["origin"] if origin is not None else []), "light", "view", "reflectance",
                 "image"]  # fmt: skip
        _, arrays = _new_group(tmp, n, s, self.block, names)
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        arrays["offsets"][:] = offsets
        per_point = {"position": position, "normal": normal, "texel": texel, "origin": origin}
        out = {k: _Appender(arrays[k]) for k in names}
        for blk in range(self.edges.size - 1):
            a, b = int(self.edges[blk]), int(self.edges[blk + 1])
            parts = {k: [] for k in ("owner", "light", "view", "reflectance", "image")}
            for j in sorted(self.views):  # view order inside a lumitexel
                ranges = self.views[j]
                lo, hi = int(ranges[blk]), int(ranges[blk + 1])
                if hi > lo:
                    g = self.spool[f"view{j}"]
                    for key in parts:
                        parts[key].append(np.asarray(g[key][lo:hi]))
            keep = np.flatnonzero(alive[a:b]) + a
            for key in ("position", "normal", "texel", "origin"):
                if per_point[key] is not None:
                    out[key].add(np.asarray(per_point[key][keep]).astype(DTYPES[key]))
            if not parts["owner"]:
                continue
            owner = np.concatenate(parts["owner"])
            order = np.argsort(owner, kind="stable")
            take = order[alive[owner[order]]]
            for key in ("light", "view", "reflectance", "image"):
                out[key].add(np.concatenate(parts[key])[take])
        for app in out.values():
            app.close()
        replace_dir(tmp, self.path)
        shutil.rmtree(self.spool_path)
        return open_store(self.path), counts
