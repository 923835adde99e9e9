"""Network namespaces as separate hosts on one private subnet, for multi-host tests (root only).

``Hosts`` makes a hub namespace holding a bridge and the hub's own address (``.1``), and
for each further host a namespace whose ``eth0`` is one end of a veth pair; the other end
sits in the hub's namespace, enslaved to the bridge.  Every link is created inside the
namespaces (never in the caller's), so nothing touches the real network and parallel
runs with different names cannot clash.  ``close`` kills every process started with
``start`` (its whole process group), then whatever else still runs in the namespaces,
then deletes them, which removes their links and the bridge.
"""

from __future__ import annotations

import os
import signal
import subprocess
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import IO


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def _must(*args: str) -> None:
    done = _ip(*args)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")


def netns_problem() -> str | None:
    """Why network namespaces cannot be used here, or None when they work."""
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    name = f"poet-probe-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    try:
        done = _ip("netns", "add", name)
    except (OSError, subprocess.SubprocessError) as error:
        return f"cannot run ip netns ({error})"
    if done.returncode != 0:
        return f"ip netns add does not work here: {done.stderr.strip()}"
    try:
        up = _ip("-n", name, "link", "set", "lo", "up")
        if up.returncode != 0:
            return f"ip -n NS link does not work here: {up.stderr.strip()}"
        return None
    finally:
        _ip("netns", "del", name)


class Hosts:
    """A hub host and named hosts on ``10.77.<subnet>.0/24``; use as a context manager."""

    def __init__(self, prefix: str, subnet: int) -> None:
        self.prefix = prefix
        self.subnet = subnet
        self.hub = f"{prefix}-hub"
        self.namespaces: list[str] = []
        self.addresses: dict[str, str] = {}
        self.processes: list[subprocess.Popen] = []
        self._logs: list[IO] = []

    def __enter__(self) -> Hosts:
        try:
            self._add(self.hub)
            _must("-n", self.hub, "link", "add", "br0", "type", "bridge")
            _must("-n", self.hub, "addr", "add", f"10.77.{self.subnet}.1/24", "dev", "br0")
            _must("-n", self.hub, "link", "set", "br0", "up")
            self.addresses[self.hub] = f"10.77.{self.subnet}.1"
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def hub_address(self) -> str:
        return self.addresses[self.hub]

    def _add(self, namespace: str) -> None:
        _must("netns", "add", namespace)
        self.namespaces.append(namespace)
        _must("-n", namespace, "link", "set", "lo", "up")

    def host(self, name: str) -> str:
        """A new host ``name`` on the bridge (address ``.2``, ``.3``, ... in order); its namespace."""
        namespace = f"{self.prefix}-{name}"
        address = f"10.77.{self.subnet}.{len(self.addresses) + 1}"
        port = f"v{len(self.addresses)}"  # the bridge port, in the hub's namespace
        self._add(namespace)
        _must("-n", self.hub, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", namespace)
        _must("-n", self.hub, "link", "set", port, "master", "br0")
        _must("-n", self.hub, "link", "set", port, "up")
        _must("-n", namespace, "addr", "add", f"{address}/24", "dev", "eth0")
        _must("-n", namespace, "link", "set", "eth0", "up")
        self.addresses[namespace] = address
        return namespace

    def link_down(self, namespace: str) -> None:
        """The host's only link goes down: it is cut off, its processes keep running."""
        _must("-n", namespace, "link", "set", "dev", "eth0", "down")

    def start(
        self, namespace: str, command: Sequence[str], log: Path, env: dict[str, str]
    ) -> subprocess.Popen:
        """``command`` on the host, in a process group of its own, stdout and stderr into ``log``."""
        out = open(log, "w")  # closed in close()
        self._logs.append(out)
        proc = subprocess.Popen(
            ["ip", "netns", "exec", namespace, *command],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        self.processes.append(proc)
        return proc

    def close(self) -> None:
        """Kill what was started (whole groups), anything left in the namespaces, then delete them."""
        for proc in self.processes:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for proc in self.processes:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        for namespace in self.namespaces:
            pids = _ip("netns", "pids", namespace).stdout.split()
            for pid in pids:  # only processes our own commands left behind in our namespaces
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
        for namespace in reversed(self.namespaces):
            _ip("netns", "del", namespace)
        self.namespaces.clear()
        for out in self._logs:
            out.close()
        self._logs.clear()
