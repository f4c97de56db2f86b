"""Pipelines: files in pipelines/, overrides (--set, sections), and the depth source deciding how
its maps are used."""

from __future__ import annotations

import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.common.codecs import decode_exr
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.pipeline import (
    list_pipelines,
    pipelines_dir,
    read_pipeline,
)
from mfsgen.runner.run import run
from mfsgen.synthesis.methods import METHODS
from tests.helpers.onnx_models import make_midas_small_like
from tests.helpers.photos import write_photos

REPO = Path(__file__).resolve().parents[2]


def manifest(folder: Path, out: Path, **sections) -> dict:
    raw = {"name": "p", "inputs": [{"path": str(folder)}], "output": {"dir": str(out), "samples_per_shard": 4}}
    return {**raw, "executor": {"backend": "sequential"}, **sections}


def test_every_pipeline_file_resolves_to_valid_settings():
    names = {p.name for p in list_pipelines()}
    assert {"mfs", "mfs_released", "mfs_no_sharpen", "mfs_black_fill", "ground_truth"} <= names
    for name in names:
        resolved = manifest_module.validate(
            manifest(
                Path("in"),
                Path("out"),
                pipeline=name,
                depth={"precomputed": {"pattern": "{stem}.npy"}} if name == "ground_truth" else {},
            )
        )
        assert resolved.pipeline == name
        needs_depth = METHODS[resolved.settings("synthesis").method].uses_depth
        expected = ["images", "depth", "synthesis", "encode"] if needs_depth else ["images", "synthesis", "encode"]
        assert [step.name for step in resolved.steps] == expected


def test_ablation_pipelines_differ_from_mfs_only_in_their_setting():
    def synthesis(pipeline: str = "mfs") -> dict:
        return manifest_module.validate(manifest(Path("in"), Path("out"), pipeline=pipeline)).as_dict()["synthesis"]

    base = synthesis()
    assert synthesis("mfs_no_sharpen") == base | {"sharpen": False}
    assert synthesis("mfs_black_fill") == base | {"fill": "black"}
    assert synthesis("mfs_released") == base | {"rule": "released"}
    assert synthesis("mfs_inpaint") == base | {"fill": "inpaint"}
    zerostereo = {"rule": "zerostereo", "normalise": "minmax", "dilate": True, "fill": "inpaint_model"}
    assert synthesis("zerostereo") == base | zerostereo | {"inpaint_model": synthesis("zerostereo")["inpaint_model"]}
    assert synthesis("zerostereo")["inpaint_model"]["model"] == "lama"


def test_the_zerostereo_docs_say_what_its_pipeline_does():
    """docs/synthesis.md said the pipeline does not reproduce the flip-consistency confidence map it turns on."""
    depth = manifest_module.validate(manifest(Path("in"), Path("out"), pipeline="zerostereo")).as_dict()["depth"]
    text = " ".join((REPO / "docs" / "synthesis.md").read_text().split())
    section = text[text.index("ZeroStereo (Wang et al.") :]
    missing = section[section.index("What it does not reproduce:") :].split(". ")[0]
    assert depth["flip_consistency"] and "depth.flip_consistency: true" in section and "flip" not in missing


def test_overrides_apply_in_order_pipeline_then_section_then_set():
    raw = manifest(Path("in"), Path("out"), synthesis={"fill": "black", "rule": "released"})
    resolved = manifest_module.validate(raw, assignments=["synthesis.rule=width", "synthesis.max_disparity=[0.05, 0.1]"])
    synthesis = resolved.settings("synthesis")
    assert synthesis.fill == "black"
    assert synthesis.rule == "width" and synthesis.max_disparity == (0.05, 0.1)


def test_set_reaches_one_key_of_a_mapping_setting():
    """--set depth.precomputed.scale=... said "expected STEP.SETTING=VALUE"; the mapping's other keys stay."""
    raw = manifest(
        Path("in"), Path("out"), pipeline="ground_truth", depth={"precomputed": {"pattern": "{stem}.png", "kind": "disparity"}}
    )
    depth = manifest_module.validate(raw, assignments=["depth.precomputed.scale=0.00390625"]).as_dict()["depth"]
    given = {key: depth["precomputed"][key] for key in ("pattern", "kind", "scale")}
    assert given == {"pattern": "{stem}.png", "kind": "disparity", "scale": 0.00390625}
    with pytest.raises(manifest_module.ManifestError, match=r"e.g. depth.precomputed.scale=0.00390625\)$"):
        manifest_module.validate(raw, assignments=["depth.precomputed..scale=1"])


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("synthesis.fill=grey", "synthesis.fill: 'grey' is not one of"),
        ("synthesis.colour=red", "synthesis: unknown key 'colour'"),
        ("warp.fill=black", "'warp' is not a step of pipeline mfs"),
        ("synthesis", "expected STEP.SETTING=VALUE"),
        ("images.max_long_side=0", "images.max_long_side: 0 is less than the minimum of 1"),
        ("synthesis.max_disparity=[225, 50]", "synthesis.max_disparity: [225.0, 50.0] has its lower bound"),
        ("encode.disparity_precision=1/3", "encode.disparity_precision: must be 'exact' or '1/N'"),
        ("encode.png_level=13", "encode.png_level: 13 is greater than the maximum of 12"),
        (
            "synthesis.fill=@x",
            "--set 'synthesis.fill=@x': the value is not valid YAML (found character '@' that cannot start any token); quote",
        ),
    ],
)
def test_set_is_validated_like_the_manifest(assignment, message):
    with pytest.raises(manifest_module.ManifestError) as error:
        manifest_module.validate(manifest(Path("in"), Path("out")), assignments=[assignment])
    assert message in str(error.value) and "\n" not in str(error.value)


def test_unknown_pipeline_names_the_known_ones():
    with pytest.raises(manifest_module.ManifestError, match="unknown pipeline 'mfz'; known: .*mfs"):
        manifest_module.validate(manifest(Path("in"), Path("out"), pipeline="mfz"))


def test_a_step_whose_needs_nothing_before_it_gives_is_named(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"description": "x", "steps": ["depth", "images", {"synthesis": {}}, "encode"]}))
    with pytest.raises(manifest_module.ManifestError, match="depth: needs image, which no step before it gives"):
        manifest_module.validate(manifest(Path("in"), Path("out"), pipeline=str(path)))


def test_a_pipeline_names_its_steps_and_only_the_settings_it_changes(tmp_path):
    """Defaults live in the settings dataclasses; `extends` takes another pipeline's steps."""
    child = tmp_path / "child.yaml"
    child.write_text(yaml.safe_dump({"description": "x", "extends": "mfs", "settings": {"synthesis": {"fill": "black"}}}))
    # a pipeline beside it: extends finds mfs next to the file, so copy it there
    (tmp_path / "mfs.yaml").write_text((pipelines_dir() / "mfs.yaml").read_text())
    resolved = manifest_module.validate(manifest(Path("in"), Path("out"), pipeline=str(child)))
    mfs = manifest_module.validate(manifest(Path("in"), Path("out")))
    assert [s.name for s in resolved.steps] == [s.name for s in mfs.steps]
    assert resolved.as_dict()["synthesis"] == mfs.as_dict()["synthesis"] | {"fill": "black"}
    assert read_pipeline(child).steps[2] == ("synthesis", {"method": "mfs", "fill": "black"})
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text(yaml.safe_dump({"extends": "mfs", "settings": {"warp": {"x": 1}}}))
    with pytest.raises(ValueError, match="settings for 'warp', which is not one of its steps"):
        read_pipeline(wrong)


def test_a_pipeline_of_ones_own_extends_a_shipped_one_by_name(tmp_path):
    """`extends: mfs` in a pipeline kept elsewhere was refused ("not a pipeline beside it"): only a
    copy of mfs.yaml beside it, or the clone's path, reached it."""
    child = tmp_path / "mine.yaml"
    child.write_text(yaml.safe_dump({"extends": "mfs_black_fill", "settings": {"synthesis": {"sharpen": False}}}))
    assert read_pipeline(child).steps[2] == ("synthesis", {"method": "mfs", "fill": "black", "sharpen": False})
    (tmp_path / "mfs_black_fill.yaml").write_text(yaml.safe_dump({"extends": "mfs"}))  # one beside it comes first
    assert read_pipeline(child).steps[2] == ("synthesis", {"method": "mfs", "sharpen": False})
    child.write_text(yaml.safe_dump({"extends": "mfs_blak_fill"}))
    with pytest.raises(ValueError, match=r"neither a pipeline beside it nor a shipped one .*; did you mean `mfs_black_fill`\?"):
        read_pipeline(child)


def test_a_depth_step_before_a_method_without_depth_is_refused():
    with pytest.raises(
        manifest_module.ManifestError, match="depth: gives depth, depth_kind, depth_info, which no later step uses"
    ):
        manifest_module.validate(manifest(Path("in"), Path("out"), pipeline="mfs"), assignments=["synthesis.method=affine"])


def test_cli_pipelines_list_and_set(tmp_path):
    runner = CliRunner()
    listing = runner.invoke(main, ["pipelines", "list"])
    assert listing.exit_code == 0 and "mfs_black_fill" in listing.output and str(pipelines_dir()) in listing.output
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(manifest(folder, tmp_path / "out")))
    result = runner.invoke(main, ["run", str(path), "--set", "synthesis.fill=black", "--no-progress"])
    assert result.exit_code == 0, result.output
    rows = pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()
    assert all(r["background"] is None and r["method"] == "mfs" for r in rows)
    bad = runner.invoke(main, ["run", str(path), "--set", "synthesis.fill=grey"])
    assert bad.exit_code == 2 and "synthesis.fill" in bad.output


def test_a_model_whose_output_is_pixel_disparity_is_used_as_is(tmp_path):
    """The depth source decides: output_kind disparity means no random scale (it was rescaled)."""
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    model = make_midas_small_like(tmp_path / "disparity_net.onnx")
    depth = {"model": str(model), "spec": {"normalisation": "none", "output_kind": "disparity"}}
    disparities = []
    for seed in (1, 2):  # a random scale would differ between seeds
        out = tmp_path / f"out{seed}"
        summary = run(manifest_module.validate(manifest(folder, out, depth=depth, seed=seed)), progress=False)
        assert summary["ok"] == 2
        row = pq.read_table(out / "index.parquet").to_pylist()[0]
        assert row["scale"] == pytest.approx(row["disp_max"])
        with tarfile.open(out / row["tar"]) as tar:
            disparities.append(decode_exr(tar.extractfile(f"{row['key']}.disp.exr").read()))
    np.testing.assert_array_equal(disparities[0], disparities[1])


def test_a_non_editable_install_finds_its_pipelines(tmp_path):
    """`pip install .` into a fresh virtualenv (dependencies borrowed from this one) runs
    `pipeline: mfs` from a folder outside the checkout."""
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(REPO)],
        check=True,
        capture_output=True,
    )
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    # the dependencies come from this environment's site-packages, but not its editable mfsgen
    deps = [p for p in sys.path if p.endswith("site-packages")]
    (Path(site) / "deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(next(wheels.glob("*.whl")))],
        check=True,
        capture_output=True,
    )
    work = tmp_path / "elsewhere"
    folder = work / "photos"
    write_photos(folder, 2)
    (work / "m.yaml").write_text(yaml.safe_dump(manifest(folder, work / "out") | {"pipeline": "mfs"}))
    result = subprocess.run(
        [str(python), "-m", "mfsgen.cli", "run", "m.yaml", "--no-progress"], cwd=work, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    where = subprocess.run(
        [str(python), "-c", "from mfsgen.runner.pipeline import pipelines_dir; print(pipelines_dir())"],
        cwd=work,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert where.strip().startswith(site)
    assert pq.read_table(work / "out" / "index.parquet").num_rows == 2


def test_a_method_without_depth_has_no_depth_step(tmp_path, caplog):
    """affine needs no depth: its pipeline runs no depth model, and a dataset manifest's depth
    settings (make baselines) are left out with a warning."""
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    raw = manifest(folder, tmp_path / "out", pipeline="affine", depth={"model": "midas_v21_large"})
    resolved = manifest_module.validate(raw)
    assert not resolved.has_step("depth") and "depth settings ignored" in caplog.text
    summary = run(resolved, progress=False)
    assert summary["ok"] == 2 and "depth" not in summary["stage_seconds"] or summary["stage_seconds"]["depth"] == 0
    rows = pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()
    assert all(r["model"] is None and r["method"] == "affine" for r in rows)
    with pytest.raises(manifest_module.ManifestError, match="synthesis: needs depth, depth_kind, which no step before it gives"):
        manifest_module.validate(manifest(folder, tmp_path / "o2", pipeline="affine"), assignments=["synthesis.method=mfs"])
    with pytest.raises(manifest_module.ManifestError, match="'depth' is not a step of pipeline affine"):
        manifest_module.validate(manifest(folder, tmp_path / "o2", pipeline="affine"), assignments=["depth.batch_size=2"])


def test_the_inpaint_pipeline_records_which_fill_made_the_uncovered_pixels(tmp_path):
    """fill and filled_fraction: index columns and provenance stats; mask.png says which pixels."""
    import pyarrow.compute as pc

    from mfsgen.loaders.reader import open_dataset

    folder = tmp_path / "photos"
    write_photos(folder, 2)
    summary = run(manifest_module.validate(manifest(folder, tmp_path / "out", pipeline="mfs_inpaint")), progress=False)
    assert summary["ok"] == 2
    dataset = open_dataset(tmp_path / "out", where=pc.field("fill") == "inpaint")
    assert len(dataset) == 2
    for i in range(2):
        row, sample = dataset.row(i), dataset[i]
        assert row["fill"] == "inpaint" and 0 < row["filled_fraction"] == pytest.approx(row["hole_fraction"])
        assert sample["provenance"]["stats"]["fill"] == "inpaint"
        assert (~sample["covered"]).mean() == pytest.approx(row["filled_fraction"], abs=1e-6)


def test_a_key_set_twice_is_refused_naming_both():
    """The last value won silently: a sweep script's `--set synthesis.fill=black` undone by a later one."""
    raw = manifest(Path("in"), Path("out"))
    with pytest.raises(
        manifest_module.ManifestError,
        match=r"--set 'synthesis.fill=background': synthesis.fill is set twice \(--set 'synthesis.fill=black' before it\)",
    ):
        manifest_module.validate(raw, assignments=["synthesis.fill=black", "synthesis.fill=background"])
    # two keys, each once
    resolved = manifest_module.validate(raw, assignments=["synthesis.max_disparity=[40, 80]", "synthesis.fill=black"])
    assert resolved.as_dict()["synthesis"]["fill"] == "black"


def test_a_field_a_step_gives_only_with_a_setting_names_that_setting():
    """conf.png asked for without flip consistency said only "needs depth_confidence, which no step
    before it gives", a field name the user never wrote."""
    raw = manifest(Path("in"), Path("out"))
    with pytest.raises(
        manifest_module.ManifestError,
        match=r"encode: needs depth_confidence, which no step before it gives \(.*\); set depth.flip_consistency: true$",
    ):
        manifest_module.validate(raw, assignments=["encode.optional_members=[conf.png]"])
    manifest_module.validate(raw, assignments=["encode.optional_members=[conf.png]", "depth.flip_consistency=true"])


def test_a_mapping_set_after_a_key_of_it_is_refused():
    """`--set depth.precomputed.scale=0.5 --set 'depth.precomputed={...}'` dropped the scale silently:
    the mapping replaced it. The key after its mapping changes the mapping, and is taken."""
    raw = manifest(Path("in"), Path("out"))
    scale, files = "depth.precomputed.scale=0.5", "depth.precomputed={pattern: '{stem}.npy', kind: depth}"
    with pytest.raises(
        manifest_module.ManifestError,
        match=r"depth.precomputed is set after depth.precomputed.scale, whose value it replaces "
        r"\(--set 'depth.precomputed.scale=0.5' before it\)",
    ):
        manifest_module.validate(raw, assignments=["depth.model=precomputed", scale, files])
    resolved = manifest_module.validate(raw, assignments=["depth.model=precomputed", files, scale])
    assert resolved.as_dict()["depth"]["precomputed"]["scale"] == 0.5
