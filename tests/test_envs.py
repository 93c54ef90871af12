"""The tasks of envs.py (robosuite_tasks.py, robosuite_fix.py): API, layout, seeding, attachment, reward, controller,
disturbance, errors, and that `import envs` leaves robosuite out until a robosuite task is made."""

import functools
import pathlib
import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
import robosuite_tasks

LIFT_TASKS = ("dual-arm-lift", "four-arm-lift", "dual-arm-lift-asym")
ATTACH_TOLERANCE = 0.003  # m: grip site to handle site; measured 0.3-0.8 mm under random actions


@functools.cache
def make(task, **options):
    """One env per task and options for the whole module: building one costs 1-3 s."""
    return gym.make(task, **options)


def handle_distances(sim_env):
    """Distance from each robot's grip site to its pot handle's site, m."""
    data, model = sim_env.sim.data, sim_env.sim.model
    return np.array(
        [
            np.linalg.norm(
                data.site_xpos[model.site_name2id(robot.gripper["right"].important_sites["grip_site"])]
                - data.site_xpos[model.site_name2id(sim_env.pot.important_sites[f"handle{i}"])]
            )
            for i, robot in enumerate(sim_env.robots)
        ]
    )


def lift_action(sim_env, lifting, yielding=False, speed=0.15):
    """Joint-velocity action moving the grip sites of robots in `lifting` up at `speed` m/s.

    The other robots hold still (zero velocity command) or, with `yielding`, command the joint
    velocity they already have, so that their controllers add no resistance beyond gravity.
    """
    model, data = sim_env.sim.model._model, sim_env.sim.data._data
    actions = []
    for i, robot in enumerate(sim_env.robots):
        dofs = robot._ref_joint_vel_indexes
        if i in lifting:
            jac = np.zeros((3, model.nv))
            mujoco.mj_jacSite(model, data, jac, None, robot.eef_site_id["right"])
            J = jac[:, dofs]
            qdot = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), np.array([0.0, 0.0, speed]))
        else:
            qdot = data.qvel[dofs] if yielding else np.zeros(len(dofs))
        actions.append(np.clip(qdot / 0.5, -1.0, 1.0))  # JV actions in [-1, 1] map to +-0.5 rad/s
    return np.concatenate(actions)


def scripted_lift(task, lifting, yielding=False, steps=150, seed=0):
    env = make(task)
    env.reset(seed=seed)
    terms = []
    for _ in range(steps):
        terms.append(env.step(lift_action(env.unwrapped.sim_env, lifting, yielding))[4])
    return terms


@pytest.mark.parametrize("task", envs.TASK_IDS)
def test_check_env_layout_and_seeding(task):
    env = make(task)
    check_env(env.unwrapped, skip_render_check=True)
    layout = env.unwrapped.layout
    obs_slices = [a.obs for a in layout.agents] + [layout.shared_obs]
    assert sum(s.stop - s.start for s in obs_slices) == env.observation_space.shape[0]
    assert sum(a.act.stop - a.act.start for a in layout.agents) == env.action_space.shape[0]
    assert [s.start for s in obs_slices[1:]] == [s.stop for s in obs_slices[:-1]]  # contiguous, in order
    for agent in layout.agents:  # o_i: joint positions and velocities, eef position and quaternion
        assert agent.obs.stop - agent.obs.start == 2 * 7 + 7

    actions = np.random.default_rng(0).uniform(-1, 1, (30, env.action_space.shape[0]))
    rollouts = []
    for instance in (env, env, gym.make(task)):  # twice the same env, then a new one
        obs, _ = instance.reset(seed=123)
        rollouts.append([obs] + [instance.step(a)[0] for a in actions])
    np.testing.assert_array_equal(np.array(rollouts[0]), np.array(rollouts[1]))
    np.testing.assert_array_equal(np.array(rollouts[0]), np.array(rollouts[2]))
    assert not np.array_equal(env.reset(seed=124)[0], rollouts[0][0])


@pytest.mark.parametrize("task", envs.TASK_IDS)
def test_lean_step_reproduces_robosuites_step(task):
    options = {"force_range": (300.0, 350.0)} if task in LIFT_TASKS else {}
    trajectories = []
    for lean in (True, False):
        env = make(task, lean=lean, **options)
        env.reset(seed=7)
        rng, trajectory = np.random.default_rng(7), []
        for _ in range(120):  # through the disturbance window
            obs, reward, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
            data = env.unwrapped.sim_env.sim.data
            trajectory.append(np.concatenate([obs, data.qpos, data.qvel, data.ctrl, [reward]]))
        trajectories.append(np.array(trajectory))
    np.testing.assert_array_equal(trajectories[0], trajectories[1])  # bit for bit


@pytest.mark.parametrize("task", LIFT_TASKS)
def test_handles_stay_attached_for_a_full_episode(task):
    env = make(task)
    env.reset(seed=1)
    assert handle_distances(env.unwrapped.sim_env).max() < 1e-3  # IK put each grip site on its handle
    rng, worst, steps, truncated = np.random.default_rng(1), 0.0, 0, False
    start = env.unwrapped.sim_env.sim.data.qpos.copy()
    while not truncated:
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        assert not terminated
        worst, steps = max(worst, handle_distances(env.unwrapped.sim_env).max()), steps + 1
    assert steps == envs.HORIZON
    assert worst < ATTACH_TOLERANCE
    assert np.abs(env.unwrapped.sim_env.sim.data.qpos - start).max() > 0.1  # the arms did move


def test_lift_reward_hand_computed_values():
    cos15 = np.cos(np.deg2rad(15))
    cases = [  # (d, cos tilt, expected reward): the product form, see envs.lift_reward
        (0.0, 1.0, 0.0),  # on the table, level
        (0.2, cos15, 0.0),  # tilted 15 degrees > 10
        (0.2, 1.0, 10 * 0.15 / 3),  # level at 0.2 m
        (0.4, 1.0, 1.0),  # level above 0.35 m
        (0.35, 1.0, 1.0),  # continuous at the success height
    ]
    for d, cos, expected in cases:
        assert envs.lift_reward(d, cos)[0] == pytest.approx(expected)
    assert envs.lift_reward(0.4, 1.0)[1]["success"] and not envs.lift_reward(0.4, cos15)[1]["success"]
    grid = [envs.lift_reward(d, c)[0] for d in np.linspace(0, 1.5, 301) for c in np.linspace(0.9, 1, 21)]
    assert max(grid) == pytest.approx(1.0)


@pytest.mark.parametrize("task", LIFT_TASKS)
def test_lift_reward_from_constructed_pot_states(task):
    env = make(task)
    env.reset(seed=0)
    sim_env = env.unwrapped.sim_env
    joint = sim_env.pot.joints[0]
    resting = sim_env.sim.data.get_joint_qpos(joint).copy()
    table_z = sim_env.sim.data.site_xpos[sim_env.table_top_id][2]
    tilt15 = np.array([np.cos(np.deg2rad(7.5)), np.sin(np.deg2rad(7.5)), 0, 0])  # wxyz, 15 degrees about x
    for height, quat, expected in [
        (0.0, (1, 0, 0, 0), 0.0),
        (0.2, tilt15, 0.0),
        (0.2, (1, 0, 0, 0), 0.5),
        (0.4, (1, 0, 0, 0), 1.0),
    ]:
        qpos = resting.copy()
        qpos[2] = table_z + sim_env.pot.top_offset[2] + height  # pot centre above the table surface
        qpos[3:] = quat
        sim_env.sim.data.set_joint_qpos(joint, qpos)
        sim_env.sim.forward()
        assert sim_env.pot_height() == pytest.approx(height, abs=1e-9)
        assert sim_env.reward() == pytest.approx(expected)


def test_peg_in_hole_reward_is_robosuites_shaped_reward_with_its_terms():
    env = make("dual-arm-peg-in-hole")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        _, reward, _, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        shaped = info["reach"] + info["perpendicular"] + info["parallel"] + info["alignment"] + info["success"]
        assert reward == pytest.approx(shaped / 5.0)  # robosuite: reward_scale / 5 times the sum
        assert 0.0 < reward <= 1.0


@pytest.mark.parametrize("task, steps", [("dual-arm-lift", 100), ("four-arm-lift", 200)])
def test_all_arms_lift_the_pot_level_but_one_arm_cannot(task, steps):
    n = len(make(task).unwrapped.layout.agents)
    together = scripted_lift(task, lifting=tuple(range(n)), steps=steps)
    assert together[-1]["success"] and together[-1]["pot_height"] > envs.SUCCESS_HEIGHT
    # One arm driven up, the others yielding (the most help they can give without lifting):
    # the pot tilts past 10 degrees and never counts as lifted.
    alone = scripted_lift(task, lifting=(0,), yielding=True)
    assert min(t["r_dir"] for t in alone) == 0.0
    assert not any(t["success"] for t in alone)
    # The others holding still: the pot tilts (two arms) or does not move at all (four arms).
    held = scripted_lift(task, lifting=(0,))
    assert not any(t["success"] for t in held)
    if n == 2:
        assert min(t["r_dir"] for t in held) == 0.0
    else:
        assert max(t["pot_height"] for t in held) < 0.02


def test_four_arm_pot_is_too_heavy_for_two_arms():
    # Two opposite arms lifting while the other two yield: the pot hangs level between the
    # lifting handles, so only its weight keeps them from reaching the success height.
    pair = scripted_lift("four-arm-lift", lifting=(0, 1), yielding=True, steps=200)
    assert max(t["pot_height"] for t in pair) < envs.SUCCESS_HEIGHT
    assert max(t["pot_height"] for t in pair) > 0.1  # they do lift it: this is the weight, not a jam


def test_joint_velocity_controller_tracks_a_constant_command():
    env = make("dual-arm-peg-in-hole")  # free arms: nothing attached to a pot
    env.reset(seed=0)
    sim_env = env.unwrapped.sim_env
    action = np.tile([0.4, -0.3, 0.3, 0.4, -0.4, 0.3, -0.3], 2)
    for _ in range(5):
        env.step(action)
    achieved = np.concatenate([sim_env.sim.data.qvel[r._ref_joint_vel_indexes] for r in sim_env.robots])
    np.testing.assert_allclose(achieved, 0.5 * action, atol=0.01)  # rad/s; measured error ~0.002


def test_upstream_joint_velocity_controller_is_still_broken():
    """Canary: when this fails, robosuite fixed JointVelocityController; delete robosuite_fix.py (its docstring says how)."""
    from robosuite.controllers.parts.generic.joint_vel import JointVelocityController

    sim_env = make("dual-arm-lift").unwrapped.sim_env
    params = dict(sim_env.robots[0].composite_controller.part_controller_config["right"])
    with pytest.raises(AttributeError, match="torque_compensation"):
        JointVelocityController(interpolator=None, **params)


def test_disturbance_moves_the_pot_only_inside_the_window():
    calm, pushed = make("dual-arm-lift"), make("dual-arm-lift", force_range=(300.0, 350.0))
    actions = np.zeros((120, calm.action_space.shape[0]))
    pots, forces = [], []
    for env in (calm, pushed):
        env.reset(seed=3)
        sim_env = env.unwrapped.sim_env
        pot, f = [], []
        for a in actions:
            env.step(a)
            pot.append(sim_env.sim.data.body_xpos[sim_env.pot_body_id].copy())
            f.append(sim_env.sim.data.xfrc_applied[sim_env.pot_body_id].copy())
        pots.append(np.array(pot))
        forces.append(np.array(f))
    lo, hi = envs.FORCE_WINDOW
    inside = np.arange(len(actions))
    inside = (inside >= lo) & (inside <= hi)
    assert np.all(forces[0] == 0)
    assert np.all(forces[1][~inside] == 0) and np.all(forces[1][inside, 3:] == 0)
    magnitudes = np.abs(forces[1][inside, :3])
    assert magnitudes.min() >= 300.0 and magnitudes.max() <= 350.0
    assert len(np.unique(np.sign(forces[1][inside, :3]))) == 2  # random signs
    np.testing.assert_array_equal(pots[0][:lo], pots[1][:lo])  # same rollout until the force starts
    assert np.linalg.norm(pots[0][lo + 5 :] - pots[1][lo + 5 :], axis=1).max() > 0.02  # m


def test_asymmetric_task_action_sizes():
    env = make("dual-arm-lift-asym")
    panda, sawyer = env.unwrapped.layout.agents
    assert (panda.robot, sawyer.robot) == ("Panda", "Sawyer")
    assert panda.act.stop - panda.act.start == 7  # Panda's joints, joint velocity
    assert sawyer.act.stop - sawyer.act.start == 6  # robosuite's OSC_POSE: 3 position + 3 rotation deltas
    assert env.action_space.shape == (13,)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(task="dual-arm-lfit"), ["'dual-arm-lfit'", "four-arm-lift", "dual-arm-peg-in-hole"]),
        (dict(task="dual-arm-lift", force_range=(100.0, 50.0)), ["(100.0, 50.0)", "lo <= hi"]),
        (dict(task="dual-arm-lift", force_range=(-10.0, 50.0)), ["(-10.0, 50.0)", "0 <= lo"]),
        (dict(task="four-arm-lift", robots=("Panda", "Panda")), ["4 robots", "got 2"]),
        (dict(task="dual-arm-lift", robots=("Panda", "Pnada")), ["Pnada", "Sawyer"]),
        (dict(task="dual-arm-peg-in-hole", force_range=(0.0, 50.0)), ["lift tasks only"]),
    ],
)
def test_bad_input_gives_one_clear_error(kwargs, words):
    with pytest.raises(ValueError) as error:
        robosuite_tasks.RobosuiteTask(**kwargs)
    for word in words:
        assert word in str(error.value)


def test_registered_with_gymnasium():
    env = make("four-arm-lift")
    assert env.spec.id == "four-arm-lift" and env.spec.max_episode_steps == envs.HORIZON
    assert set(envs.TASK_IDS) <= set(gym.registry)
    assert env.unwrapped.substeps == 25  # 2 ms physics steps per 50 ms control step


def test_import_envs_leaves_robosuite_out_until_a_robosuite_task_is_made():
    # a fresh interpreter: this one has imported robosuite already
    code = """
import sys
import gymnasium as gym
import envs
heavy = lambda: [m for m in ("robosuite", "mujoco") if m in sys.modules]
assert not heavy(), f"import envs imported {heavy()}"
gym.make("Pendulum-v1").reset(seed=0)
gym.make("cooperative-bar").reset(seed=0)
assert not heavy(), f"a numpy task imported {heavy()}"
env = gym.make("dual-arm-peg-in-hole")
env.reset(seed=0)
assert heavy() == ["robosuite", "mujoco"] and type(env.unwrapped).__module__ == "robosuite_tasks"
"""
    root = pathlib.Path(envs.__file__).parent
    result = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, result.stderr[-3000:]


def test_a_task_builds_in_a_spawned_vector_env_worker():
    # a spawned worker starts with gymnasium's ids only: "envs:<id>" imports envs there, the entry point robosuite_tasks
    vec_env = gym.vector.AsyncVectorEnv([functools.partial(gym.make, "envs:dual-arm-peg-in-hole")], context="spawn")
    try:
        obs, _ = vec_env.reset(seed=0)
        np.testing.assert_array_equal(obs[0], make("dual-arm-peg-in-hole").reset(seed=0)[0])
        assert vec_env.step(np.zeros((1, 14)))[0].shape == (1, make("dual-arm-peg-in-hole").observation_space.shape[0])
    finally:
        vec_env.close()


def test_render_rgb_array():
    env = make("four-arm-lift", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # a scene, not a blank buffer


# fields of the compiled model that the peg's radius changes (found by comparing two rebuilt models)
PEG_MODEL_FIELDS = (
    "geom_size",
    "geom_rbound",
    "geom_aabb",
    "bvh_aabb",
    "body_mass",
    "body_inertia",
    "body_subtreemass",
    "body_invweight0",
    "dof_M0",
    "dof_invweight0",
    "actuator_acc0",
    "cam_poscom0",
    "light_poscom0",
)


def test_peg_soft_reset_draws_the_radius_a_rebuild_would():
    rebuilt, soft = make("dual-arm-peg-in-hole", hard_reset=True), make("dual-arm-peg-in-hole")
    radii = []
    for seed in (3, 4):
        obs_rebuilt, _ = rebuilt.reset(seed=seed)
        obs_soft, _ = soft.reset(seed=seed)
        peg = soft.unwrapped.sim_env.peg.size
        np.testing.assert_array_equal(peg, rebuilt.unwrapped.sim_env.peg.size)  # the same draws, in the same order
        radii.append(peg[0])
        np.testing.assert_array_equal(obs_soft, obs_rebuilt)  # the joints' noise follows the radius's draws
        m_rebuilt, m_soft = rebuilt.unwrapped.sim_env.sim.model._model, soft.unwrapped.sim_env.sim.model._model
        for field in PEG_MODEL_FIELDS:
            np.testing.assert_allclose(
                getattr(m_soft, field), getattr(m_rebuilt, field), rtol=1e-12, atol=1e-15, err_msg=field
            )
        # float-level differences in the derived constants, grown by the contacts. Measured over 10 seeds x 500
        # random steps: observations within 1.8e-4 of the rebuilt model's, rewards 1.3e-6, returns 1.5e-7 relative
        rng = np.random.default_rng(seed)
        for _ in range(200):
            action = rng.uniform(-1, 1, soft.action_space.shape)
            o_soft, r_soft, *_ = soft.step(action)
            o_rebuilt, r_rebuilt, *_ = rebuilt.step(action)
            np.testing.assert_allclose(o_soft, o_rebuilt, atol=1e-3)
            assert r_soft == pytest.approx(r_rebuilt, abs=1e-4)
    assert abs(radii[0] - radii[1]) > 1e-3  # each episode its own peg: the comparison above can fail


def test_stock_robosuite_task_is_robosuites_own_with_the_benchmarks_observation():
    env = gym.make("robosuite-TwoArmPegInHole-PandaPanda-OSC_POSE")
    sim_env = env.unwrapped.sim_env
    assert type(sim_env).__name__ == "TwoArmPegInHole" and sim_env.reward_shaping and not sim_env.hard_reset
    assert [type(r.composite_controller.part_controllers["right"]).__name__ for r in sim_env.robots] == [
        "OperationalSpaceController"
    ] * 2
    # robosuite 1.0's observation: object-state (17) + per Panda sin, cos, joint velocities (7 each), eef pose (7)
    assert env.observation_space.shape == (17 + 2 * 28,) and env.action_space.shape == (12,)
    obs, info = env.reset(seed=5)
    robot0 = obs[17 : 17 + 28]
    np.testing.assert_allclose(robot0[:7] ** 2 + robot0[7:14] ** 2, 1.0, rtol=1e-5)  # sin^2 + cos^2
    np.testing.assert_array_equal(env.reset(seed=5)[0], obs)
    assert not np.array_equal(env.reset(seed=6)[0], obs)
    # the reward is robosuite's shaped one, recomputed from the state; the time limit truncates
    steps, done = 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == pytest.approx(sim_env.reward()) and not terminated and 0 <= reward <= 1
        steps, done = steps + 1, terminated or truncated
    assert steps == envs.HORIZON and truncated and "success" in info


def test_stock_robosuite_bad_input_names_the_valid_values():
    with pytest.raises(ValueError, match="unknown controller 'OSC'.*OSC_POSE"):
        gym.make("robosuite-stock", env_name="TwoArmPegInHole", robots=("Panda", "Panda"), controller="OSC")
    with pytest.raises(ValueError, match="unknown robosuite env_name 'PegInHoles'.*TwoArmPegInHole"):
        gym.make("robosuite-stock", env_name="PegInHoles", robots=("Panda",))


def test_cooperative_bar_reward_termination_and_layout():
    env = gym.make("cooperative-bar")
    check_env(env.unwrapped, skip_render_check=True)
    bar = env.unwrapped
    assert [(a.obs, a.act) for a in bar.layout.agents] == [(slice(0, 2), slice(0, 2)), (slice(2, 4), slice(2, 4))]
    assert bar.layout.shared_obs == slice(4, 8)
    env.reset(seed=0)
    bar.points, bar.goal = np.array([[0.0, 0.0], [0.4, 0.0]]), np.array([0.2, 0.3])
    # agent 0 moves +x by 0.1: points (0.1, 0), (0.4, 0); centre (0.25, 0); half-length 0.15
    obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(obs, [0.1, 0.0, 0.4, 0.0, 0.2, 0.3, 0.25, 0.0], atol=1e-6)
    assert reward == pytest.approx(-np.hypot(0.05, 0.3) - abs(0.15 - 0.25))
    assert not terminated and not truncated
    # one step from the goal, both agents moving in step: a terminal state, the episode ends
    bar.points, bar.goal = np.array([[-0.25, 0.0], [0.25, 0.0]]), np.array([0.0, 0.09])
    obs, reward, terminated, truncated, info = env.step(np.array([0.0, 1.0, 0.0, 1.0]))
    assert terminated and info["success"] and reward == pytest.approx(-0.01)
    # one agent alone moves the centre by half its motion and breaks the shape
    bar.points = np.array([[-0.25, 0.0], [0.25, 0.0]])
    _, _, _, _, info = env.step(np.array([0.0, 1.0, 0.0, 0.0]))
    assert info["goal_distance"] == pytest.approx(0.09 - 0.05) and info["shape_error"] > 0.0
    # the time limit truncates
    env.reset(seed=1)
    for t in range(50):
        *_, terminated, truncated, _ = env.step(np.zeros(4))
    assert truncated and not terminated
    with pytest.raises(ValueError, match="n_agents must be at least 2"):
        gym.make("cooperative-bar", n_agents=1)
    assert gym.make("cooperative-bar", n_agents=4).unwrapped.layout.n_agents == 4
