"""The commit queue's rules: commit in order once vouched for, force checks at the lag, wait at twice it."""

from __future__ import annotations

from coordinator.algorithm.commits import MAX_LAG, MIN_LAG, PendingCommits


class StubService:
    """What the queue asks of the service: verification's state, scripted by the test."""

    def __init__(self, fraction: float = 0.05, remote: int = 0) -> None:
        self.verify_fraction = fraction
        self.remote_workers = remote
        self.vouched = 0
        self.calls: list[tuple[str, int]] = []
        self.contributors: frozenset[str] = frozenset()  # what the next take returns

    def take_contributors(self) -> frozenset[str]:
        taken, self.contributors = self.contributors, frozenset()
        return taken

    def vouched_through(self, mark: int) -> bool:
        return mark <= self.vouched

    def request_vouch(self, mark: int) -> None:
        self.calls.append(("request", mark))

    def wait_vouched(self, mark: int) -> None:
        self.calls.append(("wait", mark))
        self.vouched = max(self.vouched, mark)


class StubStore:
    def __init__(self) -> None:
        self.committed: list[str] = []
        self.contributors: dict[str, frozenset[str]] = {}
        self.rewinds: list[frozenset[str]] = []
        self.banned: list[str] = []

    def commit_iteration(self, record: str, contributors: frozenset[str] = frozenset()) -> None:
        self.committed.append(record)
        self.contributors[record] = contributors

    def rewind_before(self, workers: frozenset[str]) -> int | None:
        self.rewinds.append(workers)
        first = [i for i, record in enumerate(self.committed) if self.contributors[record] & workers]
        if not first:
            return None
        del self.committed[first[0] :]
        return first[0] - 1

    def bans(self) -> list[dict]:
        return [{"worker_id": worker} for worker in self.banned]


def test_the_lag_makes_forced_checks_cost_about_the_verify_fraction() -> None:
    commits = PendingCommits(StubStore(), StubService(fraction=0.05, remote=32))
    assert commits.lag(jobs=65) == 10  # 32 forced checks per 10 x 65 jobs: about 5%
    assert commits.lag(jobs=1300) == MIN_LAG
    assert commits.lag(jobs=1) == MAX_LAG
    assert PendingCommits(StubStore(), StubService(fraction=0.05, remote=0)).lag(jobs=1) == MIN_LAG
    assert PendingCommits(StubStore(), StubService(fraction=0.0, remote=8)).lag(jobs=1) == MIN_LAG


def test_iterations_commit_in_order_once_vouched_for() -> None:
    service, store = StubService(), StubStore()
    commits = PendingCommits(store, service)
    service.vouched = 1
    commits.add("it0", mark=1, jobs=10)
    assert store.committed == ["it0"] and len(commits) == 0  # vouched at once: committed at once
    commits.add("it1", mark=5, jobs=10)
    commits.add("it2", mark=7, jobs=10)
    assert store.committed == ["it0"] and len(commits) == 2
    service.vouched = 7
    commits.commit_ready()
    assert store.committed == ["it0", "it1", "it2"]


def test_checks_are_forced_at_the_lag_and_waited_for_at_twice_it() -> None:
    service, store = StubService(fraction=0.5, remote=1), StubStore()
    commits = PendingCommits(store, service)  # lag: 1 / (0.5 x 1) = 2
    commits.add("it0", mark=1, jobs=1)
    assert service.calls == []
    commits.add("it1", mark=2, jobs=1)
    assert service.calls == [("request", 1)] and store.committed == []
    commits.add("it2", mark=3, jobs=1)
    commits.add("it3", mark=4, jobs=1)
    assert service.calls[-1] == ("wait", 1) and store.committed == ["it0"]
    commits.flush()
    assert service.calls[-1] == ("wait", 4) and store.committed == ["it0", "it1", "it2", "it3"]
    assert commits.undo(frozenset()) == (0, None)


def test_each_commit_names_the_remote_workers_its_results_came_from() -> None:
    service, store = StubService(), StubStore()
    commits = PendingCommits(store, service)
    service.contributors = frozenset({"a", "b"})
    commits.add("it0", mark=1, jobs=1)  # waits: nothing vouched yet
    service.contributors = frozenset({"b"})
    commits.add("it1", mark=2, jobs=1)
    service.vouched = 2
    commits.commit_ready()
    assert store.contributors == {"it0": frozenset({"a", "b"}), "it1": frozenset({"b"})}


def test_undo_drops_the_queue_and_every_commit_from_a_banned_workers_first() -> None:
    service, store = StubService(), StubStore()
    commits = PendingCommits(store, service)
    for i, workers in enumerate([{"h"}, {"h", "liar"}, {"h"}]):
        service.contributors, service.vouched = frozenset(workers), i + 1
        commits.add(f"it{i}", mark=i + 1, jobs=1)
    commits.add("it3", mark=9, jobs=1)  # computed, not vouched for
    service.contributors = frozenset({"liar"})  # results of the iteration the ban cut short
    assert commits.undo(frozenset({"liar"})) == (1, 0)  # it3 dropped; it1 and it2 undone, it0 kept
    assert store.committed == ["it0"] and len(commits) == 0
    assert service.take_contributors() == frozenset()  # the cut-short iteration's are forgotten
    store.banned = ["liar"]
    assert commits.undo_banned() is None  # nothing of the liar is left
