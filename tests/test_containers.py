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
