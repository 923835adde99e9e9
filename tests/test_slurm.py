"""The Slurm batch scripts (deploy/slurm), run here with stand-in ``srun`` and ``scontrol``.

The stand-ins (``tests/slurm/``) run each step's command on this machine once per node
the step would run on, and log where each step went.  The job's first node is named
``127.0.0.1`` so that the workers it starts reach the coordinator here (and the
coordinator listens on loopback only, ``POET_LISTEN_HOST``).  Both runs must end with the
digest of the same run with two local workers (``full_run``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from small_run import ITERATIONS, SMALL_RUN, digest

from poet_zenoh.testing import free_endpoint

ROOT = Path(__file__).resolve().parents[1]
BATCH = ROOT / "deploy" / "slurm" / "poet.sbatch"
ARRAY = ROOT / "deploy" / "slurm" / "poet-workers.sbatch"
RUN_TIMEOUT_S = 240


def _job_env(run_dir: Path, nodes: list[str], log: Path, cache: Path) -> dict[str, str]:
    """What Slurm would set for a job on ``nodes``, the stand-ins first on PATH, and the run's folder."""
    path = os.pathsep.join(
        [str(ROOT / "tests" / "slurm"), str(Path(sys.executable).parent), os.environ["PATH"]]
    )
    return {
        **os.environ,
        "PATH": path,
        "SLURM_JOB_NODELIST": ",".join(nodes),
        "SLURM_CPUS_PER_TASK": "1",
        "SRUN_STANDIN_LOG": str(log),
        "POET_RUN_DIR": str(run_dir),
        "POET_PORT": free_endpoint().rsplit(":", 1)[1],
        "POET_LISTEN_HOST": "127.0.0.1",
        "POET_NAMESPACE": f"poet/slurm-{os.getpid()}-{run_dir.name}",
        "POET_CACHE_DIR": str(cache),
    }


def _steps(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()]


def _finish(proc: subprocess.Popen, output: Path) -> None:
    try:
        proc.wait(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"the batch script did not end:\n{output.read_text()[-3000:]}")
    assert proc.returncode == 0, output.read_text()[-3000:]


def test_batch_script_puts_the_coordinator_first_and_workers_on_the_rest(
    tmp_path: Path, full_run: tuple[Path, str]
) -> None:
    env = _job_env(tmp_path, ["127.0.0.1", "node2", "node3"], tmp_path / "srun.log", tmp_path / "cache")
    output = tmp_path / "job.out"
    with open(output, "w") as out:
        job = subprocess.Popen(
            ["bash", str(BATCH), "--iterations", str(ITERATIONS), *SMALL_RUN],
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        _finish(job, output)
    coordinator, workers = _steps(tmp_path / "srun.log")
    port = env["POET_PORT"]
    assert coordinator["nodes"] == ["127.0.0.1"] and coordinator["tasks"] == 1
    assert coordinator["command"][:5] == [
        "poet-coordinator",
        "--db",
        str(tmp_path / "run.sqlite"),
        "--listen",
        f"tcp/127.0.0.1:{port}",
    ]
    assert coordinator["command"][5:7] == ["--local-workers", "1"]
    assert workers["nodes"] == ["node2", "node3"] and workers["tasks"] == 2
    secret = str(tmp_path / "run.sqlite.secret")
    assert workers["command"][:5] == [
        "poet-worker",
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--secret-file",
        secret,
    ]
    assert digest(tmp_path / "run.sqlite") == digest(full_run[0])
    assert not (tmp_path / "run.sqlite.endpoint").exists()  # the run is over


def test_job_array_adds_workers_to_a_running_coordinator(tmp_path: Path, full_run: tuple[Path, str]) -> None:
    """A job of one node whose coordinator has no worker of its own: only the array's worker runs it."""
    env = _job_env(tmp_path, ["127.0.0.1"], tmp_path / "srun.log", tmp_path / "cache")
    output, array_output = tmp_path / "job.out", tmp_path / "array.out"
    no_coordinator = subprocess.run(["bash", str(ARRAY)], env=env, capture_output=True, text=True, timeout=30)
    assert no_coordinator.returncode == 2
    assert no_coordinator.stderr.strip().splitlines() == [
        f"poet-workers.sbatch: no running coordinator in {tmp_path} ({tmp_path}/run.sqlite.endpoint and "
        f"{tmp_path}/run.sqlite.secret are written by poet.sbatch)"
    ]
    with open(output, "w") as out, open(array_output, "w") as array_out:
        job = subprocess.Popen(
            ["bash", str(BATCH), "--iterations", str(ITERATIONS), *SMALL_RUN, "--local-workers", "0"],
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        array = None
        try:
            while not (tmp_path / "run.sqlite.endpoint").exists():
                try:  # a bounded wait on the job while its endpoint file is awaited
                    job.wait(timeout=0.1)
                    pytest.fail(f"the job ended before it wrote its endpoint:\n{output.read_text()[-3000:]}")
                except subprocess.TimeoutExpired:
                    pass
            array_env = {**env, "SRUN_STANDIN_LOG": str(tmp_path / "array-srun.log")}
            array = subprocess.Popen(
                ["bash", str(ARRAY)], env=array_env, stdout=array_out, stderr=subprocess.STDOUT
            )
            _finish(job, output)
        finally:
            if array is not None:
                array.terminate()  # the stand-in srun passes it on to its worker, as srun does
                assert array.wait(timeout=30) == 0, array_output.read_text()[-3000:]
    (step,) = _steps(tmp_path / "array-srun.log")
    assert step["command"][:3] == ["poet-worker", "--connect", f"tcp/127.0.0.1:{env['POET_PORT']}"]
    assert "connected to the coordinator" in array_output.read_text()
    assert digest(tmp_path / "run.sqlite") == digest(full_run[0])
