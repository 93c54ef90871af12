"""Evaluate trained checkpoints: the paper's robustness sweep, masking ablation, latent and coordination plots.

    python evaluate.py FULL_DEC.pt SHARED_Q.pt CLAS.pt --sweep          # the robustness table, side by side
    python evaluate.py CLAS.pt --mask --latents --coordination --video  # CLAS's analyses and an MP4
    python evaluate.py --env four-arm-lift --baselines random zero      # the policies every table is read against
    python evaluate.py CLAS.pt --export results/four-arm-lift/agents    # the policy alone, loadable like a checkpoint
    python evaluate.py --sweep-tables A/sweep.csv B/sweep.csv --out AB  # earlier sweeps side by side, none replayed

Each checkpoint is loaded and turned into its mean-action policy by its own algorithm script. Episodes are the
training run's evaluation episodes: episode k resets with the script's `episode_seed(seed, 1, k)`, `seed` the run's
own (or `--seed`), so with `--episodes` = the run's `--eval-episodes` (and its `--max-episode-steps`) a row reproduces
the run's logged `eval/episodic_return` at the checkpoint's step; `--seed N` plays the same episodes for every
checkpoint. Outputs go to `--out`, each written atomically.
"""

import csv
import importlib
import io
import os
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402
from tqdm import tqdm  # noqa: E402

import envs  # noqa: E402
from results_io import ALGORITHMS, atomic_path, atomic_write  # noqa: E402  (atomic: temporary file, then rename)
from run_utils import EVAL_STREAM, episode_seed  # noqa: E402  (the scripts' episode seeds; their evaluation stream)


@dataclass
class Args:
    checkpoints: tyro.conf.Positional[tuple[str, ...]] = ()
    """checkpoint files (`--save-model` output of any algorithm script, or an --export), all for the same task"""
    env: str | None = None
    """the task the checkpoints must be for (None: the one they name)"""
    sweep: bool = False
    """the disturbance sweep: success rate and mean episode reward per force range and checkpoint (sweep.csv, sweep.md,
    sweep.png: the paper's two panels)"""
    force_ranges: tuple[str, ...] = ()
    """force ranges for --sweep as LO,HI in N, "none" for no force (default: none and the paper's seven)"""
    sweep_tables: tuple[str, ...] = ()
    """sweep.csv files of earlier --sweep runs over the same force ranges: their rows side by side as one sweep in --out,
    no episode played (a checkpoint's sweep rows do not depend on the other checkpoints of its run); --episodes: the
    count they were played with, for the labels"""
    mask: bool = False
    """CLAS only: reward and success with and without the shared latent v_c zeroed (mask.csv, mask.md)"""
    latents: bool = False
    """CLAS only, lift tasks: one episode's latent actions (latents.png, latents.npz) and each shared dimension's
    best-lag correlation with the pot's height, of the levels and of the per-step changes (latent_correlation.csv)"""
    max_lag: int = 20
    """largest lag (control steps, both signs) of the latent-height correlation"""
    coordination: bool = False
    """commanded against achieved joint velocity of every joint of every joint-velocity arm (coordination.png)"""
    video: bool = False
    """an MP4 of one episode per checkpoint (episode.mp4, offscreen EGL rendering)"""
    lift_stats: bool = False
    """lift tasks: per checkpoint, how high the pot gets and how level it stays over the evaluation episodes, and
    whose side is low while it is tilted (lift_stats.csv, lift_stats.md): what separates a pot held level above the
    success height from one lifted tilted, which the reward scores 0"""
    export: str | None = None
    """write each checkpoint's policy alone into this folder as {exp_name}_seed{seed}_step{step}.pt: the entries (and
    state-dict keys) its script's deterministic_policy reads and the run's identity, no critic, optimizer, RNG state
    or buffer; of CLAS's latent model only the decoders"""
    baselines: tuple[Literal["random", "zero"], ...] = ()
    """policies without a checkpoint, on --env: uniform random actions, the zero action (baselines.csv, baselines.md)"""
    baseline_seeds: tuple[int, ...] = (1, 2, 3)
    """--baselines: the run seeds whose evaluation episodes are played, --episodes of each (episode k of seed s resets
    with episode_seed(s, 1, k), as the training evaluation of a run with seed s)"""
    episodes: int = 10
    """episodes per force range and per masking setting (the paper: 10)"""
    max_episode_steps: int | None = None
    """shorter episodes than the task's 500 steps (for quick checks)"""
    seed: int | None = None
    """run seed of the episodes: episode k resets with episode_seed(seed, 1, k), as in training (None: each checkpoint's)"""
    out: str = "evaluation"
    """output folder"""
    device: str = "cpu"
    """torch device of the policies"""
    torch_threads: int = 1
    """CPU threads for torch, as the scripts' flag (torch's default, one per core, made a 0.5 ms policy step take 65 ms
    with training runs on the other cores)"""


def load(path, env_id=None):
    """(algorithm module, checkpoint): the algorithm read from the file, then its own checks."""
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True, mmap=True)  # mmap: reads no tensor data twice
    except Exception as error:
        raise ValueError(f"cannot read checkpoint {path!r}: {type(error).__name__}: {error}") from error
    algorithm = raw.get("algorithm") if isinstance(raw, dict) else None
    if algorithm not in ALGORITHMS:
        raise ValueError(
            f"{path!r} is not a checkpoint of this project (algorithm {algorithm!r}); valid: {', '.join(ALGORITHMS)}"
        )
    module = importlib.import_module(algorithm)
    return module, module.load_checkpoint(path, env_id)


def make_env(env_id, max_episode_steps=None, **options):
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    return gym.make(env_id, **kwargs, **options)


def run_episode(policy, env, seed, frames=False):
    """One episode of the mean-action policy; every step's observation, action, latent and info."""
    obs, info = env.reset(seed=seed)
    trace = {"obs": [], "action": [], "latent": [], "reward": [], "info": [], "frames": []}
    done = False
    while not done:
        action, latent = policy(obs)
        trace["obs"].append(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        for key, value in (("action", action), ("latent", latent), ("reward", reward), ("info", info)):
            trace[key].append(value)
        if frames:
            trace["frames"].append(env.render())
        done = terminated or truncated
    trace["return"] = float(np.sum(trace["reward"]))
    trace["success"] = float(info.get("success", False))
    trace["final_obs"] = obs
    return trace


def episode_seeds(module, checkpoint, seed, episodes):
    """Reset seeds of the training run's evaluation episodes 0..episodes-1: the algorithm script's own episode_seed
    on its evaluation stream, for the run's seed (`seed`, or the checkpoint's own when None)."""
    run_seed = checkpoint["args"]["seed"] if seed is None else seed
    return [module.episode_seed(run_seed, EVAL_STREAM, k) for k in range(episodes)]


def play(module, checkpoint, env, args, episodes=None, **policy_options):
    """The traces of `episodes` (None: --episodes) evaluation episodes of the checkpoint's mean-action policy."""
    policy = module.deterministic_policy(checkpoint, env, args.device, **policy_options)
    seeds = episode_seeds(module, checkpoint, args.seed, args.episodes if episodes is None else episodes)
    return [run_episode(policy, env, seed) for seed in seeds]


def save_figure(fig, path):
    atomic_write(path, lambda f: fig.savefig(f, format=os.path.splitext(path)[1][1:], dpi=120, bbox_inches="tight"))
    plt.close(fig)


def write_table(path_stem, rows, columns=None, markdown=None):
    """rows (list of dicts) as CSV, and as a Markdown table (or the `markdown` text given); columns: the first row's
    keys, in their order, unless given."""
    columns = columns or list(rows[0])
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(path_stem + ".csv", buffer.getvalue())
    if markdown is None:
        lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
        lines += [
            "| " + " | ".join(f"{row[c]:.3f}" if isinstance(row[c], float) else str(row[c]) for c in columns) + " |"
            for row in rows
        ]
        markdown = "\n".join(lines) + "\n"
    atomic_write(path_stem + ".md", markdown)


def parse_ranges(texts):
    """("none", "0,50", ...) -> [None, (0.0, 50.0), ...]; the paper's eight by default."""
    if not texts:
        return [None, *envs.PAPER_FORCE_RANGES]
    ranges = []
    for text in texts:
        if text == "none":
            ranges.append(None)
            continue
        try:
            lo, hi = (float(x) for x in text.split(","))
        except ValueError:
            raise ValueError(f"--force-ranges entry {text!r}: expected LO,HI in N (e.g. 300,350) or none") from None
        ranges.append((lo, hi))
    return ranges


def range_label(force_range):
    return "none" if force_range is None else f"[{force_range[0]:g}, {force_range[1]:g}]"


def lagged_correlation(x, y, max_lag):
    """Pearson corr(x[t], y[t + lag]) for lag = -max_lag..max_lag (NaN where x or y is constant)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    lags, corrs = np.arange(-max_lag, max_lag + 1), []
    for lag in lags:
        a, b = (x[: len(x) - lag], y[lag:]) if lag >= 0 else (x[-lag:], y[: len(y) + lag])
        corrs.append(np.corrcoef(a, b)[0, 1] if len(a) > 2 and a.std() > 0 and b.std() > 0 else np.nan)
    return lags, np.array(corrs)


SWEEP_COLUMNS = ["checkpoint", "force_range", "success_rate", "mean_return", "std_return"]


def sweep(loaded, labels, env_id, args, progress):
    """Success rate and mean episode reward per force range and checkpoint: sweep.csv, and sweep.md in the paper's
    layout (a row per force range, a column per checkpoint)."""
    rows = []
    for force_range in parse_ranges(args.force_ranges):
        env = make_env(env_id, args.max_episode_steps, force_range=force_range)
        for (module, checkpoint), label in zip(loaded, labels):
            traces = play(module, checkpoint, env, args)
            progress.update(args.episodes)
            returns = [t["return"] for t in traces]
            rows.append(
                {
                    "checkpoint": label,
                    "force_range": range_label(force_range),
                    "success_rate": float(np.mean([t["success"] for t in traces])),
                    "mean_return": float(np.mean(returns)),
                    "std_return": float(np.std(returns)),
                }
            )
        env.close()
    write_sweep(rows, labels, args.episodes, args.out)
    return rows


def write_sweep(rows, labels, episodes, out):
    """sweep.csv, sweep.md (a row per force range, a column per checkpoint) and sweep.png from the sweep's rows."""
    lines = ["| force range (N) | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for force_range in dict.fromkeys(row["force_range"] for row in rows):
        cells = [next(r for r in rows if r["force_range"] == force_range and r["checkpoint"] == label) for label in labels]
        lines.append(
            f"| {force_range} | "
            + " | ".join(f"{100 * c['success_rate']:.0f}% ({c['mean_return']:.1f})" for c in cells)
            + " |"
        )
    lines.append(f"\nsuccess rate over {episodes} episodes (mean episode reward)")
    write_table(os.path.join(out, "sweep"), rows, SWEEP_COLUMNS, markdown="\n".join(lines) + "\n")
    sweep_figure(rows, labels, episodes, os.path.join(out, "sweep.png"))


def read_sweeps(paths):
    """The rows of earlier sweep.csv files, numbers as floats, and their checkpoints' labels in order; one clear error
    if a file is no sweep table, two files share a label, or their force ranges differ."""
    rows, ranges = [], {}
    for path in paths:
        try:
            with open(path, newline="") as f:
                mine = list(csv.DictReader(f))
        except OSError as error:
            raise ValueError(f"cannot read sweep table {path!r}: {error}") from error
        if not mine or list(mine[0]) != SWEEP_COLUMNS:
            raise ValueError(f"{path!r} is not a sweep.csv of evaluate.py --sweep (columns {', '.join(SWEEP_COLUMNS)})")
        for row in mine:
            row.update({key: float(row[key]) for key in SWEEP_COLUMNS[2:]})
        clash = {row["checkpoint"] for row in mine} & {row["checkpoint"] for row in rows}
        if clash:
            raise ValueError(f"checkpoint {sorted(clash)[0]!r} of {path!r} is in an earlier sweep table too")
        ranges[path] = list(dict.fromkeys(row["force_range"] for row in mine))
        rows += mine
    first = paths[0]
    for path, mine in ranges.items():
        if mine != ranges[first]:
            raise ValueError(f"{path!r} has force ranges {mine}, {first!r} has {ranges[first]}: sweep the same ranges")
    labels = list(dict.fromkeys(row["checkpoint"] for row in rows))
    # a combined sweep's order: force range first, then checkpoint
    rows.sort(key=lambda row: (ranges[first].index(row["force_range"]), labels.index(row["checkpoint"])))
    return rows, labels


def sweep_figure(rows, labels, episodes, path):
    """The paper's robustness figure: success rate and mean episode reward per force range, a bar per checkpoint."""
    ranges = list(dict.fromkeys(row["force_range"] for row in rows))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), layout="constrained")
    width = 0.8 / len(labels)
    for k, label in enumerate(labels):
        mine = {row["force_range"]: row for row in rows if row["checkpoint"] == label}
        x = np.arange(len(ranges)) + (k - (len(labels) - 1) / 2) * width
        for ax, key in zip(axes, ("success_rate", "mean_return")):
            ax.bar(x, [mine[r][key] for r in ranges], width, label=label, color=f"C{k}")
    for ax, name in zip(axes, ("success rate", "mean episode reward")):
        ax.set_xticks(np.arange(len(ranges)), ranges, rotation=30, fontsize=7)
        ax.set_xlabel("force on the pot, steps 10-100 (N)")
        ax.set_ylabel(f"{name} ({episodes} episodes)")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(0, 1)
    axes[1].legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0))
    save_figure(fig, path)


def hand_heights(obs, layout):
    """World heights of each arm's end-effector, (steps, arms), read from observations: o_i is the arm's joint
    positions and velocities, then its end-effector's position and quaternion (the tasks' _observe); on the lift tasks
    each end-effector is welded to its handle, so these are the handles' heights."""
    obs = np.asarray(obs)
    return np.stack([obs[:, a.obs.stop - 5] for a in layout.agents], axis=1)  # z: 3rd of the position's 3, then 4


def tilt_degrees(infos):
    """Lift tasks: the pot's tilt from the vertical at each step (degrees), from the steps' infos."""
    return np.degrees(np.arccos(np.clip([info["cos_tilt"] for info in infos], -1.0, 1.0)))


def lift_stats(module, checkpoint, label, env, args, progress):
    """Lift tasks: the pot's path over the evaluation episodes, as means over them of each episode's highest and last
    height, its largest and last tilt from the vertical, the share of steps it is level (r_dir = 1: tilt at most
    envs.MAX_TILT_DEG) and above the success height; and which side drops: over all the steps the pot is not level,
    the share in which each arm's hand is the lowest."""
    per_episode, lowest = [], []
    layout = env.unwrapped.layout
    for trace in play(module, checkpoint, env, args):
        height = np.array([info["pot_height"] for info in trace["info"]])
        tilt = tilt_degrees(trace["info"])
        after = hand_heights([*trace["obs"][1:], trace["final_obs"]], layout)  # the state each info describes
        lowest += list(np.argmin(after[tilt > envs.MAX_TILT_DEG], axis=1))
        per_episode.append(
            {
                "max_height": height.max(),
                "final_height": height[-1],
                "max_tilt_deg": tilt.max(),
                "final_tilt_deg": tilt[-1],
                "level_fraction": np.mean(tilt <= envs.MAX_TILT_DEG),
                "above_success_height_fraction": np.mean(height > envs.SUCCESS_HEIGHT),
                "return": trace["return"],
            }
        )
    progress.update(args.episodes)
    shares = {
        f"lowest_hand_share_arm{i}": float(np.mean(np.equal(lowest, i))) if lowest else float("nan")
        for i in range(layout.n_agents)
    }
    return {
        "checkpoint": label,
        "episodes": args.episodes,
        **{k: float(np.mean([e[k] for e in per_episode])) for k in per_episode[0]},
        **shares,
    }


def baseline_policy(name, action_space, rng):
    """A policy without a checkpoint, obs -> (action, None): uniform random actions drawn from `rng`, or zero."""
    if name == "zero":
        zero = np.zeros(action_space.shape, dtype=action_space.dtype)
        return lambda obs: (zero, None)
    return lambda obs: (rng.uniform(action_space.low, action_space.high).astype(action_space.dtype), None)


def baselines(env_id, args, progress):
    """Mean episode reward and success of each --baselines policy on the evaluation episodes of each --baseline-seeds
    run, a row per policy and seed (baselines.csv, baselines.md); on the lifts also the pot's highest point. Episode k
    of seed s resets as the training evaluation's and draws its random actions from default_rng([s, k])."""
    env = make_env(env_id, args.max_episode_steps)
    rows = []
    for name in args.baselines:
        for seed in args.baseline_seeds:
            traces = []
            for k in range(args.episodes):
                policy = baseline_policy(name, env.action_space, np.random.default_rng([seed, k]))
                traces.append(run_episode(policy, env, episode_seed(seed, EVAL_STREAM, k)))
            progress.update(args.episodes)
            returns = [t["return"] for t in traces]
            row = {
                "policy": name,
                "seed": seed,
                "episodes": args.episodes,
                "mean_return": float(np.mean(returns)),
                "std_return": float(np.std(returns)),
                "success_rate": float(np.mean([t["success"] for t in traces])),
            }
            if "pot_height" in traces[0]["info"][0]:
                row["max_pot_height"] = max(info["pot_height"] for t in traces for info in t["info"])
            rows.append(row)
    env.close()
    write_table(os.path.join(args.out, "baselines"), rows)
    return rows


class ReadRecorder(dict):
    """A checkpoint that notes which of its entries are read, and which keys of the entries that are dicts (state
    dicts): deterministic_policy reads what acting needs (CLAS: of its latent model, the decoders alone)."""

    def __init__(self, checkpoint):
        super().__init__(checkpoint)
        self.read, self.nested = set(), {}

    def __getitem__(self, key):
        self.read.add(key)
        value = super().__getitem__(key)
        if isinstance(value, dict):  # load_state_dict reads a state dict key by key
            value = self.nested.setdefault(key, ReadRecorder(value))
        return value

    def get(self, key, default=None):
        return self[key] if key in self else default

    def kept(self, key):
        """The entry as acting read it: a dict with only the keys read, anything else whole."""
        value = super().__getitem__(key)
        return {k: value[k] for k in self.nested[key].read} if key in self.nested else value


IDENTITY = ("algorithm", "format", "env_id", "args", "run_name", "global_step")  # what load() and the labels read


def export_agent(module, checkpoint, env, folder):
    """Write the checkpoint's policy alone (the entries and state-dict keys its script's deterministic_policy reads,
    and the run's identity) to `folder`/{exp_name}_seed{seed}_step{step}.pt; a training script refuses to --resume
    from it."""
    recorder = ReadRecorder(checkpoint)
    module.deterministic_policy(recorder, env)
    agent = {key: checkpoint[key] for key in IDENTITY}
    agent.update({key: recorder.kept(key) for key in sorted(recorder.read - set(IDENTITY))})
    agent["policy_only"] = True
    name = f"{checkpoint['args']['exp_name']}_seed{checkpoint['args']['seed']}_step{checkpoint['global_step']}.pt"
    path = os.path.join(folder, name)
    atomic_write(path, lambda f: torch.save(agent, f))
    return path


def mask_ablation(module, checkpoint, label, env, args, progress):
    """CLAS: episode reward and success with v_c as learned and zeroed."""
    rows = []
    for masked in (False, True):
        traces = play(module, checkpoint, env, args, mask_shared_latent=masked)
        progress.update(args.episodes)
        rows.append(
            {
                "checkpoint": label,
                "shared_latent": "zeroed" if masked else "as learned",
                "mean_return": float(np.mean([t["return"] for t in traces])),
                "success_rate": float(np.mean([t["success"] for t in traces])),
            }
        )
    return rows


def latent_analysis(module, checkpoint, env, args, stem):
    """CLAS, the first evaluation episode: its latent actions (latents.png, latents.npz), and per shared dimension the
    lag of largest |corr(v_c[t], d[t + lag])| with the pot's height d, lag in [-max_lag, max_lag]; and the same for the
    per-step changes, corr(v_c[t] - v_c[t-1], d[t + lag] - d[t + lag - 1]). Two smooth signals correlate in level
    whether or not one drives the other (a checkpoint that does not lift scored |r| up to 0.88 on dual-arm-lift, README);
    their changes correlate only if they move together step by step."""
    policy = module.deterministic_policy(checkpoint, env, args.device)
    trace = run_episode(policy, env, episode_seeds(module, checkpoint, args.seed, 1)[0])
    latent = np.array(trace["latent"])  # (steps, latent_dim)
    height = np.array([info["pot_height"] for info in trace["info"]])  # after each step, as the latent acted
    shared = policy.shared_latent
    atomic_write(stem + "latents.npz", lambda f: np.savez(f, latent=latent, pot_height=height, shared=shared))

    fig, (ax_v, ax_h) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for k in range(latent.shape[1]):
        ax_v.plot(
            latent[:, k],
            lw=1.2 if k in shared else 0.6,
            ls="-" if k in shared else ":",
            label=f"v_c[{list(shared).index(k)}]" if k in shared else None,
        )
    ax_v.set_ylabel("latent action (dotted: v_i)")
    ax_v.legend(fontsize=7, ncol=3)
    ax_h.plot(height, color="k")
    ax_h.set_ylabel("pot height d (m)")
    ax_h.set_xlabel("control step")
    save_figure(fig, stem + "latents.png")

    def best(x, y):  # (lag, corr) of the largest |corr| over the lags
        lags, corrs = lagged_correlation(x, y, args.max_lag)
        i = int(np.nanargmax(np.abs(corrs))) if np.isfinite(corrs).any() else 0
        return int(lags[i]), float(corrs[i])

    rows = []
    for j, k in enumerate(shared):
        (lag, corr), (lag_d, corr_d) = best(latent[:, k], height), best(np.diff(latent[:, k]), np.diff(height))
        rows.append(
            {
                "dimension": f"v_c[{j}]",
                "latent_index": int(k),
                "best_lag": lag,
                "correlation": corr,
                "best_lag_of_changes": lag_d,
                "correlation_of_changes": corr_d,
            }
        )
    return rows


def coordination_data(trace, env):
    """Per joint-velocity arm of one episode's trace: (arm, commanded (steps, n), achieved (steps, n)) joint
    velocities, achieved read from the observation after each step, o_i = [q (n), dq/dt (n), eef pose (7)]."""
    task, layout = env.unwrapped, env.unwrapped.layout
    commanded = [task.commanded_joint_velocities(a) for a in trace["action"]]
    after = trace["obs"][1:] + [trace["final_obs"]]
    arms = []
    for i in [i for i, c in enumerate(commanded[0]) if c is not None]:
        agent, n = layout.agents[i], len(commanded[0][i])
        arms.append((i, np.array([c[i] for c in commanded]), np.array([obs[agent.obs][n : 2 * n] for obs in after])))
    return arms


def coordination_plot(module, checkpoint, env, args, path):
    """The first evaluation episode's commanded against achieved joint velocity: a panel per joint and arm."""
    [trace] = play(module, checkpoint, env, args, episodes=1)
    arms = coordination_data(trace, env)
    layout = env.unwrapped.layout
    n_joints = max(wanted.shape[1] for _, wanted, _ in arms)
    fig, axes = plt.subplots(
        len(arms), n_joints, figsize=(2.4 * n_joints, 2.6 * len(arms)), squeeze=False, layout="constrained"
    )
    for row, (i, wanted, achieved) in enumerate(arms):
        agent = layout.agents[i]
        for j in range(wanted.shape[1]):
            ax = axes[row, j]
            ax.scatter(wanted[:, j], achieved[:, j], s=4, alpha=0.5)
            lim = max(np.abs(wanted[:, j]).max(), np.abs(achieved[:, j]).max(), 1e-3) * 1.1
            ax.plot([-lim, lim], [-lim, lim], "k--", lw=0.6)
            ax.set_title(f"arm {i} ({agent.robot}), joint {j + 1}", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.supxlabel("commanded joint velocity (rad/s)")
    fig.supylabel("achieved joint velocity (rad/s)")
    save_figure(fig, path)
    return len(arms) * n_joints


def write_video(module, checkpoint, env_id, args, path):
    import cv2  # opencv ships with robosuite

    env = make_env(env_id, args.max_episode_steps, render_mode="rgb_array")
    seed = episode_seeds(module, checkpoint, args.seed, 1)[0]
    trace = run_episode(module.deterministic_policy(checkpoint, env, args.device), env, seed, frames=True)
    env.close()
    height, width = trace["frames"][0].shape[:2]
    with atomic_path(path, suffix=".tmp.mp4") as tmp:  # OpenCV picks the container from the name
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), envs.CONTROL_FREQ, (width, height))
        for frame in trace["frames"]:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()


def main(args: Args):
    """Run what the flags ask for; every check that can fail runs before anything is written."""
    analyses = args.sweep or args.mask or args.latents or args.coordination or args.video or args.lift_stats
    analyses = analyses or args.export is not None
    if args.sweep_tables:
        if analyses or args.baselines or args.checkpoints:
            raise ValueError("--sweep-tables reads earlier sweeps only: give it no checkpoint, analysis or --baselines")
        rows, labels = read_sweeps(args.sweep_tables)
        os.makedirs(args.out, exist_ok=True)
        write_sweep(rows, labels, args.episodes, args.out)
        print(open(os.path.join(args.out, "sweep.md")).read())
        return {"sweep": rows}
    if not (analyses or args.baselines):
        raise ValueError(
            "nothing to do: choose one or more of --sweep --mask --latents --coordination --video --lift-stats "
            "--export --baselines --sweep-tables"
        )
    if analyses and not args.checkpoints:
        raise ValueError("give at least one checkpoint (--baselines alone needs none, only --env)")
    if args.baselines and not args.checkpoints and args.env not in gym.registry:
        raise ValueError(f"--baselines without a checkpoint needs --env, one of {envs.TASK_IDS}; got {args.env!r}")
    if args.baselines and not args.baseline_seeds:
        raise ValueError("--baselines needs at least one --baseline-seeds")
    if args.episodes <= 0 or args.max_lag < 0 or args.torch_threads <= 0:
        raise ValueError(
            f"need --episodes > 0, --max-lag >= 0 and --torch-threads > 0, "
            f"got {args.episodes}, {args.max_lag}, {args.torch_threads}"
        )
    parse_ranges(args.force_ranges)
    torch.set_num_threads(args.torch_threads)
    loaded = [load(path, args.env) for path in args.checkpoints]
    tasks = {checkpoint["env_id"] for _, checkpoint in loaded} or {args.env}
    if len(tasks) > 1:
        raise ValueError(f"the checkpoints are for different tasks {sorted(tasks)}: evaluate one task at a time")
    env_id = tasks.pop()
    if env_id not in envs.TASK_IDS and (args.sweep or args.latents or args.coordination):
        raise ValueError(
            f"--sweep, --latents and --coordination need one of the project's tasks {envs.TASK_IDS}, not {env_id!r}"
        )
    for path, (module, checkpoint) in zip(args.checkpoints, loaded):
        if (args.mask or args.latents) and checkpoint["algorithm"] != "clas_sac":
            raise ValueError(f"--mask and --latents are CLAS-only: {path!r} is a {checkpoint['algorithm']} checkpoint")
    if (args.latents or args.lift_stats) and "lift" not in env_id:
        raise ValueError(f"--latents and --lift-stats follow the pot's height: a lift task, not {env_id!r}")
    labels = [checkpoint["args"]["exp_name"] for _, checkpoint in loaded]  # the script's name unless the run chose one
    if len(set(labels)) < len(labels):  # two runs of one experiment: name them by run
        labels = [f"{label} ({checkpoint['run_name']})" for label, (_, checkpoint) in zip(labels, loaded)]
    if len(set(labels)) < len(labels):  # two checkpoints of one run: and by step
        labels = [f"{label}, step {checkpoint['global_step']}" for label, (_, checkpoint) in zip(labels, loaded)]

    os.makedirs(args.out, exist_ok=True)
    results = {}
    if args.export is not None:
        os.makedirs(args.export, exist_ok=True)
        env = make_env(env_id)
        results["export"] = [export_agent(module, checkpoint, env, args.export) for module, checkpoint in loaded]
        env.close()
        print("wrote " + ", ".join(results["export"]))
    n_ranges = len(parse_ranges(args.force_ranges))
    total = (args.sweep * n_ranges * len(loaded) + args.mask * 2 * len(loaded)) * args.episodes
    total += len(args.baselines) * len(args.baseline_seeds) * args.episodes + args.lift_stats * len(loaded) * args.episodes
    with tqdm(total=total, desc="episodes", dynamic_ncols=True) as progress:
        if args.baselines:
            results["baselines"] = baselines(env_id, args, progress)
        if args.sweep:
            results["sweep"] = sweep(loaded, labels, env_id, args, progress)
        env = make_env(env_id, args.max_episode_steps)
        mask_rows, correlation_rows, lift_rows = [], [], []
        for (module, checkpoint), label in zip(loaded, labels):
            stem = os.path.join(args.out, "" if len(loaded) == 1 else f"{label.replace(' ', '_')}_")
            if args.mask:
                mask_rows += mask_ablation(module, checkpoint, label, env, args, progress)
            if args.lift_stats:
                lift_rows.append(lift_stats(module, checkpoint, label, env, args, progress))
            if args.latents:
                rows = latent_analysis(module, checkpoint, env, args, stem)
                correlation_rows += [{"checkpoint": label, **row} for row in rows]
            if args.coordination:
                results.setdefault("coordination_panels", []).append(
                    coordination_plot(module, checkpoint, env, args, stem + "coordination.png")
                )
            if args.video:
                write_video(module, checkpoint, env_id, args, stem + "episode.mp4")
        env.close()
    if args.mask:
        write_table(os.path.join(args.out, "mask"), mask_rows)
        results["mask"] = mask_rows
    if args.lift_stats:
        write_table(os.path.join(args.out, "lift_stats"), lift_rows)
        results["lift_stats"] = lift_rows
    if args.latents:
        # columns: the rows' keys, checkpoint first
        write_table(os.path.join(args.out, "latent_correlation"), correlation_rows)
        results["latents"] = correlation_rows
    for name in ("baselines", "sweep", "mask", "lift_stats", "latent_correlation"):
        if os.path.exists(os.path.join(args.out, name + ".md")):
            print(open(os.path.join(args.out, name + ".md")).read())
    return results


if __name__ == "__main__":
    main(tyro.cli(Args))
