import csv
import io

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image, features

from mfsgen.common.failures import SampleError
from mfsgen.images.decode import decode_image
from mfsgen.images.resize import fitted_size, resize_image
from mfsgen.sources.listing import IngestError, list_inputs


def encode(image_bgr, ext=".png", params=()):
    ok, buffer = cv2.imencode(ext, image_bgr, list(params))
    assert ok
    return buffer.tobytes()


def test_folder_listing_is_sorted_recursive_and_relative(tmp_path):
    for name in ["b/2.jpg", "a.png", "b/1.JPG", "notes.txt"]:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"x")
    images = list_inputs([{"path": str(tmp_path)}])
    assert [i.source for i in images] == ["a.png", "b/1.JPG", "b/2.jpg"]
    assert [i.index for i in images] == [0, 1, 2]
    assert all(i.root == str(tmp_path) and i.error is None for i in images)


def test_every_netpbm_extension_is_walked_and_decodes(tmp_path):
    """.pbm (a bitmap) was the one Netpbm extension a folder walk passed over."""
    files = {"a.pbm": b"P1\n2 1\n0 1\n", "b.pgm": b"P2\n2 1\n255\n9 8\n", "c.ppm": b"P3\n1 1\n255\n1 2 3\n"}
    files |= {"d.pnm": b"P4\n8 1\n\x0f"}
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    images = list_inputs([{"path": str(tmp_path)}])
    assert [image.source for image in images] == sorted(files)
    assert all(decode_image(files[image.source]).shape[2] == 3 for image in images)


def test_relative_roots_resolve_from_the_current_folder(tmp_path, monkeypatch):
    (tmp_path / "data" / "img").mkdir(parents=True)
    (tmp_path / "data" / "img" / "a.jpg").write_bytes(b"x")
    (tmp_path / "data" / "list.txt").write_text("img/a.jpg\n")
    monkeypatch.chdir(tmp_path)
    for source in ({"path": "data/img"}, {"path": "data/list.txt"}):
        [image] = list_inputs([source])
        assert image.error is None and image.path == str(tmp_path / "data" / "img" / "a.jpg")


def test_lists_deduplicate_and_keep_bad_paths_as_failures(tmp_path):
    (tmp_path / "img").mkdir()
    (tmp_path / "img" / "a.jpg").write_bytes(b"x")
    (tmp_path / "outside.jpg").write_bytes(b"x")
    listing = tmp_path / "img" / "list.txt"
    listing.write_text("# comment\na.jpg\n\n./a.jpg\n../outside.jpg\nmissing.jpg\n")
    images = list_inputs([{"path": str(listing)}])
    assert [i.source for i in images] == ["a.jpg", "../outside.jpg", "missing.jpg"]
    assert images[0].error is None
    assert "escapes its root" in images[1].error
    assert (
        images[2].error == f"file not found at {tmp_path / 'img' / 'missing.jpg'} (a list's relative entries start at its root)"
    )


def test_csv_and_parquet_lists(tmp_path):
    (tmp_path / "a.jpg").write_bytes(b"x")
    (tmp_path / "b.jpg").write_bytes(b"x")
    with open(tmp_path / "l.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerows([["file", "label"], ["b.jpg", 1], ["a.jpg", 2]])
    pq.write_table(pa.table({"path": ["a.jpg"]}), tmp_path / "l.parquet")
    images = list_inputs(
        [{"path": str(tmp_path / "l.csv"), "column": "file", "name": "mine"}, {"path": str(tmp_path / "l.parquet")}]
    )
    assert [(i.source, i.dataset) for i in images] == [("b.jpg", "mine"), ("a.jpg", "mine")]
    with pytest.raises(IngestError, match="no column 'path'"):
        list_inputs([{"path": str(tmp_path / "l.csv")}])


def test_missing_source_is_a_run_error(tmp_path):
    with pytest.raises(IngestError, match="no such folder"):
        list_inputs([{"path": str(tmp_path / "nope")}])


def test_decode_gray_rgba_16bit():
    gray = np.full((20, 30), 100, np.uint8)
    assert decode_image(encode(gray)).shape == (20, 30, 3)
    rgba = np.zeros((20, 30, 4), np.uint8)
    rgba[..., 2] = 255  # red in BGRA
    rgba[:, :15, 3] = 255  # left half opaque, right half transparent
    rgb = decode_image(encode(rgba))
    assert tuple(rgb[0, 0]) == (255, 0, 0) and tuple(rgb[0, 29]) == (255, 255, 255)
    deep = np.full((20, 30, 3), 257 * 200, np.uint16)
    decoded = decode_image(encode(deep))
    assert decoded.dtype == np.uint8 and decoded.max() == 200


def test_decode_honours_exif_orientation():
    image = np.zeros((20, 40, 3), np.uint8)
    image[:, :20] = 255
    jpeg = encode(image, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 95])
    # Insert an APP1 Exif segment with Orientation = 6 (rotate 90° clockwise) after SOI.
    tiff = b"MM\x00\x2a\x00\x00\x00\x08" + b"\x00\x01" + b"\x01\x12\x00\x03\x00\x00\x00\x01\x00\x06\x00\x00" + b"\x00\x00\x00\x00"
    app1 = b"Exif\x00\x00" + tiff
    segment = b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1
    rotated = decode_image(jpeg[:2] + segment + jpeg[2:])
    assert rotated.shape == (40, 20, 3)
    assert rotated[:20].mean() > 200 and rotated[20:].mean() < 50


@pytest.mark.parametrize("data", [b"", b"not an image at all", encode(np.zeros((8, 8, 3), np.uint8))[:30]])
def test_bad_bytes_raise_image_error(data):
    with pytest.raises(SampleError, match="empty|not an image|corrupt"):
        decode_image(data)


def test_fitted_size_rules():
    crop, limit = (608, 320), 1280
    assert fitted_size(640, 480, crop, limit) == ((640, 480), 1.0)
    assert fitted_size(100, 130, crop, limit)[0] == (608, 790)  # small: grows to hold the crop
    assert fitted_size(3595, 3723, crop, limit)[0] == (1236, 1280)  # large: long side to the limit
    assert fitted_size(2000, 400, crop, limit)[0] == (1600, 320)  # the crop wins over the limit (target_size refuses it)
    with pytest.raises(SampleError, match="too small"):
        fitted_size(10, 400, crop, limit)
    with pytest.raises(SampleError, match="aspect ratio"):
        fitted_size(4000, 100, crop, limit)


def test_resize_is_isotropic():
    image = np.random.default_rng(0).integers(0, 255, (130, 100, 3), dtype=np.uint8)
    out = resize_image(image, fitted_size(100, 130, (608, 320), 1280)[0])
    assert out.shape == (790, 608, 3)
    assert out.dtype == np.uint8


@pytest.mark.parametrize(
    ("size", "interpolation"),
    [((640, 480), cv2.INTER_AREA), ((1280, 1108), cv2.INTER_LINEAR), ((1300, 1126), cv2.INTER_CUBIC)],
    ids=["halving: area", "a slight shrink: bilinear", "growing: bicubic"],
)
def test_resize_filter_follows_the_scale(size, interpolation):
    """Area averaging where shrinking aliases (below 0.8 per side); bilinear for a slight shrink."""
    image = np.random.default_rng(1).integers(0, 255, (1110, 1282, 3), dtype=np.uint8)
    np.testing.assert_array_equal(resize_image(image, size), cv2.resize(image, size, interpolation=interpolation))


def test_decode_errors_say_what_the_file_is():
    jpeg = encode(np.zeros((40, 40, 3), np.uint8), ".jpg")
    with pytest.raises(SampleError, match="corrupt or truncated JPEG file"):
        decode_image(jpeg[: len(jpeg) // 2])
    with pytest.raises(SampleError, match=r"not an image \(unknown format, starts with 3c68746d"):
        decode_image(b"<html><body>404</body></html>")


def test_reduced_decode_is_the_smallest_dct_scale_covering_the_request():
    from mfsgen.images.decode import jpeg_size, reduction_for

    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.integers(0, 256, (600, 1000, 3), dtype=np.uint8), (0, 0), 3)
    jpeg = cv2.imencode(".jpg", image)[1].tobytes()
    assert jpeg_size(jpeg) == (1000, 600)
    assert reduction_for(jpeg, (250, 160)) == 2  # 1/4 would be 250 x 150
    assert reduction_for(jpeg, (130, 70)) == 4  # 1/8 would be 125 x 75
    assert reduction_for(jpeg, (60, 40)) == 8
    assert reduction_for(jpeg, (700, 500)) == 1
    assert reduction_for(cv2.imencode(".png", image)[1].tobytes(), (10, 10)) == 1
    reduced = decode_image(jpeg, at_least=(130, 70))
    assert reduced.shape == (150, 250, 3)
    full = cv2.resize(decode_image(jpeg), (250, 150), interpolation=cv2.INTER_AREA)
    assert np.abs(reduced.astype(int) - full).mean() < 2  # close, not identical
    assert decode_image(jpeg, at_least=(700, 500)).shape == (600, 1000, 3)
    assert decode_image(jpeg, at_least=(140, 200)).shape == (300, 500, 3)


def test_a_heif_file_is_named_as_such():
    heic = b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00mif1heic" + bytes(100)  # an iPhone photo's first box
    with pytest.raises(SampleError, match="HEIF image: mfsgen's decoders .* read no HEIF") as caught:
        decode_image(heic)
    assert caught.value.code == "decode.unsupported"
    with pytest.raises(SampleError, match="not an image"):  # an MP4 video: no image brand
        decode_image(b"\x00\x00\x00\x18ftypmp42\x00\x00\x00\x00isommp42" + bytes(50))


@pytest.mark.skipif(not features.check("avif"), reason="this Pillow was built without AVIF")
def test_an_avif_file_decodes_and_a_cut_one_is_truncated():
    avif = io.BytesIO()
    Image.new("RGB", (40, 30), (200, 10, 10)).save(avif, "AVIF")
    assert decode_image(avif.getvalue()).shape == (30, 40, 3)
    with pytest.raises(SampleError, match="corrupt or truncated AVIF file") as caught:
        decode_image(avif.getvalue()[:60])
    assert caught.value.code == "decode.truncated"
