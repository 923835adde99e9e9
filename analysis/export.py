"""``poet export``: one agent with its environment, as a NumPy ``.npz`` file.

The file holds ``theta`` (float64 controller parameters), ``encoding`` (the
environment's genes as a JSON string), ``seed``, ``max_steps`` (the run's episode
limit), ``env_id``, ``iteration``, ``moment``, ``score`` and ``score_iteration``.
For a snapshot (``moment`` "start": the agent scored at the start of ``iteration``)
``score`` is the score recorded for exactly these parameters, and ``score_iteration``
is ``iteration``.  For the pair's latest parameters (``moment`` "end": after
``iteration``; no evaluation has scored them yet) ``score`` is the pair's latest
recorded score: that of the agent it had at the start of ``score_iteration``, which
that iteration's ES step (or an accepted transfer) replaced by these parameters.
``score`` is NaN and ``score_iteration`` -1 when nothing was recorded.  Every entry is
a plain array, so ``np.load`` needs no pickle.  To run it:

    import json, gymnasium, numpy as np
    from worker.rollouts.policy import BatchedPolicy  # importing worker registers the environment
    agent = np.load("agent.npz")
    env = gymnasium.make("poet/ObstacleCourse-v0", encoding=json.loads(str(agent["encoding"])),
                         seed=int(agent["seed"]), max_steps=int(agent["max_steps"]))
    policy, (obs, _), total, done = BatchedPolicy(agent["theta"]), env.reset(), 0.0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy.act(obs[None])[0])
        total, done = total + reward, terminated or truncated
    print(f"score {total:.2f}, reached end: {info['reached_end']}")
    print(f"recorded {float(agent['score']):.2f} at the start of iteration {int(agent['score_iteration'])}")

The episode is deterministic, so for a snapshot ``total`` equals the recorded score;
for the latest parameters ``total`` is their own score, which the run has not recorded
(``score`` is that of the agent they replaced).
"""

from __future__ import annotations

import json
import math
import textwrap
import zipfile
from pathlib import Path

import numpy as np

from analysis.run import AnalysisError, check_output, write_atomically
from coordinator.storage.reader import Agent, RunReader
from protocol.controller import check_parameters
from protocol.encoding import EnvEncoding

FORMAT = "poet-zenoh agent v1"
_KEYS = ("format", "theta", "encoding", "seed", "max_steps", "env_id", "iteration", "moment", "score")


def loader_snippet() -> str:
    """The loader code from this module's docstring (printed by ``poet export --help``)."""
    block = __doc__.split("To run it:\n\n", 1)[1].split("\n\n", 1)[0]
    return textwrap.dedent(block)


def _arrays(agent: Agent) -> dict[str, np.ndarray]:
    return {
        "format": np.array(FORMAT),
        "theta": np.asarray(agent.theta, dtype=np.float64),
        "encoding": np.array(json.dumps(agent.encoding.to_dict(), sort_keys=True)),
        "seed": np.array(agent.seed, dtype=np.int64),
        "max_steps": np.array(agent.max_steps, dtype=np.int64),
        "env_id": np.array(-1 if agent.env_id is None else agent.env_id, dtype=np.int64),
        "iteration": np.array(-1 if agent.iteration is None else agent.iteration, dtype=np.int64),
        "moment": np.array(agent.moment),
        "score": np.array(math.nan if agent.score is None else agent.score, dtype=np.float64),
        "score_iteration": np.array(
            -1 if agent.score_iteration is None else agent.score_iteration, dtype=np.int64
        ),
    }


def save_agent(agent: Agent, out: Path) -> None:
    """Write ``agent`` to ``out`` (a ``.npz`` path in an existing folder)."""
    check_output(out, (".npz",), "an agent")
    arrays = _arrays(agent)
    write_atomically(out, lambda path: _savez(path, arrays))


def _savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` as an .npz archive at exactly ``path``: given a name, NumPy would append ".npz" to
    any other suffix (``agent.NPZ``) and write a file of another name."""
    with path.open("wb") as file:
        np.savez(file, **arrays)


def load_agent(path: Path) -> Agent:
    """An agent file written by ``save_agent``; refused with a reason if it is not one."""
    if path.is_dir():
        raise AnalysisError(f"{path}: is a folder, not an agent file")
    if not path.is_file():
        raise AnalysisError(f"{path}: no such agent file")
    if not zipfile.is_zipfile(path):
        raise AnalysisError(f"{path}: not a POET agent file (not an .npz archive)")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [key for key in _KEYS if key not in data.files]
            if missing or str(data["format"]) != FORMAT:
                raise AnalysisError(
                    f"{path}: not a POET agent file (missing {', '.join(missing) or 'format'})"
                )
            return _agent(data)
    except (OSError, ValueError, zipfile.BadZipFile) as error:  # encoding and parameter errors too
        raise AnalysisError(f"{path}: not a POET agent file ({error})") from None


def _agent(data: np.lib.npyio.NpzFile) -> Agent:
    env_id, iteration, score = int(data["env_id"]), int(data["iteration"]), float(data["score"])
    # Files written before score_iteration existed hold a score for snapshots only: their iteration's.
    score_iteration = int(data["score_iteration"]) if "score_iteration" in data.files else iteration
    recorded = not math.isnan(score)
    return Agent(
        theta=check_parameters(data["theta"].reshape(-1)),
        encoding=EnvEncoding.from_dict(json.loads(str(data["encoding"]))),
        seed=int(data["seed"]),
        max_steps=int(data["max_steps"]),
        env_id=None if env_id < 0 else env_id,
        iteration=None if iteration < 0 else iteration,
        moment=str(data["moment"]),
        score=score if recorded else None,
        score_iteration=score_iteration if recorded else None,
    )


def export(db: Path, env_id: int, iteration: int | None, out: Path) -> Agent:
    """Export the agent of ``env_id`` (latest, or its snapshot at ``iteration``) to ``out``."""
    check_output(out, (".npz",), "an agent")
    with RunReader.open(db) as run:
        agent = run.agent(env_id, iteration)
    save_agent(agent, out)
    return agent
