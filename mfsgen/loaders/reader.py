"""Framework-neutral reader of an mfsgen output folder (numpy only).

An output folder is opened through its ``index.parquet`` (docs/ARCHITECTURE.md): every member of a
sample is fetched with one seek and one read at the byte offset the index records, so random access
costs no tar scan. Sequential iteration goes shard by shard with one open file per shard.

    ds = open_dataset("out/", max_hole_fraction=0.2, dataset="coco")
    sample = ds[0]   # left, right (H, W, 3) uint8; disparity (H, W) float32 px; covered (H, W) bool

Every member read is checked against the SHA-256 its index row records (``verify=True``, the
default): hashing a 640x480 sample takes 3 ms against 37 ms to decode its PNGs and EXR (8 %),
and without it most bit flips in a JSON member decode silently to different provenance. Every read error is a
`SampleReadError` naming the sample key, the member, the tar and the byte offset; with
``on_error="skip"`` iteration skips such samples and counts them in `StereoDataset.skipped`.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import logging
import operator
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from mfsgen.common import storage
from mfsgen.common.codecs import decode_confidence, decode_exr, decode_exr_sized, decode_mask
from mfsgen.common.confined import linked_part
from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.depth.cache import cache_bound
from mfsgen.shards.index import ROWS_DIGEST_KEY, STATUS_FAILED, STATUS_OK, digest_problem, read_table
from mfsgen.shards.layout import OutputLayout, UnsafePathError, check_depth_cache_entry, sample_key
from mfsgen.shards.members import (
    FIELDS,
    VIEW_MEMBERS,
    ViewFields,
    all_fields,
    all_members,
    field_column,
    member,
    sample_view_fields,
    view_stat_column,
)
from mfsgen.shards.read import MemberChecksumError as MemberChecksumError  # re-exported: readers catch it here
from mfsgen.shards.read import MemberReader, SampleReadError
from mfsgen.shards.records import depth_cache_folders, names_cache_entry

ON_ERROR = ("raise", "skip")
# The columns a dataset of several output folders adds to their index rows: the row's folder and
# its key there (its `key` and `index` are renumbered across the folders, see `join_folders`).
FOLDER, FOLDER_KEY = "folder", "folder_key"
Folders = str | Path | Sequence[str | Path]

log = logging.getLogger("mfsgen")


class IndexChecksumError(ValueError):
    """index.parquet's rows do not match the digest it records: it changed after it was written."""


def _check_index(path: str, table: pa.Table) -> None:
    """Raise IndexChecksumError when the index's rows are not those it was written with (a row's
    offsets, sizes or SHA-256s could then point anywhere); an index from before digests were
    recorded is read with a warning."""
    if ROWS_DIGEST_KEY not in (table.schema.metadata or {}):
        log.warning("%s records no digest of its rows (written by an older mfsgen): its rows are not checked", path)
        return
    problem = digest_problem(table)
    if problem is not None:
        raise IndexChecksumError(f"{path}: {problem}; rerun the run that wrote it, and `mfsgen verify` the folder")


def webdataset_fields() -> list[str]:
    """The fields of mfsgen's members (every member of this process's sample contract), for
    webdataset's ``decode(..., only=webdataset_fields())``: it decodes those and leaves any other
    member as bytes, so that a member someone added to a shard (a ``.pyd`` or ``.pickle``, which
    webdataset's stock handlers unpickle, a ``.pth`` it gives ``torch.load``) runs no code."""
    return [m.field for m in all_members()]


def webdataset_decoder(key: str, data: bytes) -> np.ndarray | None:
    """A `webdataset` decoding handler for the members no stock handler reads right.

    Use it before the image handler, on mfsgen's members only:
    ``wds.WebDataset(urls).decode(webdataset_decoder, "rgb8", only=webdataset_fields())``.
    key: the field with a leading dot as webdataset passes it (``.disp.exr``); data: member bytes.
    Returns (H, W) float32 for ``*.exr`` (disparity, pixels), (H, W) bool for the masks
    (``mask.png``, ``occ.png``, ``view1_mask.png``...), (H, W) float32 in [0, 1] for ``conf.png``
    (16-bit: webdataset's image handlers convert it to 8-bit RGB, 255 on every pixel from
    255/65535 up), and None for everything else so that the next handler gets it.
    """
    field = key.lstrip(".").lower()
    known = next((m for m in all_members() if m.field == field), None)
    if known is not None and known.decode in (decode_exr, decode_mask, decode_confidence):
        return known.decode(data)
    if field.endswith(".exr") or field == "exr":
        return decode_exr(data)
    return None


def filter_expression(
    *,
    status: str | None = STATUS_OK,
    max_hole_fraction: float | None = None,
    dataset: str | Sequence[str] | None = None,
    scale_range: tuple[float, float] | None = None,
    where: pc.Expression | None = None,
) -> pc.Expression | None:
    """The pyarrow expression selecting index rows; None keeps every row.

    status: ``ok``/``failed``, None for both. max_hole_fraction: keep ``hole_fraction <= x``.
    dataset: a dataset name or several. scale_range: (lo, hi) pixels, inclusive, on ``scale``.
    where: any further pyarrow expression over index columns, e.g. ``pc.field("disp_max") < 192``.
    """
    terms = []
    if status is not None:
        if status not in (STATUS_OK, STATUS_FAILED):  # any other value would select nothing, silently
            raise ValueError(f"status must be {STATUS_OK!r}, {STATUS_FAILED!r} or None (both), got {status!r}")
        terms.append(pc.field("status") == status)
    if max_hole_fraction is not None:
        if not 0.0 <= max_hole_fraction <= 1.0:
            raise ValueError(f"max_hole_fraction must lie in [0, 1], got {max_hole_fraction}")
        terms.append(pc.field("hole_fraction") <= max_hole_fraction)
    if dataset is not None:
        names = [dataset] if isinstance(dataset, str) else list(dataset)
        terms.append(pc.field("dataset").isin(names))
    if scale_range is not None:
        low, high = scale_range
        if low > high:
            raise ValueError(f"scale_range {scale_range} has its lower bound above its upper bound")
        terms.append((pc.field("scale") >= low) & (pc.field("scale") <= high))
    if where is not None:
        if not isinstance(where, pc.Expression):
            raise TypeError(f"where must be a pyarrow.compute.Expression, got {type(where).__name__}")
        terms.append(where)
    return functools.reduce(operator.and_, terms) if terms else None


def output_folders(out_dir: Folders, storage_options: Mapping[str, Any] | None = None) -> list[str]:
    """The output folders `out_dir` names: a folder (a local path or a URL), a glob of folders
    (``runs/part-*``, sorted; a URL's listed with `storage_options`), or a list of either.
    ValueError for a glob that matches nothing, an empty list or a folder named twice."""
    entries = [out_dir] if isinstance(out_dir, (str, Path)) else list(out_dir)
    if not entries:
        raise ValueError("open_dataset needs at least one output folder")
    store = Storage.of([(str(entry), storage_options) for entry in entries])
    folders = []
    for entry in map(str, entries):
        matched = [entry]
        if glob.has_magic(entry):
            matched = sorted(glob.glob(entry)) if storage.is_local(entry) else _remote_glob(entry, store)
            if not matched:
                raise ValueError(f"{entry} matches no output folder")
        folders += [path if storage.is_local(path) else storage.absolute(path) for path in matched]
    # resolved: a link to a folder, or a path through .., names the folder itself
    real = [os.path.realpath(folder) if storage.is_local(folder) else storage.absolute(folder) for folder in folders]
    names: dict[str, list[str]] = {}
    for folder, resolved in zip(folders, real, strict=True):
        names.setdefault(resolved, []).append(folder)
    named_twice = [" and ".join(dict.fromkeys(named)) for named in names.values() if len(named) > 1]
    if named_twice:
        raise ValueError(f"{'; '.join(named_twice)}: one folder named more than once: its samples would be read twice")
    return folders


def _remote_glob(pattern: str, store: Storage) -> list[str]:
    fs, path = store.filesystem(pattern, fresh=True)
    protocol = pattern.split("://", 1)[0]
    return sorted(f"{protocol}://{match}" for match in fs.glob(path) if fs.isdir(match))


def _index_table(root: str, store: Storage, verify: bool) -> pa.Table:
    """The whole index of output folder `root` (checked against its digest with `verify`)."""
    layout = OutputLayout(root, store)
    path = layout.index
    if not store.exists(path):  # a FIFO or a folder there is refused by read_table, by name
        raise FileNotFoundError(layout.missing_index())
    table = read_table(path, store=store)
    if verify:
        _check_index(path, table)
    return table


def join_folders(folders: Sequence[str], tables: Sequence[pa.Table]) -> pa.Table:
    """The index rows of several output folders as one table, the folders' inputs numbered one
    after the other in the order given: a row's ``index`` is its folder's offset (the inputs of
    the folders before it) plus its own, its ``key`` that index's key, so keys are unique; the
    ``folder`` and ``folder_key`` columns say where the sample is. `mfsgen merge` numbers them so."""
    offset, parts = 0, []
    for folder, table in zip(folders, tables, strict=True):
        positions = table["index"].to_numpy() + offset
        renumbered = table.replace_schema_metadata(None)
        renumbered = renumbered.set_column(renumbered.schema.get_field_index("index"), "index", pa.array(positions, pa.int64()))
        keys = pa.array([sample_key(int(p)) for p in positions], pa.string())
        renumbered = renumbered.set_column(renumbered.schema.get_field_index("key"), "key", keys)
        renumbered = renumbered.append_column(FOLDER, pa.array([folder] * len(table), pa.string()))
        parts.append(renumbered.append_column(FOLDER_KEY, table["key"]))
        offset = int(positions.max()) + 1 if len(table) else offset
    return pa.concat_tables(parts, promote_options="default")


def open_dataset(
    out_dir: Folders,
    *,
    status: str | None = STATUS_OK,
    max_hole_fraction: float | None = None,
    dataset: str | Sequence[str] | None = None,
    scale_range: tuple[float, float] | None = None,
    where: pc.Expression | None = None,
    verify: bool = True,
    on_error: Literal["raise", "skip"] = "raise",
    storage_options: Mapping[str, Any] | None = None,
) -> StereoDataset:
    """Open an output folder through its ``index.parquet``, keeping the rows the filters select.

    out_dir: a local folder or a URL (``s3://bucket/out``); or several, read as one: a list, or
    a glob (``runs/part-*``), each folder with its own shards and index. Their samples are
    numbered one after the other in the order given (`join_folders`: keys stay unique; the
    rows' ``folder`` and ``folder_key`` say where each sample is), as `mfsgen merge` numbers them.
    Filters are those of `filter_expression` (default: successful samples only).
    verify: check the index's rows against the digest it records (raises `IndexChecksumError`)
    and each member read against its SHA-256 in the index (raises `MemberChecksumError`).
    on_error: ``"skip"`` makes iteration pass over samples that cannot be read (counted in
    `StereoDataset.skipped`, each logged as a warning); random access (``ds[i]``) always raises.
    storage_options: fsspec options for URLs (``endpoint_url``, ``key``, ``secret``...), for this
    dataset only (and the datasets made from it: `StereoDataset.storage`); without them fsspec's
    configuration and environment apply.
    """
    folders = output_folders(out_dir, storage_options)
    store = Storage.of([(folder, storage_options) for folder in folders])
    tables = [_index_table(folder, store, verify) for folder in folders]
    table = tables[0] if len(tables) == 1 else join_folders(folders, tables)
    where_from = folders[0] if len(folders) == 1 else " + ".join(folders)
    if dataset is not None:
        # A misspelt name would silently select nothing.
        known = set(table.column("dataset").to_pylist())
        unknown = sorted(set([dataset] if isinstance(dataset, str) else dataset) - known)
        if unknown:
            raise ValueError(f"{where_from} has no dataset {', '.join(map(repr, unknown))}; it has {sorted(map(str, known))}")
    expression = filter_expression(
        status=status,
        max_hole_fraction=max_hole_fraction,
        dataset=dataset,
        scale_range=scale_range,
        where=where,
    )
    if expression is not None:
        try:
            table = table.filter(expression)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as error:
            raise ValueError(
                f"filter {expression} does not apply to {where_from}: {error}; index columns are {table.column_names}"
            ) from error
    return StereoDataset(where_from, table, verify=verify, on_error=on_error, storage=store)


def _tar_ids(folders: list[str] | None, tars: list[str | None]) -> list[str | None]:
    """Each row's tar identity: its name, or with several folders its folder joined to it."""
    if folders is None:
        return tars
    return [None if tar is None else storage.join(folder, *tar.split("/")) for folder, tar in zip(folders, tars, strict=True)]


# What `StereoDataset._derive` makes from the index: a pickled dataset holds everything else (a
# subclass's own attributes too), and a lookup missing here is only sent along.
_DERIVED = (
    "_keys",
    "_positions",
    "_tars",
    "_folders",
    "_own_keys",
    "_shard_ids",
    "_shapes",
    "_locations",
    "fields",
    "stored_fields",
    "_view_baselines",
    "same_view_slots",
)


def refuse_one_name(names: Sequence[str] | None, argument: str) -> None:
    """TypeError for one name given where a sequence of names is (``fields``, the torch loaders'
    ``members``): a text is a sequence of letters, so ``"mask.png"`` would be read as the fields
    'm', 'a', ..."""
    if isinstance(names, str):
        raise TypeError(f"{argument}: {names!r} is one field name; pass a tuple of them: {argument}=({names!r},)")


class StereoDataset:
    """The samples of an output folder selected by an index table.

    `index` is the (filtered) pyarrow table, one row per sample, in index order. Samples are dicts:
    ``left``, ``right`` (H, W, 3) uint8 RGB; ``disparity`` (H, W) float32, pixels, left view;
    ``covered`` (H, W) bool, right-view pixels reached by the warp; ``provenance`` (the sample's
    json: synthesis ``settings``, ``seed``, ``source``, model); ``key`` str; ``index`` int.
    `skipped` counts the samples iteration passed over with ``on_error="skip"`` (in this process).
    `storage` reads the folder (`mfsgen.common.storage.Storage`: its fsspec options travel with the
    dataset, to DataLoader workers too). Opened from several folders (`open_dataset`), `root`
    names them all (joined by `` + ``) and the index has the `FOLDER` and `FOLDER_KEY` columns.
    """

    def __init__(
        self,
        root: str | Path,
        index: pa.Table,
        *,
        verify: bool = True,
        on_error: Literal["raise", "skip"] = "raise",
        storage: Storage = DEFAULT,
    ) -> None:
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")
        self.root = str(root)  # a local path or a URL
        self.storage = storage
        self.index = index
        self.verify = verify
        self.on_error = on_error
        self.skipped = 0
        self._parent: StereoDataset | None = None  # an `iter_shards` shard counts its skips there too
        self._derive()

    def __getstate__(self) -> dict[str, Any]:
        # What `_derive` makes from the index is made again where the copy is unpickled (a spawned
        # DataLoader worker): sending its offsets, sizes and keys too would make the pickle 40 %
        # larger (181 MB instead of 130 per 100,000 rows of a default run), in every worker. An
        # `iter_shards` shard leaves its parent behind: its skips could not reach the parent from
        # another process, and the parent's whole index would travel with every shard.
        state = {name: value for name, value in self.__dict__.items() if name not in _DERIVED}
        return state | {"_parent": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._derive()

    def _derive(self) -> None:
        """The per-row lookups read from `index`: fields, member locations, keys, views."""
        index = self.index
        # Plain Python/numpy copies of the hot columns: per-row access to arrow columns is slow.
        self._keys: list[str] = index["key"].to_pylist()
        self._positions = index["index"].to_numpy()
        self._tars: list[str | None] = index["tar"].to_pylist()
        several = FOLDER in index.column_names
        self._folders: list[str] | None = index[FOLDER].to_pylist() if several else None
        self._own_keys: list[str] = index[FOLDER_KEY].to_pylist() if several else self._keys
        # a tar's identity: its name, or its folder and name when the folders are several
        self._shard_ids = _tar_ids(self._folders, self._tars)
        self._shapes = np.stack([index["height"].fill_null(0).to_numpy(), index["width"].fill_null(0).to_numpy()], axis=1)
        self._locations = {
            field: np.stack(
                [
                    index[f"{field_column(field)}_offset"].fill_null(-1).to_numpy(),
                    index[f"{field_column(field)}_size"].fill_null(-1).to_numpy(),
                ],
                axis=1,
            )
            for field in all_fields()
            if f"{field_column(field)}_offset" in index.column_names  # a member registered after the output was made
        }
        # the standard members, and the optional ones and extra views' that every written sample has
        # (folders of runs with other pipelines, read as one, share what they all hold)
        written = np.array([tar is not None for tar in self._tars], dtype=bool)
        stored = {f: self._locations[f][written, 0] >= 0 for f in self._locations if f not in FIELDS and written.any()}
        self.fields: tuple[str, ...] = FIELDS + tuple(f for f, has in stored.items() if has.all())
        # ... and those that some sample has (`read(..., stored_only=True)` reads each sample's own)
        self.stored_fields: tuple[str, ...] = FIELDS + tuple(f for f, has in stored.items() if has.any())
        # the baseline of each extra view slot (synthesis.views), NaN where a sample has none
        self._view_baselines = np.full((len(self), len(VIEW_MEMBERS)), np.nan)
        for n, slot in enumerate(VIEW_MEMBERS):
            column = view_stat_column(slot, "baseline")
            if column in index.column_names and len(self):
                self._view_baselines[:, n] = index[column].to_numpy(zero_copy_only=False)
        # every sample's extra views in the same slots (one run's do; several folders' may not)
        layouts = self._view_baselines[written]
        first = layouts[:1]
        self.same_view_slots = bool(((layouts == first) | (np.isnan(layouts) & np.isnan(first))).all())

    def __len__(self) -> int:
        return len(self._keys)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.read(i)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return self.iter_samples(range(len(self)))

    def __repr__(self) -> str:
        return f"StereoDataset({str(self.root)!r}, {len(self)} samples, {len(self.shards())} shards)"

    def key(self, i: int) -> str:
        return self._keys[self._position(i)]

    def input_index(self, i: int) -> int:
        """The input position (`index` column) of sample i: a stable id across filters."""
        return int(self._positions[self._position(i)])

    def row(self, i: int) -> dict[str, Any]:
        """The full index row of sample i as a dict."""
        return self.index.slice(self._position(i), 1).to_pylist()[0]

    def shards(self) -> list[str]:
        """Tar paths (relative to the root; with several folders, the tars' own paths) holding the
        selected samples, in index order."""
        return list(dict.fromkeys(tar for tar in self._shard_ids if tar is not None))

    def shard_positions(self) -> list[np.ndarray]:
        """For each of `shards()`, the positions of its samples in this dataset."""
        order = {tar: n for n, tar in enumerate(self.shards())}
        shard_of = np.array([-1 if tar is None else order.get(tar, -1) for tar in self._shard_ids], dtype=np.int64)
        return [np.flatnonzero(shard_of == n) for n in range(len(order))]

    def subset(self, positions: Sequence[int] | np.ndarray) -> StereoDataset:
        """A dataset of the given positions of this one, in that order."""
        rows = self.index.take(np.asarray(positions, dtype=np.int64))
        return StereoDataset(self.root, rows, verify=self.verify, on_error=self.on_error, storage=self.storage)

    def iter_shards(self) -> Iterator[StereoDataset]:
        """One sub-dataset per shard, in index order; iterating each reads its tar sequentially.
        A sample a shard skips (``on_error="skip"``) counts in its `skipped` and in this one's."""
        for positions in self.shard_positions():
            shard = self.subset(positions)
            shard._parent = self
            yield shard

    def read(self, i: int, fields: Sequence[str] | None = None, stored_only: bool = False) -> dict[str, Any]:
        """Decode sample i's members `fields` (default: all of `self.fields`) into a sample dict;
        stored_only: leave out those of `fields` that the sample does not store (else an error)."""
        i = self._position(i)
        with self._readers() as reader_of:
            return self._decode(reader_of(i), i, self._asked(fields), stored_only)

    def read_members(self, i: int, fields: Sequence[str] | None = None) -> dict[str, bytes]:
        """Sample i's raw member bytes by field: one seek and one read each (verified if asked)."""
        i = self._position(i)
        with self._readers() as reader_of:
            fields = self._asked(fields)
            return reader_of(i).read_members(self._row(i, fields), fields)

    def iter_samples(
        self, positions: Iterable[int], fields: Sequence[str] | None = None, stored_only: bool = False
    ) -> Iterator[dict[str, Any]]:
        """Decode the samples at `positions` in that order, reusing the open tar between them
        (fields, stored_only: as `read`).

        With ``on_error="skip"`` a sample that cannot be read is left out and counted in `skipped`.
        """
        return (sample for _, sample in self.iter_positioned(positions, fields, stored_only))

    def iter_positioned(
        self, positions: Iterable[int], fields: Sequence[str] | None = None, stored_only: bool = False
    ) -> Iterator[tuple[int, dict[str, Any]]]:
        """`iter_samples` yielding (position in this dataset, sample): with ``on_error="skip"``
        the positions left out cannot be told from the samples' order alone."""
        fields = self._asked(fields)
        with self._readers(sequential=True) as reader_of:
            for i in positions:
                i = self._position(int(i))
                try:
                    sample = self._decode(reader_of(i), i, fields, stored_only)
                except SampleReadError as error:
                    if self.on_error == "raise":
                        raise
                    counter: StereoDataset | None = self
                    while counter is not None:
                        counter.skipped += 1
                        counter = counter._parent
                    log.warning("skipped: %s", error)
                    continue
                yield i, sample

    def views(self, i: int) -> tuple[ViewFields, ...]:
        """Where each view of sample i is stored, in ascending baseline order: the source (0), the
        right view (1) and the extra views of ``synthesis.views`` (`ViewFields`)."""
        i = self._position(i)
        extra = {slot: float(b) for slot, b in zip(VIEW_MEMBERS, self._view_baselines[i], strict=True) if np.isfinite(b)}
        lacking = [slot for slot in extra if VIEW_MEMBERS[slot][0].field not in self.stored(i)]
        if lacking:  # an edited row: every reader of the view would fail on a member it has no location of
            image = VIEW_MEMBERS[lacking[0]][0].field
            problem = f"its index row records view {lacking[0]}'s baseline {extra[lacking[0]]} but no location of it"
            raise SampleReadError(self._keys[i], image, self._tars[i], None, problem)
        # the sample's own members: read as one with a one-view folder, a many-view sample keeps
        # its right view's disparity (disp_right.exr), which `fields` (those every sample has) lacks
        return sample_view_fields(extra, self.stored(i))

    def view_layouts(self) -> dict[tuple[ViewFields, ...], np.ndarray]:
        """The positions of the samples by where their views are stored (`views`), ascending: one
        run's samples share one layout, folders of runs with other ``synthesis.views`` read as
        one have several. Grouped on the index's arrays, so that each layout is built once."""
        if not len(self):
            return {}
        stored = np.stack([where[:, 0] >= 0 for where in self._locations.values()], axis=1)
        rows = np.concatenate([np.nan_to_num(self._view_baselines, nan=np.inf), stored], axis=1)
        _, firsts, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
        layouts: dict[tuple[ViewFields, ...], np.ndarray] = {}
        for n, first in enumerate(firsts):  # rows differing in members of no view share a layout
            views, positions = self.views(int(first)), np.flatnonzero(inverse.ravel() == n)
            layouts[views] = np.union1d(layouts[views], positions) if views in layouts else positions
        return layouts

    def own_fields(self, i: int) -> tuple[str, ...]:
        """The members sample i is read with where each sample gives its own: `fields` (every
        sample's, whose lack is a read error naming it) and the others it stores (`stored`: folders
        of several pipelines read as one, merged runs of other ``synthesis.views``)."""
        return (*self.fields, *(field for field in self.stored(i) if field not in self.fields))

    def stored(self, i: int) -> tuple[str, ...]:
        """The members sample i stores, in `mfsgen.shards.members.all_members` order: `fields` and
        those only some samples have (folders of other pipelines read as one); none for a failure."""
        i = self._position(i)
        return tuple(field for field, where in self._locations.items() if where[i, 0] >= 0)

    def depth(self, i: int) -> np.ndarray:
        """Sample i's cached raw relative inverse depth, (H, W) float32, from ``depth_cache``."""
        i = self._position(i)
        relative = self.index["depth_cache"][i].as_py()
        if relative is None:
            raise ValueError(
                f"sample {self._keys[i]} has no depth_cache entry: the run was made without "
                "depth.cache: true, so online synthesis is not possible"
            )
        check_depth_cache_entry(relative)  # a path from the index opens only a cache entry, never through ..
        folder = self._folder(i)
        if not names_cache_entry(relative, self._depth_cache_folders(folder)):  # nor another host's URL
            raise UnsafePathError(
                f"depth_cache {relative!r} of sample {self._keys[i]} is not an entry of {folder}/depth_cache "
                "nor of the run's depth.cache_dir (manifest.resolved.yaml)"
            )
        # an absolute cache path (a shared depth.cache_dir, which a merge leaves in place) or a URL
        # stays as it is; only a path inside the folder is joined to it and checked for links there
        outside = "://" in relative or Path(relative).is_absolute()
        path = relative if outside else storage.join(folder, *relative.split("/"))
        if not outside and storage.is_local(folder) and (link := linked_part(storage.local_path(folder), relative)):
            raise UnsafePathError(f"depth cache of sample {self._keys[i]} lies through the symbolic link {link}: remove it")
        if not self.storage.is_file(path):
            raise FileNotFoundError(f"depth cache of sample {self._keys[i]} is missing: {path}")
        shape = (int(self._shapes[i][0]), int(self._shapes[i][1]))
        try:  # read at most a float32 map of the row's size: a sparse file of gigabytes costs no more
            return decode_exr_sized(self.storage.read_bytes(path, cache_bound(*shape)), shape)
        except ValueError as error:  # FileTooLargeError too
            raise ValueError(f"depth cache {path} of sample {self._keys[i]}: {error}") from None

    def _depth_cache_folders(self, folder: str) -> tuple[str | None, ...]:
        """`depth_cache_folders` of one of the dataset's folders, read once."""
        known = self.__dict__.setdefault("_cache_folders", {})
        if folder not in known:
            known[folder] = depth_cache_folders(OutputLayout(folder, self.storage))
        return known[folder]

    def _position(self, i: int) -> int:
        n = len(self._keys)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range for a dataset of {n} samples")
        return i % n

    def _folder(self, i: int) -> str:
        """The output folder of the row at position i."""
        return self.root if self._folders is None else self._folders[i]

    def origin(self, i: int) -> str:
        """Where sample i is: its key in its own output folder, and that folder."""
        i = self._position(i)
        return f"{self._own_keys[i]} of {self._folder(i)}"

    @contextlib.contextmanager
    def _readers(self, sequential: bool = False) -> Iterator[Callable[[int], MemberReader]]:
        """The member reader of each row's folder: one per folder, opened on first use (a dataset of
        several folders reads each through its own)."""
        with contextlib.ExitStack() as stack:
            readers: dict[str, MemberReader] = {}

            def reader_of(i: int) -> MemberReader:
                folder = self._folder(i)
                if folder not in readers:
                    reader = MemberReader(folder, self.storage, verify=self.verify, sequential=sequential)
                    readers[folder] = stack.enter_context(reader)
                return readers[folder]

            yield reader_of

    def _asked(self, fields: Sequence[str] | None) -> Sequence[str]:
        """The member fields a read names (None: all of `fields`); one name alone is refused, as
        a text is a sequence of letters and would be read as fields 'd', 'i', ..."""
        refuse_one_name(fields, "fields")
        return self.fields if fields is None else fields

    def _row(self, i: int, fields: Sequence[str]) -> dict[str, Any]:
        """What the member reader needs of sample i's index row to read its members ``fields``; its
        key is the one in its folder (its tar's member names, its provenance's)."""
        unknown = [field for field in fields if field not in self._locations]
        if unknown:
            raise ValueError(f"unknown member field {unknown[0]!r}; {self.root} has {list(self.stored_fields)}")
        tar, (height, width) = self._tars[i], (int(v) for v in self._shapes[i])
        row: dict[str, Any] = {"key": self._own_keys[i], "tar": tar, "height": height, "width": width}
        row["error"] = None if tar else self.index["error"][i].as_py()
        for field in fields:
            prefix, (offset, size) = field_column(field), (int(v) for v in self._locations[field][i])
            row[f"{prefix}_offset"], row[f"{prefix}_size"] = (None, None) if offset < 0 else (offset, size)
            row[f"{prefix}_sha256"] = self.index[f"{prefix}_sha256"][i].as_py() if self.verify else None
        return row

    def _decode(self, reader: MemberReader, i: int, fields: Sequence[str], stored_only: bool = False) -> dict[str, Any]:
        if stored_only:
            fields = [f for f in fields if f not in self._locations or self._locations[f][i, 0] >= 0]
        row = self._row(i, fields)
        values = {member(field).key: reader.read_value(row, field) for field in fields}
        return {"key": self._keys[i], "index": int(self._positions[i]), **values}
