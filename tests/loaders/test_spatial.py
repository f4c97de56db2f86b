"""Loader conventions: torchvision's tuple items, RAFT/IGEV-style spatial augmentation and mixtures.

The geometry checks use samples with an exact integer disparity (`tests.helpers.shards.exact_pair`), so
``right[y, x - d] == left[y, x]`` holds exactly before augmentation, and an independent warp (a
hand-written bilinear lookup) to test that it still holds after.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from mfsgen.loaders.augment import AugmentSettings, augment_pair
from mfsgen.loaders.torch import MfsDataset, MfsIterableDataset, MfsMixture
from tests.helpers.shards import exact_pair, write_pairs

# geometry only: no photometric change, no normalisation, no disparity limit
GEOMETRY = {
    "right_jitter": None,
    "noise_std": 0.0,
    "blur_probability": 0.0,
    "normalise": False,
    "max_disparity": None,
}


def look_up(image: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Bilinear samples of (3, h, w) `image` at float (ys, xs), coordinates inside the image."""
    y0 = np.clip(np.floor(ys).astype(int), 0, image.shape[1] - 2)
    x0 = np.clip(np.floor(xs).astype(int), 0, image.shape[2] - 2)
    fy, fx = ys - y0, xs - x0
    top = image[:, y0, x0] * (1 - fx) + image[:, y0, x0 + 1] * fx
    bottom = image[:, y0 + 1, x0] * (1 - fx) + image[:, y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def warp_error(pair_left, pair_right, disparity, valid, y_shift=0, extra=0.0):
    """Per-pixel |right[y - y_shift, x - d] - left[y, x]| (mean over channels) on the valid
    pixels whose target lies inside the right image, and the mask of those pixels."""
    h, w = disparity.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    target_x, target_y = xs - disparity - extra, ys - y_shift
    inside = valid & (target_x >= 0) & (target_x <= w - 1) & (target_y >= 0) & (target_y <= h - 1)
    right = np.asarray(pair_right, dtype=np.float64)
    left = np.asarray(pair_left, dtype=np.float64)
    sampled = look_up(right, target_y[inside], target_x[inside])
    return np.abs(sampled - left[:, inside]).mean(axis=0), inside


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(0)
    return [exact_pair(rng, (96, 64)) for _ in range(4)]


def test_exact_construction_holds_before_augmentation(pairs) -> None:
    left, right, disparity = pairs[0]
    pair = augment_pair(left, right, disparity, np.random.default_rng(0), AugmentSettings(crop=None, **GEOMETRY))
    error, inside = warp_error(pair.left, pair.right, pair.disparity, pair.valid)
    assert inside.mean() > 0.8 and error.max() == 0.0
    shifted, _ = warp_error(pair.left, pair.right, pair.disparity, pair.valid, extra=1.0)
    assert np.median(shifted) > 0.005  # the check can fail


def test_tuple_items_follow_torchvision_and_keep_the_geometry(pairs, tmp_path) -> None:
    root = write_pairs(tmp_path / "out", pairs)
    settings = AugmentSettings(crop=(48, 64), **GEOMETRY)
    as_tuple = MfsDataset(root, augment=settings, item="tuple", seed=2)
    as_dict = MfsDataset(root, augment=settings, item="dict", seed=2)
    for i in range(len(as_tuple)):
        left, right, disparity, valid = as_tuple[i]
        assert left.shape == right.shape == (3, 48, 64) and left.dtype == torch.float32
        assert disparity.shape == (1, 48, 64) and disparity.dtype == torch.float32
        assert valid.shape == (48, 64) and valid.dtype == torch.bool
        item = as_dict[i]
        assert torch.equal(item["right"], right) and torch.equal(item["disparity"], disparity[0])
        error, inside = warp_error(left.numpy(), right.numpy(), disparity[0].numpy(), valid.numpy())
        assert inside.sum() > 0.5 * inside.size and error.max() == 0.0
    batch = next(iter(DataLoader(as_tuple, batch_size=3)))
    assert [tuple(t.shape) for t in batch] == [(3, 3, 48, 64), (3, 3, 48, 64), (3, 1, 48, 64), (3, 48, 64)]
    with pytest.raises(ValueError, match="item must be"):
        MfsDataset(root, item="list")


def test_optional_members_follow_their_views(pairs, tmp_path) -> None:
    rng = np.random.default_rng(9)
    extras = [
        {
            "occ.png": rng.random((64, 96)) < 0.3,
            "disp_right.exr": rng.integers(1, 9, (8, 12)).repeat(8, 0).repeat(8, 1).astype(np.float32),  # 8x8 blocks
        }
        for _ in pairs
    ]
    root = write_pairs(tmp_path / "out", pairs, optional=extras)
    jittered = MfsDataset(root, augment=AugmentSettings(crop=(40, 64), y_jitter=2, **GEOMETRY), seed=3)
    shifts = set()
    for i in range(len(pairs)):
        for epoch in range(4):
            jittered.set_epoch(epoch)
            item = jittered[i]
            # the crop and y-shift the sample drew, recovered from the left and right views
            left, right = (item[k].numpy().transpose(1, 2, 0) for k in ("left", "right"))
            top, offset = next(
                (t, o)
                for t in range(25)
                for o in range(33)
                if np.allclose(pairs[i][0][t : t + 40, o : o + 64] / 255, left, atol=1e-6)
            )
            shift = next(
                s
                for s in range(-2, 3)
                if np.allclose(pairs[i][1][top + s : top + s + 40, offset : offset + 64] / 255, right, atol=1e-6)
            )
            shifts.add(shift)
            assert torch.equal(item["occluded"], torch.from_numpy(extras[i]["occ.png"][top : top + 40, offset : offset + 64]))
            expected = extras[i]["disp_right.exr"][top + shift : top + shift + 40, offset : offset + 64]
            assert torch.equal(item["disparity_right"], torch.from_numpy(expected))  # the right view's window
    assert len(shifts) > 1
    doubled = MfsDataset(root, augment=AugmentSettings(crop=None, scale=(1.0, 1.0), **GEOMETRY))[0]
    np.testing.assert_array_equal(doubled["occluded"].numpy(), extras[0]["occ.png"].repeat(2, 0).repeat(2, 1))
    flat = interior(doubled["disparity_right"].numpy(), doubled["disparity_right"].numpy() > 0)
    assert flat.sum() > 0 and set(np.unique(doubled["disparity_right"].numpy()[flat] / 2)) <= set(range(1, 9))
    assert "occluded" not in MfsDataset(write_pairs(tmp_path / "plain", pairs[:1]))[0]  # only when written
    assert len(MfsDataset(root, item="tuple")[0]) == 4  # torchvision's tuple stays a 4-tuple


def test_items_with_optional_members_come_from_spawned_workers(pairs, tmp_path) -> None:
    """The dataset travels pickled to spawned workers (every worker under torch.multiprocessing.spawn)."""
    extras = [{"occ.png": np.zeros((64, 96), bool), "disp_right.exr": np.full((64, 96), 2.0, np.float32)} for _ in pairs]
    ds = MfsDataset(write_pairs(tmp_path / "out", pairs, optional=extras), augment=AugmentSettings(crop=(40, 64)), seed=1)
    loader = DataLoader(ds, batch_size=len(pairs), num_workers=1, multiprocessing_context="spawn")
    batch, expected = next(iter(loader)), next(iter(DataLoader(ds, batch_size=len(pairs))))
    for key in ("right", "occluded", "disparity_right"):
        assert torch.equal(batch[key], expected[key])


def interior(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Valid pixels whose 5x5 neighbourhood has one disparity: bilinear resampling there mixes
    no depth edge, so the only error left is interpolation's."""
    padded = np.pad(np.where(valid, disparity, np.nan), 2, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (5, 5))
    spread = np.nanmax(windows, axis=(2, 3)) - np.nanmin(windows, axis=(2, 3))
    return valid & ~np.isnan(windows).any(axis=(2, 3)) & (spread < 1e-4)


@pytest.mark.parametrize(
    "spatial",
    [
        {"scale": (-0.6, 0.6)},
        {"stretch": 0.3, "stretch_probability": 1.0},
        {"scale": (-0.2, 0.4), "stretch": 0.2, "stretch_probability": 1.0},
    ],
    ids=["scale", "stretch", "scale+stretch"],
)
def test_scale_and_stretch_keep_the_geometry_to_interpolation_error(pairs, spatial) -> None:
    settings = AugmentSettings(crop=(40, 56), **GEOMETRY, **spatial)
    scales = []
    for seed in range(12):
        left, right, disparity = pairs[seed % len(pairs)]
        pair = augment_pair(left, right, disparity, np.random.default_rng(seed), settings)
        sx, sy = pair.spatial.scale_x, pair.spatial.scale_y
        scales.append((sx, sy))
        assert pair.left.shape == (3, 40, 56)
        # scaled disparities are the source's integers times the effective x scale
        flat = interior(pair.disparity, pair.valid)
        assert flat.sum() > 0.3 * flat.size
        ratios = np.unique(np.round(pair.disparity[flat] / sx, 4))
        assert set(ratios) <= {3.0, 7.0}, ratios
        error, inside = warp_error(pair.left, pair.right, pair.disparity, flat)
        shifted, _ = warp_error(pair.left, pair.right, pair.disparity, flat, extra=1.5)
        assert inside.sum() > 0.2 * inside.size
        assert np.median(error) < 0.01 and np.percentile(error, 95) < 0.03
        assert np.median(shifted) > 3 * np.median(error) + 0.005
    scales = np.array(scales)
    assert scales.min() < 0.95 or scales.max() > 1.05  # something was scaled
    if "stretch" in spatial:
        assert np.abs(np.log2(scales[:, 0] / scales[:, 1])).max() > 0.05  # x and y differ


def test_scaling_never_pads_and_drops_pixels_next_to_invalid_ones() -> None:
    left, right, disparity = exact_pair(np.random.default_rng(5), (96, 64))
    disparity[20:30, 40:50] = np.nan  # a hole in the target
    settings = AugmentSettings(crop=(60, 90), scale=(-1.0, -1.0), **GEOMETRY)  # asks for half size
    pair = augment_pair(left, right, disparity, np.random.default_rng(0), settings)
    # raised to the crop instead of shrinking below it: 64 → 60 rows, 96 → 90 columns at least
    assert pair.spatial.scale_y >= 60 / 64 and pair.spatial.scale_x >= 90 / 96
    grown = AugmentSettings(crop=None, scale=(1.0, 1.0), **GEOMETRY)
    pair = augment_pair(left, right, disparity, np.random.default_rng(0), grown)
    assert pair.disparity.shape == (128, 192) and pair.spatial.scale_x == 2.0
    hole = ~pair.valid[36:64, 76:104]
    assert hole[4:-4, 4:-4].all()  # the hole, scaled ×2, stays invalid
    assert not pair.valid[39:61, 79:101].any() and pair.valid[:30].all()
    assert np.isfinite(pair.disparity).all()


def test_y_jitter_moves_only_the_right_view(pairs) -> None:
    settings = AugmentSettings(crop=(40, 64), y_jitter=2, **GEOMETRY)
    shifts = Counter()
    for seed in range(60):
        left, right, disparity = pairs[seed % len(pairs)]
        pair = augment_pair(left, right, disparity, np.random.default_rng(seed), settings)
        shift = pair.spatial.y_shift
        shifts[shift] += 1
        # on purpose the views are no longer rectified: right[y - shift, x - d] == left[y, x]
        error, inside = warp_error(pair.left, pair.right, pair.disparity, pair.valid, y_shift=shift)
        assert inside.sum() > 0.4 * inside.size and error.max() == 0.0
        top, offset = pair.crop
        np.testing.assert_allclose(pair.left, left[top : top + 40, offset : offset + 64].transpose(2, 0, 1) / 255, atol=1e-6)
        if shift:
            unshifted, _ = warp_error(pair.left, pair.right, pair.disparity, pair.valid)
            assert np.median(unshifted) > 0.002
    assert set(shifts) == {-2, -1, 0, 1, 2}
    with pytest.raises(ValueError, match="needs a crop"):
        AugmentSettings(crop=None, y_jitter=2)


def test_eraser_occludes_right_patches_with_the_mean_colour(pairs) -> None:
    settings = AugmentSettings(crop=None, eraser_probability=1.0, eraser_count=(1, 3), eraser_size=(8, 16), **GEOMETRY)
    counts = set()
    for seed in range(20):
        left, right, disparity = pairs[seed % len(pairs)]
        pair = augment_pair(left, right, disparity, np.random.default_rng(seed), settings)
        boxes = pair.spatial.erased
        counts.add(len(boxes))
        erased = np.zeros(disparity.shape, bool)
        for top, x0, h, w in boxes:
            assert 1 <= h <= 16 and 1 <= w <= 16
            erased[top : top + h, x0 : x0 + w] = True
        mean = right.reshape(-1, 3).mean(axis=0) / 255
        np.testing.assert_allclose(pair.right[:, erased].T, np.broadcast_to(mean, (erased.sum(), 3)), atol=1e-5)
        np.testing.assert_allclose(pair.left, left.transpose(2, 0, 1) / 255, atol=1e-6)  # left untouched
        assert pair.valid.all()  # occluded pixels keep their target, as in RAFT
        # the geometry holds for every pixel whose right-view target is not under a patch
        target = np.arange(96)[None, :] - pair.disparity.astype(int)
        seen = (target >= 0) & ~erased[np.arange(64)[:, None], np.clip(target, 0, 95)]
        error, _ = warp_error(pair.left, pair.right, pair.disparity, seen)
        assert error.max() == 0.0
    assert counts == {1, 2, 3}
    never = AugmentSettings(crop=None, eraser_probability=0.0, **GEOMETRY)
    left, right, disparity = pairs[0]
    assert augment_pair(left, right, disparity, np.random.default_rng(0), never).spatial.erased == ()


def test_spatial_settings_are_checked() -> None:
    for bad, match in (
        ({"scale": (0.4, -0.2)}, "scale"),
        ({"stretch": -0.1}, "stretch"),
        ({"y_jitter": -1}, "y_jitter"),
        ({"y_jitter": 1.5}, "y_jitter"),
        ({"eraser_probability": 2.0}, "eraser_probability"),
        ({"eraser_size": (0, 10)}, "eraser_size"),
        ({"eraser_count": (3, 2)}, "eraser_count"),
    ):
        with pytest.raises(ValueError, match=match):
            AugmentSettings(**bad)


def test_spatial_defaults_leave_the_paper_transform_unchanged(pairs) -> None:
    left, right, disparity = pairs[1]
    paper = augment_pair(left, right, disparity, np.random.default_rng(3), AugmentSettings(crop=(32, 48)))
    explicit = AugmentSettings(crop=(32, 48), scale=None, stretch=0.0, y_jitter=0, eraser_probability=0.0)
    again = augment_pair(left, right, disparity, np.random.default_rng(3), explicit)
    np.testing.assert_array_equal(paper.right, again.right)
    assert paper.spatial.scale_x == 1.0 and paper.spatial.y_shift == 0 and paper.spatial.erased == ()


@pytest.fixture(scope="module")
def two_folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix")
    rng = np.random.default_rng(1)
    small = [exact_pair(rng, (40, 24)) for _ in range(7)]
    large = [exact_pair(rng, (40, 24)) for _ in range(3)]
    return write_pairs(root / "a", small, samples_per_shard=3), write_pairs(root / "b", large)


def mixture(folders, **options):
    settings = AugmentSettings(crop=(16, 32), **GEOMETRY)
    a, b = (MfsDataset(folder, augment=settings, seed=1) for folder in folders)
    return MfsMixture([(a, 0.8), (b, 0.2)], **{"seed": 5, "length": 600, **options})


def test_mixture_follows_its_weights_and_splits_over_workers(two_folders) -> None:
    mix = mixture(two_folders)
    mix.set_epoch(3)
    draws = mix.draws()
    sources = Counter(draws[:, 0].tolist())
    # Binomial(600, 0.8): σ ≈ 9.8; 4σ keeps the test from flaking and still catches 0.7 or 0.9
    assert abs(sources[0] - 480) < 40 and sources[0] + sources[1] == 600
    # every sample of a source is drawn before any repeats (7 samples: each 68-69 times)
    assert set(Counter(draws[draws[:, 0] == 1, 1].tolist()).values()) <= {sources[1] // 3, -(-sources[1] // 3)}
    assert set(Counter(draws[draws[:, 0] == 0, 1].tolist()).values()) <= {sources[0] // 7, -(-sources[0] // 7)}
    loaded = Counter()
    for batch in DataLoader(mix, batch_size=20, num_workers=2):
        assert batch["left"].shape == (20, 3, 16, 32)
        loaded.update(zip(batch["source"].tolist(), batch["index"].tolist(), strict=False))
    assert loaded == Counter(map(tuple, draws.tolist()))
    again = mixture(two_folders)
    again.set_epoch(3)
    np.testing.assert_array_equal(again.draws(), draws)
    again.set_epoch(4)
    assert not np.array_equal(again.draws(), draws)
    assert len(list(mixture(two_folders, length=10))) == 10


def test_mixture_ranks_split_the_epoch_and_bad_weights_fail(two_folders) -> None:
    whole = mixture(two_folders, length=50).draws()
    parts = [mixture(two_folders, length=50, rank=r, world_size=2) for r in range(2)]
    assert [len(p) for p in parts] == [25, 25]
    seen = [(item["source"], item["index"]) for p in parts for item in p]
    assert seen == [tuple(d) for d in whole.tolist()]
    ds = MfsDataset(two_folders[0])
    with pytest.raises(ValueError, match="weights"):
        MfsMixture([(ds, -1.0), (ds, 2.0)])
    with pytest.raises(ValueError, match="at least one"):
        MfsMixture([])
    with pytest.raises(TypeError, match="use MfsDataset"):
        MfsMixture([(ds, 1.0), (MfsIterableDataset(two_folders[1]), 1.0)])
    assert len(MfsMixture([(ds, 1.0)])) == len(ds)


def test_mixture_of_sources_with_different_members_refuses_or_keeps_the_common_fields(two_folders, tmp_path) -> None:
    rng = np.random.default_rng(4)
    pairs = [exact_pair(rng, (40, 24)) for _ in range(2)]
    extras = [{"occ.png": rng.random((24, 40)) < 0.3, "disp_right.exr": np.full((24, 40), 3.0, np.float32)} for _ in pairs]
    rich = MfsDataset(write_pairs(tmp_path / "rich", pairs, optional=extras), augment=AugmentSettings(crop=(16, 32)))
    plain = MfsDataset(two_folders[1], augment=AugmentSettings(crop=(16, 32)))
    # the first item's source used to decide whether a batch had `occluded` (or a KeyError)
    with pytest.raises(ValueError, match=r"source 1 \(.*rich\) also has \['disparity_right', 'occluded'\]") as error:
        MfsMixture([(plain, 0.5), (rich, 0.5)])
    assert "fields=('left', 'right', 'disparity', 'valid', 'key', 'index')" in str(error.value)
    common = MfsMixture([(plain, 0.5), (rich, 0.5)], fields=("left", "right", "disparity", "valid", "key", "index"), length=40)
    batches = list(DataLoader(common, batch_size=8))
    assert {b["source"][i].item() for b in batches for i in range(8)} == {0, 1}  # both sources drawn
    assert all(set(b) == {"left", "right", "disparity", "valid", "key", "index", "source"} for b in batches)
    with pytest.raises(ValueError, match=r"source 0 \(.*\) has no \['occluded'\]"):
        MfsMixture([(plain, 0.5), (rich, 0.5)], fields=("left", "occluded"))
    same = MfsMixture([(rich, 0.5), (rich, 0.5)], length=4)  # same members: every field kept
    assert all("occluded" in item and "disparity_right" in item for item in same)
    with pytest.raises(ValueError, match="one item mode"):
        MfsMixture([(plain, 0.5), (MfsDataset(two_folders[0], item="tuple"), 0.5)])
