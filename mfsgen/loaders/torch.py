"""PyTorch datasets over an mfsgen output folder (the only module that imports torch).

`MfsDataset` is map-style (use it with a sampler: `DistributedSampler` under DDP);
`MfsIterableDataset` reads shard by shard and splits the epoch's samples over distributed ranks
and DataLoader workers itself, with no duplicate and no missing sample per epoch; its
`state_dict` / `load_state_dict` resume an epoch mid-way (torchdata's ``StatefulDataLoader``).

Every random draw of a sample (crop, augmentation, and in online mode flip, background, scale)
comes from an rng seeded by (seed, epoch, input index) through `np.random.SeedSequence`, so
results depend neither on the worker count nor on the order samples are read. Call `set_epoch`
before each epoch; the epoch sits in shared memory, so persistent DataLoader workers see it too.

Items are dicts by default; ``item="tuple"`` gives torchvision's stereo convention instead,
``(left, right, disparity (1, h, w), valid (h, w))``. `MfsMixture` draws from several datasets
(e.g. an MfS run and a KITTI-raw fine-tuning run) with mixing weights.

Online mode synthesises the right view and disparity on the fly from the run's depth cache, with a
fresh scale per epoch (the paper's own way of training): it needs a run made with
``depth.cache: true``.
"""

from __future__ import annotations

import dataclasses
import inspect
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
import torch
import torch.distributed
import torch.utils.data

from mfsgen.common.settings import build, did_you_mean
from mfsgen.loaders.augment import AugmentSettings, Extra, augment_pair, augment_views
from mfsgen.loaders.reader import Folders, StereoDataset, open_dataset, refuse_one_name
from mfsgen.loaders.views import ViewChoice, ViewSelection, arrange_views
from mfsgen.shards.members import VIEW_FIELDS, Member, member, optional_members
from mfsgen.synthesis.views import stored_baseline

if TYPE_CHECKING:
    from mfsgen.synthesis.methods import Method

OFFLINE_FIELDS = ("left.png", "right.png", "disp.exr")
ONLINE_FIELDS = ("left.png", "json")
# The keys of every dict item; offline items add the optional members their output holds.
ITEM_KEYS = ("left", "right", "disparity", "valid", "key", "index")
# With views=...: a pair's items add its baselines; all views' items are these.
PAIR_ITEM_KEYS = (*ITEM_KEYS, "baselines")
ALL_VIEWS_ITEM_KEYS = ("views", "disparities", "valid", "baselines", "key", "index")
ITEM_MODES = ("dict", "tuple")
ItemMode = Literal["dict", "tuple"]


# The last entropy word separates the per-sample streams from the epoch-order stream (SeedSequence
# pads short entropy with zeros, so [seed, epoch] alone would equal sample 0's [seed, epoch, 0]).
_SAMPLE_STREAM, _ORDER_STREAM, _MIXTURE_STREAM = 0, 1, 2


def _checked_seed(seed: Any) -> int:
    """``seed`` if it can start the rngs: a non-negative integer. Checked when a dataset is made,
    as SeedSequence would refuse None or -1 only at the first item, in words about its entropy."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0 (the draws of every sample come from it), got {seed!r}")
    return int(seed)


def _check_online(reader: StereoDataset, online: bool, synthesis: Mapping[str, Any] | None) -> None:
    """ValueError for ``synthesis`` settings without online mode, online mode over an output
    without the depth cache its methods read, or settings a method refuses (a typo fails here,
    not at the first item of a training job: checked over the first sample's stored settings, as
    its item will be)."""
    if synthesis and not online:  # offline items are the stored samples: the settings would change nothing
        raise ValueError(
            f"synthesis={dict(synthesis)!r} sets online mode's synthesis, but online is False: offline items are the "
            "samples as stored; pass online=True (from an output with depth.cache: true), or run the manifest with them"
        )
    if not online:
        return
    methods = {str(synthesis.get("method"))} if synthesis and "method" in synthesis else set(reader.index["method"].to_pylist())
    uses_depth = any(online_method(name or "mfs").uses_depth for name in methods)
    if uses_depth and len(reader) and reader.index["depth_cache"].null_count == len(reader):
        raise ValueError(
            f"online mode needs the depth cache, but {reader.root} was made without "
            "depth.cache: true (its index has no depth_cache paths)"
        )
    if synthesis and len(reader):
        online_settings(reader.read(0, ("json",))["provenance"], synthesis)


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The rng of one sample in one epoch; `index` is the sample's input position."""
    return np.random.default_rng(np.random.SeedSequence([seed, epoch, index, _SAMPLE_STREAM]))


class _SampleMaker:
    """Turns decoded samples into training tensors; shared by both datasets (picklable)."""

    def __init__(
        self,
        reader: StereoDataset,
        augment: AugmentSettings,
        seed: int,
        online: bool,
        synthesis: Mapping[str, Any] | None,
        flip_probability: float,
        item: ItemMode = "dict",
        members: Sequence[str] = (),
        views: ViewChoice | None = None,
        view_flip_probability: float = 0.0,
    ) -> None:
        if item not in ITEM_MODES:
            raise ValueError(f"item must be 'dict' or 'tuple', got {item!r}")
        if not isinstance(augment, AugmentSettings):  # a dict of its fields failed at the first item
            raise TypeError(
                f"augment must be an AugmentSettings, got a {type(augment).__name__}: "
                "augment=AugmentSettings(crop=(320, 608), ...) (from mfsgen.loaders.augment)"
            )
        _check_online(reader, online, synthesis)
        if not 0.0 <= flip_probability <= 1.0:
            raise ValueError(f"flip_probability must lie in [0, 1], got {flip_probability}")
        self.reader = reader
        self.augment = augment
        self.seed = _checked_seed(seed)
        self.online = online
        self.synthesis = dict(synthesis or {})
        self.flip_probability = flip_probability
        self.item = item
        # the optional members the output holds, each augmented with its view (online: those of the
        # input image and its depth, conf.png; the others belong to the stored synthesis)
        self.carried: tuple[Member, ...] = _asked_members(reader, members, online) + tuple(
            m for m in optional_members() if m.field in reader.fields and (m.of_input or not online)
        )
        self.fields = (ONLINE_FIELDS if online else OFFLINE_FIELDS) + tuple(m.field for m in self.carried)
        self.stored_only = False  # with views=: each item reads the views its sample stores

        if not 0.0 <= view_flip_probability <= 1.0:
            raise ValueError(f"view_flip_probability must lie in [0, 1], got {view_flip_probability}")
        if view_flip_probability and views is None:
            raise ValueError("view_flip_probability flips the views an item shows: choose them with views=(0.0, 1.0) or others")
        self.view_flip_probability = view_flip_probability
        self.selection = None if views is None else self._selection(views, members, online)

    def _selection(self, views: ViewChoice, members: Sequence[str], online: bool) -> ViewSelection:
        """The parsed views=; the items then carry the views alone (read: every stored view)."""
        selection = ViewSelection.parse(views)
        if not online:
            self._check_views(selection)
        if members:
            raise ValueError(
                f"members: {list(members)} live on the source and right views; with views= items carry the views alone"
            )
        if selection.all and self.item == "tuple":
            raise ValueError("views='all' gives dict items (views, disparities, valid, baselines); item='tuple' is a pair's")
        self.carried = ()
        self.fields = ONLINE_FIELDS if online else self._view_fields(selection)
        self.stored_only = not online
        return selection

    def _check_views(self, selection: ViewSelection) -> None:
        """ValueError, before any item, unless every sample stores what ``selection`` may draw
        (folders of runs with other ``synthesis.views`` read as one may not): how many do not,
        the first of them and where it is."""
        layouts = self.reader.view_layouts()
        for views, positions in layouts.items():
            try:
                selection.check(views, bool(self.view_flip_probability))
            except ValueError as error:
                if len(layouts) == 1:
                    raise
                first = self.reader.origin(int(positions[0]))
                raise ValueError(
                    f"{error} ({len(positions)} of the {len(self.reader)} samples, the first {first}: "
                    "runs of other synthesis.views read as one); read each run's folder, or views every sample has"
                ) from None

    def _view_fields(self, selection: ViewSelection) -> tuple[str, ...]:
        """The members an offline item reads: one fixed pair's two views (and the disparity a flip
        needs; where every sample's views sit in the same slots, the first sample says where), else
        every view some sample stores (each item reads its own: `stored_only`)."""
        if selection.pairs is not None and len(selection.pairs) == 1 and len(self.reader) and self.reader.same_view_slots:
            views = {view.baseline: view for view in self.reader.views(0)}
            chosen = [views[b] for b in selection.pairs[0] if b in views]
            if len(chosen) == 2:
                wanted = [chosen[0].image, chosen[1].image, chosen[0].disparity, chosen[1].disparity]
                return (*dict.fromkeys(f for f in wanted if f is not None), "json")
        stored = ("right.png", "disp.exr", "disp_right.exr", *VIEW_FIELDS)
        return ("left.png", *(f for f in stored if f in self.reader.stored_fields), "json")

    @property
    def item_keys(self) -> tuple[str, ...]:
        """The keys of every dict item (None-free: each item has all of them)."""
        if self.selection is not None:
            return ALL_VIEWS_ITEM_KEYS if self.selection.all else PAIR_ITEM_KEYS
        return ITEM_KEYS + tuple(m.key for m in self.carried)

    def __call__(self, position: int, sample: dict[str, Any], epoch: int) -> dict[str, Any] | tuple:
        """position: the sample's position in `reader`; sample: its members `fields`, decoded."""
        rng = sample_rng(self.seed, epoch, sample["index"])
        if self.selection is not None:
            return self._views_item(position, sample, rng, self.selection)
        values = {m.key: sample[m.key] for m in self.carried}
        if self.online:
            left, result, mirrored = self._synthesise(position, sample, rng)
            right, disparity = result.right, result.disparity
            if mirrored:  # the input's own members turn with the image
                values = {key: np.ascontiguousarray(value[:, ::-1]) for key, value in values.items()}
        else:
            left, right, disparity = sample["left"], sample["right"], sample["disparity"]
        extras = {m.key: Extra(values[m.key], *m.transform) for m in self.carried}
        _note_padding(left.shape[:2], self.augment.crop, self.reader.root)
        pair = augment_pair(left, right, disparity, rng, self.augment, extras=extras)
        if self.item == "tuple":
            return (
                torch.from_numpy(pair.left),
                torch.from_numpy(pair.right),
                torch.from_numpy(pair.disparity[None]),
                torch.from_numpy(pair.valid),
            )
        item = {
            "left": torch.from_numpy(pair.left),
            "right": torch.from_numpy(pair.right),
            "disparity": torch.from_numpy(pair.disparity),
            "valid": torch.from_numpy(pair.valid),
            "key": sample["key"],
            "index": sample["index"],
        }
        item |= {key: torch.from_numpy(array) for key, array in pair.extras.items()}
        return item

    def _views_item(
        self, position: int, sample: dict[str, Any], rng: np.random.Generator, selection: ViewSelection
    ) -> dict[str, Any] | tuple:
        """An item of the views ``selection`` chooses (`mfsgen.loaders.views`), augmented alike."""
        images, disparities = self._online_views(position, sample, rng) if self.online else self._stored_views(position, sample)
        random_pair = not selection.all and (selection.pairs is None or len(selection.pairs) > 1)
        chosen = selection.choose(list(images), rng if random_pair else None)
        flip = bool(self.view_flip_probability) and bool(rng.random() < self.view_flip_probability)
        arranged = arrange_views(chosen, images, disparities, pair=not selection.all, flip=flip)
        maps = arranged.disparities + [None] * (len(arranged.images) - len(arranged.disparities))
        _note_padding(arranged.images[0].shape[:2], self.augment.crop, self.reader.root)
        out = augment_views(arranged.images, maps, rng, self.augment)
        baselines = torch.tensor(arranged.baselines, dtype=torch.float32)
        if selection.all:
            return {
                # torch.stack, not np.stack: the latter keeps the views' (h, w, 3) layout, and so would batches
                # collated without workers (not contiguous: .view(B * V, 3, h, w) fails)
                "views": torch.stack([torch.from_numpy(image) for image in out.images]),
                "disparities": torch.from_numpy(np.stack([d for d in out.disparities if d is not None])),
                "valid": torch.from_numpy(np.stack([v for v in out.valid if v is not None])),
                "baselines": baselines,
                "key": sample["key"],
                "index": sample["index"],
            }
        left, right = (torch.from_numpy(image) for image in out.images)
        disparity, valid = torch.from_numpy(_left_of_pair(out.disparities)), torch.from_numpy(_left_of_pair(out.valid))
        if self.item == "tuple":
            return left, right, disparity[None], valid
        item = {"left": left, "right": right, "disparity": disparity, "valid": valid, "key": sample["key"]}
        return item | {"index": sample["index"], "baselines": baselines}

    def _stored_views(self, position: int, sample: dict[str, Any]) -> tuple[dict[float, np.ndarray], dict[float, np.ndarray]]:
        """Each read view's image and (where read) unit-baseline disparity, by baseline."""
        images, disparities = {}, {}
        for view in self.reader.views(position):
            if member(view.image).key in sample:
                images[view.baseline] = sample[member(view.image).key]
            if view.disparity is not None and member(view.disparity).key in sample:
                disparities[view.baseline] = sample[member(view.disparity).key]
        return images, disparities

    def _online_views(
        self, position: int, sample: dict[str, Any], rng: np.random.Generator
    ) -> tuple[dict[float, np.ndarray], dict[float, np.ndarray]]:
        """The views of a fresh synthesis (the sample's own ``views`` setting), as `_stored_views`."""
        image, result, _ = self._synthesise(position, sample, rng)
        assert result.right_disparity is not None  # mfs keeps it
        images = {0.0: image, 1.0: result.right} | {stored_baseline(v.baseline): v.image for v in result.views}
        disparities = {0.0: result.disparity, 1.0: result.right_disparity}
        disparities |= {stored_baseline(v.baseline): v.disparity for v in result.views}
        return images, disparities

    def _synthesise(self, position: int, sample: dict[str, Any], rng: np.random.Generator) -> tuple[np.ndarray, Any, bool]:
        """(left, the `SynthesisResult`, whether the input was mirrored) of a fresh synthesis by
        the sample's method (or the one ``synthesis`` names), from the methods registry."""
        method, typed, depth_kind = online_settings(sample["provenance"], self.synthesis)
        image = sample["left"]
        depth = self.reader.depth(position) if method.uses_depth else None
        mirrored = bool(rng.random() < self.flip_probability)
        if mirrored:
            image = np.ascontiguousarray(image[:, ::-1])
            depth = None if depth is None else np.ascontiguousarray(depth[:, ::-1])
        seed = int(rng.integers(np.iinfo(np.int64).max))
        result = method.run(image, depth, depth_kind, _OtherSamples(self.reader, position), seed, typed)
        return result.left if result.left is not None else image, result, mirrored


class _OtherSamples:
    """The other images of an online sample: left views of the dataset's other samples."""

    def __init__(self, reader: StereoDataset, position: int) -> None:
        self.reader, self.position = reader, position

    def draw(self, rng: np.random.Generator) -> tuple[np.ndarray, str]:
        """Another sample's left image and its key, never the sample's own when there is another."""
        n = len(self.reader)
        other = (self.position + int(rng.integers(1, n))) % n if n > 1 else self.position
        return self.reader.read(other, ("left.png",))["left"], self.reader.key(other)


def online_settings(provenance: Mapping[str, Any], synthesis: Mapping[str, Any]) -> tuple[Method, Any, str]:
    """(the method, its typed settings, the depth kind) of a sample's online synthesis: the
    settings its ``provenance`` records, with ``synthesis``'s given over them (another method than
    the stored one starts from its own defaults); ValueError for a setting the method refuses."""
    stored = dict(provenance.get("settings", {}))
    depth_kind = stored.pop("depth_kind", "inverse_depth")
    if synthesis.get("method", stored.get("method")) != stored.get("method", "mfs"):
        stored = {}  # another method: its own defaults, not the stored method's settings
    settings = {**stored, **synthesis}
    method = online_method(settings.get("method", "mfs"))
    return method, build(method.settings, settings, "synthesis"), depth_kind


def online_method(name: str) -> Method:
    """The synthesis method ``name`` for online samples (`mfsgen.synthesis.methods.get_method`: a
    method of the user's own must be imported already); ValueError otherwise."""
    from mfsgen.synthesis.methods import get_method  # the synthesis core is only needed online

    try:
        return get_method(name, load=False)
    except ValueError as error:
        raise ValueError(f"online synthesis: {error}") from None


def _left_of_pair(arrays: Sequence[np.ndarray | None]) -> np.ndarray:
    """The first of a pair's per-view arrays: its left view's (a pair has that one only)."""
    first = arrays[0]
    assert first is not None
    return first


def _asked_members(reader: StereoDataset, fields: Sequence[str], online: bool) -> tuple[Member, ...]:
    """The standard members ``fields`` (e.g. ``mask.png`` -> item ``covered``) an item carries
    besides its views and disparity, each moved with its view (`MEMBERS`)."""
    refuse_one_name(fields, "members")
    asked = tuple(member(field) for field in fields)
    for m in asked:
        if m.optional or m.view is None or m.field in OFFLINE_FIELDS:
            raise ValueError(f"members: {m.field} is not a standard member an item can add (optional members come by themselves)")
        if online:
            raise ValueError(f"members: {m.field} belongs to the stored synthesis; online mode makes a new one")
        if m.field not in reader.fields:
            raise ValueError(f"members: {reader.root} has no {m.field}")
    return asked


# The folders whose samples `_note_padding` warned of, in this process (each DataLoader worker its own)
_PADDED: set[str] = set()


def _note_padding(shape: tuple[int, ...], crop: tuple[int, int] | None, root: str) -> None:
    """A warning, once per folder and process, when a sample (H, W) is smaller than the crop (h, w):
    the rest of each item is zero padding (``valid`` False), which a default crop of small images
    makes most of every batch."""
    if crop is None or root in _PADDED or (shape[0] >= crop[0] and shape[1] >= crop[1]):
        return
    _PADDED.add(root)
    padded = 1 - min(shape[0], crop[0]) * min(shape[1], crop[1]) / (crop[0] * crop[1])
    warnings.warn(
        f"{root}: a sample of {shape[1]}x{shape[0]} (W x H) is smaller than the crop {crop[1]}x{crop[0]}: "
        f"{100 * padded:.0f} % of its item is zero padding (valid False); crop smaller (AugmentSettings(crop=(h, w))) "
        "or run with a larger images.min_size",
        UserWarning,
        stacklevel=4,
    )


# What users pass to a dataset that DataLoader takes (`_reader` says where it goes)
_DATALOADER_ARGUMENTS = frozenset({"batch_size", "shuffle", "num_workers", "pin_memory", "drop_last", "sampler", "collate_fn"})


def _reader(data: Folders | StereoDataset, filters: Mapping[str, Any]) -> StereoDataset:
    if isinstance(data, StereoDataset):
        if filters:
            raise TypeError(f"filters {sorted(filters)} apply when opening a folder, not to a StereoDataset")
        return data
    filter_names = [n for n, p in inspect.signature(open_dataset).parameters.items() if p.kind is inspect.Parameter.KEYWORD_ONLY]
    unknown = next((name for name in filters if name not in filter_names), None)
    if unknown is not None:
        if unknown in {f.name for f in dataclasses.fields(AugmentSettings)}:
            hint = f" (a training transform's: augment=AugmentSettings({unknown}=...))"
        elif unknown in _DATALOADER_ARGUMENTS:
            hint = f" (a DataLoader's: torch.utils.data.DataLoader(dataset, {unknown}=...))"
        else:
            hint = did_you_mean(unknown, filter_names)
        raise TypeError(f"unknown argument {unknown!r}{hint}; the filters a folder is opened with: {', '.join(filter_names)}")
    return open_dataset(data, **filters)


def _grouped() -> bool:
    """Whether this process is in an initialised `torch.distributed` process group."""
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def _distributed(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """(rank, world size): the overrides, else the initialised process group's, else (0, 1)."""
    if rank is not None or world_size is not None:  # `or` would take a world_size of 0 for 1
        rank, world = 0 if rank is None else rank, 1 if world_size is None else world_size
    elif _grouped():
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
    else:
        rank, world = 0, 1
    if world < 1:
        raise ValueError(f"world_size must be at least 1, got {world}")
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} is outside a world of size {world}")
    return rank, world


class _Epoch:
    """`set_epoch` and `epoch` over one int64 in shared memory: a persistent DataLoader worker
    (``persistent_workers=True``) keeps the copy of the dataset it started with, and sees each new
    epoch through the shared value."""

    def _start_epochs(self) -> None:
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()

    @property
    def epoch(self) -> int:
        return int(self._epoch)

    def set_epoch(self, epoch: int) -> None:
        self._epoch.fill_(int(epoch))


class _Sharded(_Epoch):
    """An epoch cut into one part per distributed rank: `rank` and `world_size` override the
    process group's (`_distributed`)."""

    rank: int | None
    world_size: int | None
    # (rank, world size) of the group of the process that pickled this copy; None: none
    _pickled_group: tuple[int, int] | None = None
    _read = 0  # items of this copy's pass read so far, skipped ones too (`state_dict`)
    _resume: dict[str, int] | None = None  # a `load_state_dict` state the next pass starts from

    def _distributed(self) -> tuple[int, int]:
        if self.rank is None and self.world_size is None and self._pickled_group is not None and not _grouped():
            return self._pickled_group
        return _distributed(self.rank, self.world_size)

    def __getstate__(self) -> dict[str, Any]:
        # A DataLoader worker started by spawn or forkserver (the start method of the processes
        # torch.multiprocessing.spawn launches, so of their workers too) is a fresh process outside
        # the process group: it would read the whole epoch as rank 0 of 1, on every rank. The copy
        # sent there keeps the rank and world size of the process that pickles it, for use outside
        # any group only: a copy unpickled in a group (a deep copy, a group made again with another
        # world size) reads that group's share.
        state = self.__dict__.copy()
        if _grouped() and self.rank is None and self.world_size is None:
            state["_pickled_group"] = self._distributed()
        return state

    def state_dict(self) -> dict[str, int]:
        """Where this copy's pass stands, to resume mid-epoch: ``{"epoch", "read"}``, read being
        how many items of its part (this rank's and DataLoader worker's part of the epoch) it has
        read, skipped samples included. torchdata's ``StatefulDataLoader`` takes it in every
        worker (docs/loader.md, "Resuming mid-epoch")."""
        return {"epoch": self.epoch, "read": self._read}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Make the next pass start where `state_dict`'s `state` stood: after its ``read``
        items. That pass must be of the same epoch (call `set_epoch` first), with the same
        ranks, workers and data; a state that cannot be of it is refused when the pass starts."""
        self._resume = {"epoch": int(state["epoch"]), "read": int(state["read"])}

    def _first_unread(self, epoch: int, count: int) -> int:
        """Where this pass starts among its part's `count` items: 0, or the loaded state's ``read``."""
        resume, self._resume = self._resume, None
        if resume is None:
            return 0
        if resume["epoch"] != epoch:
            raise ValueError(
                f"the state to resume from is of epoch {resume['epoch']}, this pass of epoch {epoch}: "
                f"call set_epoch({resume['epoch']}) before resuming"
            )
        if not 0 <= resume["read"] <= count:
            raise ValueError(
                f"the state to resume from had read {resume['read']} samples, this pass has {count}: "
                "resume with the data, ranks and DataLoader workers it was saved with"
            )
        return resume["read"]


class MfsDataset(_Epoch, torch.utils.data.Dataset):
    """Map-style dataset of training samples.

    data: an output folder, several read as one (a list or a glob; opened with `filters`, see
    `mfsgen.loaders.reader.open_dataset`), or a `StereoDataset`. augment: the training transform
    (default: the paper's, 320×608 crops).
    seed: base of every per-sample rng. online: synthesise from the depth cache each epoch.
    synthesis: online only, settings overriding each sample's stored synthesis ``settings``.
    flip_probability: online only, chance of flipping the left image and depth together.

    Items (``item="dict"``): ``left``, ``right`` (3, h, w) float32; ``disparity`` (h, w) float32,
    pixels; ``valid`` (h, w) bool; ``key`` str; ``index`` int (input position); offline, from an
    output with those optional members, ``occluded`` (h, w) bool and ``disparity_right`` (h, w)
    float32 px, augmented with the left and the right view respectively; from an output made with
    ``depth.flip_consistency``, ``confidence`` (h, w) float32 in [0, 1], left view (online too,
    mirrored with the image). members: standard members to add as items, offline (``mask.png``
    gives ``covered`` (h, w) bool, right view). With ``item="tuple"``, torchvision's stereo
    convention: ``(left, right, disparity (1, h, w), valid)``.

    views: which of a sample's views (``synthesis.views``: baselines, 0 the source, 1 the right
    view) an item shows (`mfsgen.loaders.views`): a pair ``(I, J)`` with I < J, a list of pairs
    or ``"pair"`` (any pair of the sample's views) to draw one from with the item's rng, or
    ``"all"``. A pair's item is the one above with ``disparity`` its left view's in pixels,
    (b_J - b_I)·d_I, and ``baselines`` (2,) float32; ``"all"`` gives ``views`` (V, 3, h, w),
    ``disparities`` (V, h, w) (each view's at the unit baseline), ``valid`` (V, h, w),
    ``baselines`` (V,), ``key``, ``index``. The one crop, scale and shared jitter move every view;
    each view after the first takes the right view's augmentation. view_flip_probability: the
    chance of a stereo flip (the views mirrored and their order reversed, `mfsgen.loaders.views`).
    """

    def __init__(
        self,
        data: Folders | StereoDataset,
        *,
        augment: AugmentSettings | None = None,
        seed: int = 0,
        online: bool = False,
        synthesis: Mapping[str, Any] | None = None,
        flip_probability: float = 0.5,
        item: ItemMode = "dict",
        members: Sequence[str] = (),
        views: ViewChoice | None = None,
        view_flip_probability: float = 0.0,
        **filters: Any,
    ) -> None:
        self.reader = _reader(data, filters)
        self.maker = _SampleMaker(
            self.reader,
            augment or AugmentSettings(),
            seed,
            online,
            synthesis,
            flip_probability,
            item,
            members,
            views,
            view_flip_probability,
        )
        self._start_epochs()

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> dict[str, Any] | tuple:
        return self.maker(i, self.reader.read(i, self.maker.fields, self.maker.stored_only), self.epoch)


class MfsIterableDataset(_Sharded, torch.utils.data.IterableDataset):
    """Iterable dataset reading shard by shard, split over ranks and DataLoader workers.

    Each epoch orders the samples shard by shard (with `shuffle`, shards and the samples inside
    each shard in an order drawn from (seed, epoch)), cuts that sequence into `world_size`
    contiguous parts (sizes differing by at most one) and each rank's part into one contiguous
    piece per worker. Every sample is thus seen exactly once per epoch whatever the number of
    shards, ranks and workers, and each worker reads its tars sequentially.

    rank, world_size: override `torch.distributed` (for tests or custom launchers); by default
    they come from the initialised process group, else 0 and 1. drop_last: leave out the epoch's
    last ``len % world_size`` samples (other ones each shuffled epoch), so that every rank reads
    the same number and, with the same workers and batch size, makes the same number of batches
    (DDP steps in step; uneven shares give some ranks a batch more, whatever the DataLoader's
    drop_last). Other arguments as `MfsDataset`. ``len()`` is the number of samples this rank
    sees per epoch.
    """

    def __init__(
        self,
        data: Folders | StereoDataset,
        *,
        seed: int = 0,
        shuffle: bool = True,
        rank: int | None = None,
        world_size: int | None = None,
        drop_last: bool = False,
        **options: Any,
    ) -> None:
        items = MfsDataset(data, seed=seed, **options)  # the same items, read in another order
        self.reader, self.maker = items.reader, items.maker
        self.seed = items.maker.seed
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.rank = rank
        self.world_size = world_size
        self._start_epochs()

    def epoch_order(self) -> np.ndarray:
        """All positions of the epoch in reading order: shard by shard, shuffled if asked."""
        shards = self.reader.shard_positions()
        if not self.shuffle:
            return np.concatenate(shards) if shards else np.zeros(0, dtype=np.int64)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, 0, _ORDER_STREAM]))
        order = [rng.permutation(shards[k]) for k in rng.permutation(len(shards))]
        return np.concatenate(order) if order else np.zeros(0, dtype=np.int64)

    def rank_positions(self) -> np.ndarray:
        """The positions this rank reads this epoch, in order."""
        rank, world = self._distributed()
        order = self.epoch_order()
        if self.drop_last:
            order = order[: len(order) - len(order) % world]
        return np.array_split(order, world)[rank]

    def __len__(self) -> int:
        rank, world = self._distributed()
        return len(self.reader) // world + (not self.drop_last and rank < len(self.reader) % world)

    def __iter__(self) -> Iterator[dict[str, Any] | tuple]:
        positions = self.rank_positions()
        worker = torch.utils.data.get_worker_info()
        if worker is not None:
            positions = np.array_split(positions, worker.num_workers)[worker.id]
        epoch = self.epoch
        self._read = self._first_unread(epoch, len(positions))
        unread = positions[self._read :]
        for position, sample in self.reader.iter_positioned(unread, self.maker.fields, self.maker.stored_only):
            while int(positions[self._read]) != position:  # samples yield in order: these were skipped
                self._read += 1
            self._read += 1
            yield self.maker(position, sample, epoch)
        self._read = len(positions)


class MfsMixture(_Sharded, torch.utils.data.IterableDataset):
    """Several map-style datasets as one stream, each sample's source drawn by weight.

        mix = MfsMixture([(MfsDataset("out/mfs"), 0.8), (MfsDataset("out/kitti_raw"), 0.2)], seed=0)

    sources: (dataset, weight) pairs; datasets are `MfsDataset`s (or any map-style dataset with
    the same items) and weights are relative (normalised to sum 1). length: samples per epoch
    (default: the sum of the datasets' lengths).

    Each epoch, the source of every one of the `length` draws comes from an rng seeded by
    (seed, epoch); the k-th draw from a source takes the k-th entry of a permutation of that
    source (a fresh permutation each time a source is used up), so small sources repeat only
    after every sample was seen. The sequence is cut into one contiguous part per rank and each
    rank's part into one per DataLoader worker, like `MfsIterableDataset`, and is the same for any
    number of workers. Dict items gain ``source`` (the dataset's position in `sources`).
    `set_epoch` sets the epoch here and in every source (their augmentation draws use it).

    Every item has the same fields, so that batches collate: sources whose dict items differ (an
    output written with ``encode.optional_members`` gives ``occluded`` / ``disparity_right``,
    another does not) are refused, naming the difference, unless `fields` names the item keys to
    keep (each source must have them all; the others are dropped), e.g. the intersection the
    error message prints. All sources must also share one item mode (dict or tuple).
    """

    def __init__(
        self,
        sources: Sequence[tuple[torch.utils.data.Dataset, float]],
        *,
        seed: int = 0,
        length: int | None = None,
        rank: int | None = None,
        world_size: int | None = None,
        fields: Sequence[str] | None = None,
    ) -> None:
        if not sources:
            raise ValueError("a mixture needs at least one (dataset, weight) pair")
        for n, source in enumerate(sources):
            if not isinstance(source, tuple | list) or len(source) != 2:
                pair = "a (dataset, weight) pair, e.g. [(MfsDataset(...), 0.8)]"
                raise TypeError(f"source {n} is a {type(source).__name__}, not {pair}")
        datasets, weights = zip(*sources, strict=True)
        weights = np.asarray(weights, dtype=np.float64)
        if not np.isfinite(weights).all() or (weights < 0).any() or weights.sum() <= 0:
            raise ValueError(f"mixing weights must be >= 0 with a positive sum, got {weights.tolist()}")
        for n, (dataset, weight) in enumerate(zip(datasets, weights, strict=True)):
            if isinstance(dataset, torch.utils.data.IterableDataset):
                raise TypeError(f"source {n} is an iterable dataset; a mixture draws by position: use MfsDataset")
            if weight > 0 and len(dataset) == 0:
                raise ValueError(f"source {n} has weight {weight} but no samples")
        self.datasets = list(datasets)
        self.fields = _mixture_fields(self.datasets, fields)
        self.weights = weights / weights.sum()
        self.seed = _checked_seed(seed)
        if length is not None and (isinstance(length, bool) or int(length) != length or length < 0):
            raise ValueError(f"length must be a whole number of samples >= 0, got {length!r}")  # 2.5 was cut to 2
        self.length = sum(len(d) for d in self.datasets) if length is None else int(length)
        self.rank = rank
        self.world_size = world_size
        self._start_epochs()

    def set_epoch(self, epoch: int) -> None:
        super().set_epoch(epoch)
        for dataset in self.datasets:
            if hasattr(dataset, "set_epoch"):
                dataset.set_epoch(epoch)

    def draws(self) -> np.ndarray:
        """The epoch's (source, position in source) pairs, (length, 2) int64, in order."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, 0, _MIXTURE_STREAM]))
        chosen = rng.choice(len(self.datasets), size=self.length, p=self.weights)
        positions = np.zeros(self.length, dtype=np.int64)
        for n, dataset in enumerate(self.datasets):
            where = np.flatnonzero(chosen == n)
            if not len(where):
                continue
            size = len(dataset)
            passes = -(-len(where) // size)
            orders = [
                np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, n, p, _MIXTURE_STREAM])).permutation(size)
                for p in range(passes)
            ]
            positions[where] = np.concatenate(orders)[: len(where)]
        return np.stack([chosen.astype(np.int64), positions], axis=1)

    def __len__(self) -> int:
        rank, world = self._distributed()
        return self.length // world + (rank < self.length % world)

    def __iter__(self) -> Iterator[dict[str, Any] | tuple]:
        rank, world = self._distributed()
        draws = np.array_split(self.draws(), world)[rank]
        worker = torch.utils.data.get_worker_info()
        if worker is not None:
            draws = np.array_split(draws, worker.num_workers)[worker.id]
        self._read = self._first_unread(self.epoch, len(draws))
        for source, position in draws[self._read :]:
            self._read += 1
            item = self.datasets[source][int(position)]
            if isinstance(item, dict):
                kept = item if self.fields is None else {key: item[key] for key in self.fields}
                item = {**kept, "source": int(source)}
            yield item


class _Source(Protocol):
    """A mixture's source: a map-style dataset with a length."""

    def __len__(self) -> int: ...

    def __getitem__(self, position: int) -> Any: ...


def _item_keys(dataset: _Source) -> tuple[str, ...] | None:
    """The keys of a source's dict items (None for tuple items): an `MfsDataset` knows them,
    any other map-style dataset is asked for its first item."""
    maker = getattr(dataset, "maker", None)
    if isinstance(maker, _SampleMaker):
        return maker.item_keys if maker.item == "dict" else None
    item = dataset[0]
    return tuple(item) if isinstance(item, dict) else None


def _name(n: int, dataset: _Source) -> str:
    reader = getattr(dataset, "reader", None)
    return f"source {n} ({reader.root})" if isinstance(reader, StereoDataset) else f"source {n}"


def _mixture_fields(datasets: Sequence[_Source], fields: Sequence[str] | None) -> tuple[str, ...] | None:
    """The item keys a mixture keeps (None: every key, all sources having the same), or ValueError
    naming the sources whose items differ."""
    keys = [_item_keys(d) if len(d) else None for d in datasets]
    kinds = {k is None for k, d in zip(keys, datasets, strict=True) if len(d)}
    if len(kinds) > 1:
        raise ValueError("a mixture's sources must share one item mode: some give dicts, others tuples (item=)")
    present = [(n, k) for n, k in enumerate(keys) if k is not None]
    if not present:
        return None
    if fields is not None:
        refuse_one_name(fields, "fields")
        for n, have in present:
            missing = [f for f in fields if f not in have]
            if missing:
                raise ValueError(f"fields {list(fields)}: {_name(n, datasets[n])} has no {missing}; it has {sorted(have)}")
        return tuple(fields)
    common = set.intersection(*(set(have) for _, have in present))
    differing = [(n, sorted(set(have) - common)) for n, have in present if set(have) != common]
    if differing:
        shared = tuple(k for k in present[0][1] if k in common)
        listed = "; ".join(f"{_name(n, datasets[n])} also has {extra}" for n, extra in differing)
        raise ValueError(
            f"the mixture's sources give items with different fields ({listed}), so batches would not collate: "
            f"write every source with the same encode.optional_members, or pass fields={shared} to keep the fields all share"
        )
    return None
