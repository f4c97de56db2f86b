"""YAML reading that refuses what PyYAML silently accepts: a key given twice in one mapping, and
documents that expand to far more than they say.

PyYAML keeps the last of duplicate keys, so a manifest with two ``synthesis:`` sections would
quietly lose the first. Merge keys (``<<: *defaults``) still override as YAML defines.

Aliases (``*name``) share one node; every reader of the parsed value (variable expansion, schema
checks, fingerprints) walks it as a tree, so a few lines of nested aliases ("billion laughs": 9
levels of 10 aliases are 10^9 nodes) would take hours and gigabytes. The document is composed
first (nodes, no values) and refused when it has more than `MAX_BYTES` of text, or when its tree,
aliases expanded, would have more than `MAX_NODES` nodes, or a recursive alias.
"""

from __future__ import annotations

from typing import Any, BinaryIO

import yaml

# Manifests and pipelines are a few KB; a list of a hundred thousand inputs belongs in a list file.
MAX_BYTES = 4 << 20
MAX_NODES = 1_000_000


class YamlError(ValueError):
    """Text that is not valid YAML, or a mapping with a duplicate key. The message is
    ``"<source>: <problem>"``; `problem` alone (with its line) is for callers naming the source."""

    def __init__(self, source: str, problem: str) -> None:
        super().__init__(f"{source}: {problem}")
        self.source, self.problem = source, problem


def _quoting_hint(error: yaml.MarkedYAMLError, text: str) -> str:
    """What to write when a plain value began with a character YAML reserves: ``glob: *.jpg`` is
    an alias (``*name``) to YAML, ``@``, ``%`` and a backquote start no value at all; and a
    ``${VAR}`` inside ``[ ]`` or ``{ }``, whose braces YAML reads as a flow mapping's (variables
    are expanded after parsing)."""
    said = f"{error.context} {error.problem}"
    if "'\\t'" in said:  # PyYAML writes the tab it found as '\t'
        return "; YAML indents with spaces, never tabs"
    if "alias" in said or "anchor" in said or "cannot start any token" in said:
        return "; a value that starts with '*', '&', '@', '%' or '`' must be quoted: glob: \"*.jpg\""
    if "${" in text:
        return '; a ${VAR} inside [ ] or { } must be quoted: inputs: [{path: "${PHOTOS}"}]'
    return ""


class _DuplicateKey(yaml.constructor.ConstructorError):
    pass


class _UniqueKeyLoader(yaml.SafeLoader):
    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        first_line: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in first_line
            except TypeError:
                continue  # an unhashable key: SafeLoader reports it below
            if duplicate:
                raise _DuplicateKey(
                    None, None, f"duplicate key {key!r} (first given at line {first_line[key]})", key_node.start_mark
                )
            first_line[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


def _expanded_nodes(root: yaml.Node) -> int:
    """Nodes of ``root``'s tree with every alias expanded, counted over the graph (each node once,
    so the count of 10^9 takes microseconds); stops past `MAX_NODES`. Raises ValueError for a
    recursive alias (a node inside itself)."""
    sizes: dict[int, int] = {}
    open_nodes: set[int] = set()

    def size(node: yaml.Node) -> int:
        if id(node) in sizes:
            return sizes[id(node)]
        if id(node) in open_nodes:
            raise ValueError("a recursive alias (a node that contains itself)")
        open_nodes.add(id(node))
        total = 1
        if isinstance(node, yaml.SequenceNode):
            children = node.value
        elif isinstance(node, yaml.MappingNode):
            children = [part for pair in node.value for part in pair]
        else:
            children = []
        for child in children:
            total += size(child)
            if total > MAX_NODES:
                break
        open_nodes.discard(id(node))
        sizes[id(node)] = total
        return total

    return size(root)


def _compose(loader: yaml.SafeLoader, text: str) -> yaml.Node | None:
    """The document's node graph, refused (ValueError) when too large to expand."""
    if len(text) > MAX_BYTES:
        raise ValueError(f"{len(text):,} characters, more than the {MAX_BYTES:,} a manifest or pipeline may have")
    node = loader.get_single_node()
    if node is not None and _expanded_nodes(node) > MAX_NODES:
        raise ValueError(f"its aliases expand to more than {MAX_NODES:,} values (nested aliases: a 'billion laughs')")
    return node


def utf8_text(data: bytes, source: str) -> str:
    """``data`` (a manifest's, pipeline's or other text file's bytes, read from ``source``) as
    text; YamlError naming the first byte that is not UTF-8 (a file saved as Latin-1, or not a
    text file at all)."""
    try:
        return data.decode()
    except UnicodeDecodeError as error:
        problem = f"not UTF-8 text (byte {data[error.start]:#04x} at offset {error.start}); save it as UTF-8"
        raise YamlError(source, problem) from error


def read_text(handle: BinaryIO, source: str) -> str:
    """A manifest's, pipeline's or spec's text from the open file ``handle`` (read from
    ``source``), at most `MAX_BYTES` read: YamlError for more (a device such as /dev/zero never
    ends; a pipe may be a shell's ``<(...)``) and for bytes that are not UTF-8 (`utf8_text`)."""
    data = handle.read(MAX_BYTES + 1)
    if len(data) > MAX_BYTES:
        raise YamlError(source, f"refused: more than the {MAX_BYTES:,} bytes a manifest or pipeline may have")
    return utf8_text(data, source)


def load_yaml(text: str, source: str) -> Any:
    """Parse YAML `text` (read from `source`, named in errors) with PyYAML's safe loader.

    Raises YamlError for invalid YAML and for a duplicate key in any mapping, e.g.
    ``manifest.yaml: duplicate key 'seed' (first given at line 2) at line 5, column 1``.
    """
    loader = None
    try:
        loader = _UniqueKeyLoader(text)  # a SafeLoader subclass: no arbitrary objects; checks the characters
        node = _compose(loader, text)
        return None if node is None else loader.construct_document(node)
    except ValueError as error:
        raise YamlError(source, f"refused: {error}") from error
    except RecursionError as error:  # PyYAML composes nested collections recursively
        raise YamlError(source, "refused: collections nested too deeply") from error
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = error.problem if error.context is None else f"{error.context}: {error.problem}"
        if not isinstance(error, _DuplicateKey):
            what = f"not valid YAML: {what}"
        raise YamlError(source, f"{what}{where}{_quoting_hint(error, text)}") from error
    except yaml.reader.ReaderError as error:  # a control character: PyYAML's message quotes the stream's position only
        line = text.count("\n", 0, error.position) + 1
        column = error.position - (text.rfind("\n", 0, error.position) + 1) + 1
        problem = f"not valid YAML: character {error.character:#06x} ({error.reason}) at line {line}, column {column}"
        raise YamlError(source, problem) from error
    except yaml.YAMLError as error:
        raise YamlError(source, f"not valid YAML: {error}") from error
    finally:
        if loader is not None:
            loader.dispose()
