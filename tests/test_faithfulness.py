"""This environment against gymnasium's BipedalWalker on the same course geometry."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gym_reference import GymCourseWalker
from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics

import worker  # noqa: F401

COURSES = {
    "flat": {},
    "roughness": {"roughness": 2.0},
    "stump": {"stump_height": [0.3, 0.6]},
    "gap": {"gap_width": [0.2, 0.8]},
    "stairs": {"step_height": [0.2, 0.4], "step_number": 2},
    "all": {"roughness": 1.0, "stump_height": [0.2, 0.5], "gap_width": [0.2, 0.6], "step_height": [0.2, 0.4],
            "step_number": 2},
}


def _body_state(body) -> tuple[float, ...]:
    return (*body.position, body.angle, *body.linearVelocity, body.angularVelocity)


def _heuristic() -> BipedalWalkerHeuristics:
    controller = BipedalWalkerHeuristics()
    controller.a = np.zeros(4)  # the class shares one mutable action array between instances
    return controller


@pytest.mark.parametrize("name", sorted(COURSES))
def test_same_observations_and_rewards_as_gymnasium(name: str) -> None:
    ours = gym.make("poet/ObstacleCourse-v0", encoding=COURSES[name], seed=1).unwrapped
    reference = GymCourseWalker(ours.terrain_shapes, ours.initial_force)
    obs_ours, _ = ours.reset()
    obs_ref, _ = reference.reset()
    np.testing.assert_allclose(obs_ours, obs_ref, atol=1e-5)
    controller = _heuristic()
    for step in range(600):
        # A walking gait from gymnasium's own heuristic, driven by the reference's
        # observations: the same action sequence reaches the obstacles in both worlds.
        action = controller.step_heuristic(obs_ref)
        obs_ours, r_ours, done_ours, _, _ = ours.step(action)
        obs_ref, r_ref, done_ref, _, _ = reference.step(action)
        np.testing.assert_allclose(obs_ours, obs_ref, atol=1e-5, err_msg=f"step {step}")
        assert r_ours == pytest.approx(r_ref, abs=1e-5), f"step {step}"
        assert done_ours == done_ref, f"step {step}"
        # Same physics, bit for bit, although our terrain is one static body.
        assert _body_state(ours.episode.world.hull) == _body_state(reference.hull), f"step {step}"
        if done_ours:
            break
    assert step >= 150, "the episode is too short to compare anything"
    x = ours.episode.world.hull.position.x
    first_obstacle = ours.course.obstacles[0].x if ours.course.obstacles else 0.0
    assert x > first_obstacle, "the walker never reached an obstacle"


def test_random_actions_match_too() -> None:
    encoding = COURSES["all"]
    ours = gym.make("poet/ObstacleCourse-v0", encoding=encoding, seed=7).unwrapped
    reference = GymCourseWalker(ours.terrain_shapes, ours.initial_force)
    ours.reset()
    reference.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, size=(300, 4))
    for action in actions:
        obs_ours, r_ours, done_ours, _, _ = ours.step(action)
        obs_ref, r_ref, done_ref, _, _ = reference.step(action)
        np.testing.assert_allclose(obs_ours, obs_ref, atol=1e-5)
        assert r_ours == pytest.approx(r_ref, abs=1e-5)
        assert done_ours == done_ref
        if done_ours:
            assert r_ours == -100.0
            break
