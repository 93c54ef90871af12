"""Tests of clas_sac.py: the latent action model, its gradients, the warm-up, tiny runs in-process."""

import math
import os

import gymnasium as gym
import numpy as np
import pytest
import torch

import clas_sac
import envs
import helpers
import run_utils
from helpers import LATENT_KEYS, scalars

# a made-up two-agent layout: o_1 = obs[0:5], o_2 = obs[5:10], o_c = obs[10:14]; u_1 = 3, u_2 = 2 entries
LAYOUT = envs.Layout((envs.Agent("A", slice(0, 5), slice(0, 3)), envs.Agent("B", slice(5, 10), slice(3, 5))), slice(10, 14))
OBS_DIM, ACT_DIM = 14, 5


def tiny_args(tmp_path, **overrides):
    return helpers.tiny_args(clas_sac, tmp_path, **overrides)


def modules(observability="partial", seed=0, hidden=32, decoder_std=clas_sac.Args.decoder_std):
    torch.manual_seed(seed)
    latent = clas_sac.LatentLayout(LAYOUT, observability)
    model = clas_sac.LatentActionModel(latent, OBS_DIM, ACT_DIM, hidden, hidden, decoder_std)
    return latent, clas_sac.Policy(latent, hidden), model


def test_latent_layout_partial_and_full():
    latent = clas_sac.LatentLayout(LAYOUT, "partial")
    assert latent.policy_sizes == [3, 2, 6]  # v_i: min(3, |u_i|) by default, then v_c
    assert [o.tolist() for o in latent.policy_obs] == [list(range(0, 5)), list(range(5, 10)), list(range(10, 14))]
    assert latent.decoder_obs[1].tolist() == list(range(5, 10)) + list(range(10, 14))  # decoder 2: (o_2, o_c)
    assert latent.decoder_latent[1].tolist() == [3, 4, 5, 6, 7, 8, 9, 10]  # (v_2, v_c)
    assert latent.shared_latent.tolist() == [5, 6, 7, 8, 9, 10]
    # two 7-joint arms, as the Panda tasks: v_i capped at 3 by default, the paper's v_i = u_i one flag away
    panda = envs.Layout(
        (envs.Agent("A", slice(0, 9), slice(0, 7)), envs.Agent("B", slice(9, 18), slice(7, 14))), slice(18, 30)
    )
    assert clas_sac.LatentLayout(panda, "partial").policy_sizes == [3, 3, 6]
    assert clas_sac.LatentLayout(panda, "partial", latent_agent_dim=7).policy_sizes == [7, 7, 6]
    assert clas_sac.LatentLayout(panda, "partial", latent_agent_dim=None).policy_sizes == [7, 7, 6]  # the paper's
    assert clas_sac.LatentLayout(LAYOUT, "partial", latent_agent_dim=7).policy_sizes == [3, 2, 6]  # at most |u_i|
    full = clas_sac.LatentLayout(LAYOUT, "full", latent_shared_dim=4)
    assert full.policy_sizes == [4] and full.policy_obs[0].tolist() == list(range(14))
    assert all(
        o.tolist() == list(range(14)) and v.tolist() == [0, 1, 2, 3] for o, v in zip(full.decoder_obs, full.decoder_latent)
    )


def test_kl_closed_form_matches_monte_carlo_between_tanh_gaussians():
    torch.manual_seed(0)
    mean_q, mean_p = torch.rand(4, 3) * 1.2 - 0.6, torch.rand(4, 3) * 1.2 - 0.6
    log_std_q, log_std_p = torch.rand(4, 3) * 0.8 - 1.5, torch.rand(4, 3) * 0.8 - 1.5
    closed = clas_sac.gaussian_kl(mean_q, log_std_q, mean_p, log_std_p)
    # E_q[log q(v) - log p(v)] with v = tanh(x): densities in v-space, Jacobians included
    x = mean_q + log_std_q.exp() * torch.randn(200_000, 4, 3)
    v = torch.tanh(x)
    monte_carlo = (
        clas_sac.tanh_gaussian_log_prob(v, mean_q, log_std_q) - clas_sac.tanh_gaussian_log_prob(v, mean_p, log_std_p)
    ).mean(0)
    assert closed.min() > 0.05  # the pairs differ: the comparison below can fail
    torch.testing.assert_close(monte_carlo, closed, rtol=0.03, atol=0.01)
    assert torch.equal(clas_sac.gaussian_kl(mean_q, log_std_q, mean_q, log_std_q), torch.zeros(4))


@pytest.mark.parametrize("observability", ["partial", "full"])
def test_latent_model_learns_actions_generated_from_a_low_dimensional_variable(observability):
    # u_i = tanh(W_i [z, o_i, o_c]) with z ~ U(-1, 1)^2 shared by the agents: every action is a known
    # function of two numbers and what its agent observes (the structure the partial model assumes)
    latent, _, model = modules(observability, hidden=64)
    rng = torch.Generator().manual_seed(0)
    inputs = [torch.cat([torch.arange(2), 2 + o]) for o in latent.decoder_obs]  # z, then decoder i's obs entries
    W = [torch.randn(s.stop - s.start, len(i), generator=rng) / len(i) ** 0.5 for s, i in zip(latent.act_slices, inputs)]

    def batch(n=256):
        obs, z = torch.randn(n, OBS_DIM, generator=rng), torch.rand(n, 2, generator=rng) * 2 - 1
        zo = torch.cat([z, obs], 1)
        return obs, torch.cat([torch.tanh(zo[:, i] @ w.T) for i, w in zip(inputs, W)], 1)

    def mse():
        with torch.no_grad():
            obs, actions = batch(2048)
            return torch.nn.functional.mse_loss(model.elbo_terms(obs, actions)[2], actions).item()

    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = mse()
    for _ in range(600):
        reconstruction, kl, _ = model.elbo_terms(*batch())
        loss = -(reconstruction - kl).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = mse()
    print(f"reconstruction MSE {before:.4f} -> {after:.4f} ({before / after:.0f}x)")
    assert after < before / 10, (before, after)  # measured: 0.39 -> 0.003 (115x) partial, 0.41 -> 0.008 (52x) full


def test_latent_model_reconstructs_the_warm_ups_uniform_actions():
    # Warm-up data: actions independent of everything. With the default fixed decoder std the
    # latent must carry them; MSE 1/3 is what a decoder ignoring v gets (the variance of U(-1, 1)).
    _, _, model = modules(hidden=64)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    rng = torch.Generator().manual_seed(0)
    for _ in range(800):
        obs, actions = torch.randn(256, OBS_DIM, generator=rng), torch.rand(256, ACT_DIM, generator=rng) * 2 - 1
        reconstruction, kl, _ = model.elbo_terms(obs, actions)
        optimizer.zero_grad()
        (-(reconstruction - kl).mean()).backward()
        optimizer.step()
    with torch.no_grad():
        obs, actions = torch.randn(2048, OBS_DIM, generator=rng), torch.rand(2048, ACT_DIM, generator=rng) * 2 - 1
        reconstruction, kl, decoded = model.elbo_terms(obs, actions)
    mse = torch.nn.functional.mse_loss(decoded, actions).item()
    print(f"uniform actions: reconstruction MSE {mse:.4f}, KL {kl.mean():.1f} nats")
    assert mse < 1 / 30 and kl.mean() > 1.0  # measured 0.015 and 12.8 nats: v is used, not collapsed onto the prior


def test_decoders_get_gradient_from_the_actor_loss_and_the_encoder_does_not():
    latent, policy, model = modules()
    qf = torch.nn.Sequential(torch.nn.Linear(OBS_DIM + ACT_DIM, 16), torch.nn.ReLU(), torch.nn.Linear(16, 1))
    obs = torch.randn(32, OBS_DIM)
    latents, log_pis, _ = policy.get_action(obs)
    pi = model.decode_mean(obs, latents)  # as in the script's actor update
    actor_loss = (0.1 * log_pis.sum(1, keepdim=True) - qf(torch.cat([obs, pi], 1))).mean()
    actor_loss.backward()
    for decoder in model.decoders:
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in decoder.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
    assert all(p.grad is None for p in model.encoder.parameters())
    assert all(p.grad is None for p in model.priors.parameters())


def test_agents_copies_of_the_central_policy_draw_the_same_shared_latent():
    _, policy, _ = modules()
    pi_c = policy.actors[policy.latent.shared_policy]
    agents = [clas_sac.SharedNoise(seed=7), clas_sac.SharedNoise(seed=7)]  # one stream per agent, seeded alike
    other = clas_sac.SharedNoise(seed=8)
    o_c = torch.randn(1, 4)
    for _ in range(5):  # a few exploration steps
        v_a, v_b = (pi_c.get_action(o_c, agent.generator)[0] for agent in agents)
        assert torch.equal(v_a, v_b)
        assert not torch.equal(v_a, pi_c.get_action(o_c, other.generator)[0])
        assert not torch.equal(v_a, pi_c.get_action(o_c)[0])  # the global stream would disagree


def test_masking_the_shared_latent_changes_the_decoded_action():
    _, policy, model = modules()
    obs = torch.randn(8, OBS_DIM)
    with torch.no_grad():
        torch.manual_seed(3)
        v, action = clas_sac.act(policy, model, obs, deterministic=True)
        torch.manual_seed(3)
        v_masked, masked = clas_sac.act(policy, model, obs, mask_shared_latent=True, deterministic=True)
    shared = model.latent.shared_latent
    assert torch.equal(v_masked[:, shared], torch.zeros(8, 6)) and not torch.equal(v[:, shared], v_masked[:, shared])
    others = [i for i in range(v.shape[1]) if i not in shared.tolist()]
    assert torch.equal(v[:, others], v_masked[:, others])  # same policy sample everywhere else
    assert (action - masked).abs().max() > 1e-3


@pytest.mark.parametrize("observability", ["partial", "full"])
@pytest.mark.parametrize("task", envs.TASK_IDS)
def test_short_run_on_every_task_reaches_sac_and_round_trips(tmp_path, task, observability):
    args = tiny_args(
        tmp_path, env=task, observability=observability, save_model=True, eval_frequency=120, max_episode_steps=20
    )
    run_dir = clas_sac.main(args)
    logs = scalars(run_dir, without=())
    assert LATENT_KEYS | {"eval/episodic_return", "eval/success_rate"} <= set(logs)
    assert [s for s, _ in logs["losses/actor_loss"]] == [100]  # after the 60 warm-up steps
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)

    checkpoint = clas_sac.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_120.pt"), task)
    env = gym.make(task)
    latent = clas_sac.LatentLayout(env.unwrapped.layout, observability)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    rebuilt = [clas_sac.Policy(latent, 32), clas_sac.LatentActionModel(latent, obs_dim, act_dim, 32, 32)]
    obs = torch.as_tensor(env.reset(seed=0)[0]).unsqueeze(0)
    before = clas_sac.act(*rebuilt, obs, deterministic=True)[1]
    rebuilt[0].load_state_dict(checkpoint["policy"])
    rebuilt[1].load_state_dict(checkpoint["model"])
    run_utils.save_checkpoint(str(tmp_path / "again.pt"), checkpoint)
    again = clas_sac.load_checkpoint(str(tmp_path / "again.pt"), task)
    reloaded = [clas_sac.Policy(latent, 32), clas_sac.LatentActionModel(latent, obs_dim, act_dim, 32, 32)]
    reloaded[0].load_state_dict(again["policy"])
    reloaded[1].load_state_dict(again["model"])
    with torch.no_grad():
        action = clas_sac.act(*rebuilt, obs, deterministic=True)[1]
        assert not torch.equal(action, before)  # loading changed the modules
        assert torch.equal(clas_sac.act(*reloaded, obs, deterministic=True)[1], action)
    env.close()


def test_same_seed_same_numbers_and_resume_matches(tmp_path):
    common = dict(save_model=True, save_buffer=True, save_interval=60, eval_frequency=60)
    first = clas_sac.main(tiny_args(tmp_path / "a", **common))
    second = clas_sac.main(tiny_args(tmp_path / "b", **common))
    other = clas_sac.main(tiny_args(tmp_path / "c", **common, seed=2))
    assert scalars(first) == scalars(second)
    assert scalars(first)["losses/qf1_loss"] != scalars(other)["losses/qf1_loss"]
    resumed = clas_sac.main(tiny_args(tmp_path / "d", **common, resume=os.path.join(first, "checkpoints", "step_60.pt")))
    expected = {tag: [(s, v) for s, v in events if s > 60] for tag, events in scalars(first).items()}
    assert expected["losses/actor_loss"] and expected["losses/elbo"]
    assert scalars(resumed) == expected


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"env": "Pendulum-v1"}, r"--env 'Pendulum-v1' has no multi-agent layout.*dual-arm-lift"),
        ({"warmup_steps": 120}, r"--warmup-steps must be in \[0, --total-timesteps=120\), got 120"),
        ({"observability": "full", "latent_agent_dim": 4}, r"--latent-agent-dim=4 .* only with --observability partial"),
        ({"latent_shared_dim": 0}, r"--latent-shared-dim must be positive, got 0"),
        ({"kl_weight": -1.0}, r"--kl-weight >= 0"),
        ({"num_envs": 0}, r"--num-envs must be positive, got 0"),
        ({"num_envs": 7}, r"--total-timesteps=120 must be a multiple of --num-envs=7"),
    ],
)
def test_bad_input_raises_one_clear_error_and_leaves_no_run_directory(tmp_path, overrides, message):
    with pytest.raises(ValueError, match=message):
        clas_sac.main(tiny_args(tmp_path, **overrides))
    assert not (tmp_path / "runs").exists()


def test_checkpoint_of_another_algorithm_is_refused(tmp_path):
    path = tmp_path / "single.pt"
    torch.save({"algorithm": "sac_single", "format": 1, "env_id": "dual-arm-lift"}, path)
    with pytest.raises(ValueError, match=r"written by 'sac_single', expected 'clas_sac'"):
        clas_sac.main(tiny_args(tmp_path, resume=str(path)))
    assert not (tmp_path / "runs").exists()


def test_evaluation_does_not_change_training(tmp_path):
    # the mean latent action draws no noise: evaluating leaves every training stream untouched
    without_eval = scalars(clas_sac.main(tiny_args(tmp_path / "a")))
    with_eval = scalars(clas_sac.main(tiny_args(tmp_path / "b", eval_frequency=60)))
    assert "eval/episodic_return" in with_eval
    del with_eval["eval/episodic_return"], with_eval["eval/success_rate"]
    assert with_eval == without_eval


def test_prior_kl_is_each_policys_kl_to_the_prior_differentiable_in_the_policy_only():
    latent, policy, model = modules()
    obs = torch.randn(8, OBS_DIM)
    mean, log_std = policy.gaussians(obs)
    torch.testing.assert_close(torch.tanh(mean), policy.get_action(obs)[2])  # the same policies get_action samples
    kl = model.prior_kl(obs, mean, log_std)
    assert kl.shape == (8, len(latent.policy_sizes))
    prior_mean, prior_log_std = model.prior(obs)
    starts = np.cumsum([0] + latent.policy_sizes)
    tanh = [torch.distributions.TanhTransform()]
    for k, (a, b) in enumerate(zip(starts[:-1], starts[1:])):  # torch's own distributions, independently
        pi = torch.distributions.Normal(mean[:, a:b].detach(), log_std[:, a:b].detach().exp())
        p = torch.distributions.Normal(prior_mean[:, a:b].detach(), prior_log_std[:, a:b].detach().exp())
        torch.testing.assert_close(kl[:, k], torch.distributions.kl_divergence(pi, p).sum(-1))
        # and it is the KL of the tanh-Gaussians over v: a Monte Carlo estimate in v's own space agrees
        pi_v, p_v = torch.distributions.TransformedDistribution(pi, tanh), torch.distributions.TransformedDistribution(p, tanh)
        v = pi_v.sample((4000,)).clamp(-1 + 1e-6, 1 - 1e-6)
        estimate = (pi_v.log_prob(v) - p_v.log_prob(v)).sum(-1).mean(0)
        torch.testing.assert_close(kl[:, k].detach(), estimate, rtol=0.1, atol=0.1)
    kl.sum().backward()
    assert all(p.grad is not None for p in policy.parameters()) and all(p.grad is None for p in model.priors.parameters())


def test_get_action_with_kl_to_returns_the_same_sample_and_the_kl_in_place_of_log_pi():
    # the loop's --latent-regularizer prior path: one forward pass gives the sample and KL(pi_k || p_k)
    latent, policy, model = modules()
    obs = torch.randn(8, OBS_DIM)
    torch.manual_seed(3)
    v, log_pi, mean = policy.get_action(obs)
    torch.manual_seed(3)
    v_kl, kl, mean_kl = policy.get_action(obs, kl_to=model.prior_kl)
    torch.testing.assert_close(v_kl, v)
    torch.testing.assert_close(mean_kl, mean)
    torch.testing.assert_close(kl, model.prior_kl(obs, *policy.gaussians(obs)))
    assert not torch.allclose(kl, log_pi)


def test_the_prior_regularizer_alone_pulls_saturated_latent_policies_back_onto_the_prior():
    # the actor loss of --latent-regularizer prior without the critic: KL(pi_k || p_k). Minimizing it must bring every
    # policy to the prior, also from pre-tanh means of 6, where tanh saturates (|v| > 1 - 1e-4): the failure seen on
    # dual-arm-peg-in-hole, where a sampled log pi - log p, clamped there, gave no gradient back (README)
    latent, policy, model = modules()
    with torch.no_grad():  # a prior away from the policies' start: means 0.5 (pre-tanh), std 0.3
        for prior in model.priors:
            prior.net[-1].weight.zero_()
            out = prior.net[-1].bias.shape[0] // 2
            prior.net[-1].bias[:out] = 0.5
            prior.net[-1].bias[out:] = math.atanh((math.log(0.3) + 5) / 3.5 - 1)
        for actor in policy.actors:  # saturated policies
            actor.fc_mean.bias.fill_(6.0)
    obs = torch.randn(256, OBS_DIM, generator=torch.Generator().manual_seed(1))
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)

    def kl():
        return model.prior_kl(obs, *policy.gaussians(obs)).mean(0)

    assert (torch.tanh(policy.gaussians(obs)[0]).abs() > 1 - 1e-4).float().mean() > 0.5
    start = kl().detach()
    for _ in range(1000):
        loss = kl().sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    end = kl().detach()
    assert (start > 20.0).all() and (end < 0.05).all(), (start, end)
    mean, log_std = policy.gaussians(obs)
    torch.testing.assert_close(mean.mean().item(), 0.5, atol=0.05, rtol=0)
    torch.testing.assert_close(log_std.exp().mean().item(), 0.3, atol=0.03, rtol=0)


def test_a_checkpoint_from_before_the_flags_resumes_only_with_the_behaviour_it_ran(tmp_path):
    # written before --latent-regularizer and --actor-trains-decoders existed: the entropy bonus, decoders in the actor loss;
    # and with --save-latents and --mask-shared-latent, evaluation-only flags since removed (evaluate.py --latents, --mask)
    run_dir = clas_sac.main(
        tiny_args(
            tmp_path / "a",
            save_model=True,
            latent_regularizer="entropy",
            actor_trains_decoders=True,
            total_timesteps=60,
            warmup_steps=30,
        )
    )
    checkpoint = torch.load(os.path.join(run_dir, "checkpoints", "step_60.pt"), weights_only=False)
    del checkpoint["args"]["latent_regularizer"], checkpoint["args"]["actor_trains_decoders"]
    checkpoint["args"].update(save_latents=True, mask_shared_latent=True)
    old = str(tmp_path / "old.pt")
    torch.save(checkpoint, old)
    with pytest.raises(
        ValueError, match=r"flags differ from the checkpoint's run .*'latent_regularizer': \('entropy', 'prior'\)"
    ):
        clas_sac.main(tiny_args(tmp_path / "b", resume=old, total_timesteps=90, warmup_steps=30))
    clas_sac.main(
        tiny_args(
            tmp_path / "c",
            resume=old,
            total_timesteps=90,
            warmup_steps=30,
            latent_regularizer="entropy",
            actor_trains_decoders=True,
        )
    )


def test_each_agent_acts_from_its_own_observation_the_shared_one_and_v_c_alone():
    # decoder i reads (o_i, o_c, v_i, v_c) and pi_i reads o_i: what another agent observes or its own latent action
    # v_j never reaches u_i, while v_c, the one latent all agents share, reaches every agent's action
    latent, policy, model = modules()
    obs = torch.randn(8, OBS_DIM)
    with torch.no_grad():
        v, u = clas_sac.act(policy, model, obs, deterministic=True)
        for i, agent in enumerate(LAYOUT.agents):
            other = LAYOUT.agents[1 - i]
            moved = obs.clone()
            moved[:, other.obs] += 1.0
            assert torch.equal(clas_sac.act(policy, model, moved, deterministic=True)[1][:, agent.act], u[:, agent.act])
            v_other = v.clone()
            v_other[:, [3, 4] if i == 0 else [0, 1, 2]] += 0.5  # v_2 for agent 1, v_1 for agent 2
            decoded = model.decode_mean(obs, v_other)
            assert torch.equal(decoded[:, agent.act], u[:, agent.act])
            assert not torch.allclose(decoded[:, other.act], u[:, other.act])  # the other agent's did change
        v_c = v.clone()
        v_c[:, latent.shared_latent] += 0.5
        decoded = model.decode_mean(obs, v_c)
        for agent in LAYOUT.agents:
            assert not torch.allclose(decoded[:, agent.act], u[:, agent.act])
        moved = obs.clone()
        moved[:, LAYOUT.shared_obs] += 1.0  # o_c moves v_c, so both agents' actions
        v_moved, u_moved = clas_sac.act(policy, model, moved, deterministic=True)
        assert not torch.allclose(v_moved[:, latent.shared_latent], v[:, latent.shared_latent])
        for agent in LAYOUT.agents:
            assert not torch.allclose(u_moved[:, agent.act], u[:, agent.act])


def test_decoder_sample_draws_u_from_the_decoders_likelihood_around_its_mean():
    _, policy, model = modules()  # --decoder-std 0.1: a fixed width
    obs, v = torch.randn(1, OBS_DIM).expand(4000, -1), torch.rand(1, model.latent.latent_dim).expand(4000, -1) * 2 - 1
    with torch.no_grad():
        mean = model.decode(obs, v)[0]
        u = model.decode_sample(obs, v)
    noise = torch.atanh(u.clamp(-1 + 1e-6, 1 - 1e-6)) - mean  # pre-tanh: N(0, 0.1^2) per entry
    assert noise.mean(0).abs().max() < 0.01 and torch.allclose(noise.std(0), torch.full((ACT_DIM,), 0.1), atol=0.01)
    torch.manual_seed(0)
    with torch.no_grad():
        _, sampled = clas_sac.act(policy, model, obs[:8], sample_decoder=True)
        torch.manual_seed(0)
        _, decoded = clas_sac.act(policy, model, obs[:8])
    assert (sampled - decoded).abs().max() > 1e-3  # the policy's sample alike, the action drawn around D(o, v)


def test_decoder_actor_loss_moves_the_decoded_actions_towards_higher_q_and_leaves_the_critics_alone():
    _, policy, model = modules()
    target = torch.tensor([0.5, -0.5, 0.2, 0.0, 0.3])

    class Critic(torch.nn.Module):  # Q(o, u) = -||u - target||^2, with a weight that must not move
        def __init__(self):
            super().__init__()
            self.scale = torch.nn.Parameter(torch.ones(()))

        def forward(self, o, u):
            return -self.scale * (u - target).pow(2).sum(1, keepdim=True)

    qf1, qf2 = Critic(), Critic()
    obs = torch.randn(64, OBS_DIM)
    optimizer = torch.optim.Adam(model.decoders.parameters(), lr=1e-3)
    torch.manual_seed(1)
    before = clas_sac.decoder_actor_loss(policy, model, qf1, qf2, obs).item()  # = mean ||D(o, v) - target||^2
    for _ in range(50):
        loss = clas_sac.decoder_actor_loss(policy, model, qf1, qf2, obs)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    torch.manual_seed(1)
    assert clas_sac.decoder_actor_loss(policy, model, qf1, qf2, obs).item() < 0.5 * before
    assert qf1.scale.grad is None and qf1.scale.requires_grad  # no gradient into the critics, and they stay trainable
    assert all(p.grad is None for p in policy.parameters())  # nor into the policies: v is held fixed


def test_residual_decoders_start_as_the_identity_on_v_i_and_learn_a_correction():
    torch.manual_seed(0)
    latent = clas_sac.LatentLayout(LAYOUT, "partial", latent_agent_dim=None)  # v_1: 3, v_2: 2 entries, as u_1, u_2
    model = clas_sac.LatentActionModel(latent, OBS_DIM, ACT_DIM, 32, 32, 0.1, residual=True)
    plain = clas_sac.LatentActionModel(latent, OBS_DIM, ACT_DIM, 32, 32, 0.1)
    obs, v = torch.randn(128, OBS_DIM), torch.rand(128, latent.latent_dim) * 1.8 - 0.9
    own = v[:, torch.cat(latent.agent_latent)]  # [v_1, v_2], in action order
    assert torch.allclose(model.decode_mean(obs, v), own, atol=1e-6)  # u_i = v_i, whatever o and v_c
    assert (plain.decode_mean(obs, v) - own).abs().mean() > 0.1
    # the ELBO trains the correction: actions that are not the identity of anything (u_1 depends on o_c) get fitted
    actions = torch.tanh(obs[:, :ACT_DIM] + obs[:, 10:11])
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(100):
        reconstruction, kl, _ = model.elbo_terms(obs, actions)
        loss = clas_sac.elbo_loss(reconstruction, kl, 1.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 10
    assert (model.decode_mean(obs, v) - own).abs().mean() > 0.01  # no longer the identity
    with pytest.raises(ValueError, match=r"got v_i sizes \[1, 1\] for u_i sizes \[3, 2\]"):
        small = clas_sac.LatentLayout(LAYOUT, "partial", latent_agent_dim=1)  # v_i of 1 entry for 3 and 2 actions
        clas_sac.LatentActionModel(small, OBS_DIM, ACT_DIM, 32, 32, residual=True)
    # v_i at least u_i's size is the same latent as None (min(size, u_i's)): accepted
    large = clas_sac.LatentLayout(LAYOUT, "partial", latent_agent_dim=3)
    assert clas_sac.LatentActionModel(large, OBS_DIM, ACT_DIM, 32, 32, residual=True).residual


def test_a_bounded_correction_keeps_each_u_i_within_c_of_v_i_before_the_tanh():
    torch.manual_seed(0)
    latent = clas_sac.LatentLayout(LAYOUT, "partial", latent_agent_dim=None)
    bounded = clas_sac.LatentActionModel(latent, OBS_DIM, ACT_DIM, 32, 32, 0.1, residual=True, correction_bound=0.5)
    free = clas_sac.LatentActionModel(latent, OBS_DIM, ACT_DIM, 32, 32, 0.1, residual=True)
    obs, v = torch.randn(256, OBS_DIM), torch.rand(256, latent.latent_dim) * 1.8 - 0.9
    own = torch.atanh(v[:, torch.cat(latent.agent_latent)])  # atanh(v_i): the identity path's pre-tanh value
    assert torch.allclose(bounded.decode_mean(obs, v), torch.tanh(own), atol=1e-6)  # still the identity at the start
    for scale, binds in ((1e-3, False), (30.0, True)):  # the decoders' last layers: a small and a large correction
        for decoder in bounded.decoders:
            decoder.net[-1].weight.data = scale * torch.randn_like(decoder.net[-1].weight)
        free.load_state_dict(bounded.state_dict())  # the same networks, one bounded
        with torch.no_grad():
            f_bounded, f_free = bounded.decode(obs, v)[0] - own, free.decode(obs, v)[0] - own
        assert f_bounded.abs().max() <= 0.5 + 1e-6  # |f_i| <= c (up to float rounding), whatever the network says
        if binds:  # the unbounded correction goes past c; bounded, it reaches close to c
            assert f_free.abs().max() > 2.0 and f_bounded.abs().max() > 0.45
        else:  # slope 1 at zero: a small correction passes unchanged
            assert torch.allclose(f_bounded, f_free, atol=1e-6) and f_free.abs().max() > 1e-3
    with pytest.raises(ValueError, match="--decoder-correction-bound=0.5 bounds the correction of --decoder-residual"):
        clas_sac.LatentActionModel(latent, OBS_DIM, ACT_DIM, 32, 32, correction_bound=0.5)


def test_the_decoder_flags_run_and_reject_bad_values(tmp_path):
    for flags in (dict(decoder_sample=True), dict(decoder_actor_weight=1.0)):
        run_dir = clas_sac.main(tiny_args(tmp_path, **flags))
        assert "losses/actor_loss" in scalars(run_dir, without=())
    # --decoder-residual: a run, and its checkpoint acts as the run's own modules did (the flag read back from it)
    run_dir = clas_sac.main(tiny_args(tmp_path, decoder_residual=True, latent_agent_dim=None, save_model=True))
    checkpoint = clas_sac.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_120.pt"))
    env = gym.make(helpers.TOY)
    policy, model = clas_sac.acting_modules(checkpoint, env)
    assert model.residual
    plain = dict(checkpoint, args=dict(checkpoint["args"], decoder_residual=False))
    obs = torch.as_tensor(env.reset(seed=0)[0]).unsqueeze(0)
    with torch.no_grad():
        v, u = clas_sac.act(policy, model, obs, deterministic=True)
        assert not torch.allclose(clas_sac.act(*clas_sac.acting_modules(plain, env), obs, deterministic=True)[1], u)
    # --decoder-correction-bound: read back from the checkpoint, and it changes the action
    run_dir = clas_sac.main(
        tiny_args(tmp_path, decoder_residual=True, decoder_correction_bound=0.01, latent_agent_dim=None, save_model=True)
    )
    bounded = clas_sac.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_120.pt"))
    policy, model = clas_sac.acting_modules(bounded, env)
    assert model.correction_bound == 0.01
    free = dict(bounded, args=dict(bounded["args"], decoder_correction_bound=None))
    with torch.no_grad():
        v, u = clas_sac.act(policy, model, obs, deterministic=True)
        assert not torch.allclose(clas_sac.act(*clas_sac.acting_modules(free, env), obs, deterministic=True)[1], u)
    env.close()
    with pytest.raises(ValueError, match="--decoder-correction-bound must be positive, got 0.0"):
        clas_sac.main(tiny_args(tmp_path, decoder_residual=True, decoder_correction_bound=0.0, latent_agent_dim=None))
    with pytest.raises(ValueError, match="bounds the correction of --decoder-residual"):
        clas_sac.main(tiny_args(tmp_path, decoder_correction_bound=1.0))
    with pytest.raises(ValueError, match=r"got v_i sizes \[1, 1\] for u_i sizes \[2, 2\]"):  # the toy task: 2 actions an arm
        clas_sac.main(tiny_args(tmp_path, decoder_residual=True, latent_agent_dim=1))
    with pytest.raises(ValueError, match="got v_i sizes None"):
        clas_sac.main(tiny_args(tmp_path, decoder_residual=True, observability="full"))
    with pytest.raises(ValueError, match="--decoder-actor-weight must be >= 0, got -1"):
        clas_sac.main(tiny_args(tmp_path, decoder_actor_weight=-1.0))
    with pytest.raises(ValueError, match="pick one"):
        clas_sac.main(tiny_args(tmp_path, decoder_actor_weight=1.0, actor_trains_decoders=True))
