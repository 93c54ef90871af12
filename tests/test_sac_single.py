"""Tests of sac_single.py: tiny CPU runs called in-process through `sac_single.main`.

pytest tests/test_sac_single.py            # the default suite (about a minute on 2 cores)
pytest tests/test_sac_single.py -m slow    # the learning check on Pendulum-v1 (about 3 minutes)
"""

import math
import os

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
import run_utils
import sac_single
from helpers import PER_STEP, SAC_KEYS, assert_each_env_rows_chain, only_after, scalars, write


def tiny_args(tmp_path, **overrides):
    """A Pendulum-v1 run of a few hundred steps with small networks (episodes are 200 steps), one update per step."""
    fields = dict(
        PER_STEP,
        env="Pendulum-v1",
        seed=1,
        total_timesteps=500,
        learning_starts=100,
        batch_size=32,
        hidden_dim=32,
        buffer_size=10_000,
        eval_frequency=0,
        eval_episodes=1,
        runs_dir=str(tmp_path / "runs"),
    )
    fields.update(overrides)
    return sac_single.Args(**fields)


@pytest.fixture(scope="module")
def pendulum_checkpoint(tmp_path_factory):
    """The final checkpoint of a short Pendulum-v1 run that also evaluated at its last step."""
    tmp_path = tmp_path_factory.mktemp("pendulum_checkpoint")
    run_dir = sac_single.main(tiny_args(tmp_path, total_timesteps=300, eval_frequency=300, eval_episodes=2, save_model=True))
    return run_dir, os.path.join(run_dir, "checkpoints", "step_300.pt")


def test_pendulum_run_reaches_updates_and_logs_every_key(tmp_path):
    run_dir = sac_single.main(tiny_args(tmp_path, total_timesteps=600, eval_frequency=300, eval_episodes=2))
    logs = scalars(run_dir, without=())
    assert SAC_KEYS | {"eval/episodic_return"} <= set(logs)
    assert "eval/success_rate" not in logs  # Pendulum reports no success
    assert [s for s, _ in logs["charts/episodic_return"]] == [200, 400, 600]
    assert [s for s, _ in logs["charts/episodic_length"]] == [200, 400, 600]
    assert [v for _, v in logs["charts/episodic_length"]] == [200, 200, 200]
    assert [s for s, _ in logs["losses/qf1_loss"]] == [200, 300, 400, 500, 600]  # updates start after step 100
    assert [s for s, _ in logs["eval/episodic_return"]] == [300, 600]
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)
    assert os.path.basename(run_dir).startswith("Pendulum-v1__sac_single__1__")
    assert not os.path.exists(os.path.join(run_dir, "INCOMPLETE"))


@pytest.mark.parametrize("task", envs.TASK_IDS)
def test_project_task_run_logs_every_key(tmp_path, task):
    # 25-step episodes and one evaluation episode: a robosuite step costs ~25 ms here
    args = tiny_args(
        tmp_path,
        env=task,
        total_timesteps=100,
        learning_starts=50,
        batch_size=16,
        max_episode_steps=25,
        eval_frequency=100,
        eval_episodes=1,
    )
    logs = scalars(sac_single.main(args), without=())
    assert SAC_KEYS | {"eval/episodic_return", "eval/success_rate"} <= set(logs)
    assert [s for s, _ in logs["charts/episodic_return"]] == [25, 50, 75, 100]
    assert logs["eval/success_rate"][0][1] in (0.0, 1.0)
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)


@pytest.mark.parametrize("task", envs.TASK_IDS)
def test_project_task_resume_matches_uninterrupted_run(tmp_path, task):
    common = dict(
        env=task,
        total_timesteps=100,
        learning_starts=30,
        batch_size=16,
        max_episode_steps=25,
        save_model=True,
        save_buffer=True,
        save_interval=50,
    )
    full = sac_single.main(tiny_args(tmp_path / "full", **common))
    resumed = sac_single.main(
        tiny_args(tmp_path / "resumed", **common, resume=os.path.join(full, "checkpoints", "step_50.pt"))
    )
    expected = only_after(scalars(full), 50)
    assert expected["charts/episodic_return"] and expected["losses/qf1_loss"]
    assert scalars(resumed) == expected


def test_checkpoint_round_trip_gives_bit_identical_mean_action(tmp_path, pendulum_checkpoint):
    _, path = pendulum_checkpoint
    env = sac_single.make_env("Pendulum-v1", seed=0)
    checkpoint = sac_single.load_checkpoint(path, "Pendulum-v1")
    trained = sac_single.Actor(env, hidden_dim=32)
    trained.load_state_dict(checkpoint["actor"])
    run_utils.save_checkpoint(str(tmp_path / "again.pt"), checkpoint)

    torch.manual_seed(123)  # a different initialisation, so the comparison below can fail
    reloaded = sac_single.Actor(env, hidden_dim=32)
    obs = torch.tensor([[0.3, -0.9, 1.7], [1.0, 0.0, -8.0]])
    assert not torch.equal(reloaded.get_mean_action(obs), trained.get_mean_action(obs))
    reloaded.load_state_dict(sac_single.load_checkpoint(str(tmp_path / "again.pt"), "Pendulum-v1")["actor"])
    with torch.no_grad():
        assert torch.equal(reloaded.get_mean_action(obs), trained.get_mean_action(obs))
        assert torch.equal(reloaded.get_action(obs)[2], trained.get_action(obs)[2])
        assert torch.equal(reloaded.get_action(obs)[2], reloaded.get_mean_action(obs))


def test_checkpoint_holds_the_actor_that_was_evaluated(pendulum_checkpoint):
    run_dir, path = pendulum_checkpoint
    env = sac_single.make_env("Pendulum-v1", seed=1)
    actor = sac_single.Actor(env, hidden_dim=32)
    actor.load_state_dict(sac_single.load_checkpoint(path, "Pendulum-v1")["actor"])
    policy = run_utils.mean_action_policy(actor, "cpu")
    eval_return, success_rate = run_utils.evaluate(policy, env, num_episodes=2, seed=1)
    assert success_rate is None
    assert scalars(run_dir)["eval/episodic_return"] == [(300, np.float32(eval_return))]


def test_resume_matches_uninterrupted_run(tmp_path):
    common = dict(total_timesteps=1000, save_model=True, save_buffer=True, save_interval=300, eval_frequency=500)
    full = sac_single.main(tiny_args(tmp_path / "full", **common))
    # the interrupted run saves at the first episode ends at or after steps 300 and 600, and at its end
    interrupted = sac_single.main(tiny_args(tmp_path / "interrupted", **common | {"total_timesteps": 700}))
    assert sorted(os.listdir(os.path.join(interrupted, "checkpoints"))) == ["step_400.pt", "step_600.pt", "step_700.pt"]
    checkpoint = os.path.join(interrupted, "checkpoints", "step_400.pt")
    assert sac_single.load_checkpoint(checkpoint, "Pendulum-v1")["episode_boundary"]

    # continues in the same run directory; what the first process logged after step 400 is purged
    resumed = sac_single.main(tiny_args(tmp_path / "interrupted", **common, resume=checkpoint))
    assert resumed == interrupted
    expected = scalars(full)
    assert len(expected["losses/qf1_loss"]) == 9 and len(expected["eval/episodic_return"]) == 2
    assert scalars(resumed) == expected
    assert not os.path.exists(os.path.join(resumed, "INCOMPLETE"))


def test_resume_without_buffer_warns_and_refills_before_updating(tmp_path):
    first = sac_single.main(tiny_args(tmp_path, total_timesteps=400, save_model=True))
    checkpoint = os.path.join(first, "checkpoints", "step_400.pt")
    with pytest.warns(UserWarning, match="no replay buffer"):
        resumed = sac_single.main(tiny_args(tmp_path, total_timesteps=700, resume=checkpoint))
    # learning_starts=100 fresh transitions first: updates again from step 501, so the next loss log is at 600
    steps = [s for s, _ in scalars(resumed)["losses/qf1_loss"]]
    assert steps == [200, 300, 400, 600, 700]


def test_same_seed_same_numbers_and_another_seed_differs(tmp_path):
    first = scalars(sac_single.main(tiny_args(tmp_path / "a")))
    second = scalars(sac_single.main(tiny_args(tmp_path / "b")))
    other_seed = scalars(sac_single.main(tiny_args(tmp_path / "c", seed=2)))
    assert first["losses/qf1_loss"] and first["charts/episodic_return"]
    assert first == second
    assert first["losses/qf1_loss"] != other_seed["losses/qf1_loss"]
    assert first["charts/episodic_return"] != other_seed["charts/episodic_return"]


def test_evaluation_does_not_change_training(tmp_path):
    # evaluation uses the mean action and its own seeded env: it draws from none of the training's RNGs
    without_eval = scalars(sac_single.main(tiny_args(tmp_path / "a", total_timesteps=400)))
    with_eval = scalars(sac_single.main(tiny_args(tmp_path / "b", total_timesteps=400, eval_frequency=200)))
    assert "eval/episodic_return" in with_eval
    del with_eval["eval/episodic_return"]
    assert with_eval == without_eval


def test_time_limit_is_not_stored_as_termination(tmp_path):
    """Every stored transition must follow Pendulum's dynamics, including the last of each episode:
    its next observation is the true one (not the reset one) and its termination flag is 0."""
    run_dir = sac_single.main(tiny_args(tmp_path, total_timesteps=400, save_model=True, save_buffer=True))
    buffer = sac_single.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_400.pt"), "Pendulum-v1")["buffer"]
    obs, next_obs, actions = buffer["observations"].numpy(), buffer["next_observations"].numpy(), buffer["actions"].numpy()
    assert len(obs) == 400
    assert not buffer["terminations"].any()
    pendulum = gym.make("Pendulum-v1").unwrapped
    pendulum.reset(seed=0)
    for i in range(len(obs)):
        pendulum.state = np.array([np.arctan2(obs[i, 1], obs[i, 0]), obs[i, 2]], dtype=np.float64)
        expected, *_ = pendulum.step(actions[i])
        np.testing.assert_allclose(next_obs[i], expected, atol=1e-4, err_msg=f"transition {i}")
    assert np.array_equal(next_obs[:199], obs[1:200])  # within an episode, one step's next obs is the next's obs
    assert not np.allclose(next_obs[199], obs[200])  # across the time limit it is not: episode 2 starts from reset


def test_two_envs_count_steps_exactly_and_store_each_env_own_transitions(tmp_path):
    run_dir = sac_single.main(
        tiny_args(
            tmp_path,
            total_timesteps=600,
            learning_starts=101,
            num_envs=2,
            eval_frequency=300,
            save_model=True,
            save_buffer=True,
        )
    )
    logs = scalars(run_dir, without=())
    assert SAC_KEYS | {"eval/episodic_return"} <= set(logs)
    # 300 iterations of one step in each environment: both end their first 200-step episode at step 400
    assert [s for s, _ in logs["charts/episodic_return"]] == [400, 400]
    assert [v for _, v in logs["charts/episodic_length"]] == [200, 200]
    assert logs["charts/episodic_return"][0][1] != logs["charts/episodic_return"][1][1]
    assert [s for s, _ in logs["losses/qf1_loss"]] == [200, 300, 400, 500, 600]
    assert [s for s, _ in logs["eval/episodic_return"]] == [300, 600]
    checkpoint = sac_single.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_600.pt"), "Pendulum-v1")
    assert checkpoint["episodes"] == [1, 1]
    # one critic update per environment step after the first learning_starts=101 (an odd one: the updates of
    # an iteration are counted one by one, step 102 updates and step 101, taken in the same iteration, does not)
    assert checkpoint["q_optimizer"]["state"][0]["step"].item() == 600 - 101
    buffer = checkpoint["buffer"]
    assert len(buffer["observations"]) == 600
    assert_each_env_rows_chain(buffer, num_envs=2, episode_length=200)


def test_two_envs_same_seed_same_numbers_and_exact_resume(tmp_path):
    common = dict(num_envs=2, total_timesteps=1000, save_model=True, save_buffer=True, save_interval=300, eval_frequency=500)
    full = sac_single.main(tiny_args(tmp_path / "full", **common))
    again = sac_single.main(tiny_args(tmp_path / "again", **common))
    assert scalars(again) == scalars(full)
    # the first step at or after 300 at which both environments end an episode: 400
    assert sorted(os.listdir(os.path.join(full, "checkpoints"))) == ["step_1000.pt", "step_400.pt", "step_800.pt"]
    checkpoint = os.path.join(full, "checkpoints", "step_400.pt")
    resumed = sac_single.main(tiny_args(tmp_path / "resumed", **common, resume=checkpoint))
    expected = only_after(scalars(full), 400)
    assert expected["charts/episodic_return"] and expected["losses/qf1_loss"] and expected["eval/episodic_return"]
    assert scalars(resumed) == expected


def test_project_task_runs_with_two_envs(tmp_path):
    args = tiny_args(
        tmp_path,
        env="dual-arm-lift",
        num_envs=2,
        total_timesteps=100,
        learning_starts=50,
        batch_size=16,
        max_episode_steps=25,
        eval_frequency=100,
        eval_episodes=1,
    )
    logs = scalars(sac_single.main(args), without=())
    assert SAC_KEYS | {"eval/episodic_return", "eval/success_rate"} <= set(logs)
    assert [s for s, _ in logs["charts/episodic_return"]] == [50, 50, 100, 100]
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)


class NoRenderEnv(gym.Env):
    """A tiny env without any render mode, to exercise --capture-video's fallback."""

    metadata = {"render_modes": []}

    def __init__(self, render_mode=None):
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1, 1, 2).astype(np.float32), {}

    def step(self, action):
        return self.np_random.uniform(-1, 1, 2).astype(np.float32), -float(action[0] ** 2), False, False, {}


gym.register("test/NoRender-v0", entry_point=NoRenderEnv, max_episode_steps=20)


def test_capture_video_without_rendering_warns_and_trains(tmp_path):
    args = tiny_args(
        tmp_path, env="test/NoRender-v0", total_timesteps=200, learning_starts=50, eval_frequency=100, capture_video=True
    )
    with pytest.warns(UserWarning, match="--capture-video: cannot record videos of test/NoRender-v0"):
        run_dir = sac_single.main(args)
    assert [s for s, _ in scalars(run_dir)["eval/episodic_return"]] == [100, 200]
    assert not os.path.exists(os.path.join(run_dir, "videos"))


@pytest.mark.parametrize(
    "case",
    [
        "unknown env",
        "no steps",
        "learning never starts",
        "no batch",
        "other algorithm",
        "other task",
        "corrupt file",
        "truncated checkpoint",
        "not a checkpoint",
        "missing file",
        "no envs",
        "steps not a multiple of envs",
    ],
)
def test_bad_input_raises_one_clear_error_and_leaves_no_run_directory(tmp_path, pendulum_checkpoint, case):
    _, good = pendulum_checkpoint
    with open(good, "rb") as f:
        half = f.read()
    half = half[: len(half) // 2]
    overrides, message = {
        "unknown env": (
            {"env": "no-such-task"},
            r"unknown --env 'no-such-task'.*dual-arm-peg-in-hole.*any registered gymnasium id",
        ),
        "no steps": ({"total_timesteps": 0}, r"--total-timesteps must be positive, got 0"),
        "learning never starts": (
            {"learning_starts": 500},
            r"--learning-starts must be in \[0, --total-timesteps=500\), got 500",
        ),
        "no batch": ({"batch_size": 0}, r"--batch-size must be positive, got 0"),
        "other algorithm": (
            {"resume": write(tmp_path / "clas.pt", {"algorithm": "clas_sac", "format": 1, "env_id": "Pendulum-v1"})},
            r"written by 'clas_sac', expected 'sac_single'",
        ),
        "other task": (
            {"env": "MountainCarContinuous-v0", "resume": good},
            r"for env 'Pendulum-v1', expected 'MountainCarContinuous-v0'",
        ),
        "corrupt file": (
            {"resume": write(tmp_path / "corrupt.pt", b"\x00 not a zip archive " * 50)},
            r"cannot read checkpoint",
        ),
        "truncated checkpoint": ({"resume": write(tmp_path / "half.pt", half)}, r"cannot read checkpoint"),
        "not a checkpoint": (
            {"resume": write(tmp_path / "weights.pt", {"weight": torch.zeros(3)})},
            r"is not a checkpoint of this project",
        ),
        "missing file": ({"resume": str(tmp_path / "nowhere.pt")}, r"cannot read checkpoint .*nowhere\.pt"),
        "no envs": ({"num_envs": 0}, r"--num-envs must be positive, got 0"),
        "steps not a multiple of envs": ({"num_envs": 3}, r"--total-timesteps=500 must be a multiple of --num-envs=3"),
    }[case]
    with pytest.raises(ValueError, match=message):
        sac_single.main(tiny_args(tmp_path, **overrides))
    assert not (tmp_path / "runs").exists()


def test_resume_with_changed_hyperparameters_is_refused(tmp_path, pendulum_checkpoint):
    _, good = pendulum_checkpoint
    with pytest.raises(ValueError, match=r"flags differ.*'q_lr': \(0\.0003, 0\.001\)"):
        sac_single.main(tiny_args(tmp_path, total_timesteps=600, q_lr=1e-3, resume=good))
    assert not (tmp_path / "runs").exists()


def test_track_without_wandb_says_how_to_install_it(tmp_path):
    try:
        import wandb  # noqa: F401

        pytest.skip("wandb is installed")
    except ImportError:
        pass
    with pytest.raises(ImportError, match="pip install wandb"):
        sac_single.main(tiny_args(tmp_path, track=True))
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_pendulum_learns(tmp_path):
    # rl-baselines3-zoo's SAC reaches about -160 at this budget; default networks (256x256), one update per step at
    # batch 256
    run_dir = sac_single.main(
        sac_single.Args(
            **PER_STEP,
            env="Pendulum-v1",
            total_timesteps=20_000,
            eval_frequency=10_000,
            runs_dir=str(tmp_path / "runs"),
        )
    )
    final_step, final_return = scalars(run_dir)["eval/episodic_return"][-1]
    assert final_step == 20_000
    assert final_return > -250


def test_capture_video_records_one_video_per_evaluation(tmp_path):
    # a project task: robosuite renders offscreen through EGL (Pendulum-v1 would need pygame, not installed)
    args = tiny_args(
        tmp_path,
        env="dual-arm-lift",
        total_timesteps=40,
        learning_starts=20,
        batch_size=16,
        max_episode_steps=20,
        eval_frequency=20,
        eval_episodes=1,
        capture_video=True,
    )
    run_dir = sac_single.main(args)
    videos = os.path.join(run_dir, "videos")
    assert sorted(os.listdir(videos)) == ["eval-step-20.mp4", "eval-step-40.mp4"]
    assert all(os.path.getsize(os.path.join(videos, name)) > 1000 for name in os.listdir(videos))
