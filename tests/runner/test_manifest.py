import re
from pathlib import Path

import pytest

from mfsgen.runner import manifest as m
from mfsgen.runner.run import settings_warnings


def minimal(**overrides):
    raw = {"name": "t", "inputs": [{"path": "imgs"}], "output": {"dir": "out"}}
    raw.update(overrides)
    return raw


def test_defaults_are_filled():
    resolved = m.validate(minimal()).as_dict()
    assert resolved["seed"] == 0
    assert resolved["depth"]["model"] == "builtin"
    assert resolved["synthesis"]["fill"] == "background"
    assert resolved["output"]["samples_per_shard"] == 1000
    assert resolved["executor"] == {
        "backend": "loky",
        "n_jobs": -1,
        "threads": None,
        "address": None,
        "allowed_failures": 2,
        "actor_gpus": 1.0,
        "depth": "auto",
        "inpaint": "auto",
    }
    assert resolved["images"] == {
        "min_size": [608, 320],
        "max_long_side": 1280,
        "max_upscale": 2.0,
        "max_pixels": 64_000_000,
        "background_decode": "reduced",  # the mfs pipeline sets it
        "left_decode": "full",
    }
    assert resolved["pipeline"] == "mfs"
    assert resolved["encode"] == {
        "png_encoder": "isal",
        "png_level": 1,
        "disparity_precision": "1/256",
        "optional_members": [],
    }


@pytest.mark.parametrize(
    ("raw", "key"),
    [
        (minimal(colour="red"), "(top level): unknown key 'colour'"),
        (minimal(seed="zero"), "seed:"),
        (minimal(synthesis={"max_disparity": [225, 50]}), "synthesis.max_disparity"),
        (minimal(synthesis={"max_disparity": [50]}), "synthesis.max_disparity"),
        (minimal(synthesis={"fill": "grey"}), "synthesis.fill: 'grey' is not one of"),
        (minimal(inputs=[{"path": "a", "glob": "*.jpg", "recipe": "coco2017"}]), "inputs[0].glob"),
        (minimal(inputs=[{"path": "a", "recipe": "imagenet"}]), "inputs[0].recipe"),
        (minimal(inputs=[{"pth": "a"}]), "inputs[0]"),
        (minimal(output={"dir": "o", "samples_per_shard": 0}), "output.samples_per_shard"),
        (minimal(executor={"n_jobs": 0}), "executor.n_jobs"),
        (minimal(depth={"model": "precomputed"}), "depth.precomputed"),
        (minimal(inputs=[]), "inputs"),
        (minimal(encode={"png_encoder": "fpng"}), "encode.png_encoder: 'fpng' is not one of"),
        (minimal(encode={"png_encoder": "opencv", "png_level": 10}), "encode.png_level: png_encoder 'opencv' takes 0-9, got 10"),
        (minimal(encode={"disparity_precision": "1/3"}), "encode.disparity_precision: must be 'exact' or '1/N'"),
    ],
)
def test_errors_name_the_key(raw, key):
    with pytest.raises(m.ManifestError) as error:
        m.validate(raw)
    assert str(error.value).startswith(key), str(error.value)


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ({"depth": {"model": "m.onnx", "spec": {"size": {"policy": "bogus"}}}}, "depth.spec.size.policy: 'bogus' is not one of"),
        ({"depth": {"spec": {"nromalisation": "none"}}}, "depth.spec: unknown key 'nromalisation' (allowed: channels,"),
        ({"depth": {"spec": {"size": {"polcy": "fixed"}}}}, "depth.spec.size: unknown key 'polcy'"),
        ({"depth": {"spec": {"size": {"pad_value": [0, 0, 300]}}}}, "depth.spec.size.pad_value[2]: 300 is greater than"),
        ({"depth": {"spec": {"focal_px": 0}}}, "depth.spec.focal_px: 0 is less than or equal to the minimum of 0"),
        ({"depth": {"spec": {"extra_inputs": {"num_tokens": "many"}}}}, "depth.spec.extra_inputs.num_tokens: 'many' is not"),
        ({"depth": {"spec": {"points": {"depth": "points"}}}}, "depth.spec.points: unknown key 'depth'"),
        ({"depth": {"spec": ["normalisation"]}}, "depth.spec: ['normalisation'] is not of type 'object'"),
        (
            {"synthesis": {"fill": "inpaint_model", "inpaint_model": {"model": "lama", "spec": {"size": {"policy": "pad"}}}}},
            "synthesis.inpaint_model.spec.size.policy: 'pad' is not one of ['fixed', 'multiple']",
        ),
        (
            {"synthesis": {"fill": "inpaint_model", "inpaint_model": {"model": "lama", "spec": {"mask_mark": "hole"}}}},
            "synthesis.inpaint_model.spec: unknown key 'mask_mark' (allowed: image, layout, mask, mask_marks,",
        ),
        (
            {"synthesis": {"inpaint_model": {"model": "lama", "spec": {"max_batch": 0}}}},
            "synthesis.inpaint_model.spec.max_batch: 0",
        ),
    ],
)
def test_spec_sections_are_checked_by_the_spec_schemas(section, key):
    """A typo in a model spec is refused by `mfsgen validate`, naming its full key, before any
    model is loaded (the models named here are not even there)."""
    with pytest.raises(m.ManifestError) as error:
        m.validate(minimal(**section))
    assert str(error.value).startswith(key), str(error.value)


def test_spec_sections_are_recorded_as_written():
    """A spec section is an override merged onto the zoo entry's spec when the model loads: the
    resolved manifest (and so the run fingerprint) keeps what the manifest says, nothing filled in."""
    depth = {"model": "depth_anything_v2_small", "spec": {"size": {"policy": "multiple", "short_side": 392}, "focal_px": None}}
    fill = {"model": "lama", "spec": {"max_batch": 2}}
    resolved = m.validate(minimal(depth=depth, synthesis={"fill": "inpaint_model", "inpaint_model": fill})).as_dict()
    assert resolved["depth"]["spec"] == depth["spec"]
    assert resolved["synthesis"]["inpaint_model"]["spec"] == {"max_batch": 2}
    assert m.validate(minimal()).as_dict()["depth"]["spec"] is None


def test_environment_variables_expand(monkeypatch):
    monkeypatch.setenv("DATA_ROOT", "/data/coco")
    resolved = m.validate(minimal(inputs=[{"path": "${DATA_ROOT}/train", "recipe": "coco2017"}]))
    assert resolved.inputs[0]["path"] == "/data/coco/train"
    assert m.validate(minimal(output={"dir": "${NOPE_NOT_SET:-fallback}"})).output.dir == "fallback"


def test_unset_variable_is_an_error(monkeypatch):
    monkeypatch.delenv("NOPE_NOT_SET", raising=False)
    with pytest.raises(m.ManifestError, match=r"inputs\[0\]\.path: environment variable NOPE_NOT_SET"):
        m.validate(minimal(inputs=[{"path": "${NOPE_NOT_SET}"}]))


def test_fingerprint_ignores_speed_settings_only():
    base = m.validate(minimal())
    faster = m.validate(minimal(executor={"n_jobs": 4}, output={"dir": "elsewhere"}))
    other_seed = m.validate(minimal(seed=1))
    assert m.fingerprint(base) == m.fingerprint(faster)
    assert m.fingerprint(base) != m.fingerprint(other_seed)


def test_load_reports_yaml_errors(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("name: [unclosed\n")
    with pytest.raises(m.ManifestError, match="not valid YAML"):
        m.load(path)


def test_a_manifest_or_pipeline_that_is_not_utf8_names_the_byte(tmp_path):
    latin1 = tmp_path / "latin1.yaml"
    latin1.write_bytes("name: café\ninputs:\n  - path: imgs\noutput:\n  dir: out\n".encode("latin-1"))
    with pytest.raises(m.ManifestError, match=r"^not UTF-8 text \(byte 0xe9 at offset 9\); save it as UTF-8$"):
        m.load(latin1)
    picture = tmp_path / "picture.yaml"
    picture.write_bytes(b"\xff\xd8\xff\xe0 not a pipeline")
    (tmp_path / "manifest.yaml").write_text(f"name: t\npipeline: {picture}\ninputs:\n  - path: imgs\noutput:\n  dir: out\n")
    with pytest.raises(m.ManifestError, match=r"pipeline .*picture.yaml: not UTF-8 text \(byte 0xff at offset 0\)"):
        m.load(tmp_path / "manifest.yaml")


def test_dump_roundtrips(tmp_path):
    resolved = m.validate(minimal())
    path = tmp_path / "r.yaml"
    path.write_text(m.dump(resolved))
    assert m.load(path) == resolved


def test_synthesis_defaults_match_the_synthesis_core():
    from mfsgen.synthesis.mfs import SynthesisSettings

    resolved = m.validate(minimal()).as_dict()["synthesis"]
    assert SynthesisSettings.from_dict(resolved) == SynthesisSettings()
    assert resolved == SynthesisSettings().to_dict()


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[2] / "manifests").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_manifest_loads(path, tmp_path, monkeypatch):
    text = path.read_text()
    for name in set(re.findall(r"\$\{([A-Z_][A-Z0-9_]*)\}", text)):  # the ones without a default
        monkeypatch.setenv(name, str(tmp_path))
    resolved = m.load(path)
    assert resolved.name == path.stem
    if path.stem == "mapillary_vistas":  # its large photos are decoded DCT-scaled
        assert resolved.settings("images").left_decode == "reduced"


@pytest.mark.parametrize(
    ("raw", "key"),
    [
        (minimal(seed=5.0), "seed: 5.0 is not an integer"),
        (minimal(output={"dir": "o", "samples_per_shard": 4.0}), "output.samples_per_shard: 4.0 is not an integer"),
        (minimal(depth={"batch_size": 2.0}), "depth.batch_size: 2.0 is not an integer"),
        (minimal(executor={"threads": 2.0}), "executor.threads: 2.0 is not an integer"),
        (minimal(images={"max_pixels": 1e6}), "images.max_pixels: 1000000.0 is not an integer"),
        (minimal(seed=True), "seed: True is not of type 'integer'"),
    ],
)
def test_integers_written_as_floats_are_refused(raw, key):
    """JSON Schema's 'integer' accepts 5.0; the run then crashed on it (issue 23)."""
    with pytest.raises(m.ManifestError) as error:
        m.validate(raw)
    assert str(error.value).startswith(key), str(error.value)
    assert "write it without a decimal point" in str(error.value) or raw.get("seed") is True


def test_a_billion_laughs_manifest_is_refused_quickly(tmp_path):
    path = tmp_path / "m.yaml"
    laughs = "".join(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}" if i else "lol"] * 10) + "]\n" for i in range(9))
    path.write_text(laughs + "name: t\ninputs: [{path: imgs}]\n")
    with pytest.raises(m.ManifestError, match="aliases expand to more than"):
        m.load(path)


@pytest.mark.parametrize(
    ("source", "says"),
    [
        ({"path": "l.txt", "glob": "*.png"}, "inputs[0].glob is ignored: it picks files of a folder, but l.txt is a list"),
        ({"path": "imgs", "root": "/data"}, "inputs[0].root is ignored: it is what a list's relative entries start at, but imgs"),
        (
            {"path": "imgs", "column": "file"},
            "inputs[0].column is ignored: it names the path column of a .csv or .parquet list, but imgs is a folder",
        ),
        ({"path": "l.txt", "column": "file"}, "but l.txt is a .txt list (one path a line): leave column out"),
        ({"path": "imgs", "options": {"kitti2015_mapping": "m.txt"}}, "inputs[0].options is ignored: they are a recipe's"),
        (
            {"path": "a", "recipe": "coco2017", "root": "/data"},
            "inputs[0].root is ignored: it is what a list's relative entries start at, but a is a recipe",
        ),
    ],
)
def test_an_input_key_its_kind_of_input_would_ignore_is_warned_of(source, says):
    """Each was taken and did nothing: a glob beside a list converted every entry. Warned of (by
    validate and before a run's first image), not refused: a run begun with one resumes only with it."""
    warnings = settings_warnings(m.validate(minimal(inputs=[source])))
    assert any(says in warning for warning in warnings), warnings


def test_the_input_keys_of_each_kind_are_taken(tmp_path):
    folder = tmp_path / "photos.txt"  # a folder is walked whatever its name
    folder.mkdir()
    for source in (
        {"path": "imgs", "glob": "*.jpg"},
        {"path": str(folder), "glob": "*.jpg"},
        {"path": "l.csv", "column": "file", "root": "/data"},
        {"path": "s3://b/l.parquet", "column": "file"},
        {"path": "a", "recipe": "kitti_raw_left", "options": {"kitti2015_mapping": "m.txt"}},
    ):
        assert not m.ignored_input_keys(m.validate(minimal(inputs=[source])).inputs)


@pytest.mark.parametrize("backend", [None, "loky", "sequential"])
def test_a_cluster_address_beside_a_local_backend_is_refused(backend):
    """It was ignored: the run went on this machine alone while the user thought it on the cluster."""
    executor = {"address": "tcp://scheduler:8786"} | ({} if backend is None else {"backend": backend})
    with pytest.raises(m.ManifestError, match=r"executor\.address: 'tcp://scheduler:8786' names a cluster, but backend"):
        m.validate(minimal(executor=executor))
    for joins in ("dask", "ray"):
        assert m.validate(minimal(executor={"backend": joins, "address": "tcp://scheduler:8786"})).executor.backend == joins


def test_a_record_of_an_address_beside_a_local_backend_reads_and_curate_drops_a_clusters(tmp_path):
    """The check is a manifest's: an output folder's record (a run of bf7f55f given an address
    beside loky) reads as it was written, and curate's sequential executor for a Dask run's
    record (`with_executor(backend="sequential")`, its address kept) was refused."""
    record = m.validate(minimal(executor={"backend": "loky", "address": "tcp://scheduler:8786"}), own=False)
    assert record.executor.address == "tcp://scheduler:8786"
    dask = m.validate(minimal(executor={"backend": "dask", "address": "tcp://scheduler:8786"}), own=False)
    assert dask.with_executor(backend="sequential", n_jobs=1).executor.backend == "sequential"
