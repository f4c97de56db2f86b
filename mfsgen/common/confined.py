"""Folders mfsgen writes into stay inside themselves: no symbolic link below them.

A link planted in an output folder (``OUT/shards -> ~/photos``, ``DEST/000001 -> ~/work``, a file
link counted as a finished sample) would make a write land outside the folder, or carry foreign
bytes into it. Writers refuse such a folder before writing anything (`mfsgen.runner.safety`,
`mfsgen.loaders.export`). Below a folder without links every real path stays inside it, so links
are all there is to find; hard links need no refusal, as every file is replaced by a rename
(`mfsgen.common.atomic`), never written through.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path


def links_below(root: Path, names: Iterable[str]) -> list[str]:
    """The entries named ``names`` (relative to the folder ``root``, '/'-separated) that are
    symbolic links (dangling ones too), and every link below those that are folders, as sorted
    relative paths. Walks without following links."""
    found = []
    folders = []
    for name in names:
        path = root / name
        if path.is_symlink():
            found.append(name)
        elif path.is_dir():
            folders.append((path, name))
    while folders:  # a stack rather than recursion: any depth of nested folders
        folder, relative = folders.pop()
        with os.scandir(folder) as entries:
            for entry in entries:
                name = f"{relative}/{entry.name}"
                if entry.is_symlink():
                    found.append(name)
                elif entry.is_dir(follow_symlinks=False):
                    folders.append((Path(entry.path), name))
    return sorted(found)


def describe_links(found: list[str], root: Path) -> str:
    """One line naming the links `links_below` found in ``root`` (the first five)."""
    shown = ", ".join(f"{name} -> {os.readlink(root / name)}" for name in found[:5])
    more = f" and {len(found) - 5} more" if len(found) > 5 else ""
    return f"{root} holds symbolic links where mfsgen writes: {shown}{more}"
