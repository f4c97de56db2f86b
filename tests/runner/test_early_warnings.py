"""Mistakes that pass every start-up check and show only in the samples are named once the first
shard is done (mfsgen.runner.early), not left to be found in a finished, useless dataset; so are
a shard size, a changed input list and a disk that cannot hold the run, before any image or at the
first shard."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.runner import early
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.early import shard_size_warning
from mfsgen.runner.run import run
from mfsgen.shards import index as index_stage
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.stats import ShardStats
from tests.helpers.photos import write_photos

# Images of 96 px at most, a crop that fits them: a run of a few images takes a second or two.
SMALL = {"min_size": [64, 48], "max_long_side": 96}


def small_run(folder, out, synthesis=None, samples_per_shard=4, depth=None, limit=None):
    raw = {"name": "t", "inputs": [{"path": str(folder)}], "output": {"dir": str(out), "samples_per_shard": samples_per_shard}}
    raw |= {"executor": {"backend": "sequential", "n_jobs": 1}, "images": SMALL, "synthesis": synthesis or {}}
    raw |= {"depth": depth or {}}
    return run(manifest_module.validate(raw), progress=False, limit=limit)


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("photos")
    write_photos(folder, 4)
    return folder


def first_shard_lines(caplog) -> list[str]:
    return [record.getMessage() for record in caplog.records if "(the first finished" in record.getMessage()]


def test_a_disparity_range_above_the_images_width_is_named_after_the_first_shard(photos, tmp_path, caplog):
    small_run(photos, tmp_path / "out", {"max_disparity": [400.0, 500.0]})  # images 96 px wide
    [line] = first_shard_lines(caplog)
    assert "right views are mostly holes" in line and "median width 96 px" in line and "synthesis.max_disparity" in line
    assert "depth.precomputed.scale" in line  # a KITTI-style map read without its 1/256 reads so too


def test_extra_views_that_are_mostly_holes_are_named_after_the_first_shard(photos, tmp_path, caplog):
    """synthesis.views [1.0, 100] made a view of the background alone in every sample, unwarned: the
    right views, which the check looked at, were fine."""
    small_run(photos, tmp_path / "far", {"views": [1.0, 100.0], "max_disparity": [8.0, 14.0]})  # images 96 px wide
    [line] = first_shard_lines(caplog)
    assert "its extra views at baseline 100 (median hole fraction 0.9" in line and ") are mostly holes, each" in line
    assert "check synthesis.views" in line
    caplog.clear()
    small_run(photos, tmp_path / "near", {"views": [-1.0, 1.0, 2.0], "max_disparity": [8.0, 14.0]})  # no line
    assert first_shard_lines(caplog) == []


def upscale_lines(tmp_path, caplog, min_size, photos=4, logo=False) -> list[str]:
    """The first-shard lines of a run of ``photos`` 640x400 photos (and a 320x240 logo) at ``min_size``."""
    write_photos(tmp_path / "photos", photos)
    if logo:
        cv2.imwrite(str(tmp_path / "photos" / "logo.png"), np.full((240, 320, 3), 200, np.uint8))
    raw = {"name": "t", "inputs": [{"path": str(tmp_path / "photos")}], "output": {"dir": str(tmp_path / "out")}}
    raw |= {"executor": {"backend": "sequential"}, "images": {"min_size": min_size}}
    caplog.clear()
    run(manifest_module.validate(raw), progress=False)
    return first_shard_lines(caplog)


def test_inputs_upscaled_by_a_min_size_written_height_first_are_named(tmp_path, caplog):
    """images.min_size [320, 608] (the loader's crop order) blew every 640x400 photo up 1.52x, silently."""
    [line] = upscale_lines(tmp_path / "wrong", caplog, [320, 608])
    assert "4 of its 4 samples are their inputs upscaled, the median 1.52x" in line
    assert "images.min_size [320, 608] looks written height first: it is [width, height]" in line
    [before] = portrait_crop_lines(caplog)  # named before any image too, as validate names it
    assert before.startswith(PORTRAIT_CROP) and "write [608, 320] unless a portrait crop is meant" in before
    assert not upscale_lines(tmp_path / "right", caplog, [608, 320]) and not portrait_crop_lines(caplog)


def test_inputs_smaller_than_a_landscape_crop_are_named_as_grown_to_it(tmp_path, caplog):
    [line] = upscale_lines(tmp_path, caplog, [960, 600])
    assert "the median 1.50x" in line and "height first" not in line
    assert "smaller than the training crop, images.min_size [960, 600]" in line and "images.max_upscale (now 2.0)" in line


def test_one_small_logo_of_a_small_shard_is_no_upscale_warning(tmp_path, caplog):
    """A shard of a photo and a 320x240 logo (grown 1.9x to the default crop): a median of 1.45x, of one file."""
    assert not upscale_lines(tmp_path, caplog, [608, 320], photos=1, logo=True)


PORTRAIT_CROP = (
    "images.min_size [320, 608] is [width, height]: a crop taller than wide; the loaders' crop is (h, w), "
    "so crop=(320, 608) is min_size [608, 320]"
)


def portrait_crop_lines(caplog) -> list[str]:
    return [record.getMessage() for record in caplog.records if "a crop taller than wide" in record.getMessage()]


@pytest.mark.parametrize(("min_size", "named"), [([320, 608], True), ([608, 320], False), ([320, 320], False)])
def test_validate_names_a_min_size_taller_than_wide(tmp_path, min_size, named):
    write_photos(tmp_path / "photos", 1)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(
        json.dumps({"name": "t", "inputs": [{"path": str(tmp_path / "photos")}], "images": {"min_size": min_size}})
    )
    result = CliRunner().invoke(main, ["validate", str(manifest)])
    assert result.exit_code == 0, result.output
    assert (f"# {PORTRAIT_CROP}" in result.stdout) is named


def test_a_range_of_fractions_of_a_pixel_is_named_as_no_parallax(photos, tmp_path, caplog):
    small_run(photos, tmp_path / "out", {"rule": "width", "max_disparity": [0.001, 0.002]})  # 0.1-0.2 px
    [line] = first_shard_lines(caplog)
    assert "no parallax" in line and "synthesis.rule" in line


@pytest.mark.parametrize(("scale", "max_disparity"), [(1.0, None), (0.001, None), (0.001, [1.0, 8.0])])
def test_metric_depth_in_millimetres_read_as_metres_is_named(photos, tmp_path, caplog, scale, max_disparity):
    """RGB-D depth PNGs hold millimetres: read as metres, rule metric lifted every sample's
    baseline (to metres) to reach 1 px, and nothing said so; the right scale warns of nothing,
    nor do near scenes whose baselines the rule narrowed to the range's upper bound (it said
    millimetres there too)."""
    maps = tmp_path / "maps"
    maps.mkdir()
    for i, path in enumerate(photos.glob("*.jpg")):  # 5 m at the top to 1-2 m at the bottom, in millimetres
        rows = np.linspace(5000, 1000 + 250 * i, 400, dtype=np.float32)
        np.save(maps / f"{path.stem}.npy", np.repeat(rows[:, None], 640, 1))
    precomputed = {"pattern": f"{maps}/{{stem}}.npy", "kind": "metric_depth", "scale": scale}
    synthesis = {"rule": "metric"} | ({} if max_disparity is None else {"max_disparity": max_disparity})
    small_run(photos, tmp_path / "out", synthesis, depth={"model": "precomputed", "precomputed": precomputed})
    if max_disparity is not None:  # every sample at the upper bound
        assert np.allclose(pq.read_table(tmp_path / "out" / "index.parquet")["disp_max"].to_pylist(), 8.0)
    lines = first_shard_lines(caplog)
    if scale == 0.001:
        assert lines == []
    else:
        [line] = lines
        assert "4 of its 4 samples have the same largest disparity, 1.00 px" in line
        assert "depth in millimetres needs depth.precomputed.scale 0.001" in line


def test_flat_depth_maps_are_named_after_the_first_shard(photos, tmp_path, caplog):
    maps = tmp_path / "maps"
    maps.mkdir()
    rng = np.random.default_rng(0)
    for path in photos.glob("*.jpg"):  # inverse depth varying by 0.1 %: what a mis-normalised network gives
        np.save(maps / f"{path.stem}.npy", (1 + 1e-3 * rng.random((400, 640))).astype(np.float32))
    depth = {"model": "precomputed", "precomputed": {"pattern": f"{maps}/{{stem}}.npy", "kind": "inverse_depth"}}
    small_run(photos, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, depth=depth)
    [line] = first_shard_lines(caplog)
    assert "depth maps are flat" in line and "depth.spec" in line


def test_a_run_whose_first_shard_nearly_all_fails_says_so_while_shards_remain(tmp_path, caplog):
    folder = tmp_path / "mixed"
    for i in range(4):
        (folder / f"a{i}.jpg").parent.mkdir(exist_ok=True)
        (folder / f"a{i}.jpg").write_text("not an image")  # sorted first: the whole first shard
    write_photos(folder, 4)
    summary = small_run(folder, tmp_path / "out")
    assert summary["ok"] == 4  # a warning, not a stop: the rest of the run may be fine
    [line] = first_shard_lines(caplog)
    assert "4 of its inputs failed (decode.not_an_image 4)" in line and "000000.parquet" in line


def test_two_failed_images_of_a_small_first_shard_are_no_warning(tmp_path, caplog):
    # a resumed run's first shard may be any: two bad files that share one are no run's problem
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i in range(2):
        (folder / f"a{i}.jpg").write_text("not an image")  # sorted first: the whole first shard
    write_photos(folder, 4)
    summary = small_run(folder, tmp_path / "out", samples_per_shard=2)
    assert summary["failed"] == 2 and first_shard_lines(caplog) == []


def test_the_papers_settings_warn_of_nothing(photos, tmp_path, caplog):
    small_run(photos, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, samples_per_shard=2)
    assert first_shard_lines(caplog) == []


@pytest.mark.parametrize(
    ("inputs", "per_shard", "workers", "expected"),
    [
        (600_000, 1, 16, "into 600000 shards: 1800000 files in OUT/shards"),
        (600_000, 600_000, 16, "into 1 shard: only 1 of the 16 workers has work"),
        (20_000, 5000, 16, "into 4 shards: only 4 of the 16 workers have work"),
        (600_000, 1000, 16, None),
        (88, 5000, 16, None),  # the default's one shard would leave the same workers idle
        (50_000, 1, 16, None),
    ],
)
def test_a_shard_size_that_suits_no_run_of_its_size_is_named(inputs, per_shard, workers, expected):
    warning = shard_size_warning(inputs, per_shard, workers)
    assert warning is None if expected is None else expected in warning and warning.endswith(f"makes {-(-inputs // 1000)}")


def test_validate_names_a_shard_size_that_idles_the_workers(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(8000):  # validate reads no image: empty files count as inputs
        (folder / f"{i:04d}.jpg").touch()
    manifest = tmp_path / "m.yaml"
    raw = {"name": "t", "inputs": [{"path": str(folder)}], "output": {"dir": str(tmp_path / "out"), "samples_per_shard": 4000}}
    manifest.write_text(json.dumps(raw | {"executor": {"n_jobs": 4}}))
    result = CliRunner().invoke(main, ["validate", str(manifest)])
    assert result.exit_code == 0, result.output
    assert "# output.samples_per_shard 4000 cuts the 8000 inputs into 2 shards: only 2 of the 4 workers" in result.stdout


def changed_list_lines(caplog) -> list[str]:
    return [record.getMessage() for record in caplog.records if "of another input list" in record.getMessage()]


def test_finished_shards_of_another_input_list_are_named_before_they_are_made_again(tmp_path, caplog):
    folder = tmp_path / "photos"
    write_photos(folder, 4)
    small_run(folder, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, samples_per_shard=2)
    (folder / "photo_01.jpg").rename(folder / "photo_99.jpg")  # a renamed file: the same count, another list
    caplog.clear()
    summary = small_run(folder, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, samples_per_shard=2)
    assert summary["shards_processed"] == 2  # still made again, as before: a warning, not a refusal
    [line] = changed_list_lines(caplog)
    assert "holds 2 finished shards of another input list (4 images; now 4: 1 added, 1 gone): each is made again," in line
    caplog.clear()
    small_run(folder, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, samples_per_shard=2)
    assert changed_list_lines(caplog) == []  # resumed: the list is the one the shards were made from


def test_a_damaged_input_list_file_is_written_again_not_an_error(tmp_path, caplog):
    # the run rewrites OUT/inputs.parquet; reading it for the warning must not stop the run
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    small_run(folder, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, samples_per_shard=1)
    inputs = tmp_path / "out" / "inputs.parquet"
    inputs.write_bytes(inputs.read_bytes()[:100])
    caplog.clear()
    summary = small_run(folder, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, samples_per_shard=1)
    assert summary["shards_processed"] == 0 and changed_list_lines(caplog) == []
    assert index_stage.read_parquet(inputs).num_rows == 2


def test_a_list_whose_files_moved_is_named_as_moved(tmp_path, caplog):
    listing = tmp_path / "lists" / "list.txt"  # a manifest naming a folder that moved is another manifest: refused
    listing.parent.mkdir()
    listing.write_text("".join(f"{path}\n" for path in write_photos(tmp_path / "a", 2)))
    small_run(listing, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, samples_per_shard=1)
    (tmp_path / "a").rename(tmp_path / "b")
    listing.write_text(listing.read_text().replace(f"{tmp_path / 'a'}", f"{tmp_path / 'b'}"))
    small_run(listing, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, samples_per_shard=1)
    [line] = changed_list_lines(caplog)
    assert f"(2 images; now 2: the same files under another root, {tmp_path / 'a'} before: moved?)" in line


def test_a_limit_trials_shards_are_made_again_without_a_warning(tmp_path, caplog):
    photos = tmp_path / "photos"
    write_photos(photos, 4)
    raw = {"name": "t", "inputs": [{"path": str(photos)}], "output": {"dir": str(tmp_path / "out"), "samples_per_shard": 2}}
    raw |= {"executor": {"backend": "sequential", "n_jobs": 1}, "images": SMALL, "synthesis": {"max_disparity": [4.0, 12.0]}}
    run(manifest_module.validate(raw), limit=2, progress=False)
    assert json.loads((tmp_path / "out" / "run.json").read_text())["limit"] == 2
    summary = run(manifest_module.validate(raw), progress=False)
    assert summary["shards_processed"] == 2 and changed_list_lines(caplog) == []  # the README's trial, then the run
    assert "limit" not in json.loads((tmp_path / "out" / "run.json").read_text())
    # the same start of the list without a trial before: images added (whose names sort last) are named
    shutil.copy(write_photos(tmp_path / "more", 1, start_seed=9)[0], photos / "photo_99.jpg")
    caplog.clear()
    run(manifest_module.validate(raw), progress=False)
    [line] = changed_list_lines(caplog)
    assert "(4 images; now 5: 1 added, 0 gone): each is made again," in line


def test_a_disk_too_small_for_the_rest_is_named_after_the_first_shard(photos, tmp_path, caplog, monkeypatch):
    real = shutil.disk_usage

    def nearly_full(path):
        return real(path)._replace(free=10_000)  # bytes: less than one shard's tar

    monkeypatch.setattr(early.shutil, "disk_usage", nearly_full)
    small_run(photos, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, samples_per_shard=2)
    [line] = [record.getMessage() for record in caplog.records if "free:" in record.getMessage()]
    assert "per input, the 2 inputs to do need about" in line and "GB and its disk has 0.0 GB free" in line
    caplog.clear()
    small_run(photos, tmp_path / "one", {"max_disparity": [4.0, 12.0]})  # one shard: nothing left to do
    assert not [record for record in caplog.records if "free:" in record.getMessage()]


def test_samples_without_statistics_warn_of_nothing(tmp_path):
    layout = OutputLayout(str(tmp_path / "out"))
    rows = [{"status": "ok", "hole_fraction": None, "disp_min": None, "disp_max": None, "width": 96}]
    index_stage.write_table(pa.Table.from_pylist(rows, schema=index_stage.SCHEMA), layout.shard_index(0))
    stats = ShardStats(shard=0, range=(0, 1), fingerprint="f", inputs_sha256="i", ok=1)
    assert early.first_shard_warnings(layout, stats, remaining=0) == []  # a step of one's own may leave them null


def test_more_workers_than_cores_on_this_machine_is_warned_of():
    from mfsgen.runner.early import worker_count_warning

    assert worker_count_warning(2, False, 2) is None and worker_count_warning(16, True, 2) is None  # a cluster's elsewhere
    line = worker_count_warning(16, False, 2)
    assert line is not None and line.startswith("executor.n_jobs 16 is above the 2 cores this process may use")


@pytest.mark.parametrize(
    ("largest", "scale", "says"),
    [
        (190.0, 190.0, "its largest disparities are 59 % of the image width (median 190 px in images of median width 320 px"),
        (18.0, 174.0, "its targets' largest disparity is 10 % of the scale drawn (median; 18.0 of 174 px)"),
        (70.0, 70.0, None),  # the paper's: 22 % of the width, the scale reached
    ],
)
def test_disparities_wide_for_the_images_or_far_below_the_scale_are_named(tmp_path, largest, scale, says):
    """Small images under the paper's pixel rule (up to 70 % of a 320 px width), and an
    affine-invariant depth (0 nearest) read as depth, whose spikes sharpening removes (targets of
    19 px where 193 were drawn): neither was a word, the holes staying under half."""
    layout = OutputLayout(str(tmp_path / "out"))
    row = {"status": "ok", "hole_fraction": 0.2, "disp_min": 1.0, "disp_max": largest, "width": 320, "scale": scale}
    index_stage.write_table(pa.Table.from_pylist([row] * 3, schema=index_stage.SCHEMA), layout.shard_index(0))
    stats = ShardStats(shard=0, range=(0, 3), fingerprint="f", inputs_sha256="i", ok=3)
    lines = early.first_shard_warnings(layout, stats, remaining=0)
    assert lines == [] if says is None else len(lines) == 1 and says in lines[0]


def test_targets_nearer_at_the_top_are_named_as_near_and_far_swapped(photos, tmp_path, caplog):
    """A network that outputs depth run as inverse_depth (what `models inspect` suggests when it
    cannot tell) puts the sky nearest in every sample; nothing said so."""
    maps = tmp_path / "maps"
    maps.mkdir()
    for path in photos.glob("*.jpg"):  # inverse depth falling from the top row to the bottom one
        np.save(maps / f"{path.stem}.npy", np.repeat(np.linspace(1.0, 0.2, 400, dtype=np.float32)[:, None], 640, 1))
    depth = {"model": "precomputed", "precomputed": {"pattern": f"{maps}/{{stem}}.npy", "kind": "inverse_depth"}}
    small_run(photos, tmp_path / "out", {"max_disparity": [4.0, 12.0]}, depth=depth)
    [line] = first_shard_lines(caplog)
    assert "4 of its first 4 targets are nearer at the top than at the bottom" in line and "depth.spec.output_kind" in line
    caplog.clear()
    small_run(photos, tmp_path / "trial", {"max_disparity": [4.0, 12.0]}, depth=depth, limit=2)  # the README's trial
    [line] = first_shard_lines(caplog)
    assert "2 of its first 2 targets are nearer at the top" in line


def test_a_first_shard_member_that_cannot_be_read_is_no_error_of_the_warnings(photos, tmp_path):
    """The near/far check reads the shard's disparities: one damaged meanwhile is verify's to
    report, and the run goes on."""
    small_run(photos, tmp_path / "out", {"max_disparity": [4.0, 12.0]})
    layout = OutputLayout(str(tmp_path / "out"))
    rows = pq.read_table(layout.shard_index(0)).to_pylist()
    tar = tmp_path / "out" / rows[0]["tar"]
    data = bytearray(tar.read_bytes())
    for row in rows:
        data[row["disp_offset"] : row["disp_offset"] + 16] = bytes(16)  # every disparity member damaged
    tar.write_bytes(bytes(data))
    stats = ShardStats(shard=0, range=(0, len(rows)), fingerprint="f", inputs_sha256="i", ok=len(rows))
    assert early.first_shard_warnings(layout, stats, remaining=0) == []
