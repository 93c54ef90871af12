"""Tests of laser_sac.py: the latent action model, the warm-up, tiny runs on every task, checkpoints, errors.

pytest tests/test_laser_sac.py            # the default suite (about 35 s on 2 cores)
"""

import math
import os

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import envs
import helpers
import laser_sac
import run_utils
from helpers import LATENT_KEYS, TOY, only_after, scalars, write


def tiny_args(tmp_path, **overrides):
    return helpers.tiny_args(laser_sac, tmp_path, **overrides)


@pytest.fixture
def one_thread():
    """As the scripts run (--torch-threads 1): on a busy 2-core machine two threads are many times slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("low, high", [(-1.0, 1.0), (0.0, 4.0)])
def test_latent_model_learns_actions_generated_from_a_low_dimensional_variable(low, high, one_thread):
    # u = tanh(W [z, o]) with z ~ U(-1, 1) one number, mapped into the action box [low, high]^6: the
    # decoder must take z from the latent (from o alone it can only learn E[u | o])
    obs_dim, act_dim = 3, 6
    rng = torch.Generator().manual_seed(0)
    W = torch.randn(act_dim, 1 + obs_dim, generator=rng) * 0.7
    z, obs = torch.rand(4096, 1, generator=rng) * 2 - 1, torch.rand(4096, obs_dim, generator=rng) * 2 - 1
    actions = low + (high - low) * (torch.tanh(torch.cat([z, obs], 1) @ W.T) + 1) / 2
    torch.manual_seed(1)
    model = laser_sac.LatentActionModel(
        obs_dim, gym.spaces.Box(low, high, (act_dim,), np.float32), 1, hidden_dim=64, prior_hidden_dim=64
    )
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)

    def mse(without_latent=False):
        with torch.no_grad():
            if without_latent:  # decode the prior's mean latent, which knows o only
                decoded = model.decode_mean(obs[:1024], torch.tanh(model.prior(obs[:1024])[0]))
            else:
                decoded = model.elbo_terms(obs[:1024], actions[:1024])[2]
            return F.mse_loss(decoded, actions[:1024]).item()

    before = mse()
    for _ in range(500):
        idx = torch.randint(0, 4096, (256,))
        reconstruction, kl, _, _ = model.elbo_terms(obs[idx], actions[idx])
        loss = -(reconstruction - kl).mean()  # the script's model loss, --kl-weight 1
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = mse()
    print(f"reconstruction MSE {before:.4f} -> {after:.4f} ({before / after:.0f}x), from the prior's latent {mse(True):.4f}")
    assert after < before / 10, (before, after)  # measured: 0.33 -> 0.0019 (174x); in [0, 4] every MSE x4, the ratio alike
    assert mse(without_latent=True) > 5 * after  # the latent carries z


def test_decoder_gets_gradient_from_the_actor_loss_and_the_encoder_does_not():
    torch.manual_seed(0)
    obs_dim, space = 6, gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    policy, model = laser_sac.Actor(obs_dim, 4, 16), laser_sac.LatentActionModel(obs_dim, space, 4, 16, 16)
    qf = torch.nn.Sequential(torch.nn.Linear(obs_dim + 4, 16), torch.nn.ReLU(), torch.nn.Linear(16, 1))
    obs = torch.randn(32, obs_dim)
    latents, log_pi, _ = policy.get_action(obs)
    pi = model.decode_mean(obs, latents)  # as in the script's actor update
    actor_loss = (0.1 * log_pi - qf(torch.cat([obs, pi], 1))).mean()
    actor_loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.decoder.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
    assert all(p.grad is None for p in model.encoder.parameters())
    assert all(p.grad is None for p in model.prior.parameters())
    assert model.dynamics is None


def test_dynamics_term_shapes_the_encoder():
    torch.manual_seed(0)
    obs_dim, space = 6, gym.spaces.Box(-2.0, 2.0, (4,), np.float32)
    model = laser_sac.LatentActionModel(obs_dim, space, 4, 16, 16, dynamics=True)
    obs, actions, next_obs = torch.randn(32, obs_dim), torch.rand(32, 4) * 4 - 2, torch.randn(32, obs_dim)
    _, _, decoded, v = model.elbo_terms(obs, actions)
    assert decoded.abs().max() <= 2.0 and v.abs().max() < 1.0
    F.mse_loss(model.predict_next_obs(obs, v), next_obs).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.encoder.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.dynamics.parameters())
    assert all(p.grad is None for p in model.decoder.parameters())


def test_mean_action_draws_no_noise_and_stays_in_the_action_box():
    torch.manual_seed(0)
    space = gym.spaces.Box(np.array([-2.0, 0.0, -1.0], np.float32), np.array([2.0, 0.5, 1.0], np.float32))
    policy, model = laser_sac.Actor(5, 2, 16), laser_sac.LatentActionModel(5, space, 2, 16, 16)
    obs = torch.randn(64, 5) * 10
    state = torch.get_rng_state()
    with torch.no_grad():
        v, action = laser_sac.act(policy, model, obs, deterministic=True)
    assert torch.equal(torch.get_rng_state(), state)  # evaluation leaves training's random stream alone
    assert torch.equal(v, policy.get_action(obs)[2])
    assert (action >= torch.as_tensor(space.low)).all() and (action <= torch.as_tensor(space.high)).all()


@pytest.mark.parametrize("task", envs.TASK_IDS)
def test_short_run_on_every_task_reaches_sac_and_logs_every_key(tmp_path, task):
    run_dir = laser_sac.main(tiny_args(tmp_path, env=task, eval_frequency=120))
    logs = scalars(run_dir, without=())
    assert LATENT_KEYS | {"eval/episodic_return", "eval/success_rate"} <= set(logs)
    assert "losses/dynamics" not in logs
    assert [s for s, _ in logs["charts/episodic_return"]] == [30, 60, 90, 120]
    assert [s for s, _ in logs["losses/elbo"]] == [100] and [s for s, _ in logs["losses/actor_loss"]] == [100]
    assert logs["eval/success_rate"][0][1] in (0.0, 1.0)
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)
    assert os.path.basename(run_dir).startswith(f"{task}__laser_sac__1__")
    assert not os.path.exists(os.path.join(run_dir, "INCOMPLETE"))


def test_gymnasium_env_with_the_dynamics_term(tmp_path):
    # Pendulum-v1: actions in [-2, 2], no success; the latent defaults to the action's size (1)
    args = tiny_args(
        tmp_path,
        env="Pendulum-v1",
        max_episode_steps=50,
        total_timesteps=200,
        warmup_steps=100,
        dynamics_weight=1.0,
        eval_frequency=200,
        save_model=True,
    )
    run_dir = laser_sac.main(args)
    logs = scalars(run_dir, without=())
    assert LATENT_KEYS | {"eval/episodic_return", "losses/dynamics"} <= set(logs) and "eval/success_rate" not in logs
    assert [s for s, _ in logs["losses/dynamics"]] == [100, 200]
    checkpoint = laser_sac.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_200.pt"), "Pendulum-v1")
    assert checkpoint["model"]["decoder.net.0.weight"].shape == (32, 3 + 1)  # (o, v), dim(v) = dim(u) = 1
    assert any(key.startswith("dynamics.") for key in checkpoint["model"])


def test_evaluation_does_not_change_training(tmp_path):
    common = dict(env="Pendulum-v1", max_episode_steps=50, total_timesteps=200, warmup_steps=100)
    without_eval = scalars(laser_sac.main(tiny_args(tmp_path / "a", **common)))
    with_eval = scalars(laser_sac.main(tiny_args(tmp_path / "b", **common, eval_frequency=50)))
    assert len(with_eval.pop("eval/episodic_return")) == 4
    assert with_eval == without_eval


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A toy-task run with checkpoints (and buffer) at every episode end and an evaluation at 120."""
    tmp_path = tmp_path_factory.mktemp("tiny_run")
    args = dict(save_model=True, save_buffer=True, save_interval=30, eval_frequency=120)
    return laser_sac.main(tiny_args(tmp_path, **args)), args


def test_checkpoint_round_trip_gives_identical_deterministic_actions(tmp_path, tiny_run):
    run_dir, _ = tiny_run
    checkpoint = laser_sac.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_120.pt"), TOY)
    env = gym.make(TOY, max_episode_steps=30)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    run_utils.save_checkpoint(str(tmp_path / "again.pt"), checkpoint)
    torch.manual_seed(123)  # another initialisation, so the comparison below can fail
    reloaded = laser_sac.Actor(obs_dim, act_dim, 32), laser_sac.LatentActionModel(obs_dim, env.action_space, act_dim, 32, 32)
    obs = torch.as_tensor(env.reset(seed=0)[0]).unsqueeze(0)
    policy = laser_sac.deterministic_policy(checkpoint, env)
    action, latent = policy(obs[0].numpy())
    assert action.shape == (act_dim,) and latent.shape == (act_dim,)  # the latent defaults to the action's size
    with torch.no_grad():
        assert not torch.equal(laser_sac.act(*reloaded, obs, deterministic=True)[1][0], torch.as_tensor(action))
        again = laser_sac.load_checkpoint(str(tmp_path / "again.pt"), TOY)
        reloaded[0].load_state_dict(again["policy"])
        reloaded[1].load_state_dict(again["model"])
        v, decoded = laser_sac.act(*reloaded, obs, deterministic=True)
        assert torch.equal(decoded[0], torch.as_tensor(action)) and torch.equal(v[0], torch.as_tensor(latent))
    # the checkpoint holds the policy and decoder that were evaluated at that step
    eval_return, success_rate = run_utils.evaluate(laser_sac.mean_latent_policy(*reloaded, "cpu"), env, num_episodes=1, seed=1)
    assert scalars(run_dir)["eval/episodic_return"] == [(120, np.float32(eval_return))]
    assert success_rate in (0.0, 1.0)
    env.close()


def test_same_seed_same_numbers_and_another_seed_differs(tmp_path, tiny_run):
    run_dir, args = tiny_run
    first = scalars(run_dir)
    second = scalars(laser_sac.main(tiny_args(tmp_path / "b", **args)))
    other_seed = scalars(laser_sac.main(tiny_args(tmp_path / "c", seed=2)))
    assert first["losses/qf1_loss"] and first["losses/elbo"] and first["charts/episodic_return"]
    assert first == second
    assert first["losses/qf1_loss"] != other_seed["losses/qf1_loss"]
    assert first["losses/elbo"] != other_seed["losses/elbo"]


def test_resume_matches_uninterrupted_run(tmp_path, tiny_run):
    full, args = tiny_run
    checkpoint = os.path.join(full, "checkpoints", "step_60.pt")  # the warm-up's last step
    assert laser_sac.load_checkpoint(checkpoint, TOY)["episode_boundary"]
    resumed = laser_sac.main(tiny_args(tmp_path, **args, resume=checkpoint))
    expected = only_after(scalars(full), 60)
    assert expected["losses/actor_loss"] and expected["losses/elbo"] and expected["eval/episodic_return"]
    assert scalars(resumed) == expected
    assert not os.path.exists(os.path.join(resumed, "INCOMPLETE"))


def test_a_checkpoint_from_before_the_flags_changed_resumes_only_with_the_behaviour_it_ran(tmp_path, tiny_run):
    full, args = tiny_run
    checkpoint = torch.load(os.path.join(full, "checkpoints", "step_60.pt"), weights_only=True)
    # written while --save-latents existed (evaluation only, now gone): it resumes, with the same numbers
    checkpoint["args"]["save_latents"] = True
    resumed = laser_sac.main(tiny_args(tmp_path / "a", **args, resume=write(tmp_path / "save_latents.pt", checkpoint)))
    assert scalars(resumed) == only_after(scalars(full), 60)
    # written before --latent-regularizer and --actor-trains-decoders existed: the entropy bonus, the decoder in the actor loss
    del checkpoint["args"]["latent_regularizer"], checkpoint["args"]["actor_trains_decoders"]
    before_the_flags = write(tmp_path / "before.pt", checkpoint)
    with pytest.raises(
        ValueError, match=r"flags differ from the checkpoint's run .*'latent_regularizer': \('entropy', 'prior'\)"
    ):
        laser_sac.main(tiny_args(tmp_path / "b", **args, resume=before_the_flags))
    assert not (tmp_path / "b").exists()


class UnboundedEnv(gym.Env):
    """A tiny env whose action box is unbounded: no uniform warm-up, no tanh decoder."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, False, {}


gym.register("test/Unbounded-v0", entry_point=UnboundedEnv, max_episode_steps=20)


@pytest.mark.parametrize(
    "case",
    [
        "unknown env",
        "unbounded actions",
        "warm-up never ends",
        "no latent",
        "negative dynamics weight",
        "other algorithm",
        "no envs",
        "steps not a multiple of envs",
    ],
)
def test_bad_input_raises_one_clear_error_and_leaves_no_run_directory(tmp_path, case):
    overrides, message = {
        "unknown env": (
            {"env": "no-such-task"},
            r"unknown --env 'no-such-task'.*dual-arm-peg-in-hole.*any registered gymnasium id",
        ),
        "unbounded actions": ({"env": "test/Unbounded-v0"}, r"LASER needs a bounded action box"),
        "warm-up never ends": ({"warmup_steps": 120}, r"--warmup-steps must be in \[0, --total-timesteps=120\), got 120"),
        "no latent": ({"latent_dim": 0}, r"--latent-dim must be positive, got 0"),
        "negative dynamics weight": ({"dynamics_weight": -1.0}, r"--dynamics-weight >= 0"),
        "other algorithm": (
            {"resume": write(tmp_path / "clas.pt", {"algorithm": "clas_sac", "format": 1, "env_id": "dual-arm-lift"})},
            r"written by 'clas_sac', expected 'laser_sac'",
        ),
        "no envs": ({"num_envs": 0}, r"--num-envs must be positive, got 0"),
        "steps not a multiple of envs": ({"num_envs": 7}, r"--total-timesteps=120 must be a multiple of --num-envs=7"),
    }[case]
    with pytest.raises(ValueError, match=message):
        laser_sac.main(tiny_args(tmp_path, **overrides))
    assert not (tmp_path / "runs").exists()


def test_get_action_with_kl_to_returns_the_same_sample_and_the_kl_in_place_of_log_pi():
    torch.manual_seed(0)
    obs_dim, space = 6, gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    policy, model = laser_sac.Actor(obs_dim, 4, 16), laser_sac.LatentActionModel(obs_dim, space, 4, 16, 16)
    obs = torch.randn(8, obs_dim)
    torch.manual_seed(3)
    v, log_pi, mean = policy.get_action(obs)
    torch.manual_seed(3)
    v_kl, kl, mean_kl = policy.get_action(obs, kl_to=model.prior_kl)
    torch.testing.assert_close(v_kl, v)
    torch.testing.assert_close(mean_kl, mean)
    torch.testing.assert_close(kl, model.prior_kl(obs, *policy(obs)))
    assert not torch.allclose(kl, log_pi)


def test_prior_kl_is_the_policys_kl_to_the_prior_and_pulls_a_saturated_policy_back():
    torch.manual_seed(0)
    obs_dim, space = 6, gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    policy, model = laser_sac.Actor(obs_dim, 4, 16), laser_sac.LatentActionModel(obs_dim, space, 4, 16, 16)
    obs = torch.randn(256, obs_dim)
    mean, log_std = policy(obs)
    kl = model.prior_kl(obs, mean, log_std)
    prior_mean, prior_log_std = model.prior(obs)
    pi = torch.distributions.Normal(mean.detach(), log_std.detach().exp())
    p = torch.distributions.Normal(prior_mean.detach(), prior_log_std.detach().exp())
    torch.testing.assert_close(kl[:, 0], torch.distributions.kl_divergence(pi, p).sum(-1))  # torch's own, independently
    kl.sum().backward()
    assert kl.shape == (256, 1) and all(p.grad is None for p in model.prior.parameters())
    with torch.no_grad():  # saturated: |tanh(6)| > 1 - 1e-4, where a clamped sample estimate has no gradient back
        policy.fc_mean.bias.fill_(6.0)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    start = model.prior_kl(obs, *policy(obs)).mean().item()
    for _ in range(1000):
        loss = model.prior_kl(obs, *policy(obs)).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert start > 20.0 and loss.item() < 0.2, (start, loss.item())  # the prior varies with o: close, not exact


def test_the_dynamics_term_trains_the_dynamics_model_in_the_loop(tmp_path, monkeypatch):
    initial, original = [], laser_sac.LatentActionModel

    def build(*args, **kwargs):  # the script's own model, its dynamics weights kept as built
        model = original(*args, **kwargs)
        initial.append({k: v.clone() for k, v in model.state_dict().items() if k.startswith("dynamics.")})
        return model

    monkeypatch.setattr(laser_sac, "LatentActionModel", build)
    run_dir = laser_sac.main(tiny_args(tmp_path, dynamics_weight=1.0, save_model=True))
    trained = laser_sac.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_120.pt"), TOY)["model"]
    (weights,) = initial
    assert weights and all(not torch.equal(trained[k], v) for k, v in weights.items())  # only the dynamics term moves them
