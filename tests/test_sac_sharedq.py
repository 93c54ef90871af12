"""Tests of sac_sharedq.py: what the critic and the actors see, tiny runs on every task, checkpoints, errors.

    pytest tests/test_sac_sharedq.py            # the default suite (about 40 s on 2 cores)
"""

import math
import os
import types

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
import sac_sharedq
from helpers import assert_each_env_rows_chain, only_after, scalars

KEYS = {
    "charts/episodic_return", "charts/episodic_length", "charts/SPS",
    "losses/qf1_values", "losses/qf2_values", "losses/qf1_loss", "losses/qf2_loss", "losses/qf_loss",
    "losses/actor_loss", "losses/alpha", "losses/alpha_loss",
}
# a made-up three-agent layout with unequal parts: o_1 = obs[0:5], o_2 = obs[5:9], o_3 = obs[9:15],
# o_c = obs[15:18]; u_1 = act[0:3], u_2 = act[3:5], u_3 = act[5:9]
LAYOUT = envs.Layout(
    (envs.Agent("A", slice(0, 5), slice(0, 3)), envs.Agent("B", slice(5, 9), slice(3, 5)), envs.Agent("C", slice(9, 15), slice(5, 9))),
    slice(15, 18),
)


def stub_env(layout=LAYOUT):
    """What the modules read from a task: its layout and its spaces (no simulator)."""
    obs_dim, act_dim = layout.shared_obs.stop, layout.agents[-1].act.stop
    env = types.SimpleNamespace(
        layout=layout, observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
        action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
    )
    env.unwrapped = env
    return env


def tiny_args(tmp_path, **overrides):
    """A run of four 30-step episodes with small networks, updates after 60 steps."""
    fields = dict(
        env="dual-arm-lift", seed=1, total_timesteps=120, learning_starts=60, batch_size=16, hidden_dim=32,
        buffer_size=10_000, max_episode_steps=30, eval_frequency=0, eval_episodes=1, runs_dir=str(tmp_path / "runs"),
    )
    fields.update(overrides)
    return sac_sharedq.Args(**fields)


def batch(env, n=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    return torch.randn(n, obs_dim, generator=g), torch.rand(n, act_dim, generator=g) * 2 - 1


@pytest.fixture(scope="module")
def asym_env():
    env = gym.make("dual-arm-lift-asym")
    yield env
    env.close()


@pytest.mark.parametrize("layout_of", ["stub", "dual-arm-lift-asym"])
def test_central_critic_sees_every_observation_part_and_every_action(layout_of, request):
    env = stub_env() if layout_of == "stub" else request.getfixturevalue("asym_env")
    layout = env.unwrapped.layout
    torch.manual_seed(0)
    qf = sac_sharedq.SoftQNetwork(env, 16)
    assert qf.fc1.in_features == env.observation_space.shape[0] + env.action_space.shape[0]
    obs, actions = batch(env)
    with torch.no_grad():
        reference = qf(obs, actions)
        parts = [("obs", agent.obs) for agent in layout.agents] + [("obs", layout.shared_obs)] + [("act", a.act) for a in layout.agents]
        for part, where in parts:
            o, u = obs.clone(), actions.clone()
            if part == "obs":
                o[:, where] += 1.0
            else:
                u[:, where] = -u[:, where]
            assert (qf(o, u) - reference).abs().min() > 0, (part, where)  # every sample's Q moved


@pytest.mark.parametrize("layout_of", ["stub", "dual-arm-lift-asym"])
def test_each_actor_sees_only_its_own_observation_and_the_shared_one(layout_of, request):
    env = stub_env() if layout_of == "stub" else request.getfixturevalue("asym_env")
    layout = env.unwrapped.layout
    torch.manual_seed(0)
    policy = sac_sharedq.Policy(env, 16)
    obs, _ = batch(env)

    def outputs(o):
        with torch.no_grad():
            torch.manual_seed(7)
            return policy.get_action(o)

    reference = outputs(obs)
    for j, other in enumerate(layout.agents + (types.SimpleNamespace(obs=layout.shared_obs),)):
        o = obs.clone()
        o[:, other.obs] += torch.randn_like(o[:, other.obs])
        sample, log_prob, mean = outputs(o)
        for i, agent in enumerate(layout.agents):
            unchanged = [torch.equal(sample[:, agent.act], reference[0][:, agent.act]), torch.equal(log_prob[:, i], reference[1][:, i]),
                         torch.equal(mean[:, agent.act], reference[2][:, agent.act])]
            # pi_i changes with o_i and o_c (j == N) and with no other agent's o_j
            assert all(unchanged) if j not in (i, len(layout.agents)) else not any(unchanged), (i, j, unchanged)


def test_modules_follow_the_layout_and_the_mean_action_draws_no_noise():
    env = stub_env()
    torch.manual_seed(0)
    policy = sac_sharedq.Policy(env, 16)
    assert [a.fc_mean.out_features for a in policy.actors] == [3, 2, 4]  # u_i's sizes
    assert [a.fc1.in_features for a in policy.actors] == [5 + 3, 4 + 3, 6 + 3]  # (o_i, o_c)
    obs = torch.randn(4, 18)
    sample, log_prob, mean = policy.get_action(obs)
    assert sample.shape == (4, 9) and log_prob.shape == (4, 3) and mean.shape == (4, 9)
    state = torch.get_rng_state()
    assert torch.equal(policy.get_mean_action(obs), mean)
    assert torch.equal(torch.get_rng_state(), state)  # evaluation leaves training's random stream alone


def test_one_actor_loss_trains_every_agents_actor_through_its_own_action_only():
    # the script's actor loss: one joint sample of the current policies against the central critic
    env = stub_env()
    torch.manual_seed(0)
    policy, qf1, qf2 = sac_sharedq.Policy(env, 16), sac_sharedq.SoftQNetwork(env, 16), sac_sharedq.SoftQNetwork(env, 16)
    obs, _ = batch(env, n=32)
    pi, log_pi, _ = policy.get_action(obs)
    # agent i's gradient reaches it through u_i: u_j, j != i, does not depend on pi_i's parameters
    for i, (actor, agent) in enumerate(zip(policy.actors, env.layout.agents)):
        others = torch.ones_like(pi)
        others[:, agent.act] = 0
        grads = torch.autograd.grad(pi, list(actor.parameters()), grad_outputs=others, retain_graph=True, allow_unused=True)
        assert all(g is None or torch.equal(g, torch.zeros_like(g)) for g in grads), i
    actor_loss = ((torch.tensor([0.1, 0.2, 0.3]) * log_pi).sum(1, keepdim=True) - torch.min(qf1(obs, pi), qf2(obs, pi))).mean()
    actor_loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())  # every actor learns from it


@pytest.mark.parametrize("task", envs.TASK_IDS)
def test_short_run_on_every_task_reaches_updates_and_logs_every_key(tmp_path, task):
    run_dir = sac_sharedq.main(tiny_args(tmp_path, env=task, eval_frequency=120))
    logs = scalars(run_dir, without=())
    n_agents = 4 if task == "four-arm-lift" else 2
    assert KEYS | {"eval/episodic_return", "eval/success_rate"} | {f"losses/alpha_agent{i}" for i in range(n_agents)} <= set(logs)
    assert f"losses/alpha_agent{n_agents}" not in logs
    assert [s for s, _ in logs["charts/episodic_return"]] == [30, 60, 90, 120]
    assert [s for s, _ in logs["losses/actor_loss"]] == [100]  # updates start after step 60
    assert logs["eval/success_rate"][0][1] in (0.0, 1.0)
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)
    assert os.path.basename(run_dir).startswith(f"{task}__sac_sharedq__1__")
    assert not os.path.exists(os.path.join(run_dir, "INCOMPLETE"))


@pytest.fixture(scope="module")
def dual_lift_run(tmp_path_factory):
    """A dual-arm-lift run with checkpoints (and buffer) at steps 60 and 120 and an evaluation at 120."""
    tmp_path = tmp_path_factory.mktemp("dual_lift_run")
    args = dict(save_model=True, save_buffer=True, save_interval=60, eval_frequency=120)
    return sac_sharedq.main(tiny_args(tmp_path, **args)), args


def test_checkpoint_round_trip_gives_identical_deterministic_actions(tmp_path, dual_lift_run):
    run_dir, _ = dual_lift_run
    checkpoint = sac_sharedq.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_120.pt"), "dual-arm-lift")
    env = gym.make("dual-arm-lift", max_episode_steps=30)
    sac_sharedq.save_checkpoint(str(tmp_path / "again.pt"), checkpoint)
    torch.manual_seed(123)  # another initialisation, so the comparison below can fail
    reloaded = sac_sharedq.Policy(env, 32)
    obs = torch.as_tensor(env.reset(seed=0)[0]).unsqueeze(0)
    policy = sac_sharedq.deterministic_policy(checkpoint, env)
    action, latent = policy(obs[0].numpy())
    assert latent is None and action.shape == env.action_space.shape
    assert not torch.equal(reloaded.get_mean_action(obs)[0], torch.as_tensor(action))
    reloaded.load_state_dict(sac_sharedq.load_checkpoint(str(tmp_path / "again.pt"), "dual-arm-lift")["policy"])
    with torch.no_grad():
        assert torch.equal(reloaded.get_mean_action(obs)[0], torch.as_tensor(action))
    # the checkpoint holds the policy that was evaluated at that step
    eval_return, success_rate = sac_sharedq.evaluate(reloaded, env, num_episodes=1, seed=1, device="cpu")
    assert scalars(run_dir)["eval/episodic_return"] == [(120, np.float32(eval_return))]
    assert success_rate in (0.0, 1.0)
    env.close()


def test_same_seed_same_numbers_and_another_seed_differs(tmp_path, dual_lift_run):
    run_dir, args = dual_lift_run
    first = scalars(run_dir)
    second = scalars(sac_sharedq.main(tiny_args(tmp_path / "b", **args)))
    other_seed = scalars(sac_sharedq.main(tiny_args(tmp_path / "c", seed=2)))
    assert first["losses/qf1_loss"] and first["charts/episodic_return"]
    assert first == second
    assert first["losses/qf1_loss"] != other_seed["losses/qf1_loss"]


def test_resume_matches_uninterrupted_run(tmp_path, dual_lift_run):
    full, args = dual_lift_run
    checkpoint = os.path.join(full, "checkpoints", "step_60.pt")
    assert sac_sharedq.load_checkpoint(checkpoint, "dual-arm-lift")["episode_boundary"]
    resumed = sac_sharedq.main(tiny_args(tmp_path, **args, resume=checkpoint))
    expected = only_after(scalars(full), 60)
    assert expected["losses/actor_loss"] and expected["eval/episodic_return"]
    assert scalars(resumed) == expected
    assert not os.path.exists(os.path.join(resumed, "INCOMPLETE"))


@pytest.fixture(scope="module")
def two_env_run(tmp_path_factory):
    """A dual-arm-lift run in two environments (subprocesses): 60 iterations of one step in each (30-step
    episodes), updates from step 31, checkpoints (and buffer) at steps 60 and 120, evaluations at 60 and 120."""
    tmp_path = tmp_path_factory.mktemp("two_env_run")
    args = dict(num_envs=2, learning_starts=30, save_model=True, save_buffer=True, save_interval=50, eval_frequency=60)
    return sac_sharedq.main(tiny_args(tmp_path, **args)), args


def test_two_envs_count_steps_exactly_and_store_each_env_own_transitions(two_env_run):
    run_dir, _ = two_env_run
    logs = scalars(run_dir, without=())
    assert KEYS | {"eval/episodic_return", "eval/success_rate", "losses/alpha_agent0", "losses/alpha_agent1"} <= set(logs)
    # both environments end their 30-step episodes at steps 60 and 120, each one logged
    assert [s for s, _ in logs["charts/episodic_return"]] == [60, 60, 120, 120]
    assert [v for _, v in logs["charts/episodic_length"]] == [30, 30, 30, 30]
    assert [s for s, _ in logs["losses/qf1_loss"]] == [s for s, _ in logs["losses/actor_loss"]] == [100]
    assert [s for s, _ in logs["eval/episodic_return"]] == [60, 120]
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)
    # the first step at or after 50 at which both environments end an episode: 60
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == ["step_120.pt", "step_60.pt"]
    for step, episodes, updates in [(60, [1, 1], 60 - 30), (120, [2, 2], 120 - 30)]:
        checkpoint = sac_sharedq.load_checkpoint(os.path.join(run_dir, "checkpoints", f"step_{step}.pt"), "dual-arm-lift")
        assert checkpoint["episodes"] == episodes and checkpoint["episode_boundary"]
        # one critic update per environment step once the buffer holds learning_starts=30 transitions ...
        assert checkpoint["q_optimizer"]["state"][0]["step"].item() == updates
        # ... and the delayed actor updates follow the update's own step: every second one, two actor steps each
        assert checkpoint["actor_optimizer"]["state"][0]["step"].item() == updates // 2 * 2
    buffer = checkpoint["buffer"]
    actions = buffer["actions"].numpy()
    assert len(actions) == 120 and buffer["pos"] == 120
    assert_each_env_rows_chain(buffer, num_envs=2, episode_length=30)
    assert not np.allclose(actions[-2], actions[-1])  # each environment gets its own policy action
    assert np.all(np.abs(actions) <= 1.0)


def test_two_envs_same_seed_same_numbers_and_exact_resume(tmp_path, two_env_run):
    full, args = two_env_run
    again = sac_sharedq.main(tiny_args(tmp_path / "again", **args))
    assert scalars(again) == scalars(full)
    checkpoint = os.path.join(full, "checkpoints", "step_60.pt")
    resumed = sac_sharedq.main(tiny_args(tmp_path / "resumed", **args, resume=checkpoint))
    expected = only_after(scalars(full), 60)
    assert expected["charts/episodic_return"] and expected["losses/qf1_loss"] and expected["eval/episodic_return"]
    assert scalars(resumed) == expected


def test_project_task_runs_with_two_envs(tmp_path):
    # the asymmetric task: the agents' unequal observation and action slices, cut from a batch of two
    args = tiny_args(tmp_path, env="dual-arm-lift-asym", num_envs=2, total_timesteps=100, learning_starts=50, max_episode_steps=25,
                     eval_frequency=100)
    logs = scalars(sac_sharedq.main(args), without=())
    assert KEYS | {"eval/episodic_return", "eval/success_rate", "losses/alpha_agent0", "losses/alpha_agent1"} <= set(logs)
    assert [s for s, _ in logs["charts/episodic_return"]] == [50, 50, 100, 100]
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)


def write(path, payload):
    torch.save(payload, path)
    return str(path)


@pytest.mark.parametrize("case", [
    "gymnasium id", "unknown env", "learning never starts", "no hidden units", "other algorithm", "other task",
    "no envs", "steps not a multiple of envs",
])
def test_bad_input_raises_one_clear_error_and_leaves_no_run_directory(tmp_path, dual_lift_run, case):
    good = os.path.join(dual_lift_run[0], "checkpoints", "step_60.pt")
    overrides, message = {
        "gymnasium id": ({"env": "Pendulum-v1"},
                         r"--env 'Pendulum-v1' has no multi-agent layout: SHARED_Q needs one of the project's tasks "
                         r"dual-arm-peg-in-hole, dual-arm-lift, four-arm-lift, dual-arm-lift-asym"),
        "unknown env": ({"env": "no-such-task"}, r"--env 'no-such-task' has no multi-agent layout"),
        "learning never starts": ({"learning_starts": 120}, r"--learning-starts must be in \[0, --total-timesteps=120\), got 120"),
        "no hidden units": ({"hidden_dim": 0}, r"--hidden-dim must be positive, got 0"),
        "other algorithm": (
            {"resume": write(tmp_path / "single.pt", {"algorithm": "sac_single", "format": 1, "env_id": "dual-arm-lift"})},
            r"written by 'sac_single', expected 'sac_sharedq'",
        ),
        "other task": ({"env": "four-arm-lift", "resume": good}, r"for env 'dual-arm-lift', expected 'four-arm-lift'"),
        "no envs": ({"num_envs": 0}, r"--num-envs must be positive, got 0"),
        "steps not a multiple of envs": ({"num_envs": 7}, r"--total-timesteps=120 must be a multiple of --num-envs=7"),
    }[case]
    with pytest.raises(ValueError, match=message):
        sac_sharedq.main(tiny_args(tmp_path, **overrides))
    assert not (tmp_path / "runs").exists()
