"""Worker processes started by the coordinator on its own machine (``--local-workers``).

They are ordinary ``poet-worker`` processes (``python -m worker``), so one command
runs a whole experiment; remote workers may join too.  They connect to the service's
unix socket (in a directory only this user can enter) and get the run's secret and
the service's local-worker key through their environment, never on a command line
that other users could read in the process list.  That key marks them as trusted:
they run this installation's code on this machine, so their results need no
verification.  The coordinator does not import the worker package: it only starts
the program.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence

from protocol.credentials import LOCAL_KEY_ENV_VAR, SECRET_ENV_VAR, SECRET_FILE_ENV_VAR
from protocol.errors import PoetError
from protocol.processes import die_with_parent

log = logging.getLogger("poet.local_workers")

STOP_TIMEOUT_S = 5.0
FINGERPRINT_TIMEOUT_S = 120.0


class FingerprintError(PoetError, RuntimeError):
    """This machine's rollout fingerprint could not be computed (the worker program failed)."""


def host_fingerprint() -> str:
    """This machine's rollout fingerprint, computed by the worker program (``--print-fingerprint``)
    as the coordinator's own workers would: the reference when no local worker runs."""
    command = [sys.executable, "-m", "worker", "--print-fingerprint"]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=FINGERPRINT_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as error:
        raise FingerprintError(f"cannot compute this machine's rollout fingerprint: {error}") from None
    lines = done.stdout.split()
    if done.returncode != 0 or len(lines) != 1:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise FingerprintError(f"cannot compute this machine's rollout fingerprint ({last})")
    return lines[0]


class LocalWorkers:
    """One ``poet-worker`` program running ``processes`` rollout processes."""

    def __init__(
        self,
        endpoint: str,
        namespace: str,
        processes: int,
        secret: str | None,
        local_key: str,
        extra_args: Sequence[str] = (),
    ) -> None:
        self.command = [
            sys.executable,
            "-m",
            "worker",
            "--connect",
            endpoint,
            "--processes",
            str(processes),
            "--namespace",
            namespace,
            *(["--insecure"] if secret is None else []),
            *extra_args,
        ]
        self.environment = {**os.environ, LOCAL_KEY_ENV_VAR: local_key}
        for name in (SECRET_ENV_VAR, SECRET_FILE_ENV_VAR):  # the user's, meant for other programs
            self.environment.pop(name, None)
        if secret is not None:
            self.environment[SECRET_ENV_VAR] = secret
        self.processes = processes
        self._proc: subprocess.Popen | None = None
        self._stopping = threading.Event()

    def start(self) -> LocalWorkers:
        if self.processes > 0:
            log.info("starting %d local worker processes", self.processes)
            self._proc = subprocess.Popen(self.command, env=self.environment, preexec_fn=die_with_parent)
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
