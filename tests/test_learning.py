"""Every algorithm learns the cooperative toy task (envs.CooperativeBar) within 4,000 steps.

The toy is pure numpy: two agents move the ends of a bar, and the team is paid for the bar's
centre at a goal and its length kept (README, Tasks). Over 200 episodes uniform random actions
earn -33.7 (std 12.8 per episode) and zero actions -27.8; a scripted controller -1.1. The check:
the mean action's return over 20 evaluation episodes after 4,000 steps (500 of them random or,
for LASER and CLAS, the warm-up) is above -24, about 3 standard errors of a 20-episode mean above
the zero action. Measured, seeds 1 and 2: SINGLE -14.8 and -14.5, SHARED_Q -13.2 and -17.0,
FULL_DEC -9.6 and -11.1, LASER -14.2 and -14.6, CLAS -15.9 and -17.1 (LASER and CLAS at their
defaults: the latent policies regularized towards the prior, the decoders trained by the ELBO
alone). With the paper's entropy bonus in latent space CLAS ended at -56.0 and -71.2 and LASER
at -55.2 and -22.8, below random or barely above it (README, CLAS design notes).
"""

import importlib

import pytest

from helpers import scalars, toy_args

THRESHOLD = -24.0
SCRIPTS = ("sac_single", "sac_sharedq", "sac_fulldec", "laser_sac", "clas_sac")


def toy_run(script, tmp_path, seed=1, **overrides):
    module = importlib.import_module(script)
    args = toy_args(
        module,
        tmp_path,
        start=500,  # random steps or, for LASER and CLAS, the warm-up
        hidden=64,
        seed=seed,
        total_timesteps=4000,
        batch_size=64,
        buffer_size=10_000,
        eval_frequency=4000,
        eval_episodes=20,
        **overrides,
    )
    return scalars(module.main(args))["eval/episodic_return"][-1][1]


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_algorithm_beats_the_random_policy_on_the_toy_task(tmp_path, script):
    assert toy_run(script, tmp_path) > THRESHOLD
