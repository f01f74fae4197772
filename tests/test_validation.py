"""Validation splits (lumitexel.validation): whole images, or the widest light-view angles."""

import numpy as np
import pytest

from lumitexel.brdf.lafortune import Lafortune
from lumitexel.errors import InputError
from lumitexel.lumitexels import LumitexelSet
from lumitexel.synthetic import synthetic_lumitexels
from lumitexel.validation import split_samples


def _multi_view(seed=3, n=400):
    s = synthetic_lumitexels([Lafortune.modified_phong([0.2, 0.3, 0.1], [15.0])],
                             n_lumitexels=n, noise=0.01, seed=seed)  # fmt: skip
    lt = s.lumitexels
    lt.image = np.random.default_rng(seed).integers(0, 8, lt.n_samples).astype(np.int32)
    return lt


def test_angle_split_holds_out_the_widest_light_view_angles():
    """``by="angle"``: the held-out samples are exactly those whose ``l . v`` is at most
    the value of rank ``round(fraction S)`` (a sort in numpy, sample by sample), the rest
    are the training samples in their order, and the two partition the set."""
    lt = _multi_view()
    split = split_samples(lt, 0.25, by="angle")
    cos = np.array([float(np.dot(lt.light[i].astype(np.float64), lt.view[i].astype(np.float64)))
                    for i in range(lt.n_samples)])  # fmt: skip
    k = int(round(0.25 * lt.n_samples))
    threshold = np.sort(cos)[k - 1]
    np.testing.assert_array_equal(split.validation_mask, cos <= threshold)
    np.testing.assert_array_equal(split.train_mask, ~split.validation_mask)
    assert split.validation_mask.sum() >= k
    assert split.summary()["by"] == "angle"
    assert split.summary()["max_cos"] == pytest.approx(threshold, rel=1e-12)
    # the widest angles left, the narrower ones kept
    assert cos[split.validation_mask].max() < cos[split.train_mask].min()
    np.testing.assert_array_equal(split.train.reflectance, lt.reflectance[split.train_mask])
    owner = lt.sample_lumitexel()
    held = split.validation_mask & np.isin(owner, split.train_lumitexels)
    np.testing.assert_array_equal(split.validation.reflectance, lt.reflectance[held])
    assert split.unpredictable_samples == int(split.validation_mask.sum() - held.sum())
    # nothing is drawn: the seed does not matter
    other = split_samples(lt, 0.25, seed=7, by="angle")
    np.testing.assert_array_equal(other.validation_mask, split.validation_mask)


def test_angle_split_of_a_single_view_set_holds_out_whole_lights():
    """One view, one light per image: every sample of an image shares its angle, so the
    split holds out whole lights, those furthest from the view direction."""
    rng = np.random.default_rng(0)
    n, k = 50, 10
    zs = np.linspace(0.95, 0.45, k)  # light j's cosine with the view (0, 0, -1) is zs[j]
    lights = np.stack([np.sqrt(1 - zs**2), np.zeros(k), -zs], axis=1)
    offsets = np.arange(0, n * k + 1, k, dtype=np.int64)
    light = np.tile(lights, (n, 1)).astype(np.float32)
    view = np.tile([0.0, 0.0, -1.0], (n * k, 1)).astype(np.float32)
    refl = rng.uniform(0.1, 0.5, (n * k, 3)).astype(np.float32)
    normal = np.tile([0.0, 0.0, -1.0], (n, 1)).astype(np.float32)
    position = np.zeros((n, 3), np.float32)
    lt = LumitexelSet(offsets, position, normal, light, view, refl,
                      image=np.tile(np.arange(k, dtype=np.int32), n))  # fmt: skip
    split = split_samples(lt, 0.2, by="angle")
    np.testing.assert_array_equal(split.heldout_images, [8, 9])
    np.testing.assert_array_equal(split.validation_mask, np.isin(lt.image, [8, 9]))


def test_split_checks():
    lt = _multi_view(n=50)
    with pytest.raises(InputError, match="by must be"):
        split_samples(lt, 0.2, by="light")
    up = np.tile([0.0, 0.0, 1.0], (4, 1)).astype(np.float32)
    same = LumitexelSet(np.array([0, 4], dtype=np.int64), np.zeros((1, 3), np.float32),
                        up[:1], up, up, np.full((4, 3), 0.2, np.float32))  # fmt: skip
    with pytest.raises(InputError, match="same light-view angle"):
        split_samples(same, 0.2, by="angle")


def test_given_images_are_held_out_whole():
    """``images``: exactly those ids are held out (sorted, duplicates once), whatever
    ``fraction`` and ``seed`` say; the masks are the ids' samples and the rest."""
    lt = _multi_view()
    split = split_samples(lt, 0.9, seed=11, images=[5, 2, 5])
    np.testing.assert_array_equal(split.heldout_images, [2, 5])
    np.testing.assert_array_equal(split.validation_mask, np.isin(lt.image, [2, 5]))
    np.testing.assert_array_equal(split.train_mask, ~np.isin(lt.image, [2, 5]))
    np.testing.assert_array_equal(split.train.reflectance, lt.reflectance[split.train_mask])


def test_given_images_checks():
    lt = _multi_view(n=50)
    with pytest.raises(InputError, match=r"image id\(s\) \[9\] not in the set"):
        split_samples(lt, images=[1, 9])
    with pytest.raises(InputError, match="at least one must be kept"):
        split_samples(lt, images=list(range(8)))
    with pytest.raises(InputError, match="with by='images', not 'angle'"):
        split_samples(lt, by="angle", images=[1])
    for bad in ([], [1.5], [[1, 2]]):
        with pytest.raises(InputError, match="non-empty list of image ids"):
            split_samples(lt, images=bad)
