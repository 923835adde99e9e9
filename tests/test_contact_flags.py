"""The contact listener: Begin/End events reach Python, PreSolve/PostSolve stay in C++."""

from __future__ import annotations

import os

import Box2D
import numpy as np
import pytest

from protocol.controller import initial_parameters
from protocol.encoding import EnvEncoding
from worker.physics import contact_flags
from worker.physics.contact_flags import ContactFlags, solve_callbacks_skip_python
from worker.rollouts.rollout import rollout_batch

COURSE = EnvEncoding.from_dict(
    {"roughness": 1.0, "stump_height": [0.3, 0.8], "step_height": [0.3, 0.6], "step_number": 2}
)


class _Counting(ContactFlags):
    def __init__(self) -> None:
        super().__init__()
        self.calls = {"begin": 0, "end": 0, "pre": 0, "post": 0}

    def BeginContact(self, contact: Box2D.b2Contact) -> None:  # noqa: N802
        self.calls["begin"] += 1
        super().BeginContact(contact)

    def EndContact(self, contact: Box2D.b2Contact) -> None:  # noqa: N802
        self.calls["end"] += 1
        super().EndContact(contact)

    def PreSolve(self, contact: Box2D.b2Contact, manifold: Box2D.b2Manifold) -> None:  # noqa: N802
        self.calls["pre"] += 1

    def PostSolve(self, contact: Box2D.b2Contact, impulse: Box2D.b2ContactImpulse) -> None:  # noqa: N802
        self.calls["post"] += 1


def _bounce(listener: ContactFlags) -> None:
    """A box tagged as leg 0 dropped onto an edge, bouncing off it once."""
    world = Box2D.b2World(contactListener=listener)
    world.CreateStaticBody(shapes=Box2D.b2EdgeShape(vertices=[(-5, 0), (5, 0)]))
    box = world.CreateDynamicBody(
        position=(0, 0.6),
        fixtures=Box2D.b2FixtureDef(shape=Box2D.b2PolygonShape(box=(0.5, 0.5)), restitution=0.9),
    )
    box.userData = 0
    for _ in range(15):
        world.Step(1 / 50, 6, 2)


@pytest.mark.skipif(os.name == "nt", reason="the virtual-table patch is for the Itanium C++ ABI only")
def test_solve_callbacks_never_enter_python_but_begin_and_end_do() -> None:
    assert solve_callbacks_skip_python()
    listener = _Counting()
    _bounce(listener)
    assert listener.calls["begin"] >= 1 and listener.calls["end"] >= 1
    assert listener.calls["pre"] == listener.calls["post"] == 0
    assert listener.flags[0] == 0.0, "the box bounced off: its last event was an End"


def test_unpatched_listener_calls_python_and_gives_the_same_episodes(monkeypatch: pytest.MonkeyPatch) -> None:
    params = np.stack([initial_parameters(seed) for seed in range(4)])
    envs = [(COURSE, seed) for seed in range(4)]
    patched = rollout_batch(params, envs, max_steps=300)
    monkeypatch.setattr(contact_flags, "_table_without_solve_callbacks", lambda: None)
    listener = _Counting()
    _bounce(listener)
    assert listener.calls["pre"] > 0 and listener.calls["post"] > 0
    assert rollout_batch(params, envs, max_steps=300) == patched
