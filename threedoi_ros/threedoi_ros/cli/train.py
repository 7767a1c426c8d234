"""`threedoi train`: train or fine-tune on a dataset in the authors' layout (docs/training.md)."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from .common import CommandError


def register(sub: argparse._SubParsersAction) -> None:
    from ..evaluation.scoring import COLUMNS
    from ..training.config import CLIPS, MODES, PRECISIONS, TrainConfig
    from ..training.losses import PRESETS

    defaults = TrainConfig(root="", dataset="", init="", mode="decoders")
    p = sub.add_parser("train", help="train or fine-tune the model on annotated images", description=__doc__)
    p.add_argument("root", help="dataset root: <root>/<dataset>/data_<split>.pt and <root>/images/")
    p.add_argument("--dataset", required=True, help="dataset folder name, e.g. 3doi_v1")
    p.add_argument("--split", default=defaults.split, help="training split (default: train)")
    p.add_argument("--val-split", default=defaults.val_split, help="validation split, or 'none' (default: val)")
    p.add_argument("--depth-root", help="Omnidata depth root (default: <root>/omnidata_filtered)")
    p.add_argument("--init", required=True, help="checkpoint to start from (.pth, .safetensors) or synthetic:tiny")
    p.add_argument("--out", required=True, help="run folder: last.pth, best.pth, config.yaml, metrics.csv")
    p.add_argument("--mode", default=defaults.mode, choices=MODES, help="what trains (default: decoders)")
    p.add_argument("--epochs", type=int, default=defaults.epochs, help="default: 200")
    p.add_argument("--batch-size", type=int, default=defaults.batch_size, help="images per loss group (default: 2)")
    p.add_argument("--groups", type=int, default=defaults.groups, help="loss groups per step, averaged (default: 1)")
    p.add_argument("--lr", type=float, default=defaults.lr, help="default: 1e-4")
    p.add_argument("--lr-image-encoder", type=float, help="a separate rate for the image encoder (full mode)")
    p.add_argument("--weight-decay", type=float, default=defaults.weight_decay, help="default: 1e-4")
    p.add_argument("--loss-weights", default=defaults.loss_weights, choices=PRESETS, help="default: sam")
    p.add_argument("--val-every", type=int, default=defaults.val_every, help="epochs between validations (5)")
    p.add_argument("--select", default=defaults.select, choices=COLUMNS, help="metric that keeps best.pth (mask)")
    p.add_argument("--device", default=defaults.device, help="cpu, cuda, cuda:1, ... (default: cpu)")
    p.add_argument("--precision", default=defaults.precision, choices=PRECISIONS, help="fp16/bf16: CUDA autocast")
    p.add_argument(
        "--clip",
        default=defaults.clip,
        choices=CLIPS,
        help="gradient clipping (docs/training.md Q1): unscaled = true norm (default); scaled = the "
        "authors' order, fp16 loss-scaled norm; fixed-scale = true norm at clip-norm / 2^16; none",
    )
    p.add_argument("--clip-norm", type=float, default=defaults.clip_norm, help="default: 0.1")
    p.add_argument("--seed", type=int, default=defaults.seed, help="default: 3")
    p.add_argument("--skip-bad", action="store_true", help="leave out bad images (listed) instead of stopping")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pth")
    p.set_defaults(run=run)


def _check_out(out: Path, resume: bool) -> None:
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out}: exists and is not a folder")
    if not resume and (out / "last.pth").exists():
        raise CommandError(f"--out {out}: already holds a run (last.pth); --resume it or choose another folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise CommandError(f"--out {out}: not writable ({exc.strerror or exc})") from None


def run(args: argparse.Namespace) -> int:
    import sys

    from ..checkpoint import is_synthetic
    from ..training.config import TrainConfig
    from ..training.trainer import Trainer

    if not Path(args.root).is_dir():
        raise CommandError(f"{args.root}: no such dataset root folder")

    def absolute(path: str | None) -> str | None:  # a resumed run compares them with its own
        return None if path is None else str(Path(path).expanduser().resolve())

    config = TrainConfig(
        root=absolute(args.root),
        dataset=args.dataset,
        init=args.init if is_synthetic(args.init) else absolute(args.init),
        mode=args.mode,
        split=args.split,
        val_split=None if args.val_split == "none" else args.val_split,
        depth_root=absolute(args.depth_root),
        epochs=args.epochs,
        batch_size=args.batch_size,
        groups=args.groups,
        lr=args.lr,
        lr_image_encoder=args.lr_image_encoder,
        weight_decay=args.weight_decay,
        loss_weights=args.loss_weights,
        clip=args.clip,
        clip_norm=args.clip_norm,
        precision=args.precision,
        device=args.device,
        val_every=args.val_every,
        select=args.select,
        seed=args.seed,
        skip_bad=args.skip_bad,
    )
    out = Path(args.out)
    _check_out(out, args.resume)
    trainer = Trainer(config, out, resume=args.resume, progress=sys.stderr.isatty())
    for bad in trainer.train_set.bad:
        print(f"skipped: {bad}", file=sys.stderr)
    result = trainer.run()
    best = result.best
    print(
        f"trained {result.steps} steps; best {best['metric']} = {best['value']} at epoch {best['epoch']}; "
        f"wrote {out / 'last.pth'}, {out / 'best.pth'}, {out / 'metrics.csv'}"
    )
    return 0
