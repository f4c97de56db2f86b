"""A parquet list's column must hold paths: numbers, lists or structs there were turned into text
(``1``, ``['a']``) and listed as files not found (``list.missing``), and a binary column of real
paths was listed as ``b'/data/x.jpg'``, not found either. Now a column of other values is one
error naming its type, and a binary one is read as a text list's bytes are."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.sources.listing import IngestError, list_inputs
from tests.helpers.photos import write_photos


@pytest.mark.parametrize(
    ("values", "kind"),
    [(pa.array([1, 2]), "int64"), (pa.array([["a.jpg"]]), "list<element: string>"), (pa.array([{"x": 1}]), "struct<x: int64>")],
)
def test_a_column_of_other_values_is_one_error_naming_its_type(tmp_path, values, kind):
    pq.write_table(pa.table({"path": values}), tmp_path / "list.parquet")
    with pytest.raises(IngestError, match=rf"column 'path' holds {kind} values, not paths"):
        list_inputs([{"path": str(tmp_path / "list.parquet")}])
    (tmp_path / "m.yaml").write_text(f"name: t\ninputs:\n  - path: {tmp_path / 'list.parquet'}\n")
    result = CliRunner().invoke(main, ["validate", str(tmp_path / "m.yaml")])
    assert result.exit_code == 1 and f"holds {kind} values, not paths" in result.stderr, result.output


def test_a_binary_column_lists_its_files_and_names_undecodable_bytes(tmp_path):
    write_photos(tmp_path / "photos", 1)
    photo = next((tmp_path / "photos").iterdir())
    column = pa.array([str(photo).encode(), b"caf\xe9.jpg", None], pa.binary()).dictionary_encode()
    pq.write_table(pa.table({"path": column}), tmp_path / "list.parquet")
    found = list_inputs([{"path": str(tmp_path / "list.parquet")}])
    assert [(image.source, image.error_code) for image in found] == [
        (f"photos/{photo.name}", None),  # inside the list's folder, its root
        ("caf\\xe9.jpg", "list.bad_name"),
        ("", "list.empty_path"),
    ]


@pytest.mark.parametrize("kind", [pa.string(), pa.large_string(), pa.binary(), pa.large_binary()])
def test_a_text_or_binary_column_lists_without_pyarrow_16s_view_types(tmp_path, monkeypatch, kind):
    # pyproject allows pyarrow 14, which has neither is_string_view nor is_binary_view
    for name in ("is_string_view", "is_binary_view"):
        monkeypatch.delattr(pa.types, name, raising=False)
    write_photos(tmp_path / "photos", 1)
    photo = next((tmp_path / "photos").iterdir())
    pq.write_table(pa.table({"path": pa.array([f"photos/{photo.name}"], pa.string()).cast(kind)}), tmp_path / "list.parquet")
    found = list_inputs([{"path": str(tmp_path / "list.parquet")}])
    assert [(image.source, image.error_code) for image in found] == [(f"photos/{photo.name}", None)]
