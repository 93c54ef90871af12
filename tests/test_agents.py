"""The exported agents in results/ (evaluate.py --export): each plays the return its run logged at its step.

The exact check (same numbers) is tests/test_evaluate.py's, on agents exported in the test; here the agents are
committed files evaluated on whatever CPU runs the suite, whose float32 rounding may differ from the training
machine's: so the return is compared within 3% and the success rate within one episode. The default suite plays the
SHARED_Q's agent (it holds the pot in all of its episodes, so rounding cannot move its return far); the others run
under `pytest -m slow`.
"""

import csv
import glob
import os

import numpy as np
import pytest

import evaluate

RESULTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results")
AGENTS = sorted(glob.glob(os.path.join(RESULTS, "*", "agents", "*.pt")))
DEFAULT_SUITE = "sac_sharedq_seed1_step200000.pt"  # the one the default suite plays


def logged(agent_path, checkpoint):
    """(return, success) the run logged at the agent's step, read from its CSV beside the agents folder."""
    task_dir = os.path.dirname(os.path.dirname(agent_path))
    path = os.path.join(task_dir, f"{checkpoint['args']['exp_name']}_seed{checkpoint['args']['seed']}.csv")
    with open(path, newline="") as f:
        [row] = [r for r in csv.DictReader(f) if int(r["step"]) == checkpoint["global_step"]]
    return float(row["episodic_return"]), float(row["success_rate"])


def test_there_are_exported_agents():
    assert DEFAULT_SUITE in map(os.path.basename, AGENTS), f"no {DEFAULT_SUITE} under {RESULTS}/*/agents"


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, marks=() if os.path.basename(p) == DEFAULT_SUITE else pytest.mark.slow) for p in AGENTS],
    ids=os.path.basename,
)
def test_an_exported_agent_plays_the_return_its_run_logged(path):
    module, checkpoint = evaluate.load(path)
    assert checkpoint["policy_only"] and "buffer" not in checkpoint and os.path.getsize(path) < 4 * 2**20
    episodes = checkpoint["args"]["eval_episodes"]
    env = evaluate.make_env(checkpoint["env_id"])
    traces = evaluate.play(module, checkpoint, env, evaluate.Args(episodes=episodes))
    env.close()
    want_return, want_success = logged(path, checkpoint)
    assert np.mean([t["return"] for t in traces]) == pytest.approx(want_return, rel=0.03)
    assert abs(np.mean([t["success"] for t in traces]) - want_success) <= 1 / episodes + 1e-9
