"""Test certificates made with the project's own script (``deploy/tls/make-certificates.sh``).

Benchmarks and tests make their CA and certificates exactly as README tells users to.
"""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

SCRIPT = Path("deploy") / "tls" / "make-certificates.sh"


def certificate_script() -> Path:
    """The script in this source tree (next to this package, or under the working directory)."""
    for root in (Path(__file__).resolve().parents[1], Path.cwd()):
        if (root / SCRIPT).is_file():
            return root / SCRIPT
    raise FileNotFoundError(f"{SCRIPT} not found: run from a source checkout of the project")


@dataclass(frozen=True)
class Certificates:
    """Where the files are: the CA, the coordinator's certificate, and each worker's."""

    directory: Path

    @property
    def ca(self) -> str:
        return str(self.directory / "ca.pem")

    @property
    def coordinator(self) -> tuple[str, str]:
        return str(self.directory / "coordinator.pem"), str(self.directory / "coordinator.key")

    def worker(self, name: str = "worker") -> tuple[str, str]:
        return str(self.directory / f"{name}.pem"), str(self.directory / f"{name}.key")


def make_certificates(
    directory: Path, names: Sequence[str] = ("localhost", "127.0.0.1"), workers: Sequence[str] = ("worker",)
) -> Certificates:
    """A new CA in ``directory``, a coordinator certificate for ``names``, and worker certificates."""
    command = ["sh", str(certificate_script()), str(directory), *names, "--", *workers]
    subprocess.run(command, check=True, capture_output=True, text=True)
    return Certificates(Path(directory))
