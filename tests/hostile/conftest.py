"""Fixtures of the hostile tests: a small output folder, and a copy of it for each test to edit."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.helpers.shards import build_output


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Two samples in one shard, built once per test module."""
    return build_output(tmp_path_factory.mktemp("hostile_output") / "out", n=2, samples_per_shard=2)


@pytest.fixture
def out(built, tmp_path) -> Path:
    """A copy of ``built``'s folder (links kept as links) that a test may edit or attack."""
    return Path(shutil.copytree(built.root, tmp_path / "out", symlinks=True))
