"""Synthesis methods: the paper's (``mfs``) and the generators it compares against.

A method turns one left image and its depth into a sample (:class:`~mfsgen.synthesis.result.SynthesisResult`).
It is a name, a frozen settings dataclass whose ``method`` field is that name, and a call::

    method(image, depth, depth_kind, others, seed, settings) -> SynthesisResult

image: (H, W, 3) uint8 RGB. depth: (H, W) float32 of kind ``depth_kind`` (``inverse_depth``,
``metric_depth`` in metres, or ``disparity`` in pixels, used as is). A method may also take the
keywords ``focal_px`` and ``exif_focal_px``: the focal lengths (image pixels) the depth source and
the image's EXIF gave, or None (then its ``Method`` says ``takes_focal=True``). others: draws
other images of the collection (for hole fill, pasted regions). seed: the sample's seed; a method
derives every random draw from it, so a sample is a function of (image, depth, others, seed,
settings) alone. ``mfs`` with ``fill: inpaint_model`` also takes ``inpainter=``, the network that
fills its holes.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mfsgen.common.failures import SampleError
from mfsgen.common.imports import ImportPathError, import_named
from mfsgen.common.settings import did_you_mean, to_dict
from mfsgen.synthesis.affine import AffineSettings, run_affine
from mfsgen.synthesis.disparity import DEFAULT_RANGES
from mfsgen.synthesis.inpaint_model import Inpainter
from mfsgen.synthesis.mfs import SynthesisSettings, synthesize
from mfsgen.synthesis.pasted_shapes import PastedShapesSettings, run_pasted_shapes
from mfsgen.synthesis.result import SynthesisResult
from mfsgen.synthesis.shared import OtherImages, background_rng
from mfsgen.synthesis.superpixels import SuperpixelSettings, run_superpixels
from mfsgen.synthesis.svsm import SvsmSettings, run_svsm
from mfsgen.synthesis.views import DEFAULT_VIEWS


@dataclass(frozen=True)
class Method:
    """name: as in pipelines (``synthesis: {method: NAME}``, ``module:ATTRIBUTE`` for a method of
    the user's own, `get_method`); settings: its frozen dataclass (its ``method`` field the name);
    run: the call above; requires: modules it imports lazily, from the pip extra ``extra``
    (a pipeline using it fails at start-up, naming the extra, when one is missing)."""

    name: str
    settings: type
    run: Callable[..., SynthesisResult]
    requires: tuple[str, ...] = ()
    extra: str | None = None
    takes_focal: bool = False  # run also takes ``focal_px=`` and ``exif_focal_px=`` (each a focal length or None)
    uses_depth: bool = True  # False: the method ignores depth, and its pipelines have no depth step
    # Why the method cannot make many views (synthesis.views), or None: it can, since its right
    # view is a forward warp of the unchanged source by a disparity of it (mfsgen.synthesis.views).
    one_view: str | None = None


def run_mfs(
    image: np.ndarray,
    depth: np.ndarray,
    depth_kind: str,
    others: OtherImages,
    seed: int,
    settings: SynthesisSettings,
    focal_px: float | None = None,
    exif_focal_px: float | None = None,
    inpainter: Inpainter | None = None,
) -> SynthesisResult:
    """The paper's method (paper §3): scale (or d = f B / Z for rule "metric"), sharpen, forward
    warp, background fill. focal_px, exif_focal_px: the depth model's and the EXIF's focal
    length, image pixels, where there is one. inpainter: the network of ``fill: inpaint_model``."""
    background, source = None, None
    if settings.fill == "background":
        background, source = others.draw(background_rng(seed))
    result = synthesize(
        image,
        depth,
        background,
        rng=np.random.default_rng(seed),
        depth_kind=depth_kind,
        focal_px=focal_px,
        exif_focal_px=exif_focal_px,
        config=settings,
        inpainter=inpainter,
    )
    result.background = source
    return result


_AFFINE_ONE_VIEW = "its right view is an affine transform of a crop, and its left view that crop: no disparity of the source view"
_PASTED_ONE_VIEW = "its views show pasted regions over hidden layers that exist only in its own two views"
_SVSM_ONE_VIEW = (
    "its right view is the selection module's average of shifted planes, with no z-test, so no view of it has a "
    "disparity of its own to pair with the others"
)

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("mfs", SynthesisSettings, run_mfs, takes_focal=True),
        Method("affine", AffineSettings, run_affine, uses_depth=False, one_view=_AFFINE_ONE_VIEW),
        Method("pasted_shapes", PastedShapesSettings, run_pasted_shapes, uses_depth=False, one_view=_PASTED_ONE_VIEW),
        Method("superpixels", SuperpixelSettings, run_superpixels, requires=("skimage",), extra="baselines", uses_depth=False),
        Method("svsm", SvsmSettings, run_svsm, one_view=_SVSM_ONE_VIEW),
    )
}


def get_method(name: str, *, load: bool = True) -> Method:
    """The method ``name``: one of `METHODS`, or ``module:ATTRIBUTE`` naming a `Method` of the
    user's own (whose ``name`` is that text, so that its samples record where it lives).

    load: import the module (a pipeline the user runs names it); without, only an attribute a module
    already imported holds is used (online loading: an output folder that names a module never
    imports it, nor makes a module's ``__getattr__`` import one).
    SampleError ``synthesis.unknown_method`` otherwise."""
    if not isinstance(name, str):  # a list or mapping is no key of METHODS: a TypeError otherwise
        raise SampleError("synthesis.unknown_method", f"expected a method name (a string), got {name!r}")
    if name in METHODS:
        return METHODS[name]
    module_name, colon, attribute = name.partition(":")
    if not colon:
        raise SampleError(
            "synthesis.unknown_method",
            f"unknown synthesis method {name!r}; known: {sorted(METHODS)}, or module:METHOD{did_you_mean(name, METHODS)}",
        )
    expected = f"a mfsgen.synthesis.methods.Method named {name!r}"
    if not load:
        module = sys.modules.get(module_name)
        if module is None:
            raise SampleError(
                "synthesis.unknown_method",
                f"synthesis method {name!r}: import {module_name} first (mfsgen imports no code an output names)",
            )
        # the module's own namespace, not getattr: a module's __getattr__ may import (scipy's submodules)
        found = vars(module).get(attribute)
        if not (isinstance(found, Method) and found.name == name):
            raise SampleError("synthesis.unknown_method", f"synthesis method {name!r} is not {expected}")
        return found
    try:
        method: Method = import_named(
            name, "synthesis method", lambda found: isinstance(found, Method) and found.name == name, expected
        )
    except ImportPathError as error:
        raise SampleError("synthesis.unknown_method", str(error)) from error
    return method


def recorded_settings(settings: Any) -> dict[str, Any]:
    """A method's settings as a sample's provenance records them: plain JSON values with every
    default resolved, so that no value is null and every run's ``settings`` has one type.
    ``max_disparity: None`` (the rule's default range) becomes that range; the range is floats.
    ``views`` is recorded only when there are several: a one-view sample's provenance is what it
    was before views existed."""
    values = to_dict(settings)
    if tuple(values.get("views", ())) == DEFAULT_VIEWS:
        del values["views"]
    if "max_disparity" in values:
        bounds = values["max_disparity"]
        values["max_disparity"] = [float(v) for v in (DEFAULT_RANGES[values["rule"]] if bounds is None else bounds)]
    return values
