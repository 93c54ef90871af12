"""Tests of sac_sharedq.py: what the critic and the actors see (the contract it shares with FULL_DEC: test_contract.py).

pytest tests/test_sac_sharedq.py tests/test_contract.py
"""

import types

import gymnasium as gym
import pytest
import torch

import sac_sharedq
from helpers import stub_env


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
        parts = (
            [("obs", agent.obs) for agent in layout.agents]
            + [("obs", layout.shared_obs)]
            + [("act", a.act) for a in layout.agents]
        )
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
            unchanged = [
                torch.equal(sample[:, agent.act], reference[0][:, agent.act]),
                torch.equal(log_prob[:, i], reference[1][:, i]),
                torch.equal(mean[:, agent.act], reference[2][:, agent.act]),
            ]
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
