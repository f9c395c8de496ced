"""Command line: ``python -m model {data-report,train,evaluate,crossval,annotate,bench}``;
the tasks live in ``model/tasks/``."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from model.data import default_data_root


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="python -m model")
    parser.add_argument("--data", type=Path, default=default_data_root(),
                        help="the shared data folder (default: ../shared/data)")
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("data-report", help="sequences, body calibration, sanity baselines")
    rep.add_argument("--out", type=Path, help="also write the report to this file")
    from model.tasks import crossval, evaluate, train

    train.add_arguments(sub.add_parser("train", help="train a model"))
    evaluate.add_arguments(sub.add_parser("evaluate", help="the forecast table on a split"))
    crossval.add_arguments(sub.add_parser(
        "crossval", help="train and evaluate a recipe on blocked folds by whole sequence"))
    an = sub.add_parser("annotate", help="store cross-validated figures in a checkpoint")
    an.add_argument("checkpoint", type=Path)
    an.add_argument("--crossval", type=Path, nargs="+", required=True,
                    help="crossval .json tables of the recipe (several: their rows merged)")
    be = sub.add_parser("bench", help="time per window, encoder/decoder shares, memory")
    be.add_argument("--configs", nargs="+", default=["shipped", "default", "paper"],
                    help="named configs, or shipped: the shipped checkpoint's")
    be.add_argument("--repeats", type=int, default=3)
    be.add_argument("--real-only", action="store_true",
                    help="only the real requests (shipped checkpoints, OMOMO pasts)")
    be.add_argument("--data", type=Path, default=None, help="the shared data (real requests)")
    # KEY=VALUE overrides may stand before or after the options.
    args, extra = parser.parse_known_args(argv)
    stray = [e for e in extra if e.startswith("-") or "=" not in e]
    if stray or (extra and args.command not in ("train", "crossval")):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if args.command in ("train", "crossval"):
        args.overrides = [*args.overrides, *extra]
    if args.command == "evaluate":
        evaluate.main(args)
        return
    if args.command == "crossval":
        crossval.main(args)
        return
    if args.command == "bench":
        from model.tasks.bench import main as bench_main

        bench_main(args)
        return
    if args.command == "train":
        train.run_training(args)
        return
    if args.command == "annotate":
        train.annotate(args)
        return
    if args.command == "data-report":
        from model.tasks.report import data_report

        text = data_report(args.data)
        print(text)
        if args.out:
            args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
