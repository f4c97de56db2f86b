"""Duplicate YAML keys are refused with the key and its lines (issue 11, #10)."""

from __future__ import annotations

import re

import pytest

from mfsgen.common.yamlio import YamlError, load_yaml


def test_plain_yaml_loads():
    assert load_yaml("a: 1\nb: [1, 2]\nc: {d: x}\n", "m.yaml") == {"a": 1, "b": [1, 2], "c": {"d": "x"}}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("name: a\nseed: 0\nseed: 1\n", "m.yaml: duplicate key 'seed' (first given at line 2) at line 3, column 1"),
        (
            "synthesis:\n  fill: black\n  rule: paper\n  fill: background\n",
            "duplicate key 'fill' (first given at line 2) at line 4",
        ),
        ("steps:\n  - {a: 1, a: 2}\n", "duplicate key 'a' (first given at line 2) at line 2"),
    ],
)
def test_duplicate_keys_are_refused_with_key_and_lines(text, message):
    with pytest.raises(YamlError, match=re.escape(message)):
        load_yaml(text, "m.yaml")


def test_merge_keys_still_override():
    text = "base: &b {fill: black, rule: paper}\nrun:\n  <<: *b\n  fill: background\n"
    assert load_yaml(text, "m.yaml")["run"] == {"fill": "background", "rule": "paper"}


def test_invalid_yaml_names_source_and_line():
    with pytest.raises(YamlError, match=r"^m.yaml: not valid YAML: while parsing a flow sequence: .* at line 3, column 1"):
        load_yaml("a: 1\nb: [1, 2\n", "m.yaml")


def billion_laughs(levels: int = 9, aliases: int = 10) -> str:
    """``levels`` lists of ``aliases`` aliases to the previous one: aliases**levels values, expanded."""
    lines = ["l0: &l0 [" + ", ".join(["lol"] * aliases) + "]"]
    lines += [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * aliases) + "]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (billion_laughs(), "aliases expand to more than 1,000,000 values"),
        ("a: &a [1, *a]\n", "a recursive alias"),
        ("[" * 20000 + "]" * 20000, "nested too deeply"),
        ("a: " + "x" * (5 << 20), "more than the 4,194,304 a manifest or pipeline may have"),
    ],
    ids=["billion-laughs", "recursive", "deep", "huge"],
)
def test_documents_that_expand_beyond_the_budget_are_refused_before_expansion(text, message):
    with pytest.raises(YamlError, match=message) as caught:
        load_yaml(text, "m.yaml")
    assert str(caught.value).startswith("m.yaml: refused: ")


def test_aliases_within_the_budget_still_work():
    assert load_yaml(billion_laughs(3, 10), "m.yaml")["l2"][9][9][9] == "lol"
    assert load_yaml("d: &d {a: 1}\ne: {<<: *d, b: 2}\n", "m.yaml")["e"] == {"a": 1, "b": 2}


@pytest.mark.parametrize("value", ["*.jpg", "*jpg", "&.jpg", "@x", "%x", "`x"])
def test_a_plain_value_starting_with_a_reserved_character_says_to_quote_it(value):
    """``glob: *.jpg`` unquoted gave PyYAML's 'while scanning an alias' alone."""
    with pytest.raises(YamlError, match="a value that starts with '\\*', '&', '@', '%' or '`' must be quoted"):
        load_yaml(f"inputs:\n  - path: x\n    glob: {value}\n", "m.yaml")


@pytest.mark.parametrize(
    ("text", "quoted"),
    [
        ("[{path: ${PHOTOS}}]", '[{path: "${PHOTOS}"}]'),
        ("[${PHOTOS}]", '["${PHOTOS}"]'),
        ("{dir: ${OUT}/x}", '{dir: "${OUT}/x"}'),
    ],
)
def test_a_variable_inside_brackets_or_braces_says_to_quote_it(text, quoted):
    """Its braces are a flow mapping's to YAML (variables are expanded after parsing): the error was
    PyYAML's "expected ',' or '}', but got '{'" alone."""
    with pytest.raises(YamlError, match=r"but got '\{'.*; a \$\{VAR\} inside \[ \] or \{ \} must be quoted"):
        load_yaml(f"inputs: {text}\n", "m.yaml")
    assert load_yaml(f"inputs: {quoted}\n", "m.yaml")
