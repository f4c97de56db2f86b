import io

import cv2
import numpy as np
import pytest
import scipy.ndimage as ndi
import skimage.data
from PIL import Image

from mfsgen.common.codecs import (
    decode_exr,
    decode_mask,
    decode_pfm,
    decode_rgb,
    disparity_step,
    encode_disparity,
    encode_exr,
    encode_mask,
    encode_pfm,
    encode_png,
    quantise_disparity,
)


def random_rgb(height, width, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


@pytest.mark.parametrize(
    ("encoder", "level"),
    [("libdeflate", 0), ("libdeflate", 1), ("libdeflate", 6), ("libdeflate", 12), *(("isal", level) for level in range(4))],
)
@pytest.mark.parametrize(("height", "width"), [(1, 1), (7, 13), (48, 64)])
def test_deflated_png_round_trips_through_opencv_and_pillow(encoder, level, height, width):
    image = random_rgb(height, width, seed=level)
    image[:, : width // 2] = (10, 200, 30)  # a flat part, so the deflate stream has matches
    data = encode_png(image, level, encoder)
    np.testing.assert_array_equal(decode_rgb(data), image)
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(data))), image)
    gray = image[..., 1].copy()
    np.testing.assert_array_equal(
        cv2.imdecode(np.frombuffer(encode_png(gray, level, encoder), np.uint8), cv2.IMREAD_UNCHANGED), gray
    )


@pytest.mark.parametrize("encoder", ["opencv", "libdeflate", "isal"])
@pytest.mark.parametrize("width", [1, 8, 13, 64])
def test_mask_round_trips_at_any_width(encoder, width):
    covered = np.random.default_rng(width).random((9, width)) > 0.3
    data = encode_mask(covered, 1, encoder)
    np.testing.assert_array_equal(decode_mask(data), covered)
    # Readers that know nothing of mfsgen see 0 / 255 as they open it (Pillow: mode "L", not "1").
    opened = Image.open(io.BytesIO(data))
    assert opened.mode == "L"
    np.testing.assert_array_equal(np.asarray(opened), covered * 255)


def test_masks_are_eight_bit_and_opencv_s_are_today_s_bytes():
    covered = np.zeros((40, 50), bool)
    covered[:, :44] = True
    assert encode_mask(covered, 1, "libdeflate")[24] == encode_mask(covered, 1, "isal")[24] == 8  # IHDR bit depth
    assert encode_mask(covered, 1, "opencv") == encode_png(covered.astype(np.uint8) * 255, 1, "opencv")


@pytest.mark.parametrize(
    ("encoder", "level", "message"),
    [
        ("libdeflate", 13, "libdeflate.*0-12"),
        ("isal", 4, "isal.*0-3"),
        ("opencv", 10, "opencv.*0-9"),
        ("fpng", 1, "encoder must be"),
    ],
)
def test_bad_encoder_or_level_raises(encoder, level, message):
    with pytest.raises(ValueError, match=message):
        encode_png(np.zeros((2, 2, 3), np.uint8), level, encoder)


@pytest.mark.parametrize("precision", ["1/3", "2", "1/131072", "0", "half", "1/0", ""])
def test_bad_precision_raises(precision):
    with pytest.raises(ValueError, match="disparity_precision"):
        disparity_step(precision)


def test_precision_steps():
    assert disparity_step("exact") is None
    assert disparity_step("1/256") == 1 / 256
    assert disparity_step("1") == 1.0


def test_exact_precision_is_today_s_lossless_zip():
    disparity = np.random.default_rng(0).uniform(0, 200, (30, 40)).astype(np.float32)
    data = encode_disparity(disparity, "exact")
    assert data == encode_exr(disparity)
    np.testing.assert_array_equal(decode_exr(data), disparity)


def motorcycle_disparity():
    """The real Middlebury map: invalid pixels (inf) kept, and a dense copy filled from the nearest."""
    _, _, ground_truth = skimage.data.stereo_motorcycle()
    invalid = ~np.isfinite(ground_truth)
    rows, cols = ndi.distance_transform_edt(invalid, return_distances=False, return_indices=True)
    return ground_truth, ground_truth[rows, cols]


def random_maps():
    rng = np.random.default_rng(7)
    wide = rng.uniform(-20, 600, (64, 96)).astype(np.float32)  # beyond 256 px: stored with ZIP
    wide[3, 4], wide[5, 6], wide[7, 8] = np.nan, np.inf, -np.inf
    smooth = ndi.gaussian_filter(rng.uniform(0, 220, (64, 96)), 4).astype(np.float32)
    return {"wide": wide, "smooth": smooth, "ties": (np.arange(64 * 96, dtype=np.float32) / 512).reshape(64, 96)}


@pytest.mark.parametrize("precision", ["1/16", "1/256", "1/1024"])
def test_disparity_precision_contract_on_random_and_real_maps(precision):
    step = disparity_step(precision)
    raw, dense = motorcycle_disparity()
    for name, disparity in {**random_maps(), "motorcycle": raw, "motorcycle filled": dense}.items():
        data = encode_disparity(disparity, precision)
        decoded = decode_exr(data)
        assert decoded.dtype == np.float32 and decoded.shape == disparity.shape
        finite = np.isfinite(disparity)
        assert np.abs(decoded[finite] - disparity[finite]).max() <= step / 2, name
        # The stored values are exactly the grid values (PXR24 lossless on them, or ZIP).
        np.testing.assert_array_equal(decoded, quantise_disparity(disparity, step), err_msg=name)
        np.testing.assert_array_equal(np.isnan(decoded), np.isnan(disparity))
        np.testing.assert_array_equal(decoded[np.isinf(disparity)], disparity[np.isinf(disparity)])
        opencv = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if opencv is not None:  # an OpenCV built with OpenEXR (4.x, OPENCV_IO_ENABLE_OPENEXR=1)
            np.testing.assert_array_equal(opencv, decoded)


def test_disparity_at_1_256_is_under_35_percent_of_raw_float32():
    _, dense = motorcycle_disparity()
    raw = dense.astype(np.float32).nbytes
    assert len(encode_disparity(dense, "1/256")) <= 0.35 * raw
    assert len(encode_disparity(dense, "exact")) > 0.8 * raw


@pytest.mark.parametrize("first_byte", [0x0A, 0x0D, 0x20, 0x41])
@pytest.mark.parametrize("newline", [b"\n", b"\r\n", b" \n", b" \t\r\n"])
def test_pfm_headers_with_lf_or_crlf_line_endings(newline, first_byte):
    """Windows-written PFM headers end their lines in CRLF, some writers put spaces before the line
    end; the pixel data start after the LF, also when the first pixel byte is itself a LF, CR or
    space (a float whose low byte is 0x0A / 0x0D / 0x20)."""
    values = np.random.default_rng(first_byte).uniform(-5, 300, (3, 4)).astype(np.float32)
    bits = values.view(np.uint32)
    bits[-1, 0] = (bits[-1, 0] & 0xFFFFFF00) | first_byte  # the first stored pixel: bottom row, left
    values[0, 1] = np.inf
    body = values[::-1].astype("<f4").tobytes()
    data = newline.join([b"Pf", b"4 3", b"-1"]) + newline + body
    np.testing.assert_array_equal(decode_pfm(data), values)
    big = newline.join([b"Pf", b"4 3", b"1.0"]) + newline + values[::-1].astype(">f4").tobytes()
    np.testing.assert_array_equal(decode_pfm(big), values)
    assert encode_pfm(values) == b"Pf\n4 3\n-1\n" + body
    with pytest.raises(ValueError, match="truncated"):
        decode_pfm(data[:-1])


def test_pxr24_disparity_decodes_alike_with_either_deflate():
    disparity = ndi.gaussian_filter(np.random.default_rng(3).random((37, 53)) * 90, 2).astype(np.float32)
    by_isal, by_libdeflate = (encode_disparity(disparity, "1/256", encoder) for encoder in ("isal", "libdeflate"))
    assert by_isal != by_libdeflate  # each chunk deflated by the encoder's library
    np.testing.assert_array_equal(decode_exr(by_isal), decode_exr(by_libdeflate))
    np.testing.assert_array_equal(decode_exr(by_isal), quantise_disparity(disparity, 1 / 256))
