"""Learning curves from TensorBoard logs: the paper's reward figure and a summary table.

    python plot.py runs                                   # eval/episodic_return, mean +- std over seeds
    python plot.py runs --key charts/episodic_return --smooth 10
    python plot.py runs --key eval/success_rate --spread minmax --out figures/success
    python plot.py runs --export-csv "results/{task}/{algo}_seed{seed}.csv"    # each run's evaluation curve
    python plot.py results/robosuite-benchmark --per-seed --at-steps 50000 100000 --window 12500 \
        --reference results/robosuite-benchmark/published_rlkit_sac.csv
    python plot.py results/four-arm-lift --at-steps 100000 200000 --window 12500 \
        --baselines results/four-arm-lift/baselines.csv --compare clas_sac:sac_single   # Welch's 95% interval
    python plot.py results --tasks dual-arm-lift four-arm-lift --algos sac_single dual-arm-lift/clas_sac_warmup5k \
        --baselines "results/{task}/baselines.csv"   # two task folders side by side, each with its own runs

Every run directory `{env}__{exp_name}__{seed}__{time}` (as the scripts name them) is one seed of the line (task,
algorithm); those holding `INCOMPLETE` are skipped unless `--include-incomplete`. A folder of `{algo}_seed{k}.csv`
files (`--export-csv`'s output) is read instead of event files. Writes `{out}.png`, `{out}.pdf`, `{out}_summary.md`
and `{out}_summary.csv`, each atomically.
"""

import csv
import io
import os
from dataclasses import dataclass, replace
from typing import Annotated, Literal

import matplotlib

matplotlib.use("Agg")  # files only: no display on a cluster or in CI
import matplotlib.pyplot as plt
import numpy as np
import tyro
from matplotlib.ticker import EngFormatter, MaxNLocator
from scipy import stats

from results_io import atomic_write, has_event_file, read_scalars

DDOF = 0  # population std over seeds, the convention of rl-baselines3-zoo's tables


@dataclass
class Args:
    runs_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUNS_DIR")]
    """the folder holding the run directories `{env}__{exp_name}__{seed}__{time}` (the scripts' --runs-dir)"""
    key: str = "eval/episodic_return"
    """the TensorBoard scalar to plot, e.g. eval/success_rate or charts/episodic_return"""
    spread: Literal["std", "minmax"] = "std"
    """the band around each mean: +-1 std over seeds (ddof=0), or the seeds' min to max"""
    align: Literal["auto", "common", "interp"] = "auto"
    """how seeds are put on the same steps: the steps all seeds logged, interpolation onto a grid, or auto (common if
    the seeds logged the same steps over their shared range, else interp)"""
    smooth: int = 1
    """trailing moving average over this many logged points of each seed, before aligning (1: none)"""
    grid_points: int = 200
    """number of evenly spaced steps of the interpolation grid (--align interp)"""
    out: str | None = None
    """output path without suffix: writes .png, .pdf, _summary.md, _summary.csv (None: RUNS_DIR/rewards)"""
    include_incomplete: bool = False
    """also use run directories marked INCOMPLETE (crashed, interrupted or still running)"""
    export_csv: str | None = None
    """write each run's evaluation curve to this path template, e.g. "results/{task}/{algo}_seed{seed}.csv" (no figure then)"""
    reference: str | None = None
    """a reference curve's CSV, drawn in the panels: mean over its seeds and their min-max band"""
    reference_columns: tuple[str, str, str] = ("env_steps", "seed", "eval_return_mean_5ep")
    """the reference CSV's step, seed and value columns"""
    reference_label: str = "robosuite benchmark (rlkit SAC)"
    """the reference's name in the legend and the tables"""
    reference_task: str | None = None
    """draw the reference only in this task's panel (None: every panel)"""
    per_seed: bool = False
    """also draw each seed's own curve (thin lines)"""
    at_steps: tuple[int, ...] = ()
    """steps for the table `{out}_at_steps.md`: each seed's mean over (T - --window, T], and the mean over seeds"""
    window: int = 0
    """the window of --at-steps, in environment steps (0: the value logged at T itself)"""
    decimals: int = 1
    """decimals of the --at-steps table (2 or 3 for success rates)"""
    dpi: int = 150
    """the PNG's resolution in dots per inch (the PDF is vector graphics); the figure's size in inches stays"""
    max_step: int | None = None
    """draw steps up to this one only, the reference's included (None: all)"""
    hline: tuple[str, ...] = ()
    """horizontal lines in every panel, each LABEL=VALUE, e.g. "uniform random actions=195.6" (a baseline's return)"""
    baselines: str | None = None
    """a CSV of untrained policies (`evaluate.py --baselines`: policy, seed, mean_return, success_rate): a line per
    policy in every panel (mean over its seeds) and its rows in the --at-steps table, the same at every step; with
    {task} in the path, e.g. "results/{task}/baselines.csv", each task's own CSV, in its panel only"""
    tasks: tuple[str, ...] = ()
    """draw only these tasks, a panel each in this order, e.g. four task folders of CSVs under RUNS_DIR=results
    (empty: every task, sorted)"""
    algos: tuple[str, ...] = ()
    """keep only these algorithms (their exp names, e.g. clas_sac_warmup5k), leaving out a folder's other curves; a
    TASK/ALGO entry keeps ALGO in that task only, e.g. dual-arm-lift/clas_sac_warmup5k (empty: all)"""
    seeds: tuple[str, ...] = ()
    """keep only these seeds of an algorithm, each ALGO=S,S,... (e.g. clas_sac=3,4,5,6,7: the seeds run after its
    settings were chosen on seeds 1 and 2), or TASK/ALGO=S,S,... in that task only; the others keep all theirs"""
    rename: tuple[str, ...] = ()
    """draw and tabulate an algorithm's runs under another name, each ALGO=NAME or TASK/ALGO=NAME (after --algos and
    --seeds), e.g. four-arm-lift/clas_sac_warmup5k=clas_sac: one method's line keeps one colour and legend name across
    panels whose runs carry different exp names"""
    compare: tuple[str, ...] = ()
    """pairs A:B of algorithms, e.g. clas_sac:sac_single: the --at-steps table adds, per task and step, A's mean minus
    B's with Welch's 95% interval over the seeds' window means"""
    also: tuple[str, ...] = ()
    """ALGO=FOLDER: that folder's `{ALGO}_seed{k}.csv` curves join RUNS_DIR's (one task of CSVs) as its task, to compare
    with curves kept elsewhere, e.g. clas_sac_warmup5k=results/dual-arm-peg-in-hole-controls (--algos does not drop
    them)"""


@dataclass
class Run:
    """One run directory: which line it belongs to, and the requested key's series."""

    task: str
    algo: str
    seed: int
    path: str
    keys: list[str]  # every scalar key the run logged
    steps: np.ndarray | None  # (n,) sorted environment steps of the requested key; None if not logged
    values: np.ndarray | None  # (n,)


@dataclass
class Curve:
    """One line of the figure: a (task, algorithm) with its seeds aligned on common steps."""

    task: str
    algo: str
    seeds: list[int]
    steps: np.ndarray  # (n_steps,)
    values: np.ndarray  # (n_seeds, n_steps)
    align: str  # "common" or "interp", as resolved

    @property
    def mean(self):
        return self.values.mean(axis=0)

    @property
    def std(self):
        return self.values.std(axis=0, ddof=DDOF)


def parse_run_name(name):
    """(env, exp_name, seed) of `{env}__{exp_name}__{seed}__{time}`, or None if it does not parse."""
    parts = name.split("__")
    if len(parts) < 4 or not parts[0] or not parts[-2].lstrip("-").isdigit() or not parts[-1].isdigit():
        return None
    exp_name = "__".join(parts[1:-2])  # env ids have no "__", so anything extra belongs to exp_name
    return (parts[0], exp_name, int(parts[-2])) if exp_name else None


def series(events):
    """(steps, values) of one tag's events, sorted by step; if a step still occurs twice, the last value logged wins."""
    by_step = {event.step: event.value for event in events}
    steps = np.array(sorted(by_step), dtype=np.int64)
    return steps, np.array([by_step[s] for s in steps], dtype=np.float64)


def load_runs(runs_dir, key, include_incomplete=False):
    """Every usable run directory under `runs_dir`, and a list of messages about those skipped.

    A run that did not log `key` is still returned (with `steps=None`), so the caller can name
    the keys that do exist.
    """
    if not os.path.isdir(runs_dir):
        raise SystemExit(f"plot.py: {runs_dir!r} does not exist or is not a folder")
    runs, skipped = [], []
    for name in sorted(os.listdir(runs_dir)):
        path = os.path.join(runs_dir, name)
        if not os.path.isdir(path):
            continue
        parsed = parse_run_name(name)
        if parsed is None:
            if has_event_file(path):
                skipped.append(f"{name}: name is not {{env}}__{{exp_name}}__{{seed}}__{{time}}")
            continue
        if os.path.exists(os.path.join(path, "INCOMPLETE")) and not include_incomplete:
            skipped.append(f"{name}: INCOMPLETE (crashed, interrupted or running; --include-incomplete to use it)")
            continue
        if not has_event_file(path):
            skipped.append(f"{name}: no TensorBoard event file")
            continue
        scalars = read_scalars(path)
        steps, values = series(scalars[key]) if key in scalars else (None, None)
        runs.append(Run(*parsed, path=path, keys=sorted(scalars), steps=steps, values=values))
    return runs, skipped


EXPORT_COLUMNS = {"episodic_return": "eval/episodic_return", "success_rate": "eval/success_rate"}


def parse_csv_name(name):
    """(algo, seed) of `{algo}_seed{k}.csv`, or None."""
    stem, dot, suffix = name.rpartition(".")
    algo, sep, seed = stem.rpartition("_seed")
    return (algo, int(seed)) if dot and suffix == "csv" and sep and algo and seed.isdigit() else None


def load_csv_runs(runs_dir, key):
    """Runs from `{algo}_seed{k}.csv` files in `runs_dir` or its subfolders (task: their folder's name)."""
    columns = {tag: column for column, tag in EXPORT_COLUMNS.items()}
    runs = []
    for folder, _, names in sorted(os.walk(runs_dir)):
        for name in sorted(names):
            parsed = parse_csv_name(name)
            if parsed is None:
                continue
            path = os.path.join(folder, name)
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
            keys = sorted(tag for column, tag in EXPORT_COLUMNS.items() if rows and any(r.get(column) for r in rows))
            steps = values = None
            if key in keys:
                points = [(int(r["step"]), float(r[columns[key]])) for r in rows if r[columns[key]] != ""]
                steps = np.array([p[0] for p in points], dtype=np.int64)
                values = np.array([p[1] for p in points], dtype=np.float64)
            task = os.path.basename(os.path.abspath(folder))
            runs.append(Run(task, *parsed, path=path, keys=keys, steps=steps, values=values))
    return runs


def export_csv(runs, template):
    """Write each run's evaluation curve to `template` filled with its task, algo and seed; returns the paths.
    Nothing is written if two runs would fill in the same path (a template without {task}, {algo} or {seed})."""
    files = {}  # path -> (run, CSV text), all of them before anything is written
    for run in runs:
        scalars = read_scalars(run.path)
        if "eval/episodic_return" not in scalars:
            continue
        steps, returns = series(scalars["eval/episodic_return"])
        success_steps, successes = series(scalars.get("eval/success_rate", []))
        success = dict(zip(success_steps.tolist(), successes.tolist()))
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(["step", *EXPORT_COLUMNS])
        for step, value in zip(steps.tolist(), returns.tolist()):
            writer.writerow([step, f"{value:.6g}", "" if step not in success else f"{success[step]:.6g}"])
        path = template.format(task=run.task, algo=run.algo, seed=run.seed)
        if path in files:
            raise SystemExit(
                f"plot.py: --export-csv {template!r} gives two runs one path, {path}: {files[path][0].path} and "
                f"{run.path}; name each run's file with {{task}}, {{algo}} and {{seed}}"
            )
        files[path] = (run, buffer.getvalue())
    for path, (_, text) in files.items():
        atomic_write(path, text)
    return list(files)


def load_reference(path, columns):
    """{seed: (steps, values)} of a reference CSV with the given step, seed and value columns."""
    step_column, seed_column, value_column = columns
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            raise SystemExit(f"plot.py: --reference {path!r} has no column(s) {missing}; its columns: {reader.fieldnames}")
        series = {}
        for row in reader:
            series.setdefault(row[seed_column], []).append((int(float(row[step_column])), float(row[value_column])))
    return {
        seed: (np.array([p[0] for p in sorted(points)]), np.array([p[1] for p in sorted(points)]))
        for seed, points in series.items()
    }


def window_mean(steps, values, at, window):
    """Mean of the values logged in (at - window, at] (window 0: the value at `at`); None if there are none, or if
    the curve ends before `at` (a run stopped at 120k has no value at 150k, whatever its last 50k held)."""
    if len(steps) == 0 or steps.max() < at:  # max, not [-1]: a CSV read back need not be sorted
        return None
    inside = (steps <= at) & (steps > at - window) if window > 0 else steps == at
    return float(values[inside].mean()) if inside.any() else None


BASELINE_COLUMNS = {"eval/episodic_return": "mean_return", "eval/success_rate": "success_rate"}


def load_baselines(path, key):
    """{policy: {seed: value}} of `evaluate.py --baselines`'s CSV, the column that matches `key`."""
    if key not in BASELINE_COLUMNS:
        raise SystemExit(f"plot.py: --baselines holds {sorted(BASELINE_COLUMNS)}, not {key!r}")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or not {"policy", "seed", BASELINE_COLUMNS[key]} <= set(rows[0]):
        raise SystemExit(f"plot.py: --baselines {path!r} is not evaluate.py --baselines output (policy, seed, ...)")
    table = {}
    for row in rows:
        table.setdefault(row["policy"], {})[int(row["seed"])] = float(row[BASELINE_COLUMNS[key]])
    return table


def welch_interval(a, b, confidence=0.95):
    """(mean(a) - mean(b), low, high): the difference of two means and its Welch-Satterthwaite interval (sample
    variances, ddof=1; each side needs two values)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    var_a, var_b = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    diff, se = a.mean() - b.mean(), np.sqrt(var_a + var_b)
    if se == 0:
        return float(diff), float(diff), float(diff)
    df = (var_a + var_b) ** 2 / (var_a**2 / (len(a) - 1) + var_b**2 / (len(b) - 1))
    half = stats.t.ppf(0.5 + confidence / 2, df) * se
    return float(diff), float(diff - half), float(diff + half)


def names_line(entry, run):
    """Whether an --algos or --seeds entry, ALGO or TASK/ALGO, names the run's line."""
    task, sep, algo = entry.rpartition("/")
    return algo == run.algo and (not sep or task == run.task)


def parse_seeds(texts):
    """{entry: {seed, ...}} from ALGO=S,S,... or TASK/ALGO=S,S,... strings; SystemExit naming a bad one."""
    kept = {}
    for text in texts:
        algo, sep, seeds = text.partition("=")
        try:
            kept[algo] = {int(seed) for seed in seeds.split(",")}
        except ValueError:
            kept[algo] = None
        if not sep or not algo or kept[algo] is None:
            raise SystemExit(f"plot.py: bad --seeds {text!r}: expected ALGO=S,S,..., e.g. clas_sac=3,4,5")
    return kept


def rename_runs(runs, texts):
    """`runs` with each ALGO=NAME or TASK/ALGO=NAME entry's runs renamed NAME; SystemExit naming a bad entry or one
    that names no run."""
    for text in texts:
        entry, sep, name = text.partition("=")
        if not sep or not entry or not name:
            raise SystemExit(f"plot.py: bad --rename {text!r}: expected ALGO=NAME, e.g. clas_sac_warmup5k=clas_sac")
        if not any(names_line(entry, run) for run in runs):
            raise SystemExit(f"plot.py: --rename {text!r}: no run of {entry!r} is drawn")
        runs = [replace(run, algo=name) if names_line(entry, run) else run for run in runs]
    return runs


def check_one_run_per_seed(runs):
    """`runs`, or SystemExit naming two runs of one task, algorithm and seed (two run directories of a seed, a CSV that
    --also repeats, or a --rename that merges two names): tables key by seed and CSVs are named by it, so one would
    silently replace the other."""
    seen = {}
    for run in runs:
        first = seen.setdefault((run.task, run.algo, run.seed), run.path)
        if first != run.path:
            raise SystemExit(
                f"plot.py: two {run.algo} seed {run.seed} runs in {run.task}: {first} and {run.path}; "
                "keep one (move the other out, or change --also, --rename or --seeds)"
            )
    return runs


def add_also(runs, texts, key):
    """`runs` (CSV runs of one task) and each ALGO=FOLDER's `{ALGO}_seed{k}.csv` runs as that task; SystemExit naming a
    bad entry."""
    if not texts:
        return runs
    tasks = sorted({run.task for run in runs})
    if len(tasks) != 1:
        raise SystemExit(f"plot.py: --also joins one task's CSV folder; RUNS_DIR holds CSVs of {len(tasks)} tasks")
    for text in texts:
        algo, sep, folder = text.partition("=")
        if not sep or not algo or not os.path.isdir(folder):
            raise SystemExit(f"plot.py: bad --also {text!r}: expected ALGO=FOLDER, a folder of {{algo}}_seed{{k}}.csv files")
        found = [run for run in load_csv_runs(folder, key) if run.algo == algo]
        if not found:
            raise SystemExit(f"plot.py: --also {text!r}: no {algo}_seed{{k}}.csv in {folder!r}")
        runs += [replace(run, task=tasks[0]) for run in found]
    return runs


def parse_compare(texts):
    """[(a, b)] from A:B strings; SystemExit naming a bad one."""
    pairs = [tuple(text.split(":")) for text in texts]
    for text, pair in zip(texts, pairs):
        if len(pair) != 2 or not all(pair):
            raise SystemExit(f"plot.py: bad --compare {text!r}: expected A:B, e.g. clas_sac:sac_single")
    return pairs


def at_steps_table(curves, runs, reference, at_steps, window, label, decimals=1, baselines=None, compare=()):
    """Markdown: per line and step T, each seed's window mean and the mean over seeds with its range; `baselines`
    ({line name: {seed: value}}) as lines that hold one value at every step; for each (A, B) of `compare` and each
    task holding both, A's mean minus B's with Welch's 95% interval."""
    lines_of = {}
    for run in runs:
        if run.steps is not None and (run.task, run.algo) in curves:
            lines_of.setdefault(f"{run.task} / {run.algo}", {})[run.seed] = (run.steps, run.values)
    if reference is not None:
        lines_of[label] = reference
    steps = np.array(sorted(at_steps))
    for name, seeds in (baselines or {}).items():  # one value, "logged" at every step of the table
        lines_of[name] = {seed: (steps, np.full(len(steps), v)) for seed, v in seeds.items()}
    what = f"mean over ({'T - ' + str(window) if window else 'T'}, T]" if window else "the value logged at T"
    header = ["curve", "seed", *(str(t) for t in at_steps)]
    out = [
        f"Each seed: {what}; then the mean over seeds (min to max).",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    tables = {}
    for name, seeds in lines_of.items():
        table = {seed: [window_mean(st, v, t, window) for t in at_steps] for seed, (st, v) in sorted(seeds.items())}
        tables[name] = table
        for seed, row in table.items():
            out.append(f"| {name} | {seed} | " + " | ".join("-" if x is None else f"{x:.{decimals}f}" for x in row) + " |")
        cells = []
        for i in range(len(at_steps)):
            got = [row[i] for row in table.values() if row[i] is not None]
            d = decimals
            cells.append(f"{np.mean(got):.{d}f} ({min(got):.{d}f}-{max(got):.{d}f})" if got else "-")
        out.append(f"| {name} | mean of {len(table)} | " + " | ".join(cells) + " |")
    rows = []
    for a, b in compare:
        for task in sorted({task for task, _ in curves}):
            if f"{task} / {a}" not in tables or f"{task} / {b}" not in tables:
                continue
            cells = []
            for i in range(len(at_steps)):
                got = [[row[i] for row in tables[f"{task} / {algo}"].values() if row[i] is not None] for algo in (a, b)]
                if min(len(g) for g in got) < 2:
                    cells.append("-")
                    continue
                diff, low, high = welch_interval(*got)
                cells.append(
                    f"{diff:+.{decimals}f} ({low:+.{decimals}f} to {high:+.{decimals}f}), n={len(got[0])}/{len(got[1])}"
                )
            rows.append(f"| {task} | {a} - {b} | " + " | ".join(cells) + " |")
    if rows:
        header = ["task", "difference of means", *(str(t) for t in at_steps)]
        out += [
            "",
            "Difference of the means over seeds, with Welch's 95% interval (each side needs two seeds; n: seeds).",
            "",
            "| " + " | ".join(header) + " |",
            "|" + "---|" * len(header),
            *rows,
        ]
    return "\n".join(out) + "\n"


def smooth_values(values, n):
    """Trailing moving average over n points; the first n-1 points average what exists so far."""
    if n <= 1:
        return values
    cumsum = np.concatenate([[0.0], np.cumsum(values)])
    end = np.arange(1, len(values) + 1)
    start = np.maximum(end - n, 0)
    return (cumsum[end] - cumsum[start]) / (end - start)


def align_seeds(series, align="auto", grid_points=200):
    """Put seeds' (steps, values) on shared steps: returns (steps, values (n_seeds, n_steps), align used).

    `common`: the steps every seed logged; `interp`: linear interpolation onto `grid_points` evenly spaced steps
    over the range all seeds cover; `auto`: common when inside that range every seed logged exactly the common
    steps, else interp. Returns None when the seeds share no step (common) or no range of steps (interp).
    """
    low = max(steps[0] for steps, _ in series)
    high = min(steps[-1] for steps, _ in series)
    common = series[0][0]
    for steps, _ in series[1:]:
        common = np.intersect1d(common, steps)
    if align == "auto":
        inside = [steps[(steps >= low) & (steps <= high)] for steps, _ in series]
        align = "common" if all(np.array_equal(s, common) for s in inside) and len(common) else "interp"
    if align == "common":
        if len(common) == 0:
            return None
        values = np.stack([vals[np.isin(steps, common)] for steps, vals in series])
        return common, values, "common"
    if low > high:
        return None
    grid = np.unique(np.round(np.linspace(low, high, max(grid_points, 1))).astype(np.int64))
    values = np.stack([np.interp(grid, steps, vals) for steps, vals in series])
    return grid, values, "interp"


def aggregate(runs, align="auto", smooth=1, grid_points=200):
    """{(task, algo): Curve} over the runs that logged the key, and messages about groups dropped."""
    groups, dropped = {}, []
    for run in runs:
        if run.steps is not None and len(run.steps):
            groups.setdefault((run.task, run.algo), []).append(run)
    curves = {}
    for (task, algo), group in sorted(groups.items()):
        group.sort(key=lambda run: run.seed)
        series = [(run.steps, smooth_values(run.values, smooth)) for run in group]
        aligned = align_seeds(series, align, grid_points)
        if aligned is None:
            dropped.append(f"{task} / {algo}: its seeds share no step ({align}); not plotted")
            continue
        steps, values, used = aligned
        curves[(task, algo)] = Curve(task, algo, [run.seed for run in group], steps, values, used)
    return curves, dropped


def summary_table(curves):
    """One row per (task, algorithm): seeds; final = mean and std at the last aligned step; best = the maximum over
    steps of the across-seed mean, with the std at that step."""
    rows = []
    for (task, algo), curve in sorted(curves.items()):
        mean, std = curve.mean, curve.std
        best = int(np.argmax(mean))  # the first step where the mean peaks
        rows.append(
            {
                "task": task,
                "algorithm": algo,
                "seeds": len(curve.seeds),
                "final_step": int(curve.steps[-1]),
                "final_mean": float(mean[-1]),
                "final_std": float(std[-1]),
                "best_step": int(curve.steps[best]),
                "best_mean": float(mean[best]),
                "best_std": float(std[best]),
                "align": curve.align,
            }
        )
    return rows


def format_markdown(rows, key):
    lines = [
        f"Summary of `{key}` (mean ± std over seeds, ddof={DDOF})",
        "",
        "| task | algorithm | seeds | final | at step | best | at step | aligned |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['algorithm']} | {r['seeds']} | {r['final_mean']:.4g} ± {r['final_std']:.3g} | "
            f"{r['final_step']} | {r['best_mean']:.4g} ± {r['best_std']:.3g} | {r['best_step']} | {r['align']} |"
        )
    return "\n".join(lines) + "\n"


def runs_table(runs):
    """Markdown: each run's best evaluation (the first step it peaks) beside its last, the runs in line order."""
    lines = ["| task | algorithm | seed | best | at step | final | at step |", "|---|---|---|---|---|---|---|"]
    for run in sorted((r for r in runs if r.steps is not None and len(r.steps)), key=lambda r: (r.task, r.algo, r.seed)):
        order = np.argsort(run.steps, kind="stable")
        steps, values = run.steps[order], run.values[order]
        best = int(np.argmax(values))
        lines.append(
            f"| {run.task} | {run.algo} | {run.seed} | {values[best]:.4g} | {steps[best]} | {values[-1]:.4g} | {steps[-1]} |"
        )
    return "\n".join(lines) + "\n"


def format_csv(rows):
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else ["task"], lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def parse_hlines(texts):
    """[(label, value)] from LABEL=VALUE strings; SystemExit naming a bad one."""
    lines = []
    for text in texts:
        label, sep, value = text.rpartition("=")
        try:
            number = float(value)
        except ValueError:
            number = None
        if not sep or not label or number is None:
            raise SystemExit(f'plot.py: bad --hline {text!r}: expected LABEL=VALUE, e.g. "uniform random actions=195.6"')
        lines.append((label, number))
    return lines


def plot(
    curves,
    key,
    out,
    spread="std",
    reference=None,
    reference_label="reference",
    reference_task=None,
    per_seed=False,
    max_step=None,
    hlines=(),
    smooth=1,
    tasks=None,
    task_hlines=None,
    dpi=150,
):
    """Draw one panel per task (side by side), one line per algorithm; write `{out}.png` and `{out}.pdf`.
    `reference`: {seed: (steps, values)}, drawn as its mean over seeds with a min-max band.
    `hlines`: [(label, value)], horizontal lines in every panel; `task_hlines`: {task: [(label, value)]}, in that
    task's panel only. `smooth`: the trailing mean the curves went through (for the title). `tasks`: the panels'
    order (None: sorted). `dpi`: the PNG's resolution. A rate's band (a key ending in success_rate) is clipped to
    [0, 1]; legends sit below the panels.

    Returns the figure (still open, for inspection; close it with plt.close).
    """
    drawn = {task for task, _ in curves}
    tasks = [task for task in tasks if task in drawn] if tasks else sorted(drawn)
    algos = sorted({algo for _, algo in curves})
    colors = {algo: f"C{i % 10}" for i, algo in enumerate(algos)}  # one colour per algorithm in every panel
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for algo in algos:
            curve = curves.get((task, algo))
            if curve is None:
                continue
            if max_step is not None:
                keep = curve.steps <= max_step
                curve = Curve(curve.task, curve.algo, curve.seeds, curve.steps[keep], curve.values[:, keep], curve.align)
            mean = curve.mean
            if spread == "std":
                low, high = mean - curve.std, mean + curve.std
            else:
                low, high = curve.values.min(axis=0), curve.values.max(axis=0)
            if key.endswith("success_rate"):  # mean +- std of rates can leave [0, 1]; the rates cannot
                low, high = np.clip(low, 0.0, 1.0), np.clip(high, 0.0, 1.0)
            n = len(curve.seeds)
            ax.plot(curve.steps, mean, color=colors[algo], label=f"{algo} ({n} seed{'s' if n > 1 else ''})")
            ax.fill_between(curve.steps, low, high, color=colors[algo], alpha=0.2, linewidth=0)
            if per_seed:
                for row in curve.values:
                    ax.plot(curve.steps, row, color=colors[algo], linewidth=0.6, alpha=0.6)
        if reference is not None and reference_task in (None, task):
            aligned = align_seeds(
                [(st[st <= max_step], v[st <= max_step]) if max_step else (st, v) for st, v in reference.values()]
            )
            if aligned is not None:
                steps, values, _ = aligned
                ax.plot(
                    steps,
                    values.mean(axis=0),
                    color="0.3",
                    linestyle="--",
                    label=f"{reference_label} ({len(reference)} seeds, min-max)",
                )
                ax.fill_between(steps, values.min(axis=0), values.max(axis=0), color="0.5", alpha=0.2, linewidth=0)
        for k, (label, value) in enumerate([*hlines, *(task_hlines or {}).get(task, [])]):
            ax.axhline(value, color=f"{0.2 + 0.25 * (k % 3):.2f}", linestyle=":", linewidth=1, label=label)
        ax.set_title(task, fontsize="medium")
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 250k, 1M: full step counts collide
        ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.grid(alpha=0.3)
        # below the axes, out of the layout (which would shrink the panel to fit it); savefig's tight box keeps it
        ax.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.22)).set_in_layout(False)
    axes[0][0].set_ylabel(key)
    band = f"±1 std (ddof={DDOF})" if spread == "std" else "min to max"
    if all(len(curve.seeds) == 1 for curve in curves.values()):
        title = f"{key}: one run per line"
    else:
        title = f"{key}: mean over seeds, band {band}"
    if smooth > 1:
        title += f"; each run a trailing mean over {smooth} logged points"
    suptitle = fig.suptitle(title, fontsize="medium")
    fig.tight_layout()
    for suffix in ("png", "pdf"):
        # bbox "tight": a long key's title wider than one panel is kept, not cut at the figure's edge
        # the tight box holds the axes and these: the legends are out of the layout, so out of it unless named
        extra = [suptitle, *(ax.get_legend() for ax in fig.axes)]
        atomic_write(
            f"{out}.{suffix}",
            lambda f, fmt=suffix: fig.savefig(f, format=fmt, dpi=dpi, bbox_inches="tight", bbox_extra_artists=extra),
        )
    return fig


def main(args):
    if args.smooth < 1 or args.grid_points < 1:
        raise SystemExit("plot.py: --smooth and --grid-points must be at least 1")
    if args.export_csv is not None:
        runs, skipped = load_runs(args.runs_dir, args.key, args.include_incomplete)
        for message in skipped:
            print(f"skipped {message}")
        paths = export_csv(check_one_run_per_seed(runs), args.export_csv)
        if not paths:
            raise SystemExit(f"plot.py: no run in {args.runs_dir!r} logged eval/episodic_return")
        print("wrote " + ", ".join(paths))
        return paths
    csv_runs = load_csv_runs(args.runs_dir, args.key) if os.path.isdir(args.runs_dir) else []
    runs, skipped = (csv_runs, []) if csv_runs else load_runs(args.runs_dir, args.key, args.include_incomplete)
    for message in skipped:
        print(f"skipped {message}")
    present = sorted({run.task for run in runs})
    unknown = [task for task in args.tasks if task not in present]
    if runs and unknown:
        raise SystemExit(f"plot.py: --tasks {unknown[0]!r} has no run in {args.runs_dir!r}; it has: {', '.join(present)}")
    runs = [run for run in runs if not args.tasks or run.task in args.tasks]
    present = sorted({run.algo for run in runs})
    unknown = [entry for entry in args.algos if not any(names_line(entry, run) for run in runs)]
    if runs and unknown:
        raise SystemExit(f"plot.py: --algos {unknown[0]!r} has no run in {args.runs_dir!r}; it has: {', '.join(present)}")
    kept = parse_seeds(args.seeds)
    runs = [run for run in runs if not args.algos or any(names_line(entry, run) for entry in args.algos)]
    if args.also and not csv_runs:
        raise SystemExit(f"plot.py: --also joins CSV folders; {args.runs_dir!r} holds no {{algo}}_seed{{k}}.csv")
    runs = add_also(runs, args.also, args.key)  # after --algos: an algorithm named by --also is always kept
    runs = [run for run in runs if all(run.seed in seeds for entry, seeds in kept.items() if names_line(entry, run))]
    runs = check_one_run_per_seed(rename_runs(runs, args.rename))
    if not runs:
        raise SystemExit(f"plot.py: no usable run directories in {args.runs_dir!r}")
    if all(run.steps is None for run in runs):
        keys = sorted({key for run in runs for key in run.keys})
        raise SystemExit(f"plot.py: no run logged {args.key!r}; the runs logged: {', '.join(keys) or 'no scalars'}")
    for run in runs:
        if run.steps is None:
            print(f"skipped {os.path.basename(run.path)}: no {args.key!r}")
    curves, dropped = aggregate(runs, args.align, args.smooth, args.grid_points)
    for message in dropped:
        print(f"skipped {message}")
    if not curves:
        raise SystemExit(f"plot.py: nothing to plot for {args.key!r}")

    hlines = parse_hlines(args.hline)
    compare = parse_compare(args.compare)
    sources = {None: args.baselines} if args.baselines else {}  # {task (None: every panel): baselines CSV}
    if args.baselines and "{task}" in args.baselines:
        sources = {task: args.baselines.replace("{task}", task) for task in sorted({task for task, _ in curves})}
    baselines, task_hlines = {}, {}  # the table's lines {name: {seed: value}}; the panels' {task: [(label, value)]}
    for task, path in sources.items():
        if task is not None and not os.path.exists(path):
            print(f"skipped the baselines of {task}: no {path}")
            continue
        for policy, seeds in load_baselines(path, args.key).items():
            baselines[f"{policy} actions" if task is None else f"{task} / {policy} actions"] = seeds
            mean = float(np.mean(list(seeds.values())))
            task_hlines.setdefault(task, []).append((f"{policy} actions ({len(seeds)} seeds)", mean))
    hlines += task_hlines.pop(None, [])
    out = args.out or os.path.join(args.runs_dir, "rewards")
    reference = load_reference(args.reference, args.reference_columns) if args.reference else None
    plt.close(
        plot(
            curves,
            args.key,
            out,
            args.spread,
            reference,
            args.reference_label,
            args.reference_task,
            args.per_seed,
            args.max_step,
            hlines,
            args.smooth,
            args.tasks or None,
            task_hlines,
            args.dpi,
        )
    )
    if args.at_steps:
        table = at_steps_table(
            curves,
            runs,
            reference,
            args.at_steps,
            args.window,
            args.reference_label,
            args.decimals,
            baselines,
            compare,
        )
        atomic_write(f"{out}_at_steps.md", table)
        print(table)
    rows = summary_table(curves)
    markdown = format_markdown(rows, args.key) + "\nEach run's best and last value\n\n" + runs_table(runs)
    atomic_write(f"{out}_summary.md", markdown)
    atomic_write(f"{out}_summary.csv", format_csv(rows))
    print(markdown)
    print(f"wrote {out}.png, {out}.pdf, {out}_summary.md, {out}_summary.csv")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
