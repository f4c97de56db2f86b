"""Command line: parses arguments and calls the library. Exit codes: 0 done (failure rows
included), 1 run-level error, 2 usage or manifest error. Errors go to stderr."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NoReturn

import click

from mfsgen.common import storage
from mfsgen.common.constants import MAX_THREADS
from mfsgen.common.failures import Terminated, UsageError, caused_by_ctrl_c, stop_on_sigterm
from mfsgen.common.imports import ImportPathError, import_modules
from mfsgen.evaluation.benchmarks import BENCHMARKS, SPLITS
from mfsgen.evaluation.protocol import PADDINGS, PROTOCOLS
from mfsgen.loaders.exports.registry import FORMATS as EXPORT_FORMATS
from mfsgen.runner import manifest as manifest_module
from mfsgen.shards.index import CURATE_METRICS
from mfsgen.shards.layout import OutputLayout


class _Path(click.Path):
    """A path argument with a leading ``~`` expanded, as `mfsgen.common.storage.local_path` does:
    it reaches mfsgen quoted, or after ``--option=``, where the shell leaves it."""

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        return super().convert(os.path.expanduser(value) if isinstance(value, str) else value, param, ctx)


FILE = _Path(exists=True, dir_okay=False, path_type=Path)  # an existing file
MANIFEST = _Path(exists=True, path_type=Path)  # a folder given for it is named by the manifest loader
FOLDER = _Path(exists=True, file_okay=False, path_type=Path)  # an existing folder
NO_PROGRESS = click.option("--no-progress", is_flag=True, help="No progress bar (for logs).")
CACHE_DIR = click.option(
    "--cache-dir", type=_Path(file_okay=False, path_type=Path), help="Default: $MFSGEN_CACHE or ~/.cache/mfsgen."
)


class _OutputFolder(click.ParamType):
    """An output folder to read: an existing local folder, or a URL (``s3://bucket/out``)."""

    name = "folder"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        text = str(value)
        if "://" in text and not text.startswith("file://"):
            return text
        folder = storage.local_path(text)  # ~ expanded: it reaches here quoted
        if not folder.is_dir():
            self.fail(OutputLayout(str(folder)).unfinished_reason(), param, ctx)  # a file, nothing, a run's leftovers
        return folder


OUTPUT_FOLDER = _OutputFolder()


def _storage_options(ctx: click.Context, param: click.Parameter, values: tuple[str, ...]) -> dict[str, Any]:
    from mfsgen.common.storage import parse_options

    try:
        return parse_options(values)
    except ValueError as error:
        raise click.BadParameter(str(error)) from error


STORAGE_OPTIONS = click.option(
    "--storage-option",
    "storage_options",
    multiple=True,
    metavar="KEY=VALUE",
    callback=_storage_options,
    help="An fsspec option for a URL OUT (endpoint_url=..., anon=true), repeatable; as a manifest's "
    "storage_options. Prefer the environment for credentials (docs/ARCHITECTURE.md).",
)


def _fail(problem: str | Exception, code: int) -> NoReturn:
    """problem: the message, or the error; a system error for a file (an output folder under /proc,
    a file where a folder must be) reads ``<file>: <reason>``, without Python's ``[Errno N]``."""
    if isinstance(problem, OSError) and problem.strerror and problem.filename is not None:
        problem = f"{problem.filename}: {problem.strerror}"
    click.echo(f"mfsgen: error: {problem}", err=True)
    sys.exit(2 if isinstance(problem, UsageError) else code)  # an option given wrongly, wherever it is found


def _load(
    path: Path, assignments, pipeline, allow_import, out: str | None = None, *, run: bool = False
) -> manifest_module.ResolvedManifest:
    """MANIFEST ``path`` resolved (``run``: into --out ``out``, else its output.dir); exit 2 for a ManifestError."""
    try:
        loaded = manifest_module.load(path, assignments=assignments, pipeline=pipeline, allow_import=allow_import)
        return loaded.for_output(out) if run else loaded
    except manifest_module.ManifestError as error:
        _fail(f"{path}: {error}", 2)


def _usage(error_type: type[Exception], call: Callable[..., Any], *args: Any) -> Any:
    """``call(*args)``; exit 2 for the ``error_type`` it raises (a usage error)."""
    try:
        return call(*args)
    except error_type as error:
        _fail(error, 2)


def _echo(lines: Iterable[str], *errors: type[Exception], code: int = 1) -> None:
    """Print the library's ``lines`` as they come; one of ``errors`` ends the command (`_fail`)."""
    try:
        for line in lines:
            click.echo(line)
    except errors as error:
        _fail(error, code)


INTERRUPTED = "interrupted; every finished shard is kept: rerun the same command to resume"
# What a Ctrl-C leaves, by command (exit 130); the others change nothing they have not finished.
_EXPORT_INTERRUPTED = "interrupted; every sample written is kept: rerun the same command to resume"
INTERRUPTED_BY_COMMAND = {"run": INTERRUPTED, "curate": INTERRUPTED, "export": _EXPORT_INTERRUPTED}
VERBOSE_HELP = "Log each stage's decisions (shards skipped, models loaded)."
IMPORT_HELP = "Import a module of yours first (repeatable), e.g. one registering a member: `mfsgen --import m verify OUT`."


def _verbose(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    # `main` sets WARNING before any subcommand parses its options, so a -v given after the
    # subcommand (`mfsgen run -v M`) raises the level afterwards.
    if value:
        logging.getLogger("mfsgen").setLevel(logging.INFO)


class _Group(click.Group):
    """A group whose every command (added later too, nested groups included) accepts -v."""

    group_class = type  # `@group.group()` makes groups of this class

    def add_command(self, cmd: click.Command, name: str | None = None) -> None:
        if not any({"-v", "--verbose"} & set(getattr(p, "opts", ())) for p in cmd.params):
            verbose = click.Option(["-v", "--verbose"], is_flag=True, expose_value=False, callback=_verbose, help=VERBOSE_HELP)
            cmd.params.append(verbose)
        super().add_command(cmd, name)

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except BaseException as error:  # for a Ctrl-C, click's own answer would be "Aborted!" and exit 1
            if not caused_by_ctrl_c(error):
                raise
            message = INTERRUPTED_BY_COMMAND.get(ctx.invoked_subcommand or "", "interrupted")
            if caused_by_ctrl_c(error, Terminated):  # 128 + SIGTERM, as a shell reports a command the signal ended
                _fail(message.replace("interrupted", "terminated (SIGTERM)", 1), 143)
            _fail(message, 130)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "show_default": True})
@click.version_option(package_name="mfsgen")
@click.option("-v", "--verbose", is_flag=True, help=VERBOSE_HELP)
@click.option("--import", "modules", multiple=True, metavar="MODULE", help=IMPORT_HELP)
def main(verbose: bool, modules: tuple[str, ...]) -> None:
    """Turn collections of single images into stereo training data; -v works before or after a subcommand."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("mfsgen: %(levelname)s: %(message)s"))
    logger = logging.getLogger("mfsgen")
    logger.handlers = [handler]  # replaced, not added: main() may run many times in one process
    logger.setLevel(logging.INFO if verbose else logging.WARNING)
    try:
        import_modules(modules)  # the user's own command line names them: the opt-in
    except ImportPathError as error:
        _fail(error, 2)


SET = click.option(
    "--set",
    "assignments",
    multiple=True,
    metavar="STEP.KEY=VALUE",
    help="Override a pipeline setting, e.g. --set synthesis.fill=black, or one key of a mapping setting, "
    "--set depth.precomputed.scale=0.00390625 (repeatable, each key once; the value is YAML).",
)
PIPELINE = click.option("--pipeline", metavar="NAME|PATH", help="Instead of the manifest's pipeline (`mfsgen pipelines list`).")
ALLOW_IMPORT = click.option(
    "--allow-import",
    multiple=True,
    metavar="MODULE",
    help="Allow the code of MODULE (and its submodules) that the run names by import path (module:Class steps, a "
    "synthesis method, an executor backend) to be imported: it runs that code (repeatable; also the manifest's "
    "allow_import, or $MFSGEN_ALLOW_IMPORT).",
)


@main.command()
@click.argument("manifest", type=MANIFEST)
@SET
@PIPELINE
@ALLOW_IMPORT
@click.option("--out", help="Output folder or fsspec URL, e.g. s3://bucket/out (overrides output.dir).")
@click.option("--n-jobs", "--jobs", type=int, help="Parallel workers (overrides executor.n_jobs; -1 = all cores).")
@click.option("--limit", type=click.IntRange(min=1), help="Only the first N input images (a trial; see docs/usage.md).")
@click.option("--overwrite", is_flag=True, help="Delete the output folder's earlier run first.")
@click.option("--retry-failed", is_flag=True, help="Redo only the failed rows of complete shards.")
@click.option("--dry-run", is_flag=True, help="Only check, as `mfsgen validate` does; write nothing.")
@click.option("--no-progress", is_flag=True, help="No progress bar; a line every 30 s instead (done, rate, ETA).")
def run(manifest, assignments, pipeline, allow_import, out, n_jobs, limit, overwrite, retry_failed, dry_run, no_progress) -> None:
    """Run MANIFEST: ingest, depth, synthesis, shards and index; a rerun resumes (docs/usage.md)."""
    from mfsgen.runner.run import RunError, summary_lines
    from mfsgen.runner.run import run as run_manifest

    if n_jobs is not None and n_jobs < 1 and n_jobs != -1:
        raise click.BadParameter("must be -1 (all cores) or a positive number", param_hint="--n-jobs")
    loaded = _load(manifest, assignments, pipeline, allow_import, out, run=True)
    if dry_run:
        _check(manifest, loaded, overwrite)
        return
    options: dict[str, Any] = {"n_jobs": n_jobs, "limit": limit, "overwrite": overwrite, "retry_failed": retry_failed}
    try:
        click.echo("\n".join(summary_lines(run_manifest(loaded, progress=not no_progress, **options))))
    except (RunError, ValueError, OSError) as error:  # a ManifestError is a ValueError
        _fail(error, 1)


@main.command()
@click.argument("manifest", type=MANIFEST)
@SET
@PIPELINE
@ALLOW_IMPORT
@click.option("--out", help="The output folder the run will get with --out (overrides output.dir).")
def validate(manifest: Path, assignments, pipeline, allow_import, out) -> None:
    """Check MANIFEST without running it: the inputs counted, the resolved settings.

    Exits 2 for a malformed manifest, 1 for one that cannot run here, naming each problem.
    """
    _check(manifest, _load(manifest, assignments, pipeline, allow_import, out, run=out is not None))


def _check(manifest: Path, loaded: manifest_module.ResolvedManifest, overwrite: bool | None = None) -> None:
    """`validate` and `run --dry-run` (its ``overwrite``): the inputs counted, the resolved manifest, its problems."""
    from mfsgen.runner.preflight import check

    text, found = check(loaded, overwrite)
    click.echo(text, nl=False)
    for problem in found[:-1]:
        click.echo(f"mfsgen: error: {manifest}: {problem}", err=True)
    if found:
        _fail(f"{manifest}: {found[-1]}", 1)


@main.group()
def pipelines() -> None:
    """The pipelines: how samples are made (the paper's method, its ablations, baselines)."""


@pipelines.command("list")
def pipelines_list() -> None:
    """List the pipelines a manifest can name with `pipeline: NAME`."""
    from mfsgen.runner.pipeline import pipeline_lines

    click.echo("\n".join(pipeline_lines()))


@main.command()
@click.argument("out_dir", type=OUTPUT_FOLDER)
@click.option("--count", type=click.IntRange(1, 64), default=4, help="Samples to show (at most 64; fewer if the run has fewer).")
@click.option("--seed", type=int, default=0, help="Which random samples.")
@click.option("-o", "--output", type=_Path(dir_okay=False, path_type=Path), help="The sheet (default: OUT_DIR/preview.png).")
@STORAGE_OPTIONS
def preview(out_dir: Path, count: int, seed: int, output: Path | None, storage_options: dict[str, Any]) -> None:
    """Draw random samples of a finished run OUT_DIR into a PNG contact sheet (docs/usage.md)."""
    from mfsgen.loaders.preview import preview_path, write_preview

    try:
        output = preview_path(out_dir, output)
        shown = write_preview(out_dir, output, count, seed, storage_options)
    except (OSError, ValueError) as error:
        _fail(error, 1)
    if shown < count and click.get_current_context().get_parameter_source("count") is not click.core.ParameterSource.DEFAULT:
        click.echo(f"mfsgen: {out_dir} has {shown} successful samples; showing all {shown}", err=True)
    click.echo(str(output))


@main.group()
def models() -> None:
    """The model zoo (depth and inpainting networks): list, pull (download and verify), inspect."""


@models.command("list")
@CACHE_DIR
def models_list(cache_dir) -> None:
    """List zoo models: size policy, output kind, file size, SHA-256 pinned, pulled or not, licence."""
    from mfsgen.depth import zoo

    click.echo("\n".join([zoo.describe_header(), *(zoo.describe(entry, cache_dir) for entry in zoo.list_models())]))


@models.command("pull")
@click.argument("name")
@CACHE_DIR
def models_pull(name: str, cache_dir) -> None:
    """Download zoo model NAME, verify its SHA-256, and cache it (a model already pulled is re-verified and kept)."""
    from mfsgen.depth import zoo

    try:
        path = zoo.pull(name, cache_dir=cache_dir, progress=True)
    except (OSError, ValueError) as error:  # a DownloadError is an OSError; ValueError: a link in the cache, an unknown name
        _fail(error, 1)
    click.echo(str(path))


@models.command("inspect")
@click.argument("path", type=FILE)
@click.option("--json", "as_json", is_flag=True, help="Print the full description as JSON instead.")
@click.option(
    "--inpaint", "inpaint_spec", metavar="SPEC", help="Check PATH as an inpainting network with this YAML/JSON spec instead."
)
def models_inspect(path: Path, as_json: bool, inpaint_spec: str | None) -> None:
    """Print an ONNX depth model's inputs, outputs and shapes and its `depth:` block; --inpaint: an inpainting one's."""
    from mfsgen.depth.inspect import inspect_lines
    from mfsgen.onnx.tensors import ModelSpecError
    from mfsgen.synthesis.inspect import inspect_inpainting

    if inpaint_spec is None:
        _echo(inspect_lines(path, as_json), ValueError)
        return
    try:
        click.echo(inspect_inpainting(path, inpaint_spec), nl=False)
    except ModelSpecError as error:
        _fail(f"{path} cannot be used as an inpainting model: {error}", 1)


@main.command()
@click.argument("out_dir", type=OUTPUT_FOLDER)
@click.option("--jobs", "--n-jobs", type=click.IntRange(min=1), default=1, help="Tars checked at once (threads).")
@NO_PROGRESS
@STORAGE_OPTIONS
def verify(out_dir: Path, jobs: int, no_progress: bool, storage_options: dict[str, Any]) -> None:
    """Check every member of finished run OUT_DIR against its index (reads only); exit 1 if anything is wrong."""
    from mfsgen.shards.verify import VerifyError, verify_lines

    _echo(verify_lines(out_dir, jobs=jobs, progress=not no_progress, storage_options=storage_options), VerifyError)


@main.command()
@click.argument("out_dir", type=OUTPUT_FOLDER)
@click.option("-o", "--output", type=_Path(dir_okay=False, path_type=Path), help="The figure (default: OUT_DIR/stats.png).")
@click.option(
    "--max-disparity", type=click.FloatRange(0, min_open=True), default=192.0, help="A network's maximum disparity (px)."
)
@click.option("--no-pixels", is_flag=True, help="Only the index: skip reading every disparity member (no per-pixel share).")
@click.option("--keep", multiple=True, metavar="RULE", help="Count what a filter keeps, e.g. 'curate_bad2<=60' (repeatable).")
@NO_PROGRESS
@STORAGE_OPTIONS
def stats(out_dir: Path, output, max_disparity, no_pixels, keep, no_progress, storage_options) -> None:
    """Summarise finished run OUT_DIR (counts, failures, statistics, --keep filters) as text and a PNG figure."""
    from mfsgen.loaders.stats import stats_lines

    options = {"max_disparity": max_disparity, "pixels": not no_pixels, "keep": keep}
    _echo(stats_lines(out_dir, output, progress=not no_progress, storage_options=storage_options, **options), OSError, ValueError)


class _ExportFormatType(click.ParamType):
    """``--format``: a registered export format, or ``module:Class`` for one of one's own."""

    name = "format"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        from mfsgen.loaders.exports.registry import export_format

        try:
            return export_format(value)
        except ValueError as error:
            self.fail(str(error), param, ctx)

    def get_metavar(self, param: click.Parameter, ctx: click.Context) -> str:
        return f"[{'|'.join(EXPORT_FORMATS)}|module:Class]"


@main.command("export")
@click.argument("out_dir", metavar="OUT", type=OUTPUT_FOLDER)
@click.option(
    "--format",
    "fmt",
    type=_ExportFormatType(),
    required=True,
    help="; ".join(f"{name}: {fmt.description}" for name, fmt in EXPORT_FORMATS.items())
    + "; module:Class: an ExportFormat of your own (docs/loader.md).",
)
@click.argument("dest", type=_Path(file_okay=False, path_type=Path))
@click.option("--jobs", "--n-jobs", type=click.IntRange(min=1), default=1, help="Parallel worker processes.")
@NO_PROGRESS
@click.option("--pair", help="I,J (I < J): the baselines of the views written as left and right (0: the source; default 0,1).")
@click.option("--triplet", help="--format triplet: the baselines L,C,R of its views (default -1,0,1).")
@STORAGE_OPTIONS
def export_command(out_dir: Path, fmt, dest: Path, jobs, no_progress, pair, triplet, storage_options) -> None:
    """Write the successful samples of output folder OUT to DEST in another dataset layout; a rerun resumes."""
    from mfsgen.loaders.export import export_lines

    options = {"jobs": jobs, "progress": not no_progress, "storage_options": storage_options}
    try:
        line, notes = export_lines(out_dir, dest, fmt, pair=pair, triplet=triplet, **options)
    except (ValueError, OSError) as error:  # an ExportError is a ValueError
        _fail(error, 1)
    click.echo(line)
    for note in notes:
        click.echo(note, err=True)


@main.command("merge")
@click.argument("outputs", metavar="OUT...", nargs=-1, required=True)
@click.option("--out", "merged", required=True, help="The merged output folder (new or empty), or an fsspec URL.")
@NO_PROGRESS
@STORAGE_OPTIONS
def merge_command(outputs: tuple[str, ...], merged: str, no_progress: bool, storage_options: dict[str, Any]) -> None:
    """Join output folders OUT... made in parts (folders, URLs or globs, in order) into one; the parts are only read."""
    from mfsgen.runner.merge import merge_lines

    _echo(merge_lines(outputs, merged, progress=not no_progress, storage_options=storage_options), OSError, ValueError)


# `eval` and `curate` both run a stereo network from its spec file.
_STEREO_SPEC = click.option(
    "--spec", type=FILE, help="YAML/JSON spec of --model: normalisation, layout, left, right, output, size."
)


@main.command("eval")
@click.option("--benchmark", required=True, type=click.Choice(list(BENCHMARKS)), help="Which benchmark ROOT holds.")
@click.option("--root", required=True, type=FOLDER, help="The benchmark's folder as unpacked (see docs/evaluation.md).")
@click.option("--pred", type=FOLDER, help="Folder of predicted disparities, <image name>.pfm/.png/.npy/.exr.")
@click.option("--model", type=FILE, help="An ONNX stereo network (inputs left, right; output disparity) to run instead.")
@_STEREO_SPEC
@click.option("--out", type=_Path(file_okay=False, path_type=Path), help="Write <benchmark>_metrics.csv and .json here.")
@click.option("--error-maps", is_flag=True, help="Also write a colour error map per image into OUT/error_maps/.")
@click.option("--split", type=click.Choice(SPLITS), default="val", help="val: the paper's images (all needed); all: every pair.")
@click.option(
    "--protocol", type=click.Choice(PROTOCOLS), default="devkit", help="devkit: the official evaluation; paper: the paper's."
)
@click.option(
    "--pred-padding", type=click.Choice(PADDINGS), default="none", help="Padding to crop from predictions (PSMNet: top-right)."
)
@NO_PROGRESS
def eval_command(benchmark: str, root, pred, model, spec, out, error_maps, split, protocol, pred_padding, no_progress) -> None:
    """Evaluate predictions or an ONNX stereo network on a benchmark: EPE and bad-pixel percentages.

    Scored as the benchmark's official devkit does, or as the paper's evaluation (docs/evaluation.md).
    """
    from mfsgen.evaluation.evaluate import check_arguments, eval_lines
    from mfsgen.evaluation.stereo_model import ModelSpecError, StereoSpec

    _usage(ValueError, check_arguments, pred, model, spec, out, error_maps, pred_padding)
    options = {"split": split, "protocol": protocol, "padding": pred_padding, "progress": not no_progress}
    lines = eval_lines(
        benchmark, root, pred, model, _usage(ModelSpecError, StereoSpec.read, spec), out, error_maps=error_maps, **options
    )
    _echo(lines, ValueError, OSError)  # BenchmarkError, PredictionError, ModelSpecError: ValueErrors


@main.command("curate")
@click.argument("out_dir", metavar="OUT", type=OUTPUT_FOLDER)
@click.option("--model", required=True, type=FILE, help="An ONNX stereo network, run as `mfsgen eval --model` runs it.")
@_STEREO_SPEC
@click.option("--metric", type=click.Choice(CURATE_METRICS), default="bad2")
@click.option(
    "--max",
    "limit",
    type=float,
    default=60.0,
    help="Samples above this score are made again (bad1/2/4: % of valid pixels, 0-100; epe: px).",
)
@click.option("--rounds", type=click.IntRange(min=0), default=0, help="Regeneration rounds (0: score only).")
@click.option(
    "--threads", type=click.IntRange(min=1, max=MAX_THREADS), default=1, help="ONNX Runtime threads; part of the scores' bytes."
)
def curate_command(out_dir: Path, model: Path, spec, metric: str, limit: float, rounds: int, threads) -> None:
    """Score every sample of OUT with a stereo network; with --rounds, make the failing ones again.

    Scores and curate_keep become index columns; rerun to resume (docs/curation.md).
    """
    from mfsgen.evaluation.stereo_model import StereoSpec
    from mfsgen.runner.curate import CurateSettings, UnfinishedOutputError, curate_lines
    from mfsgen.runner.errors import RunError

    settings = _usage(ValueError, lambda: CurateSettings(str(model), metric, limit, rounds, StereoSpec.read(spec)))
    try:
        _echo(curate_lines(out_dir, settings, threads=threads), UnfinishedOutputError, code=2)
    except (RunError, ValueError, OSError) as error:  # ModelSpecError is a ValueError
        _fail(error, 1)


if __name__ == "__main__":
    stop_on_sigterm()
    main()
