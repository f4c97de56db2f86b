"""What each extra view (``synthesis.views``) costs per 640x480 sample, against the one-view sample.

``synthesize`` and the encode step's ``encode_sample`` (the shards' default PNG and EXR settings)
at 640x480 on skimage's Middlebury Motorcycle (left image, true disparity with its holes filled from
the nearest valid value and blurred with sigma 2 px like a mono network's output, as
bench_synthesis.py), the paper's scale rule over seeds 0, 1, ..., background skimage's coffee,
single-threaded, in CPU seconds of the process (the development machine is shared: its other work
stretches wall-clock time, not this). Per seed, interleaved, the fastest of a few calls of: one view (``[1.0]``), and
the trinocular and multi-baseline views. An extra view's cost is (many views - one view) / extras
(it includes the right view's own disparity, ``disp_right.exr``, that every many-view sample adds);
the first view's cost is the one-view sample less the stages every view shares (disparity and
sharpening; the depth and the image decode are outside both); each extra view is also given as a
fraction of the whole one-view sample. Medians over the seeds.

``--parts`` adds where the time of the trinocular sample goes, stage by stage and member by member
(the same sample, the fastest of the calls, medians over the seeds): what the first view and the
extra view each spend on the warp, the fill and each member they write.

Run: python bench/bench_views.py [--repeats N] [--calls N] [--fill background] [--encoder libdeflate] [--parts]
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # single-threaded timings
    for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[_name] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import skimage.data  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fill import motorcycle  # noqa: E402

from mfsgen.common.codecs import DEFAULT_PNG_ENCODER, PNG_ENCODERS  # noqa: E402
from mfsgen.shards.members import VIEW_MEMBERS, EncodeOptions, encode_sample, member  # noqa: E402
from mfsgen.synthesis.mfs import SynthesisSettings, synthesize  # noqa: E402

VIEWS = {"one view": (1.0,), "trinocular": (-1.0, 1.0), "multi-baseline": (-1.0, 0.5, 1.0, 2.0)}
SHARED = ("disparity", "sharpen")  # stages every view of a sample shares


def sample_cost(
    image: np.ndarray, depth: np.ndarray, background: np.ndarray, seed: int, config: SynthesisSettings, encoder: str
) -> tuple[float, float]:
    """(CPU seconds of synthesis + encode, those of its shared stages) of one sample; config built
    once, as the synthesis step does (building it per call would add ~1 ms to every sample)."""
    views = config.views
    stages: dict[str, float] = {}
    start, cpu = time.perf_counter(), time.process_time()
    result = synthesize(image, depth, background, rng=seed, config=config, timings=stages)
    optional = {} if len(views) == 1 else {"disp_right.exr": result.right_disparity}
    members = (image, result.right, result.disparity, result.covered, {"key": "0"})
    encode_sample(*members, optional=optional, views=result.views, png_encoder=encoder)
    # the stages' wall-clock share of the sample, applied to its CPU time
    wall, used = time.perf_counter() - start, time.process_time() - cpu
    return used, used * sum(stages[name] for name in SHARED) / wall


def sample_inputs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image, depth, background) of the benchmark's sample, as the module says."""
    left, _, disparity = motorcycle()
    image = cv2.resize(left, (640, 480), interpolation=cv2.INTER_AREA)
    blurred = cv2.GaussianBlur(disparity, (0, 0), 2.0)
    depth = cv2.resize(blurred / blurred.max(), (640, 480), interpolation=cv2.INTER_LINEAR)
    return image, depth, skimage.data.coffee()


def bench(repeats: int, calls: int, fill: str, encoder: str) -> dict[str, dict[str, float]]:
    """Per view set: ms per sample (``sample``) and of its shared stages (``shared``), medians."""
    image, depth, background = sample_inputs()
    configs = {name: SynthesisSettings.from_dict({"fill": fill, "views": list(views)}) for name, views in VIEWS.items()}
    for config in configs.values():  # compile and warm up
        sample_cost(image, depth, background, 0, config, encoder)
    times: dict[str, dict[str, list[float]]] = {name: {"sample": [], "shared": []} for name in VIEWS}
    for seed in range(repeats):
        for name, config in configs.items():  # interleaved: the machine's load drifts
            best = min(sample_cost(image, depth, background, seed, config, encoder) for _ in range(calls))
            times[name]["sample"].append(best[0])
            times[name]["shared"].append(best[1])
    return {name: {key: statistics.median(values) * 1e3 for key, values in parts.items()} for name, parts in times.items()}


def part_costs(image: np.ndarray, depth: np.ndarray, background: np.ndarray, seed: int, encoder: str) -> dict[str, float]:
    """CPU seconds of each stage (``synthesize``'s timings, wall-clock there) and of each member's
    encoding of one trinocular sample."""
    config = SynthesisSettings.from_dict({"fill": "background", "views": list(VIEWS["trinocular"])})
    stages: dict[str, float] = {}
    result = synthesize(image, depth, background, rng=seed, config=config, timings=stages)
    (view,) = result.views
    image_member, mask_member, disparity_member = VIEW_MEMBERS[1]
    values = {"left.png": image, "right.png": result.right, "mask.png": result.covered, "disp.exr": result.disparity}
    values |= {"disp_right.exr": result.right_disparity, "json": {"key": "0"}}
    values |= {image_member.field: view.image, mask_member.field: view.covered, disparity_member.field: view.disparity}
    options = EncodeOptions(png_encoder=encoder)
    costs = {f"stage {name}": seconds for name, seconds in stages.items()}
    for field, value in values.items():
        cpu = time.process_time()
        member(field).encode(value, options)
        costs[f"encode {field}"] = time.process_time() - cpu
    return costs


def print_parts(image: np.ndarray, depth: np.ndarray, background: np.ndarray, repeats: int, calls: int, encoder: str) -> None:
    """The trinocular sample's stages and members, ms (medians over seeds of the fastest calls)."""
    per_seed = []
    for seed in range(repeats):
        runs = [part_costs(image, depth, background, seed, encoder) for _ in range(calls)]
        per_seed.append({name: min(run[name] for run in runs) for name in runs[0]})
    extra = VIEW_MEMBERS[1][0].field
    print(f"\ntrinocular sample, where the time goes (ms; stage views: the extra view's warp and fill; {extra}: its image):")
    for name in per_seed[0]:
        print(f"  {name:<26}{statistics.median(costs[name] for costs in per_seed) * 1e3:>8.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15, help="seeds timed")
    parser.add_argument("--calls", type=int, default=3, help="calls per seed and view set; the fastest counts")
    parser.add_argument("--fill", default="background", choices=("background", "black", "inpaint"))
    parser.add_argument("--encoder", default=DEFAULT_PNG_ENCODER, choices=sorted(PNG_ENCODERS), help="encode.png_encoder")
    parser.add_argument("--parts", action="store_true", help="also where the trinocular sample's time goes")
    args = parser.parse_args()
    cost = bench(args.repeats, args.calls, args.fill, args.encoder)
    one = cost["one view"]
    first = one["sample"] - one["shared"]
    print(
        f"640x480, fill {args.fill}, png_encoder {args.encoder}, synthesis + encode, fastest of {args.calls} calls, "
        f"median over {args.repeats} seeds, "
        "single-threaded"
    )
    print(f"one view: {one['sample']:.1f} ms, of which shared (disparity, sharpen) {one['shared']:.1f} ms")
    print(f"first view (the one-view sample less the shared stages): {first:.1f} ms")
    print(f"{'views':<16}{'ms per sample':>15}{'extra views':>13}{'ms per extra view':>19}{'x first view':>14}{'x one-view':>12}")
    for name, views in VIEWS.items():
        extras = len(views) - 1
        if not extras:
            continue
        total = cost[name]["sample"]
        each = (total - one["sample"]) / extras
        print(f"{name:<16}{total:>15.1f}{extras:>13}{each:>19.1f}{each / first:>14.2f}{each / one['sample']:>12.2f}")
    if args.parts:
        print_parts(*sample_inputs(), args.repeats, args.calls, args.encoder)


if __name__ == "__main__":
    main()
