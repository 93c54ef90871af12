"""Speed of the project, measured side by side in one process and printed as Markdown tables.

    python speed.py            # every table: env, update, train
    python speed.py --quick    # fewer and shorter repetitions
    python speed.py --tables update --updates 400

(a) `env`: env steps/s of each task (lean step, robosuite's step, raw physics). (b) `update`: sac_single.py's SAC
update (the skeleton every algorithm script repeats), timed in the script's own `main` on a stand-in env with
dual-arm-lift's spaces: the update's time, torch.compile of its networks, its twin critics batched, a profile and the
FLOP bound. (c) `train`: training steps/s of every algorithm script's own `main`, and its FLOP per update step.
Variants are interleaved and summarised by their median: compare ratios within one run, never numbers across runs.
"""

import contextlib
import copy
import importlib
import os
import tempfile
import time
from dataclasses import dataclass, replace
from typing import Literal
from unittest import mock

os.environ.setdefault("TQDM_DISABLE", "1")  # the scripts' progress bars; read when tqdm is imported

import gymnasium as gym
import mujoco
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.flop_counter import FlopCounterMode

import envs
import sac_single
from results_io import ALGORITHMS, read_scalars

TABLES = ("env", "update", "train")
MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")


@dataclass
class Args:
    quick: bool = False
    """fewer and shorter repetitions: env 3 x 100 steps, 60 update rounds, 300 training steps, no torch.compile row"""
    tables: tuple[Literal["env", "update", "train"], ...] = TABLES
    """which tables to measure"""
    tasks: tuple[str, ...] = envs.TASK_IDS
    """tasks of the env table"""
    env_steps: int | None = None
    """env table: steps per block (None: 200, --quick 100)"""
    env_blocks: int | None = None
    """env table: blocks, the median is reported (None: 5, --quick 3)"""
    updates: int | None = None
    """update table: rounds of each variant, 2 env steps each, over 4 runs of sac_single.py's main (None: 200,
    --quick 60)"""
    train_steps: int | None = None
    """train table: steps timed after learning starts, per script (None: 1500, --quick 300)"""
    num_envs: tuple[int, ...] = (1,)
    """train table: the scripts' --num-envs values to time at one update per step (2 and more: one subprocess each)"""
    algorithms: tuple[str, ...] = ALGORITHMS
    """train table: the algorithm scripts to time, by name without .py"""
    learning_starts: int | None = None
    """train table: random-action steps before the updates (LASER's and CLAS's --warmup-steps; None: 1000, --quick 500)"""
    compile: bool | None = None
    """update table: also time the networks under torch.compile (None: yes, except with --quick)"""
    profile_rows: int = 12
    """update table: rows of the profiler's op table"""
    torch_threads: int = 1
    """CPU threads for torch, as the scripts' --torch-threads"""
    seed: int = 1
    """seed of the update table's networks and of the training runs"""
    train_task: str = "dual-arm-lift"
    """train table: the task of the training runs (any of envs.TASK_IDS, e.g. four-arm-lift)"""


def defaults(args):
    """Fill the None fields from --quick; SystemExit naming an unknown --algorithms or --train-task value."""
    for algorithm in args.algorithms:
        if algorithm not in ALGORITHMS:
            raise SystemExit(f"speed.py: unknown --algorithms value {algorithm!r}; valid: {', '.join(ALGORITHMS)}")
    if args.train_task not in envs.TASK_IDS:
        raise SystemExit(f"speed.py: unknown --train-task {args.train_task!r}; valid: {', '.join(envs.TASK_IDS)}")
    quick = args.quick
    return replace(
        args,
        env_steps=args.env_steps or (100 if quick else 200),
        env_blocks=args.env_blocks or (3 if quick else 5),
        updates=args.updates or (60 if quick else 200),
        train_steps=args.train_steps or (300 if quick else 1500),
        learning_starts=args.learning_starts or (500 if quick else 1000),
        compile=(not quick) if args.compile is None else args.compile,
    )


def markdown(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows])


# (a) env steps/s ---------------------------------------------------------------------------------


def steps_per_second(step, reset, steps=200, blocks=5):
    """Median steps/s of `step()` over `blocks` runs of `steps` steps (the resets not timed)."""
    rates = []
    for _ in range(blocks):
        reset()
        start = time.perf_counter()
        for _ in range(steps):
            step()
        rates.append(steps / (time.perf_counter() - start))
    return float(np.median(rates))


def env_table(args):
    rng = np.random.default_rng(args.seed)
    rows = []
    for task in args.tasks:
        rates = []
        for lean in (True, False):
            env = gym.make(task, lean=lean).unwrapped
            rates.append(
                steps_per_second(
                    lambda: env.step(rng.uniform(-1, 1, env.action_space.shape)), env.reset, args.env_steps, args.env_blocks
                )
            )
            if lean:
                env.close()
        model, data = env.sim_env.sim.model._model, env.sim_env.sim.data._data
        physics = steps_per_second(
            lambda: [mujoco.mj_step(model, data) for _ in range(env.substeps)], env.reset, args.env_steps, args.env_blocks
        )
        env.close()
        rows.append(
            [
                task,
                f"{rates[0]:.0f}",
                f"{rates[1]:.0f}",
                f"{physics:.0f}",
                f"{rates[0] / rates[1]:.2f}x",
                f"{physics / rates[0]:.2f}x",
            ]
        )
        print(f"  {task} done", flush=True)
    return markdown(
        ["task", "lean step", "robosuite step", "raw physics", "lean / robosuite", "lean cost / physics cost"], rows
    )


# (b) the SAC update ------------------------------------------------------------------------------
# sac_single.py's update, timed in its own `main`: short runs on a stand-in env with dual-arm-lift's spaces, whose step
# costs microseconds and records when it is called. The time from one of its steps to the next is the script's loop:
# storing the transition, the step's update, choosing the next action.

UPDATE_TASK = "dual-arm-lift"  # the update table's sizes: obs 49, action 14
UPDATE_BLOCKS = 4  # runs per variant, the variants' runs interleaved
UPDATE_WARMUP = 5  # untimed rounds of updates at the start of each run (first calls, torch.compile's compilation)
UPDATE_LEARNING_STARTS = 300  # random-action steps before a run's first update
# robosuite's SAC benchmark (shared/reference/README.md): 1,000 updates per 2,500 steps, batch 128, its learning rates;
# the scripts' defaults
BENCHMARK_SCHEDULE = dict(
    train_frequency=5,
    gradient_steps=2,
    batch_size=128,
    policy_frequency=1,
    target_network_frequency=5,
    policy_lr=1e-3,
    q_lr=5e-4,
)
# SAC's one update per step (Haarnoja et al. 2018, Table 1; CleanRL's actor delayed to every second update): what the
# update table and the train table's env columns time, one flag set away from the defaults
PER_STEP = dict(
    train_frequency=1,
    gradient_steps=1,
    batch_size=256,
    policy_frequency=2,
    target_network_frequency=1,
    policy_lr=3e-4,
    q_lr=3e-4,
)


class StandIn(gym.Env):
    """A task's observation and action spaces with nothing behind them: a step costs microseconds and returns a
    standard normal observation, reward 0, never done (the registration's time limit truncates). A run of a
    script's `main` on it is the script's own loop, acting and update. It records the time of each of its steps
    (`times`), and calls `StandIn.hook(number of steps so far)` at each step when one is set."""

    metadata = {"render_modes": []}
    hook = None
    last = None  # the newest instance: `main` builds its environment itself

    def __init__(self, obs_dim, act_dim):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)
        self.times = []
        StandIn.last = self

    def _observe(self):
        return self.np_random.standard_normal(self.observation_space.shape).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._observe(), {}

    def step(self, action):
        self.times.append(time.perf_counter())
        if StandIn.hook is not None:
            StandIn.hook(len(self.times))
        return self._observe(), 0.0, False, False, {}


def stand_in_id(obs_dim, act_dim):
    """The gymnasium id of a StandIn of these sizes, with the tasks' 500-step time limit (registered on first use)."""
    env_id = f"speed-stand-in-{obs_dim}x{act_dim}"
    if env_id not in gym.registry:
        kwargs = {"obs_dim": obs_dim, "act_dim": act_dim}
        gym.register(id=env_id, entry_point=StandIn, kwargs=kwargs, max_episode_steps=envs.HORIZON)
    return env_id


@contextlib.contextmanager
def compiled_networks(module):
    """While the block runs, every Actor and SoftQNetwork that `module` builds is compiled (nn.Module.compile)."""

    def compiled(network):
        class Compiled(network):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                self.compile()

        return Compiled

    with (
        mock.patch.object(module, "Actor", compiled(module.Actor)),
        mock.patch.object(module, "SoftQNetwork", compiled(module.SoftQNetwork)),
    ):
        yield


def round_times(env_id, args, runs_dir, rounds, warmup=UPDATE_WARMUP, profiler=None, **overrides):
    """(seconds of each of `rounds` rounds, seconds of the `warmup` rounds before them) of a run of sac_single.main on
    the stand-in `env_id`, at one update per step (PER_STEP: batch 256; 256x256 networks) unless `overrides`.
    A round is --policy-frequency steps: each step's critic update, then the actor and temperature updates at the
    last one. The timed rounds follow `warmup` rounds of updates; `profiler` (torch.profiler) records them alone."""
    frequency, starts = PER_STEP["policy_frequency"], UPDATE_LEARNING_STARTS
    first = starts + 1 + warmup * frequency  # the step after which the first timed round's first update runs
    total = first + rounds * frequency  # the last round ends at this step (its own update is not timed)
    module, run = run_args("sac_single", args, runs_dir, total, starts, env=env_id, **overrides)

    def hook(steps):
        if steps == first:
            profiler.start()
        elif steps == total:
            profiler.stop()

    StandIn.hook = None if profiler is None else hook
    try:
        module.main(run)
    finally:
        StandIn.hook = None
    times = StandIn.last.times  # times[k - 1]: when step k began; step k's update runs before step k + 1
    timed = [times[k + frequency - 1] - times[k - 1] for k in range(first, total, frequency)]
    return timed, times[first - 1] - times[starts]


def critic_loss(q_values, target):
    """sac_single.py's critic loss of a (2, batch, 1) pair of Q-value columns."""
    return sum(sac_single.critic_losses(q_values[0].view(-1), q_values[1].view(-1), target))


class VmapCritics:
    """Both critics as one call, vmapped over their stacked parameters (torch.func)."""

    def __init__(self, qf1, qf2):
        self.params, self.buffers = torch.func.stack_module_state([qf1, qf2])
        base = copy.deepcopy(qf1).to("meta")
        self.call = torch.vmap(lambda p, b, x, a: torch.func.functional_call(base, (p, b), (x, a)), in_dims=(0, 0, None, None))

    def __call__(self, x, a):
        return self.call(self.params, self.buffers, x, a)  # (2, batch, 1)


class StackedCritics(nn.Module):
    """Both critics' layers stacked, weights (2, in, out), evaluated with batched matmuls."""

    def __init__(self, qf1, qf2):
        super().__init__()
        layers = [(qf1.fc1, qf2.fc1), (qf1.fc2, qf2.fc2), (qf1.fc3, qf2.fc3)]
        self.weights = nn.ParameterList(torch.stack([a.weight.t(), b.weight.t()]).detach().contiguous() for a, b in layers)
        self.biases = nn.ParameterList(torch.stack([a.bias, b.bias]).unsqueeze(1).detach().clone() for a, b in layers)

    def forward(self, x, a):
        h = torch.cat([x, a], 1).expand(2, -1, -1)
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(bias, h, weight)
            h = F.relu(h) if i < len(self.weights) - 1 else h
        return h  # (2, batch, 1)


def timed_rounds(functions, rounds, warmup=3):
    """Median seconds of each function, the functions called in turn each round."""
    times = {name: [] for name in functions}
    for i in range(warmup + rounds):
        for name, function in functions.items():
            start = time.perf_counter()
            function()
            if i >= warmup:
                times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t)) for name, t in times.items()}


def update_table(args):
    task = gym.make(UPDATE_TASK)
    obs_dim, act_dim = task.observation_space.shape[0], task.action_space.shape[0]
    task.close()
    env_id, frequency, hidden = stand_in_id(obs_dim, act_dim), PER_STEP["policy_frequency"], sac_single.Args.hidden_dim
    batch = PER_STEP["batch_size"]
    acting, scripts, compiled = (
        "the loop and acting, no update (`--train-frequency 1000000000`)",
        "the loop, acting and the update (the scripts)",
        "the same, the networks under torch.compile",
    )
    variants = {acting: (contextlib.nullcontext, {"train_frequency": 10**9}), scripts: (contextlib.nullcontext, {})}
    if args.compile:
        variants[compiled] = (lambda: compiled_networks(sac_single), {})
    per_block = -(-args.updates // UPDATE_BLOCKS)
    times, warmups = {name: [] for name in variants}, {name: [] for name in variants}
    out = []
    with tempfile.TemporaryDirectory() as runs_dir:
        for _ in range(UPDATE_BLOCKS):
            for name, (context, overrides) in variants.items():
                with context():
                    timed, warmup = round_times(env_id, args, runs_dir, per_block, **overrides)
                times[name] += timed
                warmups[name].append(warmup)
        medians = {name: float(np.median(t)) for name, t in times.items()}
        update = {name: medians[name] - medians[acting] for name in variants if name != acting}
        rows = [
            [
                name,
                f"{t / frequency * 1e3:.2f}",
                f"{t * 1e3:.2f}",
                "" if name == acting else f"{update[name] / frequency * 1e3:.2f}",
                "" if name == acting else f"{update[scripts] / update[name]:.2f}x",
            ]
            for name, t in medians.items()
        ]
        out.append(
            f"sac_single.py's own `main` on a stand-in env with {UPDATE_TASK}'s spaces (obs {obs_dim}, action {act_dim}; "
            f"a step costs microseconds), one update per step: batch {batch}, hidden {hidden} "
            f"(PER_STEP). Median of {UPDATE_BLOCKS * per_block} rounds ({UPDATE_BLOCKS} runs of each variant, "
            f"interleaved, each after {UPDATE_WARMUP} untimed rounds of updates); one round = {frequency} env steps: "
            f"a critic update at each, then {frequency} actor and temperature updates. The update's time is the "
            f"round's minus that of the loop without updates. torch {torch.__version__}, "
            f"{torch.get_num_threads()} thread(s).\n"
        )
        out.append(
            markdown(
                [
                    "sac_single.py's main, on the stand-in",
                    "ms per env step",
                    f"ms per {frequency} steps",
                    "the update, ms per env step",
                    "speed-up vs the scripts' update",
                ],
                rows,
            )
        )
        if args.compile:
            out.append(
                f"\ntorch.compile: the {UPDATE_WARMUP} untimed rounds of its first run (compilation) took "
                f"{warmups[compiled][0]:.1f} s, {warmups[scripts][0]:.1f} s without it."
            )

        # the twin critics as one batched module: the critic step's forward and backward alone
        torch.manual_seed(args.seed)
        space = StandIn(obs_dim, act_dim)
        qf1, qf2 = sac_single.SoftQNetwork(space, hidden), sac_single.SoftQNetwork(space, hidden)
        vmapped, stacked = VmapCritics(qf1, qf2), StackedCritics(qf1, qf2)
        obs, actions = torch.randn(batch, obs_dim), torch.rand(batch, act_dim) * 2 - 1
        target = torch.randn(batch)
        critic_functions = {
            "two SoftQNetworks (the scripts)": lambda: critic_loss(
                torch.stack([qf1(obs, actions), qf2(obs, actions)]), target
            ).backward(),
            "vmapped, stacked parameters (torch.func)": lambda: critic_loss(vmapped(obs, actions), target).backward(),
            "stacked weights, batched matmul (baddbmm)": lambda: critic_loss(stacked(obs, actions), target).backward(),
        }
        medians = timed_rounds(critic_functions, 3 * args.updates)
        separate = medians["two SoftQNetworks (the scripts)"]
        out.append(
            "\nThe twin critics batched into one module: the critic loss's forward and backward alone, "
            f"median of {3 * args.updates} rounds.\n"
        )
        out.append(
            markdown(
                ["critics", "ms", "speed-up vs two modules"],
                [[name, f"{t * 1e3:.3f}", f"{separate / t:.2f}x"] for name, t in medians.items()],
            )
        )
        out.append("\n" + profile(env_id, args, runs_dir, max(10, args.updates // 4), args.profile_rows))
    return "\n".join(out)


def profile(env_id, args, runs_dir, rounds, rows):
    """Where the time of sac_single.py's training step goes (torch.profiler, its main on the stand-in), and its
    FLOP bound."""
    frequency = PER_STEP["policy_frequency"]
    # the arithmetic of a step of the script's own main, its update and the action: counted exactly over updates 11-30
    # (no logging step among them), so a few suffice
    flops_per_step = flops_per_update_step("sac_single", args, runs_dir, starts=10, steps=10, env=env_id)
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    sgemm_s = timed_rounds({"mm": lambda: [torch.mm(a, b) for _ in range(20)]}, 50)["mm"] / 20
    sgemm_rate = 2 * 256**3 / sgemm_s

    prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
    timed, _ = round_times(env_id, args, runs_dir, rounds, profiler=prof)  # started and stopped around the timed rounds
    wall = sum(timed)
    events = prof.key_averages()
    ops = [e for e in events if e.key.startswith("aten::")]
    total_ops = sum(e.self_cpu_time_total for e in ops) / 1e6
    matmul = sum(e.self_cpu_time_total for e in ops if e.key in MATMUL_OPS) / 1e6
    adam = sum(e.self_cpu_time_total for e in ops if "adam" in e.key) / 1e6
    steps = rounds * frequency
    parts = [
        ("matmuls (mm, addmm)", matmul),
        ("Adam (fused kernel)", adam),
        ("other tensor ops (elementwise, reductions, copies, indexing)", total_ops - matmul - adam),
        (
            "outside tensor ops (Python: the loop and the update, autograd engine, dispatch, profiler overhead)",
            wall - total_ops,
        ),
    ]
    table = markdown(
        ["where a training step's time goes", "ms per env step", "share"],
        [[name, f"{s / steps * 1e3:.2f}", f"{s / wall:.0%}"] for name, s in parts]
        + [["total (under the profiler)", f"{wall / steps * 1e3:.2f}", "100%"]],
    )
    top = events.table(sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=40)
    return (
        f"Profile of {rounds} rounds of sac_single.py's main on the stand-in (torch.profiler, CPU; times inflated by "
        f"the profiler; the stand-in's step is part of the loop):\n\n{table}\n\nFLOP bound: a step with its update does "
        f"{flops_per_step / 1e6:.0f} MFLOP of matmuls (torch.utils.flop_counter in the script's main, choosing the "
        f"action included); at the {sgemm_rate / 1e9:.0f} GFLOP/s of a 256x256x256 sgemm timed now on this core that "
        f"is {flops_per_step / sgemm_rate * 1e3:.2f} ms per env step.\n\nTop ops by self time:\n\n```\n{top}```"
    )


# (c) training steps/s of the scripts -------------------------------------------------------------


def run_args(algorithm, args, runs_dir, total, learning_starts, **overrides):
    """(module, Args) of a run of `algorithm` on --train-task (or `overrides`' env), evaluation off, learning (LASER,
    CLAS: SAC) after `learning_starts`, at one update per step (PER_STEP) unless `overrides`."""
    module = importlib.import_module(algorithm)
    starts = "warmup_steps" if "warmup_steps" in module.Args.__dataclass_fields__ else "learning_starts"
    fields = PER_STEP | {
        "env": args.train_task,
        "seed": args.seed,
        "total_timesteps": total,
        "buffer_size": total + 1,
        "eval_frequency": 0,
        "runs_dir": runs_dir,
        "torch_threads": args.torch_threads,
        starts: learning_starts,
    }
    return module, module.Args(**(fields | overrides))


def training_sps(algorithm, args, runs_dir, **overrides):
    """Steps/s of one short training run on --train-task, from the wall times TensorBoard records
    with `charts/SPS` (every 100 steps), over the steps after the first 100 of learning."""
    first = -(-(args.learning_starts + 100) // 100) * 100  # a step that logs charts/SPS
    total = first + -(-args.train_steps // 100) * 100
    module, run = run_args(algorithm, args, runs_dir, total, args.learning_starts, **overrides)
    run_dir = module.main(run)
    wall = {event.step: event.wall_time for event in read_scalars(run_dir)["charts/SPS"]}
    return (total - first) / (wall[total] - wall[first])


def flops_per_update_step(algorithm, args, runs_dir, starts=300, steps=100, **overrides):
    """Arithmetic (FLOP, torch.utils.flop_counter) of one environment step with one update (F = G = 1, the
    scripts' own code): the difference between runs of `starts` + `steps` and `starts` + 2 `steps` steps,
    over `steps`. It includes choosing the action (a batch of one: under 1% of the update)."""
    counts = []
    for total in (starts + steps, starts + 2 * steps):
        module, run = run_args(algorithm, args, runs_dir, total, starts, **overrides)
        with FlopCounterMode(display=False) as flops:
            module.main(run)
        counts.append(flops.get_total_flops())
    return (counts[1] - counts[0]) / steps


def train_table(args):
    rows = []
    with tempfile.TemporaryDirectory() as runs_dir:
        for algorithm in args.algorithms:
            sps = [training_sps(algorithm, args, runs_dir, num_envs=n) for n in args.num_envs]
            bench_sps = training_sps(algorithm, args, runs_dir, **BENCHMARK_SCHEDULE)
            idle_sps = training_sps(algorithm, args, runs_dir, train_frequency=10**9)  # acting, no update
            flops = flops_per_update_step(algorithm, args, runs_dir)
            update_s = 1 / sps[0] - 1 / idle_sps
            ratios = [f"{s / sps[0]:.2f}x" for s in sps[1:]]
            rows.append(
                [
                    f"`{algorithm}.py`",
                    *(f"{s:.1f}" for s in sps),
                    *ratios,
                    f"{bench_sps:.1f}",
                    f"{bench_sps / sps[0]:.2f}x",
                    f"{1e3 / sps[0]:.1f}",
                    f"{update_s * 1e3:.1f}",
                    f"{flops / 1e9:.2f}",
                    f"{flops / update_s / 1e9:.0f}",
                ]
            )
            print(f"  {algorithm} done", flush=True)
    n = args.num_envs
    header = [
        "script",
        *(f"steps/s, {k} env{'s' * (k > 1)}" for k in n),
        *(f"{k} vs {n[0]}" for k in n[1:]),
        "steps/s, benchmark schedule",
        f"benchmark vs {n[0]} env{'s' * (n[0] > 1)}",
        f"ms per step at {n[0]} env{'s' * (n[0] > 1)} (env step + action + update)",
        "ms per update",
        "GFLOP per update",
        "GFLOP/s in the update",
    ]
    return (
        f"{args.train_task}, {args.learning_starts} random-action steps (LASER and CLAS: warm-up, their latent model "
        f"training), then {args.train_steps} steps timed after the first 100; evaluation off, {args.torch_threads} "
        "torch thread(s). The env columns: one update per environment step at every --num-envs, batch 256. "
        "The benchmark schedule: one environment, robosuite's SAC benchmark's 2 updates after every 5th step, "
        "batch 128 (`--train-frequency 5 --gradient-steps 2 --batch-size 128`). ms per update: the time per step "
        "minus that of a run that acts but never updates (`--train-frequency 1000000000`). GFLOP per update: the "
        "arithmetic of one step with one update, batch 256, counted with torch's FlopCounterMode in the script's "
        "own code (the latent model's update included; choosing the action, under 1%, too); over the update's "
        "time it gives the rate the update computes at.\n\n" + markdown(header, rows)
    )


def main(args):
    args = defaults(args)
    torch.set_num_threads(args.torch_threads)
    print(
        f"# speed.py{' --quick' if args.quick else ''}: torch {torch.__version__}, MuJoCo {mujoco.__version__}, "
        f"{os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f} at the start\n",
        flush=True,
    )
    titles = {"env": "## (a) env steps/s", "update": "## (b) the SAC update", "train": "## (c) training steps/s"}
    functions = {"env": env_table, "update": update_table, "train": train_table}
    for table in TABLES:
        if table in args.tables:
            start = time.perf_counter()
            print(titles[table], flush=True)
            result = functions[table](args)
            print(f"\n{result}\n\n({time.perf_counter() - start:.0f} s; load average {os.getloadavg()[0]:.2f})\n", flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
