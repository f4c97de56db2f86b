"""`mfsgen export`: each format read back by code written here (PFM parser, 16-bit PNG / 256)."""

from __future__ import annotations

import errno
import json
import os
import signal
import tracemalloc
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.common.codecs import encode_exr, encode_png
from mfsgen.loaders import export as export_module
from mfsgen.loaders.export import ExportError, export
from mfsgen.loaders.export_record import WRITTEN
from mfsgen.loaders.exports.base import right_disparity
from mfsgen.loaders.exports.kitti import Kitti, kitti_disparity_png
from mfsgen.loaders.exports.registry import FORMATS, export_format
from mfsgen.loaders.exports.sceneflow import NO_DISPARITY
from mfsgen.loaders.reader import open_dataset
from mfsgen.synthesis.warp import left_occlusion
from tests.helpers.shards import build_output
from tests.helpers.signals import needs_proc, threads_blocking_ctrl_c
from tests.loaders.formats import read_pfm


def read_png(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image[..., ::-1] if image.ndim == 3 else image


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    # Input 2 failed, so it has no files; disparities of 30-60 px on 96 px wide images.
    root = tmp_path_factory.mktemp("export")
    return build_output(root / "out", n=5, failed=(2,), settings={"max_disparity": [30.0, 60.0]})


def layout(fmt: str, key: str, shard: int) -> dict[str, str]:
    """The documented layouts (docs/loader.md) of an output without optional members, restated here."""
    if fmt == "sceneflow":
        g = f"TRAIN/mfsgen/{shard:06d}"
        return {
            "left": f"frames_finalpass/{g}/left/{key}.png",
            "right": f"frames_finalpass/{g}/right/{key}.png",
            "clean_left": f"frames_cleanpass/{g}/left/{key}.png",
            "clean_right": f"frames_cleanpass/{g}/right/{key}.png",
            "disparity": f"disparity/{g}/left/{key}.pfm",
            "disparity_right": f"disparity/{g}/right/{key}.pfm",  # computed: the output has no disp_right.exr
            "coverage": f"coverage/{g}/right/{key}.png",
        }
    if fmt == "kitti":
        return {
            "left": f"training/image_2/{key}_10.png",
            "right": f"training/image_3/{key}_10.png",
            "disparity": f"training/disp_occ_0/{key}_10.png",
            "disparity_right": f"training/disp_occ_1/{key}_10.png",  # computed
            "coverage": f"training/coverage_3/{key}_10.png",
        }
    levels = {}
    for level in "FHQ":
        scene = f"training{level}/{key}"
        names = (
            "im0.png",
            "im1.png",
            "disp0GT.pfm",
            "disp1GT.pfm",
            "mask1covered.png",
            "mask0nocc.png",
            "mask1nocc.png",
            "calib.txt",
        )
        levels |= {f"{level}:{name}": f"{scene}/{name}" for name in names}
    return {
        "left": levels.pop("F:im0.png"),
        "right": levels.pop("F:im1.png"),
        "disparity": levels.pop("F:disp0GT.pfm"),
        "disparity_right": levels.pop("F:disp1GT.pfm"),  # computed; MiddEval3's right-view ground truth (GT1)
        "nocc_right": levels.pop("F:mask1nocc.png"),
        "coverage": levels.pop("F:mask1covered.png"),
        "nocc": levels.pop("F:mask0nocc.png"),
        "calib": levels.pop("F:calib.txt"),
        **levels,
    }


@pytest.mark.parametrize("fmt", ["sceneflow", "kitti", "middlebury"])  # middlebury2014: test_export_loaders.py
def test_export_reads_back_as_the_shards(built, tmp_path, fmt):
    dest = tmp_path / fmt
    summary = export(built.root, dest, fmt, progress=False)
    assert summary["written"] == 4 and summary["skipped"] == 0 and summary["invalid_pixels"] == 0
    ds = open_dataset(built.root)
    assert json.loads((dest / "mfsgen_export.json").read_text())["format"] == fmt
    files = {p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file() and WRITTEN not in p.parts}
    files -= {"mfsgen_export.json"} | {p.name for p in dest.glob("openstereo_train*.txt")}  # lists: test_export_openstereo.py
    if fmt == "middlebury":
        assert (dest / "official_train.txt").read_text().split() == [ds.key(i) for i in range(len(ds))]
        files.remove("official_train.txt")
    listed = set()
    for i in range(len(ds)):
        sample, row = ds[i], ds.row(i)
        paths = layout(fmt, sample["key"], row["shard"])
        listed |= set(paths.values())
        np.testing.assert_array_equal(read_png(dest / paths["left"]), sample["left"])
        np.testing.assert_array_equal(read_png(dest / paths["right"]), sample["right"])
        if fmt == "sceneflow":  # the clean pass is the same files
            assert (dest / paths["clean_left"]).samefile(dest / paths["left"])
            assert (dest / paths["clean_right"]).samefile(dest / paths["right"])
        np.testing.assert_array_equal(read_png(dest / paths["coverage"]) == 255, sample["covered"])
        truth = sample["disparity"]
        if fmt == "kitti":
            stored = read_png(dest / paths["disparity"])
            assert stored.dtype == np.uint16 and (stored > 0).all()  # every pixel has ground truth
            np.testing.assert_allclose(stored / 256.0, truth, atol=0.5 / 256 + 1e-6)
        else:
            np.testing.assert_array_equal(read_pfm(dest / paths["disparity"]), truth)  # float32: exact
        if "disparity_right" in paths:  # the right view's disparity the warp gives; none: KITTI 0, Scene Flow 1e9
            discontinuity = sample["provenance"]["settings"]["discontinuity"]
            computed = right_disparity(sample["left"], truth, discontinuity)
            if fmt == "kitti":
                stored = read_png(dest / paths["disparity_right"]) / 256.0
                np.testing.assert_allclose(stored, np.nan_to_num(computed, nan=0.0), atol=0.5 / 256 + 1e-6)
            else:  # Middlebury marks none with inf, Scene Flow with 1e9
                stored = read_pfm(dest / paths["disparity_right"])
                np.testing.assert_array_equal(
                    stored, np.nan_to_num(computed, nan=np.inf if fmt == "middlebury" else NO_DISPARITY)
                )
        if fmt == "middlebury":
            # without occ.png, occ.png's rule on the exported pair (tests/loaders/test_views_loader.py checks it independently)
            occluded = left_occlusion(truth, computed, np.isfinite(computed))
            assert 0 < occluded.mean() < 0.5
            np.testing.assert_array_equal(read_png(dest / paths["nocc"]), np.where(occluded, 128, 255))
            # STTR reads 128 in mask1nocc.png as occluded: no right pixel with a disparity is
            np.testing.assert_array_equal(read_png(dest / paths["nocc_right"]), np.where(np.isfinite(computed), 255, 0))
            calib = dict(line.split("=", 1) for line in (dest / paths["calib"]).read_text().splitlines())
            assert (int(calib["width"]), int(calib["height"])) == truth.shape[::-1]
            assert float(calib["vmax"]) == pytest.approx(truth.max(), abs=1e-5) and truth.max() < int(calib["ndisp"])
            assert float(calib["vmin"]) == pytest.approx(truth.min(), abs=1e-5)
    assert files == listed  # the failed input has no files, and nothing else is written
    assert "000000002" not in " ".join(files)


def test_kitti_marks_unstorable_disparities_invalid():
    disparity = np.array([[0.0, 0.001, 1.0, 255.99, -0.001], [256.0, 300.0, np.nan, np.inf, -5.0]], np.float32)
    data, invalid = kitti_disparity_png(disparity)
    stored = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint16
    assert stored.tolist() == [[1, 1, 256, 65533, 0], [0, 0, 0, 0, 0]]
    assert invalid == 4  # 256, 300, -0.001 and -5 px were finite but cannot be stored: marked invalid, not 1/256 px


def test_occlusion_member_is_exported_in_each_format_s_convention():
    rng = np.random.default_rng(0)
    disparity = rng.uniform(1, 20, (8, 10)).astype(np.float32)
    occluded = np.zeros((8, 10), bool)
    occluded[:, :3] = True
    members = {
        "left.png": encode_png(rng.integers(0, 256, (8, 10, 3), dtype=np.uint8)),
        "right.png": encode_png(rng.integers(0, 256, (8, 10, 3), dtype=np.uint8)),
        "disp.exr": encode_exr(disparity),
        "mask.png": encode_png(np.full((8, 10), 255, np.uint8)),
        "occ.png": encode_png(occluded.astype(np.uint8) * 255),
    }
    decode = lambda data: cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)  # noqa: E731
    sceneflow = export_format("sceneflow").sample_files("000000001", 0, members).files
    np.testing.assert_array_equal(decode(sceneflow["occlusion/TRAIN/mfsgen/000000/left/000000001.png"]) == 255, occluded)
    kitti = export_format("kitti").sample_files("000000001", 0, members).files
    noc = decode(kitti["training/disp_noc_0/000000001_10.png"])
    occ = decode(kitti["training/disp_occ_0/000000001_10.png"])
    assert (noc[occluded] == 0).all() and (noc[~occluded] == occ[~occluded]).all() and (occ > 0).all()
    middlebury = export_format("middlebury").sample_files("000000001", 0, members).files
    nocc = decode(middlebury["trainingF/000000001/mask0nocc.png"])
    assert (nocc[occluded] == 128).all() and (nocc[~occluded] == 255).all()
    half = decode(middlebury["trainingH/000000001/mask0nocc.png"])  # nearest: (4, 5), a column of three is two
    assert half.shape == (4, 5) and set(np.unique(half)) <= {0, 128, 255} and (half[:, 0] == 128).all()


def test_resume_rewrites_only_incomplete_samples(built, tmp_path):
    dest = tmp_path / "kitti"
    export(built.root, dest, "kitti", progress=False)
    first = {p: p.read_bytes() for p in dest.rglob("*.png")}
    lost = dest / "training/disp_occ_0/000000003_10.png"
    lost.unlink()  # as if killed between this sample's files
    kept = (dest / "training/image_2/000000004_10.png").stat().st_ino  # a complete sample is not rewritten
    again = export(built.root, dest, "kitti", progress=False)
    assert again["written"] == 1 and again["skipped"] == 3
    assert lost.read_bytes() == first[lost]
    assert (dest / "training/image_2/000000004_10.png").stat().st_ino == kept
    assert json.loads((dest / "mfsgen_export.json").read_text())["complete"] is True


def test_resume_reads_a_line_of_the_record_no_further_than_a_task_writes(built, tmp_path):
    """A record line of 300 MiB without a line end (a sparse file's zeros) after the real ones was
    read whole: it is passed over in bounded chunks, and the lines before it still count."""
    dest = tmp_path / "kitti"
    export(built.root, dest, "kitti", progress=False)
    with open(dest / "mfsgen_export.files.jsonl", "r+b") as handle:
        handle.seek(0, os.SEEK_END)
        handle.truncate(handle.tell() + 300 * 2**20)
    tracemalloc.start()
    try:
        again = export(built.root, dest, "kitti", progress=False)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert again["written"] == 0 and again["skipped"] == 4
    assert peak < 100 * 2**20, peak


def test_an_export_starts_no_more_workers_than_it_has_tasks(built, tmp_path, monkeypatch):
    """--jobs 100000 started that many processes for four samples (the command hung)."""
    started = []
    real = export_module.start_pool
    monkeypatch.setattr(export_module, "start_pool", lambda jobs, *args: started.append(jobs) or real(jobs, *args))
    assert export(built.root, tmp_path / "kitti", "kitti", jobs=16, progress=False)["written"] == 4
    assert started == [4]


def test_resume_removes_what_a_killed_export_was_writing(built, tmp_path):
    # A kill -9 between a file's write and its rename left ``.NAME.tmp-PID`` files that the
    # resume kept: hidden from globs, but STTR lists its occlusion folders whole.
    dest = tmp_path / "sttr"
    export(built.root, dest, "sttr", progress=False)
    folder = dest / "occlusion/TRAIN/left"
    temporary = folder / ".000000003.png.tmp-4242"
    temporary.write_bytes(b"half a mask")
    linked = folder / ".000000004.png.tmp-4243"
    linked.symlink_to(built.root / "index.parquet")  # not what an export writes: the resume refuses it
    with pytest.raises(ExportError, match="link"):
        export(built.root, dest, "sttr", progress=False)
    linked.unlink()
    mine = folder / ".notes.txt"  # a hidden file of another name is not a temporary
    mine.write_text("kept")
    export(built.root, dest, "sttr", progress=False)
    assert not temporary.exists() and mine.read_text() == "kept"


def test_a_second_export_into_the_same_dest_at_once_is_refused(built, tmp_path):
    import fcntl

    dest = tmp_path / "d"
    dest.mkdir()
    descriptor = os.open(dest, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running export holds it
        with pytest.raises(ExportError, match="another mfsgen export is writing"):
            export(built.root, dest, "kitti", progress=False)
    finally:
        os.close(descriptor)
    assert export(built.root, dest, "kitti", progress=False)["written"] == 4


def test_resume_refuses_another_format_or_a_foreign_folder(built, tmp_path):
    export(built.root, tmp_path / "d", "sceneflow", progress=False)
    with pytest.raises(ExportError, match="sceneflow export"):
        export(built.root, tmp_path / "d", "kitti", progress=False)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="not empty"):
        export(built.root, tmp_path / "foreign", "kitti", progress=False)


def test_resume_refuses_an_export_that_wrote_another_none_value(built, tmp_path):
    # A Scene Flow export by an mfsgen that wrote 0 where a pixel has no ground truth: its record
    # lacks the format's "none" choice, and a resume would mix its samples with 1e9 ones.
    dest = tmp_path / "d"
    export(built.root, dest, "sceneflow", progress=False)
    record = json.loads((dest / "mfsgen_export.json").read_text())
    assert record["no_disparity"] == 1e9
    del record["no_disparity"]
    (dest / "mfsgen_export.json").write_text(json.dumps(record))
    with pytest.raises(ExportError, match=r"; no_disparity None there, 1000000000.0 here\)"):
        export(built.root, dest, "sceneflow", progress=False)


def test_parallel_export_writes_the_same_files(built, tmp_path):
    export(built.root, tmp_path / "one", "middlebury", progress=False)
    export(built.root, tmp_path / "two", "middlebury", jobs=2, progress=False)
    one = {p.relative_to(tmp_path / "one"): p.read_bytes() for p in (tmp_path / "one").rglob("*") if p.is_file()}
    two = {p.relative_to(tmp_path / "two"): p.read_bytes() for p in (tmp_path / "two").rglob("*") if p.is_file()}
    # 4 samples x 8 files x 3 levels, + the record, the scene list, 3 split lists and the record of what was written
    assert one.keys() == two.keys() and len(one) == 4 * 8 * 3 + 6
    assert all(one[p] == two[p] for p in one if p.name != "mfsgen_export.json")


class _KittiInWorkersWithoutCtrlC(Kitti):
    """KITTI, written only by a worker process none of whose threads would get a Ctrl-C."""

    def __init__(self, exporter: int) -> None:
        self.exporter = exporter

    def sample_files(self, key, shard, members):
        total, blocked = threads_blocking_ctrl_c()
        assert os.getpid() != self.exporter and total == blocked, f"{total - blocked} of {total} threads would get a Ctrl-C"
        return super().sample_files(key, shard, members)


@needs_proc
def test_parallel_export_workers_never_receive_a_ctrl_c(built, tmp_path):
    """A terminal's Ctrl-C reaches the whole process group: only the export's process answers it
    (one line, exit 130). A worker it met while Python started there, before its initializer
    ignored it, printed its traceback: every thread of every worker has SIGINT blocked from its start."""
    summary = export(built.root, tmp_path / "kitti", _KittiInWorkersWithoutCtrlC(os.getpid()), jobs=2, progress=False)
    assert summary["written"] == 4
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])  # the export's own thread answers it


def test_cli_export(built, tmp_path):
    result = CliRunner().invoke(main, ["export", str(built.root), "--format", "sceneflow", str(tmp_path / "sf"), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "4 samples written" in result.output
    assert len(list((tmp_path / "sf").rglob("*.pfm"))) == 8  # left and (computed) right disparities
    assert "note: the right-view disparity is computed" in result.output and "[disp_right.exr]" in result.output
    bad = CliRunner().invoke(main, ["export", str(built.root), "--format", "kitti", str(tmp_path / "sf")])
    assert bad.exit_code == 1 and "sceneflow export" in bad.output
    usage = CliRunner().invoke(main, ["export", "--help"]).output
    assert all(f"{name}: " in usage for name in FORMATS)  # the choices are the registry's


def test_dest_reached_through_a_link_is_locked_as_the_folder(built, tmp_path):
    import fcntl

    (tmp_path / "d").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "d")
    descriptor = os.open(tmp_path / "d", os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ExportError, match="another mfsgen export is writing"):
            export(built.root, tmp_path / "link", "kitti", progress=False)
    finally:
        os.close(descriptor)
    assert export(built.root, tmp_path / "link", "kitti", progress=False)["written"] == 4


@pytest.mark.parametrize("code", [errno.EBADF, errno.ENOLCK, errno.ENOSYS, errno.EOPNOTSUPP], ids=errno.errorcode.get)
def test_an_export_where_folders_cannot_be_locked_goes_on_with_a_warning(built, tmp_path, monkeypatch, code):
    """NFS emulates flock with a byte-range lock, which needs a file open for writing: a folder's
    gives EBADF; NFS without lockd, Lustre and some FUSE file systems have no flock at all."""

    def unlockable(descriptor, operation):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr("mfsgen.common.locking.fcntl.flock", unlockable)
    with pytest.warns(UserWarning, match="cannot be locked .* two exports into it at once"):
        assert export(built.root, tmp_path / "d", "kitti", progress=False)["written"] == 4


def test_an_export_killed_as_it_began_resumes(built, tmp_path):
    # killed while writing its first record: DEST holds only that record's temporary
    dest = tmp_path / "d"
    dest.mkdir()
    (dest / ".mfsgen_export.json.tmp-4242").write_text('{"format": "ki')
    assert export(built.root, dest, "kitti", progress=False)["written"] == 4
    assert not (dest / ".mfsgen_export.json.tmp-4242").exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / ".notes.txt.tmp-1").write_text("a user's")  # not the record's: DEST is not empty
    with pytest.raises(ExportError, match="not empty"):
        export(built.root, other, "kitti", progress=False)
