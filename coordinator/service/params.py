"""Controller parameters the workers may fetch, by content hash, while anything still needs them.

A plan adds the parameters of its jobs and releases them when it is done; verification
holds on to those of the jobs it may still have re-run (a check can be submitted long
after its plan ended).  Workers fetch them from Zenoh's callback threads, the
algorithm adds and releases them from its own: every access takes the lock.
"""

from __future__ import annotations

import threading

import numpy as np

from protocol.messages import params_hash


class ParamsStore:
    """Parameter vectors by content hash, each kept while its count of users is positive."""

    def __init__(self) -> None:
        self._raw: dict[str, bytes] = {}
        self._users: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, params: np.ndarray) -> str:
        """Keep a vector for one more user; returns its content hash."""
        raw = np.asarray(params, dtype="<f8").tobytes()
        name = params_hash(params)
        with self._lock:
            self._raw[name] = raw
            self._users[name] = self._users.get(name, 0) + 1
        return name

    def hold(self, name: str) -> None:
        """One more user of a vector (counted even if it is gone, so that holds and releases pair)."""
        with self._lock:
            self._users[name] = self._users.get(name, 0) + 1

    def release(self, name: str) -> None:
        """One user fewer; the vector is forgotten with its last user."""
        with self._lock:
            users = self._users.get(name, 0) - 1
            if users > 0:
                self._users[name] = users
            else:
                self._users.pop(name, None)
                self._raw.pop(name, None)

    def get(self, name: str) -> np.ndarray | None:
        with self._lock:
            raw = self._raw.get(name)
        return None if raw is None else np.frombuffer(raw, dtype="<f8")
