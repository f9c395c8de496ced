"""Where the service's time goes under load: py-spy on the real service process.

    python -m bench.load_profile [--clients 16] [--seconds 20] [--rate 100] [--out FILE]

The shipped service (``python -m service``, default settings) on free ports, the OMOMO large
box registered from its mesh, ``--clients`` threads sending the default request (100 frames
from the held past of ``sub8_largebox_000``, 1 sample, the service's default steps and
correction, over HTTP) one after
another; while they run, ``py-spy record`` samples every thread of the service ``--rate``
times a second for ``--seconds``. py-spy leaves out a thread while the operating system has
it waiting, so a thread's samples over ``--rate`` x ``--seconds`` is the share of the time it
was busy (a little under, where py-spy fell behind its rate); a torch thread (the batcher,
on the main thread: ``service/batcher.py``) near 100 % busy is what limits the throughput.
Within the torch thread, the table gives the share of its samples whose stack passes through
each part of the served path. (``bench/window_profile.py`` times the same parts without a
sampler, in-process, without HTTP.) Needs py-spy (the dev extra) and permission to trace
the service (root, or ``ptrace_scope`` 0).
"""

from __future__ import annotations

import argparse
import collections
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

from bench.load_client import LoadClient, throughput
from bench.output import emit, stamp
from bench.serving import register_mesh
from model.data import default_data_root, examples
from tests.servers import SHIPPED_ENV, Service

# The parts of the served path, by a function their stacks pass through (py-spy's names).
PARTS = (
    ("a batched step", "Batcher._tick"),
    ("  the denoiser (one network call)", "TracedDenoiser.decode"),
    ("  the hooks", "apply_hooks"),
    ("    guidance", "guide_many"),
    ("    the corrector's correction", "correct_many"),
    ("  the sampler's update", "reverse_process"),
    ("  a window's finish (the hold, back to the world)", "finish_window"),
    ("a window's start (its past, the encoder)", "Predictor.window"),
    ("  the encoder", "InteractionDenoiser.encode"),
    ("a window's diagnostics (plausibility)", "plausibility_of"),
    ("a window's frames as lists", "frames_of"),
)


def record(pid: int, seconds: int, rate: int, out: Path) -> None:
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    subprocess.run([spy, "record", "-p", str(pid), "-d", str(seconds), "-r", str(rate),
                    "-f", "raw", "-o", str(out), "--threads", "--nonblocking"],
                   check=True, capture_output=True)


def shares(raw: Path) -> tuple[collections.Counter, collections.Counter]:
    """(busy samples per thread, summed over threads of one name; busy samples of the torch
    thread per part) from py-spy's raw output (one collapsed stack and its count a line)."""
    threads: collections.Counter = collections.Counter()
    parts: collections.Counter = collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        n = int(count)
        frames = stack.split(";")
        name = frames[0].split(": ", 1)[-1]
        threads[name] += n
        if name == "MainThread":
            joined = ";".join(frames[1:])
            for label, marker in PARTS:
                if marker in joined:
                    parts[label] += n
    return threads, parts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--seconds", type=int, default=20)
    ap.add_argument("--rate", type=int, default=100)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    data = default_data_root()
    mesh = examples.mesh_path(data)
    past = examples.past_json(examples.pasts(data)["held"])
    service = Service(Path(tempfile.mkdtemp(prefix="load-profile-")),
                      **{**SHIPPED_ENV, "INTERDIFF_TORCH_THREADS": "0"}).wait_ready(180)
    raw = Path(tempfile.mkdtemp(prefix="load-profile-")) / "stacks.txt"
    try:
        # No steps nor correction: what a request that does not say gets (the point
        # forecast's one step, guidance).
        body = {"object_id": register_mesh(service.url, mesh), "past": past, "horizon": 100,
                "samples": 1}

        def one(c: LoadClient) -> None:
            c.post("/v1/predict", body)

        throughput(service.url, args.clients, 1, one)  # warm
        spy = threading.Thread(target=record, args=(service.proc.pid, args.seconds,
                                                    args.rate, raw))
        spy.start()
        while spy.is_alive():  # keep the load on for the whole recording
            throughput(service.url, args.clients, 1, one)
        spy.join()
    finally:
        service.stop()
    threads, parts = shares(raw)
    expected = args.rate * args.seconds
    clients = f"{args.clients} client" + ("s" if args.clients > 1 else "")
    lines = [f"The service under {clients}, {stamp()}; py-spy, {args.rate} samples/s for "
             f"{args.seconds} s; `python -m bench.load_profile --clients {args.clients} "
             f"--seconds {args.seconds} --rate {args.rate}`", "",
             "| thread (threads of one name summed) | busy |", "|---|---|"]
    lines += [f"| {name} | {n / expected:.0%} |" for name, n in threads.most_common(6)]
    main_n = max(1, threads["MainThread"])
    lines += ["", "| the torch thread's busy samples passing through | share |", "|---|---|"]
    lines += [f"| {label} | {parts[label] / main_n:.1%} |" for label, _ in PARTS]
    emit("\n".join(lines) + "\n", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
