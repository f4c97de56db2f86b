"""Many-view outputs in the loaders and exports: raw members, pairs and all views, flips,
augmentation alike, a chosen pair in an export format, triplets."""

from __future__ import annotations

import itertools
import json

import cv2
import numpy as np
import pyarrow.compute as pc
import pytest
import torch
from click.testing import CliRunner
from torch.utils.data import DataLoader

from mfsgen.cli import main
from mfsgen.common.codecs import decode_pfm
from mfsgen.loaders.augment import AugmentSettings, augment_views
from mfsgen.loaders.export import ExportError, export
from mfsgen.loaders.exports.base import jpeg
from mfsgen.loaders.exports.triplet import Triplet
from mfsgen.loaders.preview import contact_sheet, row_label, write_preview
from mfsgen.loaders.reader import open_dataset
from mfsgen.loaders.stats import compute_stats, format_stats
from mfsgen.loaders.torch import MfsDataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.merge import merge
from mfsgen.runner.run import run
from mfsgen.shards.verify import verify_output
from tests.helpers.manifests import folder_run
from tests.helpers.photos import write_photos
from tests.helpers.shards import build_output, with_json_members

VIEWS = [-1.0, 0.5, 1.0, 2.0]
BASELINES = [-1.0, 0.0, 0.5, 1.0, 2.0]
# no photometric or spatial change: an item is its members exactly
PLAIN = AugmentSettings(crop=None, right_jitter=None, noise_std=0.0, blur_probability=0.0, max_disparity=None, normalise=False)


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    root = tmp_path_factory.mktemp("views")
    write_photos(root / "photos", 3)
    raw = folder_run(
        root / "photos",
        root / "out",
        2,
        images={"max_long_side": 160},
        depth={"cache": True},
        synthesis={"views": VIEWS, "max_disparity": [8.0, 14.0]},
        encode={"disparity_precision": "exact"},
    )
    assert run(manifest_module.validate(raw), progress=False)["ok"] == 3
    return root / "out"


@pytest.fixture(scope="module")
def half(tmp_path_factory):
    """A run with views [0.5, 1.0]: 0.5 in its slot 1, where `out` has -1.0 (and 0.5 in slot 2)."""
    root = tmp_path_factory.mktemp("half")
    write_photos(root / "photos", 2, start_seed=5)
    raw = folder_run(root / "photos", root / "half", 2, images={"max_long_side": 160}, synthesis={"views": [0.5, 1.0]})
    assert run(manifest_module.validate(raw), progress=False)["ok"] == 2
    return root / "half"


def stored(out, i: int = 0) -> tuple[dict[float, np.ndarray], dict[float, np.ndarray]]:
    """Each view's image and unit-baseline disparity by baseline, from the raw members."""
    dataset = open_dataset(out)
    sample = dataset[i]
    images = {0.0: sample["left"], 1.0: sample["right"]}
    disparities = {0.0: sample["disparity"], 1.0: sample["disparity_right"]}
    for slot, baseline in enumerate(sorted(b for b in VIEWS if b != 1.0), 1):
        images[baseline], disparities[baseline] = sample[f"view{slot}"], sample[f"view{slot}_disparity"]
    return images, disparities


def as_uint8(chw) -> np.ndarray:
    return np.rint(chw.numpy().transpose(1, 2, 0) * 255).astype(np.uint8)


def test_open_dataset_gives_every_view_raw(out):
    dataset = open_dataset(out)
    assert [v.baseline for v in dataset.views(0)] == BASELINES
    assert {"disp_right.exr", "view1.png", "view3_mask.png", "view3_disp.exr"} <= set(dataset.fields)
    assert "view4.png" not in dataset.fields
    sample = dataset[0]
    assert sample["view1"].shape == sample["left"].shape and sample["view1_covered"].dtype == bool
    row = dataset.row(0)
    assert (row["view1_baseline"], row["view2_baseline"], row["view3_baseline"], row["view4_baseline"]) == (-1.0, 0.5, 2.0, None)
    assert row["view1_hole_fraction"] == pytest.approx(1 - sample["view1_covered"].mean(), abs=1e-6)
    assert (sample["view3_disparity"][~sample["view3_covered"]] == 0).all()


@pytest.mark.parametrize("flip", [False, True])
@pytest.mark.parametrize("pair", list(itertools.combinations(BASELINES, 2)))
def test_a_pair_is_its_members_exactly(out, pair, flip):
    """The rule: (I, J) is (view_I, view_J, (b_J - b_I) d_I); flipped, (mirror view_J, mirror view_I,
    (b_J - b_I) mirror d_J), baselines (-b_J, -b_I)."""
    images, disparities = stored(out)
    item = MfsDataset(out, views=pair, view_flip_probability=float(flip), augment=PLAIN)[0]
    left, right = (images[b][:, ::-1] for b in pair[::-1]) if flip else (images[b] for b in pair)
    reference = disparities[pair[1]][:, ::-1] if flip else disparities[pair[0]]
    assert (as_uint8(item["left"]) == left).all() and (as_uint8(item["right"]) == right).all()
    assert (item["disparity"].numpy() - reference * np.float32(pair[1] - pair[0]) == 0).all()  # Δ = 0
    assert item["valid"].numpy().tolist() == (reference > 0).tolist()
    assert item["baselines"].tolist() == ([-pair[1], -pair[0]] if flip else list(pair))
    assert "-0.0" not in repr(item["baselines"].tolist())  # the source flipped is still the view at 0


@pytest.mark.parametrize("flip", [False, True])
def test_all_views_are_the_members_in_order(out, flip):
    images, disparities = stored(out)
    item = MfsDataset(out, views="all", view_flip_probability=float(flip), augment=PLAIN)[0]
    order = BASELINES[::-1] if flip else BASELINES
    assert item["baselines"].tolist() == [-b if flip else b for b in order]
    for k, baseline in enumerate(order):
        image, own = images[baseline], disparities[baseline]
        assert (as_uint8(item["views"][k]) == (image[:, ::-1] if flip else image)).all()
        assert (item["disparities"][k].numpy() == (own[:, ::-1] if flip else own)).all()


def test_all_views_batches_are_contiguous_with_and_without_workers(out):
    triplets = MfsDataset(out, views="all", augment=AugmentSettings(crop=(64, 96)))
    for workers in (0, 1):
        batch = next(iter(DataLoader(triplets, batch_size=2, num_workers=workers)))
        assert batch["views"].is_contiguous()
        assert batch["views"].view(-1, 3, 64, 96).shape == (2 * len(BASELINES), 3, 64, 96)  # what a network's input takes


def test_a_drawn_pair_comes_from_the_items_seed(out):
    drawn = MfsDataset(out, views="pair", augment=PLAIN, seed=4)
    pairs = {tuple(drawn[i]["baselines"].tolist()) for i in range(3) for _ in range(2)}
    again = MfsDataset(out, views="pair", augment=PLAIN, seed=4)
    assert [again[i]["baselines"].tolist() for i in range(3)] == [drawn[i]["baselines"].tolist() for i in range(3)]
    assert pairs <= set(itertools.combinations(BASELINES, 2))
    chosen = [(-1.0, 1.0), (0.0, 2.0)]
    assert {tuple(MfsDataset(out, views=chosen, augment=PLAIN, seed=s)[0]["baselines"].tolist()) for s in range(8)} == set(chosen)


def test_every_view_takes_the_one_crop_scale_and_jitter():
    rng = np.random.default_rng(0)
    views = [rng.integers(0, 256, (40, 60, 3), dtype=np.uint8) for _ in range(3)]
    maps = [rng.uniform(1, 5, (40, 60)).astype(np.float32) for _ in range(3)]
    settings = AugmentSettings(crop=(24, 32), y_jitter=2, right_jitter=None, noise_std=0.0, blur_probability=0.0, normalise=False)
    out = augment_views(views, maps, np.random.default_rng(1), settings)
    (top, left), shift = out.crop, out.spatial.y_shift
    for k, (view, disparity) in enumerate(zip(views, maps, strict=True)):
        row = top + (shift if k else 0)  # the views after the first take the y-jitter
        assert (np.rint(out.images[k].transpose(1, 2, 0) * 255) == view[row : row + 24, left : left + 32]).all()
        assert (out.disparities[k] == disparity[row : row + 24, left : left + 32]).all()
    scaled = augment_views(views, maps, np.random.default_rng(1), AugmentSettings(scale=(0.5, 0.5), crop=(24, 32)))
    assert {image.shape for image in scaled.images} == {(3, 24, 32)} and scaled.spatial.scale_x == pytest.approx(2**0.5, 0.02)
    assert len(scaled.right_params) == 2  # each view after the first its own right-view draws


def test_online_synthesis_makes_the_same_views(out):
    item = MfsDataset(out, views="all", online=True, flip_probability=0.0, augment=PLAIN)[0]
    assert item["baselines"].tolist() == BASELINES
    assert item["views"].shape[0] == 5 and (item["disparities"][1] > 0).all()  # the source sees everything


@pytest.mark.parametrize(
    ("kwargs", "problem"),
    [
        ({"views": (2.0, 1.0)}, "smaller baseline"),
        ({"views": (0.0, 3.0)}, r"no view at baseline\(s\) \[3.0\]"),
        ({"views": "every"}, "'pair' or 'all'"),
        ({"views": "all", "item": "tuple"}, "dict items"),
        ({"views": (0.0, 1.0), "members": ["mask.png"]}, "views alone"),
        ({"view_flip_probability": 0.5}, "choose them with views"),
    ],
)
def test_bad_view_choices_are_refused(out, kwargs, problem):
    with pytest.raises(ValueError, match=problem):
        MfsDataset(out, augment=PLAIN, **kwargs)[0]


def test_a_one_view_output_gives_its_pair_and_refuses_a_flip_without_disp_right(tmp_path):
    build_output(tmp_path / "one", n=1)
    plain = MfsDataset(tmp_path / "one", augment=PLAIN)[0]
    pair = MfsDataset(tmp_path / "one", views=(0.0, 1.0), augment=PLAIN)[0]
    assert all((plain[k] == pair[k]).all() for k in ("left", "right", "disparity", "valid"))
    with pytest.raises(ValueError, match="no disparity of the view at baseline 1.0"):
        MfsDataset(tmp_path / "one", views=(0.0, 1.0), view_flip_probability=1.0, augment=PLAIN)[0]


def test_export_writes_the_chosen_pair_in_the_formats_layout(out, tmp_path):
    dataset = open_dataset(out)
    members = dataset.read_members(0)
    key = dataset.key(0)
    summary = export(out, tmp_path / "kitti", "kitti", pair=(-1.0, 1.0), progress=False)
    assert summary["written"] == 3 and summary["pair"] == [-1.0, 1.0]
    folder = tmp_path / "kitti" / "training"
    assert (folder / "image_2" / f"{key}_10.png").read_bytes() == members["view1.png"]
    assert (folder / "image_3" / f"{key}_10.png").read_bytes() == members["right.png"]
    stored = cv2.imread(str(folder / "disp_occ_0" / f"{key}_10.png"), cv2.IMREAD_UNCHANGED) / 256.0
    target = 2.0 * dataset[0]["view1_disparity"]
    covered = dataset[0]["view1_covered"]
    assert np.abs(stored - target)[covered].max() <= 1 / 512 + 1e-6 and (stored[~covered] == 0).all()
    with pytest.raises(ExportError, match="resuming needs the same"):
        export(out, tmp_path / "kitti", "kitti", progress=False)  # the default pair into the same DEST
    with pytest.raises(ValueError, match="no view at baseline 3.0"):
        export(out, tmp_path / "other", "kitti", pair=(0.0, 3.0), progress=False)


def test_a_crestereo_export_of_a_synthesised_left_view_says_which_loaders_train_on_its_0(out, tmp_path):
    """IGEV++'s, BridgeDepth's and OpenStereo's CREStereo datasets take 0 (none) as a 0 px target."""
    notes = export(out, tmp_path / "cre", "crestereo", pair=(-1.0, 1.0), progress=False)["notes"]
    assert any("train on as a target of 0 px; give those the sceneflow export" in note for note in notes), notes
    for pair in ((0.0, 2.0), (0.0, 1.0)):  # the source on the left: its target has no fill
        notes = export(out, tmp_path / f"cre{pair[1]}", "crestereo", pair=pair, progress=False)["notes"]
        assert not any("target of 0 px" in note for note in notes), notes
    assert not any("0 px" in n for n in export(out, tmp_path / "k", "kitti", pair=(-1.0, 1.0), progress=False)["notes"])


def test_sceneflow_marks_the_pixels_without_ground_truth_as_its_loaders_drop_them(out, tmp_path):
    """Scene Flow loaders keep a pixel for training where its disparity is below 512 px
    (RAFT-Stereo's and IGEV-Stereo's ``valid = disp < 512``, OpenStereo's
    ``sample['valid'] = sample['disp'] < 512``) and read no mask, so the pixels view -1's fill
    invented, and the right view's unreached ones, must read 512 px or more (a 0 there was a
    target of 0 px); no NaN either (OpenStereo asserts there is none)."""
    dataset = open_dataset(out)
    sample, key = dataset[0], dataset.key(0)
    export(out, tmp_path / "sf", "sceneflow", pair=(-1.0, 1.0), progress=False)
    folder = tmp_path / "sf" / "disparity" / "TRAIN" / "mfsgen" / f"{dataset.row(0)['shard']:06d}"
    left, right = (decode_pfm((folder / view / f"{key}.pfm").read_bytes()) for view in ("left", "right"))
    covered = sample["view1_covered"]
    assert 0 < covered.mean() < 1 and np.isfinite(left).all() and np.isfinite(right).all()
    np.testing.assert_array_equal(left < 512, covered)
    np.testing.assert_array_equal(left[covered], 2.0 * sample["view1_disparity"][covered])
    reached = sample["disparity_right"] > 0
    assert 0 < reached.mean() < 1
    np.testing.assert_array_equal(right < 512, reached)
    np.testing.assert_array_equal(right[reached], 2.0 * sample["disparity_right"][reached])


def test_middlebury_marks_the_chosen_pairs_occluded_pixels_128(out, tmp_path):
    """A synthesised left view has no ``occ.png``: ``mask0nocc.png`` marks occlusion by its rule,
    on the exported pair, as STTR's export marks it (it was 255 everywhere: Middlebury loaders
    train on the 255s, and eval counted every pixel non-occluded). Checked here independently: a
    left pixel is occluded where it lands outside the right view or on a right pixel whose
    disparity is more than 2 px from its own."""
    dataset = open_dataset(out)
    key = dataset.key(0)
    export(out, tmp_path / "mb", "middlebury", pair=(-1.0, 1.0), progress=False)
    scene = tmp_path / "mb" / "trainingF" / key
    left, right = (decode_pfm((scene / f"disp{view}GT.pfm").read_bytes()) for view in (0, 1))
    nocc = cv2.imread(str(scene / "mask0nocc.png"), cv2.IMREAD_UNCHANGED)
    rows, columns = np.indices(left.shape)
    target = np.rint(columns - np.where(np.isfinite(left), left, 0)).astype(int)
    inside = (target >= 0) & (target < left.shape[1])
    seen = right[rows, np.clip(target, 0, left.shape[1] - 1)]
    occluded = ~inside | ~(np.abs(seen - left) <= 2.0)
    has_truth = np.isfinite(left)
    assert 0.002 < occluded[has_truth].mean() < 0.5
    assert ((nocc[has_truth] == 128) == occluded[has_truth]).mean() > 0.99  # the warp's sub-pixel ends aside
    assert (nocc[~has_truth] == 0).all()
    half = cv2.imread(str(tmp_path / "mb" / "trainingH" / key / "mask0nocc.png"), cv2.IMREAD_UNCHANGED)
    assert 0.002 < (half == 128).mean() < 0.5


def test_foundationstereo_writes_the_chosen_pair_with_the_filled_pixels_none(out, tmp_path):
    """FSD has no validity mask: the pixels view -1's fill invented read as (254, 254, 254),
    16581.374 px, which OpenStereo (valid below 512 px) and TAO (below its max_disparity) drop."""
    dataset = open_dataset(out)
    sample, key = dataset[0], dataset.key(0)
    summary = export(out, tmp_path / "fsd", "foundationstereo", pair=(-1.0, 1.0), progress=False)
    assert summary["written"] == 3 and summary["invalid_pixels"] == 0
    data = tmp_path / "fsd" / f"{dataset.row(0)['shard']:06d}" / "dataset" / "data"
    assert (data / "left/rgb" / f"{key}.jpg").read_bytes() == jpeg(sample["view1"])
    assert (data / "right/rgb" / f"{key}.jpg").read_bytes() == jpeg(sample["right"])
    digits = cv2.imread(str(data / "left/disparity" / f"{key}.png"))[..., ::-1].astype(np.float64)
    stored = digits[..., 0] * 255 * 255 + digits[..., 1] * 255 + digits[..., 2]
    covered = sample["view1_covered"]
    assert 0 < covered.mean() < 1
    assert np.abs(stored / 1000 - 2.0 * sample["view1_disparity"])[covered].max() <= 0.5 / 1000 + 1e-6
    assert (digits[~covered] == 254).all()


def test_the_default_pair_exports_the_source_and_the_right_view(out, tmp_path):
    export(out, tmp_path / "sf", "sceneflow", progress=False)
    dataset = open_dataset(out)
    left = next((tmp_path / "sf" / "frames_finalpass").rglob(f"left/{dataset.key(0)}.png"))
    assert left.read_bytes() == dataset.read_members(0)["left.png"]


def test_triplets_are_the_views_and_the_centres_disparity(out, tmp_path):
    export(out, tmp_path / "tri", "triplet", progress=False)
    dataset = open_dataset(out)
    members, sample = dataset.read_members(0), dataset[0]
    folder = tmp_path / "tri" / "triplets" / dataset.key(0)
    assert [(folder / f"im{n}.png").read_bytes() for n in range(3)] == [
        members[f] for f in ("view1.png", "left.png", "right.png")
    ]
    assert (decode_pfm((folder / "disp1.pfm").read_bytes()) == sample["disparity"]).all()
    assert (folder / "mask0.png").read_bytes() == members["view1_mask.png"] and not (folder / "mask1.png").exists()
    assert json.loads((folder / "calib.json").read_text()) == {"baselines": [-1.0, 0.0, 1.0], "disp1_to_im0": 1.0}
    assert export(out, tmp_path / "tri", "triplet", progress=False)["skipped"] == 3
    with pytest.raises(ExportError, match="resuming needs the same"):
        export(out, tmp_path / "tri", Triplet((-1.0, 0.0, 2.0)), progress=False)
    with pytest.raises(ExportError, match="no view at baseline 0.25"):
        export(out, tmp_path / "tri2", Triplet((-1.0, 0.25, 1.0)), progress=False)


@pytest.mark.parametrize("pair", ["0,1", "-1,1"])
def test_a_pair_given_to_the_triplet_format_is_refused_even_the_default(out, tmp_path, pair):
    # `--pair 0,1` was taken for no --pair and ignored: the triplet's views are its own
    result = CliRunner().invoke(main, ["export", str(out), "--format", "triplet", str(tmp_path / "t"), f"--pair={pair}"])
    assert result.exit_code == 2 and "--pair does not apply to format triplet" in result.output
    assert not (tmp_path / "t").exists()


def test_the_dataset_card_says_which_view_is_which(out):
    card = (out / "README.md").read_text()
    assert "| -1.0 | left of the source | `view1.png`, `view1_mask.png`, `view1_disp.exr` | `view1_baseline`" in card
    assert "| 2.0 | beyond the right view | `view3.png`" in card and "| 1.0 | the right view |" in card


def test_folders_of_other_view_sets_read_as_one_share_the_members_they_all_hold(out, half, tmp_path):
    """Read as one, folders give the members every sample has; a view is found by its baseline
    whichever slot each folder stores it in; a sample without the view asked for says so."""
    build_output(tmp_path / "one", n=1)
    with_one_view = open_dataset([out, tmp_path / "one"])
    assert with_one_view.fields == open_dataset(tmp_path / "one").fields
    assert len([with_one_view.read(i) for i in range(len(with_one_view))]) == 4
    together = MfsDataset([out, half], views=(0.5, 1.0), view_flip_probability=1.0, augment=PLAIN)
    for folder, first in ((out, 0), (half, 3)):
        alone = MfsDataset(folder, views=(0.5, 1.0), view_flip_probability=1.0, augment=PLAIN)
        for i in range(len(alone)):
            item, expected = together[first + i], alone[i]
            assert all(torch_equal(item[k], expected[k]) for k in ("left", "right", "disparity", "valid", "baselines"))
    problem = r"no view at baseline\(s\) \[-1.0\]; it has \[0.0, 0.5, 1.0\] \(2 of the 5 samples, the first 000000000 of .*half: "
    with pytest.raises(ValueError, match=problem):  # before any item: not when a shuffle first reaches one
        MfsDataset([out, half], views=(-1.0, 1.0), augment=PLAIN)


def test_read_with_a_one_view_folder_a_many_view_sample_flips_with_its_own_right_disparity(out, tmp_path):
    """disp_right.exr is not a member every sample of the two folders has, but each many-view
    sample has it: its flipped pair is the one its folder alone gives."""
    build_output(tmp_path / "one", n=1)
    problem = r"no disparity of the view at baseline 1.0 .*\(1 of the 4 samples, the first 000000000 of .*one: "
    with pytest.raises(ValueError, match=problem):  # the one-view sample has none
        MfsDataset([out, tmp_path / "one"], views=(0.0, 1.0), view_flip_probability=1.0, augment=PLAIN)
    many_view = pc.field("folder") == str(out)
    together = MfsDataset([out, tmp_path / "one"], views=(0.0, 1.0), view_flip_probability=1.0, augment=PLAIN, where=many_view)
    alone = MfsDataset(out, views=(0.0, 1.0), view_flip_probability=1.0, augment=PLAIN)
    for i in range(len(alone)):
        assert all(torch_equal(together[i][k], alone[i][k]) for k in ("left", "right", "disparity", "valid", "baselines"))


def test_an_export_of_merged_runs_with_other_view_sets_takes_each_samples_own_views(out, half, tmp_path):
    """Merged, each run keeps its slots (0.5 is out's view2 and half's view1): every sample's
    triplet and pair are its own members."""
    merge([out, half], tmp_path / "merged")
    assert export(tmp_path / "merged", tmp_path / "tri", Triplet((0.0, 0.5, 1.0)), progress=False)["written"] == 5
    assert export(tmp_path / "merged", tmp_path / "kitti", "kitti", pair=(0.5, 1.0), progress=False)["written"] == 5
    merged = open_dataset(tmp_path / "merged")
    for i in range(len(merged)):
        key, members = merged.key(i), merged.read_members(i, merged.stored(i))
        middle = next(view.image for view in merged.views(i) if view.baseline == 0.5)
        triplet = [(tmp_path / "tri" / "triplets" / key / f"im{n}.png").read_bytes() for n in range(3)]
        assert triplet == [members["left.png"], members[middle], members["right.png"]]
        assert (tmp_path / "kitti" / "training" / "image_2" / f"{key}_10.png").read_bytes() == members[middle]


def test_a_merge_of_a_merged_folder_of_other_view_sets_keeps_every_samples_own_views(out, half, tmp_path):
    """A merged part whose samples store other views (out's three extra views, half's one) copies
    each sample's own members, not only those all its samples share: its rows keep their views'
    locations (they pointed past the new tar's end: 40 missing members, the views lost)."""
    merge([out, half], tmp_path / "first")
    merge([tmp_path / "first", half], tmp_path / "again")
    assert verify_output(tmp_path / "again").ok
    first, again = open_dataset(tmp_path / "first"), open_dataset(tmp_path / "again")
    for i in range(len(first)):
        assert again.stored(i) == first.stored(i)
        assert json.loads(again.read_members(i, ("json",))["json"])["key"] == again.key(i)
        ours = {f: m for f, m in first.read_members(i, first.stored(i)).items() if f != "json"}
        assert {f: m for f, m in again.read_members(i, again.stored(i)).items() if f != "json"} == ours


@pytest.mark.parametrize(
    "change, problem",
    [
        (lambda p: p | {"settings": []}, "records no views mfsgen writes"),
        (lambda p: p | {"settings": p["settings"] | {"views": "x"}}, "records no views mfsgen writes"),
        (lambda p: p | {"settings": p["settings"] | {"views": [-3, -2, -1, 0.5, 1, 2, 3]}}, "records view 4, whose members"),
    ],
)
def test_a_triplet_export_of_an_edited_provenance_is_one_error_naming_the_sample(out, tmp_path, change, problem):
    """The triplet's views come from each sample's provenance: one that records no views, or views
    the sample stores no members of, is an ExportError naming it (an AttributeError, a KeyError)."""
    with_json_members(out, tmp_path / "edited", lambda data: json.dumps(change(json.loads(data))).encode())
    with pytest.raises(ExportError, match=f"sample 000000000: its provenance {problem}"):
        export(tmp_path / "edited", tmp_path / "tri", Triplet(), progress=False)


@pytest.mark.parametrize("fmt, pair", [("kitti", (-1.0, 1.0)), (Triplet(), None)])
def test_an_export_of_views_some_samples_lack_is_refused_before_it_writes(out, fmt, pair, tmp_path):
    write_photos(tmp_path / "photos", 1, start_seed=9)
    raw = folder_run(tmp_path / "photos", tmp_path / "one", 1, images={"max_long_side": 160})
    assert run(manifest_module.validate(raw), progress=False)["ok"] == 1  # one view
    merge([out, tmp_path / "one"], tmp_path / "merged")
    problem = r"no view at baseline -1.0; it has \[0.0, 1.0\] \(1 of the 4 samples, the first 000000003: "
    with pytest.raises(ExportError, match=problem):
        export(tmp_path / "merged", tmp_path / "dest", fmt, pair=pair, progress=False)
    assert not (tmp_path / "dest").exists()


def torch_equal(a, b) -> bool:
    return bool((a == b).all())


def test_a_preview_shows_every_view_of_a_sample(out, tmp_path):
    """mfsgen preview of a many-view run: each row is the sample's views by baseline, its
    disparity and coverage (the views found through the index's baselines, here compared with
    the members read slot by slot)."""
    assert write_preview(out, tmp_path / "sheet.png", 3) == 3
    dataset = open_dataset(out)
    samples = [dataset[i] for i in range(3)]
    extra = [{b: image for b, image in stored(out, i)[0].items() if b not in (0.0, 1.0)} for i in range(3)]
    expected = contact_sheet(samples, labels=[row_label(dataset.row(i)) for i in range(3)], views=extra)
    np.testing.assert_array_equal(cv2.cvtColor(cv2.imread(str(tmp_path / "sheet.png")), cv2.COLOR_BGR2RGB), expected)
    assert sorted(extra[0]) == [-1.0, 0.5, 2.0]


def test_stats_summarise_each_extra_views_holes_by_baseline_in_any_slot(out, half, tmp_path):
    """mfsgen stats of merged runs whose slots differ (0.5 is out's view2 and half's view1): one
    line per extra view's baseline, over every sample that has it."""
    merge([out, half], tmp_path / "merged")
    stats = compute_stats(tmp_path / "merged", pixels=False)
    counts = {name: sum(column["histogram"]["counts"]) for name, column in stats["columns"].items() if "view" in name}
    assert counts == {"hole_fraction_view-1": 3, "hole_fraction_view0.5": 5, "hole_fraction_view2": 3}
    merged = open_dataset(tmp_path / "merged")
    holes = [merged.row(i)["view2_hole_fraction" if i < 3 else "view1_hole_fraction"] for i in range(5)]
    assert stats["columns"]["hole_fraction_view0.5"]["quantiles"][-1] == max(holes)
    assert "  hole fraction, view 0.5 " in format_stats(stats)


def test_baselines_float32_cannot_hold_are_found_as_the_manifest_writes_them(tmp_path):
    """The index stores baselines as float32 (-0.3 is -0.30000001192092896 read back); the loader,
    a pair's and a triplet's export find each view by the value the manifest has."""
    build_output(tmp_path / "odd", n=2, settings={"views": [-0.3, 0.7, 1.0]})
    assert [view.baseline for view in open_dataset(tmp_path / "odd").views(0)] == [-0.3, 0.0, 0.7, 1.0]
    item = MfsDataset(tmp_path / "odd", views=(-0.3, 0.7), augment=PLAIN)[0]
    assert torch.allclose(item["baselines"], torch.tensor([-0.3, 0.7]))
    assert export(tmp_path / "odd", tmp_path / "kitti", "kitti", pair=(-0.3, 0.7), progress=False)["written"] == 2
    assert export(tmp_path / "odd", tmp_path / "tri", Triplet((-0.3, 0.0, 0.7)), progress=False)["written"] == 2
    online = MfsDataset(tmp_path / "odd", views=(-0.3, 0.7), online=True, augment=PLAIN)[0]
    assert torch.allclose(online["baselines"], item["baselines"])
