"""Encoding study: every member of one real 640x480 sample, today's encoder against the candidates,
on one core; disparity size and error per precision; background decode at reduced size.

    python bench/bench_encode.py [--repeats 15]

The sample: skimage's astronaut resized to 640x480, depth from the built-in model, synthesized with
skimage's coffee as background. Candidates that are not installed are listed as skipped.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import importlib
import io
import logging
import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np
import OpenEXR
import skimage.data
from timing import median_ms  # (bench/ is on sys.path when run as a script)

from mfsgen.common import isal_deflate
from mfsgen.common.codecs import decode_exr, encode_disparity, encode_mask, encode_png, quantise_disparity
from mfsgen.common.pxr24 import encode_pxr24
from mfsgen.depth.onnx_model import load_depth_model
from mfsgen.images.decode import decode_image
from mfsgen.images.step import ImageLoader, ImageSettings
from mfsgen.sources.listing import InputImage
from mfsgen.synthesis.fill import resize_to_canvas
from mfsgen.synthesis.mfs import synthesize

PRECISIONS = ("exact", "1/64", "1/256", "1/1024")


def sample() -> dict[str, np.ndarray]:
    logging.getLogger("mfsgen").setLevel(logging.ERROR)
    warnings.simplefilter("ignore")
    left = cv2.resize(skimage.data.astronaut(), (640, 480), interpolation=cv2.INTER_AREA)
    depth = load_depth_model("builtin", threads=1).predict([left])[0].depth
    result = synthesize(left, depth, skimage.data.coffee(), rng=0)
    return {"left": left, "right": result.right, "disparity": result.disparity, "covered": result.covered}


def optional(name: str):
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def png_candidates(image: np.ndarray) -> dict[str, object]:
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    up = [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]

    def opencv(*params):
        return lambda: cv2.imencode(".png", bgr, list(params))[1].tobytes()

    candidates = {
        "opencv level 1, up (today)": lambda: encode_png(image, 1, "opencv"),
        "opencv level 3, adaptive": opencv(cv2.IMWRITE_PNG_COMPRESSION, 3),
        "opencv level 1, sub": opencv(cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB),
        "opencv level 1, paeth": opencv(cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_PAETH),
        "opencv level 1, up, RLE": opencv(
            cv2.IMWRITE_PNG_COMPRESSION, 1, *up, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE
        ),
        "opencv level 1, up, Huffman only": opencv(
            cv2.IMWRITE_PNG_COMPRESSION, 1, *up, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY
        ),
        "opencv level 0 (stored)": opencv(cv2.IMWRITE_PNG_COMPRESSION, 0),
        "libdeflate level 1, up (default)": lambda: encode_png(image, 1, "libdeflate"),
        "ISA-L level 1, up (png_encoder: isal)": lambda: encode_png(image, 1, "isal"),
        "libdeflate level 3, up": lambda: encode_png(image, 3, "libdeflate"),
    }
    imagecodecs = optional("imagecodecs")
    if imagecodecs is not None:
        candidates["imagecodecs png level 1, up (libpng)"] = lambda: imagecodecs.png_encode(image, level=1, filter=32)
        candidates["imagecodecs png level 1, sub, RLE"] = lambda: imagecodecs.png_encode(image, level=1, strategy=3, filter=16)
        candidates["imagecodecs spng level 1"] = lambda: imagecodecs.spng_encode(image, level=1)
    fpng = optional("fpng")
    if fpng is not None:
        candidates["fpng (py-fpng-nb 0.1, alpha)"] = lambda: fpng.from_ndarray(image)
    return candidates


def deflate_candidates(filtered: bytes) -> dict[str, object]:
    """Raw compression of the same up-filtered scanlines: which deflate is fastest."""
    import zlib

    candidates = {"zlib level 1": lambda: zlib.compress(filtered, 1)}
    isal = optional("isal.isal_zlib")
    if isal is not None:  # its stream on the C stack: not the same bytes in every process (docs/usage.md, "Encoding")
        candidates["ISA-L level 1 (isal_zlib.compress)"] = lambda: isal.compress(filtered, 1)
    candidates["ISA-L level 1, one stream address (mfsgen's)"] = lambda: isal_deflate.zlib_compress(filtered, 1)
    zlib_ng = optional("zlib_ng.zlib_ng")
    if zlib_ng is not None:
        candidates["zlib-ng level 1 (zlib-ng)"] = lambda: zlib_ng.compress(filtered, 1)
        candidates["zlib-ng level 2 (zlib-ng)"] = lambda: zlib_ng.compress(filtered, 2)
    deflate = optional("deflate")
    if deflate is not None:
        candidates["libdeflate level 1 (deflate)"] = lambda: deflate.zlib_compress(filtered, 1)
    return candidates


def table(title: str, rows: list[tuple], header: str) -> None:
    print(f"\n## {title}\n{header}")
    print("|".join(["", *["---"] * (header.count("|") - 1), ""]))
    for row in rows:
        print("| " + " | ".join(str(cell) for cell in row) + " |")


def png_table(left: np.ndarray, repeats: int) -> None:
    """The PNG encoders on the left view."""
    rows = []
    for name, encode in png_candidates(left).items():
        data = encode()
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
        assert np.array_equal(decoded, left), name
        rows.append(
            (
                name,
                f"{median_ms(encode, repeats):.2f}",
                f"{len(data) / 1024:.0f}",
                f"{median_ms(lambda data=data: cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB), repeats):.2f}",
            )
        )
    table(
        "left.png (640x480 RGB), one core; every candidate round-trips exactly",
        rows,
        "| encoder | encode ms | KiB | OpenCV decode ms |",
    )


def deflate_table(left: np.ndarray, repeats: int) -> None:
    """The deflate implementations on the left view's up-filtered scanlines."""
    height = left.shape[0]
    scanlines = left.reshape(height, -1)
    filtered = np.empty((height, scanlines.shape[1] + 1), np.uint8)
    filtered[:, 0] = 2
    filtered[0, 1:] = scanlines[0]
    np.subtract(scanlines[1:], scanlines[:-1], out=filtered[1:, 1:])
    raw = filtered.tobytes()
    rows = [(name, f"{median_ms(fn, repeats):.2f}", f"{len(fn()) / 1024:.0f}") for name, fn in deflate_candidates(raw).items()]
    table("deflate of the same up-filtered scanlines (the PNG's IDAT)", rows, "| deflate | ms | KiB |")


def mask_table(covered: np.ndarray, repeats: int) -> None:
    """The mask.png encoders."""
    rows = []
    masks = {
        "opencv 8-bit, level 1, up (today)": lambda: encode_mask(covered, 1, "opencv"),
        "opencv 1-bit (IMWRITE_PNG_BILEVEL)": lambda: cv2.imencode(
            ".png", covered.astype(np.uint8) * 255, [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_BILEVEL, 1]
        )[1].tobytes(),
        "libdeflate 8-bit, level 1, up (default; 8-bit so that Pillow reads 0/255)": lambda: encode_mask(
            covered, 1, "libdeflate"
        ),
        "ISA-L 8-bit, level 1, up": lambda: encode_mask(covered, 1, "isal"),
    }
    for name, encode in masks.items():
        data = encode()
        assert np.array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE) > 127, covered), name
        rows.append(
            (
                name,
                f"{median_ms(encode, repeats):.3f}",
                f"{len(data) / 1024:.1f}",
                f"{median_ms(lambda data=data: cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE), repeats):.2f}",
            )
        )
    table(f"mask.png (coverage {covered.mean():.1%})", rows, "| encoder | encode ms | KiB | OpenCV decode ms |")


def openexr_pxr24(values: np.ndarray) -> bytes:
    """values as a PXR24 EXR written by OpenEXR itself."""
    buffer = io.BytesIO()
    OpenEXR.File({"compression": OpenEXR.PXR24_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Y": values}).write(buffer)
    return buffer.getvalue()


def exr_table(disparity: np.ndarray, repeats: int) -> None:
    """The disp.exr compressions and precisions."""
    raw_bytes = disparity.astype(np.float32).nbytes
    rows = []
    for name, compression in (
        ("ZIP", OpenEXR.ZIP_COMPRESSION),
        ("PIZ", OpenEXR.PIZ_COMPRESSION),
        ("PXR24", OpenEXR.PXR24_COMPRESSION),
    ):

        def encode(compression=compression):
            buffer = io.BytesIO()
            OpenEXR.File({"compression": compression, "type": OpenEXR.scanlineimage}, {"Y": disparity}).write(buffer)
            return buffer.getvalue()

        data = encode()
        rows.append(
            (
                f"exact float32, {name}",
                f"{median_ms(encode, repeats):.2f}",
                f"{len(data) / raw_bytes:.1%}",
                f"{np.abs(decode_exr(data) - disparity).max():.5f}",
                f"{median_ms(lambda data=data: decode_exr(data), repeats):.2f}",
            )
        )

    rounded = quantise_disparity(disparity, 1 / 256)
    for name, encode in (
        ("exact float32, PXR24 by mfsgen (numba + libdeflate)", lambda: encode_pxr24(disparity)),
        ("1/256 grid, PXR24 by OpenEXR (before this round)", lambda: openexr_pxr24(rounded)),
    ):
        data = encode()
        rows.append(
            (
                name,
                f"{median_ms(encode, repeats):.2f}",
                f"{len(data) / raw_bytes:.1%}",
                f"{np.abs(decode_exr(data) - disparity).max():.5f}",
                f"{median_ms(lambda data=data: decode_exr(data), repeats):.2f}",
            )
        )
    for precision in PRECISIONS:
        data = encode_disparity(disparity, precision)
        rows.append(
            (
                f"disparity_precision {precision}",
                f"{median_ms(lambda p=precision: encode_disparity(disparity, p), repeats):.2f}",
                f"{len(data) / raw_bytes:.1%}",
                f"{np.abs(decode_exr(data) - disparity).max():.5f}",
                f"{median_ms(lambda data=data: decode_exr(data), repeats):.2f}",
            )
        )
    table(
        f"disp.exr ({disparity.min():.1f}-{disparity.max():.1f} px; raw float32 {raw_bytes / 1024:.0f} KiB)",
        rows,
        "| storage | encode ms | size / raw | max error px | OpenEXR decode ms |",
    )


def sample_table(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, covered: np.ndarray, repeats: int) -> None:
    """One sample's members: today's encoder against the new one."""
    today = {
        "left.png": lambda: encode_png(left, 1, "opencv"),
        "right.png": lambda: encode_png(right, 1, "opencv"),
        "disp.exr": lambda: encode_disparity(disparity, "exact"),
        "mask.png": lambda: encode_mask(covered, 1, "opencv"),
    }
    new = {
        "left.png": lambda: encode_png(left, 1, "libdeflate"),
        "right.png": lambda: encode_png(right, 1, "libdeflate"),
        "disp.exr": lambda: encode_disparity(disparity, "1/256"),
        "mask.png": lambda: encode_mask(covered, 1, "libdeflate"),
    }
    rows, totals = [], {"today": [0.0, 0], "new": [0.0, 0]}
    for field in today:
        cells = [field]
        for label, encoders in (("today", today), ("new", new)):
            ms, size = median_ms(encoders[field], repeats), len(encoders[field]())
            totals[label][0] += ms
            totals[label][1] += size
            cells += [f"{ms:.2f}", f"{size / 1024:.0f}"]
        rows.append(tuple(cells))
    rows.append(
        (
            "**all members**",
            *(
                f"**{v:.1f}**" if i % 2 == 0 else f"**{v / 1024:.0f}**"
                for label in ("today", "new")
                for i, v in enumerate(totals[label])
            ),
        )
    )
    table(
        "one sample, today's encoder (OpenCV level 1, exact) against the default (libdeflate level 1, 1/256)",
        rows,
        "| member | today ms | today KiB | new ms | new KiB |",
    )
    print(
        f"encode speed-up {totals['today'][0] / totals['new'][0]:.1f}x (target: all members <= 12 ms); "
        f"size {totals['new'][1] / totals['today'][1]:.0%} of today's"
    )


def background_table(repeats: int) -> None:
    """The fill background's decode: full, or reduced by the JPEG decoder."""
    photo = cv2.resize(skimage.data.chelsea(), (1800, 1200), interpolation=cv2.INTER_CUBIC)
    jpeg = cv2.imencode(".jpg", cv2.cvtColor(photo, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
    full = lambda: resize_to_canvas(decode_image(jpeg), 480, 640)
    reduced = lambda: resize_to_canvas(decode_image(jpeg, at_least=(640, 480)), 480, 640)
    difference = np.abs(full().astype(int) - reduced()).mean()
    table(
        "fill background: a 1800x1200 JPEG to a 640x480 canvas",
        [
            ("full decode + resize (today)", f"{median_ms(full, repeats):.2f}"),
            ("decode at 1/2 (at_least=(640, 480)) + resize", f"{median_ms(reduced, repeats):.2f}"),
        ],
        "| decode | ms |",
    )
    print(f"mean absolute difference between the two backgrounds: {difference:.2f} grey levels (not bit-identical)")

    # The runner's path: CollectionImages loads a background at its prepared size (images step).
    large = cv2.resize(skimage.data.chelsea(), (4000, 3000), interpolation=cv2.INTER_CUBIC)
    with tempfile.TemporaryDirectory() as folder:
        cv2.imwrite(str(Path(folder) / "b.jpg"), cv2.cvtColor(large, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        item = InputImage(0, folder, "b.jpg", "bench")
        rows = []
        for mode in ("full", "reduced"):
            loader = ImageLoader(ImageSettings(background_decode=mode))
            rows.append(
                (
                    f"images.background_decode: {mode}",
                    f"{median_ms(lambda loader=loader, mode=mode: loader.load(item, reduced=mode == 'reduced'), repeats):.1f}",
                    "x".join(map(str, loader.load(item)[0].shape[1::-1])),
                )
            )
    table("a 4000x3000 JPEG background, read + decode + resize to its prepared size", rows, "| setting | ms | size |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    repeats = args.repeats
    members = sample()
    left, right, disparity, covered = members["left"], members["right"], members["disparity"], members["covered"]
    png_table(left, repeats)
    deflate_table(left, repeats)
    mask_table(covered, repeats)
    exr_table(disparity, repeats)
    sample_table(left, right, disparity, covered, repeats)
    background_table(repeats)


if __name__ == "__main__":
    main()
