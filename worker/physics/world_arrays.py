"""K walker worlds driven and observed as arrays: motor commands in, Box2D's numbers out.

Two ways to do it, with the same results bit for bit:

* ``MemoryWorlds`` reads the bodies' state and writes the joints' motors straight in
  the C++ objects' memory, with one NumPy gather and one scatter for all worlds, at
  the offsets ``worker.physics.box2d_memory`` found.  It computes the joints' angles and
  speeds from their bodies as Box2D's getters do (in float32: bodyB's minus bodyA's,
  minus the reference angle).  Setting a motor through Box2D also wakes the walker's
  bodies; a raw write does not.  A walker's bodies are one island (joined), which
  Box2D puts to sleep as a whole, zeroing its velocities; so a walker whose hull has
  exactly zero angular velocity after a step is woken through the binding (a no-op
  when it was awake), before it can miss a step.
* ``BindingWorlds`` makes the binding's calls, world by world: the fallback, and the
  reference ``MemoryWorlds`` is checked against once per process before it is used.

Both step a selection of their rows (``select``: a lockstep's walkers whose episodes
go on) and take new worlds into given rows (``replace``: the vector environment's
resets), so that a row's episode never depends on what the other rows do.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache

import Box2D
import numpy as np

from protocol.encoding import EnvEncoding
from worker.physics.box2d_memory import Layout, address, find_layout, memory_view, probe_actions
from worker.physics.course import build_course
from worker.physics.walker_world import POSITION_ITERATIONS, TIME_STEP, VELOCITY_ITERATIONS, WalkerWorld

# Columns of the (n, 14) float32 arrays ``step`` returns (see ``WalkerWorld.observe``):
# the hull's six numbers, then the joints' angles and speeds.
HULL_ANGLE, HULL_SPIN, HULL_VX, HULL_VY, HULL_X, HULL_Y = range(6)
_VERIFY_STEPS = 60


class BindingWorlds:
    """The worlds stepped one by one through the binding."""

    def __init__(self, worlds: Sequence[WalkerWorld]) -> None:
        self.worlds = list(worlds)
        self.select(np.arange(len(self.worlds)))

    def select(self, rows: np.ndarray) -> None:
        """Step only these worlds from now on (the others' episodes ended)."""
        self._rows = rows
        self._live = [self.worlds[row] for row in rows.tolist()]

    def replace(self, rows: np.ndarray, worlds: Sequence[WalkerWorld]) -> None:
        """Put new worlds in these rows (new episodes); the selection stays."""
        for row, world in zip(rows.tolist(), worlds):
            self.worlds[row] = world
        self.select(self._rows)

    def step(self, commands: np.ndarray) -> np.ndarray:
        """Set the live worlds' motors (n, 8: speeds, then maximal torques), step each once.

        Returns their (n, 14) float32 state (see ``WalkerWorld.observe``).
        """
        state = np.empty((len(self._live), 14), dtype=np.float32)
        box2d_step = Box2D.b2World.Step  # looked up per call: benchmarks.env_speed times it
        for i, (walker, command) in enumerate(zip(self._live, commands.tolist())):
            walker.drive(command[:4], command[4:])
            box2d_step(walker.world, TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)
            state[i] = walker.observe()
        return state


class MemoryWorlds:
    """The worlds read and driven through their C++ objects' memory (see the module's docstring)."""

    def __init__(self, worlds: Sequence[WalkerWorld], layout: Layout) -> None:
        self.layout = layout
        self.worlds = list(worlds)  # kept alive: the memory below is theirs
        self._fields = np.stack([self._field_addresses(world) for world in self.worlds])
        self._references = np.zeros((len(self.worlds), 8), dtype=np.float32)
        for row, world in enumerate(self.worlds):
            self._references[row, :4] = [joint.GetReferenceAngle() for joint in world.joints]
        self._view()
        self.select(np.arange(len(self.worlds)))

    def _field_addresses(self, world: WalkerWorld) -> np.ndarray:
        """The byte addresses of the 22 words a step reads and the 8 it writes in ``world``.

        Read: the hull's six fields, then the joints' end bodies' angles and spins, then
        their start bodies' (so that ends minus starts is angles, then speeds).  Written:
        the joints' motor speeds, then their maximal torques.
        """
        layout = self.layout
        hull = address(world.hull)
        ends = np.array([address(joint.bodyB) for joint in world.joints])
        starts = np.array([address(joint.bodyA) for joint in world.joints])
        joints = np.array([address(joint) for joint in world.joints])
        hull_fields = [layout.body_angle, layout.body_angular_velocity, layout.body_velocity_x,
                       layout.body_velocity_y, layout.body_position_x, layout.body_position_y]
        return np.concatenate([
            hull + np.array(hull_fields),
            ends + layout.body_angle, ends + layout.body_angular_velocity,
            starts + layout.body_angle, starts + layout.body_angular_velocity,
            joints + layout.joint_motor_speed, joints + layout.joint_max_motor_torque,
        ]).astype(np.int64)

    def _view(self) -> None:
        """One float32 view over the memory of every row's fields, and each field's word in it."""
        # Objects holding floats are aligned to 4 bytes or more (the C++ ABI) and so are
        # the fields' offsets, so every field is a whole number of float32 words from the lowest.
        base = int(self._fields.min())
        self._memory = memory_view(base, (int(self._fields.max()) - base) // 4 + 1)
        words = (self._fields - base) // 4
        self._reads, self._writes = words[:, :22], words[:, 22:]

    def select(self, rows: np.ndarray) -> None:
        """Step only these worlds from now on (the others' episodes ended)."""
        self._rows = rows
        self._live_reads, self._live_writes = self._reads[rows], self._writes[rows]
        self._live_references = self._references[rows]
        self._live_worlds = [self.worlds[row].world for row in rows.tolist()]

    def replace(self, rows: np.ndarray, worlds: Sequence[WalkerWorld]) -> None:
        """Put new worlds in these rows (new episodes); the selection stays.

        Only the new worlds' addresses are looked up (a few microseconds each); the
        view is then remade over all rows, since a new world may lie outside the old one.
        """
        for row, world in zip(rows.tolist(), worlds):
            self.worlds[row] = world
            self._fields[row] = self._field_addresses(world)
            self._references[row, :4] = [joint.GetReferenceAngle() for joint in world.joints]
        self._view()
        self.select(self._rows)

    def step(self, commands: np.ndarray) -> np.ndarray:
        """Set the live worlds' motors (n, 8: speeds, then maximal torques), step each once.

        Returns their (n, 14) float32 state (see ``WalkerWorld.observe``).
        """
        self._memory[self._live_writes] = commands
        box2d_step = Box2D.b2World.Step  # looked up per call: benchmarks.env_speed times it
        for world in self._live_worlds:
            box2d_step(world, TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)
        words = self._memory[self._live_reads]
        state = np.empty((len(words), 14), dtype=np.float32)
        state[:, :6] = words[:, :6]
        np.subtract(words[:, 6:14], words[:, 14:22], out=state[:, 6:])
        state[:, 6:] -= self._live_references
        # Exactly zero spin: maybe asleep, so wake it (see the module's docstring).
        for row in self._rows[words[:, HULL_SPIN] == 0.0].tolist():
            self.worlds[row].wake()
        return state


def _same_steps(layout: Layout) -> bool:
    """Whether probe walkers step bit for bit alike through memory and through the binding."""
    course = build_course(EnvEncoding.from_dict({"roughness": 2.0, "stump_height": [0.4, 0.8]}), 1)
    memory = MemoryWorlds([WalkerWorld(course) for _ in range(3)], layout)
    binding = BindingWorlds([WalkerWorld(course) for _ in range(3)])
    for action in probe_actions(_VERIFY_STEPS):
        actions = np.stack([action, -action, action[::-1]])
        commands = np.concatenate([np.sign(actions) * 4.0, 80.0 * np.abs(actions)], axis=1)
        ours, theirs = memory.step(commands), binding.step(commands)
        if not np.array_equal(ours.view(np.uint32), theirs.view(np.uint32)):
            return False
    return True


@cache
def verified_layout() -> Layout | None:
    """The memory layout, if it was found and gives the binding's steps exactly."""
    layout = find_layout()
    return layout if layout is not None and _same_steps(layout) else None


def world_arrays(worlds: Sequence[WalkerWorld]) -> MemoryWorlds | BindingWorlds:
    """The fastest way to step these worlds that gives the binding's results."""
    layout = verified_layout()
    return BindingWorlds(worlds) if layout is None else MemoryWorlds(worlds, layout)
