"""Speed of the project, measured side by side in one process and printed as Markdown tables.

    python speed.py            # every table: env, update, train
    python speed.py --quick    # fewer and shorter repetitions
    python speed.py --tables update --updates 400

(a) `env`: env steps/s of each task (lean step, robosuite's step, raw physics). (b) `update`: sac_single.py's SAC
update, built from its own loss functions, against the plain CleanRL-style update it replaced. (c) `train`: training
steps/s of every algorithm script's own `main`, and its FLOP per update step. Variants are interleaved and summarised by
their median: compare ratios within one run, never numbers across runs.
"""

import copy
import os
import tempfile
import time
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import Literal

os.environ.setdefault("TQDM_DISABLE", "1")  # the scripts' progress bars; read when tqdm is imported

import gymnasium as gym
import mujoco
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
import tyro
from torch.utils.flop_counter import FlopCounterMode

import envs
import sac_single
from benchmark import available_algorithms
from plot import read_scalars

ALGORITHMS = tuple(available_algorithms())  # the scripts that define a module-level ALGORITHM
TABLES = ("env", "update", "train")
MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")


@dataclass
class Args:
    quick: bool = False
    """fewer and shorter repetitions: env 3 x 100 steps, 60 updates, 300 training steps, no torch.compile row"""
    tables: tuple[Literal["env", "update", "train"], ...] = TABLES
    """which tables to measure"""
    tasks: tuple[str, ...] = envs.TASK_IDS
    """tasks of the env table"""
    env_steps: int | None = None
    """env table: steps per block (None: 200, --quick 100)"""
    env_blocks: int | None = None
    """env table: blocks, the median is reported (None: 5, --quick 3)"""
    updates: int | None = None
    """update table: rounds; each round runs every variant for 2 env steps' updates (None: 200, --quick 60)"""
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
# The lean update is sac_single.py's own loss functions in its loop's order (the loop is main's, so it is written out
# here). The plain variants are a frozen baseline: the update as sac_single.py had it at commit c5e057a8c26f, just
# before the lean update landed (d2b33381a217): CleanRL's checked Normal, trainable critics in the actor step, a second
# actor pass for the temperature loss, for-loop Adam.


def validated_get_action(actor, x):
    """sac_single.Actor.get_action as CleanRL writes it: torch's default argument checks in Normal (frozen baseline)."""
    mean, log_std = actor(x)
    std = log_std.exp()
    normal = torch.distributions.Normal(mean, std, validate_args=True)
    x_t = normal.rsample()
    y_t = torch.tanh(x_t)
    action = y_t * actor.action_scale + actor.action_bias
    log_prob = normal.log_prob(x_t) - torch.log(actor.action_scale * (1 - y_t.pow(2)) + 1e-6)
    log_prob = log_prob.sum(1, keepdim=True)
    mean = torch.tanh(mean) * actor.action_scale + actor.action_bias
    return action, log_prob, mean


def make_learner(env, seed=1, fused=True, hidden_dim=256, buffer_size=10_000):
    """sac_single.py's networks, optimizers and temperature for `env`'s sizes, and a buffer of random
    transitions; the same seed gives identical learners."""
    torch.manual_seed(seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor = sac_single.Actor(env, hidden_dim)
    qf1, qf2 = sac_single.SoftQNetwork(env, hidden_dim), sac_single.SoftQNetwork(env, hidden_dim)
    qf1_target, qf2_target = copy.deepcopy(qf1), copy.deepcopy(qf2)
    log_alpha = torch.zeros(1, requires_grad=True)
    rb = sac_single.ReplayBuffer(buffer_size, obs_dim, act_dim, "cpu")
    for name in ("observations", "next_observations", "rewards"):
        getattr(rb, name).normal_()
    rb.actions.uniform_(-1, 1)
    rb.pos, rb.full = 0, True
    return SimpleNamespace(
        actor=actor,
        qf1=qf1,
        qf2=qf2,
        qf1_target=qf1_target,
        qf2_target=qf2_target,
        rb=rb,
        q_optimizer=optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=3e-4, fused=fused),
        actor_optimizer=optim.Adam(list(actor.parameters()), lr=3e-4, fused=fused),
        a_optimizer=optim.Adam([log_alpha], lr=3e-4, fused=fused),
        log_alpha=log_alpha,
        alpha=log_alpha.exp().detach(),
        target_entropy=-float(act_dim),
    )


def sac_update(
    learner,
    global_step,
    freeze_critics=True,
    reuse_log_pi=True,
    validate_args=False,
    batch_size=256,
    gamma=0.99,
    tau=0.005,
    policy_frequency=2,
):
    """One step's update of sac_single.py: its loss functions, called in its loop's order.

    The defaults are the scripts' update; `freeze_critics=False, reuse_log_pi=False,
    validate_args=True` and a learner with `fused=False` give the plain, CleanRL-style update
    they replaced (the frozen baseline above). Returns the last losses and the log-probs the
    temperature loss used.
    """
    L = learner
    get_action = validated_get_action if validate_args else sac_single.Actor.get_action
    data = L.rb.sample(batch_size)
    with torch.no_grad():
        next_state_actions, next_state_log_pi, _ = get_action(L.actor, data.next_observations)
        qf1_next_target = L.qf1_target(data.next_observations, next_state_actions)
        qf2_next_target = L.qf2_target(data.next_observations, next_state_actions)
        next_q_value = sac_single.soft_bellman_target(
            data.rewards, data.terminations, qf1_next_target, qf2_next_target, next_state_log_pi, L.alpha, gamma
        )

    qf1_a_values = L.qf1(data.observations, data.actions).view(-1)
    qf2_a_values = L.qf2(data.observations, data.actions).view(-1)
    qf1_loss, qf2_loss = sac_single.critic_losses(qf1_a_values, qf2_a_values, next_q_value)
    qf_loss = qf1_loss + qf2_loss
    L.q_optimizer.zero_grad()
    qf_loss.backward()
    L.q_optimizer.step()

    out = {"qf_loss": qf_loss.detach()}
    if global_step % policy_frequency == 0:
        if freeze_critics:
            L.qf1.requires_grad_(False)
            L.qf2.requires_grad_(False)
        for _ in range(policy_frequency):
            pi, log_pi, _ = get_action(L.actor, data.observations)
            actor_loss = sac_single.policy_loss(log_pi, L.qf1(data.observations, pi), L.qf2(data.observations, pi), L.alpha)
            L.actor_optimizer.zero_grad()
            actor_loss.backward()
            L.actor_optimizer.step()

            if not reuse_log_pi:  # CleanRL: a second forward pass of the updated actor
                with torch.no_grad():
                    _, log_pi, _ = get_action(L.actor, data.observations)
            alpha_loss = sac_single.temperature_loss(L.log_alpha, log_pi, L.target_entropy)
            L.a_optimizer.zero_grad()
            alpha_loss.backward()
            L.a_optimizer.step()
            L.alpha = L.log_alpha.exp().detach()
        if freeze_critics:
            L.qf1.requires_grad_(True)
            L.qf2.requires_grad_(True)
        out.update(actor_loss=actor_loss.detach(), alpha_loss=alpha_loss.detach(), alpha_log_pi=log_pi.detach())

    sac_single.polyak_update(L.qf1, L.qf1_target, tau)
    sac_single.polyak_update(L.qf2, L.qf2_target, tau)
    return out


PLAIN = dict(fused=False, freeze_critics=False, reuse_log_pi=False, validate_args=True)
LEAN = dict(fused=True, freeze_critics=True, reuse_log_pi=True, validate_args=False)
VARIANTS = {  # name: settings; every variant is the plain update with the listed changes
    "plain (CleanRL-style)": PLAIN,
    "+ no Normal argument checks": {**PLAIN, "validate_args": False},
    "+ frozen critics in the actor step": {**PLAIN, "freeze_critics": True},
    "+ temperature on the actor step's log-prob": {**PLAIN, "reuse_log_pi": True},
    "+ fused Adam": {**PLAIN, "fused": True},
    "lean: all four (the scripts' update)": LEAN,
}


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


def critic_loss(q_values, target):
    """sac_single.py's critic loss of a (2, batch, 1) pair of Q-value columns."""
    return sum(sac_single.critic_losses(q_values[0].view(-1), q_values[1].view(-1), target))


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
    env = gym.make("dual-arm-lift")
    policy_frequency, out = 2, []
    learners = {name: make_learner(env, args.seed, fused=settings["fused"]) for name, settings in VARIANTS.items()}

    def cycle(name, settings):
        flags = {k: v for k, v in settings.items() if k != "fused"}
        return lambda: [sac_update(learners[name], step, **flags) for step in range(policy_frequency)]

    functions = {name: cycle(name, settings) for name, settings in VARIANTS.items()}
    if args.compile:
        learners["lean + torch.compile of the networks"] = compiled = make_learner(env, args.seed)
        for module in (compiled.actor, compiled.qf1, compiled.qf2, compiled.qf1_target, compiled.qf2_target):
            module.compile()
        start = time.perf_counter()
        functions["lean + torch.compile of the networks"] = cycle("lean + torch.compile of the networks", LEAN)
        for _ in range(3):
            functions["lean + torch.compile of the networks"]()
        compile_s = time.perf_counter() - start
    medians = timed_rounds(functions, args.updates)
    plain = medians["plain (CleanRL-style)"]
    rows = [[name, f"{t / policy_frequency * 1e3:.2f}", f"{t * 1e3:.2f}", f"{plain / t:.2f}x"] for name, t in medians.items()]
    out.append(
        f"Median of {args.updates} rounds; one round = {policy_frequency} env steps' updates (a critic step each, "
        f"then {policy_frequency} actor and temperature steps), obs {env.observation_space.shape[0]}, "
        f"action {env.action_space.shape[0]}, batch 256, hidden 256, torch {torch.__version__}, "
        f"{torch.get_num_threads()} thread(s).\n"
    )
    out.append(markdown(["update", "ms per env step", f"ms per {policy_frequency} steps", "speed-up vs plain"], rows))
    if args.compile:
        out.append(f"\ntorch.compile: first {3} rounds (compilation) took {compile_s:.1f} s.")

    # the twin critics as one batched module: the critic step's forward and backward alone
    learner = learners["lean: all four (the scripts' update)"]
    qf1, qf2 = copy.deepcopy(learner.qf1), copy.deepcopy(learner.qf2)
    vmapped, stacked = VmapCritics(qf1, qf2), StackedCritics(qf1, qf2)
    data = learner.rb.sample(256)
    target = data.rewards.flatten()
    obs, actions = data.observations, data.actions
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

    out.append(
        "\n"
        + profile(
            learner,
            functions["lean: all four (the scripts' update)"],
            max(10, args.updates // 4),
            policy_frequency,
            args.profile_rows,
        )
    )
    env.close()
    return "\n".join(out)


def profile(learner, cycle, rounds, policy_frequency, rows):
    """Where the lean update's time goes (torch.profiler), and its FLOP bound."""
    with FlopCounterMode(display=False) as flops:
        cycle()
    flops_per_step = flops.get_total_flops() / policy_frequency
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    sgemm_s = timed_rounds({"mm": lambda: [torch.mm(a, b) for _ in range(20)]}, 50)["mm"] / 20
    sgemm_rate = 2 * 256**3 / sgemm_s

    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        for _ in range(rounds):
            cycle()
        wall = time.perf_counter() - start
    events = prof.key_averages()
    ops = [e for e in events if e.key.startswith("aten::")]
    total_ops = sum(e.self_cpu_time_total for e in ops) / 1e6
    matmul = sum(e.self_cpu_time_total for e in ops if e.key in MATMUL_OPS) / 1e6
    adam = sum(e.self_cpu_time_total for e in ops if "adam" in e.key) / 1e6
    steps = rounds * policy_frequency
    parts = [
        ("matmuls (mm, addmm)", matmul),
        ("Adam (fused kernel)", adam),
        ("other tensor ops (elementwise, reductions, copies, indexing)", total_ops - matmul - adam),
        ("outside tensor ops (Python, autograd engine, dispatch, profiler overhead)", wall - total_ops),
    ]
    table = markdown(
        ["where the lean update's time goes", "ms per env step", "share"],
        [[name, f"{s / steps * 1e3:.2f}", f"{s / wall:.0%}"] for name, s in parts]
        + [["total (under the profiler)", f"{wall / steps * 1e3:.2f}", "100%"]],
    )
    top = events.table(sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=40)
    return (
        f"Profile of {rounds} rounds of the lean update (torch.profiler, CPU; times inflated by the profiler):\n\n"
        f"{table}\n\nFLOP bound: the lean update does {flops_per_step / 1e6:.0f} MFLOP of matmuls per env step "
        f"(torch.utils.flop_counter); at the {sgemm_rate / 1e9:.0f} GFLOP/s of a 256x256x256 sgemm timed now on "
        f"this core that is {flops_per_step / sgemm_rate * 1e3:.2f} ms per env step.\n\n"
        f"Top ops by self time:\n\n```\n{top}```"
    )


# (c) training steps/s of the scripts -------------------------------------------------------------

# robosuite's SAC benchmark (shared/reference/README.md): 1,000 updates per 2,500 steps, batch 128, its learning rates
BENCHMARK_SCHEDULE = dict(
    train_frequency=5,
    gradient_steps=2,
    batch_size=128,
    policy_frequency=1,
    target_network_frequency=5,
    policy_lr=1e-3,
    q_lr=5e-4,
)


def run_args(algorithm, args, runs_dir, total, learning_starts, **overrides):
    """Args of a --train-task run of `algorithm`, evaluation off, learning (LASER, CLAS: SAC) after `learning_starts`."""
    module = __import__(algorithm)
    starts = "warmup_steps" if "warmup_steps" in module.Args.__dataclass_fields__ else "learning_starts"
    return module, module.Args(
        env=args.train_task,
        seed=args.seed,
        total_timesteps=total,
        buffer_size=total + 1,
        eval_frequency=0,
        runs_dir=runs_dir,
        torch_threads=args.torch_threads,
        **{starts: learning_starts},
        **overrides,
    )


def training_sps(algorithm, args, runs_dir, **overrides):
    """Steps/s of one short training run on --train-task, from the wall times TensorBoard records
    with `charts/SPS` (every 100 steps), over the steps after the first 100 of learning."""
    first = -(-(args.learning_starts + 100) // 100) * 100  # a step that logs charts/SPS
    total = first + -(-args.train_steps // 100) * 100
    module, run = run_args(algorithm, args, runs_dir, total, args.learning_starts, **overrides)
    run_dir = module.main(run)
    wall = {event.step: event.wall_time for event in read_scalars(run_dir)["charts/SPS"]}
    return (total - first) / (wall[total] - wall[first])


def flops_per_update_step(algorithm, args, runs_dir, starts=300, steps=100):
    """Arithmetic (FLOP, torch.utils.flop_counter) of one environment step with one update (F = G = 1, the
    scripts' own code): the difference between runs of `starts` + `steps` and `starts` + 2 `steps` steps,
    over `steps`. It includes choosing the action (a batch of one: under 1% of the update)."""
    counts = []
    for total in (starts + steps, starts + 2 * steps):
        module, run = run_args(algorithm, args, runs_dir, total, starts)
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
