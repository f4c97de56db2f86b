"""The graph of the built-in depth "model" (:mod:`mfsgen.depth.builtin`, whose docstring says what
it computes): written to ``data/builtin_depth.onnx`` by ``scripts/build_builtin_model.py``, and
compared with that file by tests/depth/test_builtin.py."""

from __future__ import annotations

from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from mfsgen.depth.builtin import WARNING

OPSET = 17
BLUR_SIGMA = 1.0  # px at inference size: suppresses pixel noise before differencing
EDGE_WEIGHT = 1.0  # k: how much of the geodesic growth is spent at edges (relative to mean gradient)
FIGURE_WEIGHT = 0.3  # weight of the figure prior against the ground plane
CROSS_BLUR = 4  # half-width of the box blur across each cumulative sum's direction
GUIDED_RADIUS = 8
GUIDED_EPS = 1e-2


def _gaussian_taps(sigma: float) -> np.ndarray:
    x = np.arange(-2, 3, dtype=np.float32)
    taps = np.exp(-(x**2) / (2 * sigma**2))
    return taps / taps.sum()


class _Graph:
    """A tiny builder: each call appends one node and returns its output name."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []

    def const(self, name: str, value: np.ndarray) -> str:
        self.initializers.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def op(self, op_type: str, *inputs: str, **attributes: Any) -> str:
        output = f"{op_type.lower()}_{len(self.nodes)}"
        self.nodes.append(helper.make_node(op_type, list(inputs), [output], **attributes))
        return output

    def box(self, x: str, ky: int, kx: int) -> str:
        """Mean over a (2ky+1) x (2kx+1) window, counting only pixels inside the image."""
        return self.op("AveragePool", x, kernel_shape=[2 * ky + 1, 2 * kx + 1], pads=[ky, kx, ky, kx], count_include_pad=0)

    def gradient(self, x: str, axis: int, pad: str, kernel: str) -> str:
        """Sum over channels of |forward difference| along ``axis`` (2: rows, 3: columns), same size."""
        diff = self.op("Abs", self.op("Conv", x, kernel, group=3))
        summed = self.op("ReduceSum", diff, self.const(f"channel_axis_{axis}", np.array([1], np.int64)), keepdims=1)
        return self.op("Pad", summed, pad)

    def normalised(self, x: str, eps: str) -> str:
        """x divided by its per-image mean."""
        return self.op("Div", x, self.op("Add", self.op("ReduceMean", x, axes=[2, 3], keepdims=1), eps))


def build_model() -> onnx.ModelProto:
    """The built-in graph: ``image`` (N, 3, H, W) float RGB in [0, 1] -> ``inverse_depth`` (N, 1, H, W).

    Node and initializer names number them in the order they are made, so the stages below run in
    this order for the graph (and its SHA-256) to stay the same."""
    g = _Graph()
    one = g.const("one", np.array(1.0, np.float32))
    eps = g.const("eps", np.array(1e-6, np.float32))
    k = g.const("edge_weight", np.array(EDGE_WEIGHT, np.float32))
    smooth = _blur(g, "image")
    cost_y, cost_x = _edge_costs(g, smooth, one, eps, k)
    prior = _prior(g, cost_y, cost_x)
    guide = g.op("ReduceMean", smooth, axes=[1], keepdims=1)
    g.nodes.append(helper.make_node("Add", list(_guided_filter(g, guide, prior)), ["inverse_depth"]))

    graph = helper.make_graph(
        g.nodes,
        "mfsgen_builtin_depth",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, "height", "width"])],
        [helper.make_tensor_value_info("inverse_depth", TensorProto.FLOAT, ["batch", 1, "height", "width"])],
        g.initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="mfsgen")
    model.ir_version = 8  # readable by onnxruntime >= 1.10
    model.doc_string = "mfsgen built-in depth heuristic (weight-free): " + WARNING
    onnx.checker.check_model(model, full_check=True)
    return model


def _blur(g: _Graph, image: str) -> str:
    """Gaussian blur, separable, reflected borders."""
    taps = _gaussian_taps(BLUR_SIGMA)
    padded = g.op("Pad", image, g.const("blur_pads", np.array([0, 0, 2, 2, 0, 0, 2, 2], np.int64)), mode="reflect")
    blur_v = g.const("blur_v", np.tile(taps.reshape(1, 1, 5, 1), (3, 1, 1, 1)))
    blur_h = g.const("blur_h", np.tile(taps.reshape(1, 1, 1, 5), (3, 1, 1, 1)))
    return g.op("Conv", g.op("Conv", padded, blur_v, group=3), blur_h, group=3)


def _edge_costs(g: _Graph, smooth: str, one: str, eps: str, k: str) -> tuple[str, str]:
    """The step costs ``1 + k * edge`` down the columns and along the rows, each edge strength
    relative to the image's mean (contrast-invariant)."""
    diff_y = g.const("diff_y", np.tile(np.array([-1, 1], np.float32).reshape(1, 1, 2, 1), (3, 1, 1, 1)))
    diff_x = g.const("diff_x", np.tile(np.array([-1, 1], np.float32).reshape(1, 1, 1, 2), (3, 1, 1, 1)))
    pad_end_y = g.const("pad_end_y", np.array([0, 0, 0, 0, 0, 0, 1, 0], np.int64))
    pad_end_x = g.const("pad_end_x", np.array([0, 0, 0, 0, 0, 0, 0, 1], np.int64))
    edge_y = g.normalised(g.gradient(smooth, 2, pad_end_y, diff_y), eps)
    edge_x = g.normalised(g.gradient(smooth, 3, pad_end_x, diff_x), eps)
    # Blurring across the sum's direction keeps neighbouring columns (rows) from diverging.
    cost_y = g.op("Add", one, g.op("Mul", k, g.box(edge_y, 0, CROSS_BLUR)))
    cost_x = g.op("Add", one, g.op("Mul", k, g.box(edge_x, CROSS_BLUR, 0)))
    return cost_y, cost_x


def _prior(g: _Graph, cost_y: str, cost_x: str) -> str:
    """The ground-plane prior plus the weighted figure prior."""
    # Ground plane: geodesic distance from the top, normalised by its mean over the bottom row.
    rows = g.const("rows_axis", np.array(2, np.int64))
    cols = g.const("cols_axis", np.array(3, np.int64))
    down = g.op("CumSum", cost_y, rows)
    last_row = g.op(
        "Slice",
        down,
        g.const("last_start", np.array([-1], np.int64)),
        g.const("last_end", np.array([np.iinfo(np.int64).max], np.int64)),
        g.const("last_axis", np.array([2], np.int64)),
    )
    ground = g.op("Div", down, g.op("ReduceMean", last_row, axes=[2, 3], keepdims=1))

    # Figure: geodesic distance to the nearer side border, normalised by its mean row maximum.
    inward = g.op("Min", g.op("CumSum", cost_x, cols), g.op("CumSum", cost_x, cols, reverse=1))
    row_max = g.op("ReduceMax", inward, axes=[3], keepdims=1)
    figure = g.op("Div", inward, g.op("ReduceMean", row_max, axes=[2], keepdims=1))
    return g.op("Add", ground, g.op("Mul", figure, g.const("figure_weight", np.array(FIGURE_WEIGHT, np.float32))))


def _guided_filter(g: _Graph, guide: str, prior: str) -> tuple[str, str]:
    """The two terms whose sum is the guided filter (He et al. 2010) of ``prior`` by ``guide``:
    box(a) * guide and box(b)."""
    r = GUIDED_RADIUS
    mean_i, mean_p = g.box(guide, r, r), g.box(prior, r, r)
    cov_ip = g.op("Sub", g.box(g.op("Mul", guide, prior), r, r), g.op("Mul", mean_i, mean_p))
    var_i = g.op("Sub", g.box(g.op("Mul", guide, guide), r, r), g.op("Mul", mean_i, mean_i))
    a = g.op("Div", cov_ip, g.op("Add", var_i, g.const("guided_eps", np.array(GUIDED_EPS, np.float32))))
    b = g.op("Sub", mean_p, g.op("Mul", a, mean_i))
    return g.op("Mul", g.box(a, r, r), guide), g.box(b, r, r)
