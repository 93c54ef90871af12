"""What the algorithm scripts' tests share: reading a run's TensorBoard scalars back."""

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def scalars(run_dir, without=("charts/SPS",)):
    """{tag: [(step, value), ...]} as TensorBoard reads the run directory (purges included)."""
    accumulator = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    accumulator.Reload()
    return {
        tag: [(event.step, event.value) for event in accumulator.Scalars(tag)]
        for tag in accumulator.Tags()["scalars"] if tag not in without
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
