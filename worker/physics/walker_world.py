"""A Box2D world holding one course and gymnasium's bipedal walker.

The walker's bodies, fixtures, joints and motors use exactly the definitions of
gymnasium's BipedalWalker, created in the same order, and the world is stepped with
the same solver iterations, so that episodes compare with the paper's and with
published BipedalWalker results.  What is different is only what surrounds the
physics: a fresh world per episode (so that every reset of an environment replays the
same episode), the terrain as one static body, lean state reads, no per-step
ray-cast callbacks (the lidar is computed from the static course geometry, see
``worker.physics.lidar``) and no solver callbacks into Python (see ``worker.physics.contact_flags``).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import Box2D
import numpy as np
from Box2D import _Box2D
from Box2D.b2 import edgeShape, fixtureDef, polygonShape, revoluteJointDef

from worker.physics.contact_flags import HULL_FLAG, HULL_TAG, ContactFlags
from worker.physics.course import SCALE, TERRAIN_HEIGHT, TERRAIN_STARTPAD, TERRAIN_STEP, Course

FPS = 50
VIEWPORT_W, VIEWPORT_H = 600, 400
MOTORS_TORQUE = 80.0
SPEED_HIP = 4.0
SPEED_KNEE = 6.0
FRICTION = 2.5
VELOCITY_ITERATIONS = 6 * 30
POSITION_ITERATIONS = 2 * 30
TIME_STEP = 1.0 / FPS

Action = tuple[float, float, float, float]

HULL_POLY = [(-30, +9), (+6, +9), (+34, +1), (+34, -8), (-30, -8)]
LEG_DOWN = -8 / SCALE
LEG_W, LEG_H = 8 / SCALE, 34 / SCALE
INIT_X = TERRAIN_STEP * TERRAIN_STARTPAD / 2
INIT_Y = TERRAIN_HEIGHT + 2 * LEG_H

TERRAIN_CATEGORY = 0x0001
WALKER_CATEGORY = 0x0020

HULL_FD = fixtureDef(
    shape=polygonShape(vertices=[(x / SCALE, y / SCALE) for x, y in HULL_POLY]),
    density=5.0,
    friction=0.1,
    categoryBits=WALKER_CATEGORY,
    maskBits=TERRAIN_CATEGORY,
    restitution=0.0,
)
UPPER_LEG_FD = fixtureDef(
    shape=polygonShape(box=(LEG_W / 2, LEG_H / 2)),
    density=1.0,
    restitution=0.0,
    categoryBits=WALKER_CATEGORY,
    maskBits=TERRAIN_CATEGORY,
)
LOWER_LEG_FD = fixtureDef(
    shape=polygonShape(box=(0.8 * LEG_W / 2, LEG_H / 2)),
    density=1.0,
    restitution=0.0,
    categoryBits=WALKER_CATEGORY,
    maskBits=TERRAIN_CATEGORY,
)

# Observation scale factors (gymnasium's normalization).
ANGULAR_VELOCITY_SCALE = 2.0 / FPS
VELOCITY_X_SCALE = 0.3 * (VIEWPORT_W / SCALE) / FPS
VELOCITY_Y_SCALE = 0.3 * (VIEWPORT_H / SCALE) / FPS

_STATIC_BODY = Box2D.b2BodyDef(type=Box2D.b2_staticBody)

# The binding's own functions behind the attributes the step reads and writes.  Called
# on an object's raw SWIG pointer (its ``this``), they skip the property and the
# proxy's pointer lookup: about 22 ns a read instead of 70-80 (measured), and ~1 us of
# a walker-step in all.  They run the same C++ as gymnasium's attribute accesses.
_set_motor_speed = _Box2D.b2RevoluteJoint___SetMotorSpeed
_set_max_motor_torque = _Box2D.b2RevoluteJoint___SetMaxMotorTorque
_joint_angle = _Box2D.b2RevoluteJoint___GetJointAngle
_joint_speed = _Box2D.b2RevoluteJoint___GetJointSpeed
_position = _Box2D.b2Body___GetPosition
_linear_velocity = _Box2D.b2Body___GetLinearVelocity
_angle = _Box2D.b2Body___GetAngle
_angular_velocity = _Box2D.b2Body___GetAngularVelocity
_x = _Box2D.b2Vec2_x_get
_y = _Box2D.b2Vec2_y_get


@lru_cache(maxsize=64)
def _terrain_fixtures(course: Course) -> tuple[fixtureDef, ...]:
    """The course's fixture definitions, built once and shared by every world of it.

    Box2D copies a definition (and clones its shape) into each fixture it creates, so
    sharing them between worlds is safe; building them is most of a world's set-up.
    """
    fixtures = []
    for shape in course.shapes:
        if shape.kind == "ground":
            fixture = fixtureDef(
                shape=edgeShape(vertices=list(shape.vertices)),
                friction=FRICTION,
                categoryBits=TERRAIN_CATEGORY,
            )
        else:
            fixture = fixtureDef(shape=polygonShape(vertices=list(shape.vertices)), friction=FRICTION)
        fixtures.append(fixture)
    return tuple(fixtures)


def _create_terrain(world: Box2D.b2World, course: Course) -> None:
    """The course's shapes as fixtures of one static body at the origin, in course order.

    Gymnasium makes a static body per shape.  The physics is the same either way: a
    static body never moves and all of these sit at the origin; contacts are made per
    fixture, in the order of the fixtures' broad-phase proxies (their creation order,
    kept), and a static body adds nothing to the solver's arithmetic.  But Box2D walks
    every body of the world a few times per step, and with hundreds of terrain bodies
    in each of the 64 worlds a worker steps, that walk costs about 5 us a step.  The
    faithfulness tests compare against gymnasium's one-body-per-shape world.
    """
    body = world.CreateBody(_STATIC_BODY)
    for fixture in _terrain_fixtures(course):
        body.CreateFixture(fixture)


class WalkerWorld:
    """One episode's physics: build it with a course, then ``step`` it.

    ``contact_flags`` is where the contact listener records (see ``ContactFlags``).
    """

    def __init__(self, course: Course, contact_flags: np.ndarray | None = None) -> None:
        self.contacts = ContactFlags(contact_flags)
        self.world = Box2D.b2World(contactListener=self.contacts)
        _create_terrain(self.world, course)
        self.hull = self.world.CreateDynamicBody(position=(INIT_X, INIT_Y), fixtures=HULL_FD)
        self.hull.userData = HULL_TAG
        self.hull.ApplyForceToCenter((course.initial_force, 0.0), True)
        self.legs: list[Box2D.b2Body] = []
        self.joints: list[Box2D.b2RevoluteJoint] = []
        for side in (-1, +1):
            self._create_leg(side)
        # The hull's and the joints' raw SWIG pointers, for the binding calls in ``drive``
        # and ``observe``; valid as long as ``self.world`` lives.
        self.pointers = (self.hull.this, *(joint.this for joint in self.joints))

    def _create_leg(self, side: int) -> None:
        upper = self.world.CreateDynamicBody(
            position=(INIT_X, INIT_Y - LEG_H / 2 - LEG_DOWN), angle=side * 0.05, fixtures=UPPER_LEG_FD
        )
        hip = revoluteJointDef(
            bodyA=self.hull, bodyB=upper, localAnchorA=(0, LEG_DOWN), localAnchorB=(0, LEG_H / 2),
            enableMotor=True, enableLimit=True, maxMotorTorque=MOTORS_TORQUE, motorSpeed=side,
            lowerAngle=-0.8, upperAngle=1.1,
        )
        self.legs.append(upper)
        self.joints.append(self.world.CreateJoint(hip))
        lower = self.world.CreateDynamicBody(
            position=(INIT_X, INIT_Y - LEG_H * 3 / 2 - LEG_DOWN), angle=side * 0.05, fixtures=LOWER_LEG_FD
        )
        lower.userData = len(self.legs) // 2
        knee = revoluteJointDef(
            bodyA=upper, bodyB=lower, localAnchorA=(0, -LEG_H / 2), localAnchorB=(0, LEG_H / 2),
            enableMotor=True, enableLimit=True, maxMotorTorque=MOTORS_TORQUE, motorSpeed=1,
            lowerAngle=-1.6, upperAngle=-0.1,
        )
        self.legs.append(lower)
        self.joints.append(self.world.CreateJoint(knee))

    def drive(self, speeds: Sequence[float], torques: Sequence[float]) -> None:
        """Set the four motors' speeds and maximal torques (which also wakes the walker)."""
        _, j0, j1, j2, j3 = self.pointers
        _set_motor_speed(j0, speeds[0])
        _set_max_motor_torque(j0, torques[0])
        _set_motor_speed(j1, speeds[1])
        _set_max_motor_torque(j1, torques[1])
        _set_motor_speed(j2, speeds[2])
        _set_max_motor_torque(j2, torques[2])
        _set_motor_speed(j3, speeds[3])
        _set_max_motor_torque(j3, torques[3])

    def observe(self) -> tuple[float, ...]:
        """Box2D's 14 numbers behind an observation, unscaled.

        The hull's angle, angular velocity, velocity (x, y) and position (x, y), then
        the joints' angles and then their speeds (left hip, left knee, right hip, right
        knee).  The binding's C++ getters compute them in float32.
        """
        hull, j0, j1, j2, j3 = self.pointers
        position = _position(hull)
        velocity = _linear_velocity(hull)
        return (
            _angle(hull), _angular_velocity(hull), _x(velocity), _y(velocity), _x(position), _y(position),
            _joint_angle(j0), _joint_angle(j1), _joint_angle(j2), _joint_angle(j3),
            _joint_speed(j0), _joint_speed(j1), _joint_speed(j2), _joint_speed(j3),
        )

    def wake(self) -> None:
        """Wake the walker's bodies, as setting a motor does (see ``worker.physics.world_arrays``)."""
        for body in (self.hull, *self.legs):
            body.awake = True

    def step(self, action: Action) -> tuple[float, float, float, list[float]]:
        """Set the motors from actions in [-1, 1] and advance the physics one step.

        Returns the summed |action| (for the torque cost), the hull position and the 14
        non-lidar observations in gymnasium's order.  ``worker.environment.walker_rows`` computes the
        same for many walkers at once, as arrays.
        """
        a0, a1, a2, a3 = action
        m0, m1, m2, m3 = min(abs(a0), 1.0), min(abs(a1), 1.0), min(abs(a2), 1.0), min(abs(a3), 1.0)
        self.drive(
            (
                SPEED_HIP if a0 > 0 else (-SPEED_HIP if a0 < 0 else 0.0),
                SPEED_KNEE if a1 > 0 else (-SPEED_KNEE if a1 < 0 else 0.0),
                SPEED_HIP if a2 > 0 else (-SPEED_HIP if a2 < 0 else 0.0),
                SPEED_KNEE if a3 > 0 else (-SPEED_KNEE if a3 < 0 else 0.0),
            ),
            (MOTORS_TORQUE * m0, MOTORS_TORQUE * m1, MOTORS_TORQUE * m2, MOTORS_TORQUE * m3),
        )
        self.world.Step(TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)
        angle, spin, vx, vy, x, y, hip0, knee0, hip1, knee1, hip0_v, knee0_v, hip1_v, knee1_v = self.observe()
        flags = self.contacts.flags
        state = [
            angle,
            ANGULAR_VELOCITY_SCALE * spin,
            VELOCITY_X_SCALE * vx,
            VELOCITY_Y_SCALE * vy,
            hip0,
            hip0_v / SPEED_HIP,
            knee0 + 1.0,
            knee0_v / SPEED_KNEE,
            flags[0],
            hip1,
            hip1_v / SPEED_HIP,
            knee1 + 1.0,
            knee1_v / SPEED_KNEE,
            flags[1],
        ]
        return m0 + m1 + m2 + m3, x, y, state

    @property
    def fallen(self) -> bool:
        """Whether the hull has touched the ground (gymnasium's game over)."""
        return bool(self.contacts.flags[HULL_FLAG])
