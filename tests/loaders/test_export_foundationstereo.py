"""The foundationstereo layout (NVIDIA's FSD): mfsgen's own round trip, and a reader written here
from the layout and decoding docs/loader.md states, with the two validity rules of FSD's readers
(OpenStereo's and LightStereoX's ``FoundationStereoDataset``: valid below 512 px; NVIDIA TAO's
stereo ``FSD``: 0 is none, valid below its ``max_disparity``)."""

from __future__ import annotations

import glob
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from mfsgen.loaders.export import export
from mfsgen.loaders.exports.base import jpeg
from mfsgen.loaders.exports.foundationstereo import FSD_MAX_DISPARITY, fsd_disparity_png
from mfsgen.loaders.reader import open_dataset
from tests.helpers.shards import build_output
from tests.loaders.formats import exported_real_output

# The stored disparity is round(1000 d) / 1000.
FSD_TOLERANCE = 0.5 / 1000 + 1e-6
# JPEG at quality 100, 4:4:4 (as crestereo's views).
JPEG_MAX, JPEG_MEAN = 8, 1.0
# (254, 254, 254), the code of "no ground truth", read back.
NONE_READ = (254 * 255 * 255 + 254 * 255 + 254) / 1000
OPENSTEREO_LIMIT, TAO_MAX_DISPARITY = 512, 416


def decode(rgb: np.ndarray) -> np.ndarray:
    """FSD's decoding: (H, W, 3) uint8 RGB -> (R·255² + G·255 + B) / 1000 px, float64."""
    digits = rgb.astype(np.float64)
    return (digits[..., 0] * 255 * 255 + digits[..., 1] * 255 + digits[..., 2]) / 1000


def read_rgb(path: str) -> np.ndarray:
    with Image.open(path) as image:
        assert image.mode == "RGB", (path, image.mode)
        return np.asarray(image)


def fsd_reader(root: Path) -> list[dict]:
    """FSD's layout as its readers find it: every ``root/*/dataset/data/``, its ``left/rgb/*.jpg``,
    the right view at that path with ``left`` replaced by ``right``, the disparity with ``rgb``
    replaced by ``disparity`` and ``.jpg`` by ``.png`` (in the whole path), decoded; and where each
    reader's rule says there is a disparity."""
    samples = []
    for data in glob.glob(os.path.join(root, "*/dataset/data/")):
        for left in glob.glob(os.path.join(data, "left/rgb/*.jpg")):
            right, disparity_path = left.replace("left", "right"), left.replace("rgb", "disparity").replace(".jpg", ".png")
            disparity = decode(read_rgb(disparity_path))
            samples.append(
                {
                    "key": Path(left).stem,
                    "left": read_rgb(left),
                    "right": read_rgb(right),
                    "disp": disparity,
                    "openstereo_valid": disparity < OPENSTEREO_LIMIT,
                    "tao_valid": np.where(disparity == 0, np.inf, disparity) < TAO_MAX_DISPARITY,
                }
            )
    return samples


def check_views(found: dict, left: np.ndarray, right: np.ndarray) -> None:
    for name, truth in (("left", left), ("right", right)):
        error = np.abs(found[name].astype(np.float64) - truth)
        assert error.max() <= JPEG_MAX and error.mean() < JPEG_MEAN, (name, error.max(), error.mean())


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """A real output with occ.png and disp_right.exr, its samples, and its foundationstereo export."""
    return exported_real_output(tmp_path_factory, "foundationstereo", "foundationstereo")


def test_the_reader_finds_every_sample_with_its_values(real):
    root, samples, dest, summary = real
    assert summary["written"] == len(samples) and summary["invalid_pixels"] == 0
    assert summary["notes"] == ["FSD's layout has no right-view disparity: disp_right.exr is not exported"]
    found = fsd_reader(dest)
    assert sorted(item["key"] for item in found) == sorted(samples)
    for item in found:
        sample = samples[item["key"]]
        check_views(item, sample["left"], sample["right"])
        np.testing.assert_allclose(item["disp"], sample["disparity"], atol=FSD_TOLERANCE)
        assert item["openstereo_valid"].all() and item["tao_valid"].all()  # the left view's disparity is dense


def test_the_files_are_the_members_and_nothing_else(real):
    root, samples, dest, _ = real
    dataset = open_dataset(root)
    files = {p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file() and not p.name.startswith("mfsgen_export")}
    expected = set()
    for i in range(len(dataset)):
        members, key = dataset.read_members(i), dataset.key(i)
        data = dest / f"{dataset.row(i)['shard']:06d}/dataset/data"
        paths = {
            "left": data / f"left/rgb/{key}.jpg",
            "right": data / f"right/rgb/{key}.jpg",
            "disparity": data / f"left/disparity/{key}.png",
            "mask.png": data / f"right/coverage/{key}.png",
            "occ.png": data / f"left/occlusion/{key}.png",
        }
        expected |= {path.relative_to(dest).as_posix() for path in paths.values()}
        # the views are exactly the JPEG of the shards' pixels; masks keep the shards' bytes
        assert paths["left"].read_bytes() == jpeg(samples[key]["left"])
        assert paths["right"].read_bytes() == jpeg(samples[key]["right"])
        assert all(paths[field].read_bytes() == members[field] for field in ("mask.png", "occ.png"))
    assert files == expected  # no right-view disparity: the layout has none


def test_confidence_is_exported_beside_the_disparity_and_every_sample_only_once(tmp_path):
    built = build_output(tmp_path / "out", 5, failed=(2,), confidence=True, settings={"max_disparity": [30.0, 60.0]})
    summary = export(built.root, tmp_path / "fsd", "foundationstereo", progress=False)
    assert summary["written"] == 4 and not summary["notes"]
    dataset = open_dataset(built.root)
    found = {item["key"]: item for item in fsd_reader(tmp_path / "fsd")}
    assert sorted(found) == [dataset.key(i) for i in range(len(dataset))]  # not the failed input
    for i in range(len(dataset)):
        sample, members = dataset[i], dataset.read_members(i)
        np.testing.assert_allclose(found[sample["key"]]["disp"], sample["disparity"], atol=FSD_TOLERANCE)
        confidence = next((tmp_path / "fsd").glob(f"*/dataset/data/left/confidence/{sample['key']}.png"))
        assert confidence.read_bytes() == members["conf.png"]


def test_invalid_and_unstorable_disparities_read_as_none_in_both_readers_rules():
    disparity = np.array([[0.0, 0.0004, 1.2346, 511.9996, 2.0], [FSD_MAX_DISPARITY, 16581.3736, np.nan, np.inf, -5.0]])
    data, invalid = fsd_disparity_png(disparity)
    rgb = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)[..., ::-1]
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 5, 3) and rgb.max() <= 254  # one spelling per code
    read = decode(rgb)
    # a valid disparity below 1/2000 px is 1/1000 px: TAO reads 0 as none
    np.testing.assert_allclose(read[0], [0.001, 0.001, 1.235, 512.0, 2.0], atol=1e-9)
    assert read[1, 0] == pytest.approx(16581.373)
    assert (read[1, 1:] == NONE_READ).all()  # beyond the largest code, NaN, inf, negative: marked none
    assert invalid == 2  # 16581.3736 and -5 px were finite but cannot be stored: marked, not clipped
    openstereo_valid, tao_valid = read < OPENSTEREO_LIMIT, np.where(read == 0, np.inf, read) < TAO_MAX_DISPARITY
    assert not openstereo_valid[1].any() and not tao_valid[1].any()
    assert tao_valid[0, :3].all() and openstereo_valid[0, :3].all()
