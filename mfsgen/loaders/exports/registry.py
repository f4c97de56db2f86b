"""The export formats ``mfsgen export --format`` offers: one line per format class (its ``name``
is the key). A format of one's own is named by import path (``my_package.layouts:MyFormat``),
so it needs no change here (docs/ARCHITECTURE.md, "What a change touches")."""

from __future__ import annotations

import importlib

from mfsgen.loaders.exports.base import ExportError, ExportFormat
from mfsgen.loaders.exports.crestereo import CREStereo
from mfsgen.loaders.exports.kitti import Kitti
from mfsgen.loaders.exports.middlebury import MiddEval3, Middlebury2014
from mfsgen.loaders.exports.sceneflow import SceneFlow
from mfsgen.loaders.exports.triplet import Triplet

FORMATS: dict[str, type[ExportFormat]] = {
    fmt.name: fmt
    for fmt in (
        SceneFlow,
        Kitti,
        MiddEval3,
        Middlebury2014,
        CREStereo,
        Triplet,
    )
}


def export_format(name: str | ExportFormat) -> ExportFormat:
    """The format `name` names: a registered name, or ``module:Class`` (an `ExportFormat`
    subclass); an instance is returned as it is."""
    if isinstance(name, ExportFormat):
        return name
    if name in FORMATS:
        return FORMATS[name]()
    module_name, colon, class_name = name.partition(":")
    if not colon:
        raise ExportError(f"unknown export format {name!r}; formats: {', '.join(FORMATS)}, or module:Class for one of your own")
    try:
        found = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as error:
        raise ExportError(f"export format {name!r} cannot be imported: {error}") from error
    if not (isinstance(found, type) and issubclass(found, ExportFormat)):
        raise ExportError(f"export format {name!r} is not a subclass of mfsgen.loaders.exports.base.ExportFormat")
    return found()
