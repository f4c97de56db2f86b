"""Ray backend benchmark: per-sample wall time of `mfsgen run` through `executor.backend: ray` on a
local cluster against `loky`, both with 2 workers on the same 640×480 collection, interleaved in
the same run (medians of repeats), and the one-time cost of starting a cluster in the run
(`address: local`) apart from it.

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
    parser.add_argument("--count", type=int, default=96)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    try:
        import ray
    except ImportError:
        sys.exit("bench_ray: needs the ray extra (pip install 'mfsgen[ray]')")
    logging.getLogger("mfsgen").setLevel(logging.ERROR)
    sources = sorted(p for p in args.photos.glob("*") if p.suffix.lower() in {".jpg", ".png"})
    with tempfile.TemporaryDirectory() as folder:
        photos = Path(folder) / "photos"
        sized_collection(sources, photos, 640, 480, args.count)
        local_start = timed_run(photos, {"backend": "ray", "address": "local"})
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
        try:
            timed_run(photos, {"backend": "ray"})  # the workers' first imports and numba compilations
            timed_run(photos, {"backend": "loky"})
            times: dict[str, list[float]] = {"loky": [], "ray": []}
            for _ in range(args.repeats):
                for backend in times:
                    times[backend].append(timed_run(photos, {"backend": backend}))
        finally:
            ray.shutdown()
    loky, on_ray = (statistics.median(times[b]) * 1e3 / args.count for b in ("loky", "ray"))
    print(f"{args.count} samples of 640x480, 2 workers, medians of {args.repeats} (same run, interleaved)")
    print(f"  loky:                      {loky:7.1f} ms/sample")
    print(f"  ray (a started cluster):   {on_ray:7.1f} ms/sample   ratio {on_ray / loky:.2f}")
    print(f"  ray, address: local (one run, cluster start included): {local_start:.1f} s")


if __name__ == "__main__":
    main()
