"""Train a small stereo network on mfsgen shards, evaluate it as `mfsgen eval` does, export ONNX.

    python examples/train_stereo.py out/demo --tiny                 # well under a minute on a CPU
    python examples/train_stereo.py out/mfs --seconds 600 --out out/train_stereo
    python examples/train_stereo.py out/demo_views --tiny --views pair  # multi-baseline: a pair of views per item
    mfsgen eval --benchmark middlebury --root out/train_stereo/motorcycle --split all \\
        --model out/train_stereo/stereo.onnx                        # the same figures again

The network is a deliberately small member of the PSMNet family: a strided CNN gives features at
1/8 resolution, a correlation cost volume compares left features with right features shifted by
each disparity, a few convolutions aggregate it (2D, over the disparities as channels), and soft-argmin (the expectation over the
softmax of the matching scores) gives a sub-pixel disparity that is upsampled to full resolution.
Training uses `mfsgen.loaders.torch.MfsIterableDataset` (the paper's augmentation, ImageNet
normalisation) and PSMNet's smooth L1 loss on valid pixels, or with ``--loss confidence`` (an output
made with ``depth.flip_consistency: true``) ZeroStereo's confidence-weighted loss. Evaluation exports ONNX and runs the
code behind `mfsgen eval --model` on a benchmark (default: scikit-image's real Middlebury
Motorcycle pair, written as a Middlebury scene folder). Everything lands in --out: stereo.onnx,
<benchmark>_metrics.csv/.json and summary.json (loss curve, timings, metrics per checkpoint).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from mfsgen.common.atomic import atomic_write_bytes
from mfsgen.common.constants import IMAGENET_MEAN, IMAGENET_STD
from mfsgen.evaluation.benchmarks import SPLITS, BenchmarkError, get_benchmark
from mfsgen.evaluation.evaluate import evaluate, model_predictor, write_report
from mfsgen.evaluation.report import format_table
from mfsgen.evaluation.scenes import motorcycle
from mfsgen.evaluation.stereo_model import StereoModel
from mfsgen.loaders.augment import AugmentSettings
from mfsgen.loaders.torch import MfsIterableDataset
from mfsgen.loaders.views import parse_pair

STRIDE = 8  # the features' downsampling: disparities are searched at 1/8 resolution
# ZeroStereo's loss (Wang et al., ICCV 2025; github.com/Windsrain/ZeroStereo, util/loss.py): the
# photometric term's weight, its SSIM share and SSIM's window radius.
PHOTOMETRIC_WEIGHT, SSIM_SHARE, SSIM_RADIUS = 0.1, 0.85, 3


def conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.BatchNorm2d(cout), nn.LeakyReLU(0.1))


class TinyStereoNet(nn.Module):
    """left, right: (B, 3, H, W) ImageNet-normalised, H and W multiples of 8 -> (B, H, W) disparity, px."""

    def __init__(self, max_disparity: int = 192, width: int = 32) -> None:
        super().__init__()
        self.levels = max_disparity // STRIDE
        self.features = nn.Sequential(
            conv(3, width // 2, 2), conv(width // 2, width, 2), conv(width, width, 2), conv(width, width),
            nn.Conv2d(width, width, 3, 1, 1),
        )  # fmt: skip
        # 2D convolutions with the disparities as channels: a CPU runs them ~5x faster than 3D ones
        self.aggregate = nn.Sequential(
            nn.Conv2d(self.levels, 48, 3, 1, 1), nn.LeakyReLU(0.1), nn.Conv2d(48, 48, 3, 1, 1), nn.LeakyReLU(0.1),
            nn.Conv2d(48, self.levels, 3, 1, 1),
        )  # fmt: skip

    def cost_volume(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) features -> (B, D, h, w) correlation of left x with right x - d."""
        padded = F.pad(right, (self.levels - 1, 0))  # zeros where x - d leaves the image
        last = self.levels - 1
        # constant slice bounds (end -d counts from the right), so the ONNX graph takes any width
        shifted = [padded[..., last - d : (-d or None)] for d in range(self.levels)]
        return torch.stack([(left * s).mean(1) for s in shifted], 1)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        fl, fr = self.features(left), self.features(right)
        scores = self.aggregate(self.cost_volume(fl, fr))
        probability = F.softmax(scores, dim=1)
        levels = torch.arange(self.levels, dtype=left.dtype, device=left.device).view(1, -1, 1, 1)
        coarse = (probability * levels).sum(1, keepdim=True) * STRIDE  # soft-argmin, full-res pixels
        return F.interpolate(coarse, size=left.shape[-2:], mode="bilinear", align_corners=False)[:, 0]


def warp_right(image: torch.Tensor, disparity: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """The right-view ``image`` (N, C, H, W) seen from the left: each left pixel x samples x - d
    (``disparity`` (N, H, W), pixels); 0 beyond the image."""
    n, _, height, width = image.shape
    xs = torch.arange(width, dtype=image.dtype).view(1, 1, width) - disparity
    ys = torch.arange(height, dtype=image.dtype).view(1, height, 1).expand(n, height, width)
    grid = torch.stack([2 * xs / (width - 1) - 1, 2 * ys / (height - 1) - 1], -1)
    return F.grid_sample(image, grid, mode=mode, padding_mode="zeros", align_corners=True)


def photometric_error(left: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """(N, H, W): 0.85 SSIM distance (7x7 windows, reflected borders) + 0.15 L1, channel means."""
    pad = nn.ReflectionPad2d(SSIM_RADIUS)
    x, y = pad(left), pad(warped)
    pool = nn.AvgPool2d(2 * SSIM_RADIUS + 1, stride=1)
    mu_x, mu_y = pool(x), pool(y)
    sigma_x, sigma_y, sigma_xy = pool(x * x) - mu_x**2, pool(y * y) - mu_y**2, pool(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    ssim = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2) / ((mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2))
    distance = torch.clamp((1 - ssim) / 2, 0, 1)
    return (SSIM_SHARE * distance + (1 - SSIM_SHARE) * (left - warped).abs()).mean(1)


def confidence_loss(prediction: torch.Tensor, batch: dict) -> torch.Tensor:
    """ZeroStereo's loss: L1 weighted by the target's confidence on valid pixels, plus 0.1 x the
    photometric error weighted by 1 - confidence on pixels the right view really shows (not
    occluded: occ.png when the output has it; not filled: mask.png warped to the left view)."""
    valid, confidence, target = batch["valid"], batch["confidence"], batch["disparity"]
    disparity_term = ((prediction - target).abs() * confidence)[valid].mean()
    left, right = (denormalise(batch[k]) for k in ("left", "right"))
    photometric = photometric_error(left, warp_right(right, prediction)) * (1 - confidence)
    real = warp_right(batch["covered"][:, None].float(), target, mode="nearest")[:, 0] > 0.5
    shown = valid & real & (~batch["occluded"] if "occluded" in batch else True)
    photometric_term = photometric[shown].mean() if shown.any() else prediction.sum() * 0
    return disparity_term + PHOTOMETRIC_WEIGHT * photometric_term


def plain_loss(prediction: torch.Tensor, batch: dict) -> torch.Tensor:
    """PSMNet's smooth L1 on the valid pixels."""
    valid = batch["valid"]
    return F.smooth_l1_loss(prediction[valid], batch["disparity"][valid])


LOSSES = {"plain": plain_loss, "confidence": confidence_loss}


def denormalise(image: torch.Tensor) -> torch.Tensor:
    """A loader image (N, 3, H, W), ImageNet-normalised -> RGB in [0, 1]."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=image.dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=image.dtype).view(1, 3, 1, 1)
    return image * std + mean


def export_onnx(model: nn.Module, path: Path) -> Path:
    """The network as ONNX with free batch, height and width: what `mfsgen eval --model` takes."""
    model.eval()
    example = torch.zeros(1, 3, 64, 128)
    axes = {0: "n", 2: "h", 3: "w"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            model, (example, example), str(path), input_names=["left", "right"], output_names=["disparity"],
            dynamic_axes={"left": axes, "right": axes, "disparity": {0: "n", 1: "h", 2: "w"}},
            opset_version=17, dynamo=False,
        )  # fmt: skip
    return path


def evaluate_onnx(path: Path, benchmark: str, root: Path, split: str, out: Path) -> dict:
    """`mfsgen eval --benchmark BENCHMARK --root ROOT --split SPLIT --model PATH --out OUT`."""
    bench = get_benchmark(benchmark)
    model = StereoModel(path, threads=torch.get_num_threads())
    result = evaluate(bench, root, model_predictor(model, bench), split=split, source=str(path))
    write_report(result, out)
    return result


def parse_arguments() -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("data", type=Path, help="an mfsgen output folder (index.parquet + shards)")
    parser.add_argument("--out", type=Path, default=Path("out/train_stereo"))
    parser.add_argument("--tiny", action="store_true", help="a smoke run: 40 steps, batches of 2 64x96 crops")
    parser.add_argument("--steps", type=int, default=None, help="stop after this many steps (0: no training)")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this much training time")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--crop", type=int, nargs=2, default=None, metavar=("H", "W"), help="multiples of 8")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--max-disparity", type=int, default=192)
    parser.add_argument("--eval-every", type=float, default=None, help="also evaluate every N training seconds")
    parser.add_argument("--eval-every-steps", type=int, default=None, help="also evaluate every N steps")
    parser.add_argument("--benchmark", default=None, help="benchmark of --eval-root (default: middlebury)")
    parser.add_argument("--eval-root", type=Path, default=None, help="benchmark folder; default: the Motorcycle pair")
    parser.add_argument("--split", default=None, help="val or all (default: all for Motorcycle, else val)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--loss",
        choices=tuple(LOSSES),
        default="plain",
        help="plain: PSMNet's smooth L1 on valid pixels; confidence: ZeroStereo's confidence-weighted L1 + "
        "0.1 (1 - conf) photometric loss (needs an output made with depth.flip_consistency: true)",
    )
    parser.add_argument(
        "--views",
        default=None,
        help="train on pairs of a many-view output's views (synthesis.views): 'pair' draws a pair of them per item "
        "(multi-baseline training), I,J trains on that pair; each flipped half the time (docs/loader.md, 'Many views')",
    )
    args = parser.parse_args()
    check_arguments(parser, args)
    return parser, args


def check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse what would fail or be ignored, before any data is read: the evaluation runs after
    training, so a misspelt --split or a missing --eval-root stopped a run only after its hours."""
    # `args.batch_size or default` made --batch-size 0 the default silently; the features are 1/8 size
    if args.batch_size is not None and args.batch_size < 1:
        parser.error(f"--batch-size must be at least 1, got {args.batch_size}")
    if args.crop is not None and any(side < STRIDE or side % STRIDE for side in args.crop):
        parser.error(f"--crop H W must be multiples of {STRIDE} (the features' stride), got {args.crop[0]} {args.crop[1]}")
    for name, value, least in (("steps", args.steps, 0), ("eval-every-steps", args.eval_every_steps, 1),
                               ("threads", args.threads, 1), ("max-disparity", args.max_disparity, STRIDE)):  # fmt: skip
        if value is not None and value < least:
            parser.error(f"--{name} must be at least {least}, got {value}")
    for name, value in (("seconds", args.seconds), ("eval-every", args.eval_every), ("lr", args.lr)):
        if value is not None and not 0 < value < float("inf"):
            parser.error(f"--{name} must be a positive number, got {value}")
    if args.split is not None and args.split not in SPLITS:
        parser.error(f"--split must be one of {', '.join(SPLITS)}, got {args.split!r}")
    if args.eval_root is None:  # the Motorcycle pair, a middlebury scene of no val split
        if args.benchmark is not None or args.split == "val":
            parser.error(f"--{'benchmark' if args.benchmark else 'split val'} applies to --eval-root: without it the "
                         "Motorcycle pair is evaluated (split all)")  # fmt: skip
    else:
        args.benchmark = args.benchmark or "middlebury"
        try:  # every file the evaluation reads is there
            get_benchmark(args.benchmark).images(args.eval_root, args.split or "val")
        except (KeyError, BenchmarkError) as error:
            parser.error(f"--eval-root {args.eval_root}: {error.args[0]}")
    data, out = args.data.resolve(), args.out.resolve()
    if out == data or data in out.parents:  # its summary.json replaced the run's: `mfsgen verify` then fails
        parser.error(f"--out {args.out} is the data folder {args.data} or inside it: choose a folder outside it")


@dataclass
class Run:
    """A training run: its arguments, network and evaluation split, and what it did so far (the
    loss curve, the evaluations, the steps and the training seconds)."""

    args: argparse.Namespace
    model: TinyStereoNet
    split: str
    history: list[dict] = field(default_factory=list)
    checkpoints: list[dict] = field(default_factory=list)
    step: int = 0
    trained: float = 0.0

    def checkpoint(self) -> dict:
        """Export the network as it is now and evaluate it (the result is also in --out)."""
        path = export_onnx(self.model, self.args.out / "stereo.onnx")
        result = evaluate_onnx(path, self.args.benchmark, self.args.eval_root, self.split, self.args.out)
        self.checkpoints.append({"step": self.step, "train_seconds": self.trained, "mean": result["mean"]})
        main_metric = f"bad{result['main_threshold']:g}_all"
        print(f"eval at step {self.step} ({self.trained:.0f} s): EPE {result['mean']['epe_all']:.2f} px, "
              f"{main_metric} {result['mean'][main_metric]:.2f} %", flush=True)  # fmt: skip
        self.model.train()
        return result


def train_step(model: nn.Module, optimiser: torch.optim.Optimizer, batch: dict, loss_name: str) -> float:
    """One optimiser step of the loss ``loss_name`` (a key of LOSSES) on the batch; returns the loss."""
    model.train()
    prediction = model(batch["left"], batch["right"])
    loss = LOSSES[loss_name](prediction, batch)
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
    return loss.item()


def train(run: Run, dataset: MfsIterableDataset, loader: DataLoader, optimiser: torch.optim.Optimizer, steps: int) -> None:
    """Train for ``steps`` steps or --seconds of training, evaluating every --eval-every seconds or
    --eval-every-steps steps (evaluation time is not training time)."""
    args = run.args
    start, epoch, next_eval = time.perf_counter(), 0, args.eval_every
    while run.step < steps and (args.seconds is None or run.trained < args.seconds):
        dataset.set_epoch(epoch)
        steps_before = run.step
        for batch in loader:
            if run.step >= steps or (args.seconds is not None and run.trained >= args.seconds):
                break
            if not batch["valid"].any():  # e.g. every disparity of the crops above --max-disparity
                continue
            loss = train_step(run.model, optimiser, batch, args.loss)
            run.step += 1
            run.trained = time.perf_counter() - start
            run.history.append({"step": run.step, "seconds": run.trained, "loss": loss})
            if run.step % 10 == 0 or run.step == 1:
                print(f"step {run.step:5d}  loss {loss:8.3f}  ({run.trained:6.1f} s)", flush=True)
            due_by_steps = args.eval_every_steps and run.step % args.eval_every_steps == 0
            if due_by_steps or (next_eval is not None and run.trained >= next_eval):
                paused = time.perf_counter()
                run.checkpoint()
                start += time.perf_counter() - paused  # evaluation is not training time
                if next_eval is not None:
                    next_eval += args.eval_every
        if run.step == steps_before:
            raise SystemExit(f"{args.data}: no batch of an epoch has a valid pixel (disparities above {args.max_disparity}?)")
        epoch += 1


def main() -> None:
    parser, args = parse_arguments()
    if args.threads:
        torch.set_num_threads(args.threads)
    steps = args.steps if args.steps is not None else (40 if args.tiny else 2000)
    batch_size = args.batch_size or (2 if args.tiny else 4)
    crop = tuple(args.crop or ((64, 96) if args.tiny else (256, 512)))
    if args.eval_root is None:
        args.eval_root, args.benchmark = motorcycle(args.out / "motorcycle"), "middlebury"
    split = args.split or ("all" if args.eval_root == args.out / "motorcycle" else "val")
    args.out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(args.seed)
    model = TinyStereoNet(args.max_disparity)
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    augment = AugmentSettings(crop=crop, max_disparity=float(args.max_disparity))
    members = ("mask.png",) if args.loss == "confidence" else ()
    if args.views is not None and members:
        parser.error("--views trains on the views alone: use it with --loss plain")
    try:  # the loader's words say what is wrong with --views or the folder: a usage error, not a traceback
        views = None if args.views is None else "pair" if args.views == "pair" else parse_pair(args.views)
        flip = 0.0 if views is None else 0.5
        dataset = MfsIterableDataset(
            args.data, augment=augment, seed=args.seed, members=members, views=views, view_flip_probability=flip
        )
    except ValueError as error:
        parser.error(str(error))
    if len(dataset) == 0 and steps > 0:
        parser.error(f"{args.data} has no successful samples to train on")
    if args.loss == "confidence" and "conf.png" not in dataset.reader.fields:
        parser.error(f"--loss confidence: {args.data} has no conf.png (run it with depth.flip_consistency: true)")
    loader = DataLoader(dataset, batch_size=batch_size, num_workers=1, drop_last=len(dataset) >= batch_size)
    run = Run(args, model, split)
    train(run, dataset, loader, optimiser, steps)

    if not run.checkpoints or run.checkpoints[-1]["step"] != run.step:
        run.checkpoint()
    print(format_table(json.loads((args.out / f"{args.benchmark}_metrics.json").read_text())))
    summary = {"data": str(args.data), "steps": run.step, "train_seconds": run.trained, "batch_size": batch_size,
               "crop": list(crop), "views": args.views, "loss": run.history, "checkpoints": run.checkpoints,
               "onnx": str(args.out / "stereo.onnx")}  # fmt: skip
    atomic_write_bytes(args.out / "summary.json", json.dumps(summary, indent=2).encode())
    print(f"wrote {args.out / 'stereo.onnx'}, {args.out}/{args.benchmark}_metrics.csv/.json, {args.out / 'summary.json'}")


if __name__ == "__main__":
    main()
