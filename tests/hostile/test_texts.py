"""Texts no path can hold, and YAML read outside a manifest (red-team round three).

A NUL character in a list entry stopped the whole run (``embedded null byte``, a traceback in
`mfsgen validate`); in a manifest's path it was a traceback. A control character anywhere in a
manifest was PyYAML's traceback. A ``--spec`` file of `mfsgen eval` and `mfsgen curate` was read
with plain ``yaml.safe_load``: a duplicate key kept its last value unsaid, Latin-1 bytes and deep
nesting were tracebacks; a Latin-1 ``calib.txt`` was Python's decode error, naming no file; a
``--set`` value of nested aliases was checked as a setting, value by value (10^8 in 11 s); a
``--spec /dev/zero`` was read until memory ran out."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.sources.listing import list_inputs
from tests.helpers.photos import write_photos
from tests.hostile.test_eval_inputs import HEIGHT, WIDTH, _eval, scene  # noqa: F401  (scene: a fixture)


def _lists(folder, entries: list[str]) -> list:
    """``entries`` written as a .txt, a .csv and a parquet list in ``folder``."""
    (folder / "list.txt").write_text("".join(f"{entry}\n" for entry in entries))
    (folder / "list.csv").write_text("path\n" + "".join(f'"{entry}"\n' for entry in entries))
    pq.write_table(pa.table({"path": entries}), folder / "list.parquet")
    return [folder / name for name in ("list.txt", "list.csv", "list.parquet")]


def test_a_list_entry_holding_a_nul_is_a_failure_row_and_the_run_goes_on(tmp_path):
    photo = write_photos(tmp_path / "data", 1)[0].name
    for listed in _lists(tmp_path / "data", [photo, "a\0b.jpg", f"{photo}\0../../etc/passwd"]):
        found = [(image.source, image.error_code) for image in list_inputs([{"path": str(listed)}])]
        assert found == [(photo, None), ("a\\x00b.jpg", "list.bad_name"), (f"{photo}\\x00../../etc/passwd", "list.bad_name")]
    manifest = tmp_path / "m.yaml"
    manifest.write_text(
        f"name: t\ninputs:\n  - path: {tmp_path / 'data/list.parquet'}\noutput:\n  dir: {tmp_path / 'out'}\n"
        "executor:\n  backend: sequential\nimages:\n  max_long_side: 64\n"
    )
    result = CliRunner().invoke(main, ["validate", str(manifest)])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, ["run", str(manifest), "--no-progress"])
    assert result.exit_code == 0, result.output
    rows = pq.read_table(tmp_path / "out/index.parquet", columns=["status", "error_code", "error"]).to_pylist()
    assert [row["status"] for row in rows] == ["ok", "failed", "failed"]
    assert "holds a NUL character" in rows[1]["error"] and rows[1]["error_code"] == "list.bad_name"


@pytest.mark.parametrize("entry", ["x" * 300 + ".jpg", "/".join(["folder"] * 700) + "/a.jpg"], ids=["name", "path"])
def test_a_list_entry_too_long_for_any_file_is_a_bad_name_not_a_missing_file(tmp_path, entry):
    """ENAMETOOLONG read as "list.missing: cannot be read: File name too long", as if the file
    might appear: no file can have that name."""
    photo = write_photos(tmp_path / "data", 1)[0].name
    for listed in _lists(tmp_path / "data", [photo, entry]):
        images = list_inputs([{"path": str(listed)}])
        assert [image.error_code for image in images] == [None, "list.bad_name"]
        assert "name too long for the file system" in images[1].error


@pytest.mark.parametrize(
    ("inputs", "output", "extra", "key"),
    [  # YAML's double quotes read \0 as the NUL character
        ("{root}/photos", '"{root}/out\\0put"', "", "output.dir"),
        ('"{root}/photos\\0"', "{root}/out", "", "inputs[0].path"),
        ("{root}/photos", "{root}/out", 'depth:\n  model: "a\\0b.onnx"\n', "depth.model"),
    ],
)
def test_a_manifest_text_holding_a_nul_is_named_by_its_key(tmp_path, inputs, output, extra, key):
    write_photos(tmp_path / "photos", 1)
    text = f"name: t\ninputs:\n  - path: {inputs}\noutput:\n  dir: {output}\n{extra}"
    (tmp_path / "m.yaml").write_text(text.replace("{root}", str(tmp_path)))
    result = CliRunner().invoke(main, ["validate", str(tmp_path / "m.yaml")])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    assert f"{key}: holds a NUL character" in result.stderr, result.output


def test_a_control_character_in_a_manifest_is_named_with_its_line(tmp_path):
    (tmp_path / "m.yaml").write_text(f"name: t\ninputs:\n  - path: {tmp_path}\n\x07\n")
    result = CliRunner().invoke(main, ["validate", str(tmp_path / "m.yaml")])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    assert "not valid YAML: character 0x0007 (special characters are not allowed) at line 4, column 1" in result.stderr


# nine levels of ten aliases each: 10^9 values once expanded
_LAUGHS = b"a: &a [x, x, x, x, x, x, x, x, x, x]\n" + b"".join(
    b"%c: &%c [%s]\n" % (98 + i, 98 + i, b", ".join([b"*%c" % (97 + i)] * 10)) for i in range(8)
)


@pytest.mark.parametrize(
    ("data", "problem"),
    [
        (b"normalisation: none\nnormalisation: imagenet\n", "duplicate key 'normalisation' (first given at line 1)"),
        ("left: caf\xe9\n".encode("latin-1"), "not UTF-8 text (byte 0xe9 at offset 9)"),
        (b"[" * 5000 + b"]" * 5000, "refused: collections nested too deeply"),
        (_LAUGHS, "its aliases expand to more than 1,000,000 values"),
    ],
)
@pytest.mark.parametrize("command", ["eval", "curate"])
def test_a_spec_file_gets_a_manifests_yaml_checks(tmp_path, data, problem, command):
    (tmp_path / "spec.yaml").write_bytes(data)
    (tmp_path / "s.onnx").write_bytes(b"not read: the spec is refused first")
    if command == "eval":
        args = ["eval", "--benchmark", "middlebury", "--root", str(tmp_path), "--model", str(tmp_path / "s.onnx")]
    else:
        args = ["curate", str(tmp_path), "--model", str(tmp_path / "s.onnx")]
    result = CliRunner().invoke(main, [*args, "--spec", str(tmp_path / "spec.yaml")])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    assert f"{tmp_path / 'spec.yaml'}: " in result.stderr and problem in result.stderr, result.stderr


def test_a_calib_txt_that_is_not_utf8_is_named(scene, tmp_path):  # noqa: F811
    calib = scene / "Scene" / "calib.txt"
    calib.write_bytes(calib.read_bytes() + "note=caf\xe9\n".encode("latin-1"))
    (tmp_path / "pred").mkdir()
    np.save(tmp_path / "pred" / "Scene.npy", np.full((HEIGHT, WIDTH), 5.0, np.float32))
    result = _eval(scene, "--pred", str(tmp_path / "pred"))
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output
    assert f"{calib}: not UTF-8 text (byte 0xe9 at offset" in result.output


def test_a_set_value_of_nested_aliases_is_refused_before_it_is_checked(tmp_path):
    # checked as a setting, its 10^8 values took 11 s, ten times that for each further level
    levels = ["&a [" + ", ".join(["1"] * 10) + "]"]
    levels += [f"&{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 10) + "]" for i in range(7)]
    write_photos(tmp_path / "photos", 1)
    (tmp_path / "m.yaml").write_text(f"name: t\ninputs:\n  - path: {tmp_path / 'photos'}\noutput:\n  dir: {tmp_path / 'out'}\n")
    result = CliRunner().invoke(main, ["validate", str(tmp_path / "m.yaml"), "--set", f"synthesis.views=[{', '.join(levels)}]"])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    assert "refused: its aliases expand to more than 1,000,000 values" in result.stderr, result.stderr


def test_a_spec_that_never_ends_is_refused_after_its_bound(tmp_path):
    # /dev/zero: read whole, it took all the memory there was (a MemoryError under this 2 GiB limit)
    (tmp_path / "s.onnx").write_bytes(b"")
    model = ["--model", str(tmp_path / "s.onnx"), "--spec", "/dev/zero"]
    args = ["eval", "--benchmark", "middlebury", "--root", str(tmp_path), *model]
    limit = 2 << 30
    result = subprocess.run(
        [sys.executable, "-m", "mfsgen.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit)),
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "/dev/zero: refused: more than the 4,194,304 bytes a manifest or pipeline may have" in result.stderr


def test_a_storage_option_of_nested_aliases_is_refused():
    """``--storage-option`` values are YAML too: read with the manifests' checks, not plain
    ``yaml.safe_load`` (which expanded this one to 10^7 values before fsspec saw it)."""
    levels = ["a: &a [x, x, x, x, x, x, x, x, x, x]"]
    levels += [f"{chr(98 + n)}: &{chr(98 + n)} [{', '.join([f'*{chr(97 + n)}'] * 10)}]" for n in range(6)]
    result = CliRunner().invoke(main, ["verify", ".", "--storage-option", "key={" + ", ".join(levels) + "}"])
    assert result.exit_code == 2
    assert "--storage-option key: refused: its aliases expand to more than 1,000,000 values" in result.output
