"""The model fill (``synthesis.fill: inpaint_model``): specs bound the way the exporters write their
graphs, graphs that are not image + mask -> image refused, only hole pixels changed, batched,
cached, deterministic, and a model not pulled stopping a run at start-up."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mfsgen.common import storage
from mfsgen.common.settings import SettingsError
from mfsgen.depth import zoo
from mfsgen.depth.spec import ModelSpecError
from mfsgen.onnx import network
from mfsgen.onnx.runtime import create_session
from mfsgen.onnx.tensors import signature
from mfsgen.synthesis import inpaint_model as im
from mfsgen.synthesis.inpaint_spec import InpaintSpec, bind_inpaint_spec
from mfsgen.synthesis.mfs import SynthesisSettings, synthesize
from mfsgen.synthesis.warp import warp_with_zbuffer
from tests.helpers import onnx_models as om

FILL_255 = np.rint(np.array(om.INPAINT_FILL) * 255).astype(np.uint8)
LAMA_SPEC = zoo.INPAINT_ZOO["lama"].spec
MIGAN_SPEC = zoo.INPAINT_ZOO["migan"].spec


def _signature(path: Path):
    session = create_session(path, ["CPUExecutionProvider"], 1)
    return signature(session.get_inputs()), signature(session.get_outputs())


def _model(path: Path, spec: dict, **settings) -> im.InpaintModel:
    return im.load_inpaint_model(im.InpaintModelSettings(model=str(path), spec=spec, **settings), threads=1)


def _scene(seed: int = 0, size: tuple[int, int] = (96, 128)) -> tuple[np.ndarray, np.ndarray]:
    """A textured left view and inverse depth with a near square (occlusion holes beside it)."""
    rng = np.random.default_rng(seed)
    height, width = size
    image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth = np.full((height, width), 0.2, np.float32)
    depth[height // 4 : 3 * height // 4, width // 3 : 2 * width // 3] = 1.0
    return image, depth


@pytest.fixture(scope="module")
def graphs(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("inpaint")
    return {
        "lama": om.make_lama_like(folder / "lama.onnx"),
        "lama_batch1": om.make_lama_like(folder / "lama1.onnx", batch=1),
        "migan": om.make_migan_pipeline_like(folder / "migan.onnx"),
        "concatenated": om.make_concatenated_inpaint_like(folder / "migan_bare.onnx"),
        "to_map": om.make_inpaint_to_map_like(folder / "to_map.onnx"),
        "depth": om.make_midas_small_like(folder / "midas.onnx"),
        "stereo": om.make_stereo_like(folder / "stereo.onnx"),
    }


# --- zoo entries bind to their exporters' signatures ------------------------------------------------


def test_zoo_entries_are_pinned_inpainting_models() -> None:
    assert set(zoo.INPAINT_ZOO) == {"lama", "migan"}
    for entry in zoo.INPAINT_ZOO.values():
        assert entry.task == "inpaint" and entry.url.startswith("https://huggingface.co/") and "/resolve/main/" not in entry.url
        assert entry.sha256 is not None and len(entry.sha256) == 64 and not entry.non_commercial
        spec = InpaintSpec.from_dict(entry.spec)  # to_dict feeds the inpaint cache key: it comes back as written
        assert spec.to_dict() == entry.spec and InpaintSpec.from_dict(spec.to_dict()) == spec
        assert zoo.get_entry(entry.name) is entry and entry in zoo.list_models()
    assert "lama" not in zoo.ZOO  # never offered as a depth model


def test_describe_marks_inpainting_models(tmp_path: Path) -> None:
    lama = zoo.describe(zoo.INPAINT_ZOO["lama"], tmp_path)
    assert "fixed 512x512" in lama and " inpainting " in lama and " pinned " in lama and lama.endswith("Apache-2.0")
    assert "any size" in zoo.describe(zoo.INPAINT_ZOO["migan"], tmp_path)


@pytest.mark.parametrize(
    ("name", "graph", "dtypes", "max_batch"),
    [
        ("lama", "lama", (np.float32, np.float32, np.float32), None),
        ("lama", "lama_batch1", (np.float32, np.float32, np.float32), 1),
        ("migan", "migan", (np.uint8, np.uint8, np.uint8), 1),
    ],
)
def test_zoo_specs_bind_to_their_exports(name, graph, dtypes, max_batch, graphs) -> None:
    bound = bind_inpaint_spec(InpaintSpec.from_dict(zoo.INPAINT_ZOO[name].spec), *_signature(graphs[graph]))
    assert (bound.image_dtype, bound.mask_dtype, bound.output_dtype) == dtypes
    assert bound.max_batch == max_batch and bound.spec.layout == "nchw"
    assert bound.spec.output_range == "0-255"


def test_names_are_found_by_channels_when_the_spec_gives_none(graphs) -> None:
    bound = bind_inpaint_spec(
        InpaintSpec.from_dict({"normalisation": "none", "output_range": "0-255"}), *_signature(graphs["lama"])
    )
    assert (bound.spec.image, bound.spec.mask, bound.spec.output) == ("image", "mask", "output")
    assert bound.size.to_dict() == {"policy": "fixed", "size": [512, 512]}  # read from the graph


@pytest.mark.parametrize(
    ("graph", "change", "message"),
    [
        ("depth", {}, r"takes two inputs, an RGB image and its hole mask; this graph has 1: '0' \[1, 3, 256, 256\]"),
        ("concatenated", {}, "one 4-channel input .* is not supported"),
        ("stereo", {"image": None, "mask": None}, "cannot tell the image .* stereo model"),
        ("to_map", {"output": "depth", "size": {"policy": "multiple"}}, "output 'depth' .* is a one-channel map"),
        ("lama", {"normalisation": "raw255", "image": "pixels"}, "spec.image 'pixels' is not an input of the graph"),
        # a spec naming the inputs wrongly was told it was a stereo graph, or to set spec.layout
        ("lama", {"mask": "image"}, "spec.image 'image' and spec.mask 'image' leave no separate image and mask"),
        ("lama", {"image": "mask", "mask": "image"}, "image input 'mask' .* on neither axis 1 nor 3: set spec.image"),
        ("lama", {"output_range": None}, "floating point: spec.output_range must say"),
        ("lama", {"size": {"policy": "fixed", "size": [256, 256]}}, r"fixed at 512x512 \(WxH\) but spec.size"),
        ("lama", {"size": {"policy": "multiple", "multiple": 8}}, "fixed at 512x512"),
        ("migan", {"normalisation": "none"}, "uint8, which only fits normalisation 'raw255'"),
        ("migan", {"size": None}, "has a free size; spec.size must say"),
        ("migan", {"output_range": "0-1"}, "uint8, which is 0-255"),
    ],
)
def test_graphs_that_are_not_image_and_mask_to_image_are_refused(graph, change, message, graphs) -> None:
    base = MIGAN_SPEC if graph in ("migan", "to_map") else LAMA_SPEC
    spec = {k: v for k, v in {**base, **change}.items() if v is not None}
    with pytest.raises(ModelSpecError, match=message):
        bind_inpaint_spec(InpaintSpec.from_dict(spec), *_signature(graphs[graph]))


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"mask_marks": "known"}, "spec: 'normalisation' is a required property"),
        ({**LAMA_SPEC, "mask_marks": "white"}, r"spec.mask_marks: 'white' is not one of \['hole', 'known'\]"),
        ({**LAMA_SPEC, "size": {"policy": "multiple", "size": [8, 8]}}, "spec.size.size: only for policy 'fixed'"),
        ({**LAMA_SPEC, "size": {"policy": "fixed"}}, r"spec.size.policy: 'fixed' needs size: \[width, height\]"),
        ({**LAMA_SPEC, "colour": "rgb"}, r"spec: unknown key 'colour' \(allowed: image, layout"),
        ({**LAMA_SPEC, "max_batch": 0}, "spec.max_batch: 0 is less than the minimum of 1"),
    ],
)
def test_malformed_specs(spec, message) -> None:
    with pytest.raises(ModelSpecError, match=message):
        InpaintSpec.from_dict(spec)


# --- the fill ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("graph", ["lama", "migan"])
def test_the_model_changes_only_hole_pixels(graph, graphs) -> None:
    model = _model(graphs[graph], LAMA_SPEC if graph == "lama" else MIGAN_SPEC)
    image, depth = _scene()
    black = synthesize(image, depth, rng=3, fill="black")
    filled = synthesize(image, depth, rng=3, fill="inpaint_model", inpaint_model=str(graphs[graph]), inpainter=model)
    holes = ~black.covered
    assert holes.any() and (~holes).any()
    np.testing.assert_array_equal(filled.right[~holes], black.right[~holes])
    np.testing.assert_array_equal(filled.covered, black.covered)
    if graph == "migan":  # kept at its resolution: every hole pixel is the graph's fill
        assert (filled.right[holes] == FILL_255).all()
    else:  # resized to 512x512 and back: the holes' interior is the fill, within rounding
        interior = holes & np.roll(holes, 2, 1) & np.roll(holes, -2, 1) & np.roll(holes, 2, 0) & np.roll(holes, -2, 0)
        assert interior.any() and np.abs(filled.right[interior].astype(int) - FILL_255).max() <= 1


def test_mask_polarity_and_normalisation_reach_the_graph() -> None:
    image = np.arange(2 * 3 * 4 * 3, dtype=np.uint8).reshape(2, 3, 4, 3)
    holes = np.zeros((2, 3, 4), bool)
    holes[:, 1, 2] = True
    lama = im.BoundInpaintSpec(InpaintSpec.from_dict({**LAMA_SPEC, "layout": "nchw"}), np.float32, np.float32, np.float32, None)
    pixels, mask = im.make_inputs(list(image), list(holes), lama)
    assert pixels.shape == (2, 3, 3, 4) and mask.shape == (2, 1, 3, 4)
    np.testing.assert_allclose(pixels, image.transpose(0, 3, 1, 2) / 255, rtol=1e-6)
    assert mask.sum() == 2 and mask[0, 0, 1, 2] == 1.0
    migan = im.BoundInpaintSpec(InpaintSpec.from_dict({**MIGAN_SPEC, "layout": "nhwc"}), np.uint8, np.uint8, np.uint8, 1)
    pixels, mask = im.make_inputs(list(image), list(holes), migan)
    assert pixels.dtype == np.uint8 and mask.shape == (2, 3, 4, 1)
    assert mask[0, 1, 2, 0] == 0 and mask[0, 0, 0, 0] == 255  # 255 marks known pixels


def test_a_dynamic_graph_is_padded_to_its_multiple_and_cropped_back(graphs) -> None:
    model = _model(graphs["migan"], {**MIGAN_SPEC, "size": {"policy": "multiple", "multiple": 32}})
    image = np.full((50, 70, 3), 9, np.uint8)
    holes = np.zeros((50, 70), bool)
    holes[:, -3:] = True  # at the right border: padding reflects it, so it stays a hole
    assert im.canvas_size(model.bound.size, 70, 50) == (96, 64)
    (filled,) = model.fill([image], [holes])
    assert filled.shape == image.shape and (filled[holes] == FILL_255).all() and (filled[~holes] == 9).all()


def test_batched_over_the_samples_and_limited_by_the_graph(graphs, monkeypatch) -> None:
    calls = []
    real = network.run_session

    def counting(session, names, feeds, provider_order):
        calls.append(len(next(iter(feeds.values()))))
        return real(session, names, feeds, provider_order)

    monkeypatch.setattr(network, "run_session", counting)  # every network runs through the layer
    views = [_scene(seed)[0] for seed in range(5)]
    holes = [np.zeros(v.shape[:2], bool) for v in views]
    for h in holes:
        h[10:20, 30:40] = True
    holes[4][:] = False  # nothing to fill: no inference
    _model(graphs["lama"], LAMA_SPEC, batch_size=3).fill(views, holes)
    assert calls == [3, 1]
    calls.clear()
    _model(graphs["lama_batch1"], LAMA_SPEC, batch_size=3).fill(views, holes)
    assert calls == [1, 1, 1, 1]


def test_deterministic_whatever_the_threads(tmp_path) -> None:
    path = om.make_conv_inpaint_like(tmp_path / "conv.onnx")
    spec = {"normalisation": "none", "output_range": "0-1", "size": {"policy": "multiple", "multiple": 8}}
    image, depth = _scene(seed=5)
    results = []
    for threads in (1, 2, 4, 1):
        model = im.load_inpaint_model(im.InpaintModelSettings(model=str(path), spec=spec), threads=threads)
        results.append(synthesize(image, depth, rng=11, fill="inpaint_model", inpaint_model="x", inpainter=model).right)
    assert all(np.array_equal(results[0], r) for r in results[1:])
    assert len(np.unique(results[0][~synthesize(image, depth, rng=11, fill="black").covered], axis=0)) > 10  # not flat


def test_the_cache_skips_the_network(graphs, tmp_path, monkeypatch) -> None:
    settings = im.InpaintModelSettings(model=str(graphs["migan"]), spec=MIGAN_SPEC, cache=True)
    model = im.load_inpaint_model(settings, threads=1, cache_dir=tmp_path / "cache")
    image, depth = _scene(seed=2)
    warp = warp_with_zbuffer(image, depth * 20)
    (first,) = model.fill([warp.right], [~warp.covered])
    assert len(list((tmp_path / "cache").glob("*/*.png"))) == 1

    def no_network(*args):
        raise AssertionError("the cached view must be read, not inferred")

    monkeypatch.setattr(model, "infer", no_network)
    (again,) = model.fill([warp.right], [~warp.covered])
    np.testing.assert_array_equal(first, again)
    with pytest.raises(ModelSpecError, match="no cache folder"):
        im.load_inpaint_model(settings, threads=1)


def test_views_with_holes_go_to_the_network_together_when_one_is_not_cached(graphs, tmp_path, monkeypatch) -> None:
    """The network's floats depend on the batch: a call with part of its views cached infers them
    all, as without the cache, and only the uncached ones take the new fills."""
    settings = im.InpaintModelSettings(model=str(graphs["migan"]), spec=MIGAN_SPEC, cache=True)
    model = im.load_inpaint_model(settings, threads=1, cache_dir=tmp_path / "cache")
    warps = [warp_with_zbuffer(image, depth * 20) for image, depth in (_scene(seed=3), _scene(seed=4))]
    whole = im.load_inpaint_model(im.InpaintModelSettings(model=str(graphs["migan"]), spec=MIGAN_SPEC), threads=1)
    uncached = whole.fill([w.right for w in warps], [~w.covered for w in warps])
    (cached,) = model.fill([warps[0].right], [~warps[0].covered])
    batches = []
    infer = model.infer
    monkeypatch.setattr(model, "infer", lambda images, holes: batches.append(len(images)) or infer(images, holes))
    filled = model.fill([w.right for w in warps], [~w.covered for w in warps])
    assert batches == [2]
    np.testing.assert_array_equal(filled[0], cached)
    np.testing.assert_array_equal(filled[1], uncached[1])


# --- settings, start-up ---------------------------------------------------------------------------


def test_the_model_fill_needs_its_model_and_other_fills_ignore_it() -> None:
    short = SynthesisSettings.from_dict({"fill": "inpaint_model", "inpaint_model": "lama"})
    assert short.inpaint_model == im.InpaintModelSettings(model="lama")
    long = SynthesisSettings.from_dict({"fill": "inpaint_model", "inpaint_model": {"model": "lama", "batch_size": 2}})
    assert long.inpaint_model.batch_size == 2 and SynthesisSettings.from_dict(long.to_dict()) == long
    with pytest.raises(SettingsError, match="synthesis.inpaint_model: fill 'inpaint_model' needs its model"):
        SynthesisSettings.from_dict({"fill": "inpaint_model"})
    # a pipeline's model stays named when --set synthesis.fill=inpaint overrides the fill: not loaded
    assert im.model_fill(SynthesisSettings.from_dict({"fill": "black", "inpaint_model": "lama"})) is None
    assert SynthesisSettings().inpaint_model == im.InpaintModelSettings(model="")  # concrete, for provenance
    assert None not in SynthesisSettings().to_dict()["inpaint_model"].values()
    with pytest.raises(SettingsError, match="batch_size"):
        SynthesisSettings.from_dict({"fill": "inpaint_model", "inpaint_model": {"model": "lama", "batch_size": 0}})
    image, depth = _scene()
    with pytest.raises(ValueError, match="needs the loaded network"):
        synthesize(image, depth, rng=0, fill="inpaint_model", inpaint_model="lama")


def test_a_missing_or_unpulled_model_is_a_start_up_error(tmp_path, monkeypatch, graphs) -> None:
    monkeypatch.setenv("MFSGEN_CACHE", str(tmp_path / "empty-cache"))
    with pytest.raises(zoo.ModelNotPulledError, match="run `mfsgen models pull lama`"):
        im.load_inpaint_model(im.InpaintModelSettings(model="lama"))
    with pytest.raises(
        ModelSpecError, match="'midas_v21_small' is a depth network, not an inpainting model; inpainting models: lama, mi"
    ):
        im.load_inpaint_model(im.InpaintModelSettings(model="midas_v21_small"))
    with pytest.raises(ModelSpecError, match="synthesis.inpaint_model.model: file not found: .*nothing.onnx$"):
        im.load_inpaint_model(im.InpaintModelSettings(model=str(tmp_path / "nothing.onnx")))
    with pytest.raises(ModelSpecError, match="inpaint_model.spec is required for the model file"):
        im.load_inpaint_model(im.InpaintModelSettings(model=str(graphs["migan"])))


def test_a_run_stops_before_any_image_when_the_model_is_not_pulled(tmp_path, monkeypatch) -> None:
    from mfsgen.runner import manifest as manifest_module
    from mfsgen.runner.run import RunError, run
    from tests.helpers.photos import write_photos

    monkeypatch.setenv("MFSGEN_CACHE", str(tmp_path / "empty-cache"))
    write_photos(tmp_path / "photos", 1)
    raw = {
        "name": "t",
        "seed": 7,
        "inputs": [{"path": str(tmp_path / "photos")}],
        "output": {"dir": str(tmp_path / "out")},
        "synthesis": {"fill": "inpaint_model", "inpaint_model": "lama"},
    }
    with pytest.raises(RunError, match=r"synthesis.inpaint_model: .*mfsgen models pull lama"):
        run(manifest_module.validate(raw), progress=False)
    assert not (tmp_path / "out" / "shards").exists()


def test_a_run_fills_the_holes_with_the_model_and_nothing_else(tmp_path, graphs) -> None:
    from mfsgen.loaders.reader import open_dataset
    from mfsgen.runner import manifest as manifest_module
    from mfsgen.runner.run import run
    from tests.helpers.photos import write_photos

    write_photos(tmp_path / "photos", 2)
    outputs = {}
    for fill in ("black", "inpaint_model"):
        synthesis = {"fill": fill, "max_disparity": [20.0, 30.0]}
        if fill == "inpaint_model":
            synthesis["inpaint_model"] = {"model": str(graphs["migan"]), "spec": MIGAN_SPEC, "cache": True}
        raw = {
            "name": "t",
            "seed": 7,
            "inputs": [{"path": str(tmp_path / "photos")}],
            "output": {"dir": str(tmp_path / fill)},
            "executor": {"backend": "loky", "n_jobs": 1},
            "synthesis": synthesis,
        }
        assert run(manifest_module.validate(raw), progress=False)["ok"] == 2
        outputs[fill] = open_dataset(tmp_path / fill)
    for black, model in zip(outputs["black"], outputs["inpaint_model"], strict=True):
        holes = ~black["covered"]
        assert holes.any()
        np.testing.assert_array_equal(model["right"][~holes], black["right"][~holes])
        assert (model["right"][holes] == FILL_255).all()
    assert len(list((tmp_path / "inpaint_model" / "inpaint_cache").glob("*/*.png"))) == 2


def test_models_inspect_binds_an_inpainting_graph_or_names_the_mismatch(graphs) -> None:
    import yaml
    from click.testing import CliRunner

    from mfsgen.cli import main

    good = CliRunner().invoke(
        main, ["models", "inspect", str(graphs["lama"]), "--inpaint", "{normalisation: none, output_range: 0-255}"]
    )
    assert good.exit_code == 0, good.stderr
    block = yaml.safe_load(good.stdout.split("# paste into the manifest:")[1])
    assert block["synthesis"]["inpaint_model"]["spec"]["mask"] == "mask"
    SynthesisSettings.from_dict(block["synthesis"])  # the block is a valid synthesis section
    bad = CliRunner().invoke(main, ["models", "inspect", str(graphs["depth"]), "--inpaint", "{normalisation: none}"])
    assert bad.exit_code == 1 and "takes two inputs, an RGB image and its hole mask" in bad.stderr
    as_depth = CliRunner().invoke(main, ["models", "inspect", str(graphs["migan"])])  # its free-width mask is no second image
    assert as_depth.exit_code == 1 and "stereo" not in as_depth.stderr and "--inpaint SPEC" in as_depth.stderr


def test_validate_names_an_unpulled_inpainting_model(tmp_path, monkeypatch) -> None:
    import json

    from click.testing import CliRunner

    from mfsgen.cli import main

    monkeypatch.setenv("MFSGEN_CACHE", str(tmp_path / "empty-cache"))
    (tmp_path / "photos").mkdir()
    raw = {
        "name": "t",
        "inputs": [{"path": str(tmp_path / "photos")}],
        "synthesis": {"fill": "inpaint_model", "inpaint_model": "migan"},
    }
    (tmp_path / "m.yaml").write_text(json.dumps(raw))
    result = CliRunner().invoke(main, ["validate", str(tmp_path / "m.yaml")])
    assert result.exit_code == 1 and "synthesis.inpaint_model: zoo model 'migan' is not downloaded" in result.stderr
    assert "run `mfsgen models pull migan`" in result.stderr


def test_an_output_of_another_size_fails_the_samples_not_the_run(tmp_path) -> None:
    from mfsgen.common.steps import Sample, StepResources
    from mfsgen.synthesis.step import SynthesisStep

    path = om._save(
        tmp_path / "half.onnx",
        [om.helper.make_node("AveragePool", ["image"], ["result"], kernel_shape=[2, 2], strides=[2, 2])],
        [om._image("image", ["b", 3, "h", "w"]), om._image("mask", ["b", 1, "h", "w"])],
        [om._image("result", ["b", 3, "oh", "ow"])],
        [],
    )
    spec = {"normalisation": "none", "output_range": "0-1", "size": {"policy": "multiple", "multiple": 2}}
    settings = SynthesisSettings.from_dict({"fill": "inpaint_model", "inpaint_model": {"model": str(path), "spec": spec}})

    class NoOtherImages:  # the model fill draws no other image
        def for_sample(self, index):
            return None

    resources = StepResources(run_name="t", seed=0, threads=1, inputs=(), settings={}, cache_dirs={}, storage=storage.DEFAULT)
    step = SynthesisStep(settings, NoOtherImages(), im.inpaint_network(settings.inpaint_model, resources))
    image, depth = _scene()
    samples = [Sample(index=i, key=f"{i}", seed=i, root="", source="x", dataset="d", image=image, depth=depth) for i in range(2)]
    step(samples)
    assert [s.failure.code for s in samples] == ["synthesis.inpaint_output"] * 2
    assert "is not its input's 128x96" in samples[0].failure.detail


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_a_network_giving_non_finite_values_in_the_holes_is_an_inpaint_output_error(tmp_path, value) -> None:
    # cast to uint8, NaN became 0: every sample had black holes and was ok
    path = om._save(
        tmp_path / "broken.onnx",
        [
            om.helper.make_node("Mul", ["mask", "broken"], ["invented"]),
            om.helper.make_node("Add", ["image", "invented"], ["output"]),
        ],
        [om._image("image", ["b", 3, "h", "w"]), om._image("mask", ["b", 1, "h", "w"])],
        [om._image("output", ["b", 3, "h", "w"])],
        [om._scalar("broken", value)],
    )
    model = _model(path, {"normalisation": "none", "output_range": "0-1", "size": {"policy": "multiple", "multiple": 1}})
    image, _ = _scene()
    holes = np.zeros(image.shape[:2], bool)
    holes[:, :5] = True
    with pytest.raises(ModelSpecError, match="not finite \\(NaN, inf\\) at 480 of the 480 hole pixels"):
        model.fill([image], [holes])


@pytest.mark.parametrize("size", [(480, 640), (700, 300), (200, 260), (300, 1400)])
def test_every_hole_pixel_stays_a_hole_on_the_network_canvas(size) -> None:
    holes = np.zeros(size, bool)
    holes[:, 1::7] = True  # 1-pixel columns
    holes[3::11, :] = True  # and rows
    canvas = im.touched(holes, (512, 512))
    back = im.cv2.resize(canvas.astype(np.uint8), size[::-1], interpolation=im.cv2.INTER_NEAREST).astype(bool)
    rows, cols = np.nonzero(holes)
    assert canvas[(rows * 512) // size[0], (cols * 512) // size[1]].all()  # each hole pixel's canvas pixel
    assert back.mean() < 1.0  # and not everything


def test_pulling_an_inpainting_model_enforces_its_pinned_digest(tmp_path, monkeypatch, graphs) -> None:
    mirror = tmp_path / "mirror"
    mirror.mkdir()
    (mirror / "migan.onnx").write_bytes(graphs["migan"].read_bytes())  # not the published file
    monkeypatch.setenv("MFSGEN_MODEL_MIRROR", mirror.as_uri())
    with pytest.raises(zoo.ModelDigestError, match="expected sha256 6f1f3530"):
        zoo.pull("migan", cache_dir=tmp_path / "cache", progress=False)
    assert not list((tmp_path / "cache" / "models").iterdir())  # nothing kept
