"""The messages between coordinator and workers: msgpack maps with an explicit schema.

Every message is a map with ``"v"`` (the protocol version) and ``"type"``; arrays
travel as raw little-endian bytes, never as lists.  ``decode`` checks every field and
raises ``ProtocolError`` naming the first bad one, so neither side ever acts on a
malformed message.

The exchange, all through Zenoh queries (``protocol.keys``):

1. ``info``: the worker asks for the run's protocol version and noise table
   (seed, size, checksum) and builds or loads that table.
2. ``hello``: the worker introduces itself (id, host, versions, its table's checksum,
   a nonce); the coordinator accepts it, giving it a session key, or refuses it,
   saying what differs and whether trying again can help.  The reply carries a proof
   (an HMAC under the run's secret over the nonce and the reply), so a worker knows
   that a refusal comes from its run's coordinator.
3. ``work``: the worker sends the results of its last batch and asks for more; the
   coordinator answers with a job batch at once or holds the query until work exists
   (long poll), answering an empty batch before the worker's timeout.  Who asks
   (``WorkRequest``: id, epoch, session key, how many jobs) travels in the query's
   attachment and the results (``ResultBatch``) in its payload, so the coordinator
   checks the sender, and the payload's size against what the sender holds, before
   it decodes any result.
4. ``params``: the worker fetches controller parameters by content hash, once.

A job is either ``mirrored`` (rollouts of theta + sigma*eps_i and theta - sigma*eps_i
for each noise offset i) or ``eval`` (one rollout of theta).  Job ids are unique
within a coordinator ``epoch``; results of another epoch are stale.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from protocol.controller import PARAMETER_COUNT, ParameterError, check_parameters
from protocol.encoding import EncodingError, EnvEncoding
from protocol.errors import PoetError
from protocol.noise_table import MAX_SIZE as NOISE_MAX_SIZE

PROTOCOL_VERSION = 3  # 3: a refusal is an error reply of ERROR_ENCODING (Zenoh's timeout is none)
# Size limits, checked before a message is decoded.  A results payload may also be
# no larger than ``results_allowance`` of what its sender holds.
MAX_MESSAGE_BYTES = 16 * 1024  # info, hello, params and the work request header
MAX_RESULTS_BYTES = 16 * 1024 * 1024
_ALLOWANCE_BASE, _ALLOWANCE_PER_JOB, _ALLOWANCE_PER_ROLLOUT = 4096, 320, 32
MAX_REASON_CHARS = 200
# The coordinator refuses a query with an error reply of this encoding; any other error reply is
# Zenoh's own (its query timeout comes as an error reply too), which refuses nothing.
ERROR_ENCODING = "text/plain"
MAX_STEPS_LIMIT = 100_000
MAX_ID = 2**63 - 1
KINDS = ("mirrored", "eval")
_PARAMS_BYTES = PARAMETER_COUNT * 8


class ProtocolError(PoetError, ValueError):
    """A message that is not valid; the text names the bad field."""


def params_hash(params: np.ndarray) -> str:
    """Content hash of a parameter vector (sha256 of its little-endian float64 bytes)."""
    return hashlib.sha256(np.asarray(params, dtype="<f8").tobytes()).hexdigest()[:32]


# ---------------------------------------------------------------- field checks


def _get(data: dict, name: str, kind: type | tuple[type, ...], where: str) -> Any:
    if name not in data:
        raise ProtocolError(f"{where}.{name}: missing")
    value = data[name]
    if isinstance(value, bool) and kind is not bool:
        raise ProtocolError(f"{where}.{name}: expected {_kind_name(kind)}, got a boolean")
    if not isinstance(value, kind):
        raise ProtocolError(f"{where}.{name}: expected {_kind_name(kind)}, got {type(value).__name__}")
    return value


def _kind_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(k.__name__ for k in kinds)


def _int(data: dict, name: str, where: str, low: int = 0, high: int = MAX_ID) -> int:
    value = _get(data, name, int, where)
    if not low <= value <= high:
        raise ProtocolError(f"{where}.{name}: {value} is outside [{low}, {high}]")
    return value


def _finite(data: dict, name: str, where: str) -> float:
    value = float(_get(data, name, (int, float), where))
    if not math.isfinite(value):
        raise ProtocolError(f"{where}.{name}: must be finite, got {value}")
    return value


def _text(data: dict, name: str, where: str, limit: int = 200) -> str:
    value = _get(data, name, str, where)
    if len(value) > limit:
        raise ProtocolError(f"{where}.{name}: longer than {limit} characters")
    return value


def _array(data: dict, name: str, where: str, dtype: str, count: int | None = None) -> np.ndarray:
    raw = _get(data, name, bytes, where)
    size = np.dtype(dtype).itemsize
    if len(raw) % size:
        raise ProtocolError(f"{where}.{name}: {len(raw)} bytes is not a whole number of {dtype} values")
    values = np.frombuffer(raw, dtype=dtype)
    if count is not None and len(values) != count:
        raise ProtocolError(f"{where}.{name}: expected {count} values, got {len(values)}")
    return values


def _list(data: dict, name: str, where: str, limit: int = 100_000) -> list:
    value = _get(data, name, list, where)
    if len(value) > limit:
        raise ProtocolError(f"{where}.{name}: more than {limit} entries")
    return value


def _map(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise ProtocolError(f"{where}: expected a map, got {type(value).__name__}")
    return value


# ---------------------------------------------------------------- messages


@dataclass(frozen=True)
class RunInfo:
    """The coordinator's answer to ``info``: what a worker must match."""

    noise_seed: int
    noise_size: int
    noise_checksum: str
    epoch: str
    protocol: int = PROTOCOL_VERSION

    TYPE = "run_info"

    def fields(self) -> dict:
        return {
            "protocol": self.protocol,
            "noise_seed": self.noise_seed,
            "noise_size": self.noise_size,
            "noise_checksum": self.noise_checksum,
            "epoch": self.epoch,
        }

    @classmethod
    def parse(cls, data: dict) -> RunInfo:
        w = cls.TYPE
        return cls(
            _int(data, "noise_seed", w, 0, 2**64 - 1),
            _int(data, "noise_size", w, PARAMETER_COUNT, NOISE_MAX_SIZE),
            _text(data, "noise_checksum", w),
            _text(data, "epoch", w),
            _int(data, "protocol", w),
        )


def _key_text(data: dict, name: str, where: str) -> str:
    """A key-safe text (a worker id, a host name): non-empty, no '/', '*' or whitespace."""
    value = _text(data, name, where, 100)
    if not value or any(c in value for c in "/*$#? \t\n"):
        raise ProtocolError(
            f"{where}.{name}: {value!r} must be non-empty, without '/', '*', '$', '#', '?' or spaces"
        )
    return value


def _hex(data: dict, name: str, where: str, length: int, optional: bool = False) -> str:
    value = _text(data, name, where, length)
    if optional and not value:
        return value
    if len(value) != length or any(c not in "0123456789abcdef" for c in value):
        raise ProtocolError(f"{where}.{name}: expected {length} lowercase hex digits")
    return value


NONCE_HEX = 32
SESSION_HEX = 32
PROOF_HEX = 64


@dataclass(frozen=True)
class Hello:
    """A worker process introducing itself.

    ``fingerprint`` hashes a few fixed rollouts computed by this host: two hosts whose
    CPU, NumPy or Box2D build compute episodes differently have different ones, and
    mixing them would make a run depend on which host ran which job.  ``host`` is the
    name the worker gives for its machine (shown in logs and bans; not verified).
    ``nonce`` is fresh per hello: the reply's proof covers it, so an old reply cannot
    be replayed.  ``local_key`` is set only by the coordinator's own local workers.
    ``session`` is the worker's current session key when it says hello again: only
    the worker holding an id can renew it.
    """

    worker_id: str
    package: str
    noise_checksum: str
    fingerprint: str = ""
    host: str = "unknown"
    nonce: str = "0" * NONCE_HEX
    local_key: str = ""
    session: str = ""
    protocol: int = PROTOCOL_VERSION

    TYPE = "hello"

    def fields(self) -> dict:
        return {
            "worker_id": self.worker_id,
            "protocol": self.protocol,
            "package": self.package,
            "noise_checksum": self.noise_checksum,
            "fingerprint": self.fingerprint,
            "host": self.host,
            "nonce": self.nonce,
            "local_key": self.local_key,
            "session": self.session,
        }

    @classmethod
    def parse(cls, data: dict) -> Hello:
        w = cls.TYPE
        return cls(
            _key_text(data, "worker_id", w),
            _text(data, "package", w),
            _text(data, "noise_checksum", w),
            _text(data, "fingerprint", w, 64),
            _key_text(data, "host", w),
            _hex(data, "nonce", w, NONCE_HEX),
            _text(data, "local_key", w, 64),
            _hex(data, "session", w, SESSION_HEX, optional=True),
            _int(data, "protocol", w),
        )


@dataclass(frozen=True)
class HelloReply:
    """Accepted (with the worker's session key), or refused with the reason (what differs).

    ``final``: trying again cannot help (a version, table or fingerprint mismatch, a
    ban); otherwise the worker retries (the run is full, its liveliness token was not
    seen yet).  ``proof`` is ``reply_proof(secret, nonce, accepted, final, reason,
    epoch, session)``, empty on a run without a secret.  A reply of another protocol
    version is read as a final refusal (it still says what differs), whose proof,
    if any, covers those same fields with ``final`` true and no session.
    """

    accepted: bool
    reason: str
    epoch: str
    final: bool = True
    session: str = ""
    proof: str = ""

    TYPE = "hello_reply"

    def fields(self) -> dict:
        return {
            "accepted": self.accepted,
            "final": self.final,
            "reason": self.reason,
            "epoch": self.epoch,
            "session": self.session,
            "proof": self.proof,
        }

    def proof_fields(self, nonce: str) -> tuple:
        """What the proof covers, in order."""
        return (nonce, self.accepted, self.final, self.reason, self.epoch, self.session)

    @classmethod
    def parse(cls, data: dict) -> HelloReply:
        w = cls.TYPE
        accepted = _get(data, "accepted", bool, w)
        reason, epoch = _text(data, "reason", w, 2000), _text(data, "epoch", w)
        if data.get("v") != PROTOCOL_VERSION:  # a refusal, final: another version cannot work with this one
            return cls(
                False,
                reason,
                epoch,
                True,
                "",
                _hex(data, "proof", w, PROOF_HEX, True) if "proof" in data else "",
            )
        session = _hex(data, "session", w, SESSION_HEX, optional=True)
        if accepted and not session:
            raise ProtocolError(f"{w}.session: an accepted hello needs a session key")
        return cls(
            accepted,
            reason,
            epoch,
            _get(data, "final", bool, w),
            session,
            _hex(data, "proof", w, PROOF_HEX, True),
        )


@dataclass(frozen=True)
class EnvSpec:
    """An environment's identity: its encoding and seed."""

    encoding: EnvEncoding
    seed: int

    def fields(self) -> dict:
        return {"encoding": self.encoding.to_dict(), "seed": self.seed}

    @classmethod
    def parse(cls, data: Any, where: str) -> EnvSpec:
        data = _map(data, where)
        try:
            encoding = EnvEncoding.from_dict(_get(data, "encoding", dict, where))
        except EncodingError as error:
            raise ProtocolError(f"{where}.encoding: {error}") from None
        return cls(encoding, _int(data, "seed", where))


@dataclass(frozen=True)
class Job:
    """One unit of work: rollouts of one parameter vector (perturbed or not) on one env."""

    job_id: int
    kind: str
    params: str
    env: EnvSpec
    max_steps: int
    sigma: float = 0.0
    offsets: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype="<i8"))

    @property
    def rollouts(self) -> int:
        """How many episodes the job runs (its results' length)."""
        return 2 * len(self.offsets) if self.kind == "mirrored" else 1

    def fields(self) -> dict:
        return {
            "id": self.job_id,
            "kind": self.kind,
            "params": self.params,
            "env": self.env.fields(),
            "max_steps": self.max_steps,
            "sigma": self.sigma,
            "offsets": np.asarray(self.offsets, dtype="<i8").tobytes(),
        }

    @classmethod
    def parse(cls, data: Any, where: str) -> Job:
        data = _map(data, where)
        kind = _text(data, "kind", where)
        if kind not in KINDS:
            raise ProtocolError(f"{where}.kind: {kind!r} is not one of {', '.join(KINDS)}")
        env = EnvSpec.parse(data.get("env"), f"{where}.env")
        job = cls(
            _int(data, "id", where),
            kind,
            _text(data, "params", where, 64),
            env,
            _int(data, "max_steps", where, 1, MAX_STEPS_LIMIT),
            _finite(data, "sigma", where),
            _array(data, "offsets", where, "<i8"),
        )
        if kind == "mirrored" and (job.sigma <= 0 or len(job.offsets) == 0):
            raise ProtocolError(f"{where}: a mirrored job needs sigma > 0 and at least one offset")
        if kind == "eval" and len(job.offsets):
            raise ProtocolError(f"{where}.offsets: an eval job has no offsets")
        return job


@dataclass(frozen=True)
class JobBatch:
    """The coordinator's answer to ``work``: jobs (possibly none), or a refusal."""

    epoch: str
    jobs: tuple[Job, ...] = ()
    refused: str = ""

    TYPE = "jobs"

    def fields(self) -> dict:
        return {"epoch": self.epoch, "jobs": [job.fields() for job in self.jobs], "refused": self.refused}

    @classmethod
    def parse(cls, data: dict) -> JobBatch:
        w = cls.TYPE
        jobs = tuple(Job.parse(job, f"jobs.jobs[{i}]") for i, job in enumerate(_list(data, "jobs", w)))
        return cls(_text(data, "epoch", w), jobs, _text(data, "refused", w, 2000))


@dataclass(frozen=True)
class JobResult:
    """The outcome of one job: per rollout its reward, steps and whether it reached the end.

    For a mirrored job, rollout ``2*i`` is theta + sigma*eps_i and ``2*i + 1`` is
    theta - sigma*eps_i.
    """

    job_id: int
    rewards: np.ndarray
    steps: np.ndarray
    reached_end: np.ndarray
    elapsed: float

    def fields(self) -> dict:
        return {
            "id": self.job_id,
            "rewards": np.asarray(self.rewards, dtype="<f8").tobytes(),
            "steps": np.asarray(self.steps, dtype="<i4").tobytes(),
            "reached_end": np.asarray(self.reached_end, dtype="u1").tobytes(),
            "elapsed": self.elapsed,
        }

    @classmethod
    def parse(cls, data: Any, where: str) -> JobResult:
        data = _map(data, where)
        rewards = _array(data, "rewards", where, "<f8")
        count = len(rewards)
        if not np.isfinite(rewards).all():
            raise ProtocolError(f"{where}.rewards: non-finite reward")
        steps = _array(data, "steps", where, "<i4", count)
        if (steps < 0).any():
            raise ProtocolError(f"{where}.steps: negative step count")
        reached = _array(data, "reached_end", where, "u1", count)
        if (reached > 1).any():
            raise ProtocolError(f"{where}.reached_end: flags must be 0 or 1")
        elapsed = _finite(data, "elapsed", where)
        return cls(_int(data, "id", where), rewards, steps, reached.astype(bool), max(elapsed, 0.0))


@dataclass(frozen=True)
class JobFailure:
    """A job a worker could not run, and why; the coordinator re-queues it at once."""

    job_id: int
    reason: str

    def fields(self) -> dict:
        return {"id": self.job_id, "reason": self.reason[:MAX_REASON_CHARS]}

    @classmethod
    def parse(cls, data: Any, where: str) -> JobFailure:
        data = _map(data, where)
        return cls(_int(data, "id", where), _text(data, "reason", where, MAX_REASON_CHARS))


@dataclass(frozen=True)
class WorkRequest:
    """Who asks for work (in the query's attachment): id, epoch, session key, jobs wanted."""

    worker_id: str
    epoch: str
    want: int
    session: str = "0" * SESSION_HEX

    TYPE = "work"

    def fields(self) -> dict:
        return {"worker_id": self.worker_id, "epoch": self.epoch, "session": self.session, "want": self.want}

    @classmethod
    def parse(cls, data: dict) -> WorkRequest:
        w = cls.TYPE
        return cls(
            _key_text(data, "worker_id", w),
            _text(data, "epoch", w),
            _int(data, "want", w, 0, 10_000),
            _hex(data, "session", w, SESSION_HEX),
        )


def results_allowance(jobs: int, rollouts: int) -> int:
    """The largest results payload a worker holding ``jobs`` jobs of ``rollouts`` rollouts may send.

    An encoded result is ~60 bytes plus 13 a rollout, a failure at most ~230; the
    allowance is 1.4 to 3 times an honest batch, so none comes near it, and a sender
    can never make the coordinator decode much more than what it was given to compute.
    """
    return _ALLOWANCE_BASE + _ALLOWANCE_PER_JOB * jobs + _ALLOWANCE_PER_ROLLOUT * rollouts


@dataclass(frozen=True)
class ResultBatch:
    """A worker's results (and failures) for its last batch (the work query's payload)."""

    results: tuple[JobResult, ...] = ()
    failures: tuple[JobFailure, ...] = ()

    TYPE = "results"

    def fields(self) -> dict:
        return {
            "results": [result.fields() for result in self.results],
            "failures": [failure.fields() for failure in self.failures],
        }

    @classmethod
    def parse(cls, data: dict) -> ResultBatch:
        w = cls.TYPE
        results = tuple(
            JobResult.parse(r, f"{w}.results[{i}]") for i, r in enumerate(_list(data, "results", w))
        )
        failures = tuple(
            JobFailure.parse(f, f"{w}.failures[{i}]") for i, f in enumerate(_list(data, "failures", w))
        )
        return cls(results, failures)


@dataclass(frozen=True)
class ParamsRequest:
    """A worker asking for the parameter vector with a content hash (with its session key)."""

    params: str
    worker_id: str = "none"
    session: str = "0" * SESSION_HEX

    TYPE = "params"

    def fields(self) -> dict:
        return {"params": self.params, "worker_id": self.worker_id, "session": self.session}

    @classmethod
    def parse(cls, data: dict) -> ParamsRequest:
        w = cls.TYPE
        return cls(
            _text(data, "params", w, 64),
            _key_text(data, "worker_id", w),
            _hex(data, "session", w, SESSION_HEX),
        )


@dataclass(frozen=True)
class ParamsReply:
    """A parameter vector (float64), or empty with a reason when the hash is unknown."""

    params: str
    values: np.ndarray | None
    reason: str = ""

    TYPE = "params_reply"

    def fields(self) -> dict:
        raw = b"" if self.values is None else np.asarray(self.values, dtype="<f8").tobytes()
        return {"params": self.params, "values": raw, "reason": self.reason}

    @classmethod
    def parse(cls, data: dict) -> ParamsReply:
        w = cls.TYPE
        name = _text(data, "params", w, 64)
        raw = _get(data, "values", bytes, w)
        if not raw:
            return cls(name, None, _text(data, "reason", w, 2000))
        if len(raw) != _PARAMS_BYTES:
            raise ProtocolError(f"{w}.values: expected {_PARAMS_BYTES} bytes, got {len(raw)}")
        try:
            values = check_parameters(np.frombuffer(raw, dtype="<f8"))
        except ParameterError as error:
            raise ProtocolError(f"{w}.values: {error}") from None
        if params_hash(values) != name:
            raise ProtocolError(f"{w}.values: content does not match hash {name}")
        return cls(name, values)


MESSAGE_TYPES = {
    cls.TYPE: cls
    for cls in (RunInfo, Hello, HelloReply, JobBatch, WorkRequest, ResultBatch, ParamsRequest, ParamsReply)
}
# The handshake stays readable across protocol versions, so that a mismatch can be
# refused with a message saying what differs instead of failing to parse.
HANDSHAKE_TYPES = (RunInfo, Hello, HelloReply)
Message = RunInfo | Hello | HelloReply | JobBatch | WorkRequest | ResultBatch | ParamsRequest | ParamsReply


def encode(message: Message) -> bytes:
    """The wire form of a message."""
    return msgpack.packb({"v": PROTOCOL_VERSION, "type": message.TYPE, **message.fields()}, use_bin_type=True)


def decode(data: bytes, expected: type | None = None) -> Message:
    """Parse and check a message; ``expected`` restricts its type (sizes are the caller's to check)."""
    try:
        raw = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as error:  # msgpack raises several unrelated types for bad input
        raise ProtocolError(f"message: not valid msgpack ({type(error).__name__})") from None
    raw = _map(raw, "message")
    version = raw.get("v")
    kind = raw.get("type")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtocolError(f"message.type: unknown type {kind!r}")
    if isinstance(version, bool) or not isinstance(version, int):
        raise ProtocolError(f"message.v: expected an integer protocol version, got {version!r}")
    if version != PROTOCOL_VERSION and cls not in HANDSHAKE_TYPES:
        raise ProtocolError(f"message.v: protocol version {version}, this side speaks {PROTOCOL_VERSION}")
    if expected is not None and cls is not expected:
        raise ProtocolError(f"message.type: expected {expected.TYPE!r}, got {kind!r}")
    return cls.parse(raw)
