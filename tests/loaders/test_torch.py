"""Torch datasets: shapes, epoch splits over workers and ranks, determinism, online mode, training."""

from __future__ import annotations

import copy
import pickle
from collections import Counter

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from mfsgen.common.settings import SettingsError
from mfsgen.loaders.augment import AugmentSettings
from mfsgen.loaders.reader import open_dataset
from mfsgen.loaders.torch import MfsDataset, MfsIterableDataset, MfsMixture
from tests.helpers.shards import build_output

CROP = AugmentSettings(crop=(32, 64))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_output(tmp_path_factory.mktemp("out"), n=11, samples_per_shard=3, failed=(7,))


def test_items_have_the_documented_shapes_and_dtypes(built) -> None:
    ds = MfsDataset(built.root, augment=CROP)
    assert len(ds) == 10
    item = ds[0]
    assert item["left"].shape == item["right"].shape == (3, 32, 64)
    assert item["left"].dtype == item["right"].dtype == item["disparity"].dtype == torch.float32
    assert item["disparity"].shape == item["valid"].shape == (32, 64) and item["valid"].dtype == torch.bool
    assert item["key"] == "000000000" and item["index"] == 0
    batch = next(iter(DataLoader(ds, batch_size=4)))
    assert batch["left"].shape == (4, 3, 32, 64) and batch["key"][3] == "000000003"
    assert bool(batch["valid"].any())


def test_max_disparity_masks_or_clamps(built) -> None:
    masked = MfsDataset(built.root, augment=AugmentSettings(crop=None, max_disparity=6.0))[1]
    disparity = torch.from_numpy(open_dataset(built.root)[1]["disparity"])
    assert bool((disparity > 6).any()), "the fixture should have disparities above 6 px"
    assert torch.equal(masked["valid"], (disparity > 0) & (disparity <= 6))
    clamp = AugmentSettings(crop=None, max_disparity=6.0, disparity_limit="clamp")
    clamped = MfsDataset(built.root, augment=clamp)[1]
    assert float(clamped["disparity"].max()) == 6.0 and torch.equal(clamped["valid"], disparity > 0)


def test_same_seed_same_batches_and_epochs_differ(built) -> None:
    def batches(seed: int, epoch: int) -> list[torch.Tensor]:
        ds = MfsDataset(built.root, augment=CROP, seed=seed)
        ds.set_epoch(epoch)
        loader = DataLoader(ds, batch_size=3, shuffle=True, generator=torch.Generator().manual_seed(seed))
        return [b["right"] for b in loader]

    first, again = batches(1, 0), batches(1, 0)
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
    assert not torch.equal(first[0], batches(1, 1)[0])
    assert not torch.equal(first[0], batches(2, 0)[0])


def test_two_workers_and_two_ranks_see_every_sample_once(built) -> None:
    keys = Counter()
    for rank in range(2):
        ds = MfsIterableDataset(built.root, augment=CROP, seed=3, rank=rank, world_size=2)
        ds.set_epoch(5)
        rank_keys = [k for batch in DataLoader(ds, batch_size=2, num_workers=2) for k in batch["key"]]
        assert len(rank_keys) == len(ds) == 5
        keys.update(rank_keys)
    assert keys == Counter(open_dataset(built.root).index["key"].to_pylist())


def test_drop_last_keeps_ranks_in_step(built) -> None:
    """10 samples over 3 ranks: shares 4, 3, 3 make 2, 1, 1 batches of 2 even with the DataLoader's
    drop_last (DDP would wait for ranks 1 and 2); the dataset's drop_last reads 3 on each."""

    def batches(workers: int, **options) -> list[list[str]]:
        keys = []
        for rank in range(3):
            ds = MfsIterableDataset(built.root, augment=CROP, seed=3, rank=rank, world_size=3, **options)
            ds.set_epoch(1)
            loader = DataLoader(ds, batch_size=2, num_workers=workers, drop_last=True)
            keys.append([batch["key"] for batch in loader])
        return keys

    assert [len(rank) for rank in batches(0)] == [2, 1, 1]
    for workers in (0, 2):  # with 2 workers, 2 and 1 samples each: one batch per rank too
        assert [len(rank) for rank in batches(workers, drop_last=True)] == [1, 1, 1]
    even = [MfsIterableDataset(built.root, seed=3, rank=r, world_size=3, drop_last=True) for r in range(3)]
    seen = [ds.reader.key(int(p)) for ds in even for p in ds.rank_positions()]
    assert [len(ds) for ds in even] == [3, 3, 3] and len(set(seen)) == 9


def test_spawned_workers_keep_the_rank_of_the_process_group(built, monkeypatch) -> None:
    """Rank 1 of 2 of a process group, faked: spawned DataLoader workers (those of every process
    torch.multiprocessing.spawn launches) are outside the group, and read this rank's share only."""
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.distributed, "get_rank", lambda: 1)
    monkeypatch.setattr(torch.distributed, "get_world_size", lambda: 2)
    ds = MfsIterableDataset(built.root, augment=CROP, seed=3)
    share = sorted(ds.reader.key(int(p)) for p in ds.rank_positions())
    assert len(share) == len(ds) == 5
    loader = DataLoader(ds, batch_size=None, num_workers=1, multiprocessing_context="spawn")
    assert sorted(item["key"] for item in loader) == share
    mixture = pickle.loads(pickle.dumps(MfsMixture([(MfsDataset(built.root, augment=CROP), 1.0)])))
    monkeypatch.undo()  # the copy keeps rank 1 of 2 outside the group too
    assert mixture._distributed() == (1, 2) and ds._distributed() == (0, 1)


def test_a_copy_in_another_process_group_follows_that_group(built, monkeypatch) -> None:
    """The rank a copy keeps is for a process outside any group (a spawned worker): one unpickled
    where a group is initialised (a checkpointed or deep-copied dataset, a group made again with
    another world size) reads that group's share, as the dataset it was copied from would."""
    group = {"rank": 1, "world": 2}
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.distributed, "get_rank", lambda: group["rank"])
    monkeypatch.setattr(torch.distributed, "get_world_size", lambda: group["world"])
    ds = MfsIterableDataset(built.root, augment=CROP, seed=3)
    copies = [copy.deepcopy(ds), pickle.loads(pickle.dumps(MfsMixture([(MfsDataset(built.root, augment=CROP), 1.0)])))]
    group.update(rank=0, world=4)
    assert [d._distributed() for d in (ds, *copies)] == [(0, 4)] * 3
    assert len(copies[0]) == len(ds) == 3


@pytest.mark.parametrize("kind", [MfsDataset, MfsIterableDataset])
def test_persistent_workers_see_each_epoch(built, kind) -> None:
    def epochs(**options) -> list[list[float]]:
        ds = kind(built.root, augment=CROP, seed=2)
        loader = DataLoader(ds, batch_size=4, num_workers=2, **options)
        sums = []
        for epoch in range(3):
            ds.set_epoch(epoch)
            sums.append(sorted(float(s) for batch in loader for s in batch["right"].sum((1, 2, 3))))
        return sums

    fresh = epochs()
    assert fresh[0] != fresh[1] != fresh[2]
    assert epochs(persistent_workers=True) == fresh


def _rank_one_of_two(data, **options) -> MfsIterableDataset:
    ds = MfsIterableDataset(data, augment=CROP, seed=3, rank=1, world_size=2, **options)
    ds.set_epoch(4)
    return ds


def _mixture_rank_one_of_two(data) -> MfsMixture:
    mixture = MfsMixture([(MfsDataset(data, augment=CROP), 0.7), (MfsDataset(data, augment=CROP), 0.3)], rank=1, world_size=2)
    mixture.set_epoch(4)
    return mixture


@pytest.mark.parametrize("make", [_rank_one_of_two, _mixture_rank_one_of_two])
def test_a_pass_resumed_from_its_state_reads_the_rest_of_the_epoch(built, make) -> None:
    """state_dict after 3 items, loaded into a new dataset: its pass gives what the uninterrupted
    pass gives after them (the same tensors), then the next pass is a whole epoch again."""
    whole = list(make(built.root))
    cut = make(built.root)
    items = iter(cut)
    head = [next(items) for _ in range(3)]
    resumed = make(built.root)
    resumed.load_state_dict(cut.state_dict())
    assert cut.state_dict() == {"epoch": 4, "read": 3}
    rest = list(resumed)
    assert [item["key"] for item in head + rest] == [item["key"] for item in whole]
    assert all(torch.equal(a["right"], b["right"]) for a, b in zip(head + rest, whole, strict=True))
    assert [item["key"] for item in resumed] == [item["key"] for item in whole]


def test_a_resume_counts_skipped_samples_and_refuses_another_epoch_or_share(tmp_path) -> None:
    built = build_output(tmp_path, n=6, samples_per_shard=3)
    keys = [item["key"] for item in MfsIterableDataset(built.root, augment=CROP, shuffle=False)]
    offset = int(open_dataset(built.root).index["left_offset"][1].as_py())
    with open(built.root / "shards/000000.tar", "r+b") as tar:  # sample 1 no longer checks out
        tar.seek(offset + 50)
        tar.write(b"\xff\xff")
    cut = MfsIterableDataset(built.root, augment=CROP, shuffle=False, on_error="skip")
    items = iter(cut)
    assert [next(items)["key"] for _ in range(2)] == [keys[0], keys[2]]
    assert cut.state_dict()["read"] == 3  # the skipped sample is read too: not tried again
    resumed = MfsIterableDataset(built.root, augment=CROP, shuffle=False, on_error="skip")
    resumed.load_state_dict(cut.state_dict())
    assert [item["key"] for item in resumed] == keys[3:] and resumed.reader.skipped == 0
    for state, refusal in (
        ({"epoch": 3, "read": 1}, r"epoch 3, this pass of epoch 4: call set_epoch\(3\)"),
        ({"epoch": 4, "read": 9}, "had read 9 samples, this pass has 3: resume with the data"),
    ):
        stale = _rank_one_of_two(built.root)
        stale.load_state_dict(state)
        with pytest.raises(ValueError, match=refusal):
            next(iter(stale))


@pytest.mark.filterwarnings("ignore:'set_vital' is deprecated")  # torchdata 0.11 under torch 2.13
@pytest.mark.parametrize("workers", [0, 2])
def test_torchdata_stateful_dataloader_resumes_mid_epoch(built, workers) -> None:
    """torchdata's StatefulDataLoader takes each worker's state: batches after a resume are the
    uninterrupted epoch's."""
    from torchdata.stateful_dataloader import StatefulDataLoader

    def loader() -> StatefulDataLoader:
        return StatefulDataLoader(_rank_one_of_two(built.root), batch_size=2, num_workers=workers)

    whole = [batch["key"] for batch in loader()]
    cut = loader()
    batches = iter(cut)
    head = [next(batches)["key"] for _ in range(2)]
    resumed = loader()
    resumed.load_state_dict(cut.state_dict())
    assert head + [batch["key"] for batch in resumed] == whole and len(whole) == 3


def test_iterable_items_do_not_depend_on_workers_or_order(built) -> None:
    mapped = MfsDataset(built.root, augment=CROP, seed=4)
    mapped.set_epoch(2)
    iterable = MfsIterableDataset(built.root, augment=CROP, seed=4, world_size=3, rank=1)
    iterable.set_epoch(2)
    order = [item["index"] for item in iterable]
    assert order != sorted(order) or len(order) < 3  # shuffled shards and samples
    for item in DataLoader(iterable, batch_size=None, num_workers=2):
        expected = mapped[open_dataset(built.root).index["index"].to_pylist().index(item["index"])]
        assert torch.equal(item["right"], expected["right"])
        assert torch.equal(item["disparity"], expected["disparity"])


def test_epoch_order_is_a_seeded_permutation(built) -> None:
    ds = MfsIterableDataset(built.root, seed=9)
    first = ds.epoch_order()
    assert sorted(first) == list(range(10))
    np.testing.assert_array_equal(first, MfsIterableDataset(built.root, seed=9).epoch_order())
    ds.set_epoch(1)
    assert not np.array_equal(first, ds.epoch_order())
    ordered = MfsIterableDataset(built.root, shuffle=False).epoch_order()
    np.testing.assert_array_equal(ordered, np.arange(10))
    with pytest.raises(ValueError, match="rank 2 is outside a world of size 2"):
        len(MfsIterableDataset(built.root, rank=2, world_size=2))
    with pytest.raises(TypeError, match="filters"):
        MfsDataset(open_dataset(built.root), dataset="coco")


def test_online_mode_draws_a_fresh_sample_each_epoch(built, tmp_path) -> None:
    ds = MfsDataset(built.root, online=True, augment=AugmentSettings(crop=None, normalise=False))
    first = ds[2]
    assert first["left"].shape == (3, 64, 96) and first["disparity"].shape == (64, 96)
    assert torch.equal(first["disparity"], ds[2]["disparity"])
    ds.set_epoch(1)
    second = ds[2]
    assert not torch.equal(first["disparity"], second["disparity"])
    for item in (first, second):
        assert 4.0 - 1e-3 <= float(item["disparity"].max()) <= 12.0 + 1e-3  # the run's stored range
    overridden = MfsDataset(built.root, online=True, synthesis={"max_disparity": [20.0, 24.0]})[2]
    assert 20.0 - 1e-3 <= float(overridden["disparity"][overridden["valid"]].max()) <= 24.0 + 1e-3
    # another method than the stored one starts from its own defaults (the mfs settings were merged
    # into affine's: a SettingsError on the first item)
    plain = AugmentSettings(crop=None, normalise=False)
    other = MfsDataset(built.root, online=True, synthesis={"method": "affine"}, augment=plain)[2]
    assert other["left"].shape[1:] == other["right"].shape[1:] == other["disparity"].shape
    assert float(other["disparity"][other["valid"]].min()) > 0
    without = build_output(tmp_path, n=2, depth_cache=False)
    with pytest.raises(ValueError, match="depth cache"):
        MfsDataset(without.root, online=True)


def test_online_settings_a_method_refuses_fail_when_the_dataset_is_made(built) -> None:
    # not at the first item, minutes into a training job
    with pytest.raises(SettingsError, match="rul"):
        MfsDataset(built.root, online=True, synthesis={"rul": "paper"})
    with pytest.raises(SettingsError, match="max_disparity"):
        MfsDataset(built.root, online=True, synthesis={"max_disparity": [24.0, 20.0]})
    with pytest.raises(ValueError, match="online synthesis: .*no_such_method"):
        MfsDataset(built.root, online=True, synthesis={"method": "no_such_method"})


class TinyStereo(nn.Module):
    """Shared features, a correlation cost volume over `max_disparity` px and a soft argmin."""

    def __init__(self, max_disparity: int = 16) -> None:
        super().__init__()
        self.max_disparity = max_disparity
        self.features = nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 16, 3, padding=1))

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        fl, fr = self.features(left), self.features(right)
        costs = [(fl * fr).mean(1)] + [F.pad((fl[..., d:] * fr[..., :-d]).mean(1), (d, 0)) for d in range(1, self.max_disparity)]
        probability = torch.softmax(torch.stack(costs, 1) * 10, dim=1)
        return (probability * torch.arange(self.max_disparity, dtype=left.dtype)[:, None, None]).sum(1)


def test_training_smoke_loss_goes_down(built) -> None:
    torch.manual_seed(0)
    ds = MfsDataset(built.root, augment=AugmentSettings(crop=(32, 64), max_disparity=15.0), seed=0)
    batches = list(DataLoader(ds, batch_size=5, shuffle=True, generator=torch.Generator().manual_seed(0)))
    model = TinyStereo()
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for step in range(24):
        batch = batches[step % len(batches)]
        prediction = model(batch["left"], batch["right"])
        loss = F.smooth_l1_loss(prediction[batch["valid"]], batch["disparity"][batch["valid"]])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert np.mean(losses[-4:]) < 0.7 * np.mean(losses[:4])


@pytest.mark.parametrize(
    ("given", "says"),
    [
        ({"crop": (32, 64)}, "unknown argument 'crop' (a training transform's: augment=AugmentSettings(crop=...))"),
        ({"max_hole_frac": 0.3}, "unknown argument 'max_hole_frac'; did you mean `max_hole_fraction`?"),
        (
            {"num_workers": 2},
            "unknown argument 'num_workers' (a DataLoader's: torch.utils.data.DataLoader(dataset, num_workers=...))",
        ),
    ],
)
def test_an_unknown_argument_says_where_it_belongs(built, given, says) -> None:
    """It was `open_dataset() got an unexpected keyword argument`, a function the user never called."""
    for cls in (MfsDataset, MfsIterableDataset):
        with pytest.raises(TypeError) as raised:
            cls(built.root, **given)
        assert str(raised.value).startswith(says) and "the filters a folder is opened with: status, max_hole_fraction" in str(
            raised.value
        )


def test_samples_smaller_than_the_crop_are_warned_of_once(built) -> None:
    """The padding was documented, but a default crop of 320 px images made 61 % of every batch
    padding without a word."""
    from mfsgen.loaders import torch as torch_module

    torch_module._PADDED.discard(str(built.root))
    height, width = built.samples[0]["left"].shape[:2]
    ds = MfsDataset(built.root, augment=AugmentSettings(crop=(height + 8, width)))
    with pytest.warns(UserWarning, match=rf"smaller than the crop {width}x{height + 8}: \d+ % of its item is zero padding"):
        ds[0]
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds[1]  # once per folder
        MfsDataset(built.root, augment=CROP)[0]  # a crop the samples hold


def test_members_given_as_one_name_are_refused_naming_the_tuple(built) -> None:
    """`members="mask.png"` was read letter by letter: "unknown member field 'm'"."""
    with pytest.raises(TypeError, match=r"members: 'mask.png' is one field name; pass a tuple of them: members=\('mask.png',\)"):
        MfsDataset(built.root, members="mask.png")


@pytest.mark.parametrize("seed", [None, -1, 1.5, True])
def test_a_seed_that_cannot_start_the_rngs_is_refused_when_the_dataset_is_made(built, seed) -> None:
    """None and -1 were taken, then failed at the first item ("object of type 'NoneType' has no len()")."""
    for make in (
        lambda: MfsDataset(built.root, seed=seed),
        lambda: MfsIterableDataset(built.root, seed=seed),
        lambda: MfsMixture([(MfsDataset(built.root), 1.0)], seed=seed),
    ):
        with pytest.raises(ValueError, match=rf"seed must be an integer >= 0 \(.*\), got {seed!r}"):
            make()


def test_synthesis_settings_offline_are_refused(built) -> None:
    """They were taken and changed nothing: offline items are the stored samples."""
    with pytest.raises(ValueError, match=r"synthesis=\{'fill': 'black'\} sets online mode's synthesis, but online is False"):
        MfsDataset(built.root, synthesis={"fill": "black"})
    with pytest.raises(ValueError, match="pass online=True"):
        MfsIterableDataset(built.root, synthesis={"fill": "black"})
    assert len(MfsDataset(built.root, synthesis={})) == len(MfsDataset(built.root))


def test_augment_given_as_a_dict_is_refused_naming_augment_settings(built) -> None:
    """It failed at the first item with "'dict' object has no attribute 'crop'"."""
    with pytest.raises(TypeError, match=r"augment must be an AugmentSettings, got a dict: augment=AugmentSettings\(crop="):
        MfsDataset(built.root, augment={"crop": (32, 64)})


def test_mixture_fields_given_as_one_name_are_refused(built) -> None:
    """`fields="left"` was read letter by letter: "source 0 has no ['l', 'e', 'f', 't']"."""
    with pytest.raises(TypeError, match=r"fields: 'left' is one field name; pass a tuple of them: fields=\('left',\)"):
        MfsMixture([(MfsDataset(built.root), 1.0)], fields="left")


@pytest.mark.parametrize("length", [2.5, -1, True, "3"])
def test_a_mixture_length_that_is_no_whole_count_is_refused(built, length) -> None:
    with pytest.raises(ValueError, match="length must be a whole number of samples >= 0"):
        MfsMixture([(MfsDataset(built.root), 1.0)], length=length)  # 2.5 was cut to 2
    assert len(MfsMixture([(MfsDataset(built.root), 1.0)], length=np.int64(3))) == 3
