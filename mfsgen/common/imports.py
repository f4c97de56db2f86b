"""Code named by an import path, ``package.module:NAME``: a step, a synthesis method, an executor
backend or an export format of the user's own. Importing runs the module's code, so the callers
import only what the user opted in to (`mfsgen.runner.registry.ImportPermission`) or named on
their own command line; this module only imports and checks what it found.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any, ClassVar, Protocol, TypeVar


class _Named(Protocol):
    name: ClassVar[str]


N = TypeVar("N", bound=_Named)


def by_name(*members: type[N]) -> dict[str, type[N]]:
    """A registry of built-in classes: each under its ``name``, in the order given."""
    registry = {member.name: member for member in members}
    if len(registry) != len(members):
        raise ValueError(f"two registered classes share a name: {[member.name for member in members]}")
    return registry


class ImportPathError(ValueError):
    """An import path whose module or attribute cannot be imported, or names the wrong kind of thing."""


def import_named(path: str, what: str, accepts: Callable[[Any], bool], expected: str) -> Any:
    """The attribute ``path`` (``module:NAME``) names, imported now. ImportPathError
    "``what`` 'path' cannot be imported: ..." or "``what`` 'path' is not ``expected``" when
    ``accepts(found)`` is false. what: what the path is for the message (``"executor.backend"``)."""
    module_name, _, attribute = path.partition(":")
    try:
        found = getattr(importlib.import_module(module_name), attribute)
    except Exception as error:  # the user's module may fail to import in any way (SyntaxError...)
        raise ImportPathError(f"{what} {path!r} cannot be imported: {error}") from error
    if not accepts(found):
        raise ImportPathError(f"{what} {path!r} is not {expected}")
    return found


def subclass_of(base: type) -> Callable[[Any], bool]:
    """An ``accepts`` for `import_named`: a class derived from ``base``."""
    return lambda found: isinstance(found, type) and issubclass(found, base)


def import_modules(modules: tuple[str, ...] | list[str]) -> None:
    """Import the user's ``modules``, named on their command line (``mfsgen --import``), so that
    what they register (members, steps, formats) every command of the process knows; ImportPathError
    "--import 'm' cannot be imported: ..." for one that fails."""
    for module in modules:
        try:
            importlib.import_module(module)
        except Exception as error:  # the user's module may fail to import in any way (SyntaxError...)
            raise ImportPathError(f"--import {module!r} cannot be imported: {type(error).__name__}: {error}") from error
