"""One setting, two values: two service processes, the same real requests alternating.

    python -m bench.settings_ab INTERDIFF_TORCH_THREADS 0 1 [--repeats 5] [--correction WORD]
        [--steps N|default] [--env-a KEY=VALUE ...] [--env-b KEY=VALUE ...]

Both processes serve the shipped checkpoints and register the OMOMO large box from its mesh;
the request is 100 frames from the held past of ``sub8_largebox_000`` (50 steps, or
``--steps``; ``default`` leaves them to the service, to compare ``INTERDIFF_DEFAULT_STEPS``;
the default correction, or ``--correction``'s). For 1 and 5 samples the two alternate call by
call (A B, B A, ...) after a warm-up call each (their medians and the slowest call); then
16 clients' throughput alternates,
process by process, twice. The idle process costs nothing while the other is measured, so
the machine's drift falls on both. Prints the medians per value, with the time and machine.
``--env-a`` / ``--env-b``: more settings for one side's process only (e.g. the previous
checkpoint at the step count it was served with, against today's default).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from bench.load_client import LoadClient, throughput
from bench.output import stamp
from bench.serving import alternate_times, register_mesh
from model.data import default_data_root, examples
from tests.servers import SHIPPED_ENV, Service


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("variable", help="an INTERDIFF_ setting")
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--correction", default=None,
                    help="the requests' correction (default: the service's default)")
    ap.add_argument("--steps", default="50",
                    help="the requests' steps, or default: none sent (the service's default)")
    ap.add_argument("--env-a", nargs="+", default=[], metavar="KEY=VALUE",
                    help="more settings for the first value's process only")
    ap.add_argument("--env-b", nargs="+", default=[], metavar="KEY=VALUE",
                    help="more settings for the second value's process only")
    args = ap.parse_args()
    extra = {args.a: dict(w.split("=", 1) for w in args.env_a),
             args.b: dict(w.split("=", 1) for w in args.env_b)}
    data = default_data_root()
    mesh = examples.mesh_path(data)
    past = examples.past_json(examples.pasts(data)["held"])
    services: dict[str, Service] = {}
    objects: dict[str, str] = {}
    try:
        for value in (args.a, args.b):
            env = {**SHIPPED_ENV, "INTERDIFF_TORCH_THREADS": "0", args.variable: value,
                   **extra[value]}
            services[value] = Service(Path(tempfile.mkdtemp(prefix="settings-ab-")),
                                      **env).wait_ready(180)
            objects[value] = register_mesh(services[value].url, mesh)

        def body(value: str, samples: int) -> dict:
            sent = {"object_id": objects[value], "past": past, "horizon": 100,
                    "samples": samples}
            if args.steps != "default":
                sent["steps"] = int(args.steps)
            return sent if args.correction is None else {**sent, "correction": args.correction}

        clients = {v: LoadClient(services[v].url) for v in services}

        def call(value: str, samples: int):
            return lambda: clients[value].post("/v1/predict", body(value, samples))

        def one_request(value: str):
            return lambda c: c.post("/v1/predict", body(value, 1))

        order = [args.a, args.b]
        rows = []
        for samples in (1, 5):
            times = alternate_times(call(args.a, samples), call(args.b, samples), args.repeats)
            what = f"100 frames, {samples} sample{'s' if samples > 1 else ''}"
            rows.append((f"{what} (s, median)", *map(statistics.median, times)))
            rows.append((f"{what} (s, slowest of {args.repeats})", *map(max, times)))
        rates: dict[str, list[float]] = {v: [] for v in order}
        for r in range(2):
            for v in order if r % 2 == 0 else order[::-1]:
                rates[v].append(throughput(services[v].url, 16, 2, one_request(v)).rate)
        rows.append(("16 clients (requests/s)", *(statistics.median(rates[v]) for v in order)))
    finally:
        for s in services.values():
            s.stop()
    print(f"{args.variable} = {args.a} against {args.b}, {stamp()}; "
          f"`python -m bench.settings_ab {args.variable} {args.a} {args.b}"
          + (f" --correction {args.correction}" if args.correction else "")
          + (f" --repeats {args.repeats}" if args.repeats != 5 else "")
          + (f" --steps {args.steps}" if args.steps != "50" else "")
          + (f" --env-a {' '.join(args.env_a)}" if args.env_a else "")
          + (f" --env-b {' '.join(args.env_b)}" if args.env_b else "") + "`\n")
    print(f"| figure | {args.a} | {args.b} | {args.b} / {args.a} |\n|---|---|---|---|")
    for name, a, b in rows:
        print(f"| {name} | {a:.3f} | {b:.3f} | {b / a:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
