"""What can be checked of the containers without a Docker engine."""

import os
import subprocess

import yaml

from tests.servers import ROOT, free_port, tiny_checkpoint


def test_compose_file():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    svc, rds = compose["services"]["interdiff"], compose["services"]["redis"]
    # The service reaches Redis by the password compose gives Redis itself.
    assert svc["environment"]["INTERDIFF_REDIS_URL"] == "redis://:${REDIS_PASSWORD}@redis:6379/0"
    assert "--requirepass" in " ".join(rds["command"])
    assert svc["depends_on"]["redis"]["condition"] == "service_healthy"
    assert "healthcheck" in svc and "healthcheck" in rds
    conf = (ROOT / "docker" / "redis.conf").read_text()
    assert "appendonly yes" in conf  # persistence on: registered objects survive restarts
    assert "maxmemory 512mb" in conf and "maxmemory-policy noeviction" in conf
    assert "protected-mode no" not in conf
    assert any(v.endswith(":/data") for v in rds["volumes"])


def test_dockerfile_basics():
    text = (ROOT / "Dockerfile").read_text()
    assert "torch==2.13.0" in text and "whl/cpu" in text
    assert "USER interdiff" in text and "HEALTHCHECK" in text
    assert "docker/entrypoint.sh" in text
    assert "ARG BASE=" in text and "FROM ${BASE} AS build" in text  # a base of one's own
    assert "org.opencontainers.image.revision" in text
    # Dependencies are installed from the lock before any code is copied.
    assert text.index("requirements.lock") < text.index("COPY model")
    assert "INTERDIFF_HTTP_PORT', '8000'" in text  # the health check follows the settings
    assert "8000/v2/health" not in text
    ignore = (ROOT / ".dockerignore").read_text().splitlines()
    assert ignore[1] == "*" and "!.venv" not in ignore  # an allow-list: no venv, no runs


def _requirement_names(lines) -> set[str]:
    import re

    return {re.split(r"[<>=\[; ]", line.strip(), maxsplit=1)[0].lower().replace("_", "-")
            for line in lines if line.strip() and not line.strip().startswith("#")}


def test_lock_files_pin_every_dependency():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    client = tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())["project"]
    runtime = _requirement_names((ROOT / "requirements.lock").read_text().splitlines())
    dev = _requirement_names((ROOT / "requirements-dev.lock").read_text().splitlines())
    assert _requirement_names(project["dependencies"]) <= runtime
    extras = [d for ds in (project["optional-dependencies"].values(),
                           client["optional-dependencies"].values()) for group in ds
              for d in group]
    assert _requirement_names(project["dependencies"] + client["dependencies"] + extras) <= dev
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        if line and not line.startswith(" ") and not line.startswith("#"):
            assert "==" in line, line  # every line an exact pin


def _entrypoint(env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(["sh", str(ROOT / "docker" / "entrypoint.sh"), "check"], cwd=ROOT,
                          env={**os.environ, **env}, capture_output=True, text=True, timeout=60)


def test_entrypoint_checks_run_outside_a_container(tmp_path, redis_url):
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt")
    ok = _entrypoint({"INTERDIFF_DIFFUSION_CHECKPOINT": str(ckpt),
                      "INTERDIFF_REDIS_URL": redis_url})
    assert ok.returncode == 0, ok.stderr
    assert "entrypoint: ok" in ok.stdout
    missing = _entrypoint({"INTERDIFF_DIFFUSION_CHECKPOINT": str(tmp_path / "none.pt")})
    assert missing.returncode != 0 and "not found" in missing.stderr
    down = _entrypoint({"INTERDIFF_DIFFUSION_CHECKPOINT": str(ckpt),
                        "INTERDIFF_REDIS_URL": f"redis://127.0.0.1:{free_port()}/0",
                        "INTERDIFF_REDIS_WAIT_S": "1"})
    assert down.returncode != 0 and "did not answer" in down.stderr
