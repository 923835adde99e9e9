"""A run across hosts: coordinator and workers in network namespaces, over mutual TLS, with intruders.

One run with the coordinator on its own host (``10.77.n.1``, no local workers) and two
worker hosts on a bridge, every link TLS with client certificates.  During the run two
more hosts try to join: one without the secret (``--insecure``), one with the secret but a
certificate from another CA.  Once iteration 2 is committed, the second worker host's link
goes down; its jobs must go to the other worker after Zenoh's link lease.  The run's
``state_digest`` must equal that of the same run on loopback with two local workers.

Every host runs the container image's entrypoint (``deploy/container/poet-entrypoint``)
with the settings the Kubernetes manifests give it: the secret in a file named by
``POET_SECRET_FILE`` (made beforehand, as an orchestrator's secret is), the TLS files in
``POET_TLS_DIR`` under the names the manifests mount, the endpoints in ``POET_LISTEN`` and
``POET_CONNECT``.  So this is the test the image's roles would pass on real hosts.

Needs root and working ``ip netns``; skipped otherwise.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from netns import Hosts, netns_problem
from small_run import SMALL_RUN  # every part of POET within a few seconds

from coordinator.status import status
from coordinator.storage import RunStore
from poet_zenoh.testing import free_endpoint, make_certificates
from protocol.credentials import new_secret

_PROBLEM = netns_problem()
if _PROBLEM is not None:
    pytest.skip(f"multi-host tests: {_PROBLEM}", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[1]
ENTRYPOINT = ROOT / "deploy" / "container" / "poet-entrypoint"
ITERATIONS = 8
CUT_AT = 2  # the second worker host loses its link once this iteration is committed
PORT = 7447
RUN_TIMEOUT_S = 120
CONNECTED = re.compile(r"poet-worker (\S+): connected to the coordinator")
CANNOT_REACH = "cannot reach the coordinator"


def _env(cache: Path) -> dict[str, str]:
    return {**os.environ, "POET_CACHE_DIR": str(cache)}


def _role_env(cache: Path, **settings: str) -> dict[str, str]:
    """The entrypoint's environment: the settings, this venv's programs first on PATH, no stray POET_*."""
    env = {key: value for key, value in _env(cache).items() if not key.startswith("POET_")}
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]])
    return {**env, "PATH": path, "POET_CACHE_DIR": str(cache), **settings}


def _tls_dir(directory: Path, ca: str, role: str, certificate: tuple[str, str]) -> str:
    """A folder as the manifests mount one: ca.pem, ROLE.pem, ROLE.key."""
    directory.mkdir(mode=0o700)
    shutil.copy(ca, directory / "ca.pem")
    shutil.copy(certificate[0], directory / f"{role}.pem")
    shutil.copy(certificate[1], directory / f"{role}.key")
    return str(directory)


def _coordinator_command(db: Path, listen: str, namespace: str, *extra: str) -> list[str]:
    return [
        *(sys.executable, "-m", "coordinator", "--db", str(db), "--listen", listen),
        *("--namespace", namespace, "--iterations", str(ITERATIONS), *SMALL_RUN, *extra),
    ]


def _committed(db: Path) -> int | None:
    """The last committed iteration, or None (no database yet, or it is being created)."""
    if not db.exists():
        return None
    try:
        store = RunStore.open(db, readonly=True)
        try:
            return store.last_iteration()
        finally:
            store.close()
    except Exception:  # the file is being created
        return None


def _live(db: Path) -> dict | None:
    """What ``poet status`` shows of the running coordinator (workers, counters), or None."""
    try:
        return status(db)["live"]
    except Exception:  # no database yet, or it is being created
        return None


def _text(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The noise-table cache, one directory for every host (it is a file cache)."""
    return tmp_path_factory.mktemp("noise-cache")


@pytest.fixture(scope="module")
def loopback_digest(tmp_path_factory: pytest.TempPathFactory, cache: Path) -> str:
    """The state digest of the same run on loopback with two local workers."""
    db = tmp_path_factory.mktemp("loopback") / "loopback.sqlite"
    command = _coordinator_command(
        db, free_endpoint(), f"poet/loopback-{os.getpid()}", "--local-workers", "2"
    )
    done = subprocess.run(
        command, cwd=ROOT, env=_env(cache), capture_output=True, text=True, timeout=RUN_TIMEOUT_S
    )
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    assert status(db)["iteration"] == ITERATIONS - 1
    return status(db)["state_digest"]


@dataclass
class NetnsRun:
    """What the multi-host run left and what was seen while it ran."""

    db: Path
    logs: Path
    cut_at: int | None = None  # the last committed iteration when the link went down
    cut_worker: str = ""  # the worker id on the host that was cut off
    max_live_workers: int = 0
    last_live: dict | None = None
    intruders_running_at_end: dict[str, bool] = field(default_factory=dict)

    def log(self, name: str) -> str:
        return _text(self.logs / f"{name}.log")


@pytest.fixture(scope="module")
def netns_run(tmp_path_factory: pytest.TempPathFactory, cache: Path) -> NetnsRun:
    root = tmp_path_factory.mktemp("multihost")
    logs = root / "logs"
    logs.mkdir()
    run = NetnsRun(root / "run.sqlite", logs)
    pid = os.getpid()
    with Hosts(f"poet{pid}", pid % 250 + 1) as hosts:
        coordinator_ip = hosts.hub_address
        ours = make_certificates(root / "ca", names=[coordinator_ip], workers=["w1", "w2", "w3"])
        theirs = make_certificates(root / "other-ca", names=[coordinator_ip], workers=["w4"])
        endpoint = f"tls/{coordinator_ip}:{PORT}"
        namespace = f"poet/multihost-{pid}"
        secret = root / "secrets" / "run.secret"  # the orchestrator's secret, made before the run
        secret.parent.mkdir(mode=0o700)
        secret.write_text(new_secret() + "\n")
        secret.chmod(0o600)
        coordinator = hosts.start(
            hosts.hub,
            ["sh", str(ENTRYPOINT), "coordinator", "--iterations", str(ITERATIONS), *SMALL_RUN],
            logs / "coordinator.log",
            _role_env(
                cache,
                POET_DB=str(run.db),
                POET_LISTEN=endpoint,
                POET_NAMESPACE=namespace,
                POET_SECRET_FILE=str(secret),
                POET_TLS_DIR=_tls_dir(root / "tls-hub", ours.ca, "coordinator", ours.coordinator),
            ),
        )

        def worker(name: str, certificates, *extra: str, **settings: str) -> subprocess.Popen:
            tls = _tls_dir(root / f"tls-{name}", ours.ca, "worker", certificates.worker(name))
            env = _role_env(
                cache, POET_CONNECT=endpoint, POET_PROCESSES="1", POET_NAMESPACE=namespace, POET_TLS_DIR=tls
            )
            command = ["sh", str(ENTRYPOINT), "worker", *extra]
            return hosts.start(hosts.host(name), command, logs / f"{name}.log", {**env, **settings})

        worker("w1", ours, POET_SECRET_FILE=str(secret))
        worker("w2", ours, POET_SECRET_FILE=str(secret))
        intruders = {
            "w3": worker("w3", ours, "--insecure"),  # our CA's certificate, no secret
            "w4": worker("w4", theirs, POET_SECRET_FILE=str(secret)),  # the secret, a foreign certificate
        }
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while coordinator.poll() is None:
            assert time.monotonic() < deadline, f"no end within {RUN_TIMEOUT_S} s:\n{run.log('coordinator')}"
            live = _live(run.db)
            if live is not None:
                run.last_live = live
                run.max_live_workers = max(run.max_live_workers, live["workers"])
            if run.cut_at is None:
                joined = {name: CONNECTED.search(run.log(name)) for name in ("w1", "w2")}
                committed = _committed(run.db)
                if all(joined.values()) and committed is not None and committed >= CUT_AT:
                    hosts.link_down(f"poet{pid}-w2")
                    run.cut_at, run.cut_worker = committed, joined["w2"].group(1)
            try:  # a bounded wait on the coordinator while the database is polled
                coordinator.wait(timeout=0.1)
            except subprocess.TimeoutExpired:
                pass
        assert coordinator.returncode == 0, run.log("coordinator")[-3000:]
        deadline = time.monotonic() + 30
        while not all(CANNOT_REACH in run.log(name) for name in intruders):
            assert time.monotonic() < deadline, {name: run.log(name) for name in intruders}
            try:
                intruders["w3"].wait(timeout=0.1)
            except subprocess.TimeoutExpired:
                pass
        run.intruders_running_at_end = {name: proc.poll() is None for name, proc in intruders.items()}
    return run


def test_workers_on_other_hosts_over_mutual_tls_give_the_loopback_digest(
    netns_run: NetnsRun, loopback_digest: str
) -> None:
    report = status(netns_run.db)
    assert report["iteration"] == ITERATIONS - 1
    assert report["state_digest"] == loopback_digest
    assert report["bans"] == []
    cli = subprocess.run(
        [sys.executable, "-m", "analysis.cli", "status", "--db", str(netns_run.db), "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert json.loads(cli)["state_digest"] == loopback_digest
    for name in ("w1", "w2"):
        assert CONNECTED.search(netns_run.log(name)), netns_run.log(name)
    assert netns_run.max_live_workers == 2, netns_run.last_live


def test_intruders_cannot_join(netns_run: NetnsRun, loopback_digest: str) -> None:
    assert netns_run.intruders_running_at_end == {"w3": True, "w4": True}, (
        "an intruder gave up or was refused"
    )
    for name, credentials in (("w3", "lack of a secret"), ("w4", "TLS certificate")):
        log = netns_run.log(name)
        assert CANNOT_REACH in log and credentials in log, log
        assert not CONNECTED.search(log), log
    # Only the two real workers ever counted: no third session, no ban, no refusal of an intruder.
    assert netns_run.max_live_workers <= 2
    counters = (netns_run.last_live or {}).get("counters", {})
    assert counters.get("workers_joined", 0) <= 2, counters
    assert status(netns_run.db)["state_digest"] == loopback_digest


def test_a_host_cut_off_mid_run_leaves_its_jobs_to_the_other(
    netns_run: NetnsRun, loopback_digest: str
) -> None:
    assert netns_run.cut_at is not None, "the link was never cut"
    assert netns_run.cut_at < ITERATIONS - 1, "the run was over before the link went down"
    coordinator = netns_run.log("coordinator")
    left = re.search(r"workers left: .*\(latest: (\S+), (\d+) jobs re-queued\)", coordinator)
    assert left and left.group(1) == netns_run.cut_worker, coordinator[-3000:]
    assert coordinator.index(left.group(0)) < coordinator.index("reached --iterations")
    assert status(netns_run.db)["state_digest"] == loopback_digest
