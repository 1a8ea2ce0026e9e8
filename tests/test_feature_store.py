"""The scratch store of images and features: exact round trips, memory-mapped and read-only."""

import numpy as np
import pytest

from datasets import FOUNTAIN_SAMPLE
from matching.image_io import load_image
from matching.pairs import FeatureOptions, prepare_image
from sfm import feature_store
from sfm.feature_store import OPENED_MAX, forget, opened, store_features, store_image

SAMPLE = FOUNTAIN_SAMPLE / "images" / "0003.jpg"


@pytest.fixture(scope="module")
def sample():
    image = load_image(SAMPLE)
    return image, prepare_image(image, FeatureOptions())


def _mapped(array) -> bool:
    """The array is a view of a memory-mapped file."""
    base = array
    while base is not None and not isinstance(base, np.memmap):
        base = base.base
    return base is not None


def test_an_image_comes_back_exactly_mapped_and_read_only(tmp_path, sample):
    image, _ = sample
    stored = store_image(tmp_path, "00000", image)
    assert stored.shape == image.gray.shape and stored.source == image.path
    back = stored.open()
    assert type(back.gray) is np.ndarray and _mapped(back.gray) and _mapped(back.color)
    assert back.gray.dtype == np.float64 and np.array_equal(back.gray, image.gray)
    assert back.color.dtype == np.uint8 and np.array_equal(back.color, image.color)
    assert not back.gray.flags.writeable and not back.color.flags.writeable
    assert (back.bit_depth, back.orientation_applied, back.path) == (image.bit_depth, image.orientation_applied,
                                                                     image.path)
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]  # written under temporary names, renamed


def test_features_come_back_as_prepare_image_gives_them(tmp_path, sample):
    image, direct = sample
    stored = store_image(tmp_path, "00000", image)
    features = store_features(stored, prepare_image(stored.open(), FeatureOptions())).open()
    assert len(features.pyramid) == len(direct.pyramid) and features.pyramid.sigma == direct.pyramid.sigma
    for a, b, pa, pb in zip(features.pyramid, direct.pyramid, features.points, direct.points):
        assert _mapped(a) and a.dtype == np.float64 and np.array_equal(a, b)
        assert np.array_equal(pa.xy, pb.xy) and np.array_equal(pa.cov, pb.cov) and pa.level == pb.level
    # the patches the pair matching correlates are the same too
    d1, v1 = features.descriptors(2, 11)
    d2, v2 = direct.descriptors(2, 11)
    assert np.array_equal(d1, d2) and np.array_equal(v1, v2)
    other = prepare_image(image.gray[:, :-8], FeatureOptions())
    with pytest.raises(ValueError, match="features"):
        store_features(stored, other)


def test_opened_keeps_the_last_few_per_process(tmp_path, sample):
    image, direct = sample
    stored = store_image(tmp_path, "00000", image)
    entry = store_features(stored, direct)
    entries = [entry] + [store_features(store_image(tmp_path, f"{k:05d}", image), direct)
                         for k in range(1, OPENED_MAX + 1)]
    first = opened(entry)
    assert opened(entry) is first  # kept: its cached patches are reused
    for e in entries[1:]:
        opened(e)
    assert len([k for k in feature_store._OPENED if k[0] == str(tmp_path)]) == OPENED_MAX
    assert opened(entry) is not first  # the oldest was dropped, and is mapped anew
    forget(tmp_path)
    assert not [k for k in feature_store._OPENED if k[0] == str(tmp_path)]
