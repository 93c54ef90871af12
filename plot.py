"""Learning curves from TensorBoard logs: the paper's reward figure and a summary table.

    python plot.py runs                                   # eval/episodic_return, mean +- std over seeds
    python plot.py runs --key charts/episodic_return --smooth 10
    python plot.py runs --key eval/success_rate --spread minmax --out figures/success

Every run directory `{env}__{exp_name}__{seed}__{time}` (as the algorithm scripts name them) is
one seed of the line (task = env, algorithm = exp_name). Directories that hold a file
`INCOMPLETE` (crashed, interrupted or still running) are skipped unless
`--include-incomplete`; directories whose names do not parse are skipped and listed (those
without any event file, such as benchmark.py's `logs/`, silently).

Aligning seeds (`--align`). A mean over seeds needs the seeds' values at the same steps:
- `common`: only the steps that every seed of the (task, algorithm) logged. Right for keys
  logged at a fixed interval (`eval/*` every `--eval-frequency` steps); a seed that ran longer
  is cut to the shortest one.
- `interp`: each seed is linearly interpolated onto `--grid-points` evenly spaced steps over
  the range that all seeds cover (no extrapolation). Right for keys logged at irregular steps
  (`charts/episodic_return` at episode ends, when episodes can terminate early).
- `auto` (default): `common` when inside that shared range every seed logged exactly the
  common steps, `interp` otherwise.
`--smooth N` first replaces each seed's series by its trailing moving average over N logged
points (fewer at the start), so a smoothed curve at step t uses no value logged after t.
Smoothing and alignment apply to the figure and to the summary alike.

Spread over seeds: population standard deviation (numpy's default, ddof=0), the convention of
rl-baselines3-zoo's tables; with 3 seeds the sample std (ddof=1) would be sqrt(3/2) = 1.22x
larger. `--spread minmax` draws the band between the seeds' min and max instead.

Summary (printed as Markdown, also written to `{out}_summary.md` and `{out}_summary.csv`), per
task and algorithm: the number of seeds; final = mean and std at the last aligned step;
best = the maximum over steps of the across-seed mean, with the std at that step. The figure
goes to `{out}.png` and `{out}.pdf`. Each file is written to a temporary file in its folder and
renamed, so a reader never sees half a figure.
"""

import csv
import io
import os
import tempfile
from dataclasses import dataclass
from typing import Annotated, Literal

import matplotlib

matplotlib.use("Agg")  # files only: no display on a cluster or in CI
import matplotlib.pyplot as plt
import numpy as np
import tyro
from matplotlib.ticker import EngFormatter, MaxNLocator
from tensorboard.backend.event_processing import event_accumulator

DDOF = 0  # population std over seeds (see the module docstring)


@dataclass
class Args:
    runs_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUNS_DIR")]
    """the folder holding the run directories `{env}__{exp_name}__{seed}__{time}` (the scripts' --runs-dir)"""
    key: str = "eval/episodic_return"
    """the TensorBoard scalar to plot, e.g. eval/success_rate or charts/episodic_return"""
    spread: Literal["std", "minmax"] = "std"
    """the band around each mean: +-1 std over seeds (ddof=0), or the seeds' min to max"""
    align: Literal["auto", "common", "interp"] = "auto"
    """how seeds are put on the same steps: steps common to all seeds, interpolation onto a grid, or auto (see the docstring)"""
    smooth: int = 1
    """trailing moving average over this many logged points of each seed, before aligning (1: none)"""
    grid_points: int = 200
    """number of evenly spaced steps of the interpolation grid (--align interp)"""
    out: str | None = None
    """output path without suffix: writes .png, .pdf, _summary.md, _summary.csv (None: RUNS_DIR/rewards)"""
    include_incomplete: bool = False
    """also use run directories marked INCOMPLETE (crashed, interrupted or still running)"""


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


def has_event_file(path):
    return any(name.startswith("events.out.tfevents") for name in os.listdir(path))


def read_scalars(path, key):
    """(all scalar keys, steps, values) of one run, read by TensorBoard's own reader.

    The reader applies the purges a resumed run asks for; if a step still occurs twice, the
    last value logged wins.
    """
    accumulator = event_accumulator.EventAccumulator(path, size_guidance={event_accumulator.SCALARS: 0})
    accumulator.Reload()
    keys = sorted(accumulator.Tags()["scalars"])
    if key not in keys:
        return keys, None, None
    by_step = {event.step: event.value for event in accumulator.Scalars(key)}
    steps = np.array(sorted(by_step), dtype=np.int64)
    return keys, steps, np.array([by_step[s] for s in steps], dtype=np.float64)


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
        keys, steps, values = read_scalars(path, key)
        runs.append(Run(*parsed, path=path, keys=keys, steps=steps, values=values))
    return runs, skipped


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

    Returns None when the seeds share no step (common) or no range of steps (interp).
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
    """One row per (task, algorithm): seeds, final and best mean +- std over seeds (see the docstring)."""
    rows = []
    for (task, algo), curve in sorted(curves.items()):
        mean, std = curve.mean, curve.std
        best = int(np.argmax(mean))  # the first step where the mean peaks
        rows.append({
            "task": task, "algorithm": algo, "seeds": len(curve.seeds),
            "final_step": int(curve.steps[-1]), "final_mean": float(mean[-1]), "final_std": float(std[-1]),
            "best_step": int(curve.steps[best]), "best_mean": float(mean[best]), "best_std": float(std[best]),
            "align": curve.align,
        })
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


def format_csv(rows):
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else ["task"], lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def atomic_write(path, write):
    """Call write(binary file) on a temporary file next to `path`, then rename it onto `path`."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a figure is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def plot(curves, key, out, spread="std"):
    """Draw one panel per task (side by side), one line per algorithm; write `{out}.png` and `{out}.pdf`.

    Returns the figure (still open, for inspection; close it with plt.close).
    """
    tasks = sorted({task for task, _ in curves})
    algos = sorted({algo for _, algo in curves})
    colors = {algo: f"C{i % 10}" for i, algo in enumerate(algos)}  # one colour per algorithm in every panel
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for algo in algos:
            curve = curves.get((task, algo))
            if curve is None:
                continue
            mean = curve.mean
            if spread == "std":
                low, high = mean - curve.std, mean + curve.std
            else:
                low, high = curve.values.min(axis=0), curve.values.max(axis=0)
            n = len(curve.seeds)
            ax.plot(curve.steps, mean, color=colors[algo], label=f"{algo} ({n} seed{'s' if n > 1 else ''})")
            ax.fill_between(curve.steps, low, high, color=colors[algo], alpha=0.2, linewidth=0)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 250k, 1M: full step counts collide
        ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    axes[0][0].set_ylabel(key)
    band = f"±1 std (ddof={DDOF})" if spread == "std" else "min to max"
    fig.suptitle(f"{key}: mean over seeds, band {band}", fontsize="medium")
    fig.tight_layout()
    for suffix in ("png", "pdf"):
        atomic_write(f"{out}.{suffix}", lambda f, fmt=suffix: fig.savefig(f, format=fmt, dpi=150))
    return fig


def main(args):
    if args.smooth < 1 or args.grid_points < 1:
        raise SystemExit("plot.py: --smooth and --grid-points must be at least 1")
    runs, skipped = load_runs(args.runs_dir, args.key, args.include_incomplete)
    for message in skipped:
        print(f"skipped {message}")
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

    out = args.out or os.path.join(args.runs_dir, "rewards")
    plt.close(plot(curves, args.key, out, args.spread))
    rows = summary_table(curves)
    markdown = format_markdown(rows, args.key)
    atomic_write(f"{out}_summary.md", lambda f: f.write(markdown.encode()))
    atomic_write(f"{out}_summary.csv", lambda f: f.write(format_csv(rows).encode()))
    print(markdown)
    print(f"wrote {out}.png, {out}.pdf, {out}_summary.md, {out}_summary.csv")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
