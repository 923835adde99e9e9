"""A Box2D world holding one course and gymnasium's bipedal walker.

The walker's bodies, fixtures, joints and motors use exactly the definitions of
gymnasium's BipedalWalker, created in the same order, and the world is stepped with
the same solver iterations, so that episodes compare with the paper's and with
published BipedalWalker results.  What is different is only what surrounds the
physics: a fresh world per episode (so that every reset of an environment replays the
same episode), the terrain as one static body, lean state reads, no per-step
ray-cast callbacks (the lidar is computed from the static course geometry, see
``worker.lidar``) and no solver callbacks into Python (see ``worker.contact_flags``).
"""

from __future__ import annotations

from functools import lru_cache

import Box2D
from Box2D.b2 import edgeShape, fixtureDef, polygonShape, revoluteJointDef

from worker.contact_flags import HULL_TAG, ContactFlags
from worker.course import SCALE, TERRAIN_HEIGHT, TERRAIN_STARTPAD, TERRAIN_STEP, Course

FPS = 50
VIEWPORT_W, VIEWPORT_H = 600, 400
MOTORS_TORQUE = 80.0
SPEED_HIP = 4.0
SPEED_KNEE = 6.0
FRICTION = 2.5
VELOCITY_ITERATIONS = 6 * 30
POSITION_ITERATIONS = 2 * 30
TIME_STEP = 1.0 / FPS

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
    """One episode's physics: build it with a course, then ``step`` it."""

    def __init__(self, course: Course) -> None:
        self.contacts = ContactFlags()
        self.world = Box2D.b2World(contactListener=self.contacts)
        _create_terrain(self.world, course)
        self.hull = self.world.CreateDynamicBody(position=(INIT_X, INIT_Y), fixtures=HULL_FD)
        self.hull.userData = HULL_TAG
        self.hull.ApplyForceToCenter((course.initial_force, 0.0), True)
        self.legs: list[Box2D.b2Body] = []
        self.joints: list[Box2D.b2RevoluteJoint] = []
        for side in (-1, +1):
            self._create_leg(side)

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

    def step(self, action: tuple[float, float, float, float]) -> tuple[float, float, float, list[float]]:
        """Set the motors from actions in [-1, 1] and advance the physics one step.

        Returns the summed |action| (for the torque cost), the hull position and the 14
        non-lidar observations in gymnasium's order.  Unrolled: this is the hot path.
        """
        j0, j1, j2, j3 = self.joints
        a0, a1, a2, a3 = action
        m0, m1, m2, m3 = min(abs(a0), 1.0), min(abs(a1), 1.0), min(abs(a2), 1.0), min(abs(a3), 1.0)
        j0.motorSpeed = SPEED_HIP if a0 > 0 else (-SPEED_HIP if a0 < 0 else 0.0)
        j0.maxMotorTorque = MOTORS_TORQUE * m0
        j1.motorSpeed = SPEED_KNEE if a1 > 0 else (-SPEED_KNEE if a1 < 0 else 0.0)
        j1.maxMotorTorque = MOTORS_TORQUE * m1
        j2.motorSpeed = SPEED_HIP if a2 > 0 else (-SPEED_HIP if a2 < 0 else 0.0)
        j2.maxMotorTorque = MOTORS_TORQUE * m2
        j3.motorSpeed = SPEED_KNEE if a3 > 0 else (-SPEED_KNEE if a3 < 0 else 0.0)
        j3.maxMotorTorque = MOTORS_TORQUE * m3
        self.world.Step(TIME_STEP, VELOCITY_ITERATIONS, POSITION_ITERATIONS)
        hull, contact = self.hull, self.contacts.leg_contact
        position = hull.position
        velocity = hull.linearVelocity
        state = [
            hull.angle,
            ANGULAR_VELOCITY_SCALE * hull.angularVelocity,
            VELOCITY_X_SCALE * velocity.x,
            VELOCITY_Y_SCALE * velocity.y,
            j0.angle,
            j0.speed / SPEED_HIP,
            j1.angle + 1.0,
            j1.speed / SPEED_KNEE,
            contact[0],
            j2.angle,
            j2.speed / SPEED_HIP,
            j3.angle + 1.0,
            j3.speed / SPEED_KNEE,
            contact[1],
        ]
        return m0 + m1 + m2 + m3, position.x, position.y, state

    @property
    def fallen(self) -> bool:
        """Whether the hull has touched the ground (gymnasium's game over)."""
        return self.contacts.hull_touched
