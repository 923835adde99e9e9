"""The direct-path control's budget: the ES steps POET spent on a target's direct line of ancestors.

The paper gives each control run "the same computational budget (measured in total
number of ES steps) spent by POET to solve the environment, which includes all the ES
steps taken in the entire sequence of environments along the direct line of ancestors
(taking into account transfers) leading to the target".  Here that is the number of ES
steps behind the agent that first solved the target, followed back through where each
agent came from, read from the run's database:

- the agent scored at iteration t (theta_t, recorded in ``scores``) of env E first solving
  it (230 and the far end; the latest recorded iteration if E was never solved);
- E's own ES steps since E last got an agent from elsewhere: one per ``scores`` row of E
  at an iteration from then to t - 1 (every active pair takes one ES step per iteration,
  scored in the same round trip);
- where that agent came from: the latest transfer accepted onto E at an iteration r < t
  (it replaced theta_{r+1}: E's own steps count from r + 1; the source's agent was the
  one after its own ES step of iteration r, before that round's transfers), or else E's
  admission at its creation iteration a (the accepted candidate of its transfer test, or
  with ``--transfer off`` its parent's agent; the source's agent as it stood at a);
- a proposal, direct or in a child's test, was one more ES step (on E), counted;
- until env 0, whose agent was randomly initialized at iteration 0.
"""

from __future__ import annotations

from dataclasses import dataclass

from coordinator.algorithm.state import CandidateKind, Score, TransferCandidate
from coordinator.storage.reader import RunReader


@dataclass(frozen=True)
class Link:
    """One stretch of the lineage: ES steps an env's pair took on an agent, and where it came from."""

    env_id: int
    first_iteration: int  # of the env's own steps counted here
    until_iteration: int  # exclusive
    own_steps: int
    source_id: int | None  # the env its agent came from (None: env 0's random agent)
    how: str  # "transfer", "admission" or "initial"
    proposal: bool  # the agent came as a proposal: one more ES step


@dataclass(frozen=True)
class LineageBudget:
    """The budget and the chain of links it sums, target first."""

    env_id: int
    iteration: int  # the iteration whose agent the budget is counted for
    solved: bool  # whether that agent solved the target (else: the latest recorded iteration)
    links: tuple[Link, ...]

    @property
    def es_steps(self) -> int:
        return sum(link.own_steps + link.proposal for link in self.links)


def lineage_budget(run: RunReader, env_id: int) -> LineageBudget:
    """The ES steps behind the agent that first solved env ``env_id`` in the run (module docstring)."""
    solving = solving_score(run, env_id)
    walk = _Lineage(run)
    links = []
    # The agent env ``env`` held before its ES step of iteration ``t``, counting only the
    # transfers onto it accepted at iterations before ``before``.
    env, t, before = env_id, solving.iteration, solving.iteration
    while True:
        link = walk.link(env, t, before)
        links.append(link)
        if link.source_id is None:
            return LineageBudget(env_id, solving.iteration, solving.solved, tuple(links))
        if link.how == "transfer":  # the source's agent after its ES step of r, before that round
            r = link.first_iteration - 1
            env, t, before = link.source_id, r + 1, r
        else:  # admitted at a: the source's agent as MUTATE_ENVS saw it, before any step of a
            a = link.first_iteration
            env, t, before = link.source_id, a, a


def solving_score(run: RunReader, env_id: int) -> Score:
    """The score of the agent that first solved env ``env_id``, else its latest: the agent whose
    lineage the budget counts, and the score controls face (ValueError if it has none)."""
    scores = run.scores(env_id)
    if not scores:
        raise ValueError(f"env {env_id} has no recorded score")
    return next((score for score in scores if score.solved), scores[-1])


class _Lineage:
    """The run's records the walk back reads, each read once."""

    def __init__(self, run: RunReader) -> None:
        self.run = run
        self.accepted = run.candidates(accepted_only=True)
        self.scored: dict[int, list[int]] = {}  # the iterations each env was scored at
        for score in run.scores():
            self.scored.setdefault(score.env_id, []).append(score.iteration)

    def own_steps(self, env_id: int, first: int, until: int) -> int:
        return sum(first <= t < until for t in self.scored.get(env_id, []))

    def link(self, env_id: int, t: int, before: int) -> Link:
        """The stretch of env ``env_id``'s agent at iteration ``t`` since it last came from elsewhere."""
        env = self.run.environment(env_id)
        created = env.created_iteration
        onto = [c for c in self.accepted if c.target_id == env_id and created <= c.iteration < before]
        if onto:
            last = max(onto, key=lambda candidate: candidate.iteration)
            r = last.iteration
            own = self.own_steps(env_id, r + 1, t)
            return Link(env_id, r + 1, t, own, last.source_id, "transfer", _proposal(last))
        own = self.own_steps(env_id, created, t)
        if env.parent_id is None:
            return Link(env_id, created, t, own, None, "initial", False)
        admitted = self.admission(env_id, created)
        source, proposal = (admitted.source_id, _proposal(admitted)) if admitted else (env.parent_id, False)
        return Link(env_id, created, t, own, source, "admission", proposal)

    def admission(self, env_id: int, created: int) -> TransferCandidate | None:
        """The accepted candidate of the test that admitted env ``env_id`` (None: no test, as with
        ``--transfer off``: its parent's agent)."""
        child = next((c.child for c in self.run.children(created, created) if c.env_id == env_id), None)
        tested = (
            c for c in self.accepted if c.iteration == created and c.child is not None and c.child == child
        )
        return next(tested, None)


def _proposal(candidate: TransferCandidate) -> bool:
    return candidate.kind is CandidateKind.PROPOSAL
