"""The container image, run with podman: a coordinator container and two worker containers.

They run the small run over podman's private network exactly as compose runs them (the
entrypoint's roles, the secret mounted at /run/secrets/poet-secret, the database and the
noise cache on volumes, user 10001) and must end with the digest of the same run with
two local workers.  The health check must pass once the coordinator listens, and fail
for a worker whose coordinator cannot be reached.

Needs podman and the image built from this tree (README, Running on a cluster); skipped,
saying which is missing, otherwise.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from small_run import ITERATIONS, SMALL_RUN, digest

from protocol.credentials import new_secret

IMAGE = os.environ.get("POET_TEST_IMAGE", "localhost/poet-zenoh:0.1.0")
IMAGE_USER = 10001
RUN_TIMEOUT_S = 240
BUILD = "podman build --format docker -f deploy/container/Dockerfile -t localhost/poet-zenoh:0.1.0 ."


def _podman(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(["podman", *args], capture_output=True, text=True, timeout=timeout)


def _problem() -> str | None:
    """Why the image cannot be run here, or None."""
    if shutil.which("podman") is None:
        return "podman is not installed"
    if _podman("image", "exists", IMAGE).returncode != 0:
        return f"no image {IMAGE}: build it with `{BUILD}`"
    probe = _podman("run", "--rm", "--entrypoint", "true", IMAGE)
    if probe.returncode != 0:
        return f"podman cannot run containers here: {probe.stderr.strip().splitlines()[-1:]}"
    return None


_PROBLEM = _problem()
if _PROBLEM is not None:
    pytest.skip(f"container image: {_PROBLEM}", allow_module_level=True)


class Pod:
    """Containers on one private network, removed (with the network) at the end."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.containers: list[str] = []

    def __enter__(self) -> Pod:
        done = _podman("network", "create", self.name)
        assert done.returncode == 0, done.stderr
        return self

    def run(self, role: str, mounts: dict[Path, str], env: dict[str, str], *args: str) -> str:
        name = f"{self.name}-{role}{len(self.containers)}"
        command = ["run", "--detach", "--name", name, "--network", self.name]
        for source, target in mounts.items():
            command += ["--volume", f"{source}:{target}"]
        for key, value in env.items():
            command += ["--env", f"{key}={value}"]
        done = _podman(*command, IMAGE, role, *args)
        assert done.returncode == 0, done.stderr
        self.containers.append(name)
        return name

    def __exit__(self, *exc: object) -> None:
        for name in self.containers:
            _podman("rm", "--force", "--volumes", "--time", "5", name)
        _podman("network", "rm", "--force", self.name)


def _healthy(container: str) -> bool:
    return _podman("healthcheck", "run", container).returncode == 0


@pytest.fixture
def volumes(tmp_path: Path) -> Iterator[dict[str, Path]]:
    """The run's folder and the noise cache (owned by the image's user), and the secret file."""
    paths = {"run": tmp_path / "run", "cache": tmp_path / "cache", "secrets": tmp_path / "secrets"}
    for name in ("run", "cache"):
        paths[name].mkdir()
        os.chown(paths[name], IMAGE_USER, IMAGE_USER)
    paths["secrets"].mkdir(mode=0o700)
    secret = paths["secrets"] / "run.secret"
    secret.write_text(new_secret() + "\n")
    secret.chmod(0o644)  # as compose mounts it: the folder keeps it private on the host
    paths["secret"] = secret
    yield paths


def test_image_runs_the_small_run_to_the_local_digest(
    volumes: dict[str, Path], full_run: tuple[Path, str]
) -> None:
    assert _podman("image", "inspect", "--format", "{{.Config.User}}", IMAGE).stdout.strip() == (
        f"{IMAGE_USER}:{IMAGE_USER}"
    )
    secret = {volumes["secret"]: "/run/secrets/poet-secret:ro"}
    with Pod(f"poet-test-{os.getpid()}") as pod:
        coordinator = pod.run(
            "coordinator",
            {volumes["run"]: "/var/lib/poet", volumes["cache"]: "/var/cache/poet", **secret},
            {},
            *("--iterations", str(ITERATIONS), *SMALL_RUN),
        )
        deadline = time.monotonic() + 60
        while not _healthy(coordinator):  # it listens once its noise table is built
            assert time.monotonic() < deadline, _podman("logs", coordinator).stderr[-3000:]
        worker_env = {"POET_CONNECT": f"tcp/{coordinator}:7447", "POET_PROCESSES": "1"}
        workers = [
            pod.run("worker", {volumes["cache"]: "/var/cache/poet", **secret}, worker_env) for _ in range(2)
        ]
        waited = _podman("wait", coordinator, timeout=RUN_TIMEOUT_S)
        logs = _podman("logs", coordinator)
        assert waited.stdout.strip() == "0", (logs.stdout + logs.stderr)[-3000:]
        assert "reached --iterations" in logs.stderr
        stray = pod.run("worker", secret, {"POET_CONNECT": "tcp/no-such-coordinator:7447"})
        assert not _healthy(stray)
        for worker in workers:
            stopped = _podman("stop", "--time", "10", worker)
            assert stopped.returncode == 0, stopped.stderr
            code = _podman("inspect", "--format", "{{.State.ExitCode}}", worker).stdout.strip()
            assert code == "0", _podman("logs", worker).stderr[-3000:]
    assert digest(volumes["run"] / "run.sqlite") == digest(full_run[0])
