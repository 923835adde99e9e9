"""The stateless rollout worker; importing it registers ``poet/ObstacleCourse-v0``."""

import gymnasium

ENV_ID = "poet/ObstacleCourse-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="worker.env:ObstacleCourseEnv", disable_env_checker=True)
