"""Benchmark runner: the grid algorithms x tasks x seeds, locally in parallel or on Slurm.

    python benchmark.py --algos sac_single clas_sac --envs dual-arm-lift four-arm-lift --seeds 1 2 3 \\
        --extra="--total-timesteps 1000000" --dry-run          # print the commands, run nothing
    python benchmark.py --algos sac_single --envs Pendulum-v1 --seeds 1 2 --extra="--total-timesteps 20000"
    python benchmark.py --algos clas_sac --envs four-arm-lift --backend slurm --slurm-partition cpu
    python plot.py runs                                        # then the reward figure

Each run is `python {algo}.py --env ENV --seed SEED --runs-dir RUNS_DIR [--extra] [--algo-extra]`, in the order
algorithm, task, seed; `--extra` and `--algo-extra` take one string of flags, written with `=`. Each run logs to
`{runs_dir}/logs/{env}__{exp_name}__{seed}.log`; a table of every run's status ends the grid, the exit status is 1 if a
run failed, 130 after Ctrl-C. `--resume` continues a stopped grid; `--backend slurm` submits one job per run (submitit).
"""

import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import Literal

import tyro
from tqdm import tqdm

from results_io import ALGORITHMS

REPO_DIR = os.path.dirname(os.path.abspath(__file__))
# Set by the runner itself for every run: passing them in --extra would contradict the grid.
RESERVED_FLAGS = ("--env", "--seed", "--runs-dir")


@dataclass
class Args:
    algos: tuple[str, ...]
    """algorithm scripts to run, by name without .py (e.g. sac_single clas_sac)"""
    envs: tuple[str, ...]
    """tasks, the --env of each run (e.g. dual-arm-lift four-arm-lift, or a gymnasium id such as Pendulum-v1)"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """seeds, the --seed of each run"""
    extra: str = ""
    """flags for every run, one string, written with = (e.g. --extra="--total-timesteps 1000000 --save-model")"""
    algo_extra: tuple[str, ...] = ()
    """flags for one algorithm's runs (after --extra), as ALGO=FLAGS, e.g. "clas_sac=--total-timesteps 500000" """
    runs_dir: str = "runs"
    """the --runs-dir of every run; logs go to RUNS_DIR/logs"""
    workers: int | None = None
    """parallel runs of the local backend (None: usable cores // --threads-per-run, at least 1)"""
    threads_per_run: int = 1
    """cores one run keeps busy (one: the scripts alternate a simulator step and a 1-thread torch update)"""
    dry_run: bool = False
    """print the commands, one per line, and run nothing"""
    checkpoint_interval: int | None = None
    """add --save-model --save-buffer --save-interval N to every run: checkpoints with the buffer, for an exact --resume"""
    resume: bool = False
    """continue a grid in RUNS_DIR: skip finished runs, resume INCOMPLETE ones from their newest checkpoint, start the rest"""
    backend: Literal["local", "slurm"] = "local"
    """where the runs go: this machine's process pool, or one Slurm job per run through submitit"""
    scripts_dir: str = REPO_DIR
    """the folder holding the algorithm scripts, results_io.ALGORITHMS (this repository unless testing)"""
    slurm_partition: str | None = None
    """Slurm partition (None: the cluster's default)"""
    slurm_time_min: int = 48 * 60
    """Slurm time limit of each job in minutes"""
    slurm_cpus: int = 2
    """Slurm cpus per task of each job (2: room for the scripts' --torch-threads 2)"""
    slurm_mem_gb: int = 16
    """Slurm memory of each job in GB (four-arm-lift's 1e6-transition replay buffer alone is 0.85 GB)"""
    slurm_folder: str | None = None
    """folder for submitit's job files and Slurm's own output (None: RUNS_DIR/slurm)"""


@dataclass
class Result:
    """What became of one run of the grid."""

    command: list[str]
    log: str
    status: str = "not run"  # "ok", "FAILED", "INTERRUPTED", "not run" or "skipped" (finished before, --resume)
    returncode: int | None = None
    wall_s: float | None = None
    error: str | None = None  # why it could not even start
    resumed_from: str | None = None  # the checkpoint it continues from (--resume); its log is appended to

    def describe(self):
        if self.status == "skipped":
            return "skipped (finished before)"
        if self.resumed_from is not None and self.error is None:
            return f"{self.status}, resumed from {os.path.basename(self.resumed_from)}" + (
                "" if self.returncode in (None, 0) else f" (rc={self.returncode})"
            )
        if self.error is not None:
            return f"{self.status} ({self.error})"
        return self.status if self.returncode in (None, 0) else f"{self.status} (rc={self.returncode})"


def split_flags(text, where):
    try:
        flags = shlex.split(text)
    except ValueError as error:
        raise SystemExit(f"benchmark.py: cannot split {where} {text!r}: {error}")
    for flag in flags:
        if flag.split("=", 1)[0] in RESERVED_FLAGS:
            raise SystemExit(f"benchmark.py: {where} sets {flag.split('=', 1)[0]}; use --envs, --seeds, --runs-dir instead")
    return flags


def validate(args):
    """Every check that needs no run: one clear message for the first problem found."""
    for name in ("algos", "envs", "seeds"):
        values = getattr(args, name)
        if not values:
            raise SystemExit(f"benchmark.py: --{name} needs at least one value")
        if len(set(values)) != len(values):
            raise SystemExit(f"benchmark.py: --{name} repeats a value: {' '.join(map(str, values))}")
    for algo in args.algos:
        script = os.path.join(args.scripts_dir, f"{algo}.py")
        exists = os.path.exists(script)
        if algo not in ALGORITHMS or not exists:
            why = "is not an algorithm script (not in results_io.ALGORITHMS)" if exists else "does not exist"
            raise SystemExit(f"benchmark.py: unknown algorithm {algo!r}: {script} {why}; available: {', '.join(ALGORITHMS)}")
    for env in args.envs:
        if "__" in env or not env:
            raise SystemExit(
                f"benchmark.py: bad --envs value {env!r}: a task id may not be empty or hold '__' "
                "(the run directory's separator)"
            )
    if args.workers is not None and args.workers < 1:
        raise SystemExit("benchmark.py: --workers must be at least 1")
    if args.threads_per_run < 1:
        raise SystemExit("benchmark.py: --threads-per-run must be at least 1")
    if args.checkpoint_interval is not None and args.checkpoint_interval < 1:
        raise SystemExit(f"benchmark.py: --checkpoint-interval must be at least 1, got {args.checkpoint_interval}")
    per_algo = {}
    for item in args.algo_extra:
        algo, sep, flags = item.partition("=")
        if not sep or algo not in args.algos:
            raise SystemExit(
                f"benchmark.py: --algo-extra {item!r} is not ALGO=FLAGS with ALGO one of --algos ({', '.join(args.algos)})"
            )
        per_algo[algo] = per_algo.get(algo, []) + split_flags(flags, f"--algo-extra {algo}")
    return split_flags(args.extra, "--extra"), per_algo


def grid(args):
    """(algo, env, seed) of every run, algorithm outermost, seed innermost."""
    return [(algo, env, seed) for algo in args.algos for env in args.envs for seed in args.seeds]


def build_commands(args):
    """The command line of every run of the grid, in grid order (validates the arguments first)."""
    extra, per_algo = validate(args)
    checkpoints = (
        []
        if args.checkpoint_interval is None
        else ["--save-model", "--save-buffer", "--save-interval", str(args.checkpoint_interval)]
    )
    return [
        [
            sys.executable,
            os.path.join(args.scripts_dir, f"{algo}.py"),
            "--env",
            env,
            "--seed",
            str(seed),
            "--runs-dir",
            args.runs_dir,
            *checkpoints,
            *extra,
            *per_algo.get(algo, []),
        ]
        for algo, env, seed in grid(args)
    ]


def exp_name(command, algo):
    """The run's --exp-name (the last one given wins, as tyro reads them), else the scripts' default, the script's name."""
    name = algo
    for i, flag in enumerate(command):
        if flag == "--exp-name" and i + 1 < len(command):
            name = command[i + 1]
        elif flag.startswith("--exp-name="):
            name = flag.split("=", 1)[1]
    return name


def newest_checkpoint(run_dir):
    """(step, path) of the checkpoint of the highest step in `run_dir`/checkpoints (None if none)."""
    folder = os.path.join(run_dir, "checkpoints")
    steps = {}
    if os.path.isdir(folder):
        for name in os.listdir(folder):
            match = re.fullmatch(r"step_(\d+)\.pt", name)
            if match:
                steps[int(match.group(1))] = os.path.join(folder, name)
    return (max(steps), steps[max(steps)]) if steps else None


def resume_state(runs_dir, command, algo, env, seed):
    """What --resume does with one run: ("skip", run_dir) if a directory of it finished, ("resume", checkpoint)
    for the newest checkpoint of its directories left INCOMPLETE, else ("start", None). Its directories are
    `{env}__{exp_name}__{seed}__{time}` in RUNS_DIR, as the scripts name them."""
    prefix = f"{env}__{exp_name(command, algo)}__{seed}__"
    run_dirs = (
        sorted(os.path.join(runs_dir, name) for name in os.listdir(runs_dir) if name.startswith(prefix))
        if os.path.isdir(runs_dir)
        else []
    )
    for run_dir in run_dirs:
        if not os.path.exists(os.path.join(run_dir, "INCOMPLETE")):
            return "skip", run_dir
    checkpoints = [c for c in map(newest_checkpoint, run_dirs) if c is not None]
    if checkpoints:  # of several interrupted attempts, the one that got furthest
        return "resume", max(checkpoints)[1]
    return "start", None


def log_paths(args, commands):
    """Each run's log, named as its run directory is (by the --exp-name of its command), so grids of one algorithm
    under two --exp-names can share a --runs-dir without writing into each other's logs."""
    return [
        os.path.join(args.runs_dir, "logs", f"{env}__{exp_name(command, algo)}__{seed}.log")
        for command, (algo, env, seed) in zip(commands, grid(args))
    ]


def child_env(threads_per_run):
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(threads_per_run))
    env["PYTHONUNBUFFERED"] = "1"  # the log shows progress while the run goes, not at its end
    return env


def default_workers(threads_per_run):
    try:
        cores = len(os.sched_getaffinity(0))  # the cores this process may use (cgroups, taskset)
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, cores // threads_per_run)


def run_local(commands, workers, logs, env=None, progress=True, resumed_from=None):
    """Run the commands, at most `workers` at once, each with its output in its log file.

    Returns one Result per command, in order. On Ctrl-C (KeyboardInterrupt) the running
    children are terminated and the runs not started stay "not run"; the interrupt is not
    re-raised, so the caller reports every run either way. `resumed_from`: per command, the
    checkpoint it continues from or None; a resumed run's log is appended to, not overwritten.
    """
    resumed_from = resumed_from or [None] * len(commands)
    results = [Result(command, log, resumed_from=r) for command, log, r in zip(commands, logs, resumed_from)]
    running, lock, stopping = {}, threading.Lock(), threading.Event()

    def run_one(i):
        result = results[i]
        if stopping.is_set():  # a worker freed by Ctrl-C picks up the next run: leave it "not run"
            return
        try:
            os.makedirs(os.path.dirname(result.log) or ".", exist_ok=True)
            with open(result.log, "a" if result.resumed_from else "w") as log:
                log.write(f"$ {shlex.join(result.command)}\n")
                log.flush()
                with lock:  # no new child once Ctrl-C has been seen
                    if stopping.is_set():
                        return
                    start = time.monotonic()
                    # Its own process group: a Ctrl-C reaches only this runner, which then stops the
                    # children itself, so a child killed by Ctrl-C is reported INTERRUPTED, not FAILED.
                    running[i] = subprocess.Popen(
                        result.command,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        stdin=subprocess.DEVNULL,
                        env=env,
                        process_group=0,
                    )
                result.returncode = running[i].wait()
                result.wall_s = time.monotonic() - start
            result.status = "ok" if result.returncode == 0 else "INTERRUPTED" if stopping.is_set() else "FAILED"
        except Exception as error:  # noqa: BLE001 (e.g. an unwritable log): this run failed, never silently; the others go on
            result.status, result.error = "FAILED", f"{type(error).__name__}: {error}"

    def stop_children():
        stopping.set()
        with lock:
            children = [child for child in running.values() if child.poll() is None]
        for child in children:
            child.terminate()
        deadline = time.monotonic() + 10  # then kill what ignores SIGTERM
        for child in children:
            try:
                child.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.kill()

    # Everything after the first child can start sits inside the try: an interrupt (Ctrl-C, or SIGTERM
    # through main's handler) that lands while the runs are submitted or the bar is built must stop the
    # children too; escaping, it would leave the pool's threads waiting on them at exit.
    pool, bar = ThreadPoolExecutor(max_workers=workers), None
    try:
        futures = [pool.submit(run_one, i) for i in range(len(commands))]
        bar = tqdm(total=len(commands), desc="runs", unit="run", disable=not progress, file=sys.stderr)
        pending = set(futures)
        while pending:
            # Short waits, never one without a timeout: the kernel may hand a signal to a worker thread, and Python
            # runs its handler only once the main thread executes again (issue 13: SIGTERM ignored under load).
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            if done:  # tqdm redraws on every call, even update(0)
                bar.update(len(done))
                bar.set_postfix(failed=sum(r.status == "FAILED" for r in results))
    except KeyboardInterrupt:
        stop_children()
    finally:
        if bar is not None:
            bar.close()
        pool.shutdown(wait=True, cancel_futures=True)
    return results


def interrupted(results):
    """Whether run_local was stopped by Ctrl-C: only then does a run end INTERRUPTED or not run."""
    return any(r.status in ("INTERRUPTED", "not run") for r in results)


def report(results):
    """A Markdown table of every run: number, status, wall time, log, command."""
    lines = ["| # | status | wall (s) | log | command |", "|---|---|---|---|---|"]
    for i, r in enumerate(results, 1):
        wall = "" if r.wall_s is None else f"{r.wall_s:.1f}"
        lines.append(f"| {i} | {r.describe()} | {wall} | {r.log} | `{shlex.join(r.command)}` |")
    counts = {s: sum(r.status == s for r in results) for s in ("ok", "FAILED", "INTERRUPTED", "not run", "skipped")}
    lines.append("")
    lines.append(", ".join(f"{n} {s}" for s, n in counts.items() if n) + f" of {len(results)} runs")
    return "\n".join(lines)


def run_logged(command, log, cwd, threads_per_run):
    """One Slurm job: the command, from `cwd`, with its output in `log`; raises if it fails, so Slurm marks the job FAILED."""
    os.makedirs(os.path.dirname(log) or ".", exist_ok=True)
    with open(log, "a" if "--resume" in command else "w") as f:  # a resumed run's log goes on
        f.write(f"$ {shlex.join(command)}\n")
        f.flush()
        returncode = subprocess.call(
            command, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=cwd, env=child_env(threads_per_run)
        )
    if returncode != 0:
        raise RuntimeError(f"{shlex.join(command)} exited with {returncode}; see {log}")
    return log


def submit_slurm(commands, logs, args):
    """Submit one Slurm job per command (one job array); returns the submitit jobs."""
    try:
        import submitit
    except ImportError:
        raise SystemExit("benchmark.py: --backend slurm needs submitit: pip install submitit")
    try:  # cluster="slurm": off a cluster this fails, rather than running the grid here unasked
        executor = submitit.AutoExecutor(folder=args.slurm_folder or os.path.join(args.runs_dir, "slurm"), cluster="slurm")
    except RuntimeError as error:  # submitit's "Could not detect srun"
        raise SystemExit(f"benchmark.py: --backend slurm: {error}")
    parameters = {
        "name": "clas-benchmark",
        "timeout_min": args.slurm_time_min,
        "cpus_per_task": args.slurm_cpus,
        "mem_gb": args.slurm_mem_gb,
        "nodes": 1,
        "tasks_per_node": 1,
    }
    if args.slurm_partition is not None:
        parameters["slurm_partition"] = args.slurm_partition
    executor.update_parameters(**parameters)
    # The job starts wherever Slurm puts it: run from here, so a relative --runs-dir means the same folder.
    n = len(commands)
    return executor.map_array(run_logged, commands, logs, [os.getcwd()] * n, [args.threads_per_run] * n)


def raise_keyboard_interrupt(signum, frame):
    raise KeyboardInterrupt


def main(args):
    """Run (or print) the grid; returns the exit status: 0 all ok, 1 a run failed, 130 interrupted."""
    commands = build_commands(args)
    logs = log_paths(args, commands)
    states = [("start", None)] * len(commands)
    if args.resume:  # finished runs are skipped; interrupted ones continue from their newest checkpoint
        states = [resume_state(args.runs_dir, command, *run) for command, run in zip(commands, grid(args))]
        commands = [
            command + ["--resume", where] if state == "resume" else command
            for command, (state, where) in zip(commands, states)
        ]
    todo = [i for i, (state, _) in enumerate(states) if state != "skip"]
    if args.dry_run:
        for command, (state, where) in zip(commands, states):
            print(f"# skipped, finished in {where}: {shlex.join(command)}" if state == "skip" else shlex.join(command))
        return 0
    if args.backend == "slurm":
        logs = [os.path.abspath(log) for log in logs]  # a job opens its log before it changes to this folder
        jobs = submit_slurm([commands[i] for i in todo], [logs[i] for i in todo], args)
        for job, i in zip(jobs, todo):
            print(f"job {job.job_id}: {shlex.join(commands[i])}  (log: {logs[i]})")
        return 0
    workers = args.workers or default_workers(args.threads_per_run)
    print(
        f"{len(todo)} runs ({len(commands) - len(todo)} skipped, finished before), {workers} at a time; "
        f"logs in {os.path.join(args.runs_dir, 'logs')}",
        file=sys.stderr,
    )
    # SIGTERM and SIGHUP (kill, a closed terminal) stop the grid like Ctrl-C: no orphaned runs
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGTERM, signal.SIGHUP):
            handlers[signum] = signal.signal(signum, raise_keyboard_interrupt)
    try:
        ran = run_local(
            [commands[i] for i in todo],
            workers,
            [logs[i] for i in todo],
            env=child_env(args.threads_per_run),
            resumed_from=[states[i][1] if states[i][0] == "resume" else None for i in todo],
        )
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
    results = [Result(command, log, status="skipped") for command, log in zip(commands, logs)]
    for i, result in zip(todo, ran):
        results[i] = result
    print(report(results))
    if interrupted(results):
        return 128 + signal.SIGINT
    return 1 if any(r.status not in ("ok", "skipped") for r in results) else 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
