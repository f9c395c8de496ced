"""Two revisions of the code, one request: an earlier commit's service beside this checkout's.

    python -m bench.code_ab REV [--repeats 30] [--cases none guidance corrector both:5]
                            [--past held] [--clients 16]

Checks REV out apart (``git worktree add --detach`` in a temporary folder, removed after)
and runs ``python -m service`` from it and from this checkout, both on the shipped
checkpoints of this checkout (so only the code differs), the OMOMO large box registered from
its mesh in each. For each case (a correction word, ``:S`` for S samples) the held (or not
held) past's 100-frame request alternates between the two
(``bench.serving.alternate_times``: A B, B A, ... after a warm-up call each); the table
gives each side's median, this checkout's over REV's, and each side's ratio to its own
``none``. ``REV`` may be ``HEAD`` with uncommitted changes here, or this checkout itself
(``--same``: both services from this checkout, to see how far two services of one code
differ on the machine at that hour). The idle service costs nothing while the other is
measured, so the machine's drift falls on both. ``--clients K``: also K clients' throughput
(``bench.load_client.throughput``: streams of the past, 1 sample, the default correction, as
``bench.serving`` sends them), in rounds that alternate the two services (A B, B A, ...).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import tempfile
from pathlib import Path

from bench.load_client import LoadClient, throughput
from bench.output import stamp
from bench.serving import alternate_times, register_mesh
from model.data import default_data_root, examples
from tests.servers import ROOT, SHIPPED_ENV, Service


def case(word: str) -> tuple[str, int]:
    correction, _, samples = word.partition(":")
    return correction, int(samples or 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rev", help="the earlier revision (a commit, a tag, HEAD)")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--cases", nargs="+", default=["none", "guidance", "corrector", "both:5"],
                    help="correction words, each with :S for S samples (default 1)")
    ap.add_argument("--past", choices=("held", "not held"), default="held")
    ap.add_argument("--clients", type=int, default=0,
                    help="also this many clients' throughput, the services alternated")
    ap.add_argument("--same", action="store_true",
                    help="both services from this checkout (REV only names the row)")
    args = ap.parse_args()
    cases = [case(w) for w in args.cases]
    data = default_data_root()
    tmp = Path(tempfile.mkdtemp(prefix="code-ab-"))
    tree = tmp / "tree"
    if not args.same:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree),
                        args.rev], check=True)
    services: list[Service] = []
    try:
        for name, root in (("a", ROOT if args.same else tree), ("b", ROOT)):
            services.append(Service(tmp / name, root=root, **SHIPPED_ENV,
                                    INTERDIFF_TORCH_THREADS="0").wait_ready(240))
        mesh = examples.mesh_path(data)
        past = examples.past_json(examples.pasts(data)[args.past])
        sides = [(LoadClient(s.url), register_mesh(s.url, mesh)) for s in services]

        def call(side: int, c: tuple[str, int]):
            client, oid = sides[side]
            return lambda: client.post("/v1/predict", {
                "object_id": oid, "past": past, "horizon": 100, "seed": 1,
                "correction": c[0], "samples": c[1]})

        times: dict[tuple[int, tuple[str, int]], list[float]] = {}
        for c in cases:
            times[(0, c)], times[(1, c)] = alternate_times(call(0, c), call(1, c), args.repeats)

        def streams(side: int):
            oid = sides[side][1]
            return lambda cc: cc.stream("/v1/predict/stream",
                                        {"object_id": oid, "past": past, "horizon": 100})

        rates: dict[int, list[float]] = {0: [], 1: []}
        if args.clients:
            for side in (0, 1):  # every connection's first request, not counted
                throughput(services[side].url, args.clients, 1, streams(side))
            for r in range(max(2, args.repeats // 5)):
                for side in (0, 1) if r % 2 == 0 else (1, 0):
                    rates[side].append(throughput(services[side].url, args.clients, 2,
                                                  streams(side)).rate)
    finally:
        for s in services:
            s.stop()
        if not args.same:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                           check=False)
        shutil.rmtree(tmp, ignore_errors=True)
    med = {k: statistics.median(v) * 1000 for k, v in times.items()}
    a = f"{args.rev} (this checkout)" if args.same else args.rev
    print(f"Code A/B, {stamp()}; `python -m bench.code_ab {args.rev} --repeats {args.repeats} "
          f"--cases {' '.join(args.cases)}"
          + (f" --clients {args.clients}" if args.clients else "")
          + (" --same" if args.same else "")
          + (f" --past '{args.past}'" if args.past != "held" else "") + "`\n")
    print(f"| 100 frames, {args.past} past | {a} (ms, median) | this checkout (ms, median) "
          "| this / that | each / its own none |\n|---|---|---|---|---|")
    none = ("none", 1)
    for c in cases:
        own = (f"{med[(0, c)] / med[(0, none)]:.3f} / {med[(1, c)] / med[(1, none)]:.3f}"
               if none in cases and c != none else "")
        print(f"| {c[0]}, {c[1]} sample{'s' if c[1] > 1 else ''} | {med[(0, c)]:.1f} | "
              f"{med[(1, c)]:.1f} | {med[(1, c)] / med[(0, c)]:.3f} | {own} |")
    if args.clients:
        ra, rb = (statistics.median(rates[k]) for k in (0, 1))
        print(f"| {args.clients} clients' throughput (requests/s, median of "
              f"{len(rates[0])} rounds; the ratio: this checkout's / that) | {ra:.2f} | "
              f"{rb:.2f} | {rb / ra:.3f} | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
