"""The wire messages: every type round-trips, and every check of every field names the field.

Valid messages are written out below as the maps another implementation would send (the wire
form, ``protocol/messages.py``'s docstring); each bad case changes one field of one of them
and must be refused with the exact text naming that field, so a check that goes missing, or
that starts blaming another field, fails its own case.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import msgpack
import numpy as np
import pytest

from protocol.controller import PARAMETER_COUNT
from protocol.encoding import EnvEncoding
from protocol.messages import (
    MAX_MESSAGE_BYTES,
    MAX_RESULTS_BYTES,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    EnvSpec,
    Hello,
    HelloReply,
    Job,
    JobBatch,
    JobFailure,
    JobResult,
    ParamsReply,
    ParamsRequest,
    ProtocolError,
    ResultBatch,
    RunInfo,
    WorkRequest,
    decode,
    encode,
    params_hash,
    results_allowance,
)

MAX_INT = 2**63 - 1
THETA = np.linspace(-1.0, 1.0, PARAMETER_COUNT)
SESSION = "5e" * 16
CHECKSUM = "ab" * 32
KEY_CHARACTERS = "must be non-empty, without '/', '*', '$', '#', '?' or spaces"


def f64(*values: float) -> bytes:
    return np.array(values, dtype="<f8").tobytes()


def i32(*values: int) -> bytes:
    return np.array(values, dtype="<i4").tobytes()


# ------------------------------------------------------------------ valid wire maps

# An encoding travels with every gene named, absent ones as None (EnvEncoding.to_dict).
NO_OBSTACLES = {
    "roughness": 0.0,
    "stump_height": None,
    "gap_width": None,
    "step_height": None,
    "step_number": None,
}

MIRRORED_JOB = {
    "id": 7,
    "kind": "mirrored",
    "params": "ab" * 16,
    "env": {"encoding": {**NO_OBSTACLES, "stump_height": [0.2, 0.4]}, "seed": 3},
    "max_steps": 100,
    "sigma": 0.1,
    "offsets": np.array([5, 9], dtype="<i8").tobytes(),
}
EVAL_JOB = {
    "id": 8,
    "kind": "eval",
    "params": "cd" * 16,
    "env": {"encoding": NO_OBSTACLES, "seed": 4},
    "max_steps": 2000,
    "sigma": 0.0,
    "offsets": b"",
}
RESULT = {
    "id": 7,
    "rewards": f64(1.5, -2.0, 3.25, 0.0),
    "steps": i32(10, 20, 30, 40),
    "reached_end": bytes([0, 1, 0, 0]),
    "elapsed": 0.5,
}
WIRE: dict[str, dict[str, Any]] = {
    "run_info": {
        "v": 3,
        "type": "run_info",
        "protocol": 3,
        "noise_seed": 0,
        "noise_size": 2**18,
        "noise_checksum": CHECKSUM,
        "epoch": "e1",
    },
    "hello": {
        "v": 3,
        "type": "hello",
        "worker_id": "host-12-abc",
        "protocol": 3,
        "package": "0.1.0",
        "noise_checksum": CHECKSUM,
        "fingerprint": "f" * 32,
        "host": "host",
        "nonce": "0123456789abcdef" * 2,
        "local_key": "",
        "session": "",
    },
    "hello_reply": {
        "v": 3,
        "type": "hello_reply",
        "accepted": True,
        "final": False,
        "reason": "",
        "epoch": "e1",
        "session": SESSION,
        "proof": "cd" * 32,
    },
    "jobs": {"v": 3, "type": "jobs", "epoch": "e1", "jobs": [MIRRORED_JOB, EVAL_JOB], "refused": ""},
    "work": {
        "v": 3,
        "type": "work",
        "worker_id": "host-12-abc",
        "epoch": "e1",
        "session": SESSION,
        "want": 4,
    },
    "results": {"v": 3, "type": "results", "results": [RESULT], "failures": [{"id": 8, "reason": "boom"}]},
    "params": {"v": 3, "type": "params", "params": "ab" * 16, "worker_id": "host-12-abc", "session": SESSION},
    "params_reply": {
        "v": 3,
        "type": "params_reply",
        "params": params_hash(THETA),
        "values": THETA.astype("<f8").tobytes(),
        "reason": "",
    },
}

# What each valid map decodes to, written out by hand.
STUMPS = EnvEncoding(stump_height=(0.2, 0.4))
DECODED = {
    "run_info": RunInfo(0, 2**18, CHECKSUM, "e1"),
    "hello": Hello("host-12-abc", "0.1.0", CHECKSUM, "f" * 32, "host", "0123456789abcdef" * 2),
    "hello_reply": HelloReply(True, "", "e1", False, SESSION, "cd" * 32),
    "jobs": JobBatch(
        "e1",
        (
            Job(7, "mirrored", "ab" * 16, EnvSpec(STUMPS, 3), 100, 0.1, np.array([5, 9])),
            Job(8, "eval", "cd" * 16, EnvSpec(EnvEncoding(), 4), 2000),
        ),
    ),
    "work": WorkRequest("host-12-abc", "e1", 4, SESSION),
    "results": ResultBatch(
        (
            JobResult(
                7,
                np.array([1.5, -2.0, 3.25, 0.0]),
                np.array([10, 20, 30, 40]),
                np.array([0, 1, 0, 0]) == 1,
                0.5,
            ),
        ),
        (JobFailure(8, "boom"),),
    ),
    "params": ParamsRequest("ab" * 16, "host-12-abc", SESSION),
    "params_reply": ParamsReply(params_hash(THETA), THETA),
}
# Messages of every type and variant, for the round trip.
MESSAGES = [
    *DECODED.values(),
    Hello("w", "0.1.0", CHECKSUM, session=SESSION, local_key="k" * 64),
    HelloReply(False, "noise table checksum: worker 00 differs", "e1", final=True),
    JobBatch("e1", refused="stale epoch e0: say hello again"),
    JobBatch("e1"),
    ResultBatch(),
    ParamsReply("ab" * 16, None, "unknown parameters abab"),
    WorkRequest("w", "e1", 0),
]


def plain(value: object) -> object:
    """A message as nested tuples, arrays as (dtype, values): comparable with ==."""
    if dataclasses.is_dataclass(value):
        return (type(value).__name__, *(plain(getattr(value, f.name)) for f in dataclasses.fields(value)))
    if isinstance(value, np.ndarray):
        return ("array", value.dtype.kind, value.tolist())
    if isinstance(value, tuple | list):
        return tuple(plain(item) for item in value)
    return value


def packed(wire: dict[str, Any]) -> bytes:
    return msgpack.packb(wire, use_bin_type=True)


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize("message", MESSAGES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips(message: object) -> None:
    decoded = decode(encode(message), type(message))
    assert plain(decoded) == plain(message)
    assert type(decoded) is type(message)


@pytest.mark.parametrize("kind", list(WIRE))
def test_the_wire_form_decodes_to_the_message_and_back(kind: str) -> None:
    decoded = decode(packed(WIRE[kind]))
    assert plain(decoded) == plain(DECODED[kind])
    assert msgpack.unpackb(encode(decoded), raw=False) == WIRE[kind]


def test_decoded_arrays_have_the_wire_types() -> None:
    batch = decode(packed(WIRE["results"]), ResultBatch)
    (result,) = batch.results
    assert (result.rewards.dtype, result.steps.dtype, result.reached_end.dtype) == ("<f8", "<i4", bool)
    jobs = decode(packed(WIRE["jobs"]), JobBatch).jobs
    assert jobs[0].offsets.dtype == "<i8" and jobs[0].rollouts == 4 and jobs[1].rollouts == 1


def test_a_refusal_of_another_protocol_version_is_still_read() -> None:
    """Version-tolerant handshake: a v4 reply reads as a final refusal that says what differs."""
    future = {"v": 4, "type": "hello_reply", "accepted": True, "reason": "protocol 4", "epoch": "e9"}
    assert decode(packed(future), HelloReply) == HelloReply(False, "protocol 4", "e9", True, "", "")
    assert decode(packed({**WIRE["run_info"], "v": 4}), RunInfo) == DECODED["run_info"]


def test_params_hash_is_the_sha256_of_the_little_endian_values() -> None:
    import hashlib

    assert params_hash(THETA) == hashlib.sha256(THETA.astype("<f8").tobytes()).hexdigest()[:32]
    assert params_hash(THETA.astype(">f8")) == params_hash(THETA)


# ------------------------------------------------------------------ every check of every field

MISSING = object()
Path = tuple[str | int, ...]


def changed(kind: str, path: Path, value: object) -> dict[str, Any]:
    """The valid map of ``kind`` with the field at ``path`` set to ``value`` (or removed)."""
    wire = copy.deepcopy(WIRE[kind])
    *parents, last = path
    target: Any = wire
    for step in parents:
        target = target[step]
    if value is MISSING:
        del target[last]
    else:
        target[last] = value
    return wire


def where(kind: str, path: Path) -> str:
    """A field's name as errors give it: ``jobs.jobs[0].env.seed``."""
    text = kind
    for step in path:
        text += f"[{step}]" if isinstance(step, int) else f".{step}"
    return text


def case(kind: str, path: Path, value: object, message: str, name: str) -> Any:
    return pytest.param(kind, path, value, message, id=f"{where(kind, path)}-{name}")


def field_paths(wire: dict[str, Any]) -> list[tuple[Path, object]]:
    """Every field of a wire map, nested ones (the first job, result, failure, env) included."""
    paths: list[tuple[Path, object]] = []

    def walk(prefix: Path, value: object) -> None:
        paths.append((prefix, value))
        if isinstance(value, dict) and prefix[-1] != "encoding":  # an encoding has its own tests
            for name, inner in value.items():
                walk((*prefix, name), inner)
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            walk((*prefix, 0), value[0])

    for name, value in wire.items():
        if name not in ("v", "type"):
            walk((name,), value)
    return [(path, value) for path, value in paths if not isinstance(path[-1], int)]


NAN_REWARD = f64(1.0, math.nan, 0.0, 0.0)
BAD_FIELDS = [
    # run_info
    case("run_info", ("noise_seed",), True, "run_info.noise_seed: expected int, got a boolean", "bool"),
    case(
        "run_info", ("noise_seed",), -1, "run_info.noise_seed: -1 is outside [0, 18446744073709551615]", "neg"
    ),
    case(
        "run_info", ("noise_size",), 2803, "run_info.noise_size: 2803 is outside [2804, 2147483648]", "small"
    ),
    case(
        "run_info",
        ("noise_size",),
        2**31 + 1,
        "run_info.noise_size: 2147483649 is outside [2804, 2147483648]",
        "big",
    ),
    case("run_info", ("epoch",), None, "run_info.epoch: expected str, got NoneType", "none"),
    case("run_info", ("protocol",), -1, f"run_info.protocol: -1 is outside [0, {MAX_INT}]", "neg"),
    # hello
    case("hello", ("worker_id",), "", f"hello.worker_id: '' {KEY_CHARACTERS}", "empty"),
    *[
        case(
            "hello",
            ("worker_id",),
            f"w{c}1",
            f"hello.worker_id: {f'w{c}1'!r} {KEY_CHARACTERS}",
            f"char{ord(c)}",
        )
        for c in "/*$#? \t\n"
    ],
    case("hello", ("package",), 1.0, "hello.package: expected str, got float", "float"),
    case("hello", ("host",), "my host", f"hello.host: 'my host' {KEY_CHARACTERS}", "space"),
    case("hello", ("host",), "", f"hello.host: '' {KEY_CHARACTERS}", "empty"),
    case("hello", ("nonce",), "0" * 31, "hello.nonce: expected 32 lowercase hex digits", "short"),
    case("hello", ("nonce",), "A" * 32, "hello.nonce: expected 32 lowercase hex digits", "upper"),
    case("hello", ("nonce",), "", "hello.nonce: expected 32 lowercase hex digits", "empty"),
    case("hello", ("session",), "g" * 32, "hello.session: expected 32 lowercase hex digits", "not-hex"),
    # hello_reply
    case("hello_reply", ("final",), "yes", "hello_reply.final: expected bool, got str", "text"),
    case(
        "hello_reply",
        ("session",),
        "",
        "hello_reply.session: an accepted hello needs a session key",
        "accepted-none",
    ),
    case(
        "hello_reply",
        ("session",),
        "5E" * 16,
        "hello_reply.session: expected 32 lowercase hex digits",
        "upper",
    ),
    case("hello_reply", ("proof",), "0" * 63, "hello_reply.proof: expected 64 lowercase hex digits", "short"),
    # jobs
    case("jobs", ("jobs", 0), [1], "jobs.jobs[0]: expected a map, got list", "list"),
    case(
        "jobs",
        ("jobs", 0, "kind"),
        "rollout",
        "jobs.jobs[0].kind: 'rollout' is not one of mirrored, eval",
        "bad",
    ),
    case(
        "jobs",
        ("jobs", 0, "env", "encoding"),
        [1],
        "jobs.jobs[0].env.encoding: expected dict, got list",
        "list",
    ),
    case(
        "jobs",
        ("jobs", 0, "env", "encoding"),
        {"roughness": -1.0},
        "jobs.jobs[0].env.encoding: roughness: must not be negative, got -1.0",
        "invalid",
    ),
    case(
        "jobs", ("jobs", 1, "env", "seed"), -1, f"jobs.jobs[1].env.seed: -1 is outside [0, {MAX_INT}]", "neg"
    ),
    case("jobs", ("jobs", 0, "id"), -5, f"jobs.jobs[0].id: -5 is outside [0, {MAX_INT}]", "neg"),
    case("jobs", ("jobs", 0, "max_steps"), 0, "jobs.jobs[0].max_steps: 0 is outside [1, 100000]", "zero"),
    case(
        "jobs",
        ("jobs", 1, "max_steps"),
        100_001,
        "jobs.jobs[1].max_steps: 100001 is outside [1, 100000]",
        "big",
    ),
    case("jobs", ("jobs", 0, "sigma"), math.inf, "jobs.jobs[0].sigma: must be finite, got inf", "inf"),
    case("jobs", ("jobs", 0, "sigma"), math.nan, "jobs.jobs[0].sigma: must be finite, got nan", "nan"),
    case(
        "jobs",
        ("jobs", 0, "offsets"),
        bytes(12),
        "jobs.jobs[0].offsets: 12 bytes is not a whole number of <i8 values",
        "ragged",
    ),
    case("jobs", ("jobs", 0, "offsets"), [1, 2], "jobs.jobs[0].offsets: expected bytes, got list", "list"),
    case(
        "jobs",
        ("jobs", 0, "sigma"),
        0.0,
        "jobs.jobs[0]: a mirrored job needs sigma > 0 and at least one offset",
        "s0",
    ),
    case(
        "jobs",
        ("jobs", 0, "offsets"),
        b"",
        "jobs.jobs[0]: a mirrored job needs sigma > 0 and at least one offset",
        "o0",
    ),
    case(
        "jobs", ("jobs", 1, "offsets"), bytes(8), "jobs.jobs[1].offsets: an eval job has no offsets", "eval"
    ),
    # work
    case("work", ("want",), -1, "work.want: -1 is outside [0, 10000]", "neg"),
    case("work", ("want",), 10_001, "work.want: 10001 is outside [0, 10000]", "big"),
    case("work", ("session",), "", "work.session: expected 32 lowercase hex digits", "empty"),
    case("work", ("worker_id",), "a*", f"work.worker_id: 'a*' {KEY_CHARACTERS}", "star"),
    # results
    case("results", ("results",), {}, "results.results: expected list, got dict", "map"),
    case("results", ("results", 0), "x", "results.results[0]: expected a map, got str", "text"),
    case(
        "results",
        ("results", 0, "rewards"),
        bytes(7),
        "results.results[0].rewards: 7 bytes is not a whole number of <f8 values",
        "ragged",
    ),
    case(
        "results",
        ("results", 0, "rewards"),
        NAN_REWARD,
        "results.results[0].rewards: non-finite reward",
        "nan",
    ),
    case(
        "results",
        ("results", 0, "rewards"),
        f64(1.0, -math.inf, 0.0, 0.0),
        "results.results[0].rewards: non-finite reward",
        "inf",
    ),
    case(
        "results",
        ("results", 0, "steps"),
        i32(1, 2, 3),
        "results.results[0].steps: expected 4 values, got 3",
        "count",
    ),
    case(
        "results",
        ("results", 0, "steps"),
        i32(1, -1, 3, 4),
        "results.results[0].steps: negative step count",
        "neg",
    ),
    case(
        "results",
        ("results", 0, "reached_end"),
        bytes([0, 2, 0, 0]),
        "results.results[0].reached_end: flags must be 0 or 1",
        "two",
    ),
    case(
        "results",
        ("results", 0, "reached_end"),
        bytes(3),
        "results.results[0].reached_end: expected 4 values, got 3",
        "count",
    ),
    case(
        "results",
        ("results", 0, "elapsed"),
        math.inf,
        "results.results[0].elapsed: must be finite, got inf",
        "inf",
    ),
    case("results", ("results", 0, "id"), True, "results.results[0].id: expected int, got a boolean", "bool"),
    case(
        "results", ("failures", 0, "id"), -1, f"results.failures[0].id: -1 is outside [0, {MAX_INT}]", "neg"
    ),
    case("results", ("failures", 0), 8, "results.failures[0]: expected a map, got int", "int"),
    # params
    case("params", ("worker_id",), "", f"params.worker_id: '' {KEY_CHARACTERS}", "empty"),
    case("params", ("session",), "x", "params.session: expected 32 lowercase hex digits", "short"),
    # params_reply
    case(
        "params_reply",
        ("values",),
        bytes(8),
        f"params_reply.values: expected {8 * PARAMETER_COUNT} bytes, got 8",
        "short",
    ),
    case(
        "params_reply",
        ("values",),
        np.where(np.arange(PARAMETER_COUNT) == 3, np.nan, THETA).astype("<f8").tobytes(),
        "params_reply.values: controller parameters: non-finite value at index 3",
        "nan",
    ),
    case(
        "params_reply",
        ("params",),
        "0" * 32,
        f"params_reply.values: content does not match hash {'0' * 32}",
        "hash",
    ),
]


# The length limit of every text field (hex fields: their exact length).
TEXT_LIMITS: dict[tuple[str, Path], int] = {
    ("run_info", ("noise_checksum",)): 200,
    ("run_info", ("epoch",)): 200,
    ("hello", ("worker_id",)): 100,
    ("hello", ("package",)): 200,
    ("hello", ("noise_checksum",)): 200,
    ("hello", ("fingerprint",)): 64,
    ("hello", ("host",)): 100,
    ("hello", ("nonce",)): 32,
    ("hello", ("local_key",)): 64,
    ("hello", ("session",)): 32,
    ("hello_reply", ("reason",)): 2000,
    ("hello_reply", ("epoch",)): 200,
    ("hello_reply", ("session",)): 32,
    ("hello_reply", ("proof",)): 64,
    ("jobs", ("epoch",)): 200,
    ("jobs", ("refused",)): 2000,
    ("jobs", ("jobs", 0, "kind")): 200,
    ("jobs", ("jobs", 0, "params")): 64,
    ("work", ("worker_id",)): 100,
    ("work", ("epoch",)): 200,
    ("work", ("session",)): 32,
    ("results", ("failures", 0, "reason")): 200,
    ("params", ("params",)): 64,
    ("params", ("worker_id",)): 100,
    ("params", ("session",)): 32,
    ("params_reply", ("params",)): 64,
}
# At its limit a field is still read; these would then fail another check, which other cases test.
NOT_VALID_AT_THE_LIMIT = {("jobs", ("jobs", 0, "kind")), ("params_reply", ("params",))}


@pytest.mark.parametrize(
    ("kind", "path", "limit"),
    [pytest.param(kind, path, limit, id=where(kind, path)) for (kind, path), limit in TEXT_LIMITS.items()],
)
def test_every_text_field_has_its_length_limit(kind: str, path: Path, limit: int) -> None:
    with pytest.raises(ProtocolError) as error:
        decode(packed(changed(kind, path, "a" * (limit + 1))))
    assert str(error.value) == f"{where(kind, path)}: longer than {limit} characters"
    if (kind, path) not in NOT_VALID_AT_THE_LIMIT:  # "a" is a word, a key and a hex digit alike
        decode(packed(changed(kind, path, "a" * limit)))


def test_the_limits_cover_every_text_field() -> None:
    texts = {
        (kind, path)
        for kind, wire in WIRE.items()
        for path, value in field_paths(wire)
        if isinstance(value, str)
    }
    # The reason of a reply with values is not read (an unknown-parameters reply's is, below).
    assert texts == set(TEXT_LIMITS) | {("params_reply", ("reason",))}


# For a field whose valid value has this type: a value of another type, and the words naming
# the expected one (a number may be an int or a float).
WRONG_TYPE = {
    str: (7, "expected str, got int"),
    int: ("7", "expected int, got str"),
    float: ("7", "expected int or float, got str"),
    bool: (1, "expected bool, got int"),
    bytes: ("7", "expected bytes, got str"),
    list: ("7", "expected list, got str"),
}


def missing_or_mistyped(kind: str, path: Path, value: object) -> list[Any]:
    """The field left out, and given a value of another type."""
    name = where(kind, path)
    if path[-1] == "encoding":  # read as a dict (its own checks are test_encoding.py's)
        missing, (bad, text) = "missing", ("7", "expected dict, got str")
    elif isinstance(value, dict):  # a map is read before its fields, absent or not
        missing, (bad, text) = "expected a map, got NoneType", ("7", "expected a map, got str")
    else:
        missing, (bad, text) = "missing", WRONG_TYPE[type(value)]
    return [
        case(kind, path, MISSING, f"{name}: {missing}", "missing"),
        case(kind, path, bad, f"{name}: {text}", "type"),
    ]


MISSING_OR_MISTYPED = [
    param
    for kind, wire in WIRE.items()
    for path, value in field_paths(wire)
    if (kind, path) != ("params_reply", ("reason",))  # read only when there are no values (below)
    for param in missing_or_mistyped(kind, path, value)
]


@pytest.mark.parametrize(("kind", "path", "value", "message"), MISSING_OR_MISTYPED + BAD_FIELDS)
def test_every_check_of_every_field_names_the_field(
    kind: str, path: Path, value: object, message: str
) -> None:
    with pytest.raises(ProtocolError) as error:
        decode(packed(changed(kind, path, value)))
    assert str(error.value) == message


@pytest.mark.parametrize(
    ("kind", "path", "value"),
    [
        pytest.param("run_info", ("noise_size",), 2804, id="noise_size-smallest"),
        pytest.param("run_info", ("noise_size",), 2**31, id="noise_size-largest"),
        pytest.param("run_info", ("noise_seed",), 2**64 - 1, id="noise_seed-largest"),
        pytest.param("hello", ("worker_id",), "w.-_:9", id="worker_id-punctuation"),
        pytest.param("hello", ("session",), SESSION, id="hello-session-renewed"),
        pytest.param("hello_reply", ("proof",), "", id="proof-none"),
        pytest.param("jobs", ("jobs", 0, "max_steps"), 1, id="max_steps-1"),
        pytest.param("jobs", ("jobs", 0, "max_steps"), 100_000, id="max_steps-100000"),
        pytest.param("jobs", ("jobs", 0, "sigma"), 5e-324, id="sigma-tiny"),
        pytest.param("jobs", ("jobs", 1, "sigma"), 0, id="eval-sigma-int"),
        pytest.param("jobs", ("jobs",), [], id="no-jobs"),
        pytest.param("work", ("want",), 0, id="want-0"),
        pytest.param("work", ("want",), 10_000, id="want-10000"),
        pytest.param("results", ("results", 0, "steps"), i32(0, 0, 0, 0), id="steps-0"),
        pytest.param("results", ("results", 0, "reached_end"), bytes([1, 1, 1, 1]), id="all-reached"),
    ],
)
def test_values_at_the_edge_of_each_range_are_accepted(kind: str, path: Path, value: object) -> None:
    decoded = decode(packed(changed(kind, path, value)))
    assert msgpack.unpackb(encode(decoded), raw=False) == changed(kind, path, value)


def test_a_negative_elapsed_time_reads_as_zero() -> None:
    """A worker's clock may step back; the time is only shown, so it is clamped, not refused."""
    (result,) = decode(packed(changed("results", ("results", 0, "elapsed"), -3.0)), ResultBatch).results
    assert result.elapsed == 0.0


def test_the_reason_of_an_unknown_parameters_reply_is_checked() -> None:
    wire = {**WIRE["params_reply"], "values": b"", "reason": "r" * 2001}
    with pytest.raises(ProtocolError) as error:
        decode(packed(wire), ParamsReply)
    assert str(error.value) == "params_reply.reason: longer than 2000 characters"


def test_lists_are_capped_before_their_entries_are_read() -> None:
    wire = {**WIRE["results"], "failures": [0] * 100_001}
    with pytest.raises(ProtocolError) as error:
        decode(packed(wire), ResultBatch)
    assert str(error.value) == "results.failures: more than 100000 entries"
    at_the_cap = {**WIRE["results"], "failures": [0] * 100_000}  # read: its first entry is refused
    with pytest.raises(ProtocolError, match=r"^results\.failures\[0\]"):
        decode(packed(at_the_cap), ResultBatch)


def test_the_size_limits_are_the_protocols() -> None:
    # Both sides and the router size their buffers and refusals from these: changing one is a protocol change.
    assert (MAX_MESSAGE_BYTES, MAX_RESULTS_BYTES) == (16 * 2**10, 16 * 2**20)
    assert results_allowance(0, 0) == 4096
    assert results_allowance(3, 70) == 4096 + 3 * 320 + 70 * 32


def test_a_hello_reply_is_final_unless_it_says_otherwise() -> None:
    assert HelloReply(accepted=True, reason="", epoch="e").final is True


def envelope(**changes: object) -> bytes:
    return packed({**WIRE["work"], **changes})


@pytest.mark.parametrize(
    ("data", "expected", "message"),
    [
        pytest.param(packed([1, 2]), None, "message: expected a map, got list", id="not-a-map"),
        pytest.param(envelope(type="nope"), None, "message.type: unknown type 'nope'", id="unknown-type"),
        pytest.param(envelope(type=5), None, "message.type: unknown type 5", id="type-not-text"),
        pytest.param(
            packed({k: v for k, v in WIRE["work"].items() if k != "type"}),
            None,
            "message.type: unknown type None",
            id="no-type",
        ),
        pytest.param(
            envelope(v="2"), None, "message.v: expected an integer protocol version, got '2'", id="v-text"
        ),
        pytest.param(
            envelope(v=True), None, "message.v: expected an integer protocol version, got True", id="v-bool"
        ),
        pytest.param(
            envelope(v=4),
            None,
            f"message.v: protocol version 4, this side speaks {PROTOCOL_VERSION}",
            id="v-other",
        ),
        pytest.param(
            envelope(), RunInfo, "message.type: expected 'run_info', got 'work'", id="unexpected-type"
        ),
    ],
)
def test_the_envelope_is_checked(data: bytes, expected: type | None, message: str) -> None:
    with pytest.raises(ProtocolError) as error:
        decode(data, expected)
    assert str(error.value) == message


# Plain ids: ``repr`` of bytes gives ids that pytest escapes again, so a run naming them (mutmut's)
# cannot select them.
@pytest.mark.parametrize(
    "data",
    [b"", b"\xc1", b"\x92\x01", packed(WIRE["work"])[:-3]],
    ids=["empty", "never-used-byte", "array-short-of-an-item", "cut-short"],
)
def test_bytes_that_are_not_msgpack_are_refused(data: bytes) -> None:
    with pytest.raises(ProtocolError, match=r"^message: not valid msgpack \(\w+\)$"):
        decode(data)


def test_the_table_covers_every_message_type() -> None:
    tested = {param.values[0] for param in BAD_FIELDS}
    assert tested == set(WIRE) == {cls.TYPE for cls in {type(m) for m in MESSAGES}}


def test_every_decoded_message_and_its_parts_are_immutable() -> None:
    decoded = [decode(packed(wire)) for wire in WIRE.values()]
    batch = next(m for m in decoded if isinstance(m, JobBatch))
    results = next(m for m in decoded if isinstance(m, ResultBatch))
    parts = [batch.jobs[0], batch.jobs[0].env, results.results[0], results.failures[0]]
    seen = set()
    for message in decoded + parts:
        name = dataclasses.fields(message)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(message, name, getattr(message, name))
        seen.add(type(message))
    assert seen == set(MESSAGE_TYPES.values()) | {Job, EnvSpec, JobResult, JobFailure}


def test_a_map_with_a_key_that_is_not_text_is_not_valid_msgpack_here() -> None:
    with pytest.raises(ProtocolError) as error:
        decode(msgpack.packb({**WIRE["run_info"], 1: "one"}, use_bin_type=True), RunInfo)
    assert str(error.value) == "message: not valid msgpack (ValueError)"
