"""What made one sample, recorded once: the `SampleRecord` the encode step makes.

A sample's index row (`SampleRecord.index_row`) and its ``json`` member
(`SampleRecord.provenance`) are both views of it, and ``mfsgen verify`` checks that an index row
agrees with its json by reading the record back from the json (`SampleRecord.from_provenance`)
and comparing the rows (`row_mismatches`). A failed sample has no record: `failure_row` is its row.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from mfsgen.common.steps import Sample
from mfsgen.shards.index import CONFIDENCE_COLUMNS, SCHEMA, SCHEMA_NAMES, STATUS_FAILED, STATUS_OK
from mfsgen.shards.members import VIEW_STAT_COLUMNS

# Index columns a json does not hold: `from_provenance` takes them from the row it is checked against.
_ROW_ONLY = ("index", "depth_cache", "confidence")
# Texts recorded as "" when absent (a json value is never null, an index column is).
_TEXTS = ("background", "model", "model_sha256", "inference_size")


def _text(value: str | None) -> str:
    return "" if value is None else str(value)


def _stats(stats: Mapping[str, Any]) -> dict[str, float | bool | str]:
    """Statistics with one type each: all_flying bool, texts str, the rest float."""
    return {k: (bool(v) if k == "all_flying" else v if isinstance(v, str) else float(v)) for k, v in stats.items()}


def _concrete(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The synthesis settings, checked to hold no null (``recorded_settings`` resolves defaults)."""
    for name, value in settings.items():
        if value is None:
            raise ValueError(
                f"settings.{name} is null: provenance needs a concrete value for every setting, so "
                "that the samples of runs with other settings load together (resolve the default)"
            )
    return dict(settings)


def step_record(values: Any) -> Any:
    """A step's settings (`mfsgen.common.settings.to_dict`) as the json records them: a setting
    left unset (None) is left out, so that no json value is ever null."""
    if isinstance(values, Mapping):
        return {str(k): step_record(v) for k, v in values.items() if v is not None}
    return values


@dataclass(frozen=True)
class SampleRecord:
    """One successful sample: where it comes from, what made it, what came out.

    size, orig_size: (W, H) of the sample and of the decoded source. background: the image its
    holes were filled from; model ... depth_cache: `DepthInfo`'s (None: none). settings: the
    synthesis method's, defaults resolved, with the depth kind; encode: the encode step's
    (``optional_members``: those written); steps: every other step's settings by step name.
    flip_consistency: the sample has the depth's confidence. curate_round: the ``mfsgen curate``
    round that made it (0: the run's own). inpaint_model_sha256: a model fill's network (None:
    the json has no such key). confidence: conf_mean and conf_p10 (`confidence_columns`).
    """

    index: int
    key: str
    name: str
    source: str
    root: str
    dataset: str
    seed: int
    manifest_seed: int
    size: tuple[int, int]
    orig_size: tuple[int, int]
    background: str | None
    model: str | None
    model_sha256: str | None
    inference_size: str | None
    depth_cache: str | None
    settings: Mapping[str, Any]
    stats: Mapping[str, float | bool | str]
    encode: Mapping[str, Any]
    mfsgen_version: str
    steps: Mapping[str, Any] = field(default_factory=dict)
    flip_consistency: bool = False
    curate_round: int = 0
    inpaint_model_sha256: str | None = None
    confidence: Mapping[str, float | None] = field(default_factory=dict)

    def provenance(self) -> dict[str, Any]:
        """The ``json`` member: one schema for every run, no value ever null, so that readers that
        type columns from the first samples (Hugging Face ``datasets``) load several runs together:
        an absent text is ``""``, values keep one type (statistics float, ``all_flying`` bool)."""
        encode = self.encode
        return {
            **{name: str(getattr(self, name)) for name in ("name", "key", "source", "root", "dataset", "mfsgen_version")},
            **{name: int(getattr(self, name)) for name in ("seed", "manifest_seed")},
            **{name: _text(getattr(self, name)) for name in _TEXTS},
            **{name: [int(v) for v in getattr(self, name)] for name in ("size", "orig_size")},
            "settings": _concrete(self.settings),
            "stats": _stats(self.stats),
            "encode": {
                **{name: str(encode[name]) for name in ("png_encoder", "disparity_precision")},
                "png_level": int(encode["png_level"]),
                "optional_members": [str(f) for f in encode.get("optional_members", ())],
            },
            "flip_consistency": bool(self.flip_consistency),
            "curate_round": int(self.curate_round),
            **({} if self.inpaint_model_sha256 is None else {"inpaint_model_sha256": str(self.inpaint_model_sha256)}),
            **{name: step_record(values) for name, values in self.steps.items()},
        }

    def index_row(self, shard: int, tar: str, relative: Callable[[str], str]) -> dict[str, Any]:
        """The sample's index row but its member locations: shard, tar (relative to the output
        folder), and relative(path) of its depth cache file."""
        (width, height), (orig_width, orig_height) = self.size, self.orig_size
        return {
            **{name: getattr(self, name) for name in ("index", "key", "source", "root", "dataset", "name", "seed", *_TEXTS)},
            "shard": shard,
            "tar": tar,
            "status": STATUS_OK,
            "method": self.settings.get("method"),
            **{"width": width, "height": height, "orig_width": orig_width, "orig_height": orig_height},
            **{name: value for name, value in _stats(self.stats).items() if name in SCHEMA_NAMES},
            "depth_cache": None if self.depth_cache is None else relative(self.depth_cache),
            **self.confidence,
        }

    @classmethod
    def from_provenance(cls, provenance: Mapping[str, Any], row: Mapping[str, Any]) -> SampleRecord:
        """The record a ``json`` member holds; what a json does not hold (the input position, the
        depth cache, the confidence summary) is taken from ``row``. KeyError, TypeError or
        ValueError for a json that is not mfsgen's."""
        values = {name: provenance[name] for name in RECORD_KEYS if name in provenance}
        values |= {name: values.get(name) or None for name in _TEXTS}  # "" is how a json says None
        steps = {name: value for name, value in provenance.items() if name not in RECORD_KEYS}
        confidence = {name: row[name] for name in CONFIDENCE_COLUMNS}
        return cls(**values, steps=steps, index=row["index"], depth_cache=row["depth_cache"], confidence=confidence)


# The json's keys besides the steps' settings (a step may not be named like one of them):
# synthesis's settings are recorded as ``settings`` (with the depth kind), encode's as ``encode``.
RECORD_KEYS = tuple(f.name for f in dataclasses.fields(SampleRecord) if f.name not in (*_ROW_ONLY, "steps"))


def check_step_names(names: Iterable[str]) -> None:
    """ValueError for a step named like a provenance key: its settings are recorded under its name."""
    taken = sorted(set(names) & set(RECORD_KEYS))
    if taken:
        raise ValueError(f"step {taken[0]!r}: a step may not be named like a provenance key ({', '.join(RECORD_KEYS)})")


def failure_row(sample: Sample, shard: int, run_name: str, method: str | None) -> dict[str, Any]:
    """The index row of a failed sample: its input, its failure, and what it was to be."""
    assert sample.failure is not None, f"sample {sample.key} has not failed"
    row: dict[str, Any] = {
        **{name: getattr(sample, name) for name in ("index", "key", "source", "root", "dataset")},
        **{"shard": shard, "name": run_name, "method": method, "status": STATUS_FAILED},
        **{"error": sample.failure.reason, "error_code": sample.failure.code},
    }
    if sample.orig_size is not None:
        row["orig_width"], row["orig_height"] = sample.orig_size
    return row


def _same(kind: pa.DataType, value: Any, expected: Any) -> bool:
    """Whether an index value is the one expected; floats compare as the index's float32."""
    if pa.types.is_floating(kind):
        if value is None or not isinstance(expected, int | float):
            return value is None and expected is None
        return bool(np.float32(value) == np.float32(expected) or (np.isnan(value) and np.isnan(expected)))
    if pa.types.is_string(kind):
        return ("" if value is None else value) == ("" if expected is None else expected)
    return bool(value == expected and type(value) is type(expected))


def row_mismatches(row: Mapping[str, Any], provenance: Mapping[str, Any]) -> list[str]:
    """How an index row disagrees with its sample's ``json`` member (the row the record read from
    the json gives): one text per column."""
    try:
        record = SampleRecord.from_provenance(provenance, row)
        expected = record.index_row(row["shard"], row["tar"], lambda path: path)
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        return [f"its provenance is not in mfsgen's form ({type(error).__name__}: {error})"]
    # a view the provenance does not record has no statistics: a row's baseline there is a view the
    # readers would look for
    expected |= {name: None for name in VIEW_STAT_COLUMNS if name not in expected and name in row}
    return [
        f"{name} is {row[name]!r}, its provenance records {value!r}"
        for name, value in expected.items()
        if not _same(SCHEMA.field(name).type, row[name], value)
    ]
