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

from coordinator.storage import RunStore
from protocol.encoding import is_solved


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


def lineage_budget(store: RunStore, env_id: int) -> LineageBudget:
    """The ES steps behind the agent that first solved env ``env_id`` in the run (module docstring)."""
    iteration, _, solved = solving_score(store, env_id)
    links = []
    # The agent env ``env`` held before its ES step of iteration ``t``, counting only the
    # transfers onto it accepted at iterations before ``before``.
    env, t, before = env_id, iteration, iteration
    while True:
        link = _link(store, env, t, before)
        links.append(link)
        if link.source_id is None:
            return LineageBudget(env_id, iteration, solved, tuple(links))
        if link.how == "transfer":  # the source's agent after its ES step of r, before that round
            r = link.first_iteration - 1
            env, t, before = link.source_id, r + 1, r
        else:  # admitted at a: the source's agent as MUTATE_ENVS saw it, before any step of a
            a = link.first_iteration
            env, t, before = link.source_id, a, a


def solving_score(store: RunStore, env_id: int) -> tuple[int, float, bool]:
    """The iteration and score of the agent that first solved env ``env_id`` (and True), else its
    latest (and False): the agent whose lineage the budget counts, and the score controls face."""
    rows = list(
        store.db.query(
            "SELECT iteration, score, reached_end FROM scores WHERE env_id = ? ORDER BY iteration", [env_id]
        )
    )
    if not rows:
        raise ValueError(f"env {env_id} has no recorded score")
    solved = [row for row in rows if is_solved(row["score"], row["reached_end"])]
    row = solved[0] if solved else rows[-1]
    return row["iteration"], row["score"], bool(solved)


def _own_steps(store: RunStore, env_id: int, first: int, until: int) -> int:
    query = "SELECT COUNT(*) AS n FROM scores WHERE env_id = ? AND iteration >= ? AND iteration < ?"
    return next(iter(store.db.query(query, [env_id, first, until])))["n"]


def _link(store: RunStore, env_id: int, t: int, before: int) -> Link:
    """The stretch of env ``env_id``'s agent at iteration ``t`` since it last came from elsewhere."""
    env = store.db["environments"].get(env_id)
    created = env["created_iteration"]
    transfers = list(
        store.db.query(
            "SELECT iteration, source_id, kind FROM transfers WHERE target_id = ? AND accepted = 1 "
            "AND iteration >= ? AND iteration < ? ORDER BY iteration DESC LIMIT 1",
            [env_id, created, before],
        )
    )
    if transfers:
        r, source, kind = transfers[0]["iteration"], transfers[0]["source_id"], transfers[0]["kind"]
        return Link(
            env_id, r + 1, t, _own_steps(store, env_id, r + 1, t), source, "transfer", kind == "proposal"
        )
    own = _own_steps(store, env_id, created, t)
    if env["parent_id"] is None:
        return Link(env_id, created, t, own, None, "initial", False)
    source, proposal = _admission_source(store, env_id, created, env["parent_id"])
    return Link(env_id, created, t, own, source, "admission", proposal)


def _admission_source(store: RunStore, env_id: int, created: int, parent_id: int) -> tuple[int, bool]:
    """Where an admitted child's agent came from: its test's accepted candidate, else its parent."""
    rows = list(
        store.db.query(
            "SELECT t.source_id, t.kind FROM children c JOIN transfers t ON t.iteration = c.iteration "
            "AND t.child = c.child AND t.accepted = 1 WHERE c.iteration = ? AND c.env_id = ?",
            [created, env_id],
        )
    )
    if rows:
        return rows[0]["source_id"], rows[0]["kind"] == "proposal"
    return parent_id, False
