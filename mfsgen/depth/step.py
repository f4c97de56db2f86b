"""The depth step: one depth source per run (an ONNX network, the built-in model, files, or the
cache a depth pass filled).

Every source implements :class:`DepthSource`: it fills each sample's ``depth`` and says what the
map is (``depth_kind``): relative inverse depth, or pixel disparity that synthesis uses as is. The
source, not a synthesis setting, decides that, so a model whose spec says ``output_kind:
disparity`` is never rescaled by a random scale.
"""

from __future__ import annotations

import json
import logging
import warnings
from collections.abc import Sequence

from mfsgen.common.settings import to_dict
from mfsgen.common.steps import InputRecord, Sample, Service, ServiceSetup, StartUpError, Step, StepResources
from mfsgen.depth import builtin, zoo
from mfsgen.depth.depth_pass import depth_service
from mfsgen.depth.kinds import DepthKind
from mfsgen.depth.onnx_model import DepthModel, load_depth_model
from mfsgen.depth.precomputed import first_file_problem, one_file_problem
from mfsgen.depth.settings import PRECOMPUTED, DepthSettings
from mfsgen.depth.sources import DepthSource, FileSource, NetworkSource, shared_files
from mfsgen.onnx.tensors import ModelSpecError

log = logging.getLogger("mfsgen")


def network(settings: DepthSettings, resources: StepResources) -> DepthModel:
    """The depth network of ``settings``, loaded once per process (binding the spec to the graph
    and verifying a zoo model's SHA-256). Raises ModelSpecError / FileNotFoundError."""

    def load() -> DepthModel:
        with warnings.catch_warnings():
            # the runner has warned about the built-in model once for the whole run
            warnings.simplefilter("ignore", builtin.BuiltinModelWarning)
            return load_depth_model(
                settings, threads=resources.threads, cache_dir=resources.cache_dirs["depth"], store=resources.storage
            )

    key = ("depth", json.dumps(to_dict(settings), sort_keys=True), resources.threads, resources.cache_dirs["depth"])
    return resources.shared(key, load)


def depth_kind(settings: DepthSettings, resources: StepResources) -> DepthKind:
    """What the depth of ``settings`` is for every sample, known before any image: the kind of
    its precomputed files, else of its network's output (loaded once per process, `network`):
    ``metric_depth``, ``disparity`` or relative ``inverse_depth``. Raises ModelSpecError /
    FileNotFoundError as `network`."""
    if settings.precomputed is not None:
        return settings.precomputed.kind
    return network(settings, resources).kind


class DepthStep(Step):
    """Depth for a batch of prepared images, from the run's one depth source: the network or files
    of its settings, or the source the runner provides (a depth pass's cache)."""

    name = "depth"
    Settings = DepthSettings
    needs = ("image",)
    gives = ("depth", "depth_kind", "depth_info")
    gives_with = {"depth_confidence": "flip_consistency: true"}

    def __init__(self, source: DepthSource) -> None:
        self.source = source

    @classmethod
    def requirements(cls, settings: DepthSettings) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return cls.needs, cls.gives + tuple(cls.gives_with if settings.flip_consistency else ())

    @classmethod
    def batch_size(cls, settings: DepthSettings) -> int:
        return settings.batch_size

    @classmethod
    def problems(cls, settings: DepthSettings) -> list[str]:
        """``depth.model`` is the built-in model, precomputed maps, a pulled zoo model (in
        ``$MFSGEN_CACHE``) or an existing file."""
        if settings.model in (builtin.BUILTIN, PRECOMPUTED):
            return []
        return zoo.model_problems(settings.model, "depth", "depth.model")

    @classmethod
    def caches(cls, settings: DepthSettings) -> dict[str, str | None]:
        return {"depth": settings.cache_dir}

    @classmethod
    def start_up(cls, settings: DepthSettings, resources: StepResources) -> None:
        """The network, loaded in the run's process: binding the spec to its graph and verifying a
        zoo model's SHA-256 fail here, not once per worker. Precomputed files: a pattern that gives
        none of the first inputs listed a file (`validate` hands them over), or all of them one file,
        or whose first file does not read, fails here."""
        if settings.precomputed is not None:
            cls.check_inputs(settings, resources.inputs)  # `validate` hands them over; a run lists them after
            return
        if settings.model == builtin.BUILTIN:
            log.warning(builtin.WARNING)
        try:
            network(settings, resources)
        except (ModelSpecError, FileNotFoundError) as error:
            raise StartUpError(f"depth: {error}") from error

    @classmethod
    def check_inputs(cls, settings: DepthSettings, inputs: Sequence[InputRecord]) -> None:
        """A precomputed pattern that gives the first inputs listed no file, or all of them one, or
        whose first file does not read: each would fail every image, found only after its shard."""
        if settings.precomputed is None:
            return
        pattern = settings.precomputed.pattern
        problem = one_file_problem(pattern, inputs) or first_file_problem(pattern, inputs)
        if problem is not None:
            raise StartUpError(f"depth.precomputed.pattern: {problem}")

    @classmethod
    def service(cls, settings: DepthSettings, resources: StepResources, setup: ServiceSetup) -> Service:
        """The depth pass (``executor.depth``; docs/depth.md, "Depth at scale"), or inline."""
        model = None if settings.precomputed is not None else network(settings, resources)
        return depth_service(model, resources.cache_dirs[cls.name] if settings.cache else None, resources, setup)

    @classmethod
    def build(cls, settings: DepthSettings, resources: StepResources) -> DepthStep:
        if cls.name in resources.provided:
            return cls(resources.provided[cls.name])
        if settings.precomputed is not None:
            files = settings.precomputed
            sharing = resources.shared(("depth.sharing", files.pattern), lambda: shared_files(files.pattern, resources.inputs))
            return cls(FileSource(files, resources.inputs, sharing))
        return cls(NetworkSource(network(settings, resources)))

    def __call__(self, samples: Sequence[Sample]) -> None:
        self.source.predict(samples)
