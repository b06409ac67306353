"""Static checks of the cluster deployment files: the Kubernetes manifests against the API schemas
(kubernetes-validate, strict), HAProxy's own config check, and the compose file's structure (no
Docker engine or cluster runs here)."""
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "deploy" / "k8s" / "dsmloc.yaml"


def _settings_env() -> set[str]:
    from service.settings import Settings

    return {f"DSMLOC_{n.upper()}" for n in Settings.model_fields} | {
        "AWS_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_REGION"}


def test_kubernetes_manifests_pass_schema_validation():
    exe = Path(sys.executable).parent / "kubernetes-validate"
    assert exe.exists(), "kubernetes-validate is not installed (the test extra has it)"
    out = subprocess.run([str(exe), "--strict", str(K8S)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.count("passed") + out.stderr.count("passed") == 5


def test_kubernetes_deployment_probes_hpa_and_settings():
    docs = {d["kind"]: d for d in yaml.safe_load_all(K8S.read_text())}
    assert set(docs) == {"ConfigMap", "Secret", "Deployment", "Service", "HorizontalPodAutoscaler"}
    c = docs["Deployment"]["spec"]["template"]["spec"]["containers"][0]
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert {e.get("configMapRef", e.get("secretRef"))["name"] for e in c["envFrom"]} == {"dsmloc-config",
                                                                                         "dsmloc-secrets"}
    assert c["resources"]["requests"]["cpu"]    # the HPA's utilisation is relative to the request
    hpa = docs["HorizontalPodAutoscaler"]["spec"]
    assert hpa["scaleTargetRef"]["name"] == docs["Deployment"]["metadata"]["name"]
    assert hpa["metrics"][0]["resource"]["name"] == "cpu" and hpa["minReplicas"] >= 2
    svc = docs["Service"]["spec"]
    assert svc["selector"] == docs["Deployment"]["spec"]["selector"]["matchLabels"]
    keys = set(docs["ConfigMap"]["data"]) | set(docs["Secret"]["stringData"])
    assert keys <= _settings_env(), keys - _settings_env()
    assert {"DSMLOC_DATABASE_URL", "DSMLOC_OBJECT_STORE", "AWS_SECRET_ACCESS_KEY"} <= keys
    assert not set(docs["ConfigMap"]["data"]) & {"DSMLOC_DATABASE_URL", "AWS_SECRET_ACCESS_KEY"}  # secrets stay secret


def test_compose_cluster_file_has_database_s3_two_replicas_and_a_balancer():
    doc = yaml.safe_load((ROOT / "docker-compose.cluster.yml").read_text())
    svc = doc["services"]
    assert set(svc) == {"postgres", "seaweedfs", "dsmloc-a", "dsmloc-b", "lb"}
    assert svc["postgres"]["image"].startswith("postgres:15") and "-s3" in svc["seaweedfs"]["command"]
    for name in ("dsmloc-a", "dsmloc-b"):
        env = svc[name]["environment"]
        assert env["DSMLOC_DATABASE_URL"].startswith("postgresql://") and env["DSMLOC_OBJECT_STORE"].startswith("s3://")
        assert set(env) <= _settings_env(), set(env) - _settings_env()
        assert svc[name]["healthcheck"]["test"][-1].count("/healthz") == 1
    assert svc["dsmloc-a"]["volumes"] != svc["dsmloc-b"]["volumes"]     # each replica its own cache
    assert "./deploy/haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro" in svc["lb"]["volumes"]
    cfg = (ROOT / "deploy" / "haproxy.cfg").read_text()
    assert "balance hdr(X-Sequence-ID)" in cfg and "server dsmloc-a dsmloc-a:8000" in cfg and \
        "server dsmloc-b dsmloc-b:8000" in cfg


def test_haproxy_accepts_the_configuration():
    exe = shutil.which("haproxy") or "/usr/sbin/haproxy"
    assert Path(exe).exists(), "haproxy is not installed (apt-get install haproxy; .ci/run does)"
    out = subprocess.run([exe, "-c", "-f", str(ROOT / "deploy" / "haproxy.cfg")], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
