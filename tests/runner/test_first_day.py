"""A new user's first day (issue 32): find-style lists of absolute paths, a run whose inputs all
fail, `validate` counting the inputs before the run, and tiny images kept out rather than blown up."""

from __future__ import annotations

import functools
import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.common.failures import SampleError
from mfsgen.common.settings import SettingsError, build
from mfsgen.common.storage import Storage
from mfsgen.images.step import ImageLoader, ImageSettings
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import TooManyFailures, run
from mfsgen.runner.safety import output_problems
from mfsgen.sources.listing import InputImage, list_inputs
from tests.helpers.photos import photo, write_photos

# Small images and a small crop keep the runs to a second or two.
SMALL = {"min_size": [64, 48], "max_long_side": 96}


def write_manifest(path: Path, inputs: list, out: Path, **extra) -> Path:
    raw = {"name": "t", "inputs": inputs, "output": {"dir": str(out), "samples_per_shard": 2, **extra.pop("output", {})}}
    raw |= {"executor": {"backend": "sequential", "n_jobs": 1}, "images": SMALL, **extra}
    path.write_text(json.dumps(raw))  # JSON is YAML
    return path


def invoke(*args: str):
    result = CliRunner().invoke(main, list(args))
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result


def error_lines(result) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.startswith("mfsgen: error:")]


@pytest.fixture
def find_list(tmp_path):
    """Photos in two folders, and the list `find /data -name '*.jpg' > work/list.txt` writes (plus
    a duplicate and a vanished file), with the output folder beside the list."""
    data = tmp_path / "data"
    files = [*write_photos(data / "a", 2), *write_photos(data / "b", 1, start_seed=5)]
    (tmp_path / "work").mkdir()
    listing = tmp_path / "work" / "list.txt"
    listing.write_text("".join(f"{p}\n" for p in [*files, files[0], data / "b" / "gone.jpg"]))
    return listing, files, tmp_path / "work" / "out"


def test_a_list_of_absolute_paths_runs_with_the_output_beside_it(find_list):
    listing, files, out = find_list
    assert output_problems([{"path": str(listing)}], str(out)) == []
    listed = list_inputs([{"path": str(listing)}])
    expected = [(str(p.parent), p.name, None) for p in files] + [(str(files[-1].parent), "gone.jpg", "list.missing")]
    assert [(i.root, i.source, i.error_code) for i in listed] == expected  # each entry its own root
    assert [i.path for i in listed[:3]] == [str(p) for p in files]
    result = invoke("run", str(write_manifest(listing.with_name("m.yaml"), [{"path": str(listing)}], out)), "--no-progress")
    assert result.exit_code == 0, result.output
    rows = pq.read_table(out / "index.parquet").to_pylist()
    assert [(r["root"], r["source"], r["status"]) for r in rows] == [(*e[:2], "failed" if e[2] else "ok") for e in expected]


def test_absolute_entries_of_a_remote_list_are_their_own_roots_too():
    store = Storage.of([("memory://first-day", None)])
    entries = b"memory://first-day/photos/x.jpg\n/first-day/other/y.jpg\nphotos/z.jpg\n../../w.jpg\n"
    store.put_bytes("memory://first-day/lists/a.txt", entries)
    listed = list_inputs([{"path": "memory://first-day/lists/a.txt", "root": "memory://first-day/lists"}], store=store)
    assert [(i.root, i.source, i.error_code) for i in listed] == [
        ("memory://first-day/photos", "x.jpg", None),
        ("memory://first-day/other", "y.jpg", None),
        ("memory://first-day/lists", "photos/z.jpg", None),
        ("memory://first-day/lists", "../../w.jpg", "list.escapes_root"),
    ]


def test_relative_entries_keep_their_root_and_may_not_escape_it(tmp_path):
    write_photos(tmp_path / "photos" / "sub", 1)
    (tmp_path / "outside.jpg").write_bytes(b"x")
    listing = tmp_path / "photos" / "list.txt"
    absolute_inside = tmp_path / "photos" / "sub" / "photo_00.jpg"
    listing.write_text(f"sub/photo_00.jpg\n../outside.jpg\n{absolute_inside}\n")
    kept, escaping = list_inputs([{"path": str(listing)}])  # the absolute entry is the same file: listed once
    assert (kept.root, kept.source, kept.error_code) == (str(tmp_path / "photos"), "sub/photo_00.jpg", None)
    assert (escaping.source, escaping.error_code) == ("../outside.jpg", "list.escapes_root")


def test_an_output_inside_a_folder_of_listed_images_is_still_refused(find_list, tmp_path):
    listing, files, _ = find_list
    [problem] = output_problems([{"path": str(listing)}], str(files[0].parent / "out"))
    assert f"is inside the folder of inputs[0]'s images {files[0].parent}" in problem
    [problem] = output_problems([{"path": str(listing)}], str(tmp_path / "data"))
    assert "contains the folder of inputs[0]'s images" in problem
    [problem] = output_problems([{"path": str(listing)}], str(listing.parent))
    assert f"contains inputs[0].path {listing}" in problem


def test_a_run_whose_every_input_fails_exits_1_with_one_line_and_keeps_its_outputs(tmp_path):
    (tmp_path / "photos").mkdir()
    for name in ("a.jpg", "b.jpg", "c.jpg"):
        (tmp_path / "photos" / name).write_bytes(b"not a jpeg")
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], tmp_path / "out")
    for _ in range(2):  # the rerun resumes (nothing to redo) and says so again
        result = invoke("run", str(manifest), "--no-progress")
        assert result.exit_code == 1
        [line] = error_lines(result)
        assert "3 of 3 inputs failed (100 %): every input failed" in line and "decode.not_an_image (3)" in line
    assert pq.read_table(tmp_path / "out" / "index.parquet").column("status").to_pylist() == ["failed"] * 3
    with pytest.raises(TooManyFailures) as raised:  # from Python: the summary comes with the error
        run(manifest_module.load(manifest), progress=False)
    assert raised.value.summary["failed"] == 3
    tolerant = write_manifest(
        tmp_path / "t.yaml", [{"path": str(tmp_path / "photos")}], tmp_path / "out", output={"max_failed_fraction": 1}
    )
    assert invoke("run", str(tolerant), "--no-progress").exit_code == 0  # a bound of 1 accepts every failure


@pytest.mark.parametrize(("bound", "code"), [(0.2, 1), (0.5, 0), (None, 0), (0.0, 1)])
def test_a_run_above_the_users_failure_bound_exits_1(tmp_path, bound, code):
    write_photos(tmp_path / "photos", 2)
    (tmp_path / "photos" / "broken.jpg").write_bytes(b"not a jpeg")
    output = {} if bound is None else {"max_failed_fraction": bound}
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], tmp_path / "out", output=output)
    result = invoke("run", str(manifest), "--no-progress")
    assert result.exit_code == code, result.output
    if code:
        [line] = error_lines(result)
        assert f"1 of 3 inputs failed (33 %): more than output.max_failed_fraction {bound:g} failed" in line
    assert (tmp_path / "out" / "index.parquet").is_file()


def test_the_failure_bound_is_not_part_of_the_fingerprint():
    raw = {"name": "t", "inputs": [{"path": "x"}]}
    loose = manifest_module.validate({**raw, "output": {"max_failed_fraction": 0.9}})
    assert manifest_module.fingerprint(loose) == manifest_module.fingerprint(manifest_module.validate(raw))
    with pytest.raises(manifest_module.ManifestError, match="output.max_failed_fraction"):
        manifest_module.validate({**raw, "output": {"max_failed_fraction": 1.5}})


def test_a_resume_with_another_network_thread_count_is_refused_and_validate_says_so(tmp_path):
    """ONNX Runtime's floats depend on its thread count (executor.threads, 1 when null): a run
    resumed with another would mix samples of both; a run.json from before it was recorded resumes."""
    write_photos(tmp_path / "photos", 3)
    out, inputs = tmp_path / "out", [{"path": str(tmp_path / "photos")}]
    started = write_manifest(tmp_path / "m.yaml", inputs, out, output={"samples_per_shard": 1})
    assert invoke("run", str(started), "--no-progress", "--limit", "1").exit_code == 0  # a run cut short
    assert json.loads((out / "run.json").read_text())["network_threads"] == 1
    other = write_manifest(tmp_path / "t.yaml", inputs, out, output={"samples_per_shard": 1})
    raw = json.loads(other.read_text())
    other.write_text(json.dumps(raw | {"executor": {**raw["executor"], "threads": 2}}))
    refused = invoke("run", str(other), "--no-progress")
    problem = f"{out} holds a run whose networks ran on 1 ONNX Runtime thread(s), and this one's would on 2"
    assert refused.exit_code == 1 and error_lines(refused) == [
        f"mfsgen: error: {problem}: a network's floats depend on the count, so its samples would differ; "
        "set executor.threads: 1 to resume it; rerun with --overwrite to replace it, or choose another --out"
    ]
    assert f"# output.dir {problem}" in invoke("validate", str(other)).stdout
    fingerprint = json.loads((out / "run.json").read_text())["fingerprint"]
    (out / "run.json").write_text(json.dumps({"fingerprint": fingerprint, "network_threads": "1"}))
    assert "network_threads is '1', not a count" in invoke("run", str(started), "--no-progress").output  # not "1 ... would on 1"
    (out / "run.json").write_text(json.dumps({"fingerprint": fingerprint}))
    assert invoke("run", str(started), "--no-progress").exit_code == 0  # written before the count was recorded


def test_validate_counts_the_inputs_without_reading_an_image(tmp_path):
    write_photos(tmp_path / "photos", 2)
    (tmp_path / "photos" / "broken.jpg").write_bytes(b"not a jpeg")  # counted: validate decodes nothing
    listing = tmp_path / "photos" / "list.txt"
    listing.write_text("photo_00.jpg\nmissing.jpg\n../x.jpg\n")
    inputs = [{"path": str(tmp_path / "photos")}, {"path": str(listing)}]
    result = invoke("validate", str(write_manifest(tmp_path / "m.yaml", inputs, tmp_path / "out")))
    assert result.exit_code == 0, result.output
    assert f"# inputs[0] {tmp_path / 'photos'}: 3 images\n" in result.stdout
    assert (
        f"# inputs[1] {listing}: 1 images, 2 ruled out by listing (list.missing 1, list.escapes_root 1); "
        "1 of them listed by an input before it too, made once (as that input's); "  # photo_00.jpg
        f"first ruled out: 'missing.jpg', file not found at {tmp_path / 'photos' / 'missing.jpg'} "
        "(a list's relative entries start at its root)\n"
    ) in result.stdout


def test_validate_notes_an_output_folder_holding_another_manifests_run(tmp_path):
    write_photos(tmp_path / "photos", 1)
    out = tmp_path / "out"
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], out)
    note = f"# output.dir {out} holds a run of a different manifest: `mfsgen run` refuses it; add --overwrite"
    assert invoke("run", str(manifest), "--no-progress").exit_code == 0
    assert note not in invoke("validate", str(manifest)).stdout  # its own run
    (out / "run.json").write_text(json.dumps({"fingerprint": "of another manifest"}))
    result = invoke("validate", str(manifest))
    assert result.exit_code == 0 and note in result.stdout  # a run with --overwrite goes ahead
    assert note not in invoke("run", str(manifest), "--dry-run", "--out", str(tmp_path / "new")).stdout
    (tmp_path / "no_out.yaml").write_text(json.dumps({"name": "t", "inputs": [{"path": str(tmp_path / "photos")}]}))
    unset = invoke("validate", str(tmp_path / "no_out.yaml"))
    assert unset.exit_code == 0 and "# output.dir is not set: `mfsgen run` needs --out DIR" in unset.stdout


def test_validate_says_how_many_threads_the_networks_get(tmp_path):
    write_photos(tmp_path / "photos", 1)
    raw = {"name": "t", "inputs": [{"path": str(tmp_path / "photos")}], "executor": {"n_jobs": 2}}
    (tmp_path / "m.yaml").write_text(json.dumps(raw))
    default = invoke("validate", str(tmp_path / "m.yaml"))
    assert default.exit_code == 0 and "# ONNX Runtime: 1 thread in every process (executor.threads; null: 1)" in default.stdout
    (tmp_path / "four.yaml").write_text(json.dumps(raw | {"executor": {"n_jobs": 2, "threads": 4}}))
    four = invoke("validate", str(tmp_path / "four.yaml"))
    assert "# ONNX Runtime: 4 threads in every process" in four.stdout and "resume a run with the same count\n" in four.stdout


@pytest.mark.parametrize(
    ("source", "message"),
    [
        ({"glob": "*.png"}, "inputs[0].glob: '*.png' matched nothing in"),
        ({}, "lists no images (no file ends in .jpg"),
        (
            {"list": "../a.jpg\n../b.jpg\n"},
            "inputs[0]: every one of its 2 entries fails before any image is read (list.escapes_root 2)",
        ),
        ({"list": "# nothing yet\n"}, "lists no images (the list has no entries)"),
        (
            {"link": "elsewhere.jpg"},
            "(list.escapes_root 1); a folder's links must lead inside it: list their absolute paths in a .txt",
        ),
    ],
)
def test_validate_names_an_input_that_gives_the_run_nothing(tmp_path, source, message):
    folder = tmp_path / "photos"
    folder.mkdir()
    cv2.imwrite(str(tmp_path / "elsewhere.jpg"), photo(0))  # not below the folder: not listed
    path = folder
    if "list" in source:
        path = folder / "list.txt"
        path.write_text(source.pop("list"))
    if "link" in source:
        (folder / source.pop("link")).symlink_to(tmp_path / "elsewhere.jpg")
    result = invoke("validate", str(write_manifest(tmp_path / "m.yaml", [{"path": str(path), **source}], tmp_path / "out")))
    assert result.exit_code == 1
    assert message in result.stderr


def item(tmp_path: Path, width: int, height: int) -> InputImage:
    pixels = np.random.default_rng(width * height).integers(0, 256, (height, width, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / f"{width}x{height}.png"), pixels)
    return InputImage(0, str(tmp_path), f"{width}x{height}.png", "test")


@pytest.mark.parametrize(
    ("size", "code"), [((100, 130), "resize.too_small"), ((300, 300), "resize.too_small"), ((1024, 134), "resize.aspect_ratio")]
)
def test_tiny_and_banner_images_are_refused_not_blown_up(tmp_path, size, code):
    loader = ImageLoader(ImageSettings())
    with pytest.raises(SampleError) as refused:
        loader.load(item(tmp_path, *size))
    assert refused.value.code == code
    assert ("images.max_upscale is 2" if code == "resize.too_small" else "past images.max_long_side 1280") in str(refused.value)


def test_the_upscale_bound_is_a_setting_and_max_long_side_always_holds(tmp_path):
    assert ImageLoader(ImageSettings()).load(item(tmp_path, 320, 240)).image.shape == (456, 608, 3)  # 1.9x: within 2
    generous = ImageLoader(ImageSettings(max_upscale=8))
    assert generous.load(item(tmp_path, 100, 130)).image.shape == (790, 608, 3)
    with pytest.raises(SampleError, match="too elongated"):
        generous.load(item(tmp_path, 1024, 134))
    # a fill's background is only resized: it is not a sample
    assert ImageLoader(ImageSettings()).load(item(tmp_path, 100, 130), bounded=False).image.shape == (790, 608, 3)
    crop_wins = ImageLoader(ImageSettings(max_long_side=320))  # a limit below the crop: the crop's side
    assert crop_wins.load(item(tmp_path, 640, 400)).image.shape == (380, 608, 3)
    with pytest.raises(SettingsError, match="max_upscale"):
        build(ImageSettings, {"max_upscale": 0.5}, "images")


def test_every_pixel_of_an_image_within_the_bound_is_unchanged(tmp_path):
    """The bound only refuses: an image it accepts is resized exactly as before (bicubic growth)."""
    source = item(tmp_path, 400, 300)
    image = ImageLoader(ImageSettings()).load(source).image
    decoded = cv2.cvtColor(cv2.imread(source.path), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(image, cv2.resize(decoded, (608, 456), interpolation=cv2.INTER_CUBIC))


def _validate_glob(tmp_path: Path, folder: Path, glob: str):
    """`mfsgen validate` of a manifest whose one input is ``folder`` walked with ``glob``."""
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(folder), "glob": glob}], tmp_path / "out")
    return invoke("validate", str(manifest))


def test_validate_says_what_a_glob_leaves_out_for_letter_case(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    for name in ("a.jpg", "B.JPG", "c.Jpg"):
        cv2.imwrite(str(folder / name), photo(0))

    validate = functools.partial(_validate_glob, tmp_path, folder)

    hint = "2 more match it but for letter case (a glob is case-sensitive: '*.[jJ][pP][gG]' takes both)"
    some = validate("*.jpg")
    assert some.exit_code == 0 and f"{folder}: 1 images; {hint}" in some.stdout
    deep = validate("**/*.jpg")  # walks as '*.jpg' does
    assert deep.exit_code == 0 and f"{folder}: 1 images; {hint}" in deep.stdout
    both = validate("*.[jJ][pP][gG]")
    assert both.exit_code == 0 and f"{folder}: 3 images\n" in both.stdout
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(folder), "glob": "*.jpg"}], tmp_path / "out")
    ran = invoke("run", str(manifest), "--no-progress")  # the run says it too, before any image
    assert ran.exit_code == 0 and f"mfsgen: WARNING: inputs[0] {folder}: {hint}\n" in ran.stderr
    (folder / "a.jpg").unlink()
    none = validate("*.jpg")
    assert none.exit_code == 1 and f"'*.jpg' matched nothing in {folder}; {hint}" in none.stderr


def test_validate_says_what_a_glob_leaves_out_for_the_extension_spelt_otherwise(tmp_path):
    folder = tmp_path / "photos"
    (folder / "sub").mkdir(parents=True)
    jpeg = cv2.imencode(".jpg", photo(0))[1].tobytes()
    for name in ("a.jpg", "b.jpeg", "sub/c.JPEG", "d.jfif"):
        (folder / name).write_bytes(jpeg)
    for name in ("e.png", "f.tiff"):
        cv2.imwrite(str(folder / name), photo(0))

    validate = functools.partial(_validate_glob, tmp_path, folder)

    spelt = "more are its format with the extension spelt otherwise"
    some = validate("**/*.jpg")
    assert some.exit_code == 0, some.output
    assert f"{folder}: 1 images; 3 {spelt} (.jfif 1, .jpeg 2): a folder without a glob takes every image extension" in some.stdout
    tif = validate("*.tif")  # nothing matches: the refusal says it
    assert tif.exit_code == 1 and f"1 {spelt} (.tiff 1)" in tif.stderr
    assert spelt not in validate("*.png").stdout and spelt not in validate("*.jp*g").stdout


def test_validate_says_which_images_an_input_before_lists_too(tmp_path):
    # photos/ and photos/sub/ both given: the run makes each image once, and validate's counts say so
    write_photos(tmp_path / "photos", 1)
    write_photos(tmp_path / "photos" / "sub", 2)
    inputs = [{"path": str(tmp_path / "photos")}, {"path": str(tmp_path / "photos" / "sub")}]
    result = invoke("validate", str(write_manifest(tmp_path / "m.yaml", inputs, tmp_path / "out")))
    assert result.exit_code == 0, result.output
    assert f"# inputs[0] {tmp_path / 'photos'}: 3 images\n" in result.stdout
    sub = tmp_path / "photos" / "sub"
    repeated = "2 of them listed by an input before it too, made once (as that input's)"
    assert f"# inputs[1] {sub}: 2 images; {repeated}\n" in result.stdout
    ran = invoke("run", str(write_manifest(tmp_path / "m.yaml", inputs, tmp_path / "out")), "--no-progress")
    assert ran.exit_code == 0 and ran.stdout.startswith("3 samples, 0 failed")


def test_run_dry_run_checks_as_validate_does_and_writes_nothing(tmp_path):
    write_photos(tmp_path / "photos", 2)
    out = tmp_path / "out"
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], out)
    result = invoke("run", str(manifest), "--dry-run")
    assert result.exit_code == 0, result.output
    assert f"# inputs[0] {tmp_path / 'photos'}: 2 images" in result.stdout and not out.exists()
    empty = write_manifest(tmp_path / "e.yaml", [{"path": str(tmp_path / "photos"), "glob": "*.png"}], out)
    refused = invoke("run", str(empty), "--dry-run", "--out", str(tmp_path / "elsewhere"))
    assert refused.exit_code == 1 and "matched nothing" in refused.stderr
    assert not out.exists() and not (tmp_path / "elsewhere").exists()


def test_validate_counts_images_of_formats_a_folder_is_not_walked_for(tmp_path):
    folder = tmp_path / "phone"
    (folder / "2024").mkdir(parents=True)
    cv2.imwrite(str(folder / "a.jpg"), photo(0))
    for name in ("IMG_1.HEIC", "2024/IMG_2.heic", "b.avif", "notes.txt"):
        (folder / name).write_bytes(b"\0" * 64)
    hint = "3 files of formats a folder is not walked for are left out (.avif 1, .heic 2): convert them, or list them in a .txt"
    manifest = validate_and_run_say(tmp_path, folder, "1 images", hint)
    (folder / "a.jpg").unlink()
    none = invoke("validate", str(manifest))
    assert none.exit_code == 1 and f"{folder} lists no images (no file ends in .jpg" in none.stderr and hint in none.stderr


def test_jfif_jpegs_are_walked_and_linked_folders_are_counted_not_followed(tmp_path):
    """A folder of links to datasets on another disk listed none of their images, and said
    nothing; web JPEGs saved as .jfif / .jpe were left out without a word."""
    write_photos(tmp_path / "nas" / "kitti", 2)
    folder = tmp_path / "data"
    (folder / "mine").mkdir(parents=True)
    cv2.imwrite(str(folder / "mine" / "a.jpg"), photo(0))
    (folder / "mine" / "a.jpg").rename(folder / "mine" / "cat.JFIF")
    cv2.imwrite(str(folder / "dog.jpe"), photo(1))
    (folder / "kitti").symlink_to(tmp_path / "nas" / "kitti")
    (folder / "mine" / "more").symlink_to(tmp_path / "nas" / "kitti")
    hint = "2 linked folders are not walked (kitti, mine/more): give each as an input of its own, or list its images in a .txt"
    validate_and_run_say(tmp_path, folder, "2 images", hint)


def validate_and_run_say(tmp_path, folder, listed: str, hint: str):
    """The manifest of input ``folder``, after `validate` printed its line (``listed``, then
    ``hint``) and a run warned of ``hint`` before any image."""
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(folder)}], tmp_path / "out")
    result = invoke("validate", str(manifest))
    assert result.exit_code == 0 and f"{folder}: {listed}; {hint}" in result.stdout
    ran = invoke("run", str(manifest), "--no-progress")
    assert ran.exit_code == 0 and f"mfsgen: WARNING: inputs[0] {folder}: {hint}" in ran.stderr
    return manifest


def test_validate_names_a_folder_one_level_too_high_that_walks_several_splits(tmp_path):
    coco = tmp_path / "coco"
    write_photos(coco / "train2017", 2)
    write_photos(coco / "val2017", 1)
    (coco / "annotations").mkdir()
    cv2.imwrite(str(coco / "annotations" / "x.png"), photo(3))  # not a split: left out of the count
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(coco)}], tmp_path / "out")
    result = invoke("validate", str(manifest))
    hint = "it holds the images of several splits (train2017/ 2, val2017/ 1), walked all together"
    assert result.exit_code == 0 and f"{coco}: 4 images; {hint}" in result.stdout
    ran = invoke("run", str(manifest), "--no-progress")  # the run says it too, before any image
    assert ran.exit_code == 0 and f"mfsgen: WARNING: inputs[0] {coco}: {hint}" in ran.stderr
    for fine in ({"path": str(coco / "train2017")}, {"path": str(coco), "recipe": "coco2017"}):
        result = invoke("validate", str(write_manifest(tmp_path / "m.yaml", [fine], tmp_path / "out")))
        assert result.exit_code == 0 and "several splits" not in result.stdout


def test_validate_gives_no_split_hint_for_folders_of_one_split(tmp_path):
    places = tmp_path / "places365"  # its categories train_railway/, train_station/platform/...
    write_photos(places / "t" / "train_railway", 1)
    write_photos(places / "t" / "train_station" / "platform", 1)
    result = invoke("validate", str(write_manifest(tmp_path / "m.yaml", [{"path": str(places)}], tmp_path / "out")))
    assert result.exit_code == 0 and f"{places}: 2 images" in result.stdout and "several splits" not in result.stdout


def test_a_folder_walk_passes_over_hidden_and_appledouble_files_and_validate_counts_them(tmp_path):
    """A folder copied from a Mac holds a ``._`` AppleDouble file (no image) beside each photo; one on a
    Synology NAS an ``@eaDir/`` of thumbnails."""
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    for name in (
        "._photo_00.jpg",
        "__MACOSX/._photo_01.jpg",
        ".thumbnails/photo_00.jpg",
        ".DS_Store",
        "@eaDir/photo_00.jpg/SYNOFILE_THUMB_XL.jpg",
    ):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(b"\0\5\26\7\0\2\0\0Mac OS X        ")
    for glob in (None, "**/*.jpg"):
        source = {"path": str(folder)} | ({} if glob is None else {"glob": glob})
        assert [i.source for i in list_inputs([source])] == ["photo_00.jpg", "photo_01.jpg"]
        result = invoke("validate", str(write_manifest(tmp_path / "m.yaml", [source], tmp_path / "out")))
        hint = "4 hidden files passed over (names starting with '.', as macOS's ._*, __MACOSX/ and @eaDir/)"
        assert result.exit_code == 0 and f"{folder}: 2 images; {hint}" in result.stdout
    store = Storage.of([("memory://hidden", None)])
    for name in (
        "photos/a.jpg",
        "photos/._a.jpg",
        "photos/.cache/b.jpg",
        "photos/__MACOSX/._a.jpg",
        "photos/@eaDir/a.jpg/SYNOFILE_THUMB_M.jpg",
    ):
        store.put_bytes(f"memory://hidden/{name}", b"x")
    assert [i.source for i in list_inputs([{"path": "memory://hidden/photos"}], store=store)] == ["a.jpg"]


@pytest.mark.parametrize(
    ("entry", "hint"),
    [
        ('"photos/photo_00.jpg"', "the entry is in quotes, which are part of a list's names: write it without them"),
        ("photos\\photo_00.jpg", "'\\' is no folder separator here (a Windows path?): write folders with '/'"),
        (
            "https://example.com/photo.jpg",
            "it is a URL: a local list's entries are paths on this machine (download the images, list their files)",
        ),
        ("~/photos/photo_00.jpg", "'~' is not expanded in a list: write the path from / (or relative to the list's root)"),
    ],
)
def test_a_list_entry_written_as_windows_or_a_browser_writes_it_says_why_it_is_missing(tmp_path, entry, hint):
    write_photos(tmp_path / "lists" / "photos", 1)
    listing = tmp_path / "lists" / "list.txt"
    listing.write_bytes(f"\ufeff# exported on Windows\r\n{entry}  \r\n\r\nmissing.jpg\r\n".encode())
    named, plain = list_inputs([{"path": str(listing)}])
    assert (named.source, named.error_code, named.error) == (entry, "list.missing", f"file not found; {hint}")
    where = tmp_path / "lists" / "missing.jpg"
    assert (plain.error_code, plain.error) == (
        "list.missing",
        f"file not found at {where} (a list's relative entries start at its root)",
    )
    result = invoke("validate", str(write_manifest(tmp_path / "m.yaml", [{"path": str(listing)}], tmp_path / "out")))
    assert result.exit_code == 1 and error_lines(result) == [
        f"mfsgen: error: {tmp_path / 'm.yaml'}: inputs[0]: every one of its 2 entries fails before any image is "
        f"read (list.missing 2); first ruled out: {entry!r}, file not found; {hint}"
    ]


def test_a_refused_resume_names_the_keys_the_manifest_changed(tmp_path):
    write_photos(tmp_path / "photos", 1)
    out = tmp_path / "out"
    first = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], out)
    assert invoke("run", str(first), "--no-progress").exit_code == 0
    edited = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], out, name="u", seed=1)
    refused = invoke("run", str(edited), "--no-progress", "--n-jobs", "2")  # executor changes are no change
    changed = f"{out} holds a run of a different manifest (name 't' there, 'u' here; seed 0 there, 1 here)"
    assert refused.exit_code == 1 and error_lines(refused) == [
        f"mfsgen: error: {changed}; rerun with --overwrite to replace it, or choose another --out"
    ]
    assert f"# output.dir {changed}: `mfsgen run` refuses it" in invoke("validate", str(edited)).stdout
    (out / "manifest.resolved.yaml").unlink()  # no record to compare: the refusal alone
    bare = invoke("run", str(edited), "--no-progress")
    assert bare.exit_code == 1 and f"{out} holds a run of a different manifest; rerun" in bare.stderr


def test_a_refused_resume_of_a_path_written_otherwise_says_how_to_resume(tmp_path, monkeypatch):
    # 'photos' from the manifest's folder, then the same folder by its absolute path: the answer
    # is to write it as the run did, not --overwrite (which would replace hours of samples)
    write_photos(tmp_path / "photos", 1)
    monkeypatch.chdir(tmp_path)
    first = write_manifest(tmp_path / "m.yaml", [{"path": "photos"}], tmp_path / "out")
    assert invoke("run", str(first), "--no-progress").exit_code == 0
    for spelling in (str(tmp_path / "photos"), "./photos/"):
        again = write_manifest(tmp_path / "m.yaml", [{"path": spelling}], tmp_path / "out")
        refused = invoke("run", str(again), "--no-progress")
        assert refused.exit_code == 1
        assert (
            f"(inputs[0].path 'photos' there, {spelling!r} here: the same path, written otherwise; "
            "write it 'photos' as the run did to resume it)"
        ) in refused.stderr
    (tmp_path / "elsewhere").mkdir()
    other = write_manifest(tmp_path / "m.yaml", [{"path": "elsewhere"}], tmp_path / "out")
    assert "the same path" not in invoke("run", str(other), "--no-progress").stderr


def test_a_refused_resume_reads_the_folders_manifest_record_with_a_manifests_checks(tmp_path):
    # someone else's folder: a record of nested aliases (over a million values) is no record to compare, not a
    # message of a million values (nor, nested deeper, hours of expanding them)
    write_photos(tmp_path / "photos", 1)
    out = tmp_path / "out"
    first = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], out)
    assert invoke("run", str(first), "--no-progress").exit_code == 0
    levels = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    levels += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 6)]
    (out / "manifest.resolved.yaml").write_text("\n".join(levels) + "\nname: *a5\n")
    edited = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], out, name="u")
    refused = invoke("run", str(edited), "--no-progress")
    assert refused.exit_code == 1 and error_lines(refused) == [
        f"mfsgen: error: {out} holds a run of a different manifest; rerun with --overwrite to replace it, or choose another --out"
    ]


def test_a_pipeline_given_for_a_manifest_and_a_manifest_for_a_pipeline_are_named(tmp_path):
    pipeline = Path(__file__).parents[2] / "pipelines" / "mfs.yaml"
    as_manifest = invoke("validate", str(pipeline))
    assert as_manifest.exit_code == 2 and error_lines(as_manifest) == [
        f"mfsgen: error: {pipeline}: (top level): this is a pipeline file (it has 'steps' or 'extends'), not a "
        "manifest: a manifest names it with `pipeline: PATH` beside its name, inputs and output (docs/usage.md, "
        "Pipelines and manifests)"
    ]
    write_photos(tmp_path / "photos", 1)
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], tmp_path / "out")
    as_pipeline = invoke("validate", str(manifest), "--pipeline", str(manifest))
    assert as_pipeline.exit_code == 2 and f"pipeline {manifest}: is a manifest (it has 'inputs'), not a pipeline" in (
        as_pipeline.stderr
    )
    file_name = invoke("validate", str(manifest), "--pipeline", "mfs.yaml")
    assert file_name.exit_code == 2 and error_lines(file_name) == [
        f"mfsgen: error: {manifest}: pipeline file mfs.yaml does not exist; the shipped pipeline of that name is `pipeline: mfs`"
    ]


@pytest.mark.parametrize(
    ("header", "hint"),
    [
        ("filename,label", "(columns: ['filename', 'label']): set the input's `column` to the one that holds the paths"),
        ("path;label", "(columns: ['path;label']): its header is one column, split by ';': a .csv list is read comma-separated"),
    ],
)
def test_a_csv_list_without_the_column_says_what_to_set(tmp_path, header, hint):
    (tmp_path / "list.csv").write_text(f"{header}\na.jpg,1\n")
    with pytest.raises(ValueError, match="no column 'path' ") as raised:
        list_inputs([{"path": str(tmp_path / "list.csv")}])
    assert str(raised.value).endswith(hint)


@pytest.mark.parametrize("planted", ["fifo", "device"])
def test_an_input_that_is_a_fifo_or_a_device_is_named_so_not_missing(tmp_path, planted):
    entry = tmp_path / "list.txt"
    if planted == "fifo":
        os.mkfifo(entry)
    else:
        entry.symlink_to("/dev/null")
    what = "a FIFO (named pipe)" if planted == "fifo" else "a character device"
    with pytest.raises(ValueError, match=re.escape(f"input {entry}: is {what}, not a folder or a list file")):
        list_inputs([{"path": str(entry)}])


def test_a_run_names_the_current_folder_of_a_relative_input_it_cannot_find(tmp_path, monkeypatch):
    (tmp_path / "project").mkdir()
    write_photos(tmp_path / "project" / "photos", 1)
    manifest = write_manifest(tmp_path / "project" / "m.yaml", [{"path": "photos"}], tmp_path / "out")
    monkeypatch.chdir(tmp_path)  # not the manifest's folder
    result = invoke("run", str(manifest), "--no-progress")
    assert result.exit_code == 1 and error_lines(result) == [
        f"mfsgen: error: input {tmp_path / 'photos'}: no such folder or list file (relative paths start at the "
        f"current folder, {tmp_path})"
    ]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("inputs: photos\n", "inputs: 'photos' is not a list: write `- path: photos` under it"),
        ("inputs:\n  - photos\n", "inputs[0]: 'photos' is not a mapping of keys: write `path: photos` under it"),
        ("inputs: [{path: photos}]\noutput: out/x\n", "output: 'out/x' is not a mapping of keys: write `dir: out/x` under it"),
        ("input: [{path: photos}]\n", "(top level): 'inputs' is a required property; 'input' is there: write `inputs`"),
        (
            "inputs: {path: photos}\n",
            "inputs: {'path': 'photos'} is a mapping, not a list: write `- ` before its first key (a list of one)",
        ),
        (
            "inputs: [{path: photos}]\nsynthesis: {max_disparity: 200}\n",
            "synthesis.max_disparity: 200 is not a list: write 2 values in brackets, separated by commas ([a, b])",
        ),
        (
            "inputs: [{path: photos}]\nsynthesis: {max_disparity: [50 225]}\n",
            "synthesis.max_disparity: ['50 225'] is too short: a list's items are separated by commas, [50, 225], not spaces",
        ),
    ],
)
def test_a_manifest_written_by_habit_says_how_to_write_it(tmp_path, text, message):
    (tmp_path / "m.yaml").write_text(f"name: t\n{text}")
    result = invoke("validate", str(tmp_path / "m.yaml"))
    assert result.exit_code == 2 and error_lines(result) == [f"mfsgen: error: {tmp_path / 'm.yaml'}: {message}"]


def test_a_glob_with_shell_braces_that_matches_nothing_says_so(tmp_path):
    write_photos(tmp_path / "photos", 1)
    source = {"path": str(tmp_path / "photos"), "glob": "*.{jpg,jpeg}"}
    result = invoke("validate", str(write_manifest(tmp_path / "m.yaml", [source], tmp_path / "out")))
    assert result.exit_code == 1 and error_lines(result) == [
        f"mfsgen: error: {tmp_path / 'm.yaml'}: inputs[0].glob: '*.{{jpg,jpeg}}' matched nothing in {tmp_path / 'photos'}; "
        "a glob has no {a,b} alternatives: '*.jp*g' takes .jpg and .jpeg"
    ]
    ran = invoke("run", str(tmp_path / "m.yaml"), "--no-progress")  # it said "the manifest's inputs list no images" alone
    assert ran.exit_code == 1 and error_lines(ran) == [
        "mfsgen: error: the manifest's inputs list no images; a glob has no {a,b} alternatives: '*.jp*g' takes .jpg "
        "and .jpeg (`mfsgen validate MANIFEST` says why of each input)"
    ]


def test_a_glob_that_repeats_its_input_folder_says_it_is_relative_to_it(tmp_path):
    write_photos(tmp_path / "data" / "train", 1)
    source = {"path": str(tmp_path / "data"), "glob": "data/train/*.jpg"}
    result = invoke("validate", str(write_manifest(tmp_path / "m.yaml", [source], tmp_path / "out")))
    assert result.exit_code == 1 and error_lines(result) == [
        f"mfsgen: error: {tmp_path / 'm.yaml'}: inputs[0].glob: 'data/train/*.jpg' matched nothing in {tmp_path / 'data'}; "
        f"a glob is relative to path ({tmp_path / 'data'}): 'train/*.jpg' is what it names from there"
    ]


def test_an_output_folder_that_is_a_file_or_cannot_be_made_is_named_so(tmp_path):
    write_photos(tmp_path / "photos", 1)
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], tmp_path / "out")
    (tmp_path / "afile").write_text("mine")
    result = invoke("run", str(manifest), "--out", str(tmp_path / "afile"), "--no-progress")
    assert result.exit_code == 1 and error_lines(result) == [
        f"mfsgen: error: {tmp_path / 'afile'}: a file is there, not a folder"
    ]
    assert (tmp_path / "afile").read_text() == "mine"
    result = invoke("run", str(manifest), "--out", str(tmp_path / "afile" / "below"), "--no-progress")
    assert result.exit_code == 1 and error_lines(result) == [f"mfsgen: error: {tmp_path / 'afile' / 'below'}: Not a directory"]
    result = invoke("run", str(manifest), "--out", "/proc/mfsgen-out", "--no-progress")
    [line] = error_lines(result)  # then the kernel's reason (no such file there, on Linux)
    assert result.exit_code == 1 and line.startswith("mfsgen: error: /proc/mfsgen-out: cannot make this folder (")


def test_a_folder_list_or_image_given_for_the_manifest_says_to_name_it_in_one(tmp_path):
    [image] = write_photos(tmp_path / "photos", 1)
    (tmp_path / "list.txt").write_text(f"{image}\n")
    for given, what, named in [
        (tmp_path / "photos", "a folder", tmp_path / "photos"),
        (tmp_path / "list.txt", "an input list", tmp_path / "list.txt"),
        (image, "an image", tmp_path / "photos"),
    ]:
        for command in ("run", "validate"):
            result = invoke(command, str(given))
            assert result.exit_code == 2 and error_lines(result) == [
                f"mfsgen: error: {given}: is {what}, not a manifest: write a manifest (YAML: name, inputs, output) "
                f"with `inputs: [{{path: {named}}}]` (README.md, One example)"
            ]


def test_a_glob_pattern_written_into_the_path_says_how_to_split_it(tmp_path):
    write_photos(tmp_path / "photos", 1)
    pattern = tmp_path / "photos" / "**" / "*.jpg"
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(pattern)}], tmp_path / "out")
    hint = f"a path names a folder or a list, not a pattern: write `path: {tmp_path / 'photos'}` and `glob: '**/*.jpg'`"
    checked = invoke("validate", str(manifest))
    assert checked.exit_code == 1 and error_lines(checked) == [
        f"mfsgen: error: {manifest}: inputs[0].path: {pattern} does not exist (relative paths start at {Path.cwd()}); {hint}"
    ]
    ran = invoke("run", str(manifest), "--no-progress")
    assert ran.exit_code == 1 and error_lines(ran) == [f"mfsgen: error: input {pattern}: no such folder or list file; {hint}"]


def test_the_run_prints_an_example_of_each_failure_code(tmp_path):
    """The run's last lines give each code's count and its first row (a new user otherwise reads
    `1 × decode.not_an_image` and must open the index to learn which file and why)."""
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    (folder / "b_notes.jpg").write_text("not a JPEG\n" * 40)
    (folder / "c_notes.jpg").write_text("not one either")
    (folder / "d_\x1b[2Jnames.png").write_bytes(b"\x89PNG\r\n\x1a\n")  # a name that would clear the screen
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(folder)}], tmp_path / "out")
    result = invoke("run", str(manifest), "--no-progress")
    lines = [line for line in result.stdout.splitlines() if " × " in line]
    assert result.exit_code == 0 and lines[0].startswith("       2 × decode.") and ", e.g. b_notes.jpg: decode: " in lines[0]
    assert ", e.g. d_\\x1b[2Jnames.png: decode: " in lines[1] and "\x1b" not in result.stdout
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert list(summary["failure_examples"]) == list(summary["failures_by_code"])


def test_a_run_into_a_folder_of_the_users_files_that_holds_no_run_is_refused(tmp_path):
    """A plain run replaced a README.md and a summary.json of the user's with its own; --overwrite
    refused the folder (no run.json), so nothing could bring them back."""
    write_photos(tmp_path / "photos", 1)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "README.md").write_text("MINE")
    (mine / "summary.json").write_text("{}")
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], mine)
    problem = f"{mine} holds no mfsgen run (no run.json) but README.md, summary.json, which a run would replace"
    refused = invoke("run", str(manifest), "--no-progress")
    assert refused.exit_code == 1 and problem in refused.stderr
    assert (mine / "README.md").read_text() == "MINE" and (mine / "summary.json").read_text() == "{}"
    assert sorted(p.name for p in mine.iterdir()) == ["README.md", "summary.json"]  # refused before its lock
    validated = invoke("validate", str(manifest))
    assert validated.exit_code == 1 and problem in validated.stderr
    (mine / "README.md").unlink()
    (mine / "summary.json").unlink()
    (mine / "notes.txt").write_text("kept")  # no name a run writes: nothing to replace
    assert invoke("run", str(manifest), "--no-progress").exit_code == 0
    assert (mine / "notes.txt").read_text() == "kept" and (mine / "index.parquet").exists()


def test_run_dry_run_fails_where_the_run_would_refuse_the_folder_without_overwrite(tmp_path):
    write_photos(tmp_path / "photos", 1)
    out = tmp_path / "out"
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], out)
    assert invoke("run", str(manifest), "--no-progress").exit_code == 0
    (out / "run.json").write_text(json.dumps({"fingerprint": "of another manifest"}))
    refusal = f"{out} holds a run of a different manifest: `mfsgen run` refuses it; add --overwrite"
    dry = invoke("run", str(manifest), "--dry-run")
    assert dry.exit_code == 1 and refusal in dry.stderr  # so `--dry-run && sbatch ...` stops here
    assert invoke("run", str(manifest), "--dry-run", "--overwrite").exit_code == 0
    assert invoke("validate", str(manifest)).exit_code == 0  # no --overwrite to know of: a note


def test_a_leading_tilde_is_the_home_folder_in_every_path_a_run_and_an_export_take(tmp_path, monkeypatch):
    """YAML, --out=~/x and quoted arguments reach mfsgen with the ~ unexpanded: a run wrote a
    literal ./~/out folder beside the user."""
    home = tmp_path / "home"
    write_photos(home / "photos", 1)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(tmp_path)
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": "~/photos"}], Path("~/out"))
    ran = invoke("run", str(manifest), "--no-progress", "--set", "depth.cache=true", "--set", "depth.cache_dir=~/cache")
    assert ran.exit_code == 0, ran.output
    assert (home / "out" / "index.parquet").is_file() and any((home / "cache").iterdir())
    assert invoke("run", str(manifest), "--no-progress", "--out=~/other").exit_code == 0
    assert (home / "other" / "index.parquet").is_file()
    assert invoke("export", "~/out", "--format", "kitti", "~/kitti").exit_code == 0
    assert any((home / "kitti").rglob("*.png"))
    assert not (tmp_path / "~").exists()


@pytest.mark.parametrize("record", ["not json", "[1]", '{"acc": 1}'])
def test_overwrite_takes_only_a_run_json_mfsgen_wrote_for_a_run(tmp_path, record):
    """Any file named run.json made --overwrite replace the user's README.md and summary.json."""
    write_photos(tmp_path / "photos", 1)
    mine = tmp_path / "mine"
    mine.mkdir()
    for name, text in (("run.json", record), ("README.md", "MINE"), ("summary.json", "{}")):
        (mine / name).write_text(text)
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], mine)
    overwrite = invoke("run", str(manifest), "--no-progress", "--overwrite")
    assert overwrite.exit_code == 1 and "it does not hold an mfsgen run (no run.json that mfsgen wrote)" in overwrite.stderr
    plain = invoke("run", str(manifest), "--no-progress")
    assert plain.exit_code == 1 and f"{mine / 'run.json'} is not a run record mfsgen writes" in plain.stderr
    assert [(mine / name).read_text() for name in ("run.json", "README.md", "summary.json")] == [record, "MINE", "{}"]


def test_validate_loads_the_model_as_the_run_does_before_any_image(tmp_path):
    """validate and run --dry-run said nothing of a model the run refuses at once (a file that is
    no ONNX model, a spec that does not fit the graph), so `--dry-run && sbatch ...` let it by."""
    write_photos(tmp_path / "photos", 1)
    (tmp_path / "bad.onnx").write_text("not onnx")
    spec = {"input": "image", "normalisation": "none", "output_kind": "inverse_depth"}
    spec["size"] = {"policy": "fixed", "size": [64, 64]}
    depth = {"model": str(tmp_path / "bad.onnx"), "spec": spec}
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], tmp_path / "out", depth=depth)
    for command in (["validate", str(manifest)], ["run", str(manifest), "--dry-run"]):
        result = invoke(*command)
        assert result.exit_code == 1 and "depth: " in result.stderr and "is not a readable ONNX model" in result.stderr
    assert not (tmp_path / "out").exists()


def test_set_of_a_manifest_section_says_where_it_goes(tmp_path):
    write_photos(tmp_path / "photos", 1)
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], tmp_path / "out")
    result = invoke("validate", str(manifest), "--set", "executor.n_jobs=1")
    assert (
        result.exit_code == 2
        and "executor is a manifest section, not a step's: set it in the manifest (--n-jobs" in result.stderr
    )


def test_validate_checks_the_folder_a_run_gets_with_out(tmp_path):
    """A manifest without output.dir runs with --out; validate could not check that folder."""
    write_photos(tmp_path / "photos", 1)
    (tmp_path / "m.yaml").write_text(json.dumps({"name": "t", "inputs": [{"path": str(tmp_path / "photos")}]}))
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "README.md").write_text("MINE")
    result = invoke("validate", str(tmp_path / "m.yaml"), "--out", str(mine))
    assert result.exit_code == 1 and f"output.dir: {mine} holds no mfsgen run" in result.stderr
    assert invoke("validate", str(tmp_path / "m.yaml"), "--out", str(tmp_path / "new")).exit_code == 0


def test_a_resume_after_the_model_file_was_replaced_at_its_path_is_refused(tmp_path):
    """A new export written over the manifest's model file mixed two networks' samples in one
    folder without a word (verify passed it): run.json records each network's SHA-256, and a
    resume that loads another is refused; putting the file back resumes."""
    from tests.helpers.onnx_models import CONV_DEPTH_SPEC, make_conv_depth_like

    write_photos(tmp_path / "photos", 2)
    model, out = tmp_path / "depth.onnx", tmp_path / "out"
    make_conv_depth_like(model, width=4, seed=0)
    started = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "photos")}], out, output={"samples_per_shard": 1})
    raw = json.loads(started.read_text())
    started.write_text(json.dumps(raw | {"depth": {"model": str(model), "spec": CONV_DEPTH_SPEC}}))
    assert invoke("run", str(started), "--no-progress", "--limit", "1").exit_code == 0
    recorded = json.loads((out / "run.json").read_text())["models"]
    assert set(recorded) == {"depth"}
    original = model.read_bytes()
    make_conv_depth_like(model, width=4, seed=1)  # another checkpoint, the same path
    refused = invoke("run", str(started), "--no-progress")
    assert refused.exit_code == 1
    assert f"{out} holds a run whose depth network was the file of SHA-256 {recorded['depth'][:12]}..." in refused.output
    assert "put the run's file back" in refused.output and not (out / "shards" / "000001.tar").exists()
    assert invoke("run", str(started), "--dry-run").exit_code == 1  # as the run: `--dry-run && sbatch` stops here
    assert f"# output.dir {out} holds a run whose depth network was" in invoke("validate", str(started)).stdout
    model.write_bytes(original)
    assert invoke("run", str(started), "--no-progress").exit_code == 0


def test_validate_and_dry_run_refuse_a_precomputed_pattern_that_finds_no_file(tmp_path):
    """A relative pattern starts at the input's root: ``disp/{stem}.png`` for images in img/ reads
    img/disp/; validate passed it and the run failed every image as depth.missing."""
    write_photos(tmp_path / "img", 2)
    (tmp_path / "disp").mkdir()
    for i in range(2):
        np.save(tmp_path / "disp" / f"photo_{i:02d}.npy", np.full((400, 640), 30.0, np.float32))
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "img")}], tmp_path / "out")
    raw = json.loads(manifest.read_text())
    for pattern, refused in (("disp/{stem}.npy", True), ("../disp/{stem}.npy", False)):
        files = {"pattern": pattern, "kind": "disparity"}
        manifest.write_text(json.dumps(raw | {"depth": {"model": "precomputed", "precomputed": files}}))
        for command in (["validate", str(manifest)], ["run", str(manifest), "--dry-run"]):
            result = invoke(*command)
            assert result.exit_code == (1 if refused else 0), result.output
        if refused:
            looked = tmp_path / "img" / "disp" / "photo_00.npy"
            assert (
                "depth.precomputed.pattern: 'disp/{stem}.npy' gives none of the first 2 images a file: photo_00.jpg would "
                f"read {looked}, which does not exist (a relative pattern starts at the input's root"
            ) in result.output
            # the run itself checks too (it ran every image, each failing as depth.missing), writing nothing
            result = invoke("run", str(manifest), "--no-progress")
            assert result.exit_code == 1 and "gives none of the first 2 images a file" in result.output
            assert not (tmp_path / "out").exists()


def test_a_precomputed_pattern_that_gives_every_image_one_file_is_refused_before_any_image(tmp_path):
    """A pattern without a placeholder passed validate; the run failed every image as depth.ambiguous."""
    write_photos(tmp_path / "img", 2)
    np.save(tmp_path / "one.npy", np.full((400, 640), 30.0, np.float32))
    files = {"pattern": str(tmp_path / "one.npy"), "kind": "disparity"}
    depth = {"model": "precomputed", "precomputed": files}
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "img")}], tmp_path / "out", depth=depth)
    for command in (["validate", str(manifest)], ["run", str(manifest), "--dry-run"], ["run", str(manifest)]):
        result = invoke(*command, *(["--no-progress"] if command == ["run", str(manifest)] else []))
        assert result.exit_code == 1, result.output
        assert (
            f"depth.precomputed.pattern: '{tmp_path / 'one.npy'}' gives each of the first 2 images the same file"
        ) in result.output and "name each image's map with {stem}, {name}, {relpath}" in result.output
    assert not (tmp_path / "out").exists()


def test_a_precomputed_run_resumes_without_the_maps_of_its_complete_shards(tmp_path):
    """The pattern's check probes the inputs of the shards still to do: a finished run whose maps
    were deleted was refused on a rerun ('gives none of the first 4 images a file'), and a killed
    one whose first shards' maps went could not resume."""
    write_photos(tmp_path / "img", 4)
    (tmp_path / "disp").mkdir()
    for i in range(4):
        np.save(tmp_path / "disp" / f"photo_{i:02d}.npy", np.full((400, 640), 30.0, np.float32))
    files = {"pattern": str(tmp_path / "disp" / "{stem}.npy"), "kind": "disparity"}
    depth = {"model": "precomputed", "precomputed": files}
    manifest = write_manifest(tmp_path / "m.yaml", [{"path": str(tmp_path / "img")}], tmp_path / "out", depth=depth)
    assert invoke("run", str(manifest), "--no-progress").exit_code == 0
    for i in range(2):
        (tmp_path / "disp" / f"photo_{i:02d}.npy").unlink()
    for shard in (tmp_path / "out" / "shards").glob("000001*"):
        shard.unlink()  # killed before its second shard: the first's maps are gone, the second's not
    result = invoke("run", str(manifest), "--no-progress")
    assert result.exit_code == 0, result.output
    for i in range(2, 4):
        (tmp_path / "disp" / f"photo_{i:02d}.npy").unlink()
    result = invoke("run", str(manifest), "--no-progress")
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize(
    "entry", ["file:///etc/hostname", "local:///etc/hostname", "FILE:///x.jpg", "simplecache::memory://f/x.jpg"]
)
def test_a_remote_list_naming_a_url_of_another_scheme_fails_that_entry(entry):
    store = Storage.of([("memory://foreign", None)])
    store.put_bytes("memory://foreign/lists/a.txt", f"{entry}\nmemory://foreign/photos/x.jpg\nx.jpg\n".encode())
    listed = list_inputs([{"path": "memory://foreign/lists/a.txt"}], store=store)
    refused, *kept = listed
    assert (refused.source, refused.error_code) == (entry, "list.missing")
    assert "is not a memory:// URL" in (refused.error or "")
    assert [i.error_code for i in kept] == [None, None]
