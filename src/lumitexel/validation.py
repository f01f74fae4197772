"""Validation split of a lumitexel set: whole views (or lights) held out of a fit.

The error chain of Table II measures the fit to the samples that were fitted; it cannot
see overfitting.  A model that is to show the object under new light and from new
viewpoints is judged on samples it has not seen, and those must be taken the way the
data was: a multi-view capture holds out whole views, a single-view photometric set
(one image per light) whole lights.  Both are the per-sample image id
(``LumitexelSet.image``, docs/lumitexel-format.md), so the split draws whole image ids.

:func:`split_samples` draws ``max(1, round(fraction * images))`` of the distinct image
ids (at least one kept for training) with ``numpy.random.default_rng(seed)``, so the
split is deterministic for a seed and independent of the sample order.  It returns
boolean sample masks and the two lumitexel sets: ``train`` holds the lumitexels with at
least one training sample (``train_lumitexels`` indexes them in the full set);
``validation`` the held-out samples of those of them with held-out samples
(``validation_lumitexels``, indexes into the full set; ``validation_in_train`` into the
training set).  Held-out samples of lumitexels with no training sample cannot be
predicted by a model fitted to the training set; they are counted
(``unpredictable_samples``) and left out of both.

``by="angle"`` holds out by geometry instead: the ``fraction`` of the samples whose
light and view directions are furthest apart (lowest ``l . v``; ties at the threshold
held out too, so a single-view set, whose samples of one light share the angle, loses
whole lights).  A model relit from a new light-camera geometry is asked for reflectance
at half vectors and difference angles the capture did not sample; a split of the
capture's own views, each of whose lights sits where the others' do, does not ask that
(``benchmarks/relighting.py``: the cluster prior chosen on the views' split gave
held-out views 3.32 % where the angle split's choice gives 2.05 %; on single-view
DiLiGenT reading it lost, docs/projection.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .lumitexels import LumitexelSet

__all__ = ["Split", "heldout_images", "sample_subset", "split_samples"]


@dataclass
class Split:
    """A train / validation split by whole images, or by the light-view angle (see the
    module docstring; ``heldout_images``: the images held out whole, ``max_cos``: the
    angle split's threshold on ``l . v``, None for the images split)."""

    train_mask: np.ndarray
    validation_mask: np.ndarray
    heldout_images: np.ndarray
    train: LumitexelSet
    validation: LumitexelSet
    train_lumitexels: np.ndarray
    validation_lumitexels: np.ndarray
    validation_in_train: np.ndarray
    unpredictable_samples: int
    max_cos: float | None = None

    def summary(self) -> dict:
        out = {
            "heldout_images": [int(i) for i in self.heldout_images],
            "train_samples": int(self.train_mask.sum()),
            "validation_samples": int(self.validation.n_samples),
            "unpredictable_samples": int(self.unpredictable_samples),
        }
        if self.max_cos is not None:
            out.update(by="angle", max_cos=float(self.max_cos))
        return out


def sample_subset(lumitexels: LumitexelSet, mask) -> tuple[LumitexelSet, np.ndarray]:
    """The samples ``mask`` (S,) of ``lumitexels`` as a set, and the indices (in the input)
    of the lumitexels that keep at least one sample (those without are dropped)."""
    return lumitexels.select_samples(mask)


def split_samples(lumitexels: LumitexelSet, fraction: float = 0.2, seed: int = 0,
                  by: str = "images", images=None) -> Split:  # fmt: skip
    """Hold out whole images (views, or lights of a single-view set) for validation, or
    the samples of the widest light-view angles (``by="angle"``).

    Parameters
    ----------
    lumitexels : LumitexelSet
        With ``by="images"``: must carry the per-sample image ids (``image``) of at least
        two images.
    fraction : float
        Share of the distinct images held out, in (0, 1); at least one is held out and
        at least one kept.  With ``by="angle"``: the share of the samples.
    seed : int
        The draw of the images (unused by the angle split, which draws nothing).
    by : {"images", "angle"}
    images : (k,) int, optional
        With ``by="images"``: the image ids to hold out, instead of a draw of
        ``fraction`` of them (``fraction`` and ``seed`` are then unused; e.g. a
        benchmark's fixed held-out lights).  Each must be an image of the set, and at
        least one image must be kept.

    Returns
    -------
    Split
    """
    lt = lumitexels
    if not 0.0 < fraction < 1.0:
        raise InputError(f"split_samples: fraction must be in (0, 1), got {fraction!r}")
    max_cos = None
    if images is not None and by != "images":
        raise InputError(f"split_samples: images are held out with by='images', not {by!r}")
    if by == "angle":
        val_mask, max_cos = _widest_angles(lt, fraction)
        held = (np.array([], dtype=np.int64) if lt.image is None
                else np.setdiff1d(np.unique(lt.image[val_mask]), lt.image[~val_mask]))  # fmt: skip
    elif by == "images":
        if lt.image is None:
            raise InputError("split_samples: the lumitexel set has no per-sample image ids")
        held = (heldout_images(np.unique(lt.image), fraction, seed) if images is None
                else _given_images(np.unique(lt.image), images))  # fmt: skip
        val_mask = np.isin(lt.image, held)
    else:
        raise InputError(f"split_samples: by must be 'images' or 'angle', got {by!r}")
    train_mask = ~val_mask
    train, train_idx = sample_subset(lt, train_mask)
    owner = lt.sample_lumitexel()
    has_train = np.zeros(lt.n_lumitexels, dtype=bool)
    has_train[train_idx] = True
    predictable = val_mask & has_train[owner]
    unpredictable = int(val_mask.sum() - predictable.sum())
    if predictable.any():
        validation, val_idx = sample_subset(lt, predictable)
    else:
        raise InputError("split_samples: no held-out sample belongs to a training lumitexel")
    position = np.full(lt.n_lumitexels, -1, dtype=np.int64)
    position[train_idx] = np.arange(train_idx.size)
    return Split(train_mask, val_mask, held, train, validation, train_idx, val_idx,
                 position[val_idx], unpredictable, max_cos)  # fmt: skip


def _widest_angles(lt: LumitexelSet, fraction: float) -> tuple[np.ndarray, float]:
    """``(mask (S,) bool, threshold)``: the samples with ``l . v`` at most the value of
    rank ``max(1, round(fraction S))`` in ascending order (ties held out too), and that
    value; at least one sample is kept."""
    cos = np.einsum("ij,ij->i", lt.light.astype(np.float64), lt.view.astype(np.float64))
    if cos.size < 2:
        raise InputError(f"split_samples: {cos.size} sample(s), at least 2 needed")
    k = min(max(1, int(round(fraction * cos.size))), cos.size - 1)
    threshold = float(np.partition(cos, k - 1)[k - 1])
    mask = cos <= threshold
    if mask.all():
        raise InputError("split_samples: every sample has the same light-view angle; "
                         "nothing to hold out by angle")  # fmt: skip
    return mask, threshold


def _given_images(images, held) -> np.ndarray:
    """The sorted distinct ids of ``held`` after the checks of :func:`split_samples`'s
    ``images``: integers, each one of the set's distinct ``images``, not all of them."""
    arr = np.asarray(held)
    if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise InputError("split_samples: images must be a non-empty list of image ids "
                         f"(integers), got {held!r}")  # fmt: skip
    out = np.unique(arr.astype(np.int64))
    missing = np.setdiff1d(out, images)
    if missing.size:
        raise InputError(f"split_samples: image id(s) {missing.tolist()} not in the set "
                         f"(its images: {images.min()}..{images.max()}, {images.size} of "
                         "them)")  # fmt: skip
    if out.size >= images.size:
        raise InputError(f"split_samples: images holds out all {images.size} images; at "
                         "least one must be kept")  # fmt: skip
    return out


def heldout_images(images, fraction: float, seed: int) -> np.ndarray:
    """The image ids :func:`lumitexel.validation.split_samples` holds out of the distinct
    (sorted) ``images``: the same checks and the same draw."""
    if not 0.0 < fraction < 1.0:
        raise InputError(f"split_samples: fraction must be in (0, 1), got {fraction!r}")
    if images.size < 2:
        raise InputError(f"split_samples: {images.size} image(s), at least 2 needed")
    n_hold = min(max(1, int(round(fraction * images.size))), images.size - 1)
    return np.sort(np.random.default_rng(seed).permutation(images)[:n_hold])
