"""The training loop (docs/training.md, "The loop"): the authors' AdamW and step schedule, loss groups
of `batch_size` images (quirk Q8), the clipping rule the config names (quirk Q1), validation with
the paper's metrics, and checkpoints the predictor loads unchanged.

Everything a run writes lands in its folder, atomically: last.pth (resumable), best.pth (the
weights of the best validation on `select`), config.yaml, metrics.csv (each epoch) and
curves.png (when the run ends or is interrupted). The data
order of epoch e is a permutation seeded by (seed, e), so a resumed run continues exactly where the
interrupted one stopped: on the CPU it reaches the same weights bit for bit.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import torch
from matplotlib.figure import Figure

from ..checkpoint import is_synthetic, load_network, synthetic_network
from ..dataset.layout import annotation_path
from ..evaluation.scoring import COLUMNS
from ..io.files import atomic_path, csv_text, save_figure
from ..network.model import ThreeDOINet
from .cache import HEAD_PREFIXES, EmbeddingSet, TensorCache, TokenSet, cache_embeddings, cache_tokens
from .config import FIXED_LOSS_SCALE, LOWER_IS_BETTER, TrainConfig, write_config
from .losses import HEAD_TERMS, TERMS, LossWeights, loss_terms
from .processes import Processes
from .sample import TrainingSet, collate
from .validation import Validator

CHECKPOINT_KEYS = (
    "model",
    "optimizer",
    "scaler",
    "scheduler",
    "epoch",
    "position",
    "step",
    "config",
    "metrics",
    "best",
)
# metrics.csv: one "train" row per optimizer step (its loss terms), one "val" row per validation.
LOSS_FIELDS = tuple(f"loss_{name}" for name in ("total", *TERMS))
VAL_FIELDS = tuple(f"val_{name}" for name in COLUMNS)
METRIC_FIELDS = ("kind", "epoch", "step", "images", "lr", "seconds", *LOSS_FIELDS, *VAL_FIELDS)
AUTOCAST = {"fp16": torch.float16, "bf16": torch.bfloat16}


def is_trainable(name: str, mode: str) -> bool:
    """Whether the parameter `name` trains in `mode`: every one (full), all but the image encoder's
    (decoders), only the five property heads' (heads)."""
    if mode == "full":
        return True
    if mode == "decoders":
        return not name.startswith("image_encoder.")
    return name.startswith(HEAD_PREFIXES)


def open_network(init: str) -> ThreeDOINet:
    """The float32 network to start from: a 3DOI checkpoint loaded strictly, or synthetic weights."""
    return synthetic_network(init) if is_synthetic(init) else load_network(Path(init).expanduser())


def make_optimizer(net: ThreeDOINet, config: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters (betas, eps torch's defaults, weight decay on every one,
    quirk Q19); one group at `lr`, or with `lr_image_encoder` a second group for the encoder."""
    params = [(n, p) for n, p in net.named_parameters() if p.requires_grad]
    if config.lr_image_encoder is None:
        groups = [{"params": [p for _, p in params], "lr": config.lr}]
    else:
        encoder = [p for n, p in params if n.startswith("image_encoder.")]
        rest = [p for n, p in params if not n.startswith("image_encoder.")]
        groups = [{"params": rest, "lr": config.lr}, {"params": encoder, "lr": config.lr_image_encoder}]
    return torch.optim.AdamW(groups, lr=config.lr, weight_decay=config.weight_decay)


def order(count: int, seed: int, epoch: int) -> list[int]:
    """The images of epoch `epoch` in training order: a permutation seeded by (seed, epoch)."""
    generator = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return torch.randperm(count, generator=generator).tolist()


def clip_gradients(
    params: Sequence[torch.Tensor],
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler | None,
    config: TrainConfig,
) -> None:
    """Clip before the optimiser step by the config's rule (quirk Q1): "unscaled" the true norm at
    clip_norm; "scaled" the loss-scaled norm at clip_norm (the authors' order, fp16 only);
    "fixed-scale" the true norm at clip_norm / 2^16, the authors' rule for the scaler's first scale;
    "none" not at all."""
    if config.clip == "none":
        return
    if config.clip == "scaled":
        torch.nn.utils.clip_grad_norm_(params, config.clip_norm)
        return
    if scaler is not None:
        scaler.unscale_(optimizer)
    norm = config.clip_norm / FIXED_LOSS_SCALE if config.clip == "fixed-scale" else config.clip_norm
    torch.nn.utils.clip_grad_norm_(params, norm)


def _better(value: float | None, best: float | None, lower: bool) -> bool:
    """Whether `value` improves on `best` (None: nothing yet); a missing or NaN value never does."""
    if value is None or math.isnan(value):
        return False
    return best is None or (value < best if lower else value > best)


@dataclass
class RunState:
    """Where a run is: the next (epoch, position in it), optimizer steps done, the best selection
    so far, and the metrics.csv rows."""

    epoch: int = 0
    position: int = 0
    step: int = 0
    best: dict = field(default_factory=lambda: {"metric": None, "value": None, "epoch": None})
    metrics: dict = field(default_factory=dict)
    rows: list[dict] = field(default_factory=list)


@dataclass(frozen=True)
class TrainResult:
    """What a finished run leaves: its folder, optimizer steps, the last validation and the best."""

    out: Path
    steps: int
    metrics: dict
    best: dict


def read_rows(path: Path, up_to_step: int) -> list[dict]:
    """The metrics.csv rows of steps up to `up_to_step` (a resumed run drops the ones after its checkpoint)."""
    if not path.is_file():
        return []
    with open(path, newline="", encoding="utf-8") as f:
        return [row for row in csv.DictReader(f) if int(row["step"]) <= up_to_step]


def read_checkpoint(path: Path) -> dict:
    """A run's checkpoint, weights-only; ValueError if it is not one this trainer wrote."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise ValueError(f"{path}: cannot resume from it ({str(exc).splitlines()[0]})") from None
    if not isinstance(state, dict) or not set(CHECKPOINT_KEYS) <= set(state):
        raise ValueError(f"{path}: not a training checkpoint (expected the keys {', '.join(CHECKPOINT_KEYS)})")
    return state


class Trainer:
    """One run of `config` into `out` (created if needed). `resume` continues from out/last.pth,
    which must have been written with the same settings (the number of epochs and the device may
    change)."""

    def __init__(
        self, config: TrainConfig, out: str | os.PathLike, resume: bool = False, progress: bool = False
    ) -> None:
        self.out = Path(out)
        self.processes = Processes.from_environment(config.device)
        self.progress = progress and self.processes.main
        self.device = self.processes.device(config.device)
        previous = self._resumed(config) if resume else None
        self.config = config
        self.out.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(config.seed)
        self.train_set = TrainingSet(
            config.root, config.dataset, config.split, skip_bad=config.skip_bad, depth_root=config.depth_root
        )
        if not len(self.train_set):
            raise ValueError(f"{config.dataset}/{config.split}: no images to train on")
        self.val_set = self._val_set()
        self.net = open_network(config.init).to(self.device).train()
        for name, param in self.net.named_parameters():
            param.requires_grad_(is_trainable(name, config.mode))
        self.params = [p for p in self.net.parameters() if p.requires_grad]
        self.optimizer = make_optimizer(self.net, config)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, config.lr_step, config.lr_gamma)
        fp16 = config.precision == "fp16"
        self.scaler = torch.amp.GradScaler("cuda") if fp16 else None
        self.weights = LossWeights.preset(config.loss_weights)
        self.state = RunState()
        if previous is not None:
            self._restore(previous)
        self.data, val_embedding = self._inputs()
        self.validator = None
        if self.val_set is not None and self.processes.main:
            self.validator = Validator(self.net, self.val_set, self.device, val_embedding)

    def _resumed(self, config: TrainConfig) -> dict:
        path = self.out / "last.pth"
        if not path.is_file():
            raise ValueError(f"--resume: {path} not found")
        state = read_checkpoint(path)
        saved = TrainConfig.from_dict(state["config"])
        differences = config.differences(saved, ignore=("epochs", "device"))
        if differences:
            raise ValueError(f"--resume: {path} was trained with other settings ({'; '.join(differences)})")
        return state

    def _restore(self, state: dict) -> None:
        self.net.load_state_dict(state["model"], strict=True)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.scaler is not None and state["scaler"] is not None:
            self.scaler.load_state_dict(state["scaler"])
        self.state = RunState(
            epoch=int(state["epoch"]),
            position=int(state["position"]),
            step=int(state["step"]),
            best=dict(state["best"]),
            metrics=dict(state["metrics"]),
            rows=read_rows(self.out / "metrics.csv", int(state["step"])),
        )

    def _val_set(self) -> TrainingSet | None:
        config = self.config
        if config.val_split is None:
            return None
        if not annotation_path(config.root, config.dataset, config.val_split).is_file():
            return None  # no such split: the run selects by training loss
        return TrainingSet(
            config.root, config.dataset, config.val_split, skip_bad=config.skip_bad, depth_root=config.depth_root
        )

    def _inputs(self) -> tuple[torch.utils.data.Dataset, Callable[[int], torch.Tensor] | None]:
        """The mode's training samples, and the validation images' cached embeddings (or None)."""
        if self.config.mode == "full":
            return self.train_set, None
        cache, net = TensorCache(self.out / "cache"), self.net
        keys = cache_embeddings(net, self.train_set, cache, self.device, range(len(self.train_set)))
        val_embedding = None
        if self.val_set is not None:
            val_keys = cache_embeddings(net, self.val_set, cache, self.device, range(len(self.val_set)))
            val_embedding = EmbeddingSet(self.val_set, cache, val_keys).embedding
        if self.config.mode == "decoders":
            return EmbeddingSet(self.train_set, cache, keys), val_embedding
        return TokenSet(self.train_set, cache_tokens(net, self.train_set, cache, keys, self.device)), val_embedding

    # ------------------------------------------------------------ the loop

    def run(self) -> TrainResult:
        if self.processes.main:
            write_config(self.out / "config.yaml", self.config)
        try:
            while self.state.epoch < self.config.epochs:
                self._epoch()
        except KeyboardInterrupt:
            self.save("last.pth")
            self._write_metrics()
            raise
        finally:
            if self.processes.main:
                save_figure(curves_figure(self.state.rows, self.config.select), self.out / "curves.png")
        return TrainResult(self.out, self.state.step, self.state.metrics, self.state.best)

    def _steps(self) -> list[list[list[int]]]:
        """This epoch's optimizer steps, each a list of loss groups of image indices (no drop_last),
        `groups` per process."""
        config = self.config
        images = order(len(self.data), config.seed, self.state.epoch)
        per_step = config.batch_size * config.groups * self.processes.world
        steps = [images[i : i + per_step] for i in range(0, len(images), per_step)]
        return [[s[i : i + config.batch_size] for i in range(0, len(s), config.batch_size)] for s in steps]

    def _epoch(self) -> None:
        """The rest of the current epoch's steps, then the schedule's step, last.pth, and the
        validation when due (epochs 0, val_every, 2 val_every, ... and the last), which may update
        best.pth. An interruption during validation loses only that validation."""
        steps = self._steps()
        start = time.perf_counter()
        done_here = 0
        while self.state.position < len(steps):
            row = self.train_step(steps[self.state.position])
            self.state.position += 1
            self.state.step += 1
            done_here += 1
            self.state.rows.append(row)
            self._report(row, len(steps), (time.perf_counter() - start) / done_here)
        self.scheduler.step()
        epoch = self.state.epoch
        self.state.epoch, self.state.position = epoch + 1, 0
        self.save("last.pth")
        self._write_metrics()
        self.processes.barrier()
        if not self.processes.main:
            return
        if self.validator is not None:
            if epoch % self.config.val_every == 0 or self.state.epoch == self.config.epochs:
                self._select(epoch, self.validate(epoch), self.config.select)
        else:
            rows = self.state.rows
            losses = [float(r["loss_total"]) for r in rows if r["kind"] == "train" and int(r["epoch"]) == epoch]
            self._select(epoch, {"train_total": sum(losses) / len(losses)}, "train_total", lower=True)

    def _select(self, epoch: int, metrics: dict, metric: str, lower: bool = False) -> None:
        """Keep best.pth (and last.pth's record of it) when `metric` improves on the best so far."""
        if _better(metrics.get(metric), self.state.best["value"], lower or metric in LOWER_IS_BETTER):
            self.state.best = {"metric": metric, "value": metrics[metric], "epoch": epoch}
            self.save("best.pth")
        self.save("last.pth")
        self._write_metrics()

    def train_step(self, groups: list[list[int]]) -> dict:
        """One optimizer step over loss groups of images (this process computes its `share`);
        returns its metrics.csv row: the terms averaged over the groups, as DDP averages the
        processes' losses, and the step's wall time."""
        start = time.perf_counter()
        self.optimizer.zero_grad(set_to_none=True)
        names = TERMS if self.config.mode != "heads" else HEAD_TERMS  # the others do not depend on the heads
        sums = dict.fromkeys((*names, "total"), 0.0)
        for group in self.processes.share(groups):
            batch = {k: v.to(self.device) for k, v in collate([self.data[i] for i in group]).items()}
            with self._autocast():
                terms = loss_terms(self.net, batch, self.weights)
            loss = terms["total"] / len(groups)
            (self.scaler.scale(loss) if self.scaler is not None else loss).backward()
            for name in sums:
                sums[name] += float(terms[name].detach()) / len(groups)
        self.processes.sum_gradients(self.params)
        sums = dict(zip(sums, self.processes.sum_values(list(sums.values()), self.device)))
        clip_gradients(self.params, self.optimizer, self.scaler, self.config)
        if self.scaler is not None:
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            self.optimizer.step()
        row = {
            "kind": "train",
            "epoch": self.state.epoch,
            "step": self.state.step + 1,
            "images": sum(len(g) for g in groups),
            "lr": self.optimizer.param_groups[0]["lr"],
            "seconds": time.perf_counter() - start,
        }
        return {**row, **{f"loss_{name}": value for name, value in sums.items()}}

    def _autocast(self):
        dtype = AUTOCAST.get(self.config.precision)
        return torch.autocast(self.device.type, dtype=dtype) if dtype is not None else nullcontext()

    def validate(self, epoch: int) -> dict:
        """The paper's metrics of the current weights on the validation split (column -> mean)."""
        metrics = self.validator.score(self.net)
        self.state.metrics = metrics
        row = {"kind": "val", "epoch": epoch, "step": self.state.step}
        self.state.rows.append({**row, **{f"val_{name}": value for name, value in metrics.items()}})
        return metrics

    # ------------------------------------------------------------ files

    def save(self, name: str) -> Path | None:
        """Write out/`name` atomically (the main process; None elsewhere): the weights ("model",
        the released key set) and everything needed to resume from this point."""
        if not self.processes.main:
            return None
        state = {
            "model": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "scaler": None if self.scaler is None else self.scaler.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "epoch": self.state.epoch,
            "position": self.state.position,
            "step": self.state.step,
            "config": self.config.to_dict(),
            "metrics": self.state.metrics,
            "best": self.state.best,
        }
        dest = self.out / name
        with atomic_path(dest) as tmp, open(tmp, "wb") as f:
            torch.save(state, f)
        return dest

    def _write_metrics(self) -> None:
        if not self.processes.main:
            return
        rows = [[row.get(name) for name in METRIC_FIELDS] for row in self.state.rows]
        with atomic_path(self.out / "metrics.csv") as tmp:
            tmp.write_text(csv_text(METRIC_FIELDS, rows), encoding="utf-8")

    def _report(self, row: dict, steps: int, seconds_per_step: float) -> None:
        if not self.progress:
            return
        position = self.state.position
        left = (steps - position + (self.config.epochs - self.state.epoch - 1) * steps) * seconds_per_step
        recent = [float(r["loss_total"]) for r in self.state.rows[-20:] if r["kind"] == "train"]
        end = "\n" if position == steps else ""
        print(
            f"\repoch {self.state.epoch + 1}/{self.config.epochs} step {position}/{steps} "
            f"loss {sum(recent) / len(recent):.4f} (last {row['loss_total']:.4f}) left {left / 60:.1f} min",
            end=end,
            file=sys.stderr,
            flush=True,
        )


def curves_figure(rows: Sequence[dict], select: str) -> Figure:
    """Training total loss per step and the selected validation metric per validation."""
    fig = Figure(figsize=(8, 3.5))
    loss, metric = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    train = [r for r in rows if r["kind"] == "train"]
    loss.plot([int(r["step"]) for r in train], [float(r["loss_total"]) for r in train])
    loss.set(xlabel="step", ylabel="training loss (total)", yscale="log")
    column = f"val_{select}"
    val = [r for r in rows if r["kind"] == "val" and r.get(column) not in (None, "")]
    metric.plot([int(r["step"]) for r in val], [float(r[column]) for r in val], marker="o")
    metric.set(xlabel="step", ylabel=f"validation {select}")
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.15, top=0.95, wspace=0.3)
    return fig


def train(config: TrainConfig, out: str | os.PathLike, resume: bool = False, progress: bool = False) -> TrainResult:
    """Run `config` into `out` (see `Trainer`)."""
    return Trainer(config, out, resume=resume, progress=progress).run()
