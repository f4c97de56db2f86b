"""What a cluster's workers compare (mfsgen.common.software): mfsgen's code and data, not what else
its folder holds; Python by major.minor."""

from __future__ import annotations

import platform

from mfsgen.common.software import differences, package_digest, software


def test_the_package_digest_follows_code_and_data_only(tmp_path):
    package = tmp_path / "mfsgen"
    (package / "depth" / "data").mkdir(parents=True)
    (package / "__init__.py").write_text("__version__ = '0.1.0'\n")
    (package / "depth" / "data" / "zoo.yaml").write_text("models: {}\n")
    before = package_digest(package)
    (package / "__init__.py~").write_text("an editor's backup")
    (package / "NOTES.txt").write_text("a note")
    (package / "__pycache__").mkdir()
    (package / "__pycache__" / "x.py").write_text("compiled")
    assert package_digest(package) == before
    (package / "depth" / "data" / "zoo.yaml").write_text("models: {a: 1}\n")
    assert package_digest(package) != before
    (package / "depth" / "data" / "zoo.yaml").write_text("models: {}\n")
    (package / "depth" / "data" / "zoo.yaml").rename(package / "depth" / "zoo.yaml")
    assert package_digest(package) != before  # a moved file is another package


def test_python_is_compared_by_major_minor_and_the_machine_by_its_type():
    here = software()
    assert here["python"] == ".".join(platform.python_version_tuple()[:2])
    assert here["machine"] == platform.machine()
    other = "aarch64" if here["machine"] != "aarch64" else "x86_64"
    assert differences(here, {**here, "machine": other}) == [f"machine {other} here, {here['machine']} in the run"]
    assert differences(here, {**here, "numpy": "1.0"}) == [f"numpy 1.0 here, {here['numpy']} in the run"]
    assert differences(here, dict(here)) == []
