"""Ray backend benchmark: per-sample wall time of `mfsgen run` through `executor.backend: ray` on a
local cluster against `loky`, both with 2 workers on the same 640×480 collections, interleaved in
the same run (medians of repeats), and the one-time cost of starting a cluster in the run
(`address: local`) apart from it. Each backend converts two collections (N and 3N images): the
slope between them is the cost per sample of a long run, apart from a run's fixed cost (loky
starts its worker processes in every run; the Ray runs reuse the cluster's workers).

    python bench/bench_ray.py [--photos ../shared/data/photos] [--count 96] [--repeats 3]

The Ray runs join a cluster started once by this script (as a user's running cluster is), so
that the ratio is the cost of Ray's task scheduling and object transfer per shard, not its start.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bench_pipeline import sized_collection  # (bench/ is on sys.path when run as a script)

from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run

REPO = Path(__file__).resolve().parent.parent


def manifest(photos: Path, out: Path, executor: dict) -> manifest_module.ResolvedManifest:
    return manifest_module.validate(
        {
            "name": "bench",
            "inputs": [{"path": str(photos)}],
            "depth": {"model": "builtin"},
            "output": {"dir": str(out), "samples_per_shard": 8},
            "executor": {"n_jobs": 2, "threads": 1, **executor},
        }
    )


def timed_run(photos: Path, executor: dict) -> float:
    """Seconds of one run into a fresh folder."""
    with tempfile.TemporaryDirectory() as out:
        started = time.perf_counter()
        run(manifest(photos, Path(out), executor), progress=False)
        return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--photos", type=Path, default=REPO.parent / "shared" / "data" / "photos")
    parser.add_argument("--count", type=int, default=96, help="the smaller collection; the larger has 3 times as many")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    try:
        import ray
    except ImportError:
        sys.exit("bench_ray: needs the ray extra (pip install 'mfsgen[ray]')")
    logging.getLogger("mfsgen").setLevel(logging.ERROR)
    sources = sorted(p for p in args.photos.glob("*") if p.suffix.lower() in {".jpg", ".png"})
    sizes = (args.count, 3 * args.count)
    with tempfile.TemporaryDirectory() as folder:
        collections = {size: Path(folder) / f"photos_{size}" for size in sizes}
        for size, photos in collections.items():
            sized_collection(sources, photos, 640, 480, size)
        local_start = timed_run(collections[sizes[0]], {"backend": "ray", "address": "local"})
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
        try:
            timed_run(collections[sizes[0]], {"backend": "ray"})  # the workers' first imports and numba compilations
            timed_run(collections[sizes[0]], {"backend": "loky"})
            times: dict[tuple[str, int], list[float]] = {(b, n): [] for b in ("loky", "ray") for n in sizes}
            for _ in range(args.repeats):
                for backend, size in times:
                    times[backend, size].append(timed_run(collections[size], {"backend": backend}))
        finally:
            ray.shutdown()
    report(times, sizes, args.repeats, local_start)


def report(times: dict[tuple[str, int], list[float]], sizes: tuple[int, int], repeats: int, local_start: float) -> None:
    """Per backend, the marginal cost of a sample (the slope between the two collections: what a
    long run pays per sample) and the fixed cost of a run (starting workers, listing, the index)."""
    median = {key: statistics.median(values) for key, values in times.items()}
    small, large = sizes
    marginal = {b: (median[b, large] - median[b, small]) / (large - small) * 1e3 for b in ("loky", "ray")}
    fixed = {b: median[b, small] - marginal[b] * small / 1e3 for b in ("loky", "ray")}
    print(f"640x480 samples, 2 workers, {small} and {large} per run, medians of {repeats} (same run, interleaved)")
    for backend in ("loky", "ray"):
        walls = ", ".join(f"{size}: {median[backend, size]:.2f} s" for size in sizes)
        print(f"  {backend:4}: {marginal[backend]:6.1f} ms per sample, {fixed[backend]:5.2f} s per run ({walls})")
    print(f"  ray / loky per sample: {marginal['ray'] / marginal['loky']:.3f} (ray: a cluster started before the runs)")
    print(f"  ray, address: local (one run of {small}, cluster start included): {local_start:.1f} s")


if __name__ == "__main__":
    main()
