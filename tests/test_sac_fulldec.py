"""Tests of sac_fulldec.py: the agents' independence, tiny runs on every task, checkpoints, errors.

    pytest tests/test_sac_fulldec.py            # the default suite (about 45 s on 2 cores)
"""

import copy
import math
import os
import types

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
import sac_fulldec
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
    return sac_fulldec.Args(**fields)


class Learners:
    """The script's modules and optimizers, built as its main() builds them."""

    def __init__(self, env, hidden=16, seed=0):
        torch.manual_seed(seed)
        self.policy = sac_fulldec.Policy(env, hidden)
        self.qf1, self.qf2 = sac_fulldec.AgentQNetworks(env, hidden), sac_fulldec.AgentQNetworks(env, hidden)
        self.qf1_target, self.qf2_target = copy.deepcopy(self.qf1), copy.deepcopy(self.qf2)
        self.q_optimizer = torch.optim.Adam(list(self.qf1.parameters()) + list(self.qf2.parameters()), lr=1e-2)
        self.actor_optimizer = torch.optim.Adam(list(self.policy.parameters()), lr=1e-2)

    def agent_modules(self, i):
        return [self.policy.actors[i], self.qf1.qfs[i], self.qf2.qfs[i]]

    def update(self, data, alpha, agent=None):
        """One critic step and one actor step with the script's own loss functions, as its loop calls them:
        (n_agents,) vectors, their sum minimized; with `agent`, only that agent's terms."""
        obs, actions, next_obs, rewards = data
        pick = (lambda losses: losses.sum()) if agent is None else (lambda losses: losses[agent])
        with torch.no_grad():
            next_actions, next_log_pi, _ = self.policy.get_action(next_obs)
            next_q = sac_fulldec.soft_bellman_target(rewards, torch.zeros_like(rewards), self.qf1_target(next_obs, next_actions),
                                                     self.qf2_target(next_obs, next_actions), next_log_pi, alpha, 0.99)
        qf1_loss, qf2_loss = sac_fulldec.critic_losses(self.qf1(obs, actions), self.qf2(obs, actions), next_q)
        self.q_optimizer.zero_grad()
        pick(qf1_loss + qf2_loss).backward()
        self.q_optimizer.step()
        pi, log_pi, _ = self.policy.get_action(obs)
        actor_loss = sac_fulldec.policy_loss(log_pi, self.qf1(obs, pi), self.qf2(obs, pi), alpha)
        self.actor_optimizer.zero_grad()
        pick(actor_loss).backward()
        self.actor_optimizer.step()


def batch(env, n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    return (torch.randn(n, obs_dim, generator=g), torch.rand(n, act_dim, generator=g) * 2 - 1,
            torch.randn(n, obs_dim, generator=g), torch.randn(n, 1, generator=g))


def parameters(modules):
    return [p.detach().clone() for module in modules for p in module.parameters()]


def same(a, b):
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b))


@pytest.fixture(scope="module")
def asym_env():
    env = gym.make("dual-arm-lift-asym")
    yield env
    env.close()


@pytest.mark.parametrize("agent", [0, 1, 2])
def test_a_step_of_one_agents_losses_changes_no_other_agents_parameters(agent):
    env = stub_env()
    learners = Learners(env)
    before = [parameters(learners.agent_modules(j)) for j in range(3)]
    learners.update(batch(env), torch.full((3,), 0.2), agent=agent)
    for j in range(3):
        after = parameters(learners.agent_modules(j))
        assert same(after, before[j]) == (j != agent), j  # agent's own networks moved, nobody else's


def test_the_joint_update_is_each_agents_own_sac_update():
    # one Adam over all agents on the summed loss == N separate learners, each with its own Adam
    # on its own loss: no loss term mixes agents, and Adam's state is per parameter
    env = stub_env()
    joint = Learners(env)
    separate = [Learners(env) for _ in range(3)]  # same initialisation as `joint`
    for learner, i in zip(separate, range(3)):
        own = [p for module in learner.agent_modules(i) for p in module.parameters()]
        learner.q_optimizer = torch.optim.Adam([p for m in learner.agent_modules(i)[1:] for p in m.parameters()], lr=1e-2)
        learner.actor_optimizer = torch.optim.Adam(list(learner.agent_modules(i)[0].parameters()), lr=1e-2)
        assert len(own) > 0
    alpha = torch.tensor([0.1, 0.2, 0.3])
    for step in range(3):
        data = batch(env, seed=step)
        torch.manual_seed(100 + step)  # the same policy noise for all: agents draw it in turn
        joint.update(data, alpha)
        for i, learner in enumerate(separate):
            torch.manual_seed(100 + step)
            learner.update(data, alpha, agent=i)
    for i, learner in enumerate(separate):
        assert same(parameters(joint.agent_modules(i)), parameters(learner.agent_modules(i))), i
        # ... while the other agents of that learner never moved: agent i's update did not need them
        assert not same(parameters(joint.agent_modules((i + 1) % 3)), parameters(learner.agent_modules((i + 1) % 3)))


@pytest.mark.parametrize("layout_of", ["stub", "dual-arm-lift-asym"])
def test_agent_networks_see_only_their_own_observation_and_action(layout_of, request):
    env = stub_env() if layout_of == "stub" else request.getfixturevalue("asym_env")
    layout = env.unwrapped.layout
    learners = Learners(env)
    obs, actions, _, _ = batch(env, n=8)

    def outputs(o, u):
        with torch.no_grad():
            torch.manual_seed(7)
            sample, log_prob, mean = learners.policy.get_action(o)
            return sample, log_prob, mean, learners.qf1(o, u), learners.qf2(o, u)

    reference = outputs(obs, actions)
    for j, other in enumerate(layout.agents):
        for part, size in (("obs", obs.shape[1]), ("act", actions.shape[1])):
            o, u = obs.clone(), actions.clone()
            if part == "obs":
                o[:, other.obs] += torch.randn_like(o[:, other.obs])
            else:
                u[:, other.act] = -u[:, other.act]
            sample, log_prob, mean, q1, q2 = outputs(o, u)
            for i, agent in enumerate(layout.agents):
                unchanged = [
                    torch.equal(q1[:, i], reference[3][:, i]), torch.equal(q2[:, i], reference[4][:, i]),
                ] + ([torch.equal(sample[:, agent.act], reference[0][:, agent.act]),
                      torch.equal(log_prob[:, i], reference[1][:, i]),
                      torch.equal(mean[:, agent.act], reference[2][:, agent.act])] if part == "obs" else [])
                # agent i's actor and critics change with its own o_i / u_i and with nobody else's
                assert all(unchanged) if i != j else not any(unchanged), (part, i, j, unchanged)
    o = obs.clone()
    o[:, layout.shared_obs] += 1.0  # o_c: every agent sees it
    sample, log_prob, _, q1, _ = outputs(o, actions)
    for i, agent in enumerate(layout.agents):
        assert not torch.equal(sample[:, agent.act], reference[0][:, agent.act]) and not torch.equal(q1[:, i], reference[3][:, i])


def test_modules_follow_the_layout_and_the_mean_action_draws_no_noise():
    env = stub_env()
    learners = Learners(env)
    assert [a.fc_mean.out_features for a in learners.policy.actors] == [3, 2, 4]  # u_i's sizes
    assert [a.fc1.in_features for a in learners.policy.actors] == [5 + 3, 4 + 3, 6 + 3]  # (o_i, o_c)
    assert [q.fc1.in_features for q in learners.qf1.qfs] == [5 + 3 + 3, 4 + 3 + 2, 6 + 3 + 4]  # (o_i, o_c, u_i)
    obs = torch.randn(4, 18)
    sample, log_prob, mean = learners.policy.get_action(obs)
    assert sample.shape == (4, 9) and log_prob.shape == (4, 3) and mean.shape == (4, 9)
    state = torch.get_rng_state()
    assert torch.equal(learners.policy.get_mean_action(obs), mean)
    assert torch.equal(torch.get_rng_state(), state)  # evaluation leaves training's random stream alone


@pytest.mark.parametrize("task", envs.TASK_IDS)
def test_short_run_on_every_task_reaches_updates_and_logs_every_key(tmp_path, task):
    run_dir = sac_fulldec.main(tiny_args(tmp_path, env=task, eval_frequency=120))
    logs = scalars(run_dir, without=())
    n_agents = 4 if task == "four-arm-lift" else 2
    assert KEYS | {"eval/episodic_return", "eval/success_rate"} | {f"losses/alpha_agent{i}" for i in range(n_agents)} <= set(logs)
    assert f"losses/alpha_agent{n_agents}" not in logs
    assert [s for s, _ in logs["charts/episodic_return"]] == [30, 60, 90, 120]
    assert [s for s, _ in logs["losses/actor_loss"]] == [100]  # updates start after step 60
    assert logs["eval/success_rate"][0][1] in (0.0, 1.0)
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)
    assert os.path.basename(run_dir).startswith(f"{task}__sac_fulldec__1__")
    assert not os.path.exists(os.path.join(run_dir, "INCOMPLETE"))


@pytest.fixture(scope="module")
def dual_lift_run(tmp_path_factory):
    """A dual-arm-lift run with checkpoints (and buffer) at steps 60 and 120 and an evaluation at 120."""
    tmp_path = tmp_path_factory.mktemp("dual_lift_run")
    args = dict(save_model=True, save_buffer=True, save_interval=60, eval_frequency=120)
    return sac_fulldec.main(tiny_args(tmp_path, **args)), args


def test_checkpoint_round_trip_gives_identical_deterministic_actions(tmp_path, dual_lift_run):
    run_dir, _ = dual_lift_run
    checkpoint = sac_fulldec.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_120.pt"), "dual-arm-lift")
    env = gym.make("dual-arm-lift", max_episode_steps=30)
    sac_fulldec.save_checkpoint(str(tmp_path / "again.pt"), checkpoint)
    torch.manual_seed(123)  # another initialisation, so the comparison below can fail
    reloaded = sac_fulldec.Policy(env, 32)
    obs = torch.as_tensor(env.reset(seed=0)[0]).unsqueeze(0)
    policy = sac_fulldec.deterministic_policy(checkpoint, env)
    action, latent = policy(obs[0].numpy())
    assert latent is None and action.shape == env.action_space.shape
    assert not torch.equal(reloaded.get_mean_action(obs)[0], torch.as_tensor(action))
    reloaded.load_state_dict(sac_fulldec.load_checkpoint(str(tmp_path / "again.pt"), "dual-arm-lift")["policy"])
    with torch.no_grad():
        assert torch.equal(reloaded.get_mean_action(obs)[0], torch.as_tensor(action))
    # the checkpoint holds the policy that was evaluated at that step
    eval_return, success_rate = sac_fulldec.evaluate(reloaded, env, num_episodes=1, seed=1, device="cpu")
    assert scalars(run_dir)["eval/episodic_return"] == [(120, np.float32(eval_return))]
    assert success_rate in (0.0, 1.0)
    env.close()


def test_same_seed_same_numbers_and_another_seed_differs(tmp_path, dual_lift_run):
    run_dir, args = dual_lift_run
    first = scalars(run_dir)
    second = scalars(sac_fulldec.main(tiny_args(tmp_path / "b", **args)))
    other_seed = scalars(sac_fulldec.main(tiny_args(tmp_path / "c", seed=2)))
    assert first["losses/qf1_loss"] and first["charts/episodic_return"]
    assert first == second
    assert first["losses/qf1_loss"] != other_seed["losses/qf1_loss"]


def test_resume_matches_uninterrupted_run(tmp_path, dual_lift_run):
    full, args = dual_lift_run
    checkpoint = os.path.join(full, "checkpoints", "step_60.pt")
    assert sac_fulldec.load_checkpoint(checkpoint, "dual-arm-lift")["episode_boundary"]
    resumed = sac_fulldec.main(tiny_args(tmp_path, **args, resume=checkpoint))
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
    return sac_fulldec.main(tiny_args(tmp_path, **args)), args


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
        checkpoint = sac_fulldec.load_checkpoint(os.path.join(run_dir, "checkpoints", f"step_{step}.pt"), "dual-arm-lift")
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
    again = sac_fulldec.main(tiny_args(tmp_path / "again", **args))
    assert scalars(again) == scalars(full)
    checkpoint = os.path.join(full, "checkpoints", "step_60.pt")
    resumed = sac_fulldec.main(tiny_args(tmp_path / "resumed", **args, resume=checkpoint))
    expected = only_after(scalars(full), 60)
    assert expected["charts/episodic_return"] and expected["losses/qf1_loss"] and expected["eval/episodic_return"]
    assert scalars(resumed) == expected


def test_project_task_runs_with_two_envs(tmp_path):
    # the asymmetric task: the agents' unequal observation and action slices, cut from a batch of two
    args = tiny_args(tmp_path, env="dual-arm-lift-asym", num_envs=2, total_timesteps=100, learning_starts=50, max_episode_steps=25,
                     eval_frequency=100)
    logs = scalars(sac_fulldec.main(args), without=())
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
                         r"--env 'Pendulum-v1' has no multi-agent layout: FULL_DEC needs one of the project's tasks "
                         r"dual-arm-peg-in-hole, dual-arm-lift, four-arm-lift, dual-arm-lift-asym"),
        "unknown env": ({"env": "no-such-task"}, r"--env 'no-such-task' has no multi-agent layout"),
        "learning never starts": ({"learning_starts": 120}, r"--learning-starts must be in \[0, --total-timesteps=120\), got 120"),
        "no hidden units": ({"hidden_dim": 0}, r"--hidden-dim must be positive, got 0"),
        "other algorithm": (
            {"resume": write(tmp_path / "single.pt", {"algorithm": "sac_single", "format": 1, "env_id": "dual-arm-lift"})},
            r"written by 'sac_single', expected 'sac_fulldec'",
        ),
        "other task": ({"env": "four-arm-lift", "resume": good}, r"for env 'dual-arm-lift', expected 'four-arm-lift'"),
        "no envs": ({"num_envs": 0}, r"--num-envs must be positive, got 0"),
        "steps not a multiple of envs": ({"num_envs": 7}, r"--total-timesteps=120 must be a multiple of --num-envs=7"),
    }[case]
    with pytest.raises(ValueError, match=message):
        sac_fulldec.main(tiny_args(tmp_path, **overrides))
    assert not (tmp_path / "runs").exists()
