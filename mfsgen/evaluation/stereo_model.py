"""An ONNX stereo network as a predictor: two image inputs (left, right), one disparity output.

The spec says how to feed it, as for depth models (docs/depth.md): ``normalisation`` (``imagenet``
by default, the PSMNet convention the paper trains with; ``none`` = RGB/255, ``half``,
``raw255``), ``layout`` (read from the graph when it can be), ``left``/``right``/``output``
tensor names (default: the graph's inputs in order and its first output) and ``size``, the
inference size (W, H). Without ``size`` a graph with a fixed input size runs at that size, any
other at the benchmark's size from the paper (KITTI 1280×384, Middlebury 1280×768, ETH3D
768×448). Both images are resized (stretched) to it; the output, in pixels of the network's
output width, is resized back to the image with its values scaled by the width ratio.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnxruntime as ort

from mfsgen.common.settings import setting
from mfsgen.depth.onnx_model import create_session, resolve_providers, signature
from mfsgen.depth.preprocess import normalisation_coefficients, split_maps
from mfsgen.depth.spec import MAX_INFERENCE_SIDE, Layout, ModelSpecError, Normalisation, TensorSignature, _static, build_spec
from mfsgen.evaluation.metrics import resize_disparity

_INPUT_DTYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16}


@dataclass(frozen=True)
class StereoSpec:
    """How to feed a stereo network; None fields are read from the graph (see the module doc)."""

    normalisation: Normalisation = setting(
        "imagenet", help="how RGB becomes the inputs: imagenet (PSMNet's), none (RGB/255), half ([-1, 1]), raw255"
    )
    layout: Layout | None = setting(None, help="nchw or nhwc (none: read from the graph)")
    left: str | None = setting(None, help="the left image input's name (none: the first input)")
    right: str | None = setting(None, help="the right image input's name (none: the other input)")
    output: str | None = setting(None, help="the disparity output's name (none: the first output)")
    size: tuple[int, int] | None = setting(
        None, minimum=1, maximum=MAX_INFERENCE_SIDE, help="the inference size [width, height] (none: see the module doc)"
    )

    @classmethod
    def from_dict(cls, data: Any, where: str = "spec") -> StereoSpec:
        """The spec of a mapping (``mfsgen eval --spec`` file, ``mfsgen curate --spec``); see :func:`build_spec`."""
        return build_spec(cls, data, where)


def _layout(tensor: TensorSignature, requested: str | None) -> str:
    dims = [d if isinstance(d, int) and d > 0 else None for d in tensor.shape]
    if len(dims) != 4:
        raise ModelSpecError(f"input {tensor.name!r} {list(tensor.shape)} is not a 4-D image batch")
    if requested is not None:
        channels = dims[1] if requested == "nchw" else dims[3]
        if channels not in (None, 3):
            raise ModelSpecError(f"input {tensor.name!r} {list(tensor.shape)} has no 3 channels in layout {requested}")
        return requested
    if dims[1] == 3 and dims[3] != 3:
        return "nchw"
    if dims[3] == 3 and dims[1] != 3:
        return "nhwc"
    raise ModelSpecError(f"cannot tell the layout of input {tensor.name!r} {list(tensor.shape)}; set spec.layout")


class StereoModel:
    """A stereo ONNX network bound to its spec; call :meth:`predict` with an RGB pair."""

    def __init__(
        self,
        path: str | Path,
        spec: StereoSpec | None = None,
        *,
        providers: str | list[str] | None = "auto",
        threads: int | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise ModelSpecError(f"no such model file {self.path}")
        self.spec = spec or StereoSpec()
        # Bind to the graph before choosing providers, so a wrong signature fails fast on CPU.
        probe = create_session(self.path, ["CPUExecutionProvider"], 1)
        inputs, outputs = signature(probe.get_inputs()), signature(probe.get_outputs())
        if len(inputs) != 2:
            listed = ", ".join(f"{t.name!r}" for t in inputs) or "none"
            raise ModelSpecError(f"{self.path}: a stereo model takes two image inputs (left, right); it has {listed}")
        by_name = {t.name: t for t in inputs}
        for key in ("left", "right"):
            name = getattr(self.spec, key)
            if name is not None and name not in by_name:
                raise ModelSpecError(f"{self.path}: spec.{key} {name!r} is not an input; inputs: {list(by_name)}")
        # By default the graph's first input is the left image, unless spec.right names it.
        left_name = self.spec.left or next(t.name for t in inputs if t.name != self.spec.right)
        right_name = self.spec.right or next(t.name for t in inputs if t.name != left_name)
        left, right = by_name[left_name], by_name[right_name]
        if left.name == right.name:
            raise ModelSpecError(f"{self.path}: spec.left and spec.right both name {left.name!r}")
        layouts = {_layout(t, self.spec.layout) for t in (left, right)}
        if len(layouts) != 1:
            raise ModelSpecError(f"{self.path}: the two inputs have different layouts")
        self.layout = layouts.pop()
        if left.type not in _INPUT_DTYPES or right.type != left.type:
            raise ModelSpecError(f"{self.path}: inputs must both be float or float16, got {left.type} and {right.type}")
        self.dtype = _INPUT_DTYPES[left.type]
        self.left_name, self.right_name = left.name, right.name
        names = [t.name for t in outputs]
        if self.spec.output is not None and self.spec.output not in names:
            raise ModelSpecError(f"{self.path}: spec.output {self.spec.output!r} is not an output; outputs: {names}")
        self.output_name = self.spec.output or names[0]
        h_axis, w_axis = (2, 3) if self.layout == "nchw" else (1, 2)
        width, height = _static(left.shape[w_axis]), _static(left.shape[h_axis])
        self.fixed_size = None if width is None or height is None else (width, height)
        if self.fixed_size and max(self.fixed_size) > MAX_INFERENCE_SIDE:
            raise ModelSpecError(
                f"{self.path}: the graph's input is fixed at {width}x{height}, above {MAX_INFERENCE_SIDE} px a side"
            )
        if self.fixed_size and self.spec.size and self.spec.size != self.fixed_size:
            raise ModelSpecError(
                f"{self.path}: the graph's input is fixed at {width}x{height} but spec.size is "
                f"{self.spec.size[0]}x{self.spec.size[1]}"
            )
        self.providers = resolve_providers(providers, ort.get_available_providers(), self.fixed_size is not None)
        self.threads = threads
        self._session: ort.InferenceSession | None = None

    @property
    def session(self) -> ort.InferenceSession:
        if self._session is None:
            self._session = create_session(self.path, self.providers, self.threads)
        return self._session

    def inference_size(self, default: tuple[int, int]) -> tuple[int, int]:
        """(W, H) the network runs at: the graph's fixed size, else spec.size, else ``default``."""
        return self.fixed_size or self.spec.size or default

    def _tensor(self, image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA if size[0] < image.shape[1] else cv2.INTER_LINEAR)
        scale, offset = normalisation_coefficients(self.spec.normalisation)
        batch = (resized.astype(np.float32) * scale + offset)[None]
        if self.layout == "nchw":
            batch = batch.transpose(0, 3, 1, 2)
        return np.ascontiguousarray(batch, dtype=self.dtype)

    def predict(self, left: np.ndarray, right: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Disparity of the left view, (H, W) float32 pixels at the images' resolution.

        left, right: (H, W, 3) uint8 RGB of one size. size: the inference size (W, H) to use when
        neither the graph nor the spec fixes one (see :meth:`inference_size`).
        """
        if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3 or left.dtype != np.uint8:
            raise ValueError(f"left and right must be (H, W, 3) uint8 of one size, got {left.shape} and {right.shape}")
        canvas = self.inference_size(size)
        feed = {self.left_name: self._tensor(left, canvas), self.right_name: self._tensor(right, canvas)}
        try:
            output = self.session.run([self.output_name], feed)[0]
        except Exception as error:  # onnxruntime raises its own Fail/InvalidArgument types
            raise ValueError(f"{self.path} failed on a {canvas[0]}x{canvas[1]} input: {error}") from error
        disparity = split_maps(output, 1)[0].astype(np.float32)
        return resize_disparity(disparity, (left.shape[1], left.shape[0]))
