"""Tests of diagnose.py: the projection on images worked out by hand, and a CLAS agent diagnosed against itself."""

import pytest
import torch

import diagnose

CLAS = "results/four-arm-lift/agents/clas_sac_warmup5k_seed1_step200000.pt"
SINGLE = "results/four-arm-lift/agents/sac_single_seed2_step180000.pt"


def test_projection_finds_the_latent_of_an_action_in_the_image_and_the_least_squares_point_otherwise():
    target = torch.tensor([[0.2, 0.6]])
    obs = torch.zeros(1, 3)
    z0 = torch.zeros(1, 2)
    # the image is the whole square: D(o, v) = v, so v = u* and the error vanishes
    z, error = diagnose.project(lambda o, v: v, obs, target, z0, iterations=50)
    assert error.item() < 1e-10 and torch.allclose(torch.tanh(z), target, atol=1e-5)
    # the image is the diagonal: D(o, v) = (v_1, v_1); nearest point (0.4, 0.4), error 0.2^2 + 0.2^2 = 0.08
    z, error = diagnose.project(lambda o, v: v[:, :1].expand(-1, 2), obs, target, z0, iterations=50)
    assert error.item() == pytest.approx(0.08, abs=1e-6) and torch.tanh(z[0, 0]).item() == pytest.approx(0.4, abs=1e-4)
    # rows are separate problems: two targets at once give each its own answer
    targets = torch.tensor([[0.2, 0.6], [-0.5, 0.1]])
    z, error = diagnose.project(lambda o, v: v, obs.expand(2, -1), targets, torch.zeros(2, 2), iterations=50)
    assert torch.allclose(torch.tanh(z), targets, atol=1e-5)


def test_a_clas_agent_diagnosed_against_itself_projects_onto_its_own_actions(tmp_path):
    args = diagnose.Args(
        CLAS, CLAS, episodes=1, fit_episodes=1, max_episode_steps=15, fit_epochs=5, out=str(tmp_path), starts=8
    )
    rows = {row["row"]: row for row in diagnose.main(args)}
    assert list(rows) == ["reference", "projection", "fit_decoders", "clone"]
    assert rows["reference"]["action_error"] == 0.0
    # its own mean actions lie on its decoders' image: the projection finds them, and replays the same episode
    assert rows["projection"]["action_error"] < 1e-5
    assert rows["projection"]["level_fraction"] == rows["reference"]["level_fraction"]
    assert rows["projection"]["return"] == pytest.approx(rows["reference"]["return"], abs=1e-3)
    assert (tmp_path / "diagnosis.csv").exists() and "| projection |" in (tmp_path / "diagnosis.md").read_text()


def test_the_diagnosis_repeats_whatever_state_the_global_generator_is_in(tmp_path):
    # torch seeds its global generator afresh in each process: the fits must not draw their first weights from it
    args = diagnose.Args(CLAS, SINGLE, episodes=1, fit_episodes=1, max_episode_steps=15, fit_epochs=3, out=str(tmp_path))
    first = diagnose.main(args)
    torch.manual_seed(12345)
    assert diagnose.main(args) == first


def test_the_first_checkpoint_must_be_clas():
    with pytest.raises(ValueError, match="is a sac_single checkpoint: the first argument must be a clas_sac one"):
        diagnose.main(diagnose.Args(SINGLE, CLAS, max_episode_steps=5))
