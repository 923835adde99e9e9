"""The stateless rollout worker; importing it registers ``poet/ObstacleCourse-v0``.

The registration names both the single environment and the vector one
(``worker.environment.vector_env``), so ``gymnasium.make_vec`` steps K courses in lockstep.
Gymnasium's passive environment checker stays on: it checks the first reset and
step of every ``gymnasium.make``, then costs a wrapper call per step.

Its rooms: ``physics`` (the course, its Box2D world and the tricks that make it fast),
``environment`` (the gymnasium environments built on it), ``rollouts`` (controllers
on courses, a job batch to its results) and, here, the program: ``client`` (one
process talking to the coordinator) and ``cli`` (``poet-worker``, N such processes).
"""

import gymnasium

ENV_ID = "poet/ObstacleCourse-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="worker.environment.env:ObstacleCourseEnv",
        vector_entry_point="worker.environment.vector_env:ObstacleCourseVectorEnv",
    )
