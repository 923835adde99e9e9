"""``poet-worker``: N worker processes on this host, pulling jobs from one coordinator.

The main process only supervises: it checks the arguments (exit code 2 before
anything starts), spawns the workers with the 'spawn' method (Zenoh sessions do not
survive ``fork``), turns SIGINT/SIGTERM into a SIGTERM to each and waits at most ``STOP_GRACE_S``
before killing stragglers, so Ctrl-C always ends it within a second or two.  A worker
refused at hello ends the whole command with ``REFUSED_EXIT``: every sibling would
be refused for the same reason.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing.connection import wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from types import FrameType

from protocol.credentials import (
    LOCAL_KEY_ENV_VAR,
    SECRET_ENV_VAR,
    SECRET_FILE_ENV_VAR,
    NoSecretFlag,
    SecretError,
    readable_by_others,
    secret_from_environment,
)
from protocol.keys import DEFAULT_NAMESPACE, check_namespace
from protocol.noise_table import CACHE_ENV_VAR, default_cache_dir
from protocol.transport import (
    EndpointError,
    SessionOptions,
    TlsFiles,
    TransportError,
    check_endpoint,
    client_config,
)
from worker.client import REFUSED_EXIT, WorkerOptions, process_main

MAX_PROCESSES = 4096  # the hello message's limit
STOP_GRACE_S = 1.5
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
POLL_S = 0.25


def _endpoint(text: str) -> str:
    try:
        return check_endpoint(text)
    except EndpointError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _processes(text: str) -> int:
    try:
        count = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= count <= MAX_PROCESSES:
        raise argparse.ArgumentTypeError(f"{count} is outside [1, {MAX_PROCESSES}]")
    return count


def _namespace(text: str) -> str:
    try:
        return check_namespace(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


class PrintFingerprint(argparse.Action):
    """``--print-fingerprint``: this host's rollout fingerprint, printed at once (no --connect needed),
    for ``poet-coordinator --fingerprint`` when the coordinator's host computes differently."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs) -> None:
        super().__init__(option_strings, dest, nargs=0, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        from worker.rollouts.rollout import rollout_fingerprint

        print(rollout_fingerprint())
        parser.exit()


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="poet-worker",
        description="Run POET rollout worker processes for a coordinator.",
        allow_abbrev=False,  # a mistyped --secret must not be taken for --secret-file
    )
    parser.add_argument(
        "--print-fingerprint",
        action=PrintFingerprint,
        help="print this host's rollout fingerprint and exit (a run admits only workers showing its own)",
    )
    parser.add_argument(
        "--connect",
        required=True,
        type=_endpoint,
        metavar="tcp/HOST:PORT",
        help="the coordinator's Zenoh endpoint, e.g. tcp/10.0.0.5:7447 or tls/coordinator.example:7447",
    )
    parser.add_argument(
        "--processes",
        type=_processes,
        default=os.cpu_count() or 1,
        metavar="N",
        help="worker processes to run (default: this machine's core count)",
    )
    parser.add_argument(
        "--namespace",
        type=_namespace,
        default=DEFAULT_NAMESPACE,
        help=f"the run's key namespace (default: {DEFAULT_NAMESPACE})",
    )
    parser.add_argument(
        "--cache-dir",
        metavar="DIR",
        help=f"where the noise table is cached (default: ${CACHE_ENV_VAR} or ~/.cache/poet)",
    )
    security = parser.add_argument_group("security (see README, Security)")
    security.add_argument(
        "--secret-file",
        metavar="PATH",
        help=f"the run's secret, as the coordinator printed it (default: ${SECRET_ENV_VAR} itself, "
        f"or the file ${SECRET_FILE_ENV_VAR})",
    )
    security.add_argument("--secret", action=NoSecretFlag)
    security.add_argument(
        "--insecure",
        action="store_true",
        help="no secret: only for a coordinator started with --insecure",
    )
    security.add_argument(
        "--tls-ca", metavar="PEM", help="CA of the coordinator's certificate (tls/ endpoints)"
    )
    security.add_argument("--tls-cert", metavar="PEM", help="this worker's certificate, for mutual TLS")
    security.add_argument("--tls-key", metavar="PEM", help="the key of --tls-cert")
    security.add_argument(
        "--zenoh-config", metavar="FILE", help="a Zenoh configuration file (JSON5) for any other setting"
    )
    return parser


def _cache_dir(parser: argparse.ArgumentParser, given: str | None) -> str:
    """The cache directory, created now so that an unusable one fails before any worker starts."""
    directory = Path(given) if given else default_cache_dir()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--cache-dir {directory}: cannot create it ({error.strerror or error})")
    if not os.access(directory, os.W_OK | os.X_OK):
        parser.error(f"--cache-dir {directory}: not writable")
    return str(directory)


def _session(parser: argparse.ArgumentParser, args: argparse.Namespace) -> SessionOptions:
    """The secret, TLS files and Zenoh file, each checked now (a session is configured once, as a test)."""
    try:
        secret = secret_from_environment(args.secret_file)
        if args.insecure and secret is not None:
            parser.error("--insecure, yet a secret is given (--secret-file or $POET_SECRET): choose one")
        if not args.insecure and secret is None:
            parser.error(
                f"no secret: give --secret-file PATH (or ${SECRET_ENV_VAR}, ${SECRET_FILE_ENV_VAR}) as the "
                "coordinator printed it, or --insecure for a coordinator started with --insecure"
            )
        tls = TlsFiles(args.tls_cert, args.tls_key, args.tls_ca).check()
        session = SessionOptions(secret, tls, args.zenoh_config)
        client_config(args.connect, session)
    except (SecretError, TransportError) as error:
        parser.error(str(error))
    secret_file = args.secret_file or (
        None if os.environ.get(SECRET_ENV_VAR) else os.environ.get(SECRET_FILE_ENV_VAR)
    )
    if secret_file and readable_by_others(Path(secret_file)):
        _say(f"the secret file {secret_file} is readable by other users: chmod 600 it")
    return session


def parse_options(argv: list[str] | None = None) -> tuple[WorkerOptions, int]:
    """The worker options and process count from the command line; exits with code 2 on a bad one."""
    parser = _parser()
    args = parser.parse_args(argv)
    options = WorkerOptions(
        args.connect,
        _session(parser, args),
        args.namespace,
        _cache_dir(parser, args.cache_dir),
        os.environ.get(LOCAL_KEY_ENV_VAR, ""),
    )
    return options, args.processes


def _say(text: str) -> None:
    sys.stderr.write(f"poet-worker: {text}\n")  # one write: the workers share this stderr
    sys.stderr.flush()


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """A process started inside inherits "ignore SIGINT", so Ctrl-C cannot kill it mid-import.

    Workers never act on SIGINT (the supervisor sends them SIGTERM); the window in
    which the supervisor itself ignores Ctrl-C is one process start, a few milliseconds.
    """
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, handler)


class Supervisor:
    """Starts the worker processes, forwards stop signals, and turns their exits into one code."""

    def __init__(self, options: WorkerOptions, count: int) -> None:
        self.options = options
        self.count = count
        self.stopping = False
        self.processes: list[BaseProcess] = []

    def _on_signal(self, number: int, frame: FrameType | None) -> None:
        self.stopping = True

    def run(self) -> int:
        """0 when stopped by a signal or all workers ended cleanly, REFUSED_EXIT, or 1."""
        for number in STOP_SIGNALS:
            signal.signal(number, self._on_signal)
        options = self.options
        _say(
            f"starting {self.count} worker process(es) for the coordinator at {options.connect} "
            f"(namespace {options.namespace}, noise cache {options.cache_dir})"
        )
        context = multiprocessing.get_context("spawn")
        try:
            for index in range(self.count):
                if self.stopping:
                    break
                process = context.Process(
                    target=process_main, args=(options,), name=f"poet-worker-{index}", daemon=True
                )
                with _sigint_ignored():
                    process.start()
                self.processes.append(process)
            return self._watch()
        finally:
            self._stop_all()

    def _watch(self) -> int:
        """Wait until a stop signal, a refusal, or the end of every worker."""
        live, failed = list(self.processes), False
        while live and not self.stopping:
            wait([process.sentinel for process in live], timeout=POLL_S)
            for process in [process for process in live if process.exitcode is not None]:
                live.remove(process)
                if process.exitcode == REFUSED_EXIT:
                    _say("refused by the coordinator (reason above); stopping all worker processes")
                    return REFUSED_EXIT
                if process.exitcode != 0:
                    _say(f"worker process {process.pid} ended with exit code {process.exitcode}")
                    failed = True
        if self.stopping:
            _say("stopping")
            return 0
        return 1 if failed else 0

    def _stop_all(self) -> None:
        """SIGTERM every live worker, wait up to STOP_GRACE_S, then SIGKILL what is left."""
        live = [process for process in self.processes if process.is_alive()]
        for process in live:
            process.terminate()
        deadline = time.monotonic() + STOP_GRACE_S
        for process in live:
            process.join(max(0.0, deadline - time.monotonic()))
        for process in live:
            if process.is_alive():
                _say(f"worker process {process.pid} did not stop within {STOP_GRACE_S:g} s; killing it")
                process.kill()
                process.join()


def main(argv: list[str] | None = None) -> int:
    """``poet-worker`` / ``python -m worker``."""
    return Supervisor(*parse_options(argv)).run()
