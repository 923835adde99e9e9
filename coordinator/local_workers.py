"""Worker processes started by the coordinator on its own machine (``--local-workers``).

They are ordinary ``poet-worker`` processes (``python -m worker``) connecting over
loopback, so one command runs a whole experiment; remote workers may join too.
The coordinator does not import the worker package: it only starts the program.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence

from protocol.processes import die_with_parent

log = logging.getLogger("poet.local_workers")

STOP_TIMEOUT_S = 5.0


def loopback_endpoint(listen: str) -> str:
    """Where a local worker connects for a coordinator listening on ``listen``."""
    protocol, address = listen.split("/", 1)
    port = address.rsplit(":", 1)[1]
    return f"{protocol}/127.0.0.1:{port}"


class LocalWorkers:
    """One ``poet-worker`` program running ``processes`` rollout processes."""

    def __init__(self, listen: str, namespace: str, processes: int, extra_args: Sequence[str] = ()) -> None:
        self.command = [
            sys.executable,
            "-m",
            "worker",
            "--connect",
            loopback_endpoint(listen),
            "--processes",
            str(processes),
            "--namespace",
            namespace,
            *extra_args,
        ]
        self.processes = processes
        self._proc: subprocess.Popen | None = None
        self._stopping = threading.Event()

    def start(self) -> LocalWorkers:
        if self.processes > 0:
            log.info("starting %d local worker processes", self.processes)
            self._proc = subprocess.Popen(self.command, env=os.environ.copy(), preexec_fn=die_with_parent)
            threading.Thread(
                target=self._watch, args=(self._proc,), name="poet-local-workers", daemon=True
            ).start()
        return self

    def _watch(self, proc: subprocess.Popen) -> None:
        """Say so if the local workers end by themselves: the run then waits for remote ones."""
        code = proc.wait()
        if not self._stopping.is_set():
            log.error("the local worker program exited with code %d; waiting for other workers", code)

    def stop(self) -> None:
        """SIGTERM, then SIGKILL if the workers have not stopped within a few seconds."""
        self._stopping.set()
        if self._proc is None or self._proc.poll() is not None:
            return
        self._proc.send_signal(signal.SIGTERM)
        try:
            self._proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            log.warning("local workers did not stop after SIGTERM; killing them")
            self._proc.kill()
            self._proc.wait()

    def __enter__(self) -> LocalWorkers:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
