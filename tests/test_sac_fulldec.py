"""Tests of sac_fulldec.py: the agents' independence, what each agent's networks see (the shared contract: test_contract.py).

pytest tests/test_sac_fulldec.py tests/test_contract.py
"""

import copy

import gymnasium as gym
import pytest
import torch

import sac_fulldec
from helpers import stub_env, toy_args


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
            next_q = sac_fulldec.soft_bellman_target(
                rewards,
                torch.zeros_like(rewards),
                self.qf1_target(next_obs, next_actions),
                self.qf2_target(next_obs, next_actions),
                next_log_pi,
                alpha,
                0.99,
            )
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
    return (
        torch.randn(n, obs_dim, generator=g),
        torch.rand(n, act_dim, generator=g) * 2 - 1,
        torch.randn(n, obs_dim, generator=g),
        torch.randn(n, 1, generator=g),
    )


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
                    torch.equal(q1[:, i], reference[3][:, i]),
                    torch.equal(q2[:, i], reference[4][:, i]),
                ] + (
                    [
                        torch.equal(sample[:, agent.act], reference[0][:, agent.act]),
                        torch.equal(log_prob[:, i], reference[1][:, i]),
                        torch.equal(mean[:, agent.act], reference[2][:, agent.act]),
                    ]
                    if part == "obs"
                    else []
                )
                # agent i's actor and critics change with its own o_i / u_i and with nobody else's
                assert all(unchanged) if i != j else not any(unchanged), (part, i, j, unchanged)
    o = obs.clone()
    o[:, layout.shared_obs] += 1.0  # o_c: every agent sees it
    sample, log_prob, _, q1, _ = outputs(o, actions)
    for i, agent in enumerate(layout.agents):
        assert not torch.equal(sample[:, agent.act], reference[0][:, agent.act]) and not torch.equal(
            q1[:, i], reference[3][:, i]
        )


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


def test_every_agents_critic_target_backs_up_the_one_team_reward(tmp_path, monkeypatch):
    # FULL_DEC's agents are independent learners of one cooperative task: the loop hands every agent's soft Bellman
    # backup the same scalar team reward the env returned (not a share of it, not another agent's)
    calls, target = [], sac_fulldec.soft_bellman_target

    def recorded(rewards, terminations, next_q1, next_q2, next_log_pi, alpha, gamma):
        value = target(rewards, terminations, next_q1, next_q2, next_log_pi, alpha, gamma)
        calls.append((rewards, value - (1 - terminations) * gamma * (torch.min(next_q1, next_q2) - alpha * next_log_pi)))
        return value

    monkeypatch.setattr(sac_fulldec, "soft_bellman_target", recorded)
    run_dir = sac_fulldec.main(
        toy_args(sac_fulldec, tmp_path, start=40, total_timesteps=60, batch_size=8, save_model=True, save_buffer=True)
    )
    team_rewards = set(sac_fulldec.load_checkpoint(f"{run_dir}/checkpoints/step_60.pt")["buffer"]["rewards"].ravel().tolist())
    assert len(calls) == 20  # one update per step from step 41 (helpers.PER_STEP)
    for rewards, backed_up in calls:
        assert rewards.shape == (8, 1)  # one reward per transition ...
        assert backed_up.shape == (8, 2)  # ... in both agents' targets
        torch.testing.assert_close(backed_up, rewards.expand(-1, 2))
        assert set(rewards.ravel().tolist()) <= team_rewards and rewards.abs().sum() > 0  # the env's, never zero here
