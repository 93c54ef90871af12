"""A run whose losses stop being finite ends with one clear error, and keeps only good checkpoints (issue 13).

The toy task (envs.CooperativeBar) is made to pay NaN from its 151st step on: the critics' targets, then
their weights, stop being finite. The run must stop at the first logged loss that is not finite (or at a
checkpoint it refuses to write), naming the step and the quantity, with its run directory still marked
INCOMPLETE and every checkpoint it wrote finite, so that benchmark.py reports it FAILED and it can be
resumed from before the divergence.
"""

import glob
import importlib
import os

import numpy as np
import pytest
import torch

import envs
from helpers import toy_args

SCRIPTS = ("sac_single", "sac_sharedq", "sac_fulldec", "laser_sac", "clas_sac")
NAN_FROM = 151  # the first environment step that pays NaN


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_run_that_diverges_stops_naming_the_step_and_keeps_its_good_checkpoints(tmp_path, monkeypatch, script):
    original, calls = envs.CooperativeBar.step, [0]

    def step(self, action):
        obs, reward, terminated, truncated, info = original(self, action)
        calls[0] += 1
        return obs, (np.nan if calls[0] >= NAN_FROM else reward), terminated, truncated, info

    monkeypatch.setattr(envs.CooperativeBar, "step", step)
    module = importlib.import_module(script)
    args = toy_args(module, tmp_path, total_timesteps=400, save_model=True, save_interval=100)
    with pytest.raises(
        FloatingPointError,
        match=r"^(step \d+: (losses|diagnostics)/\S+ is nan|\S+ not saved: \S+ holds values that are not finite)",
    ):
        module.main(args)
    (run_dir,) = glob.glob(os.path.join(tmp_path, "*"))
    assert os.path.exists(os.path.join(run_dir, "INCOMPLETE"))
    saved = sorted(glob.glob(os.path.join(run_dir, "checkpoints", "*.pt")))
    assert saved, "the checkpoint from before the divergence is kept"
    for path in saved:
        checkpoint = torch.load(path, weights_only=True)
        assert checkpoint["global_step"] < 400
        for name in ("qf1", "qf2"):
            assert all(torch.isfinite(value).all() for value in checkpoint[name].values()), path
