"""Command line: ``python -m model {data-report,train,evaluate,bench}``."""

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
    tr = sub.add_parser("train", help="train a model")
    tr.add_argument("what", choices=["diffusion", "corrector"])
    tr.add_argument("--config", default="default", help="named network config")
    tr.add_argument("--run", type=Path, default=None, help="run folder (resumes if present)")
    tr.add_argument("--ship", type=Path, default=Path("checkpoints/diffusion.pt"))
    tr.add_argument("overrides", nargs="*", help="KEY=VALUE for the network or training config")
    ev = sub.add_parser("evaluate", help="the forecast table on the val split")
    from model.evaluate import add_arguments

    add_arguments(ev)
    be = sub.add_parser("bench", help="time per window, encoder/decoder shares, memory")
    be.add_argument("--configs", nargs="+", default=["default", "paper"])
    be.add_argument("--repeats", type=int, default=3)
    # KEY=VALUE overrides may stand before or after the options.
    args, extra = parser.parse_known_args(argv)
    stray = [e for e in extra if e.startswith("-") or "=" not in e]
    if stray or (extra and args.command != "train"):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if args.command == "train":
        args.overrides = [*args.overrides, *extra]
    if args.command == "evaluate":
        from model.evaluate import main as evaluate_main

        evaluate_main(args)
        return
    if args.command == "bench":
        from model.bench import main as bench_main

        bench_main(args)
        return
    if args.command == "train":
        from model.train import run_training

        run_training(args)
        return
    if args.command == "data-report":
        from model.report import data_report

        text = data_report(args.data)
        print(text)
        if args.out:
            args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
