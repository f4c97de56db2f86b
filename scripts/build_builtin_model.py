"""Write the built-in depth model, mfsgen/depth/data/builtin_depth.onnx, from mfsgen.depth.builtin_graph.build_model.

Run after changing mfsgen/depth/builtin_graph.py: `python scripts/build_builtin_model.py`. The output is
deterministic (same bytes, same SHA-256, for the same code and onnx version).
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import onnx

from mfsgen.depth.builtin import MODEL_PATH
from mfsgen.depth.builtin_graph import build_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=MODEL_PATH, help=f"where to write (default {MODEL_PATH})")
    args = parser.parse_args()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(build_model(), args.output)
    data = args.output.read_bytes()
    print(f"wrote {args.output} ({len(data)} bytes, sha256 {hashlib.sha256(data).hexdigest()})")


if __name__ == "__main__":
    main()
