"""verify, stats, preview, export and merge read an output on object storage (an S3 server on
127.0.0.1) as they read a local one, with the same storage options as `run`; curate says clearly
that it does not."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.loaders.export import export
from mfsgen.loaders.reader import open_dataset
from mfsgen.loaders.stats import compute_stats
from mfsgen.runner.merge import merge
from mfsgen.shards.verify import verify_output
from tests.helpers.s3 import bucket_storage, s3_bucket
from tests.loaders.formats import run_with_optional_members

BUCKET = "inspect"


@pytest.fixture(scope="module")
def remote(tmp_path_factory):
    """(local output, its URL, storage options): the same folder on disk and on the server."""
    local = run_with_optional_members(tmp_path_factory.mktemp("local"), count=3)
    with s3_bucket(BUCKET) as options:
        fs, _ = bucket_storage(BUCKET, options).filesystem(f"s3://{BUCKET}")
        fs.put(f"{local}/", f"{BUCKET}/out", recursive=True)
        yield local, f"s3://{BUCKET}/out", options


def cli_options(options: dict) -> list[str]:
    return [arg for key, value in options.items() for arg in ("--storage-option", f"{key}={value}")]


def test_verify_and_stats_read_a_url(remote):
    local, url, options = remote
    report = verify_output(url, storage_options=options)
    assert report.ok, [str(p) for p in report.problems]
    assert (report.samples, report.members, report.tars) == (lambda r: (r.samples, r.members, r.tars))(verify_output(local))
    remote_stats, local_stats = compute_stats(url, storage_options=options), compute_stats(local)
    assert {**remote_stats, "output": None} == {**local_stats, "output": None}
    done = CliRunner().invoke(main, ["verify", url, "--no-progress", *cli_options(options)])
    assert done.exit_code == 0 and "no problems" in done.output, done.output


def test_preview_and_export_read_a_url(remote, tmp_path):
    local, url, options = remote
    for name, source in (("local", str(local)), ("remote", url)):
        args = ["preview", source, "-o", str(tmp_path / f"{name}.png"), *(cli_options(options) if name == "remote" else [])]
        assert CliRunner().invoke(main, args).exit_code == 0
    assert (tmp_path / "local.png").read_bytes() == (tmp_path / "remote.png").read_bytes()
    export(local, tmp_path / "mine", "kitti", progress=False)
    result = CliRunner().invoke(
        main, ["export", url, "--format", "kitti", str(tmp_path / "theirs"), "--no-progress", *cli_options(options)]
    )
    assert result.exit_code == 0, result.output
    files = sorted(p.relative_to(tmp_path / "mine") for p in (tmp_path / "mine").rglob("*.png"))
    assert files and files == sorted(p.relative_to(tmp_path / "theirs") for p in (tmp_path / "theirs").rglob("*.png"))
    assert all((tmp_path / "mine" / f).read_bytes() == (tmp_path / "theirs" / f).read_bytes() for f in files)
    assert json.loads((tmp_path / "theirs" / "mfsgen_export.json").read_text())["source"] == url


def test_merge_and_several_folders_read_urls(remote, tmp_path):
    local, url, options = remote
    joined = open_dataset([url, local], storage_options=options)
    assert len(joined) == 2 * len(open_dataset(local))
    globbed = open_dataset(f"s3://{BUCKET}/o*", storage_options=options)  # listed with the options
    assert globbed.root == url and len(globbed) == len(open_dataset(local))
    merged = f"s3://{BUCKET}/merged"
    summary = merge([url, local], merged, storage_options=options)
    assert summary["samples"] == 2 * len(open_dataset(local, status=None))
    report = verify_output(merged, storage_options=options)
    assert report.ok, [str(p) for p in report.problems]
    again = CliRunner().invoke(main, ["merge", url, str(local), "--out", f"s3://{BUCKET}/merged2", *cli_options(options)])
    assert again.exit_code == 0, again.output
    assert verify_output(f"s3://{BUCKET}/merged2", storage_options=options).ok


def test_curate_says_it_reads_local_folders_only(remote, tmp_path):
    _, url, options = remote
    model = tmp_path / "model.onnx"
    model.write_bytes(b"")
    result = CliRunner().invoke(main, ["curate", url, "--model", str(model)])
    assert result.exit_code == 1 and "local output folders only" in result.output, result.output


def test_verify_reports_objects_below_the_name_of_a_file_it_writes(remote):
    """S3 lists ``shards/000000.tar`` once when objects are also below that name; a copy to disk fails."""
    _, url, options = remote
    fs, _ = bucket_storage(BUCKET, options).filesystem(url)
    below = f"{BUCKET}/below"
    fs.copy(f"{BUCKET}/out/", below, recursive=True)
    for name in ("shards/000000.tar/x", "index.parquet/y/z", "shards/wids.json/w"):
        fs.pipe_file(f"{below}/{name}", b"not mfsgen's")
    extra = sorted(p.detail for p in verify_output(f"s3://{below}", storage_options=options).problems)
    assert extra == [
        "index.parquet/y/z is an object below index.parquet, a file mfsgen writes there",
        "shards/000000.tar/x is an object below shards/000000.tar, a file mfsgen writes there",
        "shards/wids.json/w is an object below shards/wids.json, a file mfsgen writes there",
    ]
