"""The export formats ``mfsgen export --format`` offers: one entry per format class (its ``name``
is the key). A format of one's own is named by import path (``my_package.layouts:MyFormat``),
so it needs no change here (docs/ARCHITECTURE.md, "What a change touches")."""

from __future__ import annotations

from mfsgen.common.imports import ImportPathError, by_name, import_named, subclass_of
from mfsgen.common.settings import did_you_mean
from mfsgen.loaders.exports.base import ExportError, ExportFormat
from mfsgen.loaders.exports.crestereo import CREStereo
from mfsgen.loaders.exports.foundationstereo import FoundationStereo
from mfsgen.loaders.exports.kitti import Kitti
from mfsgen.loaders.exports.middlebury import MiddEval3, Middlebury2014
from mfsgen.loaders.exports.sceneflow import SceneFlow
from mfsgen.loaders.exports.sttr import STTR
from mfsgen.loaders.exports.triplet import Triplet

FORMATS: dict[str, type[ExportFormat]] = by_name(
    SceneFlow, Kitti, MiddEval3, Middlebury2014, CREStereo, Triplet, FoundationStereo, STTR
)


def export_format(name: str | ExportFormat) -> ExportFormat:
    """The format `name` names: a registered name, or ``module:Class`` (an `ExportFormat`
    subclass); an instance is returned as it is."""
    if isinstance(name, ExportFormat):
        return name
    if name in FORMATS:
        return FORMATS[name]()
    if ":" not in name:
        raise ExportError(
            f"unknown export format {name!r}; formats: {', '.join(FORMATS)}, or module:Class for one of your own"
            f"{did_you_mean(name, FORMATS)}"
        )
    try:
        expected = "a subclass of mfsgen.loaders.exports.base.ExportFormat"
        return import_named(name, "export format", subclass_of(ExportFormat), expected)()
    except ImportPathError as error:
        raise ExportError(str(error)) from error


def format_identity(layout: ExportFormat) -> str:
    """What an export record names its format by, so that a resume finds the same one: a built-in
    format's ``name``; a format of one's own's ``module:Class``, since its ``name`` is the class's
    own choice (one named ``kitti`` resumed a KITTI export's DEST, mixing the two layouts)."""
    kind = type(layout)
    return layout.name if FORMATS.get(layout.name) is kind else f"{kind.__module__}:{kind.__qualname__}"
