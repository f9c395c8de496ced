"""Helpers that start real processes for end-to-end tests: the service and Redis servers."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import torch

from model.diffusion.target import Target
from model.nets.denoiser import CONFIGS, InteractionDenoiser
from model.nets.horizon import HorizonConfig, HorizonRegressor
from model.nets.stgnn import CorrectorConfig, InteractionPredictor
from model.predictor import Normalizer

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tiny_checkpoint(path: Path) -> Path:
    """A tiny untrained diffusion checkpoint in the shipped format (fast to serve)."""
    torch.manual_seed(0)
    net = InteractionDenoiser(CONFIGS["tiny"])
    norm = Normalizer(torch.zeros(net.config.features), torch.ones(net.config.features))
    # The residual target over the damped velocity, as the shipped model diffuses.
    target = Target("residual", torch.zeros(net.config.features),
                    torch.full((net.config.features,), 0.1), 0.93, 0.97)
    torch.save({"config": net.config.to_dict(), "config_name": "tiny", "model": net.state_dict(),
                "normalizer": {"mean": norm.mean, "std": norm.std},
                "target": target.to_dict(), "step": 0, "git_commit": "test", "seed": 0}, path)
    return path


def tiny_corrector(path: Path) -> Path:
    """A tiny untrained corrector checkpoint in the shipped format."""
    torch.manual_seed(0)
    net = InteractionPredictor(CorrectorConfig(hidden=16, blocks=1))
    torch.save({"config": net.config.to_dict(), "model": net.state_dict(), "step": 0,
                "git_commit": "test", "seed": 0}, path)
    return path


def tiny_direct(path: Path) -> Path:
    """A tiny direct forecaster checkpoint in the shipped format, its output layer random
    (an untrained one forecasts zero velocity, which a blend could hide behind)."""
    torch.manual_seed(0)
    net = HorizonRegressor(HorizonConfig(width=16, blocks=1))
    torch.nn.init.normal_(net.out[1].weight, std=0.05)
    net.save(path, git_commit="test", seed=0)
    return path


# The service's shipped model and geometry settings (Service's defaults are the tests' tiny
# model); benchmarks add INTERDIFF_TORCH_THREADS="0" for the service's own thread default.
SHIPPED_ENV = {"INTERDIFF_DIFFUSION_CHECKPOINT": str(ROOT / "checkpoints" / "diffusion.pt"),
               "INTERDIFF_CORRECTOR_CHECKPOINT": str(ROOT / "checkpoints" / "corrector.pt"),
               "INTERDIFF_HORIZON_CHECKPOINT": str(ROOT / "checkpoints" / "horizon.pt"),
               "INTERDIFF_SDF_RESOLUTION": "64", "INTERDIFF_SURFACE_POINTS": "2048"}


def in_flight(url: str) -> float:
    """The prediction requests a service has admitted and not yet finished (its metrics page)."""
    text = httpx.get(f"{url}/metrics").text
    line = next(ln for ln in text.splitlines() if ln.startswith("interdiff_requests_in_flight"))
    return float(line.split()[-1])


# What ``body_kernels.warm`` leaves behind, printed by the process that ran it: how many
# compiled loops the module holds and the names of those without a float32 signature.
WARM_CHECK = (
    "import numba\nfrom model import body_kernels as k\nk.warm()\n"
    "loops = [v for v in vars(k).values() if hasattr(v, 'signatures')]\n"
    "cold = [f.__name__ for f in loops if not any(numba.float32[:, :, ::1] in s"
    " or numba.float32[:, ::1] in s or numba.float32[::1] in s for s in f.signatures)]\n"
    "print(len(loops), cold)\n")
# Per checkout: WARM_CHECK's output when its compile found the cache empty, else None.
_COMPILED: dict[Path, str | None] = {}


def compile_geometry_loops(root: Path = ROOT) -> str | None:
    """Fill numba's cache for the checkout at ``root`` once per test session (a process of
    its own, as the service's ``body_kernels.warm``), so that the first service a fresh clone
    starts reads its loops from the cache (about 1 s) instead of compiling them inside its
    readiness wait (20-50 s on 2 busy cores).

    Returns what the compiling process printed (``WARM_CHECK``) when the cache held none of
    the loops, so every loop was compiled there (``tests/test_body.py`` checks it), else None.
    """
    if root not in _COMPILED:
        cached = os.environ.get("NUMBA_CACHE_DIR")
        index = (Path(cached).glob("**/body_kernels.*.nbi") if cached
                 else (root / "model" / "__pycache__").glob("body_kernels.*.nbi"))
        cold = next(index, None) is None
        out = subprocess.run([sys.executable, "-c", WARM_CHECK], cwd=root, check=True,
                             timeout=600, capture_output=True, text=True).stdout
        _COMPILED[root] = out if cold else None
    return _COMPILED[root]


class Service:
    """``python -m service`` on free ports with tiny checkpoints (``env`` overrides any
    setting); ``root``: the checkout it runs from (default this one; ``bench.code_ab``
    runs an earlier revision beside it)."""

    def __init__(self, tmp: Path, *, root: Path = ROOT, **env: str) -> None:
        tmp.mkdir(parents=True, exist_ok=True)
        compile_geometry_loops(root)
        self.http_port, self.grpc_port = free_port(), free_port()
        self.env = {**os.environ, "INTERDIFF_HOST": "127.0.0.1",
                    "INTERDIFF_HTTP_PORT": str(self.http_port),
                    "INTERDIFF_GRPC_PORT": str(self.grpc_port),
                    "INTERDIFF_OBJECT_DIR": str(tmp / "objects"),
                    "INTERDIFF_TORCH_THREADS": "1",
                    "INTERDIFF_DIFFUSION_CHECKPOINT": str(tiny_checkpoint(tmp / "tiny.pt")),
                    "INTERDIFF_CORRECTOR_CHECKPOINT": str(tiny_corrector(tmp / "corr.pt")),
                    "INTERDIFF_HORIZON_CHECKPOINT": str(tiny_direct(tmp / "direct.pt")),
                    "INTERDIFF_SDF_RESOLUTION": "24", "INTERDIFF_SURFACE_POINTS": "512",
                    **env}
        self.log = open(tmp / f"service-{self.http_port}.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=root, env=self.env,
                                     stdout=self.log, stderr=subprocess.STDOUT)
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.grpc_target = f"127.0.0.1:{self.grpc_port}"

    def wait_ready(self, timeout: float = 120) -> Service:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited with {self.proc.returncode}: "
                                   f"{Path(self.log.name).read_text()[-3000:]}")
            try:
                if httpx.get(f"{self.url}/v2/health/ready", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(Path(self.log.name).read_text()[-3000:])

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                # Its threads' stacks into its log first (service/__main__.py), so that a
                # service that did not stop says where it was.
                self.proc.send_signal(signal.SIGUSR1)
                time.sleep(1)
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode


class RedisServer:
    """A throwaway redis-server on its own port: no persistence, or ``config`` (a redis.conf,
    such as the compose file's) with its data in ``data_dir`` and a ``password``."""

    def __init__(self, port: int | None = None, config: Path | None = None,
                 data_dir: Path | None = None, password: str | None = None) -> None:
        self.port = port or free_port()
        self.config, self.data_dir, self.password = config, data_dir, password
        self.proc: subprocess.Popen | None = None

    def start(self) -> RedisServer:
        exe = shutil.which("redis-server")
        if exe is None:
            raise RuntimeError("redis-server is not installed")
        if self.config is None:
            args = [exe, "--save", "", "--appendonly", "no"]
        else:
            args = [exe, str(self.config), "--dir", str(self.data_dir)]
        args += ["--port", str(self.port), "--bind", "127.0.0.1"]
        if self.password:
            args += ["--requirepass", self.password]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        import redis

        client = redis.Redis(port=self.port, password=self.password)
        for _ in range(100):
            try:
                client.ping()
                return self
            except redis.ConnectionError:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not start")

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)
            self.proc = None

    @property
    def url(self) -> str:
        auth = f":{self.password}@" if self.password else ""
        return f"redis://{auth}127.0.0.1:{self.port}/0"
