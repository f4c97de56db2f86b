"""Evaluate a stereo method on a benchmark: what ``mfsgen eval`` runs, and what training code calls.

A *predictor* maps a :class:`BenchmarkImage` to a disparity map of its left view (pixels of its
own width, NaN where it has none); :func:`evaluate` brings it to the ground truth as the chosen
protocol says (:mod:`mfsgen.evaluation.protocol`), computes the metrics, and returns a report (a
JSON-ready dict). Predictors: :func:`folder_predictor` (files on disk), :func:`model_predictor`
(an ONNX network) or any function, e.g. a torch model.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mfsgen.common.codecs import encode_png
from mfsgen.common.confined import check_inside, write_inside
from mfsgen.evaluation import metrics, report
from mfsgen.evaluation.benchmarks import Benchmark, BenchmarkImage, GroundTruth, Split, get_benchmark
from mfsgen.evaluation.predictions import find_prediction, read_prediction
from mfsgen.evaluation.protocol import Padding, PreparedPrediction, Protocol, Rules, prepare, rules_for
from mfsgen.evaluation.stereo_model import StereoModel, StereoSpec, check_sign

Predictor = Callable[[BenchmarkImage], np.ndarray]


def folder_predictor(folder: str | Path) -> Predictor:
    """Predictions read from ``folder`` (see :mod:`mfsgen.evaluation.predictions`)."""
    folder = Path(folder)

    def predict(image: BenchmarkImage) -> np.ndarray:
        return read_prediction(find_prediction(folder, image.name))

    return predict


def model_predictor(model: StereoModel, benchmark: Benchmark) -> Predictor:
    """An ONNX stereo network run at the benchmark's inference size (unless its spec fixes one);
    ValueError for an output of the wrong sign (`check_sign`)."""

    def predict(image: BenchmarkImage) -> np.ndarray:
        disparity = model.predict(image.read_left(), image.read_right(), benchmark.inference_size)
        check_sign(disparity, model.spec.sign, f"{image.name}: {model.path}")
        return disparity

    return predict


def predictor_for(
    benchmark: Benchmark, pred: str | Path | None, model: str | Path | None, spec: Mapping[str, Any] | None = None
) -> tuple[Predictor, str]:
    """``mfsgen eval``'s predictor: the folder ``pred``, or the ONNX network ``model`` with its
    StereoSpec mapping ``spec`` (ModelSpecError when it does not fit); and how the report names it."""
    if model is None:
        assert pred is not None, "a folder of predictions or a model"
        return folder_predictor(pred), str(pred)
    network = StereoModel(model, StereoSpec.from_dict(dict(spec or {})))
    return model_predictor(network, benchmark), f"{model} on {network.session.get_providers()[0]}"


def score_prediction(
    bench: Benchmark, rules: Rules, truth: GroundTruth, prediction: np.ndarray, padding: Padding = "none"
) -> tuple[dict[str, float], dict[str, dict[str, float]], PreparedPrediction, np.ndarray]:
    """(figures, counts, the prediction as scored, the scored mask) of one prediction against
    ``truth`` under ``rules`` (what ``mfsgen eval`` does per image; ``mfsgen curate`` per sample).
    Raises ValueError for a prediction the rules refuse."""
    valid = truth.valid & (np.where(truth.valid, truth.disparity, 0) > 0) if rules.positive_truth else truth.valid
    prepared = prepare(prediction, truth, rules, padding=padding, inference_size=bench.inference_size)
    figures, counts = metrics.image_metrics(
        prepared.disparity, truth.disparity, valid, truth.nonoccluded, bench.thresholds,
        missing=prepared.missing, strict=rules.strict, bad_over=rules.bad_over,
    )  # fmt: skip
    return figures, counts, prepared, valid


def _check_scored(prediction: np.ndarray, valid: np.ndarray, missing: np.ndarray) -> None:
    """ValueError when nothing would be scored: no ground-truth pixel the rules count, or a
    prediction without a value at any of them (NaN, inf, out of range everywhere: a broken
    network or file, whose bad-τ would read 0 and its EPE NaN)."""
    if not valid.any():
        raise ValueError("no pixel has ground truth the protocol scores (the paper's protocol counts only d_gt > 0)")
    if not (valid & ~missing).any():
        finite = int(np.count_nonzero(np.isfinite(prediction)))
        raise ValueError(
            f"the prediction has no value at any of the {int(valid.sum())} pixels with ground truth "
            f"({finite} of its {prediction.size} values are finite; NaN, inf and out-of-range values are holes): "
            "nothing to score"
        )


def _score(
    bench: Benchmark, rules: Rules, image: BenchmarkImage, prediction: np.ndarray, padding: Padding, error_maps: Path | None
) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """Figures and counts of one image (and its error map); ValueError names the image."""
    truth = image.ground_truth()
    try:
        dtype = np.asarray(prediction).dtype
        if dtype.kind not in "iuf":  # complex would lose its imaginary part unseen
            raise ValueError(f"a prediction is real-valued disparity, got {dtype}")
        figures, counts, prepared, valid = score_prediction(bench, rules, truth, prediction, padding)
        _check_scored(prediction, valid, prepared.missing)
    except ValueError as error:
        raise ValueError(f"{image.name}: {error}") from None
    if error_maps is not None:
        picture = report.error_map(prepared.disparity, truth.disparity, valid, truth.nonoccluded, bench.main_threshold)
        write_inside(error_maps, f"{image.name}.png", encode_png(picture), "mfsgen eval --error-maps")
    return figures, counts


def evaluate(
    benchmark: str | Benchmark,
    root: str | Path,
    predictor: Predictor,
    *,
    split: Split = "val",
    source: str = "",
    protocol: Protocol = "devkit",
    padding: Padding = "none",
    error_maps: str | Path | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Metrics of ``predictor`` on every image of the benchmark's ``split`` under ``root``.

    protocol: ``devkit`` (the benchmark's official evaluation) or ``paper`` (the paper's released
    evaluation), see :mod:`mfsgen.evaluation.protocol`. padding: where predictions made on a
    padded input carry their padding, to crop it (:func:`protocol.crop_padding`).
    error_maps: a folder to write ``<name>.png`` colour error maps into (:func:`report.error_map`).
    Returns the report: ``benchmark``, ``split``, ``root``, ``source``, ``protocol``, ``rules``
    (:class:`Rules` as a dict), ``padding``, ``thresholds``, ``d1``, ``main_threshold``, ``images``
    (name and figures per image, see :func:`metrics.image_metrics`), ``mean`` (over images),
    ``pooled`` (over all pixels), ``seconds``.
    """
    bench = get_benchmark(benchmark) if isinstance(benchmark, str) else benchmark
    rules = rules_for(bench.name, protocol)
    images = bench.images(root, split)
    maps = Path(error_maps) if error_maps is not None else None
    start = time.perf_counter()
    per_image, figures_list, counts = [], [], []
    for image in tqdm(images, desc=bench.name, unit="image", disable=not progress):
        figures, image_counts = _score(bench, rules, image, predictor(image), padding, maps)
        if not bench.d1:
            figures = {k: v for k, v in figures.items() if not k.startswith("d1_")}
        per_image.append({"name": image.name, **figures})
        figures_list.append(figures)
        counts.append(image_counts)
    pooled = metrics.pool(counts, bench.thresholds, rules.bad_over)
    if not bench.d1:
        pooled = {k: v for k, v in pooled.items() if not k.startswith("d1_")}
    return {
        "benchmark": bench.name,
        "split": split,
        "root": str(root),
        "source": source,
        "protocol": protocol,
        "rules": rules.as_dict(),
        "padding": padding,
        "thresholds": list(bench.thresholds),
        "main_threshold": bench.main_threshold,
        "d1": bench.d1,
        "images": per_image,
        "mean": metrics.mean_over_images(figures_list),
        "pooled": pooled,
        "seconds": time.perf_counter() - start,
    }


def check_arguments(
    pred: Path | None, model: Path | None, spec: Path | None, out: Path | None, error_maps: bool, padding: Padding = "none"
) -> None:
    """ValueError naming the `mfsgen eval` options when ``pred`` (a folder of predictions),
    ``model`` (an ONNX network), its ``spec`` file, ``out``, ``error_maps`` and the predictions'
    ``padding`` do not go together."""
    if (pred is None) == (model is None):
        raise ValueError("give exactly one of --pred DIR and --model stereo.onnx")
    if error_maps and out is None:
        raise ValueError("--error-maps writes into --out; give one")
    if model is None and spec is not None:
        raise ValueError("--spec describes a --model; it needs one")
    if model is not None and padding != "none":  # its output is resized back to the image: nothing to crop
        raise ValueError("--pred-padding crops the padding of --pred files; a --model's output is resized to the image")


def eval_lines(
    benchmark: str,
    root: Path,
    pred: Path | None,
    model: Path | None,
    spec: Mapping[str, Any],
    out: Path | None,
    *,
    error_maps: bool = False,
    **options: Any,
) -> Iterator[str]:
    """``mfsgen eval``: `evaluate` the folder ``pred`` or the network ``model`` (`predictor_for`)
    on ``benchmark`` in ``root`` (``options``: evaluate's split, protocol, padding, progress), then
    the lines it prints: the `report.format_table`, and the files `write_report` wrote into ``out``
    (error maps too, with ``error_maps``). What it writes there is checked before any work
    (`confined.check_inside`)."""
    bench = get_benchmark(benchmark)
    if out is not None:
        check_inside(out, [*report_names(benchmark).values(), *(["error_maps/"] if error_maps else [])], "mfsgen eval --out")
    predictor, source = predictor_for(bench, pred, model, spec)
    maps = out / "error_maps" if error_maps and out is not None else None
    result = evaluate(bench, root, predictor, source=source, error_maps=maps, **options)
    yield report.format_table(result)
    if out is not None:
        yield from (f"wrote {path}" for path in write_report(result, out).values())


def report_names(benchmark: str) -> dict[str, str]:
    """The files `write_report` writes, by kind: ``<benchmark>_metrics.csv`` and ``.json``."""
    return {kind: f"{benchmark}_metrics.{kind}" for kind in ("csv", "json")}


def write_report(result: dict[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """Write `report_names` into ``out_dir``, never through a link there (`confined.check_inside`);
    returns their paths."""
    out_dir = Path(out_dir)
    names = report_names(result["benchmark"])
    texts = {"csv": report.to_csv(result), "json": report.to_json(result)}
    for kind, name in names.items():
        write_inside(out_dir, name, texts[kind].encode(), "mfsgen eval --out")
    return {kind: out_dir / name for kind, name in names.items()}
