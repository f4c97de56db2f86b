"""A long ``extends`` chain of pipeline files is named as one (red-team round three): read
recursively, 1,200 files ran out of Python's stack inside a YAML parse and were reported as
"collections nested too deeply" in a file that nests nothing."""

from __future__ import annotations

import shutil

import pytest

from mfsgen.runner.pipeline import MAX_EXTENDS, PipelineError, pipelines_dir, read_pipeline


def _chain(folder, length: int):
    """``p0.yaml`` extends ``p1.yaml`` ... up to a copy of the shipped ``mfs`` pipeline."""
    folder.mkdir()
    shutil.copy(pipelines_dir() / "mfs.yaml", folder / "mfs.yaml")
    for i in range(length):
        (folder / f"p{i}.yaml").write_text(f"extends: {f'p{i + 1}' if i < length - 1 else 'mfs'}\n")
    return folder / "p0.yaml"


def test_a_chain_longer_than_the_bound_is_refused_by_name(tmp_path):
    with pytest.raises(PipelineError, match=f"'extends' chains more than {MAX_EXTENDS} pipelines"):
        read_pipeline(_chain(tmp_path / "long", 1200))


def test_a_chain_within_the_bound_reads_as_its_last_pipeline(tmp_path):
    assert read_pipeline(_chain(tmp_path / "short", MAX_EXTENDS)).steps == read_pipeline(pipelines_dir() / "mfs.yaml").steps
