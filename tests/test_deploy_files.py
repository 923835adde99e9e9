"""The deployment files: image, entrypoint, compose, Kubernetes and systemd (deploy/).

Every file is parsed and the fields that make a run work are checked: one image for both
roles, the commands each role runs, the Zenoh port, the volumes, where the secret is
mounted (and that it is never a value in a file), replicas and resource requests.  Where
the schema checkers of the test extra are installed (``kubernetes-validate``, and
``check-jsonschema`` with its copy of the compose specification's schema) the files are
also checked against the schemas; ``kubectl kustomize`` and ``systemd-analyze verify``
run where those programs exist.  The entrypoint runs with stand-in programs that print
the command line it builds.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ENTRYPOINT = DEPLOY / "container" / "poet-entrypoint"
IMAGE_USER = 10001
ZENOH_PORT = 7447


def _dockerfile() -> dict[str, list[str]]:
    """The final stage's instructions, by name (continuation lines joined)."""
    text = (DEPLOY / "container" / "Dockerfile").read_text().replace("\\\n", " ")
    final = text.rsplit("\nFROM ", 1)[1]
    instructions: dict[str, list[str]] = {}
    for line in final.splitlines()[1:]:
        if line.strip() and not line.startswith("#"):
            name, _, rest = line.strip().partition(" ")
            instructions.setdefault(name, []).append(rest.strip())
    return instructions


def _kubernetes() -> dict[str, dict]:
    documents = {}
    for name in ("coordinator.yaml", "workers.yaml"):
        for document in yaml.safe_load_all((DEPLOY / "kubernetes" / name).read_text()):
            documents[document["kind"]] = document
    return documents


def _compose() -> dict:
    return yaml.safe_load((DEPLOY / "compose" / "compose.yaml").read_text())


# ---------------------------------------------------------------- the image


def test_image_runs_as_its_own_user_with_volumes_an_entrypoint_and_a_health_check() -> None:
    final = _dockerfile()
    assert final["USER"] == [f"{IMAGE_USER}:{IMAGE_USER}"]
    assert final["ENTRYPOINT"] == ['["poet-entrypoint"]']
    assert final["HEALTHCHECK"][0].endswith('CMD ["poet-entrypoint", "health"]')
    assert final["VOLUME"] == ['["/var/lib/poet", "/var/cache/poet"]']
    assert "POET_CACHE_DIR=/var/cache/poet" in final["ENV"][0]
    assert "POET_SECRET_FILE=/run/secrets/poet-secret" in final["ENV"][0]
    assert final["EXPOSE"] == [str(ZENOH_PORT)]
    assert not any("POET_SECRET=" in env for env in final["ENV"])  # no secret in the image


def test_the_lock_pins_every_dependency_the_package_needs() -> None:
    lines = (DEPLOY / "container" / "requirements.lock").read_text().splitlines()
    pins = dict(line.split("==") for line in lines if line and not line.startswith("#"))
    assert all(re.fullmatch(r"\d+(\.\d+)*", version) for version in pins.values()), pins

    def name(text: str) -> str:
        return re.split(r"[\s<>=!~\[;]", text, maxsplit=1)[0].lower().replace("_", "-")

    pinned = {name(package) for package in pins}
    needed = {name(req) for req in importlib.metadata.requires("poet-zenoh") if "extra ==" not in req}
    assert needed <= pinned, needed - pinned
    assert "box2d" in pinned  # gymnasium[box2d]'s extra, which the walker needs


# ---------------------------------------------------------------- the entrypoint


def _entrypoint(tmp_path: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    """Run the entrypoint with stand-in programs that print their command line, a word a line."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    for program in ("poet-coordinator", "poet-worker"):
        stand_in = bin_dir / program
        stand_in.write_text(f'#!/bin/sh\nprintf "%s\\n" {program} "$@"\n')
        stand_in.chmod(0o755)
    clean = {key: value for key, value in os.environ.items() if not key.startswith("POET_")}
    return subprocess.run(
        ["sh", str(ENTRYPOINT), *args],
        env={**clean, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", **env},
        capture_output=True,
        text=True,
        timeout=30,
    )


def test_entrypoint_turns_the_environment_into_flags(tmp_path: Path) -> None:
    tls = tmp_path / "tls"
    tls.mkdir()
    for file in ("ca.pem", "coordinator.pem", "coordinator.key", "worker.pem", "worker.key"):
        (tls / file).write_text("")
    coordinator = _entrypoint(tmp_path, "coordinator", "--preset", "paper")
    assert coordinator.stdout.splitlines() == [
        *("poet-coordinator", "--db", "/var/lib/poet/run.sqlite", "--listen", f"tcp/0.0.0.0:{ZENOH_PORT}"),
        *("--local-workers", "0", "--preset", "paper"),
    ]
    worker = _entrypoint(
        tmp_path,
        "worker",
        POET_CONNECT="tls/c:1",
        POET_PROCESSES="4",
        POET_TLS_DIR=str(tls),
        POET_NAMESPACE="p/x",
    )
    assert worker.stdout.splitlines() == [
        *("poet-worker", "--connect", "tls/c:1", "--processes", "4"),
        *("--tls-ca", f"{tls}/ca.pem", "--tls-cert", f"{tls}/worker.pem", "--tls-key", f"{tls}/worker.key"),
        *("--namespace", "p/x"),
    ]
    mutual = _entrypoint(tmp_path, "coordinator", POET_TLS_DIR=str(tls), POET_LISTEN="tls/0.0.0.0:9")
    assert mutual.stdout.splitlines()[5:] == [
        *("--local-workers", "0", "--tls-ca", f"{tls}/ca.pem"),
        *("--tls-cert", f"{tls}/coordinator.pem", "--tls-key", f"{tls}/coordinator.key"),
    ]
    spaced = tmp_path / "a folder"  # a path with a space stays one argument
    shutil.copytree(tls, spaced)
    words = _entrypoint(
        tmp_path, "worker", POET_CONNECT="tcp/c:1", POET_TLS_DIR=str(spaced)
    ).stdout.splitlines()
    assert words[words.index("--tls-key") + 1] == f"{spaced}/worker.key"


@pytest.mark.parametrize(
    ("args", "env", "message"),
    [
        ((), {}, "poet-entrypoint: usage: poet-entrypoint coordinator|worker|health [FLAGS...]"),
        (("router",), {}, "poet-entrypoint: unknown role 'router': coordinator, worker or health"),
        (
            ("worker",),
            {},
            "poet-entrypoint: worker: set POET_CONNECT to the coordinator's endpoint, "
            "e.g. tcp/coordinator:7447",
        ),
        (
            ("worker",),
            {"POET_CONNECT": "tcp/c:1", "POET_TLS_DIR": "/nonexistent"},
            "poet-entrypoint: POET_TLS_DIR=/nonexistent has no readable ca.pem",
        ),
    ],
)
def test_entrypoint_refuses_a_bad_setting_in_one_line(
    tmp_path: Path, args: tuple[str, ...], env: dict[str, str], message: str
) -> None:
    done = _entrypoint(tmp_path, *args, **env)
    assert (done.returncode, done.stdout, done.stderr.splitlines()) == (2, "", [message])


# ---------------------------------------------------------------- Kubernetes


def _container(workload: dict) -> dict:
    (container,) = workload["spec"]["template"]["spec"]["containers"]
    return container


def _env(container: dict) -> dict[str, dict]:
    return {item["name"]: item for item in container["env"]}


def _mount_of(workload: dict, path: str) -> tuple[dict, dict]:
    """The volume mount holding ``path`` and its volume."""
    container, spec = _container(workload), workload["spec"]["template"]["spec"]
    (mount,) = [m for m in container["volumeMounts"] if path.startswith(m["mountPath"].rstrip("/") + "/")]
    volumes = {v["name"]: v for v in spec.get("volumes", [])}
    return mount, volumes.get(mount["name"], {})


def test_kubernetes_coordinator_is_one_stateful_replica_behind_a_service() -> None:
    docs = _kubernetes()
    service, coordinator = docs["Service"], docs["StatefulSet"]
    assert coordinator["spec"]["replicas"] == 1
    assert coordinator["spec"]["serviceName"] == service["metadata"]["name"]
    labels = coordinator["spec"]["template"]["metadata"]["labels"]
    assert service["spec"]["selector"].items() <= labels.items()
    (port,) = service["spec"]["ports"]
    container = _container(coordinator)
    assert port["port"] == ZENOH_PORT
    assert {"name": port["targetPort"], "containerPort": ZENOH_PORT, "protocol": "TCP"} in container["ports"]
    assert container["args"][0] == "coordinator"
    (claim,) = coordinator["spec"]["volumeClaimTemplates"]
    db = [m for m in container["volumeMounts"] if m["name"] == claim["metadata"]["name"]]
    assert db == [{"name": claim["metadata"]["name"], "mountPath": "/var/lib/poet"}]
    assert _env(container)["POET_LISTEN"]["value"] == f"tls/0.0.0.0:{ZENOH_PORT}"
    assert container["readinessProbe"]["tcpSocket"]["port"] == port["targetPort"]


def test_kubernetes_workers_reach_the_service_and_run_a_process_per_requested_cpu() -> None:
    docs = _kubernetes()
    service, workers, coordinator = docs["Service"], docs["Deployment"], docs["StatefulSet"]
    container = _container(workers)
    assert container["image"] == _container(coordinator)["image"]
    assert container["args"] == ["worker"]
    env = _env(container)
    assert env["POET_CONNECT"]["value"] == f"tls/{service['metadata']['name']}:{ZENOH_PORT}"
    processes = env["POET_PROCESSES"]["valueFrom"]["resourceFieldRef"]
    assert (processes["resource"], processes["divisor"]) == ("requests.cpu", "1")
    assert container["resources"]["requests"]["cpu"] == container["resources"]["limits"]["cpu"]
    assert workers["spec"]["replicas"] >= 1


@pytest.mark.parametrize("kind", ["StatefulSet", "Deployment"])
def test_kubernetes_secrets_are_mounted_read_only_never_written_out(kind: str) -> None:
    workload = _kubernetes()[kind]
    container = _container(workload)
    env = _env(container)
    assert "POET_SECRET" not in env  # only ever a file's path
    assert all(e["value"].startswith("/etc/poet/") for name, e in env.items() if "SECRET" in name)
    mount, volume = _mount_of(workload, env["POET_SECRET_FILE"]["value"])
    assert mount["readOnly"] is True
    assert volume["secret"]["secretName"] == "poet-run" and volume["secret"]["defaultMode"] == 0o400
    tls_mount, tls_volume = _mount_of(workload, env["POET_TLS_DIR"]["value"] + "/ca.pem")
    assert tls_mount["readOnly"] is True and tls_volume["secret"]["secretName"].startswith("poet-tls-")
    assert "resources" in container and container["resources"]["requests"]["cpu"]
    security = workload["spec"]["template"]["spec"]["securityContext"]
    assert (security["runAsNonRoot"], security["runAsUser"], security["fsGroup"]) == (
        True,
        IMAGE_USER,
        IMAGE_USER,
    )
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    assert _mount_of(workload, "/var/cache/poet/table")[0]["mountPath"] == "/var/cache/poet"
    assert _mount_of(workload, "/tmp/x")[1]["emptyDir"]["medium"] == "Memory"


@pytest.mark.skipif(
    importlib.util.find_spec("kubernetes_validate") is None, reason="kubernetes-validate not installed"
)
def test_kubernetes_manifests_match_the_api_schema() -> None:
    import kubernetes_validate

    for document in _kubernetes().values():
        kubernetes_validate.validate(document, "1.32", strict=True)
    broken = _kubernetes()["Deployment"]
    _container(broken)["resource"] = _container(broken).pop("resources")  # a typo the API would drop
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, "1.32", strict=True)


@pytest.mark.skipif(shutil.which("kubectl") is None, reason="kubectl not installed")
def test_kustomization_renders_both_workloads() -> None:
    done = subprocess.run(
        ["kubectl", "kustomize", str(DEPLOY / "kubernetes")], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    kinds = sorted(doc["kind"] for doc in yaml.safe_load_all(done.stdout))
    assert kinds == ["Deployment", "Service", "StatefulSet"]
    assert "image: poet-zenoh:0.1.0" in done.stdout


# ---------------------------------------------------------------- compose


def test_compose_runs_one_image_and_scales_its_workers() -> None:
    compose = _compose()
    coordinator, worker = compose["services"]["coordinator"], compose["services"]["worker"]
    assert coordinator["image"] == worker["image"]
    assert coordinator["build"]["dockerfile"] == "deploy/container/Dockerfile"
    assert coordinator["command"][0] == "coordinator" and worker["command"] == ["worker"]
    assert worker["environment"]["POET_CONNECT"] == f"tcp/coordinator:{ZENOH_PORT}"
    assert coordinator["environment"]["POET_LISTEN"] == f"tcp/0.0.0.0:{ZENOH_PORT}"
    # --scale worker=N needs workers with no fixed name and no host port.
    assert "container_name" not in worker and "ports" not in worker
    assert "ports" not in coordinator  # nothing published on the host
    assert worker["depends_on"]["coordinator"]["condition"] == "service_healthy"
    assert "run:/var/lib/poet" in coordinator["volumes"] and "cache:/var/cache/poet" in coordinator["volumes"]
    assert "cache:/var/cache/poet" in worker["volumes"]
    assert set(compose["volumes"]) == {"run", "cache"}


def test_compose_passes_the_secret_as_a_compose_secret() -> None:
    compose = _compose()
    (source,) = compose["secrets"]
    assert set(compose["secrets"][source]) == {"file"}
    image_secret = dict(e.split("=", 1) for e in _dockerfile()["ENV"][0].split())["POET_SECRET_FILE"]
    for service in compose["services"].values():
        assert service["secrets"] == [{"source": source, "target": Path(image_secret).name}]
        assert not any("SECRET" in key for key in service.get("environment", {}))


@pytest.mark.skipif(
    importlib.util.find_spec("check_jsonschema") is None, reason="check-jsonschema not installed"
)
def test_compose_file_matches_the_compose_specification(tmp_path: Path) -> None:
    def check(path: Path) -> subprocess.CompletedProcess:
        command = [
            sys.executable,
            "-m",
            "check_jsonschema",
            "--builtin-schema",
            "vendor.compose-spec",
            str(path),
        ]
        return subprocess.run(command, capture_output=True, text=True, timeout=60)

    done = check(DEPLOY / "compose" / "compose.yaml")
    assert done.returncode == 0, done.stdout + done.stderr
    broken = _compose()
    broken["services"]["worker"]["depends_on"]["coordinator"]["condition"] = "healthy"
    (tmp_path / "broken.yaml").write_text(yaml.safe_dump(broken))
    assert check(tmp_path / "broken.yaml").returncode == 1


# ---------------------------------------------------------------- systemd


def _unit(name: str) -> dict[str, list[str]]:
    """A unit's [Service] settings, each with all its values (continuation lines joined)."""
    text = (DEPLOY / name).read_text().replace("\\\n", " ")
    service = text.split("[Service]", 1)[1].split("\n[", 1)[0]
    settings: dict[str, list[str]] = {}
    for line in service.splitlines():
        if "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            settings.setdefault(key, []).append(value)
    return settings


def test_worker_unit_restarts_unless_refused_for_good() -> None:
    worker = _unit("poet-worker.service")
    assert worker["Restart"] == ["always"]
    assert set(worker["RestartPreventExitStatus"][0].split()) == {"2", "3"}
    credentials = dict(value.split(":", 1) for value in worker["LoadCredential"])
    assert credentials["poet-secret"] == "/etc/poet/run.secret"
    assert "POET_SECRET_FILE=%d/poet-secret" in worker["Environment"]
    command = worker["ExecStart"][0].split()
    for flag, file in (("--tls-ca", "ca.pem"), ("--tls-cert", "worker.pem"), ("--tls-key", "worker.key")):
        assert command[command.index(flag) + 1] == f"%d/{file}" and file in credentials
    assert not any("--secret-file" in value or "POET_SECRET=" in value for value in worker["ExecStart"])


def test_coordinator_unit_listens_over_mutual_tls_with_its_credentials() -> None:
    coordinator = _unit("poet-coordinator.service")
    assert coordinator["Restart"] == ["on-failure"] and coordinator["RestartPreventExitStatus"] == ["2"]
    credentials = dict(value.split(":", 1) for value in coordinator["LoadCredential"])
    command = coordinator["ExecStart"][0].split()
    assert command[command.index("--listen") + 1].startswith("tls/")
    for flag in ("--tls-cert", "--tls-key", "--tls-ca"):
        assert command[command.index(flag) + 1].removeprefix("%d/") in credentials


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
@pytest.mark.parametrize("name", ["poet-worker.service", "poet-coordinator.service"])
def test_units_pass_systemd_analyze_verify(tmp_path: Path, name: str) -> None:
    """The unit as systemd reads it, with its venv path pointing at this one (which must exist)."""
    unit = tmp_path / name
    unit.write_text(
        (DEPLOY / name).read_text().replace("/srv/poet/venv/bin", str(Path(sys.executable).parent))
    )
    done = subprocess.run(
        ["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0 and name not in done.stderr, done.stderr
