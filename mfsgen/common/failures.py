"""Why a sample failed: a stable reason code plus free text, recorded in one place.

Steps raise :class:`SampleError` for problems they understand (``decode.truncated``,
``resize.too_small``); the pipeline turns any other exception inside a step into the code
``<step>.unexpected``. The index stores the code (``error_code``) and ``"<stage>: <detail>"``
(``error``, e.g. ``"decode: corrupt or truncated JPEG file"``: the code's first part names the
sub-stage), so failures group by code, not by one bucket per image size.
"""

from __future__ import annotations

import re
import signal
from dataclasses import dataclass
from types import FrameType

_CODE = re.compile(r"^[a-z][a-z0-9_]*(\.[a-z][a-z0-9_]*)+$")


class RunLevelError(RuntimeError):
    """Not one sample's problem: something the run's process serves to the steps is gone (the
    inpaint pass's server). :func:`mfsgen.common.steps.guarded` lets it through, so the shard
    task fails and the run stops with its message instead of failing every later sample."""


class UsageError(ValueError):
    """A command's option given wrongly (malformed, out of range, contradicting another): the
    command line exits 2 for it, as for any usage error (docs/usage.md)."""


class Terminated(KeyboardInterrupt):
    """A SIGTERM (a scheduler's preemption: SLURM's, Kubernetes'), raised where a Ctrl-C is, so
    that a run stops as it does for one; the command line then exits 143, as for the signal."""


def stop_on_sigterm() -> None:
    """Raise `Terminated` on SIGTERM in this (the main) thread: the command line's entry points."""

    def terminate(number: int, frame: FrameType | None) -> None:
        raise Terminated(f"signal {number}")

    signal.signal(signal.SIGTERM, terminate)


def caused_by_ctrl_c(error: BaseException | None, kind: type[KeyboardInterrupt] = KeyboardInterrupt) -> bool:
    """Whether ``error`` is a Ctrl-C (or a `Terminated`: ``kind`` asks for those alone) or an
    error it caused: a C extension's module (ONNX Runtime's, while it loads) turns a
    KeyboardInterrupt into an ImportError caused by it."""
    while error is not None:
        if isinstance(error, kind):
            return True
        error = error.__cause__
    return False


class SampleError(ValueError):
    """One sample cannot be made. code: ``stage.reason`` (lower case, dotted); detail: free text."""

    def __init__(self, code: str, detail: str) -> None:
        if not _CODE.match(code):
            raise ValueError(f"reason code {code!r} must look like 'stage.reason'")
        super().__init__(detail)
        self.code = code
        self.detail = detail

    def __reduce__(self) -> tuple[type[SampleError], tuple[str, str]]:
        # pickled with both arguments (the default passes only ``args``): it crosses processes
        return type(self), (self.code, self.detail)


@dataclass(frozen=True)
class Failure:
    """stage: the step that failed; code: stable reason code; detail: what exactly went wrong."""

    stage: str
    code: str
    detail: str

    @property
    def reason(self) -> str:
        """The index's ``error`` text: ``"<first part of the code>: <detail>"``."""
        return f"{self.code.split('.', 1)[0]}: {self.detail}"
