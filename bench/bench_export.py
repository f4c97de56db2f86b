"""`mfsgen export` throughput per format, on 640×480 samples, with one process and with `--jobs`.

Builds a small output folder (scikit-image's sample photos resized to 640×480, the paper's scale
rule) in a temporary directory, and a trinocular one (views -1 and 1) for the formats that take
several views (triplet), and exports them in each format into fresh folders, `--repeats` times
interleaved; figures are medians. A resumed export of a complete DEST (only existence checks) is
timed too. `--jobs 1 2` times each format with one worker process, then two.

    python bench/bench_export.py [--samples 16] [--repeats 3] [--jobs 1 2] [--formats middlebury kitti]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import skimage.data

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # for tests.helpers.shards, the fixture builder

from mfsgen.loaders.export import export  # noqa: E402
from mfsgen.loaders.exports.base import ExportError  # noqa: E402
from mfsgen.loaders.exports.registry import FORMATS, export_format  # noqa: E402
from mfsgen.loaders.reader import open_dataset  # noqa: E402
from tests.helpers.shards import build_output  # noqa: E402

# The fixture builder writes no optional members: formats that need one are left out.
TIMED = tuple(name for name, fmt in FORMATS.items() if not fmt.required)

SIZE = (640, 480)  # (W, H)
PHOTOS = ("astronaut", "coffee", "chelsea", "rocket")
OUTPUTS = {"one view": {"max_disparity": None}, "trinocular": {"max_disparity": None, "views": [-1.0, 1.0]}}


def photos() -> list[np.ndarray]:
    return [cv2.resize(getattr(skimage.data, name)(), SIZE, interpolation=cv2.INTER_AREA) for name in PHOTOS]


def exported_output(fmt: str, outputs: dict[str, Path]) -> Path:
    """The first of ``outputs`` that format ``fmt`` can export (a triplet needs three views)."""
    layout = export_format(fmt)
    for out in outputs.values():
        try:
            layout.check(open_dataset(out).views(0))
        except ExportError:
            continue
        return out
    raise ExportError(f"no benchmark output has the views format {fmt} needs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--jobs", type=int, nargs="+", default=[1])
    parser.add_argument("--formats", nargs="+", default=list(TIMED), choices=TIMED)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        outputs = {name: Path(tmp) / name.replace(" ", "_") for name in OUTPUTS}
        for name, settings in OUTPUTS.items():
            build_output(outputs[name], n=args.samples, samples_per_shard=8, size=SIZE, images=photos(), settings=settings)
        sources = {fmt: exported_output(fmt, outputs) for fmt in args.formats}
        runs = [(fmt, jobs) for fmt in args.formats for jobs in args.jobs]
        times: dict[tuple[str, int], list[float]] = {run: [] for run in runs}
        resumed: dict[tuple[str, int], list[float]] = {run: [] for run in runs}
        for repeat in range(args.repeats):
            for fmt, jobs in runs:
                dest = Path(tmp) / f"{fmt}_{jobs}_{repeat}"
                start = time.perf_counter()
                export(sources[fmt], dest, fmt, jobs=jobs, progress=False)
                times[fmt, jobs].append(time.perf_counter() - start)
                start = time.perf_counter()
                export(sources[fmt], dest, fmt, jobs=jobs, progress=False)
                resumed[fmt, jobs].append(time.perf_counter() - start)
    print(f"{args.samples} samples {SIZE[0]}x{SIZE[1]}, median of {args.repeats}")
    print(f"{'format':<16}{'jobs':>5}{'samples/s':>10}{'ms/sample':>11}{'resume ms/sample':>18}  output")
    for fmt, jobs in runs:
        seconds = statistics.median(times[fmt, jobs])
        again = statistics.median(resumed[fmt, jobs])
        rate = f"{args.samples / seconds:>10.1f}{1000 * seconds / args.samples:>11.1f}"
        print(f"{fmt:<16}{jobs:>5}{rate}{1000 * again / args.samples:>18.2f}  {sources[fmt].name}")


if __name__ == "__main__":
    main()
