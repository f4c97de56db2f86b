"""Many views of one sample (synthesis.views): geometry of every pair, consistency, settings."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mfsgen.synthesis.methods import METHODS
from mfsgen.synthesis.mfs import SynthesisSettings, synthesize
from mfsgen.synthesis.result import SynthesisResult
from mfsgen.synthesis.step import SynthesisStep
from mfsgen.synthesis.views import check_views
from mfsgen.synthesis.warp import warp_with_zbuffer
from tests.helpers.shards import inverse_depth, texture

VIEWS = (-1.0, 0.5, 1.0, 2.0)
SIZE = (160, 96)


@pytest.fixture(scope="module")
def sample() -> tuple[np.ndarray, SynthesisResult]:
    rng = np.random.default_rng(3)
    image = texture(rng, SIZE)
    result = synthesize(image, inverse_depth(rng, SIZE), texture(rng, SIZE), rng=5, views=VIEWS, max_disparity=[10.0, 14.0])
    return image, result


def all_views(image: np.ndarray, result: SynthesisResult) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    """(baseline, image, covered, own disparity at the unit baseline) of every view, the source's too."""
    views = [(0.0, image, np.ones(image.shape[:2], bool), result.disparity)]
    assert result.right_disparity is not None
    views.append((1.0, result.right, result.covered, result.right_disparity))
    views += [(v.baseline, v.image, v.covered, v.disparity) for v in result.views]
    return sorted(views, key=lambda view: view[0])


def sample_row(values: np.ndarray, x: np.ndarray) -> np.ndarray:
    """values (H, W[, C]) linearly interpolated at columns x (H, W) of each row."""
    height, width = x.shape
    x0 = np.clip(np.floor(x).astype(int), 0, width - 2)
    w = (x - x0)[..., None] if values.ndim == 3 else x - x0
    rows = np.arange(height)[:, None]
    return values[rows, x0] * (1 - w) + values[rows, x0 + 1] * w


@pytest.mark.parametrize("pair", list(itertools.permutations(range(5), 2)))
def test_every_pair_of_views_is_related_by_the_stored_disparity(sample, pair):
    """view_j[y, x - (b_j - b_i) d_i(x)] = view_i[y, x] where both see one surface, d_i the stored
    disparity of view i, and view j's stored disparity there is d_i: the same point."""
    image, result = sample
    views = all_views(image, result)
    (b_i, view_i, covered_i, d_i), (b_j, view_j, covered_j, d_j) = views[pair[0]], views[pair[1]]
    width = image.shape[1]
    x = np.arange(width, dtype=np.float64)[None, :] - (b_j - b_i) * d_i.astype(np.float64)
    inside = (x >= 0) & (x <= width - 1)
    xs = np.clip(x, 0, width - 1)
    both = covered_i & inside & (sample_row(covered_j.astype(float), xs) == 1)
    same = both & (np.abs(sample_row(d_j.astype(np.float64), xs) - d_i) < 0.25)  # not hidden in view j
    assert same.sum() > 0.5 * covered_i.sum()  # most of what view i sees, view j sees too
    colour = np.abs(sample_row(view_j.astype(np.float64), xs) - view_i)[same]
    assert np.median(colour) <= 1.5 and np.quantile(colour, 0.95) <= 12  # the warp's resampling of a smooth texture


def test_stored_disparities_are_the_source_disparity_carried_by_each_baseline(sample):
    """View b's own disparity at x - b d(x) is d(x) wherever the source pixel is the one seen there."""
    image, result = sample
    d = result.disparity.astype(np.float64)
    for baseline, _, covered, own in all_views(image, result)[1:]:
        if baseline == 0.0:
            continue
        target = np.rint(np.arange(d.shape[1])[None, :] - baseline * d).astype(int)
        inside = (target >= 0) & (target < d.shape[1])
        rows = np.broadcast_to(np.arange(d.shape[0])[:, None], d.shape)
        seen = np.zeros(d.shape, bool)
        carried = np.zeros(d.shape)
        seen[inside] = covered[rows[inside], target[inside]]
        carried[inside] = own[rows[inside], target[inside]]
        visible = seen & (np.abs(carried - d) < 0.5)
        assert visible.mean() > 0.7
        assert np.median(np.abs(carried - d)[visible]) < 0.05
        assert own[covered].min() > 0 and (own[~covered] == 0).all()


def test_a_left_view_keeps_the_nearer_surface():
    """A nearer square in front of a plane: in the view to the left it still hides the plane."""
    image = np.zeros((8, 40, 3), np.uint8)
    image[:, 15:20] = 200
    disparity = np.full((8, 40), 2.0, np.float32)
    disparity[:, 15:20] = 8.0
    warp = warp_with_zbuffer(image, disparity, baseline=-1.0)
    assert (warp.right[:, 23:28] == 200).all()  # the square moved right by 8 px, over the plane
    assert (warp.right_disparity[:, 23:28] == 8.0).all()
    mirrored = warp_with_zbuffer(image[:, ::-1], disparity[:, ::-1])
    assert (mirrored.right[:, ::-1] == warp.right).all()
    with pytest.raises(ValueError, match="non-zero"):
        warp_with_zbuffer(image, disparity, baseline=0.0)


def test_the_right_view_is_the_one_view_sample(sample):
    """views: [1.0] and the right view of a many-view sample are the same bytes."""
    image, result = sample
    rng = np.random.default_rng(3)
    texture(rng, SIZE)
    one = synthesize(image, inverse_depth(rng, SIZE), texture(rng, SIZE), rng=5, max_disparity=[10.0, 14.0])
    assert one.views == ()
    assert (one.right == result.right).all() and (one.disparity == result.disparity).all()
    assert [v.baseline for v in result.views] == [-1.0, 0.5, 2.0]
    direct = warp_with_zbuffer(image, result.disparity * np.float32(0.5), discontinuity=1.0)  # the scaled map's warp
    assert (direct.covered == result.views[1].covered).all()
    assert (direct.right == warp_with_zbuffer(image, result.disparity, baseline=0.5).right).all()


@pytest.mark.parametrize("fill", ["black", "inpaint", "background"])
def test_every_fill_fills_every_view(fill):
    rng = np.random.default_rng(1)
    image, depth = texture(rng, SIZE), inverse_depth(rng, SIZE)
    result = synthesize(image, depth, texture(rng, SIZE), rng=2, views=(-1.0, 1.0), fill=fill, max_disparity=[10.0, 14.0])
    (left,) = result.views
    holes = ~left.covered
    assert holes.any()
    assert (left.image[holes] == 0).all() == (fill == "black")
    assert left.filled_fraction == (0.0 if fill == "black" else pytest.approx(left.hole_fraction))


@pytest.mark.parametrize(
    ("views", "problem"),
    [
        ([0.5], "lacks 1.0"),
        ([1.0, 0.0], "source image itself"),
        ([1.0, 2.0, 2.0], "twice"),
        ([0.5, 0.50000001, 1.0], "twice as the index stores baselines"),  # one view in the index, two in the manifest
        ([1.0, 1e-50], "source image itself"),
        ([1.0, float("nan")], "finite"),
        ([1.0, 2, 3, 4, 5, 6, 7, 8], "at most 6"),
    ],
)
def test_bad_views_are_refused(views, problem):
    with pytest.raises(ValueError, match=problem):
        check_views(views)
    with pytest.raises(ValueError, match="views"):
        SynthesisSettings.from_dict({"views": views})


@pytest.mark.parametrize("method", [m for m in METHODS if METHODS[m].one_view is not None])
def test_methods_without_a_disparity_of_the_source_refuse_views(method):
    with pytest.raises(ValueError, match=f"views: method '{method}' makes one view only"):
        SynthesisStep.settings_type({"method": method, "views": [1.0, 2.0]})


def test_the_model_fill_fills_every_views_holes_in_the_batchs_calls():
    from mfsgen.common.steps import Sample

    calls = []

    class Painter:  # stands in for the network: paints every hole pixel 77
        def fill(self, images, holes):
            calls.append(len(images))
            return [np.where(h[..., None], np.uint8(77), image) for image, h in zip(images, holes, strict=True)]

    class NoOtherImages:  # the model fill draws no other image
        def for_sample(self, index):
            return None

    settings = SynthesisSettings.from_dict(
        {"fill": "inpaint_model", "inpaint_model": "net.onnx", "views": [-1.0, 1.0, 2.0], "max_disparity": [10.0, 14.0]}
    )
    step = SynthesisStep(settings, NoOtherImages(), Painter())
    rng = np.random.default_rng(0)
    image, depth = texture(rng, SIZE), inverse_depth(rng, SIZE)
    samples = [Sample(index=i, key=f"{i}", seed=i, root="", source="x", dataset="d", image=image, depth=depth) for i in range(2)]
    step(samples)
    assert calls == [6]  # one call: two samples' right views and their four extra views
    for sample in samples:
        assert sample.failure is None and sample.result is not None
        views = [(sample.result.right, sample.result.covered)] + [(v.image, v.covered) for v in sample.result.views]
        assert all((view[~covered] == 77).all() and (~covered).any() for view, covered in views)


def test_superpixels_make_views_of_their_own_disparity():
    """A baseline whose right view is a forward warp of the source by its own map makes views too."""
    from mfsgen.synthesis.superpixels import SuperpixelSettings

    class Others:
        def draw(self, rng):
            return texture(np.random.default_rng(9), SIZE), "other.png"

    image = texture(np.random.default_rng(2), SIZE)
    settings = SuperpixelSettings(views=(-1.0, 1.0, 2.0))
    result = METHODS["superpixels"].run(image, None, "inverse_depth", Others(), 4, settings)
    assert [v.baseline for v in result.views] == [-1.0, 2.0]
    for view in result.views:
        expected = warp_with_zbuffer(image, result.disparity, discontinuity=settings.discontinuity, baseline=view.baseline)
        assert (view.covered == expected.covered).all() and (view.disparity == expected.right_disparity).all()
        assert (view.image[view.covered] == expected.right[view.covered]).all() and view.filled_fraction == view.hole_fraction
