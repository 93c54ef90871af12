"""The update schedule (--train-frequency F, --gradient-steps G) in all five scripts.

- F = G = 1 (one update per step, the defaults until the scripts took robosuite's SAC benchmark schedule; the
  flags given), gives the numbers the scripts gave before the flags existed: every logged
  scalar and every weight of a short run match values recorded from that code (tests/data/, written
  by `python tests/test_schedule.py` in a checkout of commit 698d38e, the last one without the flags).
  That run is dual-arm-lift, whose reward is 0 under its first 120 steps' actions; beside it a toy-task run
  (cooperative-bar, rewards never 0, every schedule flag given) matches values recorded from commit 75a8561,
  the last one before the run plumbing moved to run_utils.py (`python tests/test_schedule.py --toy`).
- Exact counts of environment steps and of critic, actor, temperature, target and latent-model
  updates for (F, G, N) = (7, 3, 1) and (3, 2, 2), against counts worked out by hand below.
- A run resumed from a checkpoint taken between two scheduled updates, after SAC has begun, matches the
  uninterrupted run.
"""

import importlib
import json
import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from helpers import scalars  # noqa: E402
from speed import BENCHMARK_SCHEDULE, PER_STEP  # noqa: E402

SCRIPTS = ("sac_single", "sac_fulldec", "sac_sharedq", "laser_sac", "clas_sac")
LATENT = ("laser_sac", "clas_sac")  # warm-up with --warmup-steps; the others start with --learning-starts
REFERENCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "default_schedule_reference.json")
TOY_REFERENCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "toy_schedule_reference.json")
# modules whose weights the reference records (a sum and a sum of squares per tensor)
MODULES = ("actor", "policy", "qf1", "qf2", "qf1_target", "qf2_target", "model")


def tiny_args(script, tmp_path, **overrides):
    """120 steps of dual-arm-lift in 30-step episodes, small networks; learning (or SAC) from step 62.
    An odd start, a policy delay of 2 and target updates every 3 updates, so update numbers matter."""
    module = importlib.import_module(script)
    fields = dict(
        env="dual-arm-lift",
        seed=1,
        total_timesteps=120,
        batch_size=16,
        hidden_dim=32,
        buffer_size=10_000,
        max_episode_steps=30,
        eval_frequency=60,
        eval_episodes=1,
        train_frequency=1,
        gradient_steps=1,
        policy_frequency=2,
        target_network_frequency=3,
        policy_lr=3e-4,
        q_lr=3e-4,
        runs_dir=str(tmp_path / "runs"),
    )
    fields.update(dict(warmup_steps=61, model_hidden_dim=32) if script in LATENT else dict(learning_starts=61))
    fields.update(overrides)
    return module, module.Args(**fields)


def final_checkpoint(run_dir, step=120):
    path = os.path.join(run_dir, "checkpoints", f"step_{step}.pt")
    return torch.load(path, weights_only=True)


def weight_summary(checkpoint):
    """{module.tensor: [sum, sum of squares]} in float64, for the modules the script has."""
    return {
        f"{name}.{key}": [tensor.double().sum().item(), tensor.double().pow(2).sum().item()]
        for name in MODULES
        if name in checkpoint
        for key, tensor in checkpoint[name].items()
    }


def record_run(script, tmp_path):
    module = importlib.import_module(script)
    # the recording predates --latent-regularizer and --actor-trains-decoders (LASER, CLAS): its runs had the
    # paper's entropy bonus and decoders trained by the actor loss too; and CLAS's v_i as large as u_i (7 joints)
    paper = (
        {"latent_regularizer": "entropy", "actor_trains_decoders": True}
        if "latent_regularizer" in module.Args.__dataclass_fields__
        else {}
    )
    if "latent_agent_dim" in module.Args.__dataclass_fields__:
        paper["latent_agent_dim"] = 7
    module, args = tiny_args(script, tmp_path, save_model=True, **paper)
    torch.set_num_threads(1)
    run_dir = module.main(args)
    return {"scalars": scalars(run_dir), "weights": weight_summary(final_checkpoint(run_dir))}


def toy_args(script, tmp_path):
    """300 steps of the toy task (six 50-step episodes), small networks, learning (or SAC) from step 102, every
    schedule flag given, so that later defaults do not change the run."""
    module = importlib.import_module(script)
    fields = dict(
        env="cooperative-bar",
        seed=1,
        total_timesteps=300,
        batch_size=32,
        hidden_dim=16,
        buffer_size=1000,
        eval_frequency=100,
        eval_episodes=2,
        train_frequency=1,
        gradient_steps=1,
        policy_frequency=2,
        target_network_frequency=3,
        policy_lr=3e-4,
        q_lr=3e-4,
        save_model=True,
        runs_dir=str(tmp_path / "runs"),
    )
    if script in LATENT:
        fields.update(warmup_steps=101, model_hidden_dim=16, latent_regularizer="prior", actor_trains_decoders=False)
    else:
        fields.update(learning_starts=101)
    return module, module.Args(**fields)


def record_toy_run(script, tmp_path):
    module, args = toy_args(script, tmp_path)
    torch.set_num_threads(1)
    run_dir = module.main(args)
    logged = {tag: events for tag, events in scalars(run_dir).items() if not tag.startswith("diagnostics/")}
    return {"scalars": logged, "weights": weight_summary(final_checkpoint(run_dir, 300))}


def assert_matches(now, reference):
    """Every recorded key, and nothing else but the diagnostics logged since (which draw from their own stream)."""
    assert {tag for tag in now["scalars"] if not tag.startswith("diagnostics/")} == set(reference["scalars"])
    # float32 kernels round differently on another CPU: on an AMD EPYC the recording (made on another machine)
    # was matched to 5e-5 relative in a logged loss and 3.2e-7 in a weight sum; starting the updates one step later
    # puts 29 of sac_single's 34 tensors and all 90 of clas_sac's outside these tolerances (measured there)
    for tag, events in reference["scalars"].items():
        assert [s for s, _ in now["scalars"][tag]] == [s for s, _ in events], tag
        assert [v for _, v in now["scalars"][tag]] == pytest.approx([v for _, v in events], rel=1e-4, abs=1e-6), tag
    assert now["weights"].keys() == reference["weights"].keys()
    for key, values in reference["weights"].items():
        assert now["weights"][key] == pytest.approx(values, rel=1e-4, abs=1e-5), key


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_script_defaults_to_the_schedule_every_result_ran_at(script):
    # robosuite's SAC benchmark: `python clas_sac.py --env four-arm-lift` runs what the tables report (README)
    args = importlib.import_module(script).Args()
    assert {key: getattr(args, key) for key in BENCHMARK_SCHEDULE} == BENCHMARK_SCHEDULE
    assert (args.eval_frequency, args.eval_episodes) == (5000, 5)
    start = {"clas_sac": ("warmup_steps", 5_000), "laser_sac": ("warmup_steps", 100_000)}
    key, value = start.get(script, ("learning_starts", 3300))
    assert getattr(args, key) == value
    assert BENCHMARK_SCHEDULE.keys() == PER_STEP.keys()  # SAC's own schedule is the same flags set otherwise


@pytest.mark.parametrize("script", SCRIPTS)
def test_per_step_schedule_gives_the_numbers_recorded_before_the_flags(tmp_path, script):
    with open(REFERENCE) as f:
        reference = json.load(f)[script]
    assert_matches(record_run(script, tmp_path), reference)
    # the comparison can fail: another seed's run differs from the recording
    other = tiny_args(script, tmp_path / "other", seed=2, save_model=True)
    other_weights = weight_summary(final_checkpoint(other[0].main(other[1])))
    assert any(other_weights[k] != pytest.approx(v, rel=1e-4, abs=1e-5) for k, v in reference["weights"].items())


@pytest.mark.parametrize("script", SCRIPTS)
def test_toy_task_run_gives_the_numbers_recorded_before_the_plumbing_moved(tmp_path, script):
    with open(TOY_REFERENCE) as f:
        reference = json.load(f)[script]
    assert all(v != 0 for _, v in reference["scalars"]["charts/episodic_return"])  # rewards the script must add up
    assert_matches(record_toy_run(script, tmp_path), reference)


def optimizer_steps(state):
    """Adam's step count (the same for every parameter of one optimizer)."""
    counts = {int(s["step"].item()) for s in state["state"].values()}
    assert len(counts) == 1
    return counts.pop()


class CountTargetUpdates:
    """Counts Polyak updates: every script moves its target critics with `Tensor.lerp_`, one call per tensor."""

    def __init__(self, monkeypatch):
        self.calls = 0
        original = torch.Tensor.lerp_

        def lerp_(tensor, *a, **k):
            self.calls += 1
            return original(tensor, *a, **k)

        monkeypatch.setattr(torch.Tensor, "lerp_", lerp_)

    def updates(self, checkpoint):
        tensors = len(checkpoint["qf1_target"]) + len(checkpoint["qf2_target"])
        assert self.calls % tensors == 0
        return self.calls // tensors


# Worked out by hand. SAC updates follow steps s in (61, 120] with s % F == 0; G updates each, numbered
# (s / F - 1) G + 1 ... (s / F) G. The actor and temperature update on even numbers, twice (policy delay 2);
# the targets on multiples of 3. The latent model updates after every s % F == 0 once the buffer holds a
# batch (s >= 16), warm-up included.
# F = 7, G = 3, N = 1: s = 63, 70, ..., 119 (9 steps) -> updates 25..51 (27); even: 26..50 (13) -> 26 actor
#   steps; multiples of 3: 27..51 (9). Model: s = 21, 28, ..., 119 (15 steps) -> 45.
# F = 3, G = 2, N = 2: s = 63, 66, ..., 120 (20 steps) -> updates 41..80 (40); even: 42..80 (20) -> 40 actor
#   steps; multiples of 3: 42..78 (13). Model: s = 18, 21, ..., 120 (35 steps) -> 70.
EXPECTED = {
    (7, 3, 1): {"critic": 27, "actor": 26, "target": 9, "model": 45},
    (3, 2, 2): {"critic": 40, "actor": 40, "target": 13, "model": 70},
}


@pytest.mark.parametrize("schedule", list(EXPECTED))
@pytest.mark.parametrize("script", SCRIPTS)
def test_updates_are_counted_exactly(tmp_path, monkeypatch, script, schedule):
    train_frequency, gradient_steps, num_envs = schedule
    module, args = tiny_args(
        script,
        tmp_path,
        train_frequency=train_frequency,
        gradient_steps=gradient_steps,
        num_envs=num_envs,
        eval_frequency=0,
        save_model=True,
        save_buffer=True,
    )
    targets = CountTargetUpdates(monkeypatch)
    checkpoint = final_checkpoint(module.main(args))
    expected = EXPECTED[schedule]
    assert checkpoint["global_step"] == 120 and len(checkpoint["buffer"]["rewards"]) == 120  # environment steps
    assert optimizer_steps(checkpoint["q_optimizer"]) == expected["critic"]
    assert optimizer_steps(checkpoint["actor_optimizer"]) == expected["actor"]
    assert optimizer_steps(checkpoint["a_optimizer"]) == expected["actor"]  # temperature: one step per actor step
    assert targets.updates(checkpoint) == expected["target"]
    if script in LATENT:
        assert optimizer_steps(checkpoint["model_optimizer"]) == expected["model"]


@pytest.mark.parametrize("script", SCRIPTS)
def test_resume_between_scheduled_updates_matches_the_uninterrupted_run(tmp_path, script):
    # F = 7: the checkpoint at step 90 (an episode end, after SAC has begun, so every optimizer has state)
    # falls between the updates after steps 84 and 91
    schedule = dict(train_frequency=7, gradient_steps=3, save_model=True, save_buffer=True, save_interval=90)
    module, args = tiny_args(script, tmp_path / "whole", **schedule)
    whole = module.main(args)
    _, first = tiny_args(script, tmp_path / "parts", total_timesteps=90, **schedule)
    first_dir = module.main(first)
    _, rest = tiny_args(script, tmp_path / "parts", resume=os.path.join(first_dir, "checkpoints", "step_90.pt"), **schedule)
    resumed = module.main(rest)
    assert scalars(resumed) == scalars(whole)
    assert weight_summary(final_checkpoint(resumed)) == weight_summary(final_checkpoint(whole))


if __name__ == "__main__":
    # Record a reference from the code this checkout holds: python tests/test_schedule.py [--toy] [OUT.json]
    import tempfile
    from pathlib import Path

    toy = "--toy" in sys.argv
    paths = [a for a in sys.argv[1:] if a != "--toy"]
    out = paths[0] if paths else (TOY_REFERENCE if toy else REFERENCE)
    record = record_toy_run if toy else record_run
    with tempfile.TemporaryDirectory() as tmp:
        recorded = {script: record(script, Path(tmp) / script) for script in SCRIPTS}
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(recorded, f, indent=1)
    print(f"wrote {out}")
