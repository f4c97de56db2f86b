"""Pipeline benchmark: the non-depth CPU cost of a sample through `mfsgen run` (one worker, one
thread) at 640×480 and 1282×1110, the same split measured in memory with today's encoder and the
new one, images/s of `mfsgen run` at n_jobs = 1 and 2, and the PNG compression level against size.

    python bench/bench_pipeline.py [--photos ../shared/data/photos] [--repeats 3]

Baselines measured in the same run: one worker for the 2-worker speed-up, OpenCV/zlib encoding at
full disparity precision for the new encoder, PNG level 3 (zlib's usual default) for level 1.
Medians of repeats; the machine is noisy.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
from timing import median_ms  # (bench/ is on sys.path when run as a script)

from mfsgen.images.decode import decode_image
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from mfsgen.shards.members import encode_sample
from mfsgen.shards.writer import ShardWriter
from mfsgen.synthesis.mfs import synthesize

REPO = Path(__file__).resolve().parent.parent
STAGES = ("images", "depth", "synthesis", "encode", "write")  # what the runner times for the mfs pipeline, in order


def photo_manifest(
    photos: Path, out: Path, n_jobs: int, threads: int | None = None, samples_per_shard: int = 4
) -> manifest_module.ResolvedManifest:
    return manifest_module.validate(
        {
            "name": "bench",
            "inputs": [{"path": str(photos)}],
            "depth": {"model": "builtin"},
            "output": {"dir": str(out), "samples_per_shard": samples_per_shard},
            "executor": {"backend": "loky", "n_jobs": n_jobs, "threads": threads},
        }
    )


def sized_collection(sources: list[Path], folder: Path, width: int, height: int, count: int) -> None:
    """`count` JPEGs (quality 92) of exactly width x height: the sources scaled to cover and
    centre-cropped, cycling through them (each copy flipped or shifted so that none repeats)."""
    folder.mkdir(parents=True)
    images = [image for image in (cv2.imread(str(path)) for path in sources) if image is not None and image.ndim == 3]
    for i in range(count):
        image = images[i % len(images)]
        if (i // len(images)) % 2:
            image = image[:, ::-1]
        factor = max(width / image.shape[1], height / image.shape[0]) * (1 + 0.05 * (i // len(images)))
        scaled = cv2.resize(image, (max(width, round(image.shape[1] * factor)), max(height, round(image.shape[0] * factor))))
        top, left = (scaled.shape[0] - height) // 2, (scaled.shape[1] - width) // 2
        cv2.imwrite(str(folder / f"{i:03d}.jpg"), scaled[top : top + height, left : left + width], [cv2.IMWRITE_JPEG_QUALITY, 92])


NON_DEPTH = ("images", "synthesis", "encode", "write")


def bench_sample_cost(photos: Path, repeats: int, sizes=((640, 480), (1282, 1110)), count: int = 48) -> None:
    print(
        f"\n## non-depth CPU cost per sample through `mfsgen run` (one worker, one thread, {count} JPEGs of "
        f"each size, builtin depth; median of {repeats} runs after a warm-up)"
    )
    print("Every stage as the runner times it: images = read + decode + resize of the left view; synthesis")
    print("includes drawing and decoding the fill background (another image of the collection).")
    sources = sorted(p for p in photos.rglob("*.jpg"))[:24] if photos.is_dir() else []
    sources = sources or sorted((REPO / "examples" / "images").glob("*.jpg"))
    print("| size | " + " | ".join(NON_DEPTH) + " | **non-depth total** | depth (not counted) |")
    print("|---|" + "---|" * (len(NON_DEPTH) + 2))
    for width, height in sizes:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp) / "images"
            sized_collection(sources, folder, width, height, count)
            per_stage: dict[str, list[float]] = {stage: [] for stage in (*NON_DEPTH, "depth")}
            for repeat in range(repeats + 1):
                with tempfile.TemporaryDirectory() as out:
                    manifest = photo_manifest(folder, Path(out), 1, threads=1, samples_per_shard=16)
                    manifest = manifest.with_executor(backend="sequential")
                    summary = run(manifest, progress=False)
                if repeat:
                    for stage, values in per_stage.items():
                        values.append(summary["stage_seconds"].get(stage, 0.0) / summary["ok"] * 1e3)
            medians = {stage: statistics.median(values) for stage, values in per_stage.items()}
            total = sum(medians[stage] for stage in NON_DEPTH)
            print(
                f"| {width}×{height} | "
                + " | ".join(f"{medians[stage]:.1f}" for stage in NON_DEPTH)
                + f" | **{total:.1f}** | {medians['depth']:.1f} |"
            )
    print("target: ≤ 20 ms at 640×480 on one core")


def bench_runs(photos: Path, repeats: int, per_shard: int = 4, title: str | None = None) -> None:
    print(f"\n## mfsgen run on {title or photos} (builtin depth model, {per_shard} images per shard)")
    # n_jobs 1 with threads null gets both cores for ONNX Runtime and OpenCV (what a user gets);
    # n_jobs 1 with one thread is the one-core worker that the speed-up of 2 workers is relative to.
    settings = {"1 worker, 1 thread": (1, 1), "1 worker, threads null (2)": (1, None), "2 workers, 1 thread each": (2, None)}
    rates: dict[str, list[float]] = {label: [] for label in settings}
    # Where a speed-up below 2x goes: CPU time in the stages per image (grows when the two cores
    # slow each other through shared caches and memory) and wall time outside them per run.
    stage_cpu_ms: dict[str, list[float]] = {label: [] for label in settings}
    outside_s: dict[str, list[float]] = {label: [] for label in settings}
    stage_ms: dict[str, list[float]] = {s: [] for s in STAGES}
    # One warm-up run per setting first: worker start-up and JIT cache loading are paid once per
    # process, not per image, and a 600,000-image run amortises them completely.
    for repeat in range(repeats + 1):
        for label, (n_jobs, threads) in settings.items():
            with tempfile.TemporaryDirectory() as out:
                summary = run(photo_manifest(photos, Path(out), n_jobs, threads, per_shard), progress=False)
            if repeat == 0:
                continue
            rates[label].append(summary["images"] / summary["seconds"])
            busy = sum(summary["stage_seconds"].values())
            stage_cpu_ms[label].append(busy / summary["images"] * 1e3)
            outside_s[label].append(summary["seconds"] - busy / n_jobs)
            if (n_jobs, threads) == (1, 1):
                for stage in STAGES:
                    stage_ms[stage].append(summary["stage_seconds"].get(stage, 0.0) / summary["images"] * 1e3)
    ok, failed = summary["ok"], summary["failed"]
    print(f"{summary['images']} images: {ok} samples, {failed} failure rows")
    for reason, count in summary["failures_by_reason"].items():
        print(f"  {count} × {reason}")
    medians = {label: statistics.median(values) for label, values in rates.items()}
    print(
        f"| executor | images/s (median of {repeats}, after a warm-up run) | stage time per image, ms "
        "| wall time outside the stages per run, s |"
    )
    print("|---|---|---|---|")
    for label, rate in medians.items():
        print(
            f"| {label} | {rate:.2f} | {statistics.median(stage_cpu_ms[label]):.1f} | {statistics.median(outside_s[label]):.2f} |"
        )
    one, two = medians["1 worker, 1 thread"], medians["2 workers, 1 thread each"]
    print(f"speed-up 2 workers / 1 worker (one thread each): {two / one:.2f}× (target ≥ 1.9×)")
    print(f"2 workers / 1 worker with both cores' threads: {two / medians['1 worker, threads null (2)']:.2f}×")
    one_stage, two_stage = (
        statistics.median(stage_cpu_ms[label]) for label in ("1 worker, 1 thread", "2 workers, 1 thread each")
    )
    print(
        f"while busy (stage time per image, 1 worker against each of 2): {2 * one_stage / two_stage:.2f}×; the rest of the "
        "gap is the time outside the stages: per shard its index, fsyncs and rename, per run the listing, "
        "index merge and dataset card, and the last shard's tail when one worker finishes first"
    )
    print("\nper-image time by stage, 1 worker, 1 thread (ms, median over runs; inputs larger than 1280 px are resized)")
    print("| stage | ms/image |")
    print("|---|---|")
    for stage in STAGES:
        print(f"| {stage} | {statistics.median(stage_ms[stage]):.1f} |")
    stage_medians = {stage: statistics.median(stage_ms[stage]) for stage in STAGES}
    total = sum(stage_medians.values())
    print(f"| all stages | {total:.1f} |")
    print(f"share of pipeline time outside depth inference: {1 - stage_medians['depth'] / total:.0%}")


def bench_scaling(photos: Path, repeats: int, count: int = 384, per_shard: int = 32) -> None:
    """The worker speed-up on a longer run of equal images: `count` 640x480 JPEGs, `per_shard`
    per shard (start-up and the final merge weigh less than on the 88 photos; the last shard's
    tail, up to one shard's time, still counts)."""
    sources = sorted(p for p in photos.rglob("*.jpg")) if photos.is_dir() else []
    sources = sources or sorted((REPO / "examples" / "images").glob("*.jpg"))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "images"
        sized_collection(sources, folder, 640, 480, count)
        bench_runs(folder, repeats, per_shard, f"{count} 640×480 JPEGs")


# Today's encoder settings against the new ones (bench/bench_encode.py has the whole study).
ENCODERS = {
    "today (OpenCV level 1, exact)": {"png_level": 1, "png_encoder": "opencv", "disparity_precision": "exact"},
    "new (libdeflate level 1, 1/256)": {"png_level": 1, "png_encoder": "libdeflate", "disparity_precision": "1/256"},
}


def one_image_inputs(width: int, height: int) -> tuple[np.ndarray, bytes, np.ndarray, np.ndarray]:
    """The rocket photo at (width, height) (RGB and as a JPEG), the coffee photo as its background
    and a ground-plane inverse depth with a near box (occlusions)."""
    rocket = cv2.imread(str(REPO / "examples" / "images" / "rocket.jpg"))
    interpolation = cv2.INTER_AREA if width * height < rocket.shape[0] * rocket.shape[1] else cv2.INTER_CUBIC
    image = cv2.cvtColor(cv2.resize(rocket, (width, height), interpolation=interpolation), cv2.COLOR_BGR2RGB)
    jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
    background = cv2.cvtColor(cv2.imread(str(REPO / "examples" / "images" / "coffee.jpg")), cv2.COLOR_BGR2RGB)
    rows = np.linspace(0.2, 1.0, height, dtype=np.float32)[:, None]
    depth = np.repeat(rows, width, axis=1)
    depth[height * 5 // 16 : height * 11 // 16, width * 5 // 16 : width * 21 // 32] = 1.2  # a near box: occlusions
    return image, jpeg, background, cv2.GaussianBlur(depth, (0, 0), 3)


def bench_one_image(repeats: int, width: int = 640, height: int = 480) -> None:
    print(f"\n## one {width}×{height} image, every stage but depth (single-threaded, median of {repeats})")
    cv2.setNumThreads(1)
    image, jpeg, background, depth = one_image_inputs(width, height)
    synthesize(image, depth, background, rng=0)  # JIT warm-up
    timings: dict[str, float] = {}
    costs = {
        "decode (JPEG)": median_ms(lambda: decode_image(jpeg), repeats),
        "synthesize": median_ms(lambda: synthesize(image, depth, background, rng=0, timings=timings), repeats),
    }
    result = synthesize(image, depth, background, rng=0)
    arrays = (image, result.right, result.disparity, result.covered, {"k": 1})
    totals = {}
    for label, settings in ENCODERS.items():
        members = encode_sample(*arrays, **settings)
        encode_ms = median_ms(lambda settings=settings: encode_sample(*arrays, **settings), repeats)
        with tempfile.TemporaryDirectory() as tmp, ShardWriter(Path(tmp) / "s.tar") as writer:
            keys = iter(range(10**6))
            write_ms = median_ms(lambda members=members, keys=keys: writer.add(f"{next(keys):09d}", members), repeats)
        per_member = ", ".join(f"{field} {len(data) / 1024:.0f} KiB" for field, data in members.items() if field != "json")
        totals[label] = (encode_ms, write_ms, sum(len(v) for v in members.values()))
        print(f"{label}: {per_member} (ms per member: bench/bench_encode.py)")
    print("| stage | " + " | ".join(ENCODERS) + " |")
    print("|---|" + "---|" * len(ENCODERS))
    for stage, ms in costs.items():
        print(f"| {stage} | " + " | ".join(f"{ms:.1f}" for _ in ENCODERS) + " |")
    print("| encode (all members) | " + " | ".join(f"{t[0]:.1f}" for t in totals.values()) + " |")
    print("| write (tar + SHA-256) | " + " | ".join(f"{t[1]:.1f}" for t in totals.values()) + " |")
    print("| **total** | " + " | ".join(f"**{sum(costs.values()) + t[0] + t[1]:.1f}**" for t in totals.values()) + " |")
    print("| sample KiB | " + " | ".join(f"{t[2] / 1024:.0f}" for t in totals.values()) + " |")

    if (width, height) != (640, 480):
        return
    print("\n## PNG encoding of the 640×480 left image (baseline: level 3, adaptive filter, zlib's usual setting)")
    print("| level | filter | encode ms | decode ms | KiB | encode vs baseline | size vs baseline |")
    print("|---|---|---|---|---|---|---|")
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    variants = [(3, "adaptive"), (0, "up"), (1, "adaptive"), (1, "up"), (2, "up"), (3, "up"), (6, "up"), (9, "up")]
    measured = {}
    for level, filter_name in variants:
        params = [cv2.IMWRITE_PNG_COMPRESSION, level]
        if filter_name == "up":
            params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
        data = cv2.imencode(".png", bgr, params)[1]
        encode = median_ms(lambda params=params: cv2.imencode(".png", bgr, params), repeats)
        decode = median_ms(lambda data=data: cv2.imdecode(data, cv2.IMREAD_COLOR), repeats)
        measured[level, filter_name] = (encode, decode, len(data))
    base_encode, _, base_size = measured[3, "adaptive"]
    for (level, filter_name), (encode, decode, size) in measured.items():
        chosen = " (default)" if (level, filter_name) == (1, "up") else ""
        print(
            f"| {level}{chosen} | {filter_name} | {encode:.1f} | {decode:.1f} | {size / 1024:.0f} | "
            f"{encode / base_encode:.2f}× | {size / base_size:.2f}× |"
        )


def main() -> None:
    logging.getLogger("mfsgen").setLevel(logging.ERROR)  # the built-in model's warning, once per run
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=Path, default=REPO.parent / "shared" / "data" / "photos")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    bench_sample_cost(args.photos, args.repeats)
    bench_one_image(max(args.repeats, 15))
    bench_one_image(max(args.repeats, 5), 1282, 1110)
    bench_scaling(args.photos, args.repeats)
    if args.photos.is_dir():
        bench_runs(args.photos, args.repeats)
    else:
        print(f"\n{args.photos} not found: skipping the run benchmark", file=sys.stderr)


if __name__ == "__main__":
    main()
