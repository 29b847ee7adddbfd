"""deploy/k8s: the manifests parse, validate against the Kubernetes OpenAPI schema (kubernetes-validate, offline, when
installed) and agree with the image and the app: the Dockerfile CMD, real settings, real probe paths, the same sizing
as docker/compose.yaml. No cluster needed."""
from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from tests.conftest import ROOT
from tests.test_deploy import (app_get_paths, check_env, compose_service, dockerfile_cmd, mem_bytes,
                               uvicorn_graceful_timeout)

yaml = pytest.importorskip("yaml")
K8S = ROOT / "deploy" / "k8s"
KINDS = {"Deployment": "apps/v1", "Service": "v1", "HorizontalPodAutoscaler": "autoscaling/v2",
         "PodDisruptionBudget": "policy/v1"}
# oldest and newest schema we check against: policy/v1 PDB and autoscaling/v2 HPA are GA from 1.23 / 1.25 on
SCHEMA_VERSIONS = ("1.25.0", "latest")


def load(path: Path) -> list[dict]:
    docs = [d for d in yaml.safe_load_all(path.read_text()) if d is not None]
    assert docs, f"{path.name} is empty"
    return docs


@pytest.fixture(scope="module")
def kustomization() -> dict:
    (k,) = load(K8S / "kustomization.yaml")
    return k


@pytest.fixture(scope="module")
def objs(kustomization) -> dict[str, dict]:
    """kind -> the one object of that kind, from the files kustomization.yaml lists."""
    out: dict[str, dict] = {}
    for name in kustomization["resources"]:
        for d in load(K8S / name):
            assert d["kind"] not in out, f"two {d['kind']} objects"
            out[d["kind"]] = d
    return out


@pytest.fixture(scope="module")
def container(objs) -> dict:
    (c,) = objs["Deployment"]["spec"]["template"]["spec"]["containers"]
    return c


def cpu_cores(q: str | int | float) -> float:
    s = str(q)
    return float(s[:-1]) / 1000 if s.endswith("m") else float(s)


def env_of(container: dict) -> dict[str, str]:
    assert all("value" in e for e in container.get("env", [])), "plain values only (no valueFrom) so the tests see them"
    return {e["name"]: e["value"] for e in container.get("env", [])}


def port_number(container: dict, port: str | int) -> int:
    if isinstance(port, int):
        return port
    named = {p["name"]: p["containerPort"] for p in container["ports"] if "name" in p}
    assert port in named, f"probe/targetPort {port!r} names no container port"
    return named[port]


def test_kustomization_lists_every_manifest(kustomization):
    assert kustomization["apiVersion"] == "kustomize.config.k8s.io/v1beta1"
    assert kustomization["kind"] == "Kustomization"
    listed = kustomization["resources"]
    assert len(listed) == len(set(listed))
    on_disk = {p.name for p in K8S.glob("*.y*ml")} - {"kustomization.yaml"}
    assert set(listed) == on_disk, f"kustomization.yaml resources {sorted(listed)} vs files {sorted(on_disk)}"
    for name in ("deployment.yaml", "service.yaml", "hpa.yaml", "pdb.yaml"):
        assert name in listed


def test_api_versions_and_kinds(objs):
    assert {k: o["apiVersion"] for k, o in objs.items()} == KINDS
    for o in objs.values():
        assert o["metadata"]["name"] == "diffreg"
        assert "namespace" not in o["metadata"], "leave the namespace to kubectl -n / a kustomize overlay"


@pytest.mark.parametrize("version", SCHEMA_VERSIONS)
def test_openapi_schema(objs, version):
    kv = pytest.importorskip("kubernetes_validate", reason="pip install kubernetes-validate for the schema check")
    from kubernetes_validate.utils import latest_version, validate

    v = latest_version() if version == "latest" else version
    for kind, o in objs.items():
        try:
            validate(o, v, strict=True)   # strict: unknown fields (typos) fail too
        except kv.utils.ValidationError as e:
            pytest.fail(f"{kind} against Kubernetes {v}: {e.message} at {'.'.join(map(str, e.path))}")


def test_selectors_match_pod_labels(objs):
    dep = objs["Deployment"]
    pod_labels = dep["spec"]["template"]["metadata"]["labels"]
    sel = dep["spec"]["selector"]
    assert set(sel) == {"matchLabels"}
    for name, labels in (("Deployment", sel["matchLabels"]), ("Service", objs["Service"]["spec"]["selector"]),
                         ("PodDisruptionBudget", objs["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"])):
        assert labels and labels.items() <= pod_labels.items(), f"{name} selector {labels} misses the pods {pod_labels}"


def test_hpa_targets_the_deployment(objs):
    dep, hpa = objs["Deployment"], objs["HorizontalPodAutoscaler"]
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["apiVersion"], ref["kind"], ref["name"]) == (dep["apiVersion"], "Deployment", dep["metadata"]["name"])
    spec = hpa["spec"]
    assert (spec["minReplicas"], spec["maxReplicas"]) == (2, 8)
    assert dep["spec"]["replicas"] == spec["minReplicas"], "kubectl apply resets replicas: keep it at the HPA minimum"
    (metric,) = spec["metrics"]
    assert metric["type"] == "Resource" and metric["resource"]["name"] == "cpu"
    target = metric["resource"]["target"]
    assert target["type"] == "Utilization" and 0 < target["averageUtilization"] <= 100
    (c,) = dep["spec"]["template"]["spec"]["containers"]
    assert "cpu" in c["resources"]["requests"], "CPU utilisation is relative to the request: set one"


def test_pdb_leaves_a_pod_up(objs):
    spec = objs["PodDisruptionBudget"]["spec"]
    min_replicas = objs["HorizontalPodAutoscaler"]["spec"]["minReplicas"]
    if "maxUnavailable" in spec:
        assert 0 < int(spec["maxUnavailable"]) < min_replicas
    else:
        assert 0 < int(spec["minAvailable"]) < min_replicas, "minAvailable = replicas would block every node drain"


def test_service_routes_to_the_container_port(objs, container):
    (port,) = objs["Service"]["spec"]["ports"]
    assert port_number(container, port["targetPort"]) == 8000


def test_container_runs_the_dockerfile_cmd(container):
    # the image has no ENTRYPOINT, so `command` replaces exactly the CMD
    assert "ENTRYPOINT" not in (ROOT / "docker" / "Dockerfile").read_text()
    assert container["command"] == dockerfile_cmd() and "args" not in container
    cmd = container["command"]
    assert int(cmd[cmd.index("--port") + 1]) in {p["containerPort"] for p in container["ports"]}


def test_image_matches_compose(container, kustomization):
    image, tag = compose_service()["image"].rsplit(":", 1)
    assert container["image"] == image, "the tag lives in kustomization.yaml images:"
    (entry,) = [i for i in kustomization.get("images", []) if i["name"] == container["image"]]
    assert entry["newTag"] == tag, f"kustomization newTag {entry['newTag']} vs compose {tag}"


def test_probes_hit_real_routes(container):
    paths = app_get_paths()
    expect = {"startupProbe": "/readyz", "readinessProbe": "/readyz", "livenessProbe": "/healthz"}
    for probe, path in expect.items():
        get = container[probe]["httpGet"]
        assert get["path"] == path and path in paths, f"{probe} {get['path']} (app serves {sorted(paths)})"
        assert port_number(container, get["port"]) == 8000
    start = container["startupProbe"]
    assert start["periodSeconds"] * start["failureThreshold"] >= 60, "give the model load a minute or more"
    live = container["livenessProbe"]
    assert live["periodSeconds"] * live["failureThreshold"] >= 30, "a restart loop on one slow parse is worse"


def test_prometheus_annotations_point_at_metrics(objs):
    ann = objs["Deployment"]["spec"]["template"]["metadata"].get("annotations", {})
    if ann.get("prometheus.io/scrape") == "true":
        assert ann["prometheus.io/path"] in app_get_paths() and ann["prometheus.io/port"] == "8000"


def test_env_names_are_settings(container, monkeypatch):
    env = env_of(container)
    check_env(env, monkeypatch)
    assert "DIFFREG_MODEL_DIR" not in env or env["DIFFREG_MODEL_DIR"].startswith("/app/artifacts/"), \
        "the image sets DIFFREG_MODEL_DIR (docker/Dockerfile); leave it unset or point inside the image"


def test_resources_consistent_with_ort_threads_and_compose(container, monkeypatch):
    env = env_of(container)
    settings = check_env(env, monkeypatch)
    res = container["resources"]
    cpu_limit = cpu_cores(res["limits"]["cpu"])
    assert "DIFFREG_ORT_THREADS" in env, "the image default (2) would not match the cpu limit"
    # one pod runs max_concurrency registrations at once, each with ort_threads: exactly the cores it may use
    assert settings.max_concurrency * settings.ort_threads == max(1, math.floor(cpu_limit)), \
        f"{settings.max_concurrency} x {settings.ort_threads} ORT threads vs cpu limit {cpu_limit}"
    # Guaranteed QoS: requests = limits (the HPA's utilisation then means the same as the limit)
    for r in ("cpu", "memory"):
        assert res["requests"][r] == res["limits"][r], r
    # the same per-replica sizing as docker/compose.yaml
    svc = compose_service()
    limits = svc["deploy"]["resources"]["limits"]
    assert cpu_limit == float(limits["cpus"])
    assert mem_bytes(res["limits"]["memory"]) == mem_bytes(limits["memory"])
    shared = {k: v for k, v in svc["environment"].items() if k in env}
    assert shared == {k: env[k] for k in shared}, "compose and k8s give the replicas different settings"
    assert set(svc["environment"]) == set(env), "compose and k8s set different variables"


def test_pod_security(objs, container):
    pod = objs["Deployment"]["spec"]["template"]["spec"]
    uid = int(re.search(r"useradd .*--uid (\d+)", (ROOT / "docker" / "Dockerfile").read_text()).group(1))
    psc, csc = pod["securityContext"], container["securityContext"]
    assert psc["runAsNonRoot"] is True and psc["runAsUser"] == uid != 0
    assert psc.get("seccompProfile", {}).get("type") == "RuntimeDefault"
    assert csc["readOnlyRootFilesystem"] is True and csc["allowPrivilegeEscalation"] is False
    assert csc["capabilities"]["drop"] == ["ALL"] and not csc.get("privileged", False)
    assert pod.get("automountServiceAccountToken") is False
    # a read-only root needs a writable /tmp: Starlette spools multipart uploads there
    mounts = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}
    assert "/tmp" in mounts
    (vol,) = [v for v in pod["volumes"] if v["name"] == mounts["/tmp"]]
    assert "emptyDir" in vol


def test_graceful_termination(objs, container):
    pod = objs["Deployment"]["spec"]["template"]["spec"]
    pre = container.get("lifecycle", {}).get("preStop", {})
    sleep = float(pre["exec"]["command"][-1]) if pre.get("exec", {}).get("command", [""])[0] == "sleep" else 0.0
    drain = uvicorn_graceful_timeout()
    grace = pod["terminationGracePeriodSeconds"]
    assert drain is None or grace > sleep + drain, \
        f"terminationGracePeriodSeconds {grace} <= preStop {sleep}s + uvicorn drain {drain}s: SIGKILL mid-request"
    rolling = objs["Deployment"]["spec"]["strategy"]["rollingUpdate"]
    assert rolling["maxUnavailable"] == 0, "roll out without dropping below the ready replicas"
