"""The `diagnostics/*` the scripts log: each number measures what its docstring says.

sac_single.py and sac_sharedq.py log their policies' entropy, action spread and saturation;
clas_sac.py and laser_sac.py also the decoders' gain and reconstruction errors. Checked on
policies and decoders built to known values, and as logged by tiny runs.
"""

import math
import types

import gymnasium as gym
import numpy as np
import pytest
import torch

import clas_sac
import envs
import laser_sac
import sac_sharedq
import sac_single
from helpers import scalars, toy_args

LAYOUT = envs.Layout((envs.Agent("A", slice(0, 2), slice(0, 2)), envs.Agent("B", slice(2, 4), slice(2, 4))), slice(4, 8))
OBS_DIM, ACT_DIM, STD = 8, 4, 0.05


def stub_env():
    space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
    return types.SimpleNamespace(
        observation_space=gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
        action_space=space,
        unwrapped=types.SimpleNamespace(layout=LAYOUT),
    )


def filled_buffer(module, rows=200, saturated_every=4):
    """Random observations; actions 0.5, except every `saturated_every`-th entry at 0.99 (a known saturation)."""
    rb = module.ReplayBuffer(1000, OBS_DIM, ACT_DIM, "cpu")
    g = torch.Generator().manual_seed(0)
    actions = torch.full((rows, ACT_DIM), 0.5)
    actions.view(-1)[::saturated_every] = 0.99
    rb.add(
        torch.randn(rows, OBS_DIM, generator=g),
        torch.randn(rows, OBS_DIM, generator=g),
        actions,
        torch.zeros(rows),
        torch.zeros(rows),
    )
    return rb


def set_constant_gaussian(actor, std):
    """Mean 0 and std `std` everywhere: log_std = -5 + 3.5 (tanh(b) + 1) for the soft clamp to [-5, 2]."""
    with torch.no_grad():
        for layer in (actor.fc_mean, actor.fc_logstd):
            layer.weight.zero_()
        actor.fc_mean.bias.zero_()
        actor.fc_logstd.bias.fill_(math.atanh((math.log(std) + 5) / 3.5 - 1))


def tanh_gaussian_entropy(std, dim):
    """Entropy of tanh(x), x ~ N(0, std^2 I): the Gaussian's, plus E[log(1 - tanh(x)^2)] ~ -E[x^2] for small std."""
    return dim * (0.5 * math.log(2 * math.pi * math.e * std**2) - std**2)


def test_single_policy_spread_entropy_and_saturation_are_the_known_values():
    torch.manual_seed(0)
    actor = sac_single.Actor(stub_env(), 16)
    set_constant_gaussian(actor, STD)
    out = sac_single.policy_diagnostics(actor, filled_buffer(sac_single), seed=1)
    assert out["action_spread"] == pytest.approx(STD, rel=0.1)  # std of tanh(0.05 z) ~ 0.05, from 16 samples
    assert out["entropy_policy0"] == pytest.approx(tanh_gaussian_entropy(STD, ACT_DIM), abs=0.1)  # 1024 samples: s.e. ~0.04
    assert out["saturated_fraction"] == pytest.approx(0.25)
    assert sac_single.policy_diagnostics(actor, filled_buffer(sac_single), seed=1) == out  # its own stream
    torch.manual_seed(5)
    state = torch.get_rng_state()
    sac_single.policy_diagnostics(actor, filled_buffer(sac_single), seed=2)
    assert torch.equal(torch.get_rng_state(), state)  # training's stream untouched


def test_sharedq_policy_diagnostics_per_agent():
    torch.manual_seed(0)
    policy = sac_sharedq.Policy(stub_env(), 16)
    set_constant_gaussian(policy.actors[0], STD)
    set_constant_gaussian(policy.actors[1], 4 * STD)
    out = sac_sharedq.policy_diagnostics(policy, filled_buffer(sac_sharedq), seed=1)
    assert out["entropy_policy0"] == pytest.approx(tanh_gaussian_entropy(STD, 2), abs=0.1)
    assert out["entropy_policy1"] == pytest.approx(tanh_gaussian_entropy(4 * STD, 2), abs=0.1)
    assert out["action_spread"] == pytest.approx((STD + 4 * STD) / 2, rel=0.1)  # the mean over the 4 entries
    assert out["saturated_fraction"] == pytest.approx(0.25)


def clas_parts():
    torch.manual_seed(0)
    latent = clas_sac.LatentLayout(LAYOUT, "partial")
    return latent, clas_sac.Policy(latent, 16), clas_sac.LatentActionModel(latent, OBS_DIM, ACT_DIM, 16, 16, 0.1)


def test_clas_decoders_that_ignore_the_latent_have_no_gain_and_no_spread():
    latent, policy, model = clas_parts()
    rb = filled_buffer(clas_sac)
    out = clas_sac.latent_diagnostics(policy, model, rb, seed=1)
    assert out["decoder_gain_policy"] > 0.01 and out["decoder_gain_posterior"] > 0.01 and out["action_spread"] > 1e-3
    assert out["saturated_fraction"] == pytest.approx(0.25)
    assert set(out) >= {f"entropy_policy{k}" for k in range(3)}
    with torch.no_grad():  # the decoders' first layer reads (o_i, o_c, v_i, v_c): zero the latent's columns
        for decoder, obs in zip(model.decoders, latent.decoder_obs):
            decoder.net[0].weight[:, len(obs) :] = 0.0
    out = clas_sac.latent_diagnostics(policy, model, rb, seed=1)
    assert out["decoder_gain_policy"] == 0.0 and out["decoder_gain_posterior"] == 0.0 and out["action_spread"] == 0.0


def test_clas_reconstruction_on_recent_and_old_rows():
    _, policy, model = clas_parts()
    rb = clas_sac.ReplayBuffer(4096, OBS_DIM, ACT_DIM, "cpu")
    obs = torch.randn(2048, OBS_DIM, generator=torch.Generator().manual_seed(0))
    rb.add(obs, obs, torch.zeros(2048, ACT_DIM), torch.zeros(2048), torch.zeros(2048))  # old: actions 0
    rb.add(obs, obs, torch.full((2048, ACT_DIM), 0.9), torch.zeros(2048), torch.zeros(2048))  # recent: 0.9
    out = clas_sac.latent_diagnostics(policy, model, rb, seed=1)
    # the untrained decoders output about 0: their error is about 0 on the old rows and 0.81 on the recent ones
    assert out["reconstruction_mse_old"] < 0.1 < 0.5 < out["reconstruction_mse_recent"] < 1.0
    assert out["saturated_fraction"] == 0.0  # the newest 1024 rows: 0.9 < 0.95


def test_laser_decoder_that_ignores_the_latent_has_no_gain():
    torch.manual_seed(0)
    env = stub_env()
    policy = laser_sac.Actor(OBS_DIM, ACT_DIM, 16)
    model = laser_sac.LatentActionModel(OBS_DIM, env.action_space, ACT_DIM, 16, 16, decoder_std=0.1)
    rb = filled_buffer(laser_sac)
    out = laser_sac.latent_diagnostics(policy, model, rb, seed=1)
    assert (
        out["decoder_gain_policy"] > 0.01 and out["action_spread"] > 1e-3 and out["saturated_fraction"] == pytest.approx(0.25)
    )
    with torch.no_grad():
        model.decoder.net[0].weight[:, OBS_DIM:] = 0.0  # the decoder reads (o, v)
    out = laser_sac.latent_diagnostics(policy, model, rb, seed=1)
    assert out["decoder_gain_policy"] == 0.0 and out["decoder_gain_posterior"] == 0.0 and out["action_spread"] == 0.0


@pytest.mark.parametrize("module", [sac_single, sac_sharedq, laser_sac, clas_sac], ids=lambda m: m.__name__)
def test_runs_log_the_diagnostics(tmp_path, module):
    run = module.main(toy_args(module, tmp_path, batch_size=16))
    logged = {tag for tag in scalars(run) if tag.startswith("diagnostics/")}
    expected = {"diagnostics/entropy_policy0", "diagnostics/action_spread", "diagnostics/saturated_fraction"}
    if module in (laser_sac, clas_sac):
        expected |= {
            f"diagnostics/{k}"
            for k in ("decoder_gain_policy", "decoder_gain_posterior", "reconstruction_mse_recent", "reconstruction_mse_old")
        }
    assert expected <= logged
