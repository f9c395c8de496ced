"""``python -m model train {diffusion,corrector,horizon} [--folds K --fold I] [KEY=VALUE ...]``.

Without ``--fold`` the model trains on every shared OMOMO sequence (how the shipped weights
are made, for the step count that cross-validation chose); with it, on all folds but fold I
of K, evaluating on fold I as it goes (what ``crossval`` runs).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from model.data import omomo
from model.training.folds import fold_split


def data_split(data_root: Path, folds: int | None, fold: int | None) -> dict[str, list[str]]:
    """All sequences for training, or the train/val split of one blocked fold."""
    seqs = sorted((data_root / "omomo" / "sequences").glob("*.pt"))
    names = [p.stem for p in seqs]
    if not names:
        raise SystemExit(f"no OMOMO sequences under {data_root / 'omomo' / 'sequences'}")
    if fold is None:
        return {"train": names, "val": []}
    objects = [omomo.object_name_of(p) for p in seqs]
    return fold_split(names, objects, folds or 4, fold)


def parse_value(value: str):
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return value


def split_overrides(items: list[str], net_cls, train_cls) -> tuple[dict, dict]:
    """``KEY=VALUE`` items -> (network config overrides, training config overrides)."""
    net_fields = {f.name for f in dataclasses.fields(net_cls)}
    train_fields = {f.name for f in dataclasses.fields(train_cls)}
    net_over, train_over = {}, {}
    for item in items:
        key, _, value = item.partition("=")
        if key in net_fields:
            net_over[key] = parse_value(value)
        elif key in train_fields:
            train_over[key] = parse_value(value)
        else:
            raise SystemExit(f"unknown override {key!r}")
    return net_over, train_over


def run_training(args) -> None:
    split = data_split(args.data, args.folds, args.fold)
    if args.what == "horizon":
        train_direct(args, split)
        return
    if args.what == "corrector":
        from model.nets.stgnn import CorrectorConfig
        from model.training.corrector import CorrectorTrainConfig, CorrectorTrainer

        net_o, train_o = split_overrides(args.overrides, CorrectorConfig, CorrectorTrainConfig)
        ship = args.ship or Path("checkpoints/corrector.pt")
        corrector = CorrectorTrainer(args.data, split, CorrectorTrainConfig(**train_o), net_o,
                                     args.run or Path("runs") / "corrector", ship)
        corrector.annotations = annotations(args)
        corrector.run()
        return
    from model.nets.denoiser import CONFIGS
    from model.training.diffusion import DiffusionTrainer, TrainConfig

    net_over, train_over = split_overrides(args.overrides, type(CONFIGS[args.config]),
                                           TrainConfig)
    run_dir = args.run or Path("runs") / f"diffusion-{args.config}"
    ship = args.ship or Path("checkpoints/diffusion.pt")
    trainer = DiffusionTrainer(args.data, split, args.config, net_over,
                               TrainConfig(**train_over), run_dir, ship)
    trainer.annotations = annotations(args)
    trainer.run()


def train_direct(args, split: dict[str, list[str]]) -> None:
    """``python -m model train horizon``: the direct long-horizon forecaster
    (``model.training.horizon``, about a minute on one CPU thread, no resume), saved with its
    config, training config, data list, seed, commit and time (and, with ``--crossval``, the
    figures of a crossval table) to ``--ship`` (default ``checkpoints/horizon.pt``)."""
    import platform
    import time

    import torch

    from model.nets.horizon import HorizonConfig
    from model.training.horizon import HorizonTrainConfig, train_horizon
    from model.training.trainer import DATA_LICENCE, git_commit

    net_over, train_over = split_overrides(args.overrides, HorizonConfig, HorizonTrainConfig)
    net_config, cfg = HorizonConfig(**net_over), HorizonTrainConfig(**train_over)
    start = time.perf_counter()
    net = train_horizon(args.data, split, net_config, cfg)
    ship = args.ship or Path("checkpoints/horizon.pt")
    net.save(ship, train_config=dataclasses.asdict(cfg), split=split, seed=cfg.seed,
             git_commit=git_commit(), train_seconds=time.perf_counter() - start,
             machine=f"{platform.machine()} {torch.get_num_threads()} threads CPU",
             data=DATA_LICENCE, **annotations(args),
             **({"figures": json.loads(args.figures.read_text())} if args.figures else {}))
    print(f"{ship}: the direct forecaster, {len(split['train'])} training sequences")


def annotate(args) -> None:
    """``python -m model annotate CHECKPOINT --crossval JSON``: store a recipe's
    cross-validated figures in a checkpoint trained before they were all in (the weights are
    untouched)."""
    import torch

    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    ck["crossval"] = crossval_entry(args.crossval)
    torch.save(ck, args.checkpoint)
    print(f"{args.checkpoint}: crossval figures of {' '.join(map(str, args.crossval))} stored")


def crossval_entry(paths: Path | list[Path]) -> dict:
    """The figures (fold means) and spreads (fold stds) of one or more crossval tables of the
    same recipe (e.g. under several samplers, whose rows are named apart), merged by row."""
    paths = [paths] if isinstance(paths, Path | str) else paths
    tables = [json.loads(Path(p).read_text()) for p in paths]
    rows = {row: cols for cv in tables for row, cols in cv["mean_std"].items()}
    return {"source": ", ".join(map(str, paths)),
            "command": "; ".join(str(cv.get("command")) for cv in tables),
            "figures": {row: {k: v[0] for k, v in cols.items()} for row, cols in rows.items()},
            "spread": {row: {k: v[1] for k, v in cols.items()} for row, cols in rows.items()}}


def annotations(args) -> dict:
    """What goes into the checkpoint beside the weights: the command that trained it and,
    with ``--crossval``, the cross-validated figures of its recipe."""
    config = "" if args.what == "horizon" else " --config " + getattr(args, "config", "default")
    figures = f" --figures {args.figures}" if getattr(args, "figures", None) else ""
    out: dict = {"train_command": f"python -m model train {args.what}{config}{figures} "
                 + " ".join(args.overrides)}
    path = getattr(args, "crossval", None)
    if path is not None:
        out["crossval"] = crossval_entry(path)
    return out


def add_arguments(p) -> None:
    p.add_argument("what", choices=["diffusion", "corrector", "horizon"],
                   help="horizon: the direct long-horizon forecaster that blended forecasts "
                   "draw toward")
    p.add_argument("--config", default="default", help="named network config")
    p.add_argument("--run", type=Path, default=None, help="run folder (resumes if present)")
    p.add_argument("--ship", type=Path, default=None,
                   help="where the final EMA weights go (default checkpoints/<what>.pt)")
    p.add_argument("--folds", type=int, default=None, help="number of blocked folds")
    p.add_argument("--fold", type=int, default=None, help="hold out this fold (0-based)")
    p.add_argument("--crossval", type=Path, default=None,
                   help="a crossval .json whose figures go into the checkpoint")
    p.add_argument("--figures", type=Path, default=None,
                   help="horizon: a .json of the forecaster's measured figures (e.g. "
                   "docs/crossval/horizon.json) stored in the checkpoint")
    p.add_argument("overrides", nargs="*", help="KEY=VALUE for the network or training config")
