"""The run plumbing of run_utils.py, tested once: every algorithm script imports these same functions.

On the toy task and on numbers worked out by hand, where no simulator adds anything: the update schedule, the
replay buffer and its saved rows, Polyak averaging, evaluation's seeded episodes, the flag checks, resume's
refusals, the checkpoint writer's refusal of non-finite weights, the finite-value writer, the run directory's
INCOMPLETE marker and when checkpoints are written, and the RNG state round trip. What each script does with
them (its numbers, its resume, its checkpoint contents) is in its own tests and in tests/test_contract.py.
"""

import io
import os
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers cooperative-bar)
import run_utils


@dataclass
class Flags:
    """The flags run_utils reads, at values that pass every check."""

    env: str = "cooperative-bar"
    exp_name: str = "test"
    seed: int = 1
    total_timesteps: int = 200
    batch_size: int = 16
    train_frequency: int = 1
    gradient_steps: int = 1
    policy_frequency: int = 2
    target_network_frequency: int = 1
    hidden_dim: int = 16
    eval_episodes: int = 1
    eval_frequency: int = 0
    save_interval: int = 100
    torch_threads: int = 1
    num_envs: int = 1
    max_episode_steps: int | None = None
    gamma: float = 0.99
    tau: float = 0.005
    save_model: bool = False
    save_buffer: bool = False
    track: bool = False
    resume: str | None = None
    runs_dir: str = "runs"
    learning_rate: float = 1e-3


def test_scheduled_updates_number_the_updates_as_if_the_schedule_ran_from_step_zero():
    # F = 3, G = 2: updates after steps 3, 6, 9, ...; the step-6 pair is numbers 3 and 4 wherever a chunk starts
    assert run_utils.scheduled_updates(4, 9, 3, 2) == [(6, 3), (6, 4), (9, 5), (9, 6)]
    assert run_utils.scheduled_updates(1, 2, 3, 2) == []
    assert run_utils.scheduled_updates(7, 7, 1, 1) == [(7, 7)]  # F = G = 1: update n follows step n


def test_episode_seeds_differ_by_stream_and_episode_and_repeat_for_the_same_triple():
    seeds = {run_utils.episode_seed(1, stream, k) for stream in range(4) for k in range(10)}
    assert len(seeds) == 40
    assert run_utils.episode_seed(1, run_utils.EVAL_STREAM, 3) == run_utils.episode_seed(1, 1, 3)


def test_a_saved_buffer_holds_only_its_filled_rows_and_restores_them():
    rb = run_utils.ReplayBuffer(100_000, 5, 2, "cpu")
    rb.add(np.ones((3, 5)), 2 * np.ones((3, 5)), np.ones((3, 2)), np.arange(3.0), np.array([0, 0, 1]))
    saved = io.BytesIO()
    torch.save(rb.state_dict(), saved)
    assert saved.tell() < 20_000  # 3 rows; all 100k rows would be 5.6 MB
    again = run_utils.ReplayBuffer(100_000, 5, 2, "cpu")
    again.load_state_dict(torch.load(io.BytesIO(saved.getvalue()), weights_only=True))
    assert again.size == 3 and again.pos == 3 and not again.full
    assert torch.equal(again.rewards[:3, 0], torch.tensor([0.0, 1.0, 2.0]))
    assert torch.equal(again.terminations[:3, 0], torch.tensor([0.0, 0.0, 1.0]))
    assert torch.equal(again.next_observations[:3], 2 * torch.ones(3, 5))


def test_the_buffer_wraps_around_and_samples_only_filled_rows():
    rb = run_utils.ReplayBuffer(4, 1, 1, "cpu")
    for k in range(6):  # rows 4 and 5 overwrite rows 0 and 1
        rb.add(np.full((1, 1), k), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), np.zeros(1))
    assert rb.full and rb.pos == 2
    assert rb.observations.flatten().tolist() == [4.0, 5.0, 2.0, 3.0]
    assert rb.observations[run_utils.buffer_rows(rb, 3, newest=True)].flatten().tolist() == [3.0, 4.0, 5.0]
    half = run_utils.ReplayBuffer(100, 1, 1, "cpu")
    half.add(np.ones((2, 1)), np.zeros((2, 1)), np.zeros((2, 1)), np.zeros(2), np.zeros(2))
    assert (half.sample(500).observations == 1).all()  # never an empty row


def test_polyak_update_moves_the_target_a_fraction_tau_towards_the_online_network():
    online, target = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
    with torch.no_grad():
        online.weight.fill_(1.0)
        target.weight.fill_(0.0)
    run_utils.polyak_update(online, target, 0.1)
    run_utils.polyak_update(online, target, 0.1)
    assert torch.allclose(target.weight, torch.full((1, 2), 0.19))  # 1 - 0.9^2


def test_evaluation_plays_the_same_seeded_episodes_and_reports_the_success_rate():
    env = run_utils.make_env("cooperative-bar", seed=0)
    zero = lambda obs: (np.zeros(env.action_space.shape, np.float32), None)  # noqa: E731
    first, success = run_utils.evaluate(zero, env, 3, seed=1)
    assert run_utils.evaluate(zero, env, 3, seed=1) == (first, success)
    assert run_utils.evaluate(zero, env, 3, seed=2)[0] != first  # other episode seeds, other starts
    assert success == 0.0 and first < 0  # the zero action holds the bar away from the goal
    pendulum = run_utils.make_env("Pendulum-v1", seed=0)
    assert run_utils.evaluate(lambda obs: (np.zeros(1, np.float32), None), pendulum, 1, seed=1)[1] is None


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(total_timesteps=0), "--total-timesteps must be positive, got 0"),
        (dict(batch_size=-1), "--batch-size must be positive, got -1"),
        (dict(gradient_steps=0), "--gradient-steps must be positive, got 0"),
        (dict(num_envs=3), "--total-timesteps=200 must be a multiple of --num-envs=3"),
        (dict(eval_frequency=-5), "--eval-frequency must be >= 0"),
        (dict(max_episode_steps=0), "--max-episode-steps must be positive, got 0"),
        (dict(tau=0.0), "need 0 <= --gamma <= 1 and 0 < --tau <= 1"),
        (dict(save_buffer=True), "--save-buffer saves the buffer into checkpoints: it needs --save-model"),
        (dict(learning_rate=0.0), "--learning-rate must be positive, got 0.0"),
    ],
)
def test_each_bad_shared_flag_gets_one_error_naming_it(change, message):
    run_utils.check_run_args(Flags())  # the defaults pass
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        run_utils.check_run_args(Flags(**change), positive=("learning_rate",))


def fake_checkpoint(**fields):
    return {"args": {"seed": 1, "gamma": 0.99}, "global_step": 100, **fields}


def test_resume_refuses_a_policy_export_changed_flags_and_a_budget_already_reached():
    with pytest.raises(ValueError, match="policy-only export"):
        run_utils.resume_checkpoint(Flags(resume="x.pt"), lambda path, env: fake_checkpoint(policy_only=True))
    with pytest.raises(ValueError, match=r"flags differ .*'gamma': \(0.99, 0.9\)"):
        run_utils.resume_checkpoint(Flags(resume="x.pt", gamma=0.9), lambda path, env: fake_checkpoint())
    with pytest.raises(ValueError, match="--total-timesteps=100 must exceed the checkpoint's step 100"):
        run_utils.resume_checkpoint(Flags(resume="x.pt", total_timesteps=100), lambda path, env: fake_checkpoint())
    assert run_utils.resume_checkpoint(Flags(), lambda path, env: pytest.fail("read without --resume")) is None
    # a flag that may change (the budget) and a flag the script no longer has (evaluation-only, removed) pass
    old = fake_checkpoint()
    old["args"].update(total_timesteps=150, save_latents=True)
    assert run_utils.resume_checkpoint(Flags(resume="x.pt"), lambda path, env: old) is old


def test_resume_reads_a_flag_added_later_as_the_value_old_runs_had():
    old = fake_checkpoint()
    flags = Flags(resume="x.pt")
    flags.regularizer = "prior"  # a flag added after the checkpoint was written; those runs ran as "entropy"
    with pytest.raises(ValueError, match=r"'regularizer': \('entropy', 'prior'\)"):
        run_utils.resume_checkpoint(flags, lambda path, env: old, added_flags=(("regularizer", "entropy"),))
    flags.regularizer = "entropy"
    assert run_utils.resume_checkpoint(flags, lambda path, env: old, added_flags=(("regularizer", "entropy"),))


def test_a_checkpoint_with_weights_that_are_not_finite_is_not_written(tmp_path):
    path = str(tmp_path / "checkpoints" / "step_1.pt")
    net = torch.nn.Linear(2, 2)
    run_utils.save_checkpoint(path, {"qf1": net.state_dict(), "global_step": 1})
    with torch.no_grad():
        net.weight[0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match=r"step_2.pt not saved: qf1.weight holds values that are not finite"):
        run_utils.save_checkpoint(str(tmp_path / "checkpoints" / "step_2.pt"), {"qf1": net.state_dict()})
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["step_1.pt"]  # no partial or temporary file


def test_the_writer_stops_the_run_at_a_loss_that_is_not_finite_and_keeps_what_it_logged(tmp_path):
    writer = run_utils.FiniteSummaryWriter(str(tmp_path))
    writer.add_scalar("charts/episodic_return", float("nan"), 1)  # a return may be anything
    writer.add_scalar("losses/qf1_loss", 0.5, 1)
    with pytest.raises(FloatingPointError, match=r"^step 2: losses/qf1_loss is inf"):
        writer.add_scalar("losses/qf1_loss", float("inf"), 2)
    writer.close()
    from results_io import read_scalars

    assert [event.value for event in read_scalars(str(tmp_path))["losses/qf1_loss"]] == [0.5]


def test_a_run_is_incomplete_until_it_finishes_and_saves_at_episode_ends_after_each_interval(tmp_path):
    flags = Flags(runs_dir=str(tmp_path), save_model=True, save_interval=100, total_timesteps=300)
    run = run_utils.Run(flags, "toy", 2, "cooperative-bar__test__1__0")
    assert os.path.exists(os.path.join(run.dir, "INCOMPLETE"))
    rb, net = run_utils.ReplayBuffer(10, 1, 1, "cpu"), torch.nn.Linear(1, 1)
    vec_env = gym.vector.SyncVectorEnv([lambda: run_utils.make_env("cooperative-bar", 0)])
    ended, running = np.array([True]), np.array([False])
    for step, dones in [(50, ended), (100, running), (120, ended), (150, ended), (200, ended), (300, running)]:
        parts = {"qf1": net, "log_alpha": torch.zeros(1), "a_optimizer": None}
        run.save(step, [step // 50], dones, parts, rb, vec_env, noise=torch.Generator().manual_seed(step))
    # 100 is mid-episode, so the first episode end after it (120); then 200; and the last step, whatever it is
    assert sorted(os.listdir(os.path.join(run.dir, "checkpoints"))) == ["step_120.pt", "step_200.pt", "step_300.pt"]
    last = torch.load(os.path.join(run.dir, "checkpoints", "step_300.pt"), weights_only=True)
    assert last["algorithm"] == "toy" and last["format"] == 2 and last["episode_boundary"] is False
    assert last["a_optimizer"] is None and last["buffer"] is None and torch.equal(last["log_alpha"], torch.zeros(1))
    assert torch.equal(last["rng"]["noise"], torch.Generator().manual_seed(300).get_state())  # read when written
    assert last["rng"]["action_space"] == vec_env.action_space.np_random.bit_generator.state
    vec_env.close()
    run.finish()
    assert not os.path.exists(os.path.join(run.dir, "INCOMPLETE"))


def test_restore_loads_every_part_in_place_and_warns_without_a_buffer():
    net, log_alpha = torch.nn.Linear(1, 1), torch.zeros(1, requires_grad=True)
    saved = {"qf1": torch.nn.Linear(1, 1).state_dict(), "log_alpha": torch.ones(1)}
    checkpoint = {**saved, "buffer": None, "episode_boundary": True, "global_step": 7, "episodes": [2], "run_name": "r"}
    with pytest.warns(UserWarning, match="holds no replay buffer"):
        step, episodes, name = run_utils.restore(
            checkpoint, {"qf1": net, "log_alpha": log_alpha, "a_optimizer": None}, None, Flags(resume="x.pt")
        )
    assert (step, episodes, name) == (7, [2], "r")
    assert torch.equal(net.weight, saved["qf1"]["weight"]) and log_alpha.item() == 1.0
    fresh = run_utils.restore(None, {}, None, Flags(num_envs=2))
    assert fresh[:2] == (0, [0, 0]) and fresh[2].startswith("cooperative-bar__test__1__")


def test_the_rng_state_round_trip_restores_every_stream_and_named_generators():
    vec_env = gym.vector.SyncVectorEnv([lambda: run_utils.make_env("cooperative-bar", 0)])
    vec_env.action_space.seed(3)
    generator = torch.Generator().manual_seed(5)
    state = run_utils.get_rng_state(vec_env, shared_noise=generator)
    draws = lambda: (
        np.random.rand(),
        torch.rand(1).item(),
        torch.rand(1, generator=generator).item(),
        vec_env.action_space.sample().tolist(),
    )  # noqa: E731,E501
    first = draws()
    run_utils.set_rng_state(state, vec_env, shared_noise=generator)
    assert draws() == first
    vec_env.close()
