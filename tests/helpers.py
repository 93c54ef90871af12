"""What the tests share: reading a run's TensorBoard scalars back, a stub multi-agent env, test files."""

import types

import gymnasium as gym
import numpy as np
import torch

import envs
from results_io import read_scalars
from speed import PER_STEP  # SAC's one update per step: the schedule these tests were written for

# What every SAC script logs (CleanRL's keys), and what the scripts with a latent action model add (diagnostics/*
# and eval/* come on top, and are tested where they are logged)
SAC_KEYS = frozenset(
    {
        "charts/episodic_return",
        "charts/episodic_length",
        "charts/SPS",
        "losses/qf1_values",
        "losses/qf2_values",
        "losses/qf1_loss",
        "losses/qf2_loss",
        "losses/qf_loss",
        "losses/actor_loss",
        "losses/alpha",
        "losses/alpha_loss",
    }
)
LATENT_KEYS = SAC_KEYS | {"losses/elbo", "losses/reconstruction", "losses/reconstruction_mse", "losses/kl"}

# a made-up three-agent layout with unequal parts: o_1 = obs[0:5], o_2 = obs[5:9], o_3 = obs[9:15],
# o_c = obs[15:18]; u_1 = act[0:3], u_2 = act[3:5], u_3 = act[5:9]
THREE_AGENTS = envs.Layout(
    (
        envs.Agent("A", slice(0, 5), slice(0, 3)),
        envs.Agent("B", slice(5, 9), slice(3, 5)),
        envs.Agent("C", slice(9, 15), slice(5, 9)),
    ),
    slice(15, 18),
)


def stub_env(layout=THREE_AGENTS):
    """What the multi-agent modules read from a task: its layout and its spaces (no simulator)."""
    obs_dim, act_dim = layout.shared_obs.stop, layout.agents[-1].act.stop
    env = types.SimpleNamespace(
        layout=layout,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
        action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
    )
    env.unwrapped = env
    return env


TOY = "cooperative-bar"  # the plumbing's task: physics adds nothing to what the contract tests check


def tiny_args(module, tmp_path, **overrides):
    """Args of a script for a run of four 30-step episodes of the toy task (or `env`) with small networks; updates
    (SAC, or SAC after the latent model's warm-up) after 60 steps, one update per step (PER_STEP)."""
    fields = dict(
        PER_STEP,
        env=TOY,
        seed=1,
        total_timesteps=120,
        batch_size=16,
        hidden_dim=32,
        buffer_size=10_000,
        max_episode_steps=30,
        eval_frequency=0,
        eval_episodes=1,
        runs_dir=str(tmp_path / "runs"),
    )
    if "warmup_steps" in module.Args.__dataclass_fields__:
        fields.update(warmup_steps=60, model_hidden_dim=32)
    else:
        fields.update(learning_starts=60)
    fields.update(overrides)
    return module.Args(**fields)


def toy_args(module, tmp_path, start=100, hidden=16, **overrides):
    """Args of a script for a tiny run of the toy task (cooperative-bar): 300 steps, networks of `hidden` units (the
    latent model's too), updates (or the latent model's warm-up's end) after `start` steps, one update per step
    (PER_STEP)."""
    fields = module.Args.__dataclass_fields__
    args = dict(
        PER_STEP,
        env="cooperative-bar",
        seed=1,
        total_timesteps=300,
        batch_size=32,
        hidden_dim=hidden,
        buffer_size=1000,
        eval_frequency=0,
        runs_dir=str(tmp_path),
    )
    args["warmup_steps" if "warmup_steps" in fields else "learning_starts"] = start
    if "model_hidden_dim" in fields:
        args["model_hidden_dim"] = hidden
    args.update(overrides)
    return module.Args(**args)


def write(path, payload):
    """A file for the bad-input tests: raw bytes, or a torch-saved payload (e.g. another algorithm's checkpoint)."""
    if isinstance(payload, bytes):
        path.write_bytes(payload)
    else:
        torch.save(payload, path)
    return str(path)


def scalars(run_dir, without=("charts/SPS",)):
    """{tag: [(step, value), ...]} as TensorBoard reads the run directory (purges included; results_io.read_scalars)."""
    return {
        tag: [(event.step, event.value) for event in events]
        for tag, events in read_scalars(run_dir).items()
        if tag not in without
    }


def only_after(logs, step):
    return {tag: [(s, v) for s, v in events if s > step] for tag, events in logs.items()}


def assert_each_env_rows_chain(buffer, num_envs, episode_length):
    """A replay buffer filled by `num_envs` environments in lock step (row N i + k is environment k's
    i-th step): within each environment's episodes every next observation is the following row's
    observation, at each episode end it is not (a seeded reset follows), and the environments start
    from different states (their own episode seeds)."""
    obs, next_obs = buffer["observations"].numpy(), buffer["next_observations"].numpy()
    for k in range(num_envs):
        env_obs, env_next = obs[k::num_envs], next_obs[k::num_envs]
        for i in range(len(env_obs) - 1):
            if (i + 1) % episode_length:
                assert np.array_equal(env_next[i], env_obs[i + 1]), f"environment {k}, step {i}"
            else:
                assert not np.allclose(env_next[i], env_obs[i + 1]), f"environment {k}: no reset after step {i}"
    assert not np.allclose(obs[0], obs[1])
