"""The Kubernetes manifests (deploy/k8s, issue 13) against the Kubernetes schemas, offline
(kubernetes-validate bundles them), and against the service itself: every port, probe path
and environment variable in them is one the service has."""

import pytest
import yaml

from service.http_app import OPEN_PATHS, create_app
from service.settings import Settings
from tests.servers import ROOT

K8S = ROOT / "deploy" / "k8s"
VERSION = "1.30.0"


def _docs() -> list[dict]:
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    docs = []
    for name in kust["resources"]:
        docs += [d for d in yaml.safe_load_all((K8S / name).read_text()) if d]
    return docs


def _one(kind: str, name: str) -> dict:
    return next(d for d in _docs() if d["kind"] == kind and d["metadata"]["name"] == name)


def test_every_manifest_is_valid_against_the_kubernetes_schemas():
    kv = pytest.importorskip("kubernetes_validate")
    docs = _docs()
    assert {d["kind"] for d in docs} >= {"Deployment", "Service", "HorizontalPodAutoscaler",
                                         "PodDisruptionBudget", "ConfigMap", "Secret",
                                         "StatefulSet"}
    for d in docs:
        kv.validate(d, VERSION, strict=True)  # raises on any schema error or unknown field
    listed = set(yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"])
    assert listed == {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}


def test_ports_probes_and_settings_are_the_services():
    dep = _one("Deployment", "interdiff")
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    config = _one("ConfigMap", "interdiff-settings")["data"]
    env_names = set(config) | {e["name"] for e in c["env"]}
    fields = {f"INTERDIFF_{n.upper()}" for n in Settings.model_fields}
    assert env_names <= fields, env_names - fields
    settings = Settings(**{k.removeprefix("INTERDIFF_").lower(): v for k, v in config.items()})
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": settings.http_port, "grpc": settings.grpc_port}
    svc = _one("Service", "interdiff")
    assert {p["name"]: p["targetPort"] for p in svc["spec"]["ports"]} == {"http": "http",
                                                                          "grpc": "grpc"}
    assert svc["spec"]["selector"] == dep["spec"]["selector"]["matchLabels"]
    routes = {r.path for r in create_app(settings, engine=None).routes}
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        path = c[probe]["httpGet"]["path"]
        assert path in routes and path in OPEN_PATHS  # it exists and needs no API key
    assert c["readinessProbe"]["httpGet"]["path"] == "/v2/health/ready"
    # The pod's grace covers the service's drain and the preStop pause.
    pause = int(c["lifecycle"]["preStop"]["exec"]["command"][-1])
    assert pod["terminationGracePeriodSeconds"] > settings.shutdown_grace_s + pause
    # Memory: the request holds the measured resident size (577 MB peak under 16 clients),
    # the limit that plus a mesh derivation worker's allowance.
    mem = lambda v: int(v.removesuffix("Mi"))  # noqa: E731
    assert mem(c["resources"]["requests"]["memory"]) >= 577 * 1e6 / 2**20
    assert mem(c["resources"]["limits"]["memory"]) >= 577 * 1e6 / 2**20 + \
        settings.derive_memory_mb
    assert pod["securityContext"]["runAsNonRoot"] is True


def test_secrets_and_redis():
    dep = _one("Deployment", "interdiff")
    (c,) = dep["spec"]["template"]["spec"]["containers"]
    from_secret = {e["name"]: e["valueFrom"]["secretKeyRef"] for e in c["env"]}
    secret = _one("Secret", "interdiff-secrets")
    for ref in from_secret.values():
        assert ref["name"] == "interdiff-secrets" and ref["key"] in secret["stringData"]
    assert set(from_secret) == {"INTERDIFF_API_KEYS", "INTERDIFF_REDIS_URL"}
    # Redis runs with the compose file's configuration, one source for both.
    conf = _one("ConfigMap", "interdiff-redis-conf")["data"]["redis.conf"]
    assert conf == (ROOT / "docker" / "redis.conf").read_text()
    redis = _one("StatefulSet", "interdiff-redis")
    assert redis["spec"]["volumeClaimTemplates"][0]["metadata"]["name"] == "data"
    url = secret["stringData"]["redis-url"]
    assert f":{secret['stringData']['redis-password']}@interdiff-redis:6379" in url
    (rc,) = redis["spec"]["template"]["spec"]["containers"]
    assert '--requirepass "$REDIS_PASSWORD"' in rc["command"][-1]
    assert rc["env"] == [{"name": "REDIS_PASSWORD", "valueFrom": {"secretKeyRef": {
        "name": "interdiff-secrets", "key": "redis-password"}}}]
