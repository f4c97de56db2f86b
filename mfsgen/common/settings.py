"""Settings dataclasses are the one source of every setting: type, choices, bounds, default, help.

:func:`json_schema` turns a frozen settings dataclass into the JSON schema the manifest is
validated with (jsonschema), and :func:`build` makes the dataclass from a mapping, with errors that
name the key (``synthesis.max_disparity``). Bounds and help text live in each field's metadata::

    @dataclass(frozen=True)
    class ImageSettings:
        max_long_side: int = setting(1280, minimum=1, help="longer images shrink to this (px)")
"""

from __future__ import annotations

import dataclasses
import datetime
import difflib
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, Union

import jsonschema


def _is_integer(checker: Any, instance: Any) -> bool:
    return isinstance(instance, int) and not isinstance(instance, bool)


# JSON Schema counts 5.0 as an integer; a count, seed or size written 5.0 is refused instead (the
# code would otherwise index, range or seed with a float and fail mid-run).
_VALIDATOR = jsonschema.validators.extend(
    jsonschema.Draft202012Validator,
    type_checker=jsonschema.Draft202012Validator.TYPE_CHECKER.redefine("integer", _is_integer),
)

SCHEMA_KEYS = ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "minLength", "pattern", "minItems")


class SettingsError(ValueError):
    """A setting with a wrong type or value; the message names its key."""


def setting(
    default: Any = dataclasses.MISSING, *, help: str = "", overrides: type | None = None, hash: bool | None = None, **bounds: Any
) -> Any:
    """A dataclass field with its help text and JSON-schema bounds (``minimum=1``...).

    overrides: for a ``dict`` field holding a partial override of settings dataclass
    ``overrides`` (a model spec merged onto a zoo entry's): its schema is that class's with
    nothing required, while the value stays the mapping as written. hash: as dataclasses.field's
    (False for a mapping field of a frozen dataclass that is hashed).
    """
    unknown = set(bounds) - set(SCHEMA_KEYS)
    if unknown:
        raise TypeError(f"unknown schema keys {sorted(unknown)}")
    metadata = {"help": help, "schema": bounds, "overrides": overrides}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=metadata, hash=hash)
    return dataclasses.field(default=default, metadata=metadata, hash=hash)


_SCALARS = {bool: "boolean", int: "integer", float: "number", str: "string"}


def _type_schema(hint: Any, bounds: Mapping[str, Any], required: bool = True, overrides: type | None = None) -> dict[str, Any]:
    """The schema of a field of type ``hint``; required: whether nested dataclasses' fields
    without a default are required; overrides: see :func:`setting`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        kinds = [a for a in args if a is not type(None)]
        if set(kinds) == {int, float}:
            kinds = [float]  # a number: every integer is one
        options = [_type_schema(a, bounds, required, overrides) for a in kinds]
        inner = options[0] if len(options) == 1 else {"anyOf": options}
        return {"anyOf": [inner, {"type": "null"}]} if type(None) in args else inner
    if origin is Literal:
        return {"enum": list(args)}
    if hint in _SCALARS:
        return {"type": _SCALARS[hint], **({} if hint is bool else bounds)}
    if origin is tuple:
        items = [_type_schema(a, {k: v for k, v in bounds.items() if k != "minItems"}) for a in args if a is not Ellipsis]
        if Ellipsis in args:
            return {"type": "array", "items": items[0], **({"minItems": bounds["minItems"]} if "minItems" in bounds else {})}
        return {"type": "array", "prefixItems": items, "minItems": len(items), "maxItems": len(items)}
    if origin is list:
        return {
            "type": "array",
            "items": _type_schema(args[0], {}),
            **({"minItems": bounds["minItems"]} if "minItems" in bounds else {}),
        }
    if overrides is not None and (origin is dict or hint is dict):
        return json_schema(overrides, required=False)
    if origin in (dict, Mapping) and args:
        return {"type": "object", "additionalProperties": _type_schema(args[1], bounds, required)}
    if origin is dict or hint is dict:
        return {"type": "object"}
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return json_schema(hint, required=required)
    if hint is Any:
        return {}
    raise TypeError(f"no JSON schema for settings type {hint!r}")


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if dataclasses.is_dataclass(value):
        return to_dict(value)
    return value


def json_schema(cls: type, *, required: bool = True) -> dict[str, Any]:
    """The JSON schema of settings dataclass ``cls``: its fields, types, choices, bounds, defaults.

    required=False makes every field optional, nested dataclasses' too (for sections that override
    a pipeline's values or a zoo entry's spec).
    """
    hints = typing.get_type_hints(cls)
    properties, needed = {}, []
    for f in dataclasses.fields(cls):
        schema = _type_schema(hints[f.name], f.metadata.get("schema", {}), required, f.metadata.get("overrides"))
        if f.metadata.get("help"):
            schema["description"] = f.metadata["help"]
        if f.default is not dataclasses.MISSING:
            schema["default"] = _plain(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            schema["default"] = _plain(f.default_factory())
        else:
            needed.append(f.name)
        properties[f.name] = schema
    out: dict[str, Any] = {"type": "object", "additionalProperties": False, "properties": properties}
    if required and needed:
        out["required"] = needed
    return out


def did_you_mean(word: Any, choices: Any) -> str:
    """``; did you mean `seed`?`` when one of ``choices`` is close to the misspelt ``word``, else
    "" (the end of a message that lists every choice)."""
    if not isinstance(word, str):
        return ""
    names = [str(choice) for choice in choices]
    close = difflib.get_close_matches(word, names, n=1, cutoff=0.6) or difflib.get_close_matches(
        word.lower(), [name.lower() for name in names], n=1, cutoff=0.6
    )
    if not close:
        return ""
    match = next(name for name in names if name.lower() == close[0].lower())
    return f"; did you mean `{match}`?"


def key_path(prefix: str, error: jsonschema.ValidationError) -> str:
    """``prefix.a.b[2]`` for a validation error's location."""
    path = prefix
    for part in error.absolute_path:
        path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else str(part))
    return path or "(top level)"


def describe(error: jsonschema.ValidationError) -> str:
    """A short, specific message for one validation error."""
    if error.validator == "additionalProperties":
        known = error.schema.get("properties", {})
        extra = sorted(set(error.instance) - set(known))
        allowed = ", ".join(sorted(known))
        return f"unknown key {', '.join(map(repr, extra))} (allowed: {allowed}){did_you_mean(extra[0], known)}"
    if reading := _yaml_reading(error):
        return f"{error.message}; {reading}"
    if error.validator == "pattern" and "pattern_text" in error.schema:  # a schema's own words for its regex
        return f"{error.instance!r}: {error.schema['pattern_text']}"
    if error.validator == "enum":
        return f"{error.instance!r} is not one of {error.validator_value}{did_you_mean(error.instance, error.validator_value)}"
    if error.validator == "type" and error.validator_value == "integer" and isinstance(error.instance, float):
        return f"{error.instance!r} is not an integer: write it without a decimal point"
    if error.validator == "type" and isinstance(error.instance, str) and (hint := _text_for_mapping(error)):
        return hint
    if error.validator == "type" and error.validator_value == "array":
        return _not_a_list(error)
    if error.validator == "minItems" and any(isinstance(item, str) and " " in item.strip() for item in error.instance):
        return f"{error.message}: a list's items are separated by commas, [50, 225], not spaces"
    if error.validator == "required" and isinstance(error.instance, Mapping):
        # the key this error is for (one error a missing key, its message names it), not another one missing
        missing = next((key for key in error.validator_value if error.message.startswith(f"{key!r} ")), None)
        close = difflib.get_close_matches(missing, [str(key) for key in error.instance], n=1) if missing else []
        if close:
            return f"{error.message}; {close[0]!r} is there: write `{missing}`"
    return str(error.message)


def _yaml_reading(error: jsonschema.ValidationError) -> str:
    """How to write a value that YAML read as another type than the one written, else "". PyYAML
    reads YAML 1.1: an unquoted yes/no/on/off is a boolean (``fill: no``), and a number with an
    exponent is text unless it has a decimal point and a signed exponent (``1e-3``, ``2.5e7``;
    ``1.0e-3`` is a number), and an unquoted number or date is one where text is meant (``name:
    0755`` is 493, ``dir: 2024-01-05`` a date), and a key with no value is null (``inputs:`` with
    its items not indented under it), which the schema's own words ("False is not one of ...",
    "'1e-3' is not of type 'number'", "493 is not of type 'string'", "None is not a list: write it
    in brackets ([None])") leave unexplained or get wrong."""
    value, wanted = error.instance, error.validator_value if error.validator == "type" else None
    if value is None and error.validator in ("type", "enum"):  # `inputs:` with its list not indented under it
        return "the key has no value (YAML reads `key:` alone as null): write its value, indented under it or after it"
    if isinstance(value, bool) and (error.validator == "enum" or wanted == "string"):
        return f"YAML reads an unquoted yes, no, on, off, true or false as {str(value).lower()}: quote a text ('no')"
    if wanted == "string" and isinstance(value, int | float | datetime.date):
        return "YAML reads an unquoted number or date as one (0755 as 493, 2024-01-05 as a date): quote the text as written"
    if not isinstance(value, str) or wanted not in ("number", "integer"):
        return ""
    try:
        number = float(value)
    except ValueError:
        return ""
    if not math.isfinite(number):
        return ""
    written = repr(int(number)) if wanted == "integer" and number.is_integer() else repr(number)
    if "e" in value.lower():
        return f"YAML reads an exponent as text unless written 1.0e-3 (a decimal point, a sign): write {written}"
    return f"a number in quotes is text: write {written} without them"


def _not_a_list(error: jsonschema.ValidationError) -> str:
    """How to write the list a value was given for: a mapping as a list of one (``inputs: {path:
    x}``), a number as the list of as many as the setting takes (``max_disparity: 200``)."""
    if isinstance(error.instance, Mapping):
        return f"{error.instance!r} is a mapping, not a list: write `- ` before its first key (a list of one)"
    length = error.schema.get("minItems")
    if length is not None and length == error.schema.get("maxItems"):
        return f"{error.instance!r} is not a list: write {length} values in brackets, separated by commas ([a, b])"
    return f"{error.instance!r} is not a list: write it in brackets ([{error.instance}])"


# A mapping's schema may name the key that a text given in its place was meant for (`TEXT_KEY`:
# ``output: out/x`` for ``output: {dir: out/x}``); the error then says how to write it.
TEXT_KEY = "x-text-key"


def _text_for_mapping(error: jsonschema.ValidationError) -> str | None:
    """For a text where a mapping (``output: out/x``) or a list of mappings (``inputs: photos``,
    ``inputs: [photos]``) whose schema names its `TEXT_KEY` is expected, how to write it; else None."""
    schema, item = error.schema, ""
    if error.validator_value == "array":
        schema, item = schema.get("items", {}), "- "
    key = schema.get(TEXT_KEY) if error.validator_value in ("array", "object") else None
    if key is None:
        return None
    what = "a list" if item else "a mapping of keys"
    return f"{error.instance!r} is not {what}: write `{item}{key}: {error.instance}` under it"


def _innermost(error: jsonschema.ValidationError) -> jsonschema.ValidationError:
    """For an ``anyOf`` (an optional or a str-or-mapping setting), the error inside the branch
    of the value's type (not "null", not "string" for a mapping), down to the innermost:
    ``depth.spec.size.policy: 'bogus' is not one of ...``, not ``depth.spec: ... is not of type``."""
    while error.validator == "anyOf" and error.context:
        typed = [e for e in error.context if e.validator != "type" or e.relative_path]
        error = jsonschema.exceptions.best_match(typed or error.context)
    return error


def _with_nul(value: Any, where: str) -> str | None:
    """The key path (as `key_path` writes it) of the first text below ``value`` holding a NUL
    character, else None."""
    if isinstance(value, str):
        return where if "\0" in value else None
    if isinstance(value, Mapping):
        children = [(f"{where}.{key}" if where else str(key), child) for key, child in value.items()]
    elif isinstance(value, (list, tuple)):
        children = [(f"{where}[{i}]", child) for i, child in enumerate(value)]
    else:
        return None
    return next((found for key, child in children if (found := _with_nul(child, key)) is not None), None)


def check(instance: Any, schema: Mapping[str, Any], where: str) -> None:
    """Raise SettingsError naming the first key of ``instance`` that ``schema`` rejects, or whose
    text holds a NUL character (no path, name or URL can: the system calls end a path there)."""
    nul = _with_nul(instance, where)
    if nul is not None:
        raise SettingsError(f"{nul or '(top level)'}: holds a NUL character (\\x00), which no path, name or URL can")
    errors = sorted(_VALIDATOR(schema).iter_errors(instance), key=lambda e: list(e.absolute_path))
    if errors:
        error = _innermost(errors[0])
        raise SettingsError(f"{key_path(where, error)}: {describe(error)}")


def build(cls: type, values: Mapping[str, Any], where: str) -> Any:
    """Make settings dataclass ``cls`` from ``values`` (missing keys take their defaults).

    Raises SettingsError naming ``where.key`` for an unknown key, a wrong type or a value the
    dataclass's own checks (``__post_init__``) refuse.
    """
    if not isinstance(values, Mapping):
        raise SettingsError(f"{where}: must be a mapping of settings, got {values!r}")
    check({k: _plain(v) for k, v in values.items()}, json_schema(cls), where)
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in values:
            kwargs[f.name] = _typed(hints[f.name], values[f.name], f"{where}.{f.name}")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as error:
        # __post_init__ messages start with the field they concern ("max_disparity: ...")
        field_name = str(error).split(":", 1)[0]
        joint = "." if field_name in {f.name for f in dataclasses.fields(cls)} else ": "
        raise SettingsError(f"{where}{joint}{error}") from error


def _typed(hint: Any, value: Any, where: str) -> Any:
    """JSON values to the dataclass field's Python type (lists to tuples, mappings to dataclasses)."""
    if value is None:
        return None
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:
            return _typed(options[0], value, where)
        for option in options:
            if isinstance(option, type) and dataclasses.is_dataclass(option) and isinstance(value, Mapping):
                return build(option, value, where)
            if typing.get_origin(option) is tuple and isinstance(value, (list, tuple)):
                return _typed(option, value, where)
        if set(options) <= {int, float} and isinstance(value, float) and not math.isfinite(value):
            raise SettingsError(f"{where}: must be a finite number, got {value!r}")
        return value
    if isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, Mapping):
        return build(hint, value, where)
    if origin is tuple and isinstance(value, (list, tuple)):
        kinds = [a for a in args if a is not Ellipsis]
        return tuple(_typed(kinds[min(i, len(kinds) - 1)], v, f"{where}[{i}]") for i, v in enumerate(value))
    if origin in (dict, Mapping) and args and isinstance(value, Mapping):
        return {key: _typed(args[1], v, f"{where}.{key}") for key, v in value.items()}
    if hint in (float, int) and isinstance(value, (int, float)) and not math.isfinite(value):
        raise SettingsError(f"{where}: must be a finite number, got {value!r}")
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def to_dict(settings: Any) -> dict[str, Any]:
    """A settings dataclass as plain JSON values (tuples as lists), which :func:`build` maps back."""
    return {f.name: _plain(getattr(settings, f.name)) for f in dataclasses.fields(settings)}
