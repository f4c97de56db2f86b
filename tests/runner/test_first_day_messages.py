"""A new user's messages and output (issue 32): typos get the nearest key or choice, previews name
their rows, `mfsgen stats` writes its figure into the output folder, and a log gets lines, not bars."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.common.progress import PeriodicLog, progress_bar
from mfsgen.loaders.preview import LABEL_HEIGHT, contact_sheet, row_label
from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.shards.verify import verify_output
from tests.helpers.onnx_models import make_midas_small_like
from tests.helpers.photos import write_photos
from tests.helpers.shards import build_output

BASE = {"name": "t", "inputs": [{"path": "photos"}]}


@pytest.mark.parametrize(
    ("changes", "assignments", "message"),
    [
        ({"sed": 3}, (), "unknown key 'sed' (top-level keys: name, seed, pipeline, inputs, output, executor,"),
        ({"sed": 3}, (), "; did you mean `seed`?"),
        ({"outptu": {}}, (), "did you mean `output`?"),
        ({"synthesis": {"fil": "black"}}, (), "synthesis: unknown key 'fil' (allowed: baseline,"),
        ({"synthesis": {"fil": "black"}}, (), "; did you mean `fill`?"),
        (
            {"synthesis": {"fill": "blak"}},
            (),
            "synthesis.fill: 'blak' is not one of ['background', 'black', 'inpaint', 'inpaint_model']; did you mean `black`?",
        ),
        ({"synthesis": {"method": "mfz"}}, (), "did you mean `mfs`?"),
        ({"synthesis": {"method": [1]}}, (), "synthesis.method: expected a method name (a string), got [1]"),
        ({"synthesis": {"method": {"a": 1}}}, (), "synthesis.method: expected a method name (a string), got {'a': 1}"),
        ({}, ("synthesis.method=[1]",), "synthesis.method: expected a method name (a string), got [1]"),
        ({"executor": {"backend": "Loky"}}, (), "did you mean `loky`?"),
        ({"executor": {"threads": 3000000000}}, (), "executor.threads: 3000000000 is greater than the maximum of 1024"),
        ({"executor": {"n_jobs": 3000000000}}, (), "executor.n_jobs: 3000000000 is greater than the maximum of 2147483647"),
        ({"inputs": [{"path": "x", "rot": "/data"}]}, (), "inputs[0]: unknown key 'rot' (allowed: column,"),
        ({"pipeline": "mfs_no_sharpn"}, (), "did you mean `mfs_no_sharpen`?"),
        ({"pipeline": "x" * 300}, (), f"unknown pipeline '{'x' * 300}'; known: "),
        ({"pipeline": "x" * 300 + ".yaml"}, (), f"pipeline file {'x' * 300}.yaml does not exist"),
        ({"depth": {"spec": {"nromalisation": "none"}}}, (), "did you mean `normalisation`?"),
        ({}, ("synthesiss.fill=black",), "did you mean `synthesis`?"),
        ({}, ("synthesis.fil=black",), "did you mean `fill`?"),
        ({}, ("seed=3",), "'seed' names no step: a manifest key (seed, name) is set in the manifest"),
        ({}, ("depth=depth_anything_v2_small",), "'depth' is a step: set one of its settings, e.g. depth.SETTING=VALUE"),
        ({"name": "my data"}, (), "name: 'my data': letters, digits, '_', '.' and '-' only (no spaces)"),
    ],
)
def test_a_typo_gets_the_nearest_key_or_choice(changes, assignments, message):
    with pytest.raises(manifest_module.ManifestError) as refused:
        manifest_module.validate({**BASE, **changes}, assignments=assignments)
    assert message in str(refused.value)


def test_a_model_file_without_its_spec_points_to_models_inspect(tmp_path):
    model = make_midas_small_like(tmp_path / "my_depth.onnx")
    write_photos(tmp_path / "photos", 1)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"name: x\ninputs: [{{path: {tmp_path / 'photos'}}}]\ndepth: {{model: {model}}}\n")
    result = CliRunner().invoke(main, ["validate", str(manifest)])
    assert result.exit_code != 0 and f"`mfsgen models inspect {model}` prints one to paste" in result.output, result.output


@pytest.mark.parametrize("setting", ["depth", "synthesis.inpaint_model"])
def test_a_model_name_too_long_for_a_file_is_an_unknown_model(tmp_path, setting):
    """A name over 255 bytes raised OSError (File name too long) in validate's is_file check."""
    write_photos(tmp_path / "photos", 1)
    manifest = tmp_path / "m.yaml"
    model = "x" * 300
    where = {
        "depth": {"depth": {"model": model}},
        "synthesis.inpaint_model": {"synthesis": {"fill": "inpaint_model", "inpaint_model": model}},
    }
    manifest.write_text(json.dumps({"name": "x", "inputs": [{"path": str(tmp_path / "photos")}], **where[setting]}))
    result = CliRunner().invoke(
        main, ["validate", str(manifest), *(["--pipeline", "mfs_inpaint"] if "inpaint" in setting else [])]
    )
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output
    assert f"'{model}'" in result.output and "zoo" in result.output, result.output


def test_a_tab_in_yaml_says_yaml_indents_with_spaces(tmp_path):
    manifest = tmp_path / "m.yaml"
    manifest.write_text("name: x\ninputs:\n\t- path: a\n")
    result = CliRunner().invoke(main, ["validate", str(manifest)])
    assert result.exit_code == 2 and result.output.rstrip().endswith("; YAML indents with spaces, never tabs"), result.output
    assert "must be quoted" not in result.output


def test_nothing_close_suggests_nothing():
    with pytest.raises(manifest_module.ManifestError) as refused:
        manifest_module.validate({**BASE, "zzzzzz": 1})
    assert "did you mean" not in str(refused.value)


def test_a_pipeline_step_typo_suggests_the_step(tmp_path):
    (tmp_path / "p.yaml").write_text("steps: [images, dpeth, synthesis, encode]\n")
    with pytest.raises(manifest_module.ManifestError, match="'dpeth' is not a step .*did you mean `depth`"):
        manifest_module.validate({**BASE, "pipeline": str(tmp_path / "p.yaml")})


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_output(tmp_path_factory.mktemp("first_day") / "out", 3)


def test_preview_names_each_row(built, tmp_path):
    rng = np.random.default_rng(0)
    fake = {"left": rng.integers(0, 255, (20, 30, 3), dtype=np.uint8), "right": np.zeros((20, 30, 3), np.uint8)}
    fake |= {"disparity": np.ones((20, 30), np.float32), "covered": np.ones((20, 30), bool)}
    plain = contact_sheet([fake, fake], width=240)
    labelled = contact_sheet([fake, fake], width=240, labels=["000000001  a.jpg", "000000002  b.jpg"])
    assert labelled.shape[0] == plain.shape[0] + 2 * LABEL_HEIGHT
    assert labelled[28 : 28 + LABEL_HEIGHT].max() > 200  # the label's text
    with pytest.raises(ValueError, match="1 labels for 2 samples"):
        contact_sheet([fake, fake], labels=["x"])
    row = {"key": "000000007", "source": "sub/x.jpg", "scale": 123.456, "fill": "background"}
    assert row_label(row) == "000000007  sub/x.jpg  scale 123.5 px  fill background"
    result = CliRunner().invoke(main, ["preview", str(built.root), "--count", "2", "-o", str(tmp_path / "p.png")])
    assert result.exit_code == 0, result.stderr


def test_stats_writes_its_figure_into_the_output_folder(built):
    result = CliRunner().invoke(main, ["stats", str(built.root), "--no-pixels"])
    assert result.exit_code == 0, result.stderr
    figure = built.root / "stats.png"
    assert result.stdout.splitlines()[-1] == f"figure: {figure}"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the folder's own file, not a stray one (this built folder lacks a run's other files)
    assert not [problem for problem in verify_output(built.root).problems if "stats.png" in problem.detail]
    (built.root.parent / "a_file").write_text("")
    unwritable = CliRunner().invoke(
        main, ["stats", str(built.root), "--no-pixels", "-o", str(built.root.parent / "a_file" / "f.png")]
    )
    assert unwritable.exit_code == 1 and "cannot write the figure" in unwritable.stderr


@pytest.mark.parametrize(
    ("command", "named"),
    [
        (("export", "{out}", "--format", "kitti", "{dest}"), "{dest}"),
        (("preview", "{out}", "-o", "{dest}/p.png"), "{dest}/p.png"),
    ],
)
def test_a_destination_under_a_file_is_one_line_naming_it(built, tmp_path, command, named):
    (tmp_path / "file").write_text("not a folder")
    dest = tmp_path / "file" / "dest"
    result = CliRunner().invoke(main, [part.format(out=built.root, dest=dest) for part in command])
    assert result.exit_code == 1
    assert result.stderr == f"mfsgen: error: {named.format(dest=dest)}: Not a directory\n"  # no "[Errno 20]"


def test_a_log_gets_periodic_lines_and_a_terminal_a_bar(monkeypatch):
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert isinstance(progress_bar(10), PeriodicLog)
    monkeypatch.setattr(sys, "stderr", Terminal())
    with progress_bar(10, unit="samples") as bar:
        assert not isinstance(bar, PeriodicLog)
    assert isinstance(progress_bar(10, enabled=False), PeriodicLog)
    log = PeriodicLog(10, interval=0.0, stream=io.StringIO(), unit="samples", clock=iter([0.0, 2.0]).__next__)
    assert log.line(2.0) == "mfsgen: 0/10 samples (0 %), 0.0 samples/s"


_INTERRUPT_WHILE_IMPORTING = """
import sys

class Interrupt:  # as a Ctrl-C arrives while {module} imports
    def find_spec(self, name, path=None, target=None):
        if name == {module!r}:
            raise {error}

sys.meta_path.insert(0, Interrupt())
sys.argv = ["mfsgen", "--help"]
from mfsgen.__main__ import main
main()
"""
# A C extension's module (ONNX Runtime's) answers a Ctrl-C while it loads with an ImportError caused by it.
_BROKEN_IMPORT = 'ImportError("initialization failed") from KeyboardInterrupt()'


@pytest.mark.parametrize(("module", "error"), [("mfsgen.cli", "KeyboardInterrupt"), ("onnxruntime", _BROKEN_IMPORT)])
def test_a_ctrl_c_while_starting_is_one_line_and_exit_130(module, error):
    script = _INTERRUPT_WHILE_IMPORTING.format(module=module, error=error)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 130, done.stderr
    assert done.stderr == "mfsgen: error: interrupted while starting; nothing was written\n"


@pytest.mark.parametrize(
    ("module", "function", "command", "expected"),
    [
        (
            "mfsgen.loaders.export",
            "export_lines",
            ["export", "{out}", "{out}/exported", "--format", "kitti"],
            "every sample written is kept",
        ),
        ("mfsgen.shards.verify", "verify_lines", ["verify", "{out}"], "interrupted"),
    ],
)
def test_a_ctrl_c_in_any_command_is_one_line_and_exit_130(tmp_path, monkeypatch, module, function, command, expected):
    """Not click's "Aborted!" and exit 1; what it leaves said where a rerun resumes."""
    import importlib

    from click.testing import CliRunner

    from mfsgen.cli import main

    def interrupted(*args, **kwargs):
        if command[0] == "verify":  # as ONNX Runtime's module answers a Ctrl-C while it loads
            raise ImportError("initialization failed") from KeyboardInterrupt()
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib.import_module(module), function, interrupted)
    result = CliRunner().invoke(main, [part.format(out=tmp_path) for part in command])
    assert result.exit_code == 130, result.output
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("mfsgen: error: interrupted") and expected in line


def test_python_m_mfsgen_is_the_command_line():
    done = subprocess.run([sys.executable, "-m", "mfsgen", "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "Turn collections of single images into stereo training data" in done.stdout


# The other commands' first-day mistakes: each is one `mfsgen: error:` line naming the thing and
# what to do, the documented exit code (1 run-level, 2 usage), and nothing written.


def _invoke(*args: object):
    return CliRunner().invoke(main, [str(arg) for arg in args])


def _one_line(result, code: int) -> str:
    assert result.exit_code == code, result.output
    (line,) = result.stderr.splitlines()
    assert line.startswith("mfsgen: error: ") and "Traceback" not in result.output
    return line


@pytest.fixture(scope="module")
def all_failed(tmp_path_factory):
    return build_output(tmp_path_factory.mktemp("all_failed") / "out", 2, failed=(0, 1)).root


@pytest.mark.parametrize(
    "command",
    [("verify", "{out}"), ("stats", "{out}", "--no-pixels"), ("preview", "{out}", "-o", "{tmp}/p.png")]
    + [("export", "{out}", "--format", "kitti", "{tmp}/dest"), ("merge", "{out}", "{out}2", "--out", "{tmp}/merged")],
)
def test_a_run_killed_part_way_is_named_with_what_finishes_it(built, tmp_path, command):
    """No index.parquet but run.json: the run has not finished, and a rerun finishes it."""
    import shutil

    unfinished = tmp_path / "unfinished"
    shutil.copytree(built.root, unfinished)
    shutil.copytree(built.root, tmp_path / "unfinished2")
    (unfinished / "index.parquet").unlink()
    (unfinished / "run.json").write_text("{}")
    line = _one_line(_invoke(*[part.format(out=unfinished, tmp=tmp_path) for part in command]), 1)
    assert f"the run in {unfinished} has not finished" in line and "rerun `mfsgen run` with its manifest" in line
    assert not {"p.png", "dest", "merged"} & {path.name for path in tmp_path.iterdir()}


@pytest.mark.parametrize("command", ["verify", "stats", "preview", "export", "curate"])
def test_a_file_or_another_folder_for_out_says_it_is_not_an_output_folder(tmp_path, command):
    (tmp_path / "photos").mkdir()
    (tmp_path / "a.txt").write_text("x")
    more = {"export": ["--format", "kitti", tmp_path / "dest"], "curate": ["--model", tmp_path / "a.txt"]}.get(command, [])
    given_a_file = _invoke(command, tmp_path / "a.txt", *more)  # click's usage error: exit 2
    assert given_a_file.exit_code == 2
    assert f"{tmp_path / 'a.txt'} is not an mfsgen output folder (it is a file)" in given_a_file.stderr
    line = _one_line(_invoke(command, tmp_path / "photos", *more), 2 if command == "curate" else 1)
    assert f"{tmp_path / 'photos'} is not an mfsgen output folder: name the folder `mfsgen run` wrote" in line
    assert sorted(path.name for path in tmp_path.rglob("*")) == ["a.txt", "photos"]


@pytest.mark.parametrize(
    ("dest", "expected"), [("{out}", "is the output folder"), ("{out}/exported", "lies inside the output folder")]
)
def test_an_export_into_its_own_output_folder_is_refused(built, dest, expected):
    before = sorted(path.name for path in built.root.iterdir())
    line = _one_line(_invoke("export", built.root, "--format", "kitti", dest.format(out=built.root)), 1)
    assert expected in line and "choose one outside it" in line
    assert sorted(path.name for path in built.root.iterdir()) == before


def test_an_export_of_a_run_where_every_input_failed_writes_nothing(all_failed, tmp_path):
    line = _one_line(_invoke("export", all_failed, "--format", "kitti", tmp_path / "dest"), 1)
    assert "has no successful samples to export" in line and f"`mfsgen stats {all_failed}`" in line
    assert not (tmp_path / "dest").exists()


@pytest.mark.parametrize(
    ("options", "expected"),
    [
        (["--format", "kitti", "--triplet", "-1,0,1"], "--triplet applies to --format triplet only, not kitti"),
        (["--format", "sceneflow", "--pair", "1,0"], "--pair must be two baselines I,J with I < J"),
        (["--format", "sceneflow", "--pair", "a"], "--pair must be two baselines I,J with I < J"),
        (["--format", "triplet", "--triplet", "1,0"], "--triplet must be three baselines L,C,R"),
    ],
)
def test_export_options_given_wrongly_are_usage_errors(built, tmp_path, options, expected):
    assert expected in _one_line(_invoke("export", built.root, tmp_path / "dest", *options), 2)
    assert not (tmp_path / "dest").exists()


@pytest.mark.parametrize("rule", ["scale>>3", "bogus<=3"])
def test_a_keep_rule_given_wrongly_is_a_usage_error(built, rule):
    assert f"--keep {rule!r}" in _one_line(_invoke("stats", built.root, "--no-pixels", "--keep", rule), 2)


def test_a_keep_rule_on_scores_curate_has_not_written_says_so(built):
    result = _invoke("stats", built.root, "--no-pixels", "--keep", "curate_bad2<=60")
    assert result.exit_code == 0, result.output
    assert "filter curate_bad2<=60 keeps 0 of 3 ok samples (3 have no curate_bad2, never kept; `mfsgen curate`" in result.stdout


@pytest.mark.parametrize(
    ("command", "expected"),
    [
        (("preview", "{out}", "-o", "{out}/p.png"), "it lies inside the output folder"),
        (("stats", "{out}", "--no-pixels", "-o", "{out}/shards/s.png"), "it lies inside the output folder"),
        (("stats", "{out}", "--no-pixels", "-o", "{tmp}/s.jpg"), "the figure is a PNG: name it s.png"),
    ],
)
def test_a_figure_inside_the_output_folder_or_misnamed_is_refused(built, tmp_path, command, expected):
    """A usage error (exit 2), its remedy said once."""
    before = sorted(str(path) for path in built.root.rglob("*"))
    line = _one_line(_invoke(*[part.format(out=built.root, tmp=tmp_path) for part in command]), 2)
    assert expected in line and line.endswith(": choose another with -o" if "inside" in expected else "name it s.png")
    assert sorted(str(path) for path in built.root.rglob("*")) == before and not list(tmp_path.iterdir())


def test_a_preview_drawn_into_the_output_folder_as_make_demo_does_is_a_file_verify_knows(tmp_path):
    """OUT/preview.png is preview's own figure there, as stats.png is stats' (README, make demo)."""
    from mfsgen.runner.run import run
    from tests.helpers.manifests import folder_run
    from tests.helpers.photos import write_photos

    write_photos(tmp_path / "photos", 2)
    raw = folder_run(tmp_path / "photos", tmp_path / "out", 2, images={"min_size": [96, 64], "max_long_side": 128})
    run(manifest_module.validate(raw), progress=False)
    assert _invoke("preview", tmp_path / "out", "-o", tmp_path / "out" / "preview.png").exit_code == 0
    verified = _invoke("verify", tmp_path / "out", "--no-progress")
    assert verified.exit_code == 0, verified.output


def test_a_refused_merge_prints_its_error_alone(built, all_failed, tmp_path):
    (tmp_path / "file").write_text("x")
    assert _one_line(_invoke("merge", built.root, built.root, "--out", tmp_path / "m"), 1).endswith("read twice")
    line = _one_line(_invoke("merge", built.root, all_failed, "--out", tmp_path / "file"), 1)  # no progress bar before it
    assert line == f"mfsgen: error: {tmp_path / 'file'} is a file: --out names the new folder a merge writes"


@pytest.mark.parametrize(
    ("option", "expected"),
    [
        (("--max", "-5"), "mfsgen: error: --max must be a finite number >= 0, got -5.0"),
        (("--threads", "3000000000"), "Invalid value for '--threads': 3000000000 is not in the range 1<=x<=1024."),
        # a bad-pixel share is 0-100: a bound above it kept every sample (and --rounds remade none)
        (
            ("--max", "150"),
            "bad2 is a percentage of valid pixels (0-100), e.g. --max 60 keeps those with at most 60 % of their pixels off",
        ),
    ],
)
def test_a_curate_bound_out_of_range_is_a_usage_error(built, tmp_path, option, expected):
    (tmp_path / "stereo.onnx").write_bytes(b"checked after the bound")
    result = _invoke("curate", built.root, "--model", tmp_path / "stereo.onnx", *option)
    assert result.exit_code == 2 and "Traceback" not in result.output and result.stderr.splitlines()[-1].endswith(expected)


@pytest.mark.parametrize(
    ("name", "expected"),
    [("midas_v21_larg", "; did you mean `midas_v21_large`?"), ("builtin", "'builtin' is no zoo model: the built-in")],
)
def test_models_pull_of_a_name_not_in_the_zoo_says_which_was_meant(tmp_path, name, expected):
    assert expected in _one_line(_invoke("models", "pull", name, "--cache-dir", tmp_path), 2)
    assert not list(tmp_path.iterdir())


def test_the_python_api_refuses_arguments_that_would_silently_select_nothing(built):
    from mfsgen.loaders.torch import MfsDataset, MfsIterableDataset, MfsMixture

    with pytest.raises(ValueError, match="status must be 'ok', 'failed' or None"):
        open_dataset(built.root, status="okay")
    with pytest.raises(ValueError, match="world_size must be at least 1, got 0"):
        list(MfsIterableDataset(built.root, rank=0, world_size=0))
    with pytest.raises(TypeError, match="source 0 is a MfsDataset, not a \\(dataset, weight\\) pair"):
        MfsMixture([MfsDataset(built.root)])
