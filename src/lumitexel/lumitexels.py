"""The lumitexel set: per surface point, all of its reflectance samples (paper §5).

A lumitexel stores the position and normal of one surface point and the list of
reflectance samples seen there, each with the world-space light direction
``light`` and view direction ``view`` (unit vectors pointing away from the
surface) and the measured RGB reflectance ``r = f(u, v) * u_z`` (the cosine is
included, §5).  The ragged sample lists of all lumitexels are stored flat in
CSR form: the samples of lumitexel ``i`` are ``offsets[i]:offsets[i + 1]``.

Storage is float32 (int64 offsets); every kernel accumulates in float64.
The on-disk form is a single ``.npz`` described in ``docs/lumitexel-format.md``.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .constants import tol
from .errors import InputError
from .files import atomic_write

__all__ = ["LumitexelSet", "hemisphere_pairs", "tangent_frame", "to_local"]

#: Rows per block of :meth:`LumitexelSet.validate`'s unit-length test.
VALIDATE_BLOCK = 1 << 20
#: Arrays of the ``.npz`` interchange file: name -> (trailing shape, kind).
REQUIRED = {
    "offsets": ((), "i"),
    "position": ((3,), "f"),
    "normal": ((3,), "f"),
    "light": ((3,), "f"),
    "view": ((3,), "f"),
    "reflectance": ((3,), "f"),
}
OPTIONAL = {
    "image": ((), "i"),
    "texel": ((2,), "f"),
    "origin": ((3,), "i"),
}


def tangent_frame(normal):
    """Deterministic orthonormal tangent frame for unit normals.

    Uses the branchless construction of Duff et al. ("Building an Orthonormal
    Basis, Revisited", JCGT 2017), a fix of Frisvad's method; it is continuous
    everywhere except across the plane ``n_z = 0``.

    Parameters
    ----------
    normal : (n, 3) float
        Unit normals.

    Returns
    -------
    tangent, bitangent : (n, 3) float64
        ``(tangent, bitangent, normal)`` is a right-handed orthonormal basis.
    """
    n = np.asarray(normal, dtype=np.float64).reshape(-1, 3)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    sign = np.where(z >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    tangent = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=1)
    bitangent = np.stack([b, sign + y * y * a, -y], axis=1)
    return tangent, bitangent


def to_local(directions, normal):
    """Express world-space directions in the local frame ``(t, b, n)`` of ``normal``.

    Parameters
    ----------
    directions : (m, 3) float
        World-space vectors.
    normal : (m, 3) or (3,) float
        Unit normal per vector (broadcast).

    Returns
    -------
    local : (m, 3) float64
        ``(d . t, d . b, d . n)``.
    """
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    nrm = np.broadcast_to(np.asarray(normal, dtype=np.float64).reshape(-1, 3), d.shape)
    t, b = tangent_frame(nrm)
    return np.stack(
        [np.einsum("ij,ij->i", d, t), np.einsum("ij,ij->i", d, b), np.einsum("ij,ij->i", d, nrm)],
        axis=1,
    )


def hemisphere_pairs(n: int, min_cos: float = 0.1):
    """All ordered pairs of ``n`` Fibonacci directions on the local upper hemisphere.

    The directions are spread evenly in ``cos(theta)`` over ``[min_cos, 1]``.

    Returns
    -------
    u, v : (n^2, 3) float64
        Local (light, view) directions, z along the normal.
    """
    i = np.arange(n) + 0.5
    z = 1.0 - i / n * (1.0 - min_cos)
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    a, b = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return d[a.ravel()], d[b.ravel()]


def _first_bad(mask):
    """Index tuple of the first True entry of a boolean array (row-major)."""
    flat = int(np.flatnonzero(mask.ravel())[0])
    return np.unravel_index(flat, mask.shape)


def _fmt_index(idx):
    return "[" + ", ".join(str(int(i)) for i in idx) + "]"


@dataclass(eq=False)
class LumitexelSet:
    """A set of lumitexels in CSR layout (paper §5).

    Attributes
    ----------
    offsets : (n + 1,) int64
        Samples of lumitexel ``i`` are ``offsets[i]:offsets[i + 1]``.
    position : (n, 3) float32
        Surface point, world space, metres.
    normal : (n, 3) float32
        Unit surface normal (mesh normal), world space.
    light : (S, 3) float32
        Unit direction from the surface point to the light, world space.
    view : (S, 3) float32
        Unit direction from the surface point to the camera, world space.
    reflectance : (S, 3) float32
        RGB reflectance sample with the cosine included, ``r = f(u, v) u_z``.
    image : (S,) int32, optional
        Id of the image each sample came from.
    texel : (n, 2) float32, optional
        Texture coordinates of each lumitexel.
    origin : (n, 3) int32, optional
        ``(image id, x, y)`` of the pixel the lumitexel was generated from (§5.1).
    """

    offsets: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    light: np.ndarray
    view: np.ndarray
    reflectance: np.ndarray
    image: np.ndarray | None = None
    texel: np.ndarray | None = None
    origin: np.ndarray | None = None

    def __post_init__(self):
        self.offsets = _as_array(self.offsets, "offsets", np.int64)
        for name in ("position", "normal", "light", "view", "reflectance"):
            setattr(self, name, _as_array(getattr(self, name), name, np.float32))
        if self.image is not None:
            self.image = _as_array(self.image, "image", np.int32)
        if self.texel is not None:
            self.texel = _as_array(self.texel, "texel", np.float32)
        if self.origin is not None:
            self.origin = _as_array(self.origin, "origin", np.int32)
        self.validate()

    @classmethod
    def _derived(cls, **fields) -> LumitexelSet:
        """A set made of a validated set's arrays (rows selected, or shared) without
        validating them again: what :meth:`__init__` would check holds by construction
        (under cProfile the full-resolution DiLiGenT cat's fit spent 4.1 of 122 s
        validating the 47 sets it built).  Every
        field must be given, each already of its dtype and contiguous."""
        out = object.__new__(cls)
        for f in dataclasses.fields(cls):
            setattr(out, f.name, fields.pop(f.name))
        if fields:
            raise TypeError(f"_derived: unknown fields {sorted(fields)}")
        return out

    # ------------------------------------------------------------------ sizes
    @property
    def n_lumitexels(self) -> int:
        """Number of lumitexels ``n``."""
        return int(self.offsets.shape[0] - 1)

    @property
    def n_samples(self) -> int:
        """Total number of reflectance samples ``S``."""
        return int(self.offsets[-1])

    def __len__(self) -> int:
        return self.n_lumitexels

    @property
    def counts(self) -> np.ndarray:
        """(n,) int64 number of samples per lumitexel."""
        return np.diff(self.offsets)

    def __repr__(self) -> str:
        return (
            f"LumitexelSet(n_lumitexels={self.n_lumitexels}, n_samples={self.n_samples}, "
            f"mean_samples={self.n_samples / max(self.n_lumitexels, 1):.2f})"
        )

    # ------------------------------------------------------------- validation
    def validate(self, source: str | None = None) -> None:
        """Check shapes, dtypes, finiteness, unit lengths and offsets.

        Raises
        ------
        InputError
            Naming the array and the first bad index.
        """
        where = f"{source}: " if source else ""
        off = self.offsets
        if off.ndim != 1 or off.shape[0] < 1:
            raise InputError(f"{where}'offsets' must be a 1-D array of length n + 1")
        n = off.shape[0] - 1
        if n == 0:
            raise InputError(f"{where}the lumitexel set is empty (offsets has length 1)")
        if off[0] != 0:
            raise InputError(f"{where}'offsets'[0] must be 0, got {int(off[0])}")
        d = np.diff(off)
        if np.any(d < 0):
            i = int(np.flatnonzero(d < 0)[0])
            raise InputError(
                f"{where}'offsets' must be non-decreasing: offsets[{i + 1}] = {int(off[i + 1])} "
                f"< offsets[{i}] = {int(off[i])}"
            )
        if np.any(d == 0):
            i = int(np.flatnonzero(d == 0)[0])
            raise InputError(
                f"{where}lumitexel {i} has no samples (offsets[{i}] == offsets[{i + 1}]); "
                "drop empty lumitexels before building the set"
            )
        s = int(off[-1])
        shapes = {
            "position": (n, 3),
            "normal": (n, 3),
            "light": (s, 3),
            "view": (s, 3),
            "reflectance": (s, 3),
            "image": (s,),
            "texel": (n, 2),
            "origin": (n, 3),
        }
        for name, shape in shapes.items():
            a = getattr(self, name)
            if a is None:
                continue
            if a.shape != shape:
                raise InputError(
                    f"{where}'{name}' has shape {a.shape}, expected {shape} "
                    f"(n = {n} lumitexels, S = {s} samples from 'offsets')"
                )
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                idx = _first_bad(~np.isfinite(a))
                raise InputError(f"{where}'{name}' is not finite at index {_fmt_index(idx)}")
        for name in ("normal", "light", "view"):
            a = getattr(self, name)
            # in blocks of rows: float64 copies of a 12 M-sample array would be 0.7 GB
            for r0 in range(0, a.shape[0], VALIDATE_BLOCK):
                seg = a[r0 : r0 + VALIDATE_BLOCK].astype(np.float64)
                length = np.sqrt(np.einsum("ij,ij->i", seg, seg))
                bad = np.abs(length - 1.0) > tol.unit
                if np.any(bad):
                    j = int(np.flatnonzero(bad)[0])
                    raise InputError(
                        f"{where}'{name}'[{r0 + j}] is not a unit vector (length "
                        f"{length[j]:.6g}, tolerance {tol.unit:g})"
                    )
        if self.image is not None and np.any(self.image < 0):
            i = int(np.flatnonzero(self.image < 0)[0])
            raise InputError(f"{where}'image'[{i}] is negative ({int(self.image[i])})")

    # ---------------------------------------------------------------- derived
    def local_directions(self):
        """Light and view directions in each lumitexel's local frame (§5).

        Returns
        -------
        u, v : (S, 3) float32
            Local light and view directions ``(x, y, z)`` with z along the normal.
        """
        nrm = np.repeat(self.normal, self.counts, axis=0)
        return (
            to_local(self.light, nrm).astype(np.float32),
            to_local(self.view, nrm).astype(np.float32),
        )

    def sample_lumitexel(self) -> np.ndarray:
        """(S,) int64 index of the lumitexel owning each sample."""
        return np.repeat(np.arange(self.n_lumitexels, dtype=np.int64), self.counts)

    def subset(self, indices) -> LumitexelSet:
        """A new set holding the lumitexels ``indices`` (in that order)."""
        idx = np.asarray(indices, dtype=np.int64).ravel()
        if idx.size == 0:
            raise InputError("subset: no lumitexel indices given")
        if idx.min() < 0 or idx.max() >= self.n_lumitexels:
            bad = int(idx[(idx < 0) | (idx >= self.n_lumitexels)][0])
            raise InputError(f"subset: lumitexel index {bad} out of range [0, {self.n_lumitexels})")
        counts = self.counts[idx]
        take = np.repeat(self.offsets[idx] - np.concatenate([[0], np.cumsum(counts)[:-1]]),
                         counts) + np.arange(counts.sum())  # fmt: skip
        return self._select(idx, take, counts)

    def select_samples(self, mask) -> tuple[LumitexelSet, np.ndarray]:
        """The samples ``mask`` (S,) bool as a new set, and the indices (in this set) of the
        lumitexels that keep at least one sample (those without are dropped)."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (self.n_samples,):
            raise InputError(f"select_samples: mask of shape {mask.shape}, expected "
                             f"({self.n_samples},)")  # fmt: skip
        counts = np.bincount(self.sample_lumitexel()[mask], minlength=self.n_lumitexels)
        keep = np.flatnonzero(counts > 0)
        if keep.size == 0:
            raise InputError("select_samples: no sample selected")
        return self._select(keep, np.flatnonzero(mask), counts[keep]), keep

    def _select(self, idx, take, counts) -> LumitexelSet:
        """The lumitexels ``idx`` with the samples ``take`` (grouped by lumitexel, in the
        order of ``idx``; ``counts`` per lumitexel)."""
        offsets = np.zeros(idx.size + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        # rows of this (validated) set: valid by construction (every count >= 1)
        return LumitexelSet._derived(
            offsets=offsets,
            position=self.position[idx],
            normal=self.normal[idx],
            light=self.light[take],
            view=self.view[take],
            reflectance=self.reflectance[take],
            image=None if self.image is None else self.image[take],
            texel=None if self.texel is None else self.texel[idx],
            origin=None if self.origin is None else self.origin[idx],
        )

    # ---------------------------------------------------------------------- IO
    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of the interchange file (optional ones only when present)."""
        out = {name: getattr(self, name) for name in REQUIRED}
        for name in OPTIONAL:
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    def save(self, path) -> Path:
        """Write the set to one ``.npz`` file, atomically (temporary file + rename)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        arrays = self.arrays()
        return atomic_write(path, lambda fh: np.savez(fh, **arrays))

    @classmethod
    def load(cls, path) -> LumitexelSet:
        """Read and validate a set written by :meth:`save`.

        Raises
        ------
        InputError
            When the file is missing, unreadable, lacks an array or holds bad data;
            the message names the file, the array and the first bad index.
        """
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such lumitexel file")
        try:
            with np.load(path, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
        except Exception as exc:  # zip/format errors of any kind
            raise InputError(f"{path}: not a readable .npz lumitexel file ({exc})") from exc
        missing = [k for k in REQUIRED if k not in data]
        if missing:
            raise InputError(f"{path}: missing array(s) {', '.join(repr(m) for m in missing)}")
        unknown = sorted(set(data) - set(REQUIRED) - set(OPTIONAL))
        if unknown:
            warnings.warn(f"{path}: ignoring unknown array(s) {unknown}", stacklevel=2)
        kwargs = {}
        for name, (_, kind) in {**REQUIRED, **OPTIONAL}.items():
            if name not in data:
                continue
            a = data[name]
            ok = a.dtype.kind in "iu" if kind == "i" else a.dtype.kind == "f"
            if not ok:
                raise InputError(
                    f"{path}: array '{name}' has dtype {a.dtype}, expected "
                    f"{'an integer' if kind == 'i' else 'a floating-point'} type"
                )
            kwargs[name] = a
        try:
            return cls(**kwargs)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None


def _as_array(a, name, dtype):
    try:
        arr = np.asarray(a)
    except Exception as exc:
        raise InputError(f"'{name}' cannot be converted to an array ({exc})") from exc
    if arr.dtype.kind not in "iuf":
        raise InputError(f"'{name}' has non-numeric dtype {arr.dtype}")
    if dtype is not np.float32 and arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise InputError(f"'{name}' must hold integers")
    if dtype is not np.float32 and arr.size:
        info = np.iinfo(dtype)
        if arr.min() < info.min or arr.max() > info.max:
            bad = (arr < info.min) | (arr > info.max)
            raise InputError(
                f"'{name}' is out of the {np.dtype(dtype)} range at index "
                f"{_fmt_index(_first_bad(bad))}"
            )
    with np.errstate(over="ignore"):  # float32 overflow gives inf, refused by validate()
        return np.ascontiguousarray(arr, dtype=dtype)
