"""The contract the algorithm scripts share, each test run on every script it concerns.

SHARED_Q and FULL_DEC (multi-agent SAC on the original actions): a short run on every task, checkpoints
that round-trip and hold the evaluated policy, the same seed giving the same numbers, exact resume, two
environments counted exactly (also on the asymmetric task), bad input. LASER and CLAS (a latent action
model, a warm-up): the warm-up trains the latent model only; two environments counted exactly, and the same
numbers and an exact resume with them.
The short run on every task builds the robot tasks; every other test runs on the toy task (cooperative-bar), where
the plumbing it checks is the same and physics adds nothing. What is specific to one algorithm stays in its own test
file.
"""

import importlib
import math
import os

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
import run_utils
from helpers import LATENT_KEYS, SAC_KEYS, TOY, assert_each_env_rows_chain, only_after, scalars, tiny_args, write

NAMES = {"sac_sharedq": "SHARED_Q", "sac_fulldec": "FULL_DEC"}  # the names the scripts' errors use


@pytest.fixture(scope="module", params=["sac_sharedq", "sac_fulldec"])
def multi(request):
    return importlib.import_module(request.param)


@pytest.fixture(scope="module", params=["laser_sac", "clas_sac"])
def latent(request):
    return importlib.import_module(request.param)


@pytest.mark.parametrize("task", envs.TASK_IDS)
def test_short_run_on_every_task_reaches_updates_and_logs_every_key(tmp_path, task, multi):
    run_dir = multi.main(tiny_args(multi, tmp_path, env=task, eval_frequency=120))
    logs = scalars(run_dir, without=())
    n_agents = 4 if task == "four-arm-lift" else 2
    assert SAC_KEYS | {"eval/episodic_return", "eval/success_rate"} | {
        f"losses/alpha_agent{i}" for i in range(n_agents)
    } <= set(logs)
    assert f"losses/alpha_agent{n_agents}" not in logs
    assert [s for s, _ in logs["charts/episodic_return"]] == [30, 60, 90, 120]
    assert [s for s, _ in logs["losses/actor_loss"]] == [100]  # updates start after step 60
    assert logs["eval/success_rate"][0][1] in (0.0, 1.0)
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)
    assert os.path.basename(run_dir).startswith(f"{task}__{multi.ALGORITHM}__1__")
    assert not os.path.exists(os.path.join(run_dir, "INCOMPLETE"))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, multi):
    """A toy-task run with checkpoints (and buffer) at steps 60 and 120 and an evaluation at 120."""
    tmp_path = tmp_path_factory.mktemp("tiny_run")
    args = dict(save_model=True, save_buffer=True, save_interval=60, eval_frequency=120)
    return multi.main(tiny_args(multi, tmp_path, **args)), args


def test_checkpoint_round_trip_gives_identical_deterministic_actions(tmp_path, tiny_run, multi):
    run_dir, _ = tiny_run
    checkpoint = multi.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_120.pt"), TOY)
    env = gym.make(TOY, max_episode_steps=30)
    run_utils.save_checkpoint(str(tmp_path / "again.pt"), checkpoint)
    torch.manual_seed(123)  # another initialisation, so the comparison below can fail
    reloaded = multi.Policy(env, 32)
    obs = torch.as_tensor(env.reset(seed=0)[0]).unsqueeze(0)
    policy = multi.deterministic_policy(checkpoint, env)
    action, latent = policy(obs[0].numpy())
    assert latent is None and action.shape == env.action_space.shape
    assert not torch.equal(reloaded.get_mean_action(obs)[0], torch.as_tensor(action))
    reloaded.load_state_dict(multi.load_checkpoint(str(tmp_path / "again.pt"), TOY)["policy"])
    with torch.no_grad():
        assert torch.equal(reloaded.get_mean_action(obs)[0], torch.as_tensor(action))
    # the checkpoint holds the policy that was evaluated at that step
    eval_return, success_rate = run_utils.evaluate(run_utils.mean_action_policy(reloaded, "cpu"), env, 1, seed=1)
    assert scalars(run_dir)["eval/episodic_return"] == [(120, np.float32(eval_return))]
    assert success_rate in (0.0, 1.0)
    env.close()


def test_same_seed_same_numbers_and_another_seed_differs(tmp_path, tiny_run, multi):
    run_dir, args = tiny_run
    first = scalars(run_dir)
    second = scalars(multi.main(tiny_args(multi, tmp_path / "b", **args)))
    other_seed = scalars(multi.main(tiny_args(multi, tmp_path / "c", seed=2)))
    assert first["losses/qf1_loss"] and first["charts/episodic_return"]
    assert first == second
    assert first["losses/qf1_loss"] != other_seed["losses/qf1_loss"]


def test_resume_matches_uninterrupted_run(tmp_path, tiny_run, multi):
    full, args = tiny_run
    checkpoint = os.path.join(full, "checkpoints", "step_60.pt")
    assert multi.load_checkpoint(checkpoint, TOY)["episode_boundary"]
    resumed = multi.main(tiny_args(multi, tmp_path, **args, resume=checkpoint))
    expected = only_after(scalars(full), 60)
    assert expected["losses/actor_loss"] and expected["eval/episodic_return"]
    assert scalars(resumed) == expected
    assert not os.path.exists(os.path.join(resumed, "INCOMPLETE"))


@pytest.fixture(scope="module")
def two_env_run(tmp_path_factory, multi):
    """A toy-task run in two environments (subprocesses): 60 iterations of one step in each (30-step
    episodes), updates from step 31, checkpoints (and buffer) at steps 60 and 120, evaluations at 60 and 120."""
    tmp_path = tmp_path_factory.mktemp("two_env_run")
    args = dict(num_envs=2, learning_starts=30, save_model=True, save_buffer=True, save_interval=50, eval_frequency=60)
    return multi.main(tiny_args(multi, tmp_path, **args)), args


def test_two_envs_count_steps_exactly_and_store_each_env_own_transitions(two_env_run, multi):
    run_dir, _ = two_env_run
    logs = scalars(run_dir, without=())
    assert SAC_KEYS | {"eval/episodic_return", "eval/success_rate", "losses/alpha_agent0", "losses/alpha_agent1"} <= set(logs)
    # both environments end their 30-step episodes at steps 60 and 120, each one logged
    assert [s for s, _ in logs["charts/episodic_return"]] == [60, 60, 120, 120]
    assert [v for _, v in logs["charts/episodic_length"]] == [30, 30, 30, 30]
    assert [s for s, _ in logs["losses/qf1_loss"]] == [s for s, _ in logs["losses/actor_loss"]] == [100]
    assert [s for s, _ in logs["eval/episodic_return"]] == [60, 120]
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)
    # the first step at or after 50 at which both environments end an episode: 60
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == ["step_120.pt", "step_60.pt"]
    for step, episodes, updates in [(60, [1, 1], 60 - 30), (120, [2, 2], 120 - 30)]:
        checkpoint = multi.load_checkpoint(os.path.join(run_dir, "checkpoints", f"step_{step}.pt"), TOY)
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


def test_two_envs_same_seed_same_numbers_and_exact_resume(tmp_path, two_env_run, multi):
    full, args = two_env_run
    again = multi.main(tiny_args(multi, tmp_path / "again", **args))
    assert scalars(again) == scalars(full)
    checkpoint = os.path.join(full, "checkpoints", "step_60.pt")
    resumed = multi.main(tiny_args(multi, tmp_path / "resumed", **args, resume=checkpoint))
    expected = only_after(scalars(full), 60)
    assert expected["charts/episodic_return"] and expected["losses/qf1_loss"] and expected["eval/episodic_return"]
    assert scalars(resumed) == expected


def test_project_task_runs_with_two_envs(tmp_path, multi):
    # the asymmetric task: the agents' unequal observation and action slices, cut from a batch of two
    args = tiny_args(
        multi,
        tmp_path,
        env="dual-arm-lift-asym",
        num_envs=2,
        total_timesteps=100,
        learning_starts=50,
        max_episode_steps=25,
        eval_frequency=100,
    )
    logs = scalars(multi.main(args), without=())
    assert SAC_KEYS | {"eval/episodic_return", "eval/success_rate", "losses/alpha_agent0", "losses/alpha_agent1"} <= set(logs)
    assert [s for s, _ in logs["charts/episodic_return"]] == [50, 50, 100, 100]
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)


@pytest.mark.parametrize(
    "case",
    [
        "gymnasium id",
        "unknown env",
        "learning never starts",
        "no hidden units",
        "other algorithm",
        "other task",
        "no envs",
        "steps not a multiple of envs",
    ],
)
def test_bad_input_raises_one_clear_error_and_leaves_no_run_directory(tmp_path, tiny_run, multi, case):
    good = os.path.join(tiny_run[0], "checkpoints", "step_60.pt")
    overrides, message = {
        "gymnasium id": (
            {"env": "Pendulum-v1"},
            rf"--env 'Pendulum-v1' has no multi-agent layout: {NAMES[multi.ALGORITHM]} needs one of the project's tasks "
            r"dual-arm-peg-in-hole, dual-arm-lift, four-arm-lift, dual-arm-lift-asym",
        ),
        "unknown env": ({"env": "no-such-task"}, r"--env 'no-such-task' has no multi-agent layout"),
        "learning never starts": (
            {"learning_starts": 120},
            r"--learning-starts must be in \[0, --total-timesteps=120\), got 120",
        ),
        "no hidden units": ({"hidden_dim": 0}, r"--hidden-dim must be positive, got 0"),
        "other algorithm": (
            {"resume": write(tmp_path / "single.pt", {"algorithm": "sac_single", "format": 1, "env_id": "dual-arm-lift"})},
            rf"written by 'sac_single', expected '{multi.ALGORITHM}'",
        ),
        "other task": ({"env": "four-arm-lift", "resume": good}, r"for env 'cooperative-bar', expected 'four-arm-lift'"),
        "no envs": ({"num_envs": 0}, r"--num-envs must be positive, got 0"),
        "steps not a multiple of envs": ({"num_envs": 7}, r"--total-timesteps=120 must be a multiple of --num-envs=7"),
    }[case]
    with pytest.raises(ValueError, match=message):
        multi.main(tiny_args(multi, tmp_path, **overrides))
    assert not (tmp_path / "runs").exists()


def test_latent_two_envs_count_steps_exactly_and_store_each_env_own_transitions(tmp_path, latent):
    # on dual-arm-lift, whose episodes never end early (the toy task ends one on success, here at step 68)
    args = dict(env="dual-arm-lift", num_envs=2, eval_frequency=120, save_model=True, save_buffer=True)
    run_dir = latent.main(tiny_args(latent, tmp_path, **args))
    logs = scalars(run_dir, without=())
    assert LATENT_KEYS | {"eval/episodic_return", "eval/success_rate"} <= set(logs)
    assert all(math.isfinite(v) for events in logs.values() for _, v in events)
    # 60 iterations of one step in each environment: both end their 30-step episodes at steps 60 and 120
    assert [s for s, _ in logs["charts/episodic_return"]] == [60, 60, 120, 120]
    assert [v for _, v in logs["charts/episodic_length"]] == [30, 30, 30, 30]
    assert [s for s, _ in logs["losses/elbo"]] == [100] and [s for s, _ in logs["losses/actor_loss"]] == [100]
    assert [s for s, _ in logs["eval/episodic_return"]] == [120]
    checkpoint = latent.load_checkpoint(os.path.join(run_dir, "checkpoints", "step_120.pt"), "dual-arm-lift")
    assert checkpoint["episodes"] == [2, 2]
    # one update per environment step: of the latent model from the step the buffer holds a batch (16) on,
    # of SAC after the 60 warm-up steps (the actor: policy_frequency=2 steps at every second step)
    assert checkpoint["model_optimizer"]["state"][0]["step"].item() == 120 - 16 + 1
    assert checkpoint["q_optimizer"]["state"][0]["step"].item() == 120 - 60
    assert checkpoint["actor_optimizer"]["state"][0]["step"].item() == 120 - 60
    buffer = checkpoint["buffer"]
    assert len(buffer["observations"]) == 120
    assert_each_env_rows_chain(buffer, num_envs=2, episode_length=30)


def test_latent_two_envs_same_seed_same_numbers_and_exact_resume(tmp_path, latent):
    # 20-step episodes: both environments end theirs at steps 40, 80 and 120
    common = dict(num_envs=2, max_episode_steps=20, save_model=True, save_buffer=True, save_interval=50, eval_frequency=60)
    full = latent.main(tiny_args(latent, tmp_path / "full", **common))
    again = latent.main(tiny_args(latent, tmp_path / "again", **common))
    assert scalars(again) == scalars(full)
    # the first step at or after 50 at which both environments end an episode: 80, after the warm-up
    assert sorted(os.listdir(os.path.join(full, "checkpoints"))) == ["step_120.pt", "step_80.pt"]
    resumed = latent.main(
        tiny_args(latent, tmp_path / "resumed", **common, resume=os.path.join(full, "checkpoints", "step_80.pt"))
    )
    expected = only_after(scalars(full), 80)
    assert expected["charts/episodic_return"] and expected["losses/actor_loss"] and expected["losses/elbo"]
    assert expected["eval/episodic_return"]
    assert scalars(resumed) == expected


def test_warmup_trains_only_the_latent_model(tmp_path, latent):
    # checkpoints at the episode ends 30, 60 (both in the warm-up), 90 and 120
    run_dir = latent.main(tiny_args(latent, tmp_path, save_model=True, save_interval=30))
    ckpt = {s: latent.load_checkpoint(os.path.join(run_dir, "checkpoints", f"step_{s}.pt"), TOY) for s in (30, 60, 90)}

    def same(name, a, b):
        return all(torch.equal(x, y) for x, y in zip(ckpt[a][name].values(), ckpt[b][name].values()))

    for name in ("policy", "qf1", "qf2", "qf1_target"):
        assert same(name, 30, 60), name  # warm-up: untouched
        assert not same(name, 60, 90), name  # after it: trained
    assert not same("model", 30, 60) and not same("model", 60, 90)  # the latent model trains throughout
    assert torch.equal(ckpt[60]["log_alpha"], ckpt[30]["log_alpha"]) and not torch.equal(
        ckpt[90]["log_alpha"], ckpt[60]["log_alpha"]
    )
