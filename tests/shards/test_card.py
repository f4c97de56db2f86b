"""The dataset card: `datasets.load_dataset(OUT)` reads exactly the successful samples; `wids` too."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from mfsgen.depth.zoo import ZOO
from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import TooManyFailures, run
from mfsgen.shards.card import write_dataset_card
from mfsgen.shards.members import decode_member
from tests.helpers.photos import write_photos
from tests.helpers.shards import build_output


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A real run: two unreadable files sort first, so the first tar holds no sample at all."""
    tmp = tmp_path_factory.mktemp("card")
    folder = tmp / "photos"
    write_photos(folder, 3)
    for name in ("a_broken.jpg", "b_broken.jpg"):
        (folder / name).write_bytes(b"not an image")
    raw = {
        "name": "card_test",
        "seed": 3,
        "inputs": [{"path": str(folder), "name": "photos"}],
        "output": {"dir": str(tmp / "out"), "samples_per_shard": 2},
        "executor": {"backend": "sequential"},
    }
    manifest = manifest_module.validate(raw)
    summary = run(manifest, progress=False)
    return tmp / "out", summary, manifest_module.redacted(manifest)


def front_matter(text: str) -> dict:
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n", 2)[1])


def test_load_dataset_of_the_folder_yields_exactly_the_ok_samples_with_images(finished_run, tmp_path):
    datasets = pytest.importorskip("datasets")
    out, summary, manifest = finished_run
    card = Path(write_dataset_card(out, summary, manifest, None))
    meta = front_matter(card.read_text())
    assert meta["configs"][0]["data_files"][0]["path"] == ["shards/000001.tar", "shards/000002.tar"]  # 000000 is empty
    hf = datasets.load_dataset(str(out), split="train", cache_dir=str(tmp_path / "hf"))
    index = pq.read_table(out / "index.parquet").to_pylist()
    ok = [row for row in index if row["status"] == "ok"]
    assert summary["ok"] == len(ok) == 3 and hf.num_rows == 3
    assert sorted(hf["__key__"]) == sorted(row["key"] for row in ok)
    ds = open_dataset(out)
    by_key = {ds.key(i): i for i in range(len(ds))}
    for item in hf:
        sample = ds[by_key[item["__key__"]]]
        np.testing.assert_array_equal(np.asarray(item["left.png"].convert("RGB")), sample["left"])
        np.testing.assert_array_equal(np.asarray(item["right.png"].convert("RGB")), sample["right"])
        np.testing.assert_array_equal(np.asarray(item["mask.png"]) == 255, sample["covered"])
        np.testing.assert_array_equal(decode_member("disp.exr", item["disp.exr"]), sample["disparity"])  # EXR stays bytes
        assert item["json"]["source"] == sample["provenance"]["source"]  # json becomes a struct


def test_card_states_pipeline_counts_sources_and_model(finished_run):
    out, summary, manifest = finished_run
    text = Path(write_dataset_card(out, summary, manifest, None)).read_text()
    assert "| 5 | 3 | 2 | 3 |" in text  # inputs, samples, failed, tars
    assert "| photos | 3 |" in text
    assert "Failures by stage: decode 2." in text
    assert "`builtin`" in text and "not training" in text
    assert yaml.safe_dump(manifest, sort_keys=False).strip() in text
    assert "Non-commercial" not in text


def test_a_non_commercial_model_is_stated_prominently(finished_run):
    out, summary, manifest = finished_run
    entry = ZOO["depth_anything_v2_large"]
    text = Path(write_dataset_card(out, summary, manifest, entry)).read_text()
    body = text.split("---\n", 2)[2]
    assert "non-commercial" in front_matter(text)["tags"]
    assert body.splitlines()[2].startswith("> **Non-commercial.** The depth model") and "CC-BY-NC-4.0" in body.splitlines()[2]
    assert (
        "`depth_anything_v2_large`: Depth Anything V2 large (ViT-L), dynamic shape. Licence of the weights: **CC-BY-NC-4.0**"
        in body
    )
    commercial = Path(write_dataset_card(out, summary, manifest, ZOO["depth_anything_v2_small"])).read_text()
    assert "Non-commercial" not in commercial and "non-commercial" not in front_matter(commercial)["tags"]


def test_a_model_fill_s_network_is_named_with_its_digest_and_licence(finished_run):
    out, summary, manifest = finished_run
    assert "Inpainting model" not in Path(write_dataset_card(out, summary, manifest, None)).read_text()
    fill = {"mode": "pass", "model": "lama", "model_sha256": "ab" * 32}
    text = Path(write_dataset_card(out, {**summary, "inpaint": fill}, manifest, None)).read_text()
    section = text.split("## Inpainting model\n", 1)[1].split("\n## ", 1)[0]
    assert f"- `lama` (SHA-256 `{'ab' * 32}`): Big LaMa" in section and "Licence of the weights: **Apache-2.0**" in section
    assert "`inpaint_model_sha256`" in section


def test_a_non_commercial_source_dataset_is_stated_prominently(finished_run):
    out, summary, manifest = finished_run
    kitti = {**manifest, "inputs": [{**manifest["inputs"][0], "recipe": "kitti_raw_left"}]}  # dataset "photos"
    text = Path(write_dataset_card(out, summary, kitti, None)).read_text()
    banner = text.split("---\n", 2)[2].splitlines()[2]
    assert banner.startswith("> **Non-commercial.**") and "`photos`" in banner and "CC BY-NC-SA 3.0" in banner
    assert "non-commercial" in front_matter(text)["tags"]


def test_a_method_without_depth_names_no_depth_model(tmp_path):
    """The affine baseline's rows have no model: the card named an empty "``: a user-supplied
    model" whose licence was unknown."""
    write_photos(tmp_path / "photos", 2)
    raw = {"name": "affine", "pipeline": "affine", "inputs": [{"path": str(tmp_path / "photos")}]}
    raw |= {"output": {"dir": str(tmp_path / "out")}, "executor": {"backend": "sequential"}}
    run(manifest_module.validate(raw), progress=False)
    section = (tmp_path / "out" / "README.md").read_text().split("## Depth model\n\n", 1)[1].split("\n\n", 1)[0]
    assert section == "- none: the synthesis method uses no depth (e.g. `affine`)."


def test_a_run_whose_every_input_failed_still_names_its_depth_model(tmp_path):
    """No sample, so no row names a model: the card of a pipeline with depth said "none: the
    synthesis method uses no depth"."""
    write_photos(tmp_path / "photos", 2)
    raw = {"name": "failed", "inputs": [{"path": str(tmp_path / "photos")}], "images": {"min_size": [4000, 3000]}}
    raw |= {"output": {"dir": str(tmp_path / "out")}, "executor": {"backend": "sequential"}}
    with pytest.raises(TooManyFailures):
        run(manifest_module.validate(raw), progress=False)
    section = (tmp_path / "out" / "README.md").read_text().split("## Depth model\n\n", 1)[1].split("\n\n", 1)[0]
    assert section.startswith("- `builtin`: mfsgen's weight-free heuristic")


def test_card_uses_the_glob_when_every_tar_has_samples(tmp_path):
    built = build_output(tmp_path / "out", n=4)
    write_dataset_card(built.root, {}, {"name": "globbed"})
    assert front_matter((built.root / "README.md").read_text())["configs"][0]["data_files"][0]["path"] == "shards/*.tar"


def test_wids_reads_the_shard_index(finished_run):
    wids = pytest.importorskip("wids")
    out, summary, manifest = finished_run
    write_dataset_card(out, summary, manifest, None)
    index = json.loads((out / "shards" / "wids.json").read_text())
    assert [s["nsamples"] for s in index["shardlist"]] == [2, 1]
    decode = lambda s: {k: (decode_member(k[1:], v.getvalue()) if k.startswith(".") else v) for k, v in s.items()}  # noqa: E731
    ds = wids.ShardListDataset(str(out / "shards" / "wids.json"), localname=lambda url: url, transformations=[decode])
    reader = open_dataset(out)
    assert len(ds) == len(reader) == 3
    for i in range(3):
        sample = ds[i]
        assert sample["__key__"] == reader.key(i)
        np.testing.assert_array_equal(sample[".left.png"], reader[i]["left"])
        np.testing.assert_array_equal(sample[".disp.exr"], reader[i]["disparity"])


def test_the_card_s_loading_code_runs_as_written(finished_run, tmp_path, monkeypatch):
    pytest.importorskip("datasets")
    pytest.importorskip("webdataset")
    out, summary, manifest = finished_run
    text = Path(write_dataset_card(out, summary, manifest, None)).read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(out)
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    names: dict = {}
    exec(compile(code, "README.md", "exec"), names)
    assert len(names["ds"]) == names["hf"].num_rows == 3
    assert names["disparity"].ndim == 2 and len(list(names["wd"])) == 3
