"""A network bound to its spec: the graph tensors each role names, and the session it runs on."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, Literal, Protocol, TypeVar

import numpy as np
import onnxruntime as ort

from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.onnx.runtime import ACCELERATOR_PROVIDERS, create_session, run_session

Mode = Literal["inline", "pass"]


@dataclass(frozen=True)
class TensorRoles:
    """Which graph tensor plays which role, as a spec bound to its graph declares them.

    inputs / outputs: role -> tensor name (depth: ``image`` -> ``depth``, ``focal``, ``mask``,
    ``scale``; inpainting: ``image``, ``mask`` -> ``fill``; stereo: ``left``, ``right`` ->
    ``disparity``). constants: other inputs fed the same array on every call (MoGe-2's ``num_tokens``).
    """

    inputs: Mapping[str, str]
    outputs: Mapping[str, str]
    constants: Mapping[str, np.ndarray] = field(default_factory=dict, compare=False)


class Bound(Protocol):
    """What the layer needs of a bound spec: the roles of its graph's tensors."""

    @property
    def roles(self) -> TensorRoles: ...


BoundT = TypeVar("BoundT", bound=Bound)


class Served(Protocol):
    """A network's session elsewhere (``mfsgen.runner.executors.ray.ServedNetwork``): one inference
    call by role, as :meth:`OnnxNetwork.run` makes it, on ``providers``."""

    @property
    def providers(self) -> Sequence[str]: ...

    def run(self, feeds: Mapping[str, np.ndarray], outputs: Sequence[str]) -> list[np.ndarray]: ...


@dataclass
class OnnxNetwork(Generic[BoundT]):
    """A network bound to its spec (``bound``), with the ONNX Runtime session it runs on: the
    depth, inpainting and stereo models. The session is dropped when pickled and opened again on
    first use, so a network can be sent to worker processes.

    cache_dir: where results are kept by content key (local path or URL, read and written with
    ``storage``, the run's storage options); None: no cache.
    """

    name: str
    path: Path
    sha256: str
    bound: BoundT
    provider_order: list[str]
    threads: int | None = None
    batch_size: int = 1
    cache_dir: str | None = None
    storage: Storage = DEFAULT
    # Where the session lives when not here (Ray actors: ``served.run(feeds, outputs)`` is this
    # network's run); None: in this process.
    served: Served | None = field(default=None, repr=False, compare=False)
    _session: ort.InferenceSession | None = field(default=None, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_session": None}

    @property
    def session(self) -> ort.InferenceSession:
        if self._session is None:
            self._session = create_session(self.path, self.provider_order, self.threads)
        return self._session

    @property
    def providers(self) -> list[str]:
        """The providers the session actually runs on."""
        return list(self.session.get_providers() if self.served is None else self.served.providers)

    def run(self, feeds: Mapping[str, np.ndarray], outputs: Sequence[str]) -> list[np.ndarray]:
        """One inference call: ``feeds`` by input role (the constants are added), the ``outputs``
        roles read back, in that order (I/O binding on CUDA: :func:`mfsgen.onnx.runtime.run_session`)."""
        if self.served is not None:
            return self.served.run(feeds, outputs)
        roles = self.bound.roles
        named = {roles.inputs[role]: value for role, value in feeds.items()}
        names = [roles.outputs[role] for role in outputs]
        return run_session(self.session, names, {**named, **roles.constants}, self.provider_order)


def resolve_mode(setting: str, providers: Sequence[str]) -> Mode:
    """``executor.depth`` / ``executor.inpaint`` for a network whose session runs on ``providers``
    (:attr:`OnnxNetwork.providers`): ``auto`` serves it from one pass in the run's process when the
    first is an accelerator (a device other than the CPU), else runs it inline in each worker."""
    if setting == "auto":
        return "pass" if providers[0] in ACCELERATOR_PROVIDERS else "inline"
    if setting not in ("inline", "pass"):
        raise ValueError(f"mode must be auto, inline or pass, got {setting!r}")
    return "pass" if setting == "pass" else "inline"
