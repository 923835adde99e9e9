"""Where Box2D keeps the walker's state in its C++ objects, found by looking, not assumed.

A lockstep reads 14 numbers from each of its walkers and sets 8 every step.  Through
the binding that is 22 calls per walker (~3 us of a ~60 us walker-step); straight from
the objects' memory it is one NumPy gather and one scatter for all of them
(``worker.physics.world_arrays``).  That needs the byte offsets of the fields inside
``b2Body`` and ``b2RevoluteJoint``, which depend on the Box2D build.  So they are
found here: a probe walker is stepped with changing motor commands, and after every
step each value the binding reports is looked for among its object's 32-bit words.  A
field's offset is the one word that held its value in every body (every joint) after
every step; where any field has no such word, or more than one, there is no layout
and the lockstep goes through the binding.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from functools import cache

import Box2D
import numpy as np

from protocol.encoding import EnvEncoding
from worker.physics.course import build_course
from worker.physics.walker_world import WalkerWorld

# Bytes searched from the start of each object: more than the fields' offsets and less
# than the objects' sizes in the 32- and 64-bit builds of Box2D 2.3.
BODY_BYTES = 128
JOINT_BYTES = 192
_PROBE_STEPS = 40


@dataclass(frozen=True)
class Layout:
    """Byte offsets of float32 fields: in every ``b2Body``, then in every ``b2RevoluteJoint``."""

    body_angle: int
    body_angular_velocity: int
    body_velocity_x: int
    body_velocity_y: int
    body_position_x: int
    body_position_y: int
    joint_motor_speed: int
    joint_max_motor_torque: int


def address(box2d_object: object) -> int:
    """The address of the C++ object behind a binding proxy."""
    return int(box2d_object.this)


def _words(box2d_object: object, length: int) -> np.ndarray:
    """The object's first ``length`` bytes, as float32 words (a copy)."""
    return np.frombuffer(ctypes.string_at(address(box2d_object), length), dtype=np.float32)


def _body_values(body: Box2D.b2Body) -> dict[str, float]:
    velocity, position = body.linearVelocity, body.position
    return {
        "body_angle": body.angle,
        "body_angular_velocity": body.angularVelocity,
        "body_velocity_x": velocity.x,
        "body_velocity_y": velocity.y,
        "body_position_x": position.x,
        "body_position_y": position.y,
    }


def _joint_values(joint: Box2D.b2RevoluteJoint) -> dict[str, float]:
    return {"joint_motor_speed": joint.motorSpeed, "joint_max_motor_torque": joint.GetMaxMotorTorque()}


def _narrow(candidates: dict[str, set[int]], values: dict[str, float], words: np.ndarray) -> None:
    """Keep, for each field, the byte offsets whose word holds the field's current value."""
    for field, value in values.items():
        found = np.flatnonzero(words == np.float32(value)) * 4
        candidates[field] = candidates.get(field, set(found.tolist())) & set(found.tolist())


def probe_actions(steps: int) -> np.ndarray:
    """Changing motor commands (steps, 4) for probe walkers: every sign and many torques."""
    return np.random.default_rng(2026).uniform(-1.0, 1.0, size=(steps, 4))


@cache
def find_layout() -> Layout | None:
    """The offsets of the fields a lockstep reads and writes, or None where they are ambiguous."""
    walker = WalkerWorld(build_course(EnvEncoding(), 0))
    candidates: dict[str, set[int]] = {}
    for action in probe_actions(_PROBE_STEPS).tolist():
        walker.step(tuple(action))
        for body in (walker.hull, *walker.legs):
            _narrow(candidates, _body_values(body), _words(body, BODY_BYTES))
        for joint in walker.joints:
            _narrow(candidates, _joint_values(joint), _words(joint, JOINT_BYTES))
    if any(len(offsets) != 1 for offsets in candidates.values()):
        return None
    return Layout(**{field: offsets.pop() for field, offsets in candidates.items()})


class _Memory:
    """The array interface of float32 words from ``base`` on: what NumPy needs to view them."""

    def __init__(self, base: int, words: int) -> None:
        self.__array_interface__ = {
            "data": (base, False), "shape": (words,), "typestr": "<f4", "version": 3,
        }


def memory_view(base: int, words: int) -> np.ndarray:
    """A writable float32 array over process memory at ``base``: index it only where objects live."""
    return np.asarray(_Memory(base, words))
