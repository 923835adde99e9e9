"""The rollout service: the Zenoh router, its workers, their jobs and the checks on them.

- ``rollouts``: ``Rollouts``, what the algorithm sees of any rollout service, and ``ResultsRevoked``.
- ``rollout_service``: ``RolloutService``, the dispatcher that owns everything below, and the jobs.
- ``intake``: what Zenoh's callbacks check and keep in bounded inboxes; ``replies``: answering a query.
- ``admission``: hellos held for their tokens, workers coming and going.
- ``vouching``: which results may be committed, and which a ban revokes.
- ``router``: the router's authentication, access control and limits.
- ``workers``: who may work (hellos, liveliness tokens, session keys, bans).
- ``scheduler``: pending jobs, leases, results (no network, no threads).
- ``verification``: re-running a sample of jobs elsewhere; vouching and verdicts.
- ``tally``: counting drops and refusals, logged at most once a minute.
- ``local_workers``: the worker processes a coordinator starts on its own machine.
"""

from coordinator.service.rollout_service import (
    DEFAULT_LEASE_S,
    MIN_LEASE_S,
    POLL_HOLD_S,
    RolloutService,
    ServiceError,
)
from coordinator.service.rollouts import ResultsRevoked, Rollouts
from coordinator.service.verification import DEFAULT_VERIFY_FRACTION
from coordinator.service.workers import DEFAULT_MAX_WORKERS, Ban

__all__ = [
    "DEFAULT_LEASE_S",
    "MIN_LEASE_S",
    "DEFAULT_MAX_WORKERS",
    "DEFAULT_VERIFY_FRACTION",
    "POLL_HOLD_S",
    "Ban",
    "ResultsRevoked",
    "RolloutService",
    "Rollouts",
    "ServiceError",
]
