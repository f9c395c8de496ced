"""``interdiff``: the service from a shell.

    interdiff health
    interdiff register box.obj                       # prints the object id
    interdiff predict --object OBJ_ID --past take.pt --start 120 --horizon 100 --samples 5 \\
        --out forecast.npz
    interdiff export forecast.npz --to forecast.glb --mesh box.obj
    interdiff export forecast.npz --to forecast.gif
    interdiff fetch-examples --to data/omomo          # example takes and objects

``--url`` (or ``INTERDIFF_URL``; default http://localhost:8000, or localhost:50051 with
``--transport grpc``) and ``--api-key`` (or ``INTERDIFF_API_KEY``) come before the command.
``--json`` prints one JSON object on stdout instead of text. A stream's progress is drawn on
stderr when it is a terminal, and nothing is drawn when it is not. Exit status: 0, 1 for a
refused or failed call (the error on stderr), 2 for a bad command line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from interdiff_client import errors
from interdiff_client.client import Client
from interdiff_client.export import ExportError, read_obj, render, to_glb
from interdiff_client.forecast import Forecast, Past, PastError
from interdiff_client.readers import read_npz, read_omomo

DEFAULT_URL = {"http": "http://localhost:8000", "grpc": "localhost:50051"}


def read_past(path: Path, start: int, frames: int | None) -> Past:
    """A past from ``.npz`` (``read_npz``) or an OMOMO ``.pt`` (``read_omomo``)."""
    if not path.is_file():
        raise PastError(f"{path}: no such file")
    if path.suffix == ".pt":
        return read_omomo(path, start, frames or 10)
    if path.suffix == ".npz":
        return read_npz(path, start, frames)
    raise PastError(f"{path.name}: expected .npz (joints, object_rotation, object_translation) "
                    "or an OMOMO .pt; other formats: see interdiff_client.readers")


class Progress:
    """A bar on stderr while frames arrive, when stderr is a terminal."""

    def __init__(self, total: int | None, enabled: bool) -> None:
        self.total, self.enabled, self.done = total, enabled, 0

    def update(self, frames: int) -> None:
        self.done += frames
        if not self.enabled:
            return
        total = self.total or self.done
        filled = int(30 * min(self.done / total, 1))
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {self.done}/{total} frames")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def _out(args, payload: dict, text: str) -> None:
    print(json.dumps(payload) if args.json else text)


def cmd_health(c: Client, args) -> int:
    h = c.health()
    _out(args, h, "ready" if h["ready"] else f"not ready (draining: {h['draining']})")
    return 0 if h["ready"] else 1


def cmd_register(c: Client, args) -> int:
    s = c.register_object(args.source, args.name)
    _out(args, s, s["object_id"])
    return 0


def cmd_predict(c: Client, args) -> int:
    past = read_past(args.past, args.start, args.frames)
    options = {k: v for k, v in (("steps", args.steps), ("correction", args.correction),
                                 ("seed", args.seed), ("sampler", args.sampler),
                                 ("temperature", args.temperature), ("hold", args.hold),
                                 ("pace", args.pace), ("blend", args.blend))
               if v is not None}
    progress = Progress(args.horizon, sys.stderr.isatty() and not args.quiet)
    stream = c.stream(past, args.object, args.horizon, args.samples, **options)
    try:
        for w in stream:
            progress.update(w.frames)
        forecast = stream.forecast()
    finally:
        progress.close()
    saved = forecast.save(args.out)
    _out(args, {"out": str(saved), "samples": forecast.samples, "frames": forecast.frames,
                "summary": forecast.summary},
         f"{saved}: {forecast.samples} sample(s) x {forecast.frames} frames "
         f"(consensus sample {forecast.consensus}, seed {forecast.summary.get('seed')})")
    return 0


def cmd_export(args) -> int:
    f = Forecast.load(args.forecast)
    mesh = read_obj(args.mesh) if args.mesh else None
    points = np.load(args.points, allow_pickle=False) if args.points else None
    if mesh is not None and points is None:
        points = mesh[0]
    samples = list(range(f.samples)) if args.all_samples else None
    if args.to.suffix.lower() == ".glb":
        out = to_glb(f, args.to, mesh=mesh, points=points)
    else:
        out = render(f, args.to, samples=samples, points=points)
    _out(args, {"out": str(out)}, str(out))
    return 0


def cmd_fetch(args) -> int:
    from interdiff_client import example_data

    paths = example_data.fetch(args.to, args.source)
    _out(args, {"files": [str(p) for p in paths], "licence": example_data.LICENCE},
         "\n".join(map(str, paths)) + f"\nLicence: {example_data.LICENCE}")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="interdiff", description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default=os.environ.get("INTERDIFF_URL"),
                   help="service address (default $INTERDIFF_URL, else localhost)")
    p.add_argument("--transport", choices=("http", "grpc"), default="http")
    p.add_argument("--api-key", default=os.environ.get("INTERDIFF_API_KEY"))
    p.add_argument("--deadline", type=float, default=300.0, help="seconds per call")
    p.add_argument("--json", action="store_true", help="machine output on stdout")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("health", help="is the service ready?")
    r = sub.add_parser("register", help="register a mesh (.obj .ply .glb .stl) or points (.npy)")
    r.add_argument("source", type=Path)
    r.add_argument("--name")
    f = sub.add_parser("predict", help="forecast after a past, saved as .npz")
    f.add_argument("--object", required=True, help="a registered object's id")
    f.add_argument("--past", required=True, type=Path, help=".npz or OMOMO .pt")
    f.add_argument("--start", type=int, default=0, help="first past frame taken from the file")
    f.add_argument("--frames", type=int, default=None,
                   help="past frames taken (default: all of an .npz, 10 of a .pt)")
    f.add_argument("--horizon", type=int, default=None)
    f.add_argument("--samples", type=int, default=None)
    f.add_argument("--steps", type=int, default=None)
    f.add_argument("--correction", choices=("none", "corrector", "guidance", "both"))
    f.add_argument("--seed", type=int)
    f.add_argument("--sampler", choices=("ddpm", "ddim"))
    f.add_argument("--temperature", type=float)
    f.add_argument("--hold", type=float, metavar="METRES",
                   help="hold the object still until a forecast wrist comes this near (0: off)")
    f.add_argument("--pace", type=float, metavar="FRACTION",
                   help="play each window after the first at this fraction of its forecast "
                        "speed (1: off; default: the server's)")
    f.add_argument("--blend", action=argparse.BooleanOptionalAction, default=None,
                   help="draw the first 100 frames toward the server's direct long-horizon "
                        "forecast (default: the server's)")
    f.add_argument("--out", type=Path, default=Path("forecast.npz"))
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    e = sub.add_parser("export", help="a saved forecast to .glb, .gif or .mp4")
    e.add_argument("forecast", type=Path)
    e.add_argument("--to", required=True, type=Path)
    e.add_argument("--mesh", type=Path, help="the object's mesh (.obj; others with trimesh)")
    e.add_argument("--points", type=Path, help="the object's surface points (.npy, P x 3)")
    e.add_argument("--all-samples", action="store_true", help="render every sample")
    d = sub.add_parser("fetch-examples", help="the example OMOMO takes and objects")
    d.add_argument("--to", type=Path, default=Path("data/omomo"))
    d.add_argument("--source", default=None, help="a URL or folder (default: the public "
                   "InterAct/OMOMO folder)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.command == "export":
            return cmd_export(args)
        if args.command == "fetch-examples":
            from interdiff_client.example_data import SOURCE

            args.source = args.source or SOURCE
            return cmd_fetch(args)
        url = args.url or DEFAULT_URL[args.transport]
        with Client(url, args.api_key, args.transport, deadline=args.deadline) as c:
            return {"health": cmd_health, "register": cmd_register,
                    "predict": cmd_predict}[args.command](c, args)
    except errors.InterDiffError as e:
        detail = {"error": e.message, "code": e.code, "field": e.field}
        print(json.dumps(detail) if args.json else f"error ({e.code}): {e.message}",
              file=sys.stderr)
        return 1
    except (PastError, ExportError, FileNotFoundError, ValueError, RuntimeError) as e:
        print(json.dumps({"error": str(e)}) if args.json else f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
