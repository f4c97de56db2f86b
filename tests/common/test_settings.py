"""Settings dataclasses are the schema: types, choices, bounds, defaults and help in one place."""

from __future__ import annotations

import datetime
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import jsonschema
import pytest

from mfsgen.common.settings import SettingsError, build, describe, json_schema, setting, to_dict
from mfsgen.depth.step import DepthSettings
from mfsgen.synthesis.mfs import SynthesisSettings


@dataclass(frozen=True)
class Inner:
    path: str = setting(minLength=1, help="a path")
    scale: float = setting(1.0, exclusiveMinimum=0)


@dataclass(frozen=True)
class Example:
    mode: Literal["a", "b"] = setting("a", help="which mode")
    size: tuple[int, int] = setting((2, 3), minimum=1)
    level: int = setting(1, minimum=0, maximum=9)
    inner: Inner | None = setting(None)


def test_schema_has_types_choices_bounds_defaults_and_help():
    schema = json_schema(Example)
    assert schema["additionalProperties"] is False
    assert schema["properties"]["mode"] == {"enum": ["a", "b"], "description": "which mode", "default": "a"}
    assert schema["properties"]["level"] == {"type": "integer", "minimum": 0, "maximum": 9, "default": 1}
    assert schema["properties"]["size"]["default"] == [2, 3] and schema["properties"]["size"]["maxItems"] == 2
    assert json_schema(Inner)["required"] == ["path"]


def test_build_types_values_and_names_the_key():
    built = build(Example, {"size": [4, 5], "inner": {"path": "x", "scale": 2}}, "ex")
    assert built.size == (4, 5) and built.inner == Inner("x", 2.0) and isinstance(built.inner.scale, float)
    assert to_dict(built) == {"mode": "a", "size": [4, 5], "level": 1, "inner": {"path": "x", "scale": 2.0}}
    for values, message in [
        ({"mode": "c"}, "ex.mode: 'c' is not one of"),
        ({"level": 10}, "ex.level: 10 is greater than the maximum of 9"),
        ({"inner": {"scale": 1}}, "ex.inner: 'path' is a required property"),
        ({"inner": {"path": "x", "scale": float("nan")}}, "ex.inner.scale: must be a finite number"),
        ({"size": [1, 2, 3]}, "ex.size: [1, 2, 3] is too long"),
        ({"extra": 1}, "ex: unknown key 'extra'"),
    ]:
        with pytest.raises(SettingsError) as error:
            build(Example, values, "ex")
        assert str(error.value).startswith(message), str(error.value)


def test_the_step_settings_round_trip_through_their_schema():
    for cls in (SynthesisSettings, DepthSettings):
        assert build(cls, to_dict(cls()), "s") == cls()


@dataclass(frozen=True)
class Overridden:
    inner: Inner = setting(help="a nested dataclass")
    weights: Mapping[str, int | float] = setting({}, hash=False)
    partial: dict | None = setting(None, overrides=Inner)


def test_partial_schemas_mappings_and_overrides():
    # required=False reaches nested dataclasses (a partial override of a whole spec)
    assert "required" not in json_schema(Overridden, required=False)["properties"]["inner"]
    assert json_schema(Overridden)["properties"]["inner"]["required"] == ["path"]
    built = build(Overridden, {"inner": {"path": "p"}, "weights": {"a": 2, "b": 0.5}, "partial": {"scale": 3}}, "o")
    assert built.weights == {"a": 2, "b": 0.5} and isinstance(built.weights["a"], int)
    assert built.partial == {"scale": 3}  # kept as written: an override, typed only once merged
    hash(built.inner)
    for values, message in [
        ({"inner": {"path": "p"}, "weights": {"a": "x"}}, "o.weights.a: 'x' is not of type 'number'"),
        ({"inner": {"path": "p"}, "weights": {"a": float("nan")}}, "o.weights.a: must be a finite number"),
        ({"inner": {"path": "p"}, "partial": {"scale": 0}}, "o.partial.scale: 0 is less than or equal to the minimum of 0"),
        ({"inner": {"path": "p"}, "partial": {"sclae": 1}}, "o.partial: unknown key 'sclae' (allowed: path, scale)"),
        ({"inner": {"path": "p", "scale": "big"}}, "o.inner.scale: 'big' is not of type 'number'"),
    ]:
        with pytest.raises(SettingsError) as error:
            build(Overridden, values, "o")
        assert str(error.value).startswith(message), str(error.value)


def test_a_missing_key_is_told_the_close_key_of_its_own_name_not_of_another_missing_one():
    # two required keys missing, one written close: each error names its own key's close match, or none
    schema = {"type": "object", "required": ["name", "inputs"]}
    errors = jsonschema.Draft202012Validator(schema).iter_errors({"input": []})
    assert sorted(describe(error) for error in errors) == [
        "'inputs' is a required property; 'input' is there: write `inputs`",
        "'name' is a required property",
    ]


def test_values_yaml_reads_as_another_type_say_how_to_write_them():
    # PyYAML reads YAML 1.1: `no` is false, and `1e-3` (no decimal point, no exponent sign) is text
    for values, message in [
        ({"mode": False}, "ex.mode: False is not one of ['a', 'b']; YAML reads an unquoted yes, no, on, off"),
        ({"inner": {"path": False}}, "ex.inner.path: False is not of type 'string'; YAML reads an unquoted"),
        ({"inner": {"path": "p", "scale": "1e-3"}}, "ex.inner.scale: '1e-3' is not of type 'number'; YAML reads an exp"),
        ({"level": "2e0"}, "ex.level: '2e0' is not of type 'integer'; YAML reads an exponent as text unless written 1.0e-3"),
        ({"level": "3"}, "ex.level: '3' is not of type 'integer'; a number in quotes is text: write 3 without them"),
        ({"mode": None}, "ex.mode: None is not one of ['a', 'b']; the key has no value (YAML reads `key:` alone as null)"),
        ({"size": None}, "ex.size: None is not of type 'array'; the key has no value"),  # was: write it in brackets ([None])
        ({"inner": {"path": 493}}, "ex.inner.path: 493 is not of type 'string'; YAML reads an unquoted number or date as one"),
        (
            {"inner": {"path": datetime.date(2024, 1, 5)}},
            "ex.inner.path: datetime.date(2024, 1, 5) is not of type 'string'; YAML",
        ),
    ]:
        with pytest.raises(SettingsError) as error:
            build(Example, values, "ex")
        assert str(error.value).startswith(message), str(error.value)
    with pytest.raises(SettingsError, match=r"\(a decimal point, a sign\): write 2$"):  # the integer, as it is meant
        build(Example, {"level": "2e0"}, "ex")
    with pytest.raises(SettingsError, match=r"'big' is not of type 'number'$"):  # text that is no number: no hint
        build(Example, {"inner": {"path": "p", "scale": "big"}}, "ex")
