"""Tests of plot.py on synthetic TensorBoard logs with known values, and of results_io.py's reader and atomic writes.

pytest tests/test_plot.py
"""

import csv
import math
import os
import re
from dataclasses import replace

import matplotlib.pyplot as plt
import numpy as np
import pytest
from scipy import stats
from torch.utils.tensorboard import SummaryWriter

import plot
import results_io

STEPS = (0, 10_000, 20_000)
SHAPE = (0, 2, 1)  # the curve rises, then falls: the best step (10k) is not the final one (20k)
SEEDS = (1, 2, 3)
# value = OFFSET[task, algo] + 5 * SHAPE[step] + SLOPE[algo] * seed
OFFSET = {
    ("dual-arm-lift", "clas_sac"): 10.0,
    ("dual-arm-lift", "sac_single"): 20.0,
    ("four-arm-lift", "clas_sac"): 30.0,
    ("four-arm-lift", "sac_single"): 40.0,
}
SLOPE = {"clas_sac": 3.0, "sac_single": 6.0}


def read(path):
    with open(path) as f:
        return f.read()


def read_bytes(path):
    with open(path, "rb") as f:
        return f.read()


def write_run(runs_dir, name, scalars, incomplete=False):
    """A run directory holding one event file with {key: [(step, value), ...]}."""
    path = os.path.join(runs_dir, name)
    writer = SummaryWriter(path)
    for key, points in scalars.items():
        for step, value in points:
            writer.add_scalar(key, value, step)
    writer.close()
    if incomplete:
        open(os.path.join(path, "INCOMPLETE"), "w").close()
    return path


def known_value(task, algo, step_index, seed):
    return OFFSET[task, algo] + 5.0 * SHAPE[step_index] + SLOPE[algo] * seed


@pytest.fixture(scope="module")
def grid_dir(tmp_path_factory):
    """2 tasks x 2 algorithms x 3 seeds of known eval returns, plus a train key and a loss."""
    runs_dir = str(tmp_path_factory.mktemp("runs"))
    for task, algo in OFFSET:
        for seed in SEEDS:
            evals = [(step, known_value(task, algo, i, seed)) for i, step in enumerate(STEPS)]
            write_run(
                runs_dir,
                f"{task}__{algo}__{seed}__1700000000",
                {
                    "eval/episodic_return": evals,
                    "charts/episodic_return": [(step + 7 * seed, value) for step, value in evals],
                    "losses/qf1_loss": [(100, 1.0)],
                },
            )
    return runs_dir


def test_parse_run_name():
    assert plot.parse_run_name("dual-arm-lift__clas_sac__3__1700000000") == ("dual-arm-lift", "clas_sac", 3)
    assert plot.parse_run_name("Pendulum-v1__my__exp__1__1700000000") == ("Pendulum-v1", "my__exp", 1)
    for bad in ("logs", "dual-arm-lift__clas_sac__x__1700000000", "dual-arm-lift__clas_sac__1", "a____1__2"):
        assert plot.parse_run_name(bad) is None, bad


def test_summary_final_and_best_are_hand_computed_means_and_population_stds(grid_dir):
    runs, skipped = plot.load_runs(grid_dir, "eval/episodic_return")
    assert skipped == []
    curves, dropped = plot.aggregate(runs)
    assert dropped == []
    rows = {(r["task"], r["algorithm"]): r for r in plot.summary_table(curves)}
    assert set(rows) == set(OFFSET)
    # seeds 1, 2, 3: mean of SLOPE * seed is 2 * SLOPE; population std is SLOPE * sqrt(2/3)
    # (sqrt(6) for slope 3, sqrt(24) for slope 6; the sample std would be 3 and 6)
    expected = {  # (final mean at 20k, best mean at 10k, std)
        ("dual-arm-lift", "clas_sac"): (21.0, 26.0, math.sqrt(6)),
        ("dual-arm-lift", "sac_single"): (37.0, 42.0, math.sqrt(24)),
        ("four-arm-lift", "clas_sac"): (41.0, 46.0, math.sqrt(6)),
        ("four-arm-lift", "sac_single"): (57.0, 62.0, math.sqrt(24)),
    }
    for group, (final, best, std) in expected.items():
        row = rows[group]
        assert row["seeds"] == 3 and row["align"] == "common"
        assert (row["final_step"], row["best_step"]) == (20_000, 10_000)
        assert row["final_mean"] == pytest.approx(final) and row["final_std"] == pytest.approx(std)
        assert row["best_mean"] == pytest.approx(best) and row["best_std"] == pytest.approx(std)


def test_main_writes_png_pdf_and_summary_files_atomically(grid_dir, tmp_path, capsys):
    out = str(tmp_path / "figures" / "rewards")  # a folder that does not exist yet
    rows = plot.main(plot.Args(grid_dir, out=out))
    with open(f"{out}.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with open(f"{out}.pdf", "rb") as f:
        assert f.read(5) == b"%PDF-"
    assert os.path.getsize(f"{out}.png") > 1000 and os.path.getsize(f"{out}.pdf") > 1000
    # nothing but the four outputs: no temporary file left behind
    assert sorted(os.listdir(tmp_path / "figures")) == [
        "rewards.pdf",
        "rewards.png",
        "rewards_summary.csv",
        "rewards_summary.md",
    ]
    with open(f"{out}_summary.csv") as f:
        table = list(csv.DictReader(f))
    assert [(r["task"], r["algorithm"], int(r["seeds"])) for r in table] == [(t, a, 3) for t, a in sorted(OFFSET)]
    assert float(table[0]["final_mean"]) == pytest.approx(21.0) and float(table[0]["best_std"]) == pytest.approx(math.sqrt(6))
    markdown = read(f"{out}_summary.md")
    assert "| dual-arm-lift | clas_sac | 3 | 21 ± 2.45 | 20000 | 26 ± 2.45 | 10000 | common |" in markdown
    assert markdown in capsys.readouterr().out  # the same table is printed
    assert len(rows) == 4


def test_default_output_goes_into_the_runs_dir(tmp_path):
    write_run(str(tmp_path), "Pendulum-v1__sac_single__1__1700000000", {"eval/episodic_return": [(0, 1.0), (10, 2.0)]})
    plot.main(plot.Args(str(tmp_path)))
    assert os.path.getsize(tmp_path / "rewards.png") > 0 and os.path.getsize(tmp_path / "rewards.pdf") > 0


def test_figure_has_a_panel_per_task_and_a_line_per_algorithm_with_its_seed_count(grid_dir, tmp_path):
    runs, _ = plot.load_runs(grid_dir, "eval/episodic_return")
    curves, _ = plot.aggregate(runs)
    fig = plot.plot(curves, "eval/episodic_return", str(tmp_path / "fig"), spread="minmax")
    try:
        assert [ax.get_title() for ax in fig.axes] == ["dual-arm-lift", "four-arm-lift"]
        for ax in fig.axes:
            assert [t.get_text() for t in ax.get_legend().get_texts()] == ["clas_sac (3 seeds)", "sac_single (3 seeds)"]
            assert ax.get_xlabel() == "environment steps"
            np.testing.assert_allclose(ax.get_lines()[0].get_ydata(), curves[ax.get_title(), "clas_sac"].mean)
        assert fig.axes[0].get_ylabel() == "eval/episodic_return"
    finally:
        plt.close(fig)


def test_incomplete_and_unparseable_runs_are_skipped_and_reported(tmp_path, capsys):
    runs_dir = str(tmp_path)
    for seed in (1, 2):
        write_run(runs_dir, f"dual-arm-lift__sac_single__{seed}__1700000000", {"eval/episodic_return": [(0, float(seed))]})
    write_run(runs_dir, "dual-arm-lift__sac_single__3__1700000000", {"eval/episodic_return": [(0, 100.0)]}, incomplete=True)
    write_run(runs_dir, "my-own-run", {"eval/episodic_return": [(0, 100.0)]})
    os.makedirs(os.path.join(runs_dir, "logs"))  # benchmark.py's log folder: not a run, no message

    rows = plot.main(plot.Args(runs_dir, out=str(tmp_path / "out")))
    printed = capsys.readouterr().out
    assert "skipped dual-arm-lift__sac_single__3__1700000000: INCOMPLETE" in printed
    assert "skipped my-own-run: name is not" in printed
    assert "skipped logs" not in printed
    assert (rows[0]["seeds"], rows[0]["final_mean"]) == (2, pytest.approx(1.5))

    rows = plot.main(plot.Args(runs_dir, out=str(tmp_path / "out"), include_incomplete=True))
    assert (rows[0]["seeds"], rows[0]["final_mean"]) == (3, pytest.approx((1 + 2 + 100) / 3))


def test_two_run_directories_of_one_seed_are_an_error_naming_both_when_plotting_and_exporting(tmp_path):
    runs_dir = str(tmp_path / "runs")
    first = write_run(runs_dir, "dual-arm-lift__sac_single__1__1700000000", {"eval/episodic_return": [(0, 1.0)]})
    write_run(runs_dir, "dual-arm-lift__sac_single__2__1700000000", {"eval/episodic_return": [(0, 2.0)]})
    rerun = write_run(runs_dir, "dual-arm-lift__sac_single__1__1700009999", {"eval/episodic_return": [(0, 9.0)]}, True)
    rows = plot.main(plot.Args(runs_dir, out=str(tmp_path / "out")))  # the INCOMPLETE rerun is skipped: no clash
    assert (rows[0]["seeds"], rows[0]["final_mean"]) == (2, pytest.approx(1.5))
    both = f"two sac_single seed 1 runs in dual-arm-lift: {first} and {rerun}; keep one"
    with pytest.raises(SystemExit, match=re.escape(both)):
        plot.main(plot.Args(runs_dir, out=str(tmp_path / "out"), include_incomplete=True))
    template = str(tmp_path / "csv" / "{algo}_seed{seed}.csv")
    with pytest.raises(SystemExit, match=re.escape(both)):  # one CSV path for both: the second would replace the first
        plot.main(plot.Args(runs_dir, export_csv=template, include_incomplete=True))
    assert not os.path.exists(tmp_path / "csv")
    kept = plot.main(plot.Args(runs_dir, out=str(tmp_path / "out"), include_incomplete=True, seeds=("sac_single=2",)))
    assert (kept[0]["seeds"], kept[0]["final_mean"]) == (1, pytest.approx(2.0))  # --seeds leaves the clash out


def test_missing_key_is_an_error_naming_the_keys_that_exist(grid_dir, tmp_path):
    with pytest.raises(SystemExit, match="no run logged 'eval/success_rate'") as error:
        plot.main(plot.Args(grid_dir, key="eval/success_rate", out=str(tmp_path / "out")))
    assert "charts/episodic_return, eval/episodic_return, losses/qf1_loss" in str(error.value)
    assert not os.listdir(tmp_path)  # nothing written


def test_missing_or_empty_runs_dir_is_an_error(tmp_path):
    with pytest.raises(SystemExit, match="does not exist"):
        plot.main(plot.Args(str(tmp_path / "nope")))
    with pytest.raises(SystemExit, match="no usable run directories"):
        plot.main(plot.Args(str(tmp_path)))


def test_common_alignment_keeps_only_steps_every_seed_logged():
    series = [
        (np.array([0, 10, 20, 30]), np.array([0.0, 1.0, 2.0, 3.0])),  # ran longer
        (np.array([0, 5, 10, 20]), np.array([4.0, 9.0, 5.0, 6.0])),  # logged an extra step
    ]
    steps, values, used = plot.align_seeds(series, "auto")
    assert used == "interp"  # an extra step inside the shared range: not a fixed interval
    steps, values, used = plot.align_seeds(series, "common")
    np.testing.assert_array_equal(steps, [0, 10, 20])
    np.testing.assert_array_equal(values, [[0.0, 1.0, 2.0], [4.0, 5.0, 6.0]])
    # without the extra step, auto picks common: a longer seed is cut to the shared range
    series[1] = (np.array([0, 10, 20]), np.array([4.0, 5.0, 6.0]))
    steps, values, used = plot.align_seeds(series, "auto")
    assert used == "common"
    np.testing.assert_array_equal(steps, [0, 10, 20])


def test_interpolation_covers_only_the_range_all_seeds_cover():
    # two seeds of value = step / 100 logged at irregular, different steps
    first = np.array([3, 250, 611, 1000])
    second = np.array([40, 333, 900, 1200])
    series = [(first, first / 100), (second, second / 100 + 1.0)]
    steps, values, used = plot.align_seeds(series, "interp", grid_points=5)
    assert used == "interp"
    np.testing.assert_array_equal(steps, [40, 280, 520, 760, 1000])
    np.testing.assert_allclose(values.mean(axis=0), steps / 100 + 0.5)
    np.testing.assert_allclose(values.std(axis=0), 0.5)


def test_smoothing_is_a_trailing_moving_average():
    np.testing.assert_allclose(plot.smooth_values(np.array([1.0, 2.0, 3.0, 4.0]), 2), [1.0, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(plot.smooth_values(np.array([3.0, 0.0, 6.0, 3.0]), 3), [3.0, 1.5, 3.0, 3.0])
    np.testing.assert_array_equal(plot.smooth_values(np.array([1.0, 5.0]), 1), [1.0, 5.0])


def test_smoothed_irregular_train_returns_end_to_end(grid_dir, tmp_path):
    # charts/episodic_return was logged 7 * seed steps after each eval: auto switches to interpolation
    rows = plot.main(plot.Args(grid_dir, key="charts/episodic_return", smooth=2, out=str(tmp_path / "train")))
    row = rows[0]
    assert row["align"] == "interp" and row["seeds"] == 3
    assert row["final_step"] == 20_007  # the last step all three seeds cover (seed 1 stops there)
    assert os.path.getsize(tmp_path / "train.png") > 0


def test_export_csv_writes_each_runs_curve_and_the_csvs_redraw_the_same_summary(grid_dir, tmp_path):
    write_run(
        grid_dir,
        "dual-arm-lift__sac_single__9__1700000000",  # a run with success rates, one missing
        {"eval/episodic_return": [(0, 1.5), (10, 2.5)], "eval/success_rate": [(10, 0.2)]},
        incomplete=True,
    )
    template = str(tmp_path / "results" / "{task}" / "{algo}_seed{seed}.csv")
    paths = plot.main(plot.Args(grid_dir, export_csv=template, include_incomplete=True))
    assert len(paths) == 4 * 3 + 1
    rows = list(csv.DictReader(open(tmp_path / "results" / "four-arm-lift" / "sac_single_seed2.csv")))
    assert [r["step"] for r in rows] == [str(s) for s in STEPS]
    assert [float(r["episodic_return"]) for r in rows] == [known_value("four-arm-lift", "sac_single", i, 2) for i in range(3)]
    assert {r["success_rate"] for r in rows} == {""}  # not logged
    assert read(tmp_path / "results" / "dual-arm-lift" / "sac_single_seed9.csv") == (
        "step,episodic_return,success_rate\n0,1.5,\n10,2.5,0.2\n"
    )
    # a template without {seed}: every seed's run would fill in one path; refused, nothing written
    no_seed = str(tmp_path / "clash" / "{task}_{algo}.csv")
    with pytest.raises(
        SystemExit, match=r"one path, .*dual-arm-lift_clas_sac\.csv: .*__clas_sac__1__.* and .*__clas_sac__2__"
    ):
        plot.main(plot.Args(grid_dir, export_csv=no_seed, include_incomplete=True))
    assert not os.path.exists(tmp_path / "clash")
    os.remove(tmp_path / "results" / "dual-arm-lift" / "sac_single_seed9.csv")
    from_csv = plot.main(plot.Args(str(tmp_path / "results"), out=str(tmp_path / "from_csv")))
    from_events = plot.main(plot.Args(grid_dir, out=str(tmp_path / "from_events")))
    assert from_csv == from_events


def test_reference_overlay_and_per_seed_lines(grid_dir, tmp_path):
    reference = tmp_path / "reference.csv"
    reference.write_text("env_steps,seed,eval_return_mean_5ep\n0,a,10\n10000,a,20\n0,b,30\n10000,b,60\n20000,b,70\n")
    runs, _ = plot.load_runs(grid_dir, "eval/episodic_return")
    curves, _ = plot.aggregate([r for r in runs if r.task == "dual-arm-lift"])
    fig = plot.plot(
        curves,
        "eval/episodic_return",
        str(tmp_path / "fig"),
        reference=plot.load_reference(reference, ("env_steps", "seed", "eval_return_mean_5ep")),
        reference_label="ref",
        per_seed=True,
    )
    try:
        ax = fig.axes[0]
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels == ["clas_sac (3 seeds)", "sac_single (3 seeds)", "ref (2 seeds, min-max)"]
        lines = ax.get_lines()
        assert len(lines) == 2 * (1 + 3) + 1  # per algorithm its mean and 3 seeds, then the reference
        np.testing.assert_allclose(lines[1].get_ydata(), curves["dual-arm-lift", "clas_sac"].values[0])  # seed 1
        # the reference's seeds share steps 0 and 10000: mean 20, 40; band min-max 10-30, 20-60
        np.testing.assert_allclose(lines[-1].get_xdata(), [0, 10_000])
        np.testing.assert_allclose(lines[-1].get_ydata(), [20.0, 40.0])
        band = ax.collections[-1].get_paths()[0].vertices
        assert band[:, 1].min() == pytest.approx(10.0) and band[:, 1].max() == pytest.approx(60.0)
    finally:
        plt.close(fig)


def test_hlines_are_drawn_in_every_panel_at_their_values_and_bad_ones_are_refused(grid_dir, tmp_path):
    runs, _ = plot.load_runs(grid_dir, "eval/episodic_return")
    curves, _ = plot.aggregate(runs)
    hlines = plot.parse_hlines(["uniform random actions=195.6", "zero action=-2.5e1"])
    assert hlines == [("uniform random actions", 195.6), ("zero action", -25.0)]
    fig = plot.plot(curves, "eval/episodic_return", str(tmp_path / "fig"), hlines=hlines)
    try:
        assert len(fig.axes) == len({task for task, _ in curves}) > 1
        for ax in fig.axes:
            drawn = {line.get_label(): line.get_ydata() for line in ax.get_lines()}
            np.testing.assert_allclose(drawn["uniform random actions"], [195.6, 195.6])
            np.testing.assert_allclose(drawn["zero action"], [-25.0, -25.0])
    finally:
        plt.close(fig)
    for bad in ("195.6", "random=", "=1", "random=high"):
        with pytest.raises(SystemExit, match=f"bad --hline '{bad}': expected LABEL=VALUE"):
            plot.parse_hlines([bad])


def test_at_steps_table_is_each_seeds_window_mean_and_the_mean_over_seeds(tmp_path):
    for seed, values in ((1, [1.0, 2.0, 3.0, 4.0]), (2, [5.0, 6.0, 7.0, 9.0])):
        write_run(
            str(tmp_path), f"peg__sac_single__{seed}__1700000000", {"eval/episodic_return": list(zip((5, 10, 15, 20), values))}
        )
    plot.main(plot.Args(str(tmp_path), at_steps=(10, 20), window=10))
    table = read(tmp_path / "rewards_at_steps.md")
    # window (T - 10, T]: at 10 the values at 5 and 10; at 20 those at 15 and 20
    assert "| peg / sac_single | 1 | 1.5 | 3.5 |" in table
    assert "| peg / sac_single | 2 | 5.5 | 8.0 |" in table
    assert "| peg / sac_single | mean of 2 | 3.5 (1.5-5.5) | 5.8 (3.5-8.0) |" in table
    plot.main(plot.Args(str(tmp_path), at_steps=(10, 20), window=10, decimals=3, out=str(tmp_path / "fine")))
    assert "| peg / sac_single | mean of 2 | 3.500 (1.500-5.500) | 5.750 (3.500-8.000) |" in read(
        tmp_path / "fine_at_steps.md"
    )


def test_at_steps_table_leaves_a_step_past_a_runs_end_empty_even_when_the_window_reaches_back_into_it(tmp_path):
    write_run(str(tmp_path), "peg__sac_single__1__1700000000", {"eval/episodic_return": [(5, 1.0), (10, 3.0)]})
    write_run(str(tmp_path), "peg__sac_single__2__1700000000", {"eval/episodic_return": [(5, 2.0), (10, 4.0), (15, 6.0)]})
    plot.main(plot.Args(str(tmp_path), at_steps=(10, 15), window=10))
    table = read(tmp_path / "rewards_at_steps.md")
    # seed 1 ends at 10: its window (5, 15] holds the value at 10, but the run never reached 15
    assert "| peg / sac_single | 1 | 2.0 | - |" in table
    assert "| peg / sac_single | 2 | 3.0 | 5.0 |" in table
    assert "| peg / sac_single | mean of 2 | 2.5 (2.0-3.0) | 5.0 (5.0-5.0) |" in table


def test_read_scalars_gives_each_tags_events_with_wall_times_and_series_sorts_them_by_step(tmp_path):
    path = write_run(str(tmp_path), "run", {"a": [(0, 1.0), (10, 2.0)], "b": [(5, 3.0)]})
    scalars = results_io.read_scalars(path)
    assert {tag: [(e.step, e.value) for e in events] for tag, events in scalars.items()} == {
        "a": [(0, 1.0), (10, 2.0)],
        "b": [(5, 3.0)],
    }
    assert all(e.wall_time > 1e9 for e in scalars["a"])  # seconds since the epoch, as speed.py times runs by them
    event = type(scalars["a"][0])
    steps, values = plot.series([event(0.0, 10, 1.0), event(0.0, 5, 2.0), event(0.0, 10, 3.0)])
    np.testing.assert_array_equal(steps, [5, 10])
    np.testing.assert_array_equal(values, [2.0, 3.0])  # a step logged twice: the last value


def test_atomic_write_keeps_the_old_file_and_leaves_no_temporary_one_when_the_writer_fails(tmp_path):
    path = str(tmp_path / "table.md")
    results_io.atomic_write(path, "old\n")

    def failing(f):
        f.write(b"half a table")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        results_io.atomic_write(path, failing)
    assert read(path) == "old\n" and os.listdir(tmp_path) == ["table.md"]
    results_io.atomic_write(path, b"new\n")
    assert read(path) == "new\n" and oct(os.stat(path).st_mode & 0o777) == "0o644"


def test_atomic_path_gives_a_temporary_name_with_the_writers_suffix_in_the_target_folder(tmp_path):
    path = str(tmp_path / "videos" / "episode.mp4")
    with results_io.atomic_path(path, suffix=".tmp.mp4") as tmp:
        assert os.path.dirname(tmp) == os.path.dirname(path) and tmp.endswith(".tmp.mp4")
        with open(tmp, "w") as f:
            f.write("frames")
        assert not os.path.exists(path)  # a reader never sees half a file
    assert read(path) == "frames" and os.listdir(tmp_path / "videos") == ["episode.mp4"]
    with pytest.raises(KeyboardInterrupt), results_io.atomic_path(path) as tmp:
        raise KeyboardInterrupt
    assert not os.path.exists(tmp) and read(path) == "frames"


def test_welch_interval_matches_numbers_worked_out_by_hand_and_scipys_test():
    # a = [1, 3], b = [4, 6]: means 2 and 5, variances 2 and 2, so se^2 = 2/2 + 2/2 = 2 and
    # df = 2^2 / (1^2/1 + 1^2/1) = 2; t(0.975, 2) = 4.302653, so -3 +- 4.302653 * sqrt(2) = -3 +- 6.084870
    diff, low, high = plot.welch_interval([1.0, 3.0], [4.0, 6.0])
    assert diff == -3.0 and low == pytest.approx(-9.084870, abs=1e-6) and high == pytest.approx(3.084870, abs=1e-6)
    a, b = [386.0, 355.9, 392.5, 401.2], [380.1, 362.7, 371.0]
    expected = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert plot.welch_interval(a, b)[1:] == pytest.approx((expected.low, expected.high), rel=1e-9)
    assert plot.welch_interval([2.0, 2.0], [1.0, 1.0]) == (1.0, 1.0, 1.0)  # no spread: the interval is the point


def test_at_steps_table_adds_baseline_rows_and_the_welch_interval_of_a_comparison(tmp_path):
    runs = tmp_path / "task"
    runs.mkdir()
    for algo, seed, values in (("clas_sac", 1, (1.0, 3.0)), ("clas_sac", 2, (3.0, 3.0)), ("sac_single", 1, (4.0, 4.0))):
        (runs / f"{algo}_seed{seed}.csv").write_text(
            "step,episodic_return,success_rate\n" + "".join(f"{s},{v},0\n" for s, v in zip((10, 20), values))
        )
    (runs / "sac_single_seed2.csv").write_text("step,episodic_return,success_rate\n10,6,1\n20,6,1\n")
    baselines = tmp_path / "baselines.csv"
    baselines.write_text("policy,seed,episodes,mean_return,std_return,success_rate\nrandom,1,5,0.5,0,0\nrandom,2,5,1.5,0,0\n")
    plot.main(
        plot.Args(
            str(tmp_path / "task"),
            at_steps=(10, 20),
            baselines=str(baselines),
            compare=("clas_sac:sac_single", "sac_single:laser_sac"),
            out=str(tmp_path / "r"),
        )
    )
    table = read(tmp_path / "r_at_steps.md")
    assert (
        "| random actions | 1 | 0.5 | 0.5 |" in table
        and "| random actions | mean of 2 | 1.0 (0.5-1.5) | 1.0 (0.5-1.5) |" in table
    )
    # at 10: clas [1, 3], single [4, 6], the hand-worked case above; at 20: clas [3, 3], single [4, 6]
    assert "| task | clas_sac - sac_single | -3.0 (-9.1 to +3.1), n=2/2 |" in table
    _, low, high = plot.welch_interval([3.0, 3.0], [4.0, 6.0])
    assert f"-2.0 ({low:+.1f} to {high:+.1f}), n=2/2 |" in table
    assert "laser_sac" not in table  # a pair with a missing side is left out
    plot.main(
        plot.Args(str(runs), at_steps=(10,), seeds=("clas_sac=2",), compare=("clas_sac:sac_single",), out=str(tmp_path / "s"))
    )
    table = read(tmp_path / "s_at_steps.md")  # clas_sac's seed 2 alone: one seed, no interval
    assert "| task / clas_sac | 1 |" not in table and "| task / clas_sac | mean of 1 | 3.0" in table
    assert "| task / sac_single | mean of 2 |" in table and "| task | clas_sac - sac_single | - |" in table
    plot.main(plot.Args(str(runs), at_steps=(10,), algos=("sac_single",), out=str(tmp_path / "a")))
    table = read(tmp_path / "a_at_steps.md")  # --algos leaves the folder's other curves out
    assert "| task / sac_single | mean of 2 |" in table and "clas_sac" not in table
    with pytest.raises(SystemExit, match="--algos 'sac_fulldec' has no run .* it has: clas_sac, sac_single"):
        plot.main(plot.Args(str(runs), algos=("sac_fulldec",), out=str(tmp_path / "a")))
    with pytest.raises(SystemExit, match="bad --seeds 'clas_sac=a'"):
        plot.parse_seeds(["clas_sac=a"])
    with pytest.raises(SystemExit, match="bad --compare 'clas_sac'"):
        plot.parse_compare(["clas_sac"])
    with pytest.raises(SystemExit, match="--baselines holds"):
        plot.load_baselines(str(baselines), "charts/episodic_return")


def test_also_joins_another_folders_curves_as_the_task_and_compares_across_folders(tmp_path):
    def write(folder, algo, seed, values):
        folder.mkdir(exist_ok=True)
        (folder / f"{algo}_seed{seed}.csv").write_text(
            "step,episodic_return,success_rate\n" + "".join(f"{s},{v},0\n" for s, v in zip((10, 20), values))
        )

    main, controls = tmp_path / "dual-arm-lift", tmp_path / "dual-arm-lift-controls"
    write(main, "clas_sac_paperconfig", 1, (1.0, 2.0))
    write(main, "clas_sac_paperconfig", 2, (3.0, 6.0))
    write(controls, "clas_sac_warmup5k", 8, (4.0, 5.0))
    write(controls, "clas_sac_warmup5k", 9, (6.0, 9.0))
    write(controls, "clas_sac_other", 8, (100.0, 100.0))  # not asked for: stays out
    also = (f"clas_sac_warmup5k={controls}",)
    compare = ("clas_sac_paperconfig:clas_sac_warmup5k",)
    plot.main(plot.Args(str(main), at_steps=(20,), also=also, compare=compare, out=str(tmp_path / "r")))
    table = read(tmp_path / "r_at_steps.md")
    assert "| dual-arm-lift / clas_sac_warmup5k | mean of 2 | 7.0 (5.0-9.0) |" in table and "clas_sac_other" not in table
    _, low, high = plot.welch_interval([2.0, 6.0], [5.0, 9.0])  # at 20: paperconfig [2, 6], warmup5k [5, 9]
    assert f"| dual-arm-lift | clas_sac_paperconfig - clas_sac_warmup5k | -3.0 ({low:+.1f} to {high:+.1f}), n=2/2 |" in table
    write(main, "sac_single", 1, (0.0, 0.0))
    plot.main(plot.Args(str(main), at_steps=(20,), algos=("sac_single",), also=also, out=str(tmp_path / "a")))
    table = read(tmp_path / "a_at_steps.md")  # --algos picks RUNS_DIR's curves; --also's are kept beside them
    assert "clas_sac_warmup5k | mean of 2" in table and "sac_single | mean of 1" in table and "paperconfig" not in table
    write(controls, "clas_sac_paperconfig", 2, (0.0, 0.0))
    twice = "two clas_sac_paperconfig seed 2 runs in dual-arm-lift: .*dual-arm-lift/clas_sac_paperconfig_seed2.csv and "
    with pytest.raises(SystemExit, match=twice + ".*controls/clas_sac_paperconfig_seed2.csv"):
        plot.main(plot.Args(str(main), also=(f"clas_sac_paperconfig={controls}",), out=str(tmp_path / "r")))
    with pytest.raises(SystemExit, match="no sac_single_seed"):
        plot.main(plot.Args(str(main), also=(f"sac_single={controls}",), out=str(tmp_path / "r")))
    with pytest.raises(SystemExit, match="bad --also 'clas_sac_warmup5k'"):
        plot.main(plot.Args(str(main), also=("clas_sac_warmup5k",), out=str(tmp_path / "r")))
    with pytest.raises(SystemExit, match="RUNS_DIR holds CSVs of 2 tasks"):
        plot.main(plot.Args(str(tmp_path), also=also, out=str(tmp_path / "r")))


def test_a_success_band_stays_in_0_1_the_legend_sits_below_and_the_title_says_one_run(tmp_path):
    for seed, values in ((1, (0.0, 0.0, 1.0)), (2, (1.0, 0.0, 1.0))):
        write_run(str(tmp_path), f"peg__clas_sac__{seed}__1", {"eval/success_rate": list(zip((0, 10, 20), values))})
    write_run(str(tmp_path), "peg__sac_single__1__1", {"eval/success_rate": [(0, 0.2), (10, 0.4), (20, 0.6)]})
    runs, _ = plot.load_runs(str(tmp_path), "eval/success_rate")
    curves, _ = plot.aggregate(runs)
    fig = plot.plot(curves, "eval/success_rate", str(tmp_path / "fig"), smooth=3)
    try:
        band = fig.axes[0].collections[0].get_paths()[0].vertices  # clas_sac: mean 0.5 +- 0.5 at 0, 1 +- 0 at 20
        assert band[:, 1].min() == 0.0 and band[:, 1].max() == 1.0
        assert fig.axes[0].get_legend().get_bbox_to_anchor().y1 < fig.axes[0].get_window_extent().y0
        assert "mean over seeds" in fig._suptitle.get_text() and "trailing mean over 3" in fig._suptitle.get_text()
    finally:
        plt.close(fig)
    single = {key: curve for key, curve in curves.items() if key[1] == "sac_single"}
    fig = plot.plot(single, "eval/success_rate", str(tmp_path / "one"))
    try:
        assert fig._suptitle.get_text() == "eval/success_rate: one run per line"
    finally:
        plt.close(fig)


def test_each_runs_best_and_last_value_are_listed_beside_each_other(tmp_path):
    write_run(str(tmp_path), "peg__sac_single__1__1", {"eval/episodic_return": [(10, 5.0), (20, 9.0), (30, 2.0)]})
    write_run(str(tmp_path), "peg__sac_single__2__1", {"eval/episodic_return": [(10, 1.0), (20, 1.0), (30, 3.0)]})
    plot.main(plot.Args(str(tmp_path)))
    summary = read(tmp_path / "rewards_summary.md")
    assert "| peg | sac_single | 1 | 9 | 20 | 2 | 30 |" in summary
    assert "| peg | sac_single | 2 | 3 | 30 | 3 | 30 |" in summary


def test_tasks_draw_a_panel_per_task_folder_in_order_each_with_its_own_runs_and_baselines(tmp_path, monkeypatch):
    results = tmp_path / "results"

    def write(task, name, text):
        (results / task).mkdir(parents=True, exist_ok=True)
        (results / task / name).write_text(text)

    for task, algo, seed in (
        ("peg", "clas_sac", 1),  # left out by --seeds peg/clas_sac=3
        ("peg", "clas_sac", 3),
        ("peg", "sac_single", 1),
        ("lift", "clas_sac", 1),  # left out: --algos names clas_sac in peg only
        ("lift", "clas_sac_warmup5k", 21),
        ("lift", "sac_single", 1),
        ("lift-controls", "clas_sac_warmup5k", 11),  # a task not asked for
    ):
        write(task, f"{algo}_seed{seed}.csv", f"step,episodic_return,success_rate\n10,{seed},0\n20,{seed + 1},0\n")
    header = "policy,seed,episodes,mean_return,std_return,success_rate\n"
    write("peg", "baselines.csv", header + "random,1,5,190,0,0\nrandom,2,5,210,0,0\nzero,1,5,250,0,0\nzero,2,5,254,0,0\n")
    write("lift", "baselines.csv", header + "random,1,5,0.5,0,0\nrandom,2,5,1.5,0,0\n")
    close, figures = plt.close, []
    monkeypatch.setattr(plot.plt, "close", figures.append)  # keep main's figure open to look at it
    args = plot.Args(
        str(results),
        tasks=("peg", "lift"),
        algos=("sac_single", "peg/clas_sac", "lift/clas_sac_warmup5k"),
        seeds=("peg/clas_sac=3",),
        baselines=str(results / "{task}" / "baselines.csv"),
        at_steps=(20,),
        out=str(tmp_path / "fig"),
    )
    plot.main(args)
    (fig,) = figures
    try:
        assert [ax.get_title() for ax in fig.axes] == ["peg", "lift"]  # --tasks' order, not sorted
        legends = [[t.get_text() for t in ax.get_legend().get_texts()] for ax in fig.axes]
        assert legends == [
            ["clas_sac (1 seed)", "sac_single (1 seed)", "random actions (2 seeds)", "zero actions (2 seeds)"],
            ["clas_sac_warmup5k (1 seed)", "sac_single (1 seed)", "random actions (2 seeds)"],
        ]
        np.testing.assert_allclose(fig.axes[0].get_lines()[0].get_ydata(), [3.0, 4.0])  # clas_sac's seed 3 alone
        levels = [{line.get_label(): line.get_ydata()[0] for line in ax.get_lines()} for ax in fig.axes]
        assert levels[0]["random actions (2 seeds)"] == 200.0 and levels[0]["zero actions (2 seeds)"] == 252.0
        assert levels[1]["random actions (2 seeds)"] == 1.0  # each panel its own task's baselines
    finally:
        close(fig)
    table = read(tmp_path / "fig_at_steps.md")
    assert "| peg / clas_sac | 3 | 4.0 |" in table and "| peg / clas_sac | 1 |" not in table
    assert "| lift / random actions | mean of 2 | 1.0 (0.5-1.5) |" in table and "| peg / zero actions | 1 | 250.0 |" in table
    assert "lift / clas_sac |" not in table and "lift-controls" not in table
    plot.main(replace(args, dpi=50, out=str(tmp_path / "small")))
    width = [int.from_bytes(read_bytes(tmp_path / f"{name}.png")[16:20], "big") for name in ("fig", "small")]
    assert width[1] == pytest.approx(width[0] / 3, rel=0.02)  # --dpi 50 against the default 150, the same inches
    with pytest.raises(SystemExit, match="--tasks 'nope' has no run .* it has: lift, lift-controls, peg"):
        plot.main(replace(args, tasks=("nope",)))
    # --rename: the lift's clas_sac_warmup5k drawn as clas_sac, one colour for CLAS in both panels
    plot.main(replace(args, rename=("lift/clas_sac_warmup5k=clas_sac",), out=str(tmp_path / "renamed")))
    fig = figures[-1]
    try:
        lines = [{line.get_label(): line.get_color() for line in ax.get_lines()} for ax in fig.axes]
        assert lines[1]["clas_sac (1 seed)"] == lines[0]["clas_sac (1 seed)"] != lines[0]["sac_single (1 seed)"]
        np.testing.assert_allclose(fig.axes[1].get_lines()[0].get_ydata(), [21.0, 22.0])  # the warm-up's seed 21
    finally:
        close(fig)
    assert "| lift / clas_sac | 21 | 22.0 |" in read(tmp_path / "renamed_at_steps.md")
    with pytest.raises(SystemExit, match="bad --rename 'clas_sac'"):
        plot.main(replace(args, rename=("clas_sac",)))
    with pytest.raises(SystemExit, match="--rename 'lift/clas_sac=x': no run of 'lift/clas_sac' is drawn"):
        plot.main(replace(args, rename=("lift/clas_sac=x",)))  # --algos left lift's clas_sac out
    with pytest.raises(SystemExit, match="two x seed 1 runs in peg: .* keep one"):
        plot.main(replace(args, rename=("peg/clas_sac=x", "sac_single=x"), seeds=()))
