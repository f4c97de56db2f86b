"""The built-in depth "model": a weight-free ONNX graph of hand-set image heuristics.

It is no depth network. It encodes two priors of ordinary photographs and makes them follow image
edges, so that demos, tests and a first run work with no download:

* **ground plane**: inverse depth grows towards the bottom of the image. It grows along each
  column as a geodesic distance from the top edge, ``cumsum(1 + k * |dI/dy|)``, so most of the
  growth happens at horizontal image edges (depth discontinuities) instead of evenly.
* **figure**: regions enclosed by edges, away from the side borders, are nearer:
  ``min(cumsum from the left, cumsum from the right)`` of ``1 + k * |dI/dx|``.

Their sum is smoothed by a guided filter (He et al. 2010) with the grey image as guide, which
removes the column streaks of the cumulative sums while keeping the image's edges. The only
constants are a 5-tap Gaussian, a 2-tap difference and pooling sizes; there are no weights.

:data:`SPEC` runs it at a shorter side of 128 pixels. Every use warns (:data:`WARNING`). The
graph, ``data/builtin_depth.onnx``, is built by :mod:`mfsgen.depth.builtin_graph` (``make
builtin-model``); a run reads only the file, so it never imports ``onnx`` for it (``onnx`` and
its ``ml_dtypes`` take about a second of every process's start).
"""

from __future__ import annotations

from pathlib import Path

# The name manifests and the index use for it.
BUILTIN = "builtin"
MODEL_PATH = Path(__file__).parent / "data" / "builtin_depth.onnx"
SPEC = {
    "input": "image",
    "output": "inverse_depth",
    "layout": "nchw",
    "normalisation": "none",
    "output_kind": "inverse_depth",
    "size": {"policy": "multiple", "short_side": 128, "multiple": 8},
}
WARNING = (
    "depth model 'builtin' is a weight-free heuristic (ground-plane and figure priors that follow "
    "image edges), not a learned depth network: fine for demos and tests, poor for training data. "
    "For real datasets pull a real model, e.g. `mfsgen models pull depth_anything_v2_small`, and set "
    "depth.model to its name (see docs/depth.md)."
)


class BuiltinModelWarning(UserWarning):
    """Depth came from the built-in heuristic, not from a depth network."""
