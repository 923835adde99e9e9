"""The stateless rollout worker; importing it registers ``poet/ObstacleCourse-v0``.

The registration names both the single environment and the vector one
(``worker.vector_env``), so ``gymnasium.make_vec`` steps K courses in lockstep.
Gymnasium's passive environment checker stays on: it checks the first reset and
step of every ``gymnasium.make``, then costs a wrapper call per step.
"""

import gymnasium

ENV_ID = "poet/ObstacleCourse-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="worker.env:ObstacleCourseEnv",
        vector_entry_point="worker.vector_env:ObstacleCourseVectorEnv",
    )
