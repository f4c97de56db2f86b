"""The steps a pipeline file can name: one entry per step class (its ``name`` is the key).

A pipeline may also name a step by import path (``my_package.filters:BrightnessStep``), so a
step of the user's own needs no change here (docs/ARCHITECTURE.md, "Adding a step"). Importing a
module runs its code, so such a step is imported only when the user opts in to its module
(`ImportPermission`): a pipeline file, or an output folder's ``manifest.resolved.yaml``, names
code but never allows it.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from mfsgen.common.imports import ImportPathError, by_name, import_named, subclass_of
from mfsgen.common.settings import did_you_mean
from mfsgen.common.steps import Step
from mfsgen.depth.step import DepthStep
from mfsgen.images.step import ImagesStep
from mfsgen.shards.step import EncodeStep
from mfsgen.synthesis.step import SynthesisStep

STEPS: dict[str, type[Step]] = by_name(ImagesStep, DepthStep, SynthesisStep, EncodeStep)

# The environment's opt-in: module names, comma-separated (MFSGEN_ALLOW_IMPORT=my_filters,lab.steps).
ALLOW_IMPORT_ENV = "MFSGEN_ALLOW_IMPORT"
# A module's dotted name (no relative imports); ``module:Class`` names a step of the user's own.
MODULE_PATTERN = r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*"
_IMPORT_PATH = re.compile(rf"(?P<module>{MODULE_PATTERN}):(?P<name>[A-Za-z_]\w*)")


class UnknownStep(ValueError):
    """A step name that is neither registered nor an importable ``module:Class``."""


class ImportNotAllowed(UnknownStep):
    """A ``module:Class`` step whose module the user has not allowed to be imported."""


@dataclass(frozen=True)
class ImportPermission:
    """The modules whose code named by import path may be imported (``module:Class`` steps, a
    synthesis method, an executor backend); a package allows its submodules.

    Only the user grants it: their manifest's ``allow_import``, ``--allow-import MODULE``, or
    `ALLOW_IMPORT_ENV`.
    """

    modules: frozenset[str] = frozenset()

    @classmethod
    def of(cls, modules: Iterable[str], *, environment: bool = True) -> ImportPermission:
        """The modules given, and (``environment``) those of `ALLOW_IMPORT_ENV`."""
        named = set(modules)
        if environment:
            named |= {m.strip() for m in os.environ.get(ALLOW_IMPORT_ENV, "").split(",") if m.strip()}
        return cls(frozenset(named))

    def allows(self, module: str) -> bool:
        parts = module.split(".")
        return any(".".join(parts[:n]) in self.modules for n in range(1, len(parts) + 1))


NO_IMPORTS = ImportPermission()


def import_path(name: str) -> tuple[str, str]:
    """(module, attribute) of a ``module:Class`` entry; UnknownStep for a name that is neither a
    registered step nor a well-formed import path."""
    match = _IMPORT_PATH.fullmatch(name)
    if match is None:
        if ":" in name:
            raise UnknownStep(
                f"{name!r} is not a well-formed import path: write package.module:NAME "
                "(dotted names, no leading dots, a name after the colon)"
            )
        known = ", ".join(STEPS)
        raise UnknownStep(f"{name!r} is not a step ({known}, or module:Class for a step of your own){did_you_mean(name, STEPS)}")
    return match["module"], match["name"]


def check_allowed(name: str, permission: ImportPermission, what: str) -> tuple[str, str]:
    """(module, attribute) of import path ``name`` when ``permission`` allows its module, else
    ImportNotAllowed naming ``what`` (``step 'my_filters:Brightness'``) and the three ways to allow it."""
    module_name, attribute = import_path(name)
    if not permission.allows(module_name):
        raise ImportNotAllowed(
            f"{what} is code from module {module_name!r}, which mfsgen imports only when you allow it: "
            f"add `allow_import: [{module_name}]` to your manifest, pass --allow-import {module_name}, "
            f"or set {ALLOW_IMPORT_ENV}={module_name}"
        )
    return module_name, attribute


def check_code_settings(step: type[Step], values: Mapping[str, Any], permission: ImportPermission) -> None:
    """ImportNotAllowed (or UnknownStep for a malformed path) when a setting of ``step`` that may
    name code (`Step.code_settings`) names a module ``permission`` does not allow."""
    for key in step.code_settings:
        value = values.get(key)
        if isinstance(value, str) and ":" in value:
            check_allowed(value, permission, f"{step.name}.{key} {value!r}")


def step_class(name: str, permission: ImportPermission = NO_IMPORTS) -> type[Step]:
    """The step class a pipeline entry names: a registered name, or ``module:Class`` when
    ``permission`` allows its module (else ImportNotAllowed, and nothing is imported)."""
    if name in STEPS:
        return STEPS[name]
    check_allowed(name, permission, f"step {name!r}")
    try:
        found: type[Step] = import_named(name, "step", subclass_of(Step), "a subclass of mfsgen.common.steps.Step")
    except ImportPathError as error:
        raise UnknownStep(str(error)) from error
    return found
