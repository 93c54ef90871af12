"""evaluate.py on checkpoints of tiny training runs: sweep, masking, latent analysis, coordination, video, and the
training evaluation's logged returns reproduced."""

import csv
import importlib
import os

import cv2
import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch

import clas_sac
import evaluate
import sac_single
from helpers import scalars, toy_args

TASK = "dual-arm-lift"


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    runs = str(tmp_path_factory.mktemp("runs"))
    common = dict(
        env=TASK,
        total_timesteps=60,
        batch_size=16,
        hidden_dim=32,
        max_episode_steps=20,
        eval_frequency=60,
        eval_episodes=2,
        save_model=True,
        runs_dir=runs,
    )  # one evaluation, at the end
    single = sac_single.main(sac_single.Args(learning_starts=30, **common))
    clas = clas_sac.main(clas_sac.Args(warmup_steps=30, model_hidden_dim=32, **common))
    return [os.path.join(run, "checkpoints", "step_60.pt") for run in (single, clas)]


def run(tmp_path, checkpoints, **flags):
    flags = {"episodes": 2, "max_episode_steps": 25, "out": str(tmp_path / "out"), **flags}
    return evaluate.main(evaluate.Args(checkpoints=tuple(checkpoints), **flags))


def test_sweep_writes_one_row_per_range_and_checkpoint(tmp_path, checkpoints):
    rows = run(tmp_path, checkpoints, sweep=True, force_ranges=("none", "300,350"))["sweep"]
    assert [(r["checkpoint"], r["force_range"]) for r in rows] == [
        ("sac_single", "none"),
        ("clas_sac", "none"),
        ("sac_single", "[300, 350]"),
        ("clas_sac", "[300, 350]"),
    ]
    with open(tmp_path / "out" / "sweep.csv") as f:
        written = list(csv.DictReader(f))
    assert len(written) == 4 and all(0.0 <= float(r["success_rate"]) <= 1.0 for r in written)
    table = (tmp_path / "out" / "sweep.md").read_text()
    assert "| force range (N) | sac_single | clas_sac |" in table and "| [300, 350] |" in table
    assert not list((tmp_path / "out").glob("*.tmp"))  # written atomically
    figure = plt.imread(tmp_path / "out" / "sweep.png")
    assert figure.shape[1] > 2 * figure.shape[0]  # two panels side by side


def test_sweep_tables_of_separate_sweeps_give_the_combined_sweeps_files(tmp_path, checkpoints):
    ranges = ("none", "300,350")
    for k, checkpoint in enumerate(checkpoints):
        run(tmp_path, [checkpoint], sweep=True, force_ranges=ranges, out=str(tmp_path / f"alone{k}"))
    run(tmp_path, checkpoints, sweep=True, force_ranges=ranges, out=str(tmp_path / "together"))
    tables = [str(tmp_path / f"alone{k}" / "sweep.csv") for k in range(2)]
    evaluate.main(evaluate.Args(sweep_tables=tuple(tables), episodes=2, out=str(tmp_path / "merged")))
    for name in ("sweep.csv", "sweep.md"):  # byte for byte: no episode of one checkpoint depends on another
        assert (tmp_path / "merged" / name).read_text() == (tmp_path / "together" / name).read_text()
    assert (tmp_path / "merged" / "sweep.png").exists()
    with pytest.raises(ValueError, match=r"'sac_single' of .*alone0/sweep.csv' is in an earlier sweep table too"):
        evaluate.main(evaluate.Args(sweep_tables=(tables[0], tables[0]), out=str(tmp_path / "twice")))
    run(tmp_path, checkpoints[1:], sweep=True, force_ranges=("none",), out=str(tmp_path / "fewer"))
    with pytest.raises(ValueError, match=r"has force ranges \['none'\], .* has \['none', '\[300, 350\]'\]"):
        evaluate.main(evaluate.Args(sweep_tables=(tables[0], str(tmp_path / "fewer" / "sweep.csv"))))
    with pytest.raises(ValueError, match="is not a sweep.csv of evaluate.py --sweep"):
        evaluate.main(evaluate.Args(sweep_tables=(str(tmp_path / "alone0" / "sweep.md"),)))
    with pytest.raises(ValueError, match="reads earlier sweeps only"):
        evaluate.main(evaluate.Args(checkpoints=tuple(checkpoints), sweep=True, sweep_tables=tuple(tables)))


def test_default_sweep_is_the_papers_eight_ranges():
    assert [evaluate.range_label(r) for r in evaluate.parse_ranges(())] == [
        "none",
        "[0, 50]",
        "[50, 100]",
        "[100, 150]",
        "[150, 200]",
        "[200, 250]",
        "[250, 300]",
        "[300, 350]",
    ]


def test_masking_ablation_runs_both_settings(tmp_path, checkpoints):
    rows = run(tmp_path, checkpoints[1:], mask=True)["mask"]
    assert [r["shared_latent"] for r in rows] == ["as learned", "zeroed"]
    assert all(np.isfinite(r["mean_return"]) for r in rows)


def test_evaluation_runs_torch_on_the_threads_it_is_given(tmp_path, checkpoints):
    # torch's own default (a thread per core) made each policy step ~100x slower beside training runs
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        run(tmp_path, checkpoints[1:], mask=True, episodes=1, max_episode_steps=2)
        assert torch.get_num_threads() == 1
        run(tmp_path, checkpoints[1:], mask=True, episodes=1, max_episode_steps=2, torch_threads=2)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_latent_correlation_matches_an_independent_computation(tmp_path, checkpoints):
    rows = run(tmp_path, checkpoints[1:], latents=True, max_lag=5)["latents"]
    trace = np.load(tmp_path / "out" / "latents.npz")
    latent, height = trace["latent"], trace["pot_height"]
    assert latent.shape == (25, 3 + 3 + 6) and len(rows) == 6
    assert (tmp_path / "out" / "latents.png").stat().st_size > 0

    def corr(x, y, lag):  # corr(x[t], y[t + lag]) by the textbook formula
        a, b = (x[: len(x) - lag], y[lag:]) if lag >= 0 else (x[-lag:], y[: len(y) + lag])
        a, b = a - a.mean(), b - b.mean()
        return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))

    for row in rows:
        x = latent[:, row["latent_index"]].astype(np.float64)
        for suffix, (a, b) in (("", (x, height)), ("_of_changes", (np.diff(x), np.diff(height)))):
            lag, value = row["best_lag" + suffix], row["correlation" + suffix]
            assert value == pytest.approx(corr(a, b, lag), abs=1e-9)
            assert abs(value) >= max(abs(corr(a, b, k)) for k in range(-5, 6)) - 1e-12


def test_changes_separate_a_driven_signal_from_two_independent_smooth_ones():
    # two independent random walks correlate in level (spurious regression); their steps do not. A height that
    # follows the latent's steps 3 control steps later correlates in its steps, at that lag.
    rng = np.random.default_rng(0)
    v, other = np.cumsum(rng.normal(size=(2, 200)), axis=1)
    driven = np.concatenate([np.zeros(3), v[:-3]]) + 0.1 * rng.normal(size=200)

    def best(x, y):
        lags, corrs = evaluate.lagged_correlation(x, y, 20)
        return lags[np.nanargmax(np.abs(corrs))], np.nanmax(np.abs(corrs))

    assert best(v, other)[1] > 0.5 and best(np.diff(v), np.diff(other))[1] < 0.3
    lag, r = best(np.diff(v), np.diff(driven))
    assert lag == 3 and r > 0.9


def test_coordination_plot_has_a_panel_per_joint_and_arm(tmp_path, checkpoints):
    panels = run(tmp_path, checkpoints[:1], coordination=True)["coordination_panels"]
    assert panels == [2 * 7]
    assert (tmp_path / "out" / "coordination.png").stat().st_size > 10_000


def test_video_has_a_frame_per_step(tmp_path, checkpoints):
    run(tmp_path, checkpoints[:1], video=True)
    video = cv2.VideoCapture(str(tmp_path / "out" / "episode.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 25
    video.release()


@pytest.mark.parametrize(
    "flags, message",
    [
        (dict(env="four-arm-lift", sweep=True), r"for env 'dual-arm-lift', expected 'four-arm-lift'"),
        (dict(mask=True), r"--mask and --latents are CLAS-only: .* is a sac_single checkpoint"),
        (dict(latents=True), r"CLAS-only"),
        (dict(), r"nothing to do"),
        (dict(sweep=True, force_ranges=("300-350",)), r"'300-350': expected LO,HI"),
        (dict(mask=True, torch_threads=0), r"--torch-threads > 0, got 2, 20, 0"),
    ],
)
def test_bad_requests_give_one_clear_error(tmp_path, checkpoints, flags, message):
    with pytest.raises(ValueError, match=message):
        run(tmp_path, checkpoints[:1], **flags)
    assert not (tmp_path / "out").exists()


def test_a_file_that_is_no_checkpoint_is_refused(tmp_path):
    path = tmp_path / "junk.pt"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        run(tmp_path, [str(path)], sweep=True)


def recorded_episodes(monkeypatch):
    """Every episode evaluate.py runs, in order, as run_episode returns it."""
    traces, original = [], evaluate.run_episode

    def run_episode(*args, **kwargs):
        traces.append(original(*args, **kwargs))
        return traces[-1]

    monkeypatch.setattr(evaluate, "run_episode", run_episode)
    return traces


def test_a_forced_sweep_row_plays_a_different_episode_from_the_unforced_one(tmp_path, checkpoints, monkeypatch):
    traces = recorded_episodes(monkeypatch)
    rows = run(tmp_path, checkpoints[:1], sweep=True, force_ranges=("none", "300,350"), episodes=1)["sweep"]
    assert [r["force_range"] for r in rows] == ["none", "[300, 350]"]
    unforced, forced = traces  # same checkpoint, same seed: only the force on the pot differs
    np.testing.assert_array_equal(unforced["obs"][0], forced["obs"][0])
    assert not np.allclose(unforced["final_obs"], forced["final_obs"], atol=1e-3)


def test_masking_zeroes_the_shared_latent_and_changes_the_actions(tmp_path, checkpoints, monkeypatch):
    traces = recorded_episodes(monkeypatch)
    run(tmp_path, checkpoints[1:], mask=True, episodes=1)
    learned, zeroed = traces
    shared = clas_sac.LatentLayout(evaluate.make_env(TASK).unwrapped.layout, "partial").shared_latent.numpy()
    assert np.all(np.array(zeroed["latent"])[:, shared] == 0) and np.any(np.array(learned["latent"])[:, shared] != 0)
    assert not np.allclose(learned["action"][0], zeroed["action"][0])


def test_coordination_data_pairs_each_command_with_the_simulators_joint_velocities(checkpoints, monkeypatch):
    module, checkpoint = evaluate.load(checkpoints[0])
    env = evaluate.make_env(TASK, max_episode_steps=15)
    task, recorded, original = env.unwrapped, [], env.unwrapped.step

    def step(action):  # the joint velocities MuJoCo holds after each step, read independently of the observation
        out = original(action)
        recorded.append([task.sim_env.sim.data.qvel[robot._ref_joint_vel_indexes].copy() for robot in task.sim_env.robots])
        return out

    monkeypatch.setattr(task, "step", step)
    trace = evaluate.run_episode(module.deterministic_policy(checkpoint, env), env, seed=3)
    arms = evaluate.coordination_data(trace, env)
    assert [i for i, _, _ in arms] == [0, 1] and len(recorded) == 15
    for i, commanded, achieved in arms:
        np.testing.assert_allclose(achieved, np.array([r[i] for r in recorded]), rtol=0, atol=1e-6)
        expected = [task.commanded_joint_velocities(a)[i] for a in trace["action"]]
        np.testing.assert_array_equal(commanded, np.array(expected))


@pytest.mark.parametrize("script", ["sac_single", "sac_sharedq", "sac_fulldec", "laser_sac", "clas_sac"])
def test_every_scripts_deterministic_policy_draws_no_noise(tmp_path, script):
    module = importlib.import_module(script)
    run_dir = module.main(toy_args(module, tmp_path, start=30, total_timesteps=60, batch_size=16, save_model=True))
    _, checkpoint = evaluate.load(os.path.join(run_dir, "checkpoints", "step_60.pt"))
    env = evaluate.make_env("cooperative-bar")
    obs, _ = env.reset(seed=0)
    policy = module.deterministic_policy(checkpoint, env)
    state = torch.get_rng_state()
    first, second = policy(obs)[0], policy(obs)[0]
    np.testing.assert_array_equal(first, second)  # the mean action: the same every call
    assert torch.equal(torch.get_rng_state(), state)  # and no draw from torch's random stream
    assert env.action_space.contains(np.asarray(first, dtype=np.float32))


@pytest.mark.parametrize("script", ["sac_single", "clas_sac"])
def test_evaluating_a_checkpoint_reproduces_the_return_its_run_logged_at_that_step(tmp_path, script):
    module = importlib.import_module(script)
    # an evaluation every 50 steps, a checkpoint at every episode end: both at the steps where an episode ends on one
    run_dir = module.main(toy_args(module, tmp_path, eval_frequency=50, eval_episodes=3, save_model=True, save_interval=1))
    logs, compared = scalars(run_dir), []
    success = dict(logs["eval/success_rate"])
    for step, logged in logs["eval/episodic_return"]:
        path = os.path.join(run_dir, "checkpoints", f"step_{step}.pt")
        if not os.path.exists(path):
            continue
        loaded, checkpoint = evaluate.load(path)
        traces = evaluate.play(loaded, checkpoint, evaluate.make_env("cooperative-bar"), evaluate.Args((), episodes=3))
        returns = [t["return"] for t in traces]
        assert len(set(returns)) > 1  # three different episodes
        assert np.mean(returns) == pytest.approx(logged, rel=1e-6, abs=1e-6), step  # TensorBoard stores a float32
        assert np.mean([t["success"] for t in traces]) == pytest.approx(success[step]), step
        compared.append(step)
    assert 300 in compared and min(compared) <= 100  # after and before the updates start (step 100)


def test_evaluating_a_project_tasks_checkpoint_reproduces_its_runs_last_logged_return(checkpoints):
    for path in checkpoints:  # dual-arm-lift: robosuite's seeded reset, as the training evaluation's env
        module, checkpoint = evaluate.load(path)
        [(step, logged)] = scalars(os.path.dirname(os.path.dirname(path)))["eval/episodic_return"]
        env = evaluate.make_env(TASK, max_episode_steps=20)  # the run's --max-episode-steps
        traces = evaluate.play(module, checkpoint, env, evaluate.Args((), episodes=2))
        assert step == 60 and np.mean([t["return"] for t in traces]) == pytest.approx(logged, rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("script", ["sac_single", "sac_sharedq", "sac_fulldec", "laser_sac", "clas_sac"])
def test_an_exported_agent_plays_its_runs_logged_return_and_holds_only_the_policy(tmp_path, script):
    module = importlib.import_module(script)
    run_dir = module.main(toy_args(module, tmp_path, eval_frequency=300, eval_episodes=3, save_model=True))
    [(step, logged)] = scalars(run_dir)["eval/episodic_return"]
    path = os.path.join(run_dir, "checkpoints", f"step_{step}.pt")
    [exported] = run(tmp_path, [path], export=str(tmp_path / "agents"))["export"]
    assert os.path.basename(exported) == f"{script}_seed1_step300.pt"
    agent = torch.load(exported, weights_only=True)
    assert agent["policy_only"] and not {"qf1", "qf1_target", "q_optimizer", "rng", "buffer"} & set(agent)
    if script == "clas_sac":  # of the latent model acting needs the decoders alone, not the encoder or the prior
        assert agent["model"] and all(key.startswith("decoders.") for key in agent["model"])
    assert os.path.getsize(exported) < os.path.getsize(path)
    env = evaluate.make_env("cooperative-bar")
    traces = evaluate.play(*evaluate.load(exported), env, evaluate.Args(episodes=3))
    assert np.mean([t["return"] for t in traces]) == pytest.approx(logged, rel=1e-6, abs=1e-6)
    with pytest.raises(ValueError, match="policy-only export"):
        module.main(toy_args(module, tmp_path, resume=exported, total_timesteps=600, eval_frequency=300, eval_episodes=3))


def test_baselines_play_the_runs_evaluation_episodes_with_random_and_zero_actions(tmp_path, monkeypatch):
    traces = recorded_episodes(monkeypatch)
    rows = run(tmp_path, [], env=TASK, baselines=("random", "zero"), baseline_seeds=(1, 2), episodes=2)["baselines"]
    assert [(r["policy"], r["seed"]) for r in rows] == [("random", 1), ("random", 2), ("zero", 1), ("zero", 2)]
    assert all(r["episodes"] == 2 and 0.0 <= r["success_rate"] <= 1.0 for r in rows)
    assert min(r["max_pot_height"] for r in rows[:2]) > max(r["max_pot_height"] for r in rows[2:])  # random moves it
    # episode k of seed s starts as the training evaluation's episode k of a run with seed s
    first = evaluate.make_env(TASK).reset(seed=sac_single.episode_seed(2, evaluate.EVAL_STREAM, 1))[0]
    np.testing.assert_array_equal(traces[3]["obs"][0], first)
    random_actions, zero_actions = np.array(traces[0]["action"]), np.array(traces[4]["action"])
    assert np.all(zero_actions == 0) and random_actions.std() > 0.5  # uniform on [-1, 1]: std 0.577
    assert not np.allclose(traces[0]["action"], traces[1]["action"])  # every episode draws its own actions
    run(tmp_path, [], env=TASK, baselines=("random",), baseline_seeds=(1, 2), episodes=2)
    np.testing.assert_array_equal(traces[8]["action"], traces[0]["action"])  # seeded: the same draws again
    with open(tmp_path / "out" / "baselines.csv") as f:
        assert [row["policy"] for row in csv.DictReader(f)] == ["random", "random"]


def test_baselines_without_a_checkpoint_need_a_task(tmp_path):
    with pytest.raises(ValueError, match=r"needs --env, one of .*dual-arm-lift.*; got None"):
        run(tmp_path, [], baselines=("zero",))
    with pytest.raises(ValueError, match="give at least one checkpoint"):
        run(tmp_path, [], sweep=True)


def test_lift_stats_are_the_episodes_pot_heights_and_tilts(tmp_path, checkpoints, monkeypatch):
    traces = recorded_episodes(monkeypatch)
    [row] = run(tmp_path, checkpoints[:1], lift_stats=True)["lift_stats"]
    assert row["checkpoint"] == "sac_single" and row["episodes"] == 2 and len(traces) == 2
    heights = [[info["pot_height"] for info in t["info"]] for t in traces]
    tilts = [np.degrees(np.arccos(np.clip([info["cos_tilt"] for info in t["info"]], -1, 1))) for t in traces]
    assert row["max_height"] == pytest.approx(np.mean([max(h) for h in heights]))
    assert row["final_tilt_deg"] == pytest.approx(np.mean([t[-1] for t in tilts]))
    r_dir = [[info["r_dir"] for info in t["info"]] for t in traces]  # the reward's own level test
    assert row["level_fraction"] == pytest.approx(np.mean([np.mean(r) for r in r_dir]))
    assert (tmp_path / "out" / "lift_stats.md").exists()


def test_hand_heights_are_the_handles_heights():
    env = evaluate.make_env(TASK)
    obs, _ = env.reset(seed=3)
    sim_env, rows = env.unwrapped.sim_env, []
    sites = [sim_env.sim.model.site_name2id(sim_env.pot.important_sites[f"handle{i}"]) for i in range(2)]
    for _ in range(30):
        obs, *_ = env.step(env.action_space.sample())
        rows.append((obs, sim_env.sim.data.site_xpos[sites, 2].copy()))
    env.close()
    measured = evaluate.hand_heights([o for o, _ in rows], env.unwrapped.layout)
    np.testing.assert_allclose(measured, np.array([z for _, z in rows]), atol=0.01)  # the weld holds to millimetres


def test_lift_stats_name_the_arm_whose_hand_is_lowest_while_the_pot_tilts(tmp_path, checkpoints, monkeypatch):
    env = evaluate.make_env(TASK)
    obs, info = env.reset(seed=0)
    env.close()
    layout, steps = env.unwrapped.layout, 4
    z = [a.obs.stop - 5 for a in layout.agents]  # each hand's height in o_i

    def observation(low_arm):
        o = obs.copy()
        o[z] = 1.0
        if low_arm is not None:
            o[z[low_arm]] = 0.5
        return o

    # lowest hand per observation (None: all hands at one height), cos_tilt per step; the tilt after a step is read against the
    # hands after it: arm 1 in the three tilted steps of the first episode, arm 0 in the one of the second
    episodes = [([None, 1, 1, 1, 1], [1.0, 0.5, 0.5, 0.5]), ([1, 0, 0, 0, 0], [0.5, 1.0, 1.0, 1.0])]
    traces = [
        {
            "obs": [observation(low) for low in lows[:steps]],
            "final_obs": observation(lows[steps]),
            "info": [{**info, "pot_height": 0.1, "cos_tilt": c} for c in cos],
            "return": 0.0,
        }
        for lows, cos in episodes
    ]
    monkeypatch.setattr(evaluate, "play", lambda *args, **kwargs: traces)
    [row] = run(tmp_path, checkpoints[:1], lift_stats=True)["lift_stats"]
    assert (row["lowest_hand_share_arm0"], row["lowest_hand_share_arm1"]) == (0.25, 0.75)


def test_two_checkpoints_of_one_run_are_labelled_by_their_steps(tmp_path):
    run_dir = clas_sac.main(toy_args(clas_sac, tmp_path, save_model=True, save_interval=150))
    paths = [os.path.join(run_dir, "checkpoints", f"step_{step}.pt") for step in (150, 300)]
    rows = evaluate.main(evaluate.Args(tuple(paths), mask=True, episodes=1, out=str(tmp_path / "out")))["mask"]
    name = os.path.basename(run_dir)
    assert [r["checkpoint"] for r in rows] == [f"clas_sac ({name}), step {s}" for s in (150, 150, 300, 300)]


def test_checkpoints_are_labelled_by_their_runs_exp_name(tmp_path):
    run_dir = sac_single.main(
        toy_args(
            sac_single,
            tmp_path,
            start=30,
            env=TASK,
            total_timesteps=60,
            max_episode_steps=20,
            save_model=True,
            exp_name="sac_single_lr3e-4",
        )
    )
    [path] = (tmp_path / run_dir / "checkpoints").glob("step_*.pt")
    rows = run(tmp_path, [str(path)], sweep=True, force_ranges=("none",), episodes=1)["sweep"]
    assert [r["checkpoint"] for r in rows] == ["sac_single_lr3e-4"]
