"""This tree against another commit, in the same run: per-sample time of `mfsgen run` (the mfs
pipeline, builtin depth, one worker, one thread), each tree in turn, the runs interleaved.

    python bench/bench_against.py [--ref d954cf7] [--photos ../shared/data/photos] [--count 48] [--repeats 5] [--size 640x480]
        [--encoder isal]

``--size WxH`` converts `count` JPEGs of exactly that size made from the photos (as
bench_pipeline.py does) instead of the photos themselves: every image then passes both trees'
rules (a newer tree may refuse some photos, e.g. by `images.max_upscale`, and a per-sample figure
over other samples compares nothing). ``--encoder NAME`` runs this tree with
``encode.png_encoder: NAME`` (the reference with its own default).

The reference commit is checked out into a temporary git worktree (removed afterwards); each run
is a fresh `python -m mfsgen.cli run` of the same manifest with that tree first on PYTHONPATH.
Reported: the median over repeats of the run's stage seconds per sample (images + depth +
synthesis + encode + write, from summary.json) and of the wall time per sample, and this tree's
ratio to the reference. The machine is noisy: repeat, read the medians.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml
from bench_pipeline import sized_collection  # (bench/ is on sys.path when run as a script)

REPO = Path(__file__).resolve().parent.parent


def convert(tree: Path, photos: Path, out: Path, count: int, encoder: str | None = None) -> dict[str, float]:
    """Seconds per sample of one run of ``tree``'s mfsgen: each stage, their sum, the wall time."""
    manifest = out.parent / f"{out.name}.yaml"
    settings = {
        "name": "bench",
        "inputs": [{"path": str(photos)}],
        "output": {"dir": str(out), "samples_per_shard": 16},
        "executor": {"backend": "sequential", "n_jobs": 1, "threads": 1},
    }
    manifest.write_text(yaml.safe_dump({**settings, **({"encode": {"png_encoder": encoder}} if encoder else {})}))
    env = {**os.environ, "PYTHONPATH": str(tree)}
    command = [sys.executable, "-m", "mfsgen.cli", "run", str(manifest), "--no-progress", "--limit", str(count)]
    subprocess.run(command, cwd=tree, env=env, check=True, capture_output=True)
    summary = json.loads((out / "summary.json").read_text())
    stages = {name: seconds / summary["ok"] for name, seconds in summary["stage_seconds"].items()}
    return {**stages, "stages": sum(stages.values()), "wall": summary["seconds"] / summary["images"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ref", default="d954cf7", help="the commit to compare against (default: this round's start)")
    parser.add_argument("--photos", type=Path, default=REPO.parent / "shared" / "data" / "photos")
    parser.add_argument("--count", type=int, default=48, help="photos per run")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--size", help="WxH: convert JPEGs of this size made from the photos (see above)")
    parser.add_argument("--encoder", help="this tree's encode.png_encoder (default: its default)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        photos = args.photos
        if args.size:
            width, height = (int(side) for side in args.size.lower().split("x"))
            photos = Path(tmp) / "photos"
            sized_collection(sorted(args.photos.rglob("*.jpg")), photos, width, height, args.count)
        ref = Path(tmp) / "ref"
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(ref), args.ref], check=True, capture_output=True
        )
        try:
            times: dict[str, list[dict[str, float]]] = {"this tree": [], args.ref: []}
            for repeat in range(args.repeats + 1):  # the first round warms caches (numba, the page cache)
                trees = [("this tree", REPO), (args.ref, ref)]
                for name, tree in trees if repeat % 2 else trees[::-1]:  # each tree first in half the rounds
                    encoder = args.encoder if tree == REPO else None
                    result = convert(tree, photos, Path(tmp) / f"out_{repeat}_{tree.name}", args.count, encoder)
                    if repeat:
                        times[name].append(result)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(ref)], check=False)
    columns = list(times["this tree"][0])
    medians = {name: {c: statistics.median(v[c] for v in values) * 1e3 for c in columns} for name, values in times.items()}
    encoding = f", this tree with png_encoder {args.encoder}" if args.encoder else ""
    print(
        f"\n## `mfsgen run` per sample, ms: this tree against {args.ref} "
        f"({args.count} photos, median of {args.repeats}{encoding})"
    )
    print("| tree | " + " | ".join(columns) + " |\n|---|" + "---|" * len(columns))
    for name, row in medians.items():
        print(f"| {name} | " + " | ".join(f"{row[c]:.1f}" for c in columns) + " |")
    ratios = [medians["this tree"][c] / medians[args.ref][c] if medians[args.ref][c] else float("nan") for c in columns]
    print(f"| ratio (this / {args.ref}) | " + " | ".join(f"{r:.3f}" for r in ratios) + " |")


if __name__ == "__main__":
    main()
