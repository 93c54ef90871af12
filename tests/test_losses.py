"""Every script's losses, the functions its loop calls, on small tensors with results worked out by hand.

Three shapes of the same SAC: one policy and critic (sac_single, laser_sac); one central critic and
one log-probability and temperature per policy (sac_sharedq, clas_sac); one critic per agent
(sac_fulldec, whose losses are one per agent). Then the terminations those losses see (a task that
ends some episodes by termination and others by time limit stores exactly the terminations), and
which parameters LASER's and CLAS's actor optimizer holds (the decoders only with
--actor-trains-decoders).
"""

import importlib
import types

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
from helpers import scalars, toy_args

SCRIPTS = ("sac_single", "sac_sharedq", "sac_fulldec", "laser_sac", "clas_sac")
SHAPE = {
    "sac_single": "single",
    "laser_sac": "single",
    "sac_sharedq": "joint",
    "clas_sac": "joint",
    "sac_fulldec": "per_agent",
}


def t(values):
    return torch.tensor(values, dtype=torch.float32)


# Three transitions: A goes on (its twin targets 3 and 4), B is terminal (5 and 1), C goes on (2 and -1).
REWARDS, TERMINATIONS, GAMMA = t([[1.0], [2.0], [0.0]]), t([[0.0], [1.0], [0.0]]), 0.9
TARGET_CASES = {
    # next_q1, next_q2, next_log_pi, alpha -> target, by hand:
    # A: 1 + 0.9 (min(3, 4) - 0.1 * 0.5) = 3.655; B: 2 (no bootstrap); C: 0.9 (min(2, -1) - 0.1 * -1) = -0.81
    "single": (
        t([[3.0], [5.0], [2.0]]),
        t([[4.0], [1.0], [-1.0]]),
        t([[0.5], [0.2], [-1.0]]),
        t([0.1]),
        t([3.655, 2.0, -0.81]),
    ),
    # the bonus sums the policies' alpha_k log pi_k: A 0.1 * 0.5 + 0.2 * 1.0 = 0.25, C 0.1 * -1 + 0.2 * 0.5 = 0
    # A: 1 + 0.9 (3 - 0.25) = 3.475; B: 2; C: 0.9 (-1 - 0) = -0.9
    "joint": (
        t([[3.0], [5.0], [2.0]]),
        t([[4.0], [1.0], [-1.0]]),
        t([[0.5, 1.0], [0.2, 0.3], [-1.0, 0.5]]),
        t([0.1, 0.2]),
        t([3.475, 2.0, -0.9]),
    ),
    # agent 0 as "single"; agent 1's own twins (0, 1), (0, 0), (10, 6) and its own alpha 0.2 and log pi:
    # A: 1 + 0.9 (0 - 0.2) = 0.82; B: 2; C: 0.9 (6 - 0.2 * 0.5) = 5.31. Nothing mixes the agents' columns.
    "per_agent": (
        t([[3.0, 0.0], [5.0, 0.0], [2.0, 10.0]]),
        t([[4.0, 1.0], [1.0, 0.0], [-1.0, 6.0]]),
        t([[0.5, 1.0], [0.2, 0.3], [-1.0, 0.5]]),
        t([0.1, 0.2]),
        t([[3.655, 0.82], [2.0, 2.0], [-0.81, 5.31]]),
    ),
}


@pytest.mark.parametrize("script", SCRIPTS)
def test_soft_bellman_target_takes_the_smaller_twin_subtracts_the_entropy_bonus_and_stops_at_a_termination(script):
    module = importlib.import_module(script)
    next_q1, next_q2, next_log_pi, alpha, expected = TARGET_CASES[SHAPE[script]]
    target = module.soft_bellman_target(REWARDS, TERMINATIONS, next_q1, next_q2, next_log_pi, alpha, GAMMA)
    torch.testing.assert_close(target, expected)


@pytest.mark.parametrize("script", SCRIPTS)
def test_critic_losses_are_each_twins_squared_error_to_the_target(script):
    module = importlib.import_module(script)
    if SHAPE[script] == "per_agent":  # one loss per agent: column 0 as below, column 1 (1 - 0)^2, (3 - 0)^2 -> 5 and 0
        q1, q2, target = t([[1.0, 1.0], [2.0, 3.0]]), t([[0.0, 0.0], [0.0, 0.0]]), t([[1.0, 0.0], [4.0, 0.0]])
        expected = t([2.0, 5.0]), t([8.5, 0.0])
    else:  # (1 - 1)^2 and (2 - 4)^2 -> 2; (0 - 1)^2 and (0 - 4)^2 -> 8.5
        q1, q2, target = t([1.0, 2.0]), t([0.0, 0.0]), t([1.0, 4.0])
        expected = t(2.0), t(8.5)
    for loss, value in zip(module.critic_losses(q1, q2, target), expected):
        torch.testing.assert_close(loss, value)


POLICY_CASES = {
    # per sample alpha log pi - min(Q1, Q2): 0.1 * 0.5 - min(2, 1) = -0.95 and 0.1 * -1 - min(0, 3) = -0.1; mean -0.525
    "single": (t([[0.5], [-1.0]]), t([0.1]), t(-0.525)),
    # the policies' bonuses summed: 0.25 - 1 = -0.75 and (-0.1 + 0.1) - 0 = 0; mean -0.375
    "joint": (t([[0.5, 1.0], [-1.0, 0.5]]), t([0.1, 0.2]), t(-0.375)),
    # per agent: agent 0 as "single" (-0.525); agent 1 with Q1 = (0, 4), Q2 = (1, 2): 0.2 - 0 = 0.2, 0.1 - 2 = -1.9
    "per_agent": (t([[0.5, 1.0], [-1.0, 0.5]]), t([0.1, 0.2]), t([-0.525, -0.85])),
}


@pytest.mark.parametrize("script", SCRIPTS)
def test_policy_loss_is_the_entropy_bonus_minus_the_smaller_twin(script):
    module = importlib.import_module(script)
    log_pi, alpha, expected = POLICY_CASES[SHAPE[script]]
    log_pi = log_pi.clone().requires_grad_(True)
    if SHAPE[script] == "per_agent":
        q1, q2 = t([[2.0, 0.0], [0.0, 4.0]]), t([[1.0, 1.0], [3.0, 2.0]])
    else:
        q1, q2 = t([[2.0], [0.0]]), t([[1.0], [3.0]])
    q1.requires_grad_(True)
    q2.requires_grad_(True)
    loss = module.policy_loss(log_pi, q1, q2, alpha)
    torch.testing.assert_close(loss, expected)
    loss.sum().backward()
    # the gradient reaches the smaller twin only, and log pi with weight alpha / batch
    torch.testing.assert_close(log_pi.grad, (alpha / 2).expand_as(log_pi))
    smaller_is_q1 = q1.detach() < q2.detach()
    torch.testing.assert_close(q1.grad, torch.where(smaller_is_q1, -0.5, 0.0))
    torch.testing.assert_close(q2.grad, torch.where(smaller_is_q1, 0.0, -0.5))


@pytest.mark.parametrize("script", SCRIPTS)
def test_temperature_rises_while_the_entropy_is_below_target_and_falls_while_above(script):
    module = importlib.import_module(script)
    n = 1 if SHAPE[script] == "single" else 2
    # policy 0: log pi 1 and 2, entropy about -1.5, below the target -1: alpha must rise;
    # policy 1 (n = 2): log pi -3, entropy 3, above it: alpha must fall
    log_pi = t([[1.0, -3.0], [2.0, -3.0]])[:, :n].requires_grad_(True)
    target_entropy = -torch.ones(n)
    log_alpha = torch.log(t([0.5, 2.0])[:n]).requires_grad_(True)
    loss = module.temperature_loss(log_alpha, log_pi, target_entropy)
    # -alpha_k * mean(log pi_k + target_k): -0.5 * 0.5 = -0.25 and -2 * -4 = 8 (summed unless one per agent)
    per_policy = t([-0.25, 8.0])[:n]
    torch.testing.assert_close(loss, per_policy if SHAPE[script] == "per_agent" else per_policy.sum().reshape(loss.shape))
    loss.sum().backward()
    assert log_pi.grad is None  # the temperature's loss does not train the policy
    step = -log_alpha.grad  # a descent step's direction
    assert step[0] > 0 and (n == 1 or step[1] < 0)


@pytest.mark.parametrize("script", ["laser_sac", "clas_sac"])
def test_elbo_loss_is_minus_reconstruction_plus_the_weighted_kl(script):
    module = importlib.import_module(script)
    reconstruction, kl = t([-1.0, -3.0]), t([0.5, 1.5])
    torch.testing.assert_close(module.elbo_loss(reconstruction, kl, 1.0), t(3.0))  # mean of 1.5 and 4.5
    torch.testing.assert_close(module.elbo_loss(reconstruction, kl, 2.0), t(4.0))  # mean of 2 and 6
    torch.testing.assert_close(module.elbo_loss(reconstruction, kl, 0.0), t(2.0))


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_buffer_stores_terminations_and_never_time_limits(tmp_path, monkeypatch, script):
    # The toy task made to terminate every second episode at its 7th step; the others run into the 10-step
    # time limit (a truncation). The buffer's termination flags must be 1 exactly at the terminal steps.
    original_reset, original_step = envs.CooperativeBar.reset, envs.CooperativeBar.step

    def reset(self, **kwargs):
        self.test_episode, self.test_t = getattr(self, "test_episode", -1) + 1, 0
        return original_reset(self, **kwargs)

    def step(self, action):
        obs, reward, _, truncated, info = original_step(self, action)
        self.test_t += 1
        return obs, reward, self.test_episode % 2 == 0 and self.test_t == 7, truncated, info

    monkeypatch.setattr(envs.CooperativeBar, "reset", reset)
    monkeypatch.setattr(envs.CooperativeBar, "step", step)
    module = importlib.import_module(script)
    run_dir = module.main(
        toy_args(
            module,
            tmp_path,
            start=40,
            total_timesteps=85,
            batch_size=16,
            max_episode_steps=10,
            save_model=True,
            save_buffer=True,
        )
    )
    buffer = module.load_checkpoint(f"{run_dir}/checkpoints/step_85.pt")["buffer"]
    # episodes of 7 (terminated) and 10 (truncated) steps in turn: terminal rows 6, 23, 40, 57, 74
    expected = np.zeros(85)
    expected[[6, 23, 40, 57, 74]] = 1
    np.testing.assert_array_equal(buffer["terminations"].numpy().ravel(), expected)


@pytest.mark.parametrize("actor_trains_decoders", [True, False])
@pytest.mark.parametrize(
    "script, policy_class, decoders", [("laser_sac", "Actor", "decoder"), ("clas_sac", "Policy", "decoders")]
)
def test_the_actor_optimizer_holds_the_decoders_only_when_the_actor_trains_them(
    tmp_path, monkeypatch, script, policy_class, decoders, actor_trains_decoders
):
    module = importlib.import_module(script)
    made = {"optimizers": [], "policies": [], "models": []}

    class Recorded:  # the script's own classes, each instance kept
        def __init__(self, key, cls):
            self.key, self.cls = key, cls

        def __call__(self, *args, **kwargs):
            made[self.key].append(self.cls(*args, **kwargs))
            return made[self.key][-1]

    monkeypatch.setattr(module.optim, "Adam", Recorded("optimizers", torch.optim.Adam))
    monkeypatch.setattr(module, policy_class, Recorded("policies", getattr(module, policy_class)))
    monkeypatch.setattr(module, "LatentActionModel", Recorded("models", module.LatentActionModel))
    module.main(
        module.Args(
            env="dual-arm-lift",
            seed=1,
            total_timesteps=120,
            warmup_steps=60,
            batch_size=16,
            hidden_dim=32,
            model_hidden_dim=32,
            buffer_size=10_000,
            max_episode_steps=30,
            eval_frequency=0,
            runs_dir=str(tmp_path),
            actor_trains_decoders=actor_trains_decoders,
        )
    )
    (policy,), (model,) = made["policies"], made["models"]
    held = [{id(p) for group in o.param_groups for p in group["params"]} for o in made["optimizers"]]
    policy_ids, decoder_ids = {id(p) for p in policy.parameters()}, {id(p) for p in getattr(model, decoders).parameters()}
    (actor,) = [h for h in held if policy_ids & h]
    assert actor == policy_ids | (decoder_ids if actor_trains_decoders else set())
    (elbo,) = [h for h in held if decoder_ids <= h and h != actor]  # the model optimizer trains them in both cases
    assert elbo == {id(p) for p in model.parameters()}
    (actor_optimizer,) = [o for o, h in zip(made["optimizers"], held) if h == actor]
    assert all(actor_optimizer.state[p]["step"] > 0 for p in policy.parameters())  # the actor's steps ran
    assert all(p.requires_grad for p in getattr(model, decoders).parameters())  # unfrozen again after the actor step


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_critics_target_comes_from_the_target_networks(tmp_path, script):
    # tau 1 copies the critics into the targets after every update, so the target networks are the online
    # ones of the update before; tau 1e-9 keeps them at their start. The critics' losses can differ between
    # the two only if the soft Bellman target is computed with the target networks, not with the online ones.
    module = importlib.import_module(script)
    copied = scalars(module.main(toy_args(module, tmp_path / "copied", tau=1.0)))
    frozen = scalars(module.main(toy_args(module, tmp_path / "frozen", tau=1e-9)))
    assert len(copied["losses/qf1_loss"]) >= 2
    assert copied["losses/qf1_loss"] != frozen["losses/qf1_loss"]  # tau reaches nothing but the target networks


ACTORS = {  # each script's policy network on a 3-entry observation and a 2-entry action (or latent) in [-1, 1]
    "sac_single": lambda m: m.Actor(
        types.SimpleNamespace(observation_space=gym.spaces.Box(-1, 1, (3,)), action_space=gym.spaces.Box(-1, 1, (2,))), 16
    ),
    "sac_sharedq": lambda m: m.Actor(3, gym.spaces.Box(-1, 1, (2,)), 16),
    "sac_fulldec": lambda m: m.Actor(3, gym.spaces.Box(-1, 1, (2,)), 16),
    "laser_sac": lambda m: m.Actor(3, 2, 16),
    "clas_sac": lambda m: m.Actor(3, 2, 16),
}


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_policys_log_probability_is_the_tanh_gaussians_density_jacobian_included(script):
    module = importlib.import_module(script)
    torch.manual_seed(0)
    actor = ACTORS[script](module)
    obs = torch.randn(64, 3)
    with torch.no_grad():
        y, log_prob, _ = actor.get_action(obs)
        mean, log_std = actor(obs)
    squashed = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform()]
    )  # torch's own Jacobian
    expected = squashed.log_prob(y.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1, keepdim=True)
    assert log_prob.shape == (64, 1)
    torch.testing.assert_close(log_prob, expected, rtol=1e-3, atol=1e-3)  # up to the scripts' 1e-6 guard in log(1 - y^2)
