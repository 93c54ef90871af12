"""The lean step's OSC_POSE (robosuite_tasks.py's `_LeanOperationalSpace`) against robosuite's own
`OperationalSpaceController`, on dual-arm-lift-asym's Sawyer, with the paper's disturbance on the pot."""

import functools

import gymnasium as gym
import numpy as np
import pytest

import envs

TASK = "dual-arm-lift-asym"
FORCE = (300.0, 350.0)  # N per axis, the paper's largest disturbance


@functools.cache
def make(**options):
    return gym.make(TASK, force_range=FORCE, **options)


def rollout(env, seed, steps):
    """Per control step: observation, qpos, qvel, the last substep's ctrl (both arms' torques) and reward."""
    env.reset(seed=seed)
    rng, rows = np.random.default_rng(seed), []
    for _ in range(steps):
        obs, reward, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        data = env.unwrapped.sim_env.sim.data
        rows.append(np.concatenate([obs, data.qpos, data.qvel, data.ctrl, [reward]]))
    return np.array(rows)


def test_lean_osc_torques_equal_robosuites_controller_at_every_substep(monkeypatch):
    """robosuite steps the env; before each of its `robot.control` calls the lean law computes the Sawyer's
    torques from the same MuJoCo state: equal bit for bit (the same operations in the same order, on
    arrays of the same layout, through robosuite's own numba helpers), so the tolerance is zero."""
    task = make(lean=False).unwrapped
    task.reset(seed=5)
    robot, osc = task.sim_env.robots[1], task._osc[1]  # the lean law is built (and reset) with lean=False too
    control, torques = robot.control, []

    def checked_control(action, policy_step=False):
        model, data = task.sim_env.sim.model._model, task.sim_env.sim.data._data
        if policy_step:
            full = np.zeros(task.action_space.shape)
            full[osc.action] = action
            osc.set_goal(data, full)
        osc.apply(model, data)
        lean = data.ctrl[osc.ctrl].copy()
        control(action, policy_step=policy_step)
        torques.append((lean, data.ctrl[osc.ctrl].copy()))

    monkeypatch.setattr(robot, "control", checked_control)
    rng = np.random.default_rng(5)
    for _ in range(300):  # through the disturbance window (steps 10-100) and 200 steps beyond
        task.step(rng.uniform(-1, 1, task.action_space.shape))
    lean, robosuite = map(np.array, zip(*torques))
    assert lean.shape == (300 * task.substeps, 7)
    assert np.abs(robosuite).max() > 5.0 and (np.abs(robosuite) == osc.high).any()  # loaded, and clipped at times
    np.testing.assert_array_equal(lean, robosuite)


def test_lean_step_reproduces_robosuites_step_over_a_full_episode():
    lean, robosuite = (rollout(make(lean=flag), seed=3, steps=envs.HORIZON) for flag in (True, False))
    np.testing.assert_array_equal(lean, robosuite)  # bit for bit, as the torques at every substep


def test_lean_osc_follows_the_rebuilt_robot_after_a_hard_reset():
    lean, robosuite = (
        np.concatenate([rollout(make(lean=flag, hard_reset=True), seed, 20) for seed in (1, 2)]) for flag in (True, False)
    )
    np.testing.assert_array_equal(lean, robosuite)


def test_dual_arm_lift_asym_steps_lean_by_default(monkeypatch):
    def robosuites_control(action, policy_step=False):
        pytest.fail("the default step ran robosuite's robot.control")

    env = gym.make(TASK)
    assert env.unwrapped.lean
    for robot in env.unwrapped.sim_env.robots:  # neither arm goes through robosuite's controllers
        monkeypatch.setattr(robot, "control", robosuites_control)
    env.reset(seed=0)
    env.step(np.zeros(env.action_space.shape))
