"""Tests of benchmark.py: the exact commands, real tiny sac_single runs, failures, Ctrl-C, --resume, Slurm.

pytest tests/test_benchmark.py
"""

import ctypes
import os
import re
import shlex
import signal
import subprocess
import sys
import time
import types

import pytest
import tyro

import benchmark
import plot
import results_io
from helpers import scalars

TINY = "--total-timesteps 300 --learning-starts 100 --eval-frequency 0 --batch-size 32 --hidden-dim 32 --buffer-size 1000"

# A stand-in for an algorithm script (named after one of results_io.ALGORITHMS, in a --scripts-dir of its own): records
# how it was called, then sleeps or exits with a given code.
FAKE_SCRIPT = """ALGORITHM = "{name}"
import os, sys, time
args = dict(zip(sys.argv[1::2], sys.argv[2::2]))
os.makedirs(args["--runs-dir"], exist_ok=True)
with open(os.path.join(args["--runs-dir"], args["--seed"] + ".pid"), "w") as f:
    f.write(str(os.getpid()))
print("fake run", " ".join(sys.argv[1:]))
time.sleep({sleep})
sys.exit({code})
"""


def read(path):
    with open(path) as f:
        return f.read()


def fake_scripts(folder, sleep=0, code=0, names=("sac_single", "clas_sac")):
    for name in names:
        (folder / f"{name}.py").write_text(FAKE_SCRIPT.format(name=name, sleep=sleep, code=code))
    return str(folder)


def test_dry_run_prints_exactly_the_commands_in_algo_env_seed_order(tmp_path, capsys):
    scripts = fake_scripts(tmp_path)
    runs = str(tmp_path / "runs")
    args = benchmark.Args(
        algos=("clas_sac", "sac_single"),
        envs=("four-arm-lift", "dual-arm-lift"),
        seeds=(2, 1),
        extra="--total-timesteps 1000 --learning-starts 100",
        algo_extra=("sac_single=--note 'two words'",),
        runs_dir=runs,
        scripts_dir=scripts,
        dry_run=True,
    )

    def command(algo, env, seed):
        extra = ["--note", "two words"] if algo == "sac_single" else []
        return [
            sys.executable,
            os.path.join(scripts, f"{algo}.py"),
            "--env",
            env,
            "--seed",
            seed,
            "--runs-dir",
            runs,
            "--total-timesteps",
            "1000",
            "--learning-starts",
            "100",
            *extra,
        ]

    expected = [
        command(a, e, s) for a in ("clas_sac", "sac_single") for e in ("four-arm-lift", "dual-arm-lift") for s in ("2", "1")
    ]
    assert benchmark.build_commands(args) == expected
    assert benchmark.main(args) == 0
    assert capsys.readouterr().out.splitlines() == [shlex.join(c) for c in expected]
    assert not os.path.exists(runs)  # nothing ran


def test_dry_run_uses_the_repository_scripts_and_slurm_dry_run_needs_no_submitit(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "submitit", None)  # `import submitit` now fails
    args = benchmark.Args(algos=("sac_single",), envs=("Pendulum-v1",), seeds=(7,), runs_dir="runs", dry_run=True)
    assert benchmark.main(args) == 0
    local = capsys.readouterr().out
    assert (
        local
        == shlex.join(
            [
                sys.executable,
                os.path.join(benchmark.REPO_DIR, "sac_single.py"),
                "--env",
                "Pendulum-v1",
                "--seed",
                "7",
                "--runs-dir",
                "runs",
            ]
        )
        + "\n"
    )
    args.backend = "slurm"
    assert benchmark.main(args) == 0
    assert capsys.readouterr().out == local


def test_cli_takes_extra_flags_written_with_equals():
    args = tyro.cli(
        benchmark.Args,
        args=[
            "--algos",
            "sac_single",
            "--envs",
            "Pendulum-v1",
            "dual-arm-lift",
            "--seeds",
            "1",
            "2",
            "--extra=--total-timesteps 300 --learning-starts 100",
            "--algo-extra",
            "sac_single=--gamma 0.9",
        ],
    )
    assert (args.algos, args.envs, args.seeds) == (("sac_single",), ("Pendulum-v1", "dual-arm-lift"), (1, 2))
    assert benchmark.build_commands(args)[0][-6:] == ["--total-timesteps", "300", "--learning-starts", "100", "--gamma", "0.9"]


def test_the_list_of_algorithms_is_the_scripts_that_define_algorithm_as_their_own_name():
    defined = {}
    for name in sorted(os.listdir(benchmark.REPO_DIR)):
        if name.endswith(".py"):
            with open(os.path.join(benchmark.REPO_DIR, name), encoding="utf-8") as f:
                match = re.search(r"^ALGORITHM\s*=\s*(.+)$", f.read(), re.MULTILINE)
            if match:
                defined[name[: -len(".py")]] = match.group(1)
    assert results_io.ALGORITHMS == tuple(sorted(defined))  # sorted: the order the tools list them in
    assert all(value == f'"{name}"' for name, value in defined.items()), defined


def test_unknown_algorithm_is_a_clear_error_listing_the_available_ones(tmp_path):
    with pytest.raises(SystemExit, match="unknown algorithm 'no_such_algo'") as error:
        benchmark.build_commands(benchmark.Args(algos=("no_such_algo",), envs=("Pendulum-v1",)))
    assert "does not exist" in str(error.value)
    assert "sac_single" in str(error.value).split("available:")[1]
    assert "envs" not in str(error.value).split("available:")[1]  # a module, not an algorithm
    with pytest.raises(SystemExit, match="'envs'.*is not an algorithm script"):
        benchmark.build_commands(benchmark.Args(algos=("envs",), envs=("Pendulum-v1",)))
    with pytest.raises(SystemExit, match="'sac_single'.*does not exist"):  # listed, but not in that folder
        benchmark.build_commands(benchmark.Args(algos=("sac_single",), envs=("Pendulum-v1",), scripts_dir=str(tmp_path)))


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"extra": "--seed 3"}, "--extra sets --seed"),
        ({"extra": "--runs-dir=elsewhere"}, "--extra sets --runs-dir"),
        ({"extra": "--x 'unclosed"}, "cannot split --extra"),
        ({"envs": ("bad__env",)}, "bad --envs value 'bad__env'"),
        ({"seeds": (1, 1)}, "--seeds repeats a value"),
        ({"seeds": ()}, "--seeds needs at least one value"),
        ({"algo_extra": ("--gamma 0.9",)}, "is not ALGO=FLAGS"),
        ({"algo_extra": ("clas_sac=--gamma 0.9",)}, "is not ALGO=FLAGS"),
        ({"workers": 0}, "--workers must be at least 1"),
    ],
)
def test_bad_grid_arguments_are_clear_errors(fields, message):
    args = benchmark.Args(**{"algos": ("sac_single",), "envs": ("Pendulum-v1",), **fields})
    with pytest.raises(SystemExit, match=message.replace("'", ".")):
        benchmark.main(args)


def test_default_workers_is_cores_over_threads_per_run():
    cores = len(os.sched_getaffinity(0))
    assert benchmark.default_workers(1) == cores
    assert benchmark.default_workers(2) == max(1, cores // 2)
    assert benchmark.default_workers(10_000) == 1


def test_grids_under_two_exp_names_in_one_runs_dir_keep_separate_logs(tmp_path):
    scripts = fake_scripts(tmp_path, names=("clas_sac",))
    runs = str(tmp_path / "runs")
    for name in ("clas_sac_full", "clas_sac_full_v6"):
        args = benchmark.Args(
            algos=("clas_sac",), envs=("e",), seeds=(1,), extra=f"--exp-name {name}", runs_dir=runs, scripts_dir=scripts
        )
        assert benchmark.main(args) == 0
    for name in ("clas_sac_full", "clas_sac_full_v6"):  # the second grid did not overwrite the first one's log
        assert f"--exp-name {name}\n" in read(os.path.join(runs, "logs", f"e__{name}__1.log"))
    assert not os.path.exists(os.path.join(runs, "logs", "e__clas_sac__1.log"))


def test_local_grid_of_two_tiny_pendulum_runs_is_ok_and_leaves_finished_run_dirs(tmp_path, capsys):
    runs = str(tmp_path / "runs")
    args = benchmark.Args(algos=("sac_single",), envs=("Pendulum-v1",), seeds=(1, 2), extra=TINY, runs_dir=runs, workers=2)
    assert benchmark.main(args) == 0
    out, err = capsys.readouterr()
    assert out.count("| ok |") == 2 and "2 ok of 2 runs" in out
    assert err.count("runs:") <= 6  # the bar is redrawn when a run ends, not at every wait of the loop
    for seed in (1, 2):
        log = os.path.join(runs, "logs", f"Pendulum-v1__sac_single__{seed}.log")
        assert log in out and "--seed" in read(log)
    run_dirs = sorted(name for name in os.listdir(runs) if name != "logs")
    assert [plot.parse_run_name(name) for name in run_dirs] == [
        ("Pendulum-v1", "sac_single", 1),
        ("Pendulum-v1", "sac_single", 2),
    ]
    for name in run_dirs:
        assert not os.path.exists(os.path.join(runs, name, "INCOMPLETE"))
    # and plot.py reads them: one 200-step episode each within 300 steps
    loaded, skipped = plot.load_runs(runs, "charts/episodic_return")
    assert skipped == [] and [list(run.steps) for run in loaded] == [[200], [200]]


@pytest.mark.parametrize(
    "extra, env, returncode, in_log",
    [
        (TINY + " --no-such-flag 1", "Pendulum-v1", 2, "no-such-flag"),  # tyro rejects the flag
        (TINY, "NoSuchEnv-v0", 1, "unknown --env 'NoSuchEnv-v0'"),  # the script raises
    ],
)
def test_failing_run_is_reported_failed_with_its_return_code(tmp_path, capsys, extra, env, returncode, in_log):
    runs = str(tmp_path / "runs")
    args = benchmark.Args(algos=("sac_single",), envs=(env,), seeds=(1,), extra=extra, runs_dir=runs)
    assert benchmark.main(args) == 1
    out = capsys.readouterr().out
    assert f"| FAILED (rc={returncode}) |" in out and "1 FAILED of 1 runs" in out
    [log] = benchmark.log_paths(args, benchmark.build_commands(args))
    assert in_log in read(log)


def test_a_failure_does_not_hide_the_other_runs(tmp_path):
    scripts = str(tmp_path / "scripts")
    os.makedirs(scripts)
    fake_scripts(tmp_path / "scripts", code=0, names=("sac_single",))
    fake_scripts(tmp_path / "scripts", code=3, names=("clas_sac",))
    args = benchmark.Args(
        algos=("clas_sac", "sac_single"), envs=("e",), seeds=(1, 2), scripts_dir=scripts, runs_dir=str(tmp_path / "runs")
    )
    commands = benchmark.build_commands(args)
    results = benchmark.run_local(commands, 2, benchmark.log_paths(args, commands), progress=False)
    assert [(r.status, r.returncode) for r in results] == [("FAILED", 3), ("FAILED", 3), ("ok", 0), ("ok", 0)]
    assert not benchmark.interrupted(results)


def tgkill(pid, tid, signum):
    """Send `signum` to one thread of process `pid` (Linux), as the kernel may deliver a process's signal."""
    if ctypes.CDLL(None, use_errno=True).tgkill(pid, tid, signum) != 0:
        raise OSError(ctypes.get_errno(), f"tgkill({pid}, {tid}, {signum})")


@pytest.mark.parametrize(
    "signum, target",
    [(signal.SIGINT, "process"), (signal.SIGTERM, "process"), (signal.SIGTERM, "worker thread")],
)
def test_interrupt_terminates_the_children_and_reports_every_run(tmp_path, signum, target):
    # "worker thread": the kernel hands a process's signal to any thread that does not block it; Python's handler
    # runs in the main thread only, so a runner whose main thread blocks without a timeout never sees it (the
    # SIGTERM timeouts of this test under load, issue 13). tgkill delivers it to a worker thread every time.
    scripts = fake_scripts(tmp_path, sleep=120)
    runs = tmp_path / "runs"
    runner = subprocess.Popen(
        [
            sys.executable,
            os.path.join(benchmark.REPO_DIR, "benchmark.py"),
            "--algos",
            "sac_single",
            "--envs",
            "e",
            "--seeds",
            "1",
            "2",
            "3",
            "--workers",
            "2",
            "--scripts-dir",
            scripts,
            "--runs-dir",
            str(runs),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # SIGINT at its default, as in a terminal: a shell starts background jobs (`pytest &`, nohup) with SIGINT
        # ignored, their children inherit that, and then no Python child raises KeyboardInterrupt (issue 13's
        # timeouts of the [2] case, SIGINT, in a suite started in the background)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        pid_files = [runs / "1.pid", runs / "2.pid"]
        for _ in range(600):  # until both children run (a liveness bound, not a speed check)
            if all(p.exists() and p.read_text() for p in pid_files):
                break
            time.sleep(0.1)
        children = [int(p.read_text()) for p in pid_files]
        if target == "process":
            runner.send_signal(signum)
        else:
            workers = [int(tid) for tid in os.listdir(f"/proc/{runner.pid}/task") if int(tid) != runner.pid]
            tgkill(runner.pid, workers[0], signum)
        out, err = runner.communicate(timeout=30)  # the children sleep 120 s
    finally:
        if runner.poll() is None:
            runner.kill()
    assert runner.returncode == 130, err
    assert out.count("| INTERRUPTED (rc=-15) |") == 2 and out.count("| not run |") == 1
    assert "2 INTERRUPTED, 1 not run of 3 runs" in out
    for pid in children:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_slurm_backend_without_submitit_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "submitit", None)
    args = benchmark.Args(algos=("sac_single",), envs=("Pendulum-v1",), backend="slurm")
    with pytest.raises(SystemExit, match="pip install submitit"):
        benchmark.main(args)


def test_slurm_backend_submits_one_job_per_run_with_the_same_commands(tmp_path, monkeypatch, capsys):
    class FakeExecutor:  # records what submitit's AutoExecutor is asked
        def __init__(self, folder, cluster=None):
            self.folder, self.cluster, self.parameters = folder, cluster, {}
            executors.append(self)

        def update_parameters(self, **parameters):
            self.parameters.update(parameters)

        def map_array(self, fn, *iterables):
            self.fn, self.calls = fn, list(zip(*iterables))
            return [types.SimpleNamespace(job_id=f"42_{i}") for i in range(len(self.calls))]

    executors = []
    monkeypatch.setitem(sys.modules, "submitit", types.SimpleNamespace(AutoExecutor=FakeExecutor))
    scripts = fake_scripts(tmp_path)
    monkeypatch.chdir(tmp_path)  # a relative --runs-dir, as typed on a login node
    args = benchmark.Args(
        algos=("sac_single",),
        envs=("e",),
        seeds=(1, 2),
        scripts_dir=scripts,
        runs_dir="runs",
        backend="slurm",
        slurm_partition="cpu",
        slurm_time_min=90,
        slurm_cpus=4,
        slurm_mem_gb=8,
    )
    assert benchmark.main(args) == 0
    [executor] = executors
    assert (executor.folder, executor.cluster) == (os.path.join("runs", "slurm"), "slurm")
    assert executor.parameters == {
        "name": "clas-benchmark",
        "timeout_min": 90,
        "cpus_per_task": 4,
        "mem_gb": 8,
        "nodes": 1,
        "tasks_per_node": 1,
        "slurm_partition": "cpu",
    }
    logs = [str(tmp_path / "runs" / "logs" / f"e__sac_single__{seed}.log") for seed in (1, 2)]
    assert [call[:3] for call in executor.calls] == [
        (command, log, str(tmp_path)) for command, log in zip(benchmark.build_commands(args), logs)
    ]
    assert f"job 42_1: {shlex.join(benchmark.build_commands(args)[1])}" in capsys.readouterr().out
    # what a job does on the node, wherever Slurm starts it: the command from the submitting folder, output in the log
    monkeypatch.chdir("/")
    assert executor.fn(*executor.calls[0]) == logs[0]
    assert "fake run --env e --seed 1 --runs-dir runs" in read(logs[0])
    assert (tmp_path / "runs" / "1.pid").exists()  # the relative --runs-dir meant the submitting folder


def test_slurm_job_function_raises_when_the_run_fails(tmp_path):
    log = str(tmp_path / "logs" / "x.log")
    with pytest.raises(RuntimeError, match="exited with 5"):
        benchmark.run_logged([sys.executable, "-c", "print('boom'); raise SystemExit(5)"], log, str(tmp_path), 1)
    assert "boom" in read(log)


def test_an_interrupt_during_the_runners_setup_still_stops_the_children(tmp_path, monkeypatch):
    # An interrupt can land anywhere, also between the runs' start and the loop that waits on them (a
    # SIGTERM under load did: the runner then hung on its worker threads). Deterministic: the progress bar,
    # built after the runs are submitted, raises KeyboardInterrupt once both children have started.
    scripts = fake_scripts(tmp_path, sleep=120)
    runs = tmp_path / "runs"
    args = benchmark.Args(
        algos=("sac_single",), envs=("e",), seeds=(1, 2, 3), workers=2, scripts_dir=scripts, runs_dir=str(runs)
    )
    pid_files = [runs / "1.pid", runs / "2.pid"]

    def interrupted_bar(*a, **k):
        for _ in range(600):  # until both children run (a liveness bound, not a speed check)
            if all(p.exists() and p.read_text() for p in pid_files):
                break
            time.sleep(0.1)
        raise KeyboardInterrupt

    monkeypatch.setattr(benchmark, "tqdm", interrupted_bar)
    children = []
    try:
        commands = benchmark.build_commands(args)
        results = benchmark.run_local(commands, 2, benchmark.log_paths(args, commands))
        children = [int(p.read_text()) for p in pid_files]
    except KeyboardInterrupt:
        pytest.fail("the interrupt escaped run_local, leaving its children running")
    finally:  # on a runner with the fault the interrupt escapes: stop the children it left behind
        for p in pid_files:
            if p.exists() and p.read_text():
                try:
                    os.kill(int(p.read_text()), signal.SIGKILL)
                except ProcessLookupError:
                    pass
    assert [r.status for r in results] == ["INTERRUPTED", "INTERRUPTED", "not run"]
    assert benchmark.interrupted(results)
    for pid in children:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def make_run_dir(runs, name, incomplete=False, steps=()):
    path = runs / name
    (path / "checkpoints").mkdir(parents=True)
    if incomplete:
        (path / "INCOMPLETE").write_text("")
    for step in steps:
        (path / "checkpoints" / f"step_{step}.pt").write_text("")
    (path / "checkpoints" / "step_999.pt.tmp").write_text("")  # a save cut short is never resumed from
    return str(path)


def test_resume_skips_finished_runs_continues_interrupted_ones_from_their_newest_checkpoint_and_starts_the_rest(
    tmp_path, capsys
):
    runs = tmp_path / "runs"
    finished = make_run_dir(runs, "e__sac_single__1__100", steps=(50, 100))
    make_run_dir(runs, "e__sac_single__2__100", incomplete=True, steps=(50,))  # an older attempt that got less far
    newest = make_run_dir(runs, "e__sac_single__2__200", incomplete=True, steps=(50, 150, 100))
    make_run_dir(runs, "e__sac_single__3__100", incomplete=True)  # interrupted before its first checkpoint
    make_run_dir(runs, "e__other__4__100", steps=(50,))  # another --exp-name: not this grid's run
    scripts = fake_scripts(tmp_path)
    args = benchmark.Args(
        algos=("sac_single",),
        envs=("e",),
        seeds=(1, 2, 3, 4),
        scripts_dir=scripts,
        runs_dir=str(runs),
        resume=True,
        dry_run=True,
    )
    assert benchmark.main(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"# skipped, finished in {finished}: ")
    assert lines[1].endswith(f"--resume {os.path.join(newest, 'checkpoints', 'step_150.pt')}")
    assert "--resume" not in lines[2] and "--resume" not in lines[3] and len(lines) == 4
    # the runs' own --exp-name names their directories: seed 4 under "other" finished
    other = benchmark.resume_state(str(runs), ["x", "--exp-name", "other"], "sac_single", "e", 4)
    assert other == ("skip", str(runs / "e__other__4__100"))
    assert benchmark.resume_state(str(tmp_path / "none"), [], "sac_single", "e", 1) == ("start", None)


def test_checkpoint_interval_reaches_every_run_and_must_be_positive(tmp_path):
    scripts = fake_scripts(tmp_path)
    args = benchmark.Args(
        algos=("sac_single", "clas_sac"), envs=("e",), seeds=(1,), scripts_dir=scripts, checkpoint_interval=5000
    )
    for command in benchmark.build_commands(args):
        assert shlex.join(command).endswith("--save-model --save-buffer --save-interval 5000")
    with pytest.raises(SystemExit, match="--checkpoint-interval must be at least 1, got 0"):
        benchmark.build_commands(
            benchmark.Args(algos=("sac_single",), envs=("e",), scripts_dir=scripts, checkpoint_interval=0)
        )


def test_a_grid_stopped_midway_and_resumed_logs_the_numbers_of_an_uninterrupted_grid(tmp_path):
    # two real sac_single runs of the toy task, one after the other; SIGTERM once the second has its first
    # checkpoint (the first has finished by then); --resume skips the first and continues the second
    flags = [
        "--algos",
        "sac_single",
        "--envs",
        "cooperative-bar",
        "--seeds",
        "1",
        "2",
        "--workers",
        "1",
        # 2000 steps: 1800 of margin after the first checkpoint
        "--checkpoint-interval",
        "200",
        "--extra=" + TINY.replace("300", "2000", 1) + " --hidden-dim 16",
    ]
    command = [sys.executable, os.path.join(benchmark.REPO_DIR, "benchmark.py"), *flags]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    subprocess.run(command + ["--runs-dir", str(whole)], check=True, capture_output=True, timeout=900)
    runner = subprocess.Popen(command + ["--runs-dir", str(parts)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(12000):  # until seed 2 has a checkpoint (a liveness bound, not a speed check: 10 min)
            if any(parts.glob("cooperative-bar__sac_single__2__*/checkpoints/step_*.pt")):
                break
            time.sleep(0.05)
        runner.send_signal(signal.SIGTERM)
        out, err = runner.communicate(timeout=60)
    finally:
        if runner.poll() is None:
            runner.kill()
    assert runner.returncode == 130, err
    assert "| ok |" in out and "| INTERRUPTED (rc=-15) |" in out  # seed 1 finished, seed 2 cut short
    resumed = subprocess.run(command + ["--runs-dir", str(parts), "--resume"], capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr
    assert "| skipped (finished before) |" in resumed.stdout and "ok, resumed from step_" in resumed.stdout
    for seed in (1, 2):
        (a,) = whole.glob(f"cooperative-bar__sac_single__{seed}__*")
        (b,) = parts.glob(f"cooperative-bar__sac_single__{seed}__*")
        assert not (b / "INCOMPLETE").exists()
        expected = scalars(str(a))
        assert expected["losses/qf1_loss"] and scalars(str(b)) == expected
