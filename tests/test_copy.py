"""README, "Copy one algorithm": an algorithm script runs in a folder holding only the files that section names.

The copy is clas_sac.py, the script with the most parts; the others import the same two project modules. The run
is the toy task (pure numpy), in a fresh interpreter whose working directory is the folder, so nothing of this
repository is importable but the copied files.
"""

import os
import re
import shutil
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COPY = ("run_utils.py", "envs.py")  # README: what a copied script needs beside itself (the robot tasks add two)
ROBOT_TASKS = ("robosuite_tasks.py", "robosuite_fix.py")


@pytest.mark.parametrize("script", ["clas_sac.py", "sac_single.py"])
def test_a_script_with_the_files_the_readme_names_trains_the_toy_task_in_an_empty_folder(tmp_path, script):
    for name in (script, *COPY):
        shutil.copy(os.path.join(REPO, name), tmp_path)
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    flags = "--env cooperative-bar --total-timesteps 200 --batch-size 16 --hidden-dim 16 --eval-frequency 200"
    start = "--warmup-steps 100 --model-hidden-dim 16" if script == "clas_sac.py" else "--learning-starts 100"
    result = subprocess.run(
        [sys.executable, script, *flags.split(), *start.split(), "--eval-episodes", "1", "--runs-dir", "runs"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    (run_dir,) = os.listdir(tmp_path / "runs")
    assert run_dir.startswith("cooperative-bar__") and not os.path.exists(tmp_path / "runs" / run_dir / "INCOMPLETE")
    assert any(name.startswith("events.out.tfevents") for name in os.listdir(tmp_path / "runs" / run_dir))


def test_the_copy_set_is_every_project_module_the_scripts_and_tasks_import():
    """The files the README names are exactly the project modules the algorithm scripts and the tasks import, or
    that envs.py registers as a gymnasium entry point ("module:Class", imported when the task is made)."""
    project = {name[: -len(".py")] for name in os.listdir(REPO) if name.endswith(".py")}
    imported = set()
    for name in ("clas_sac.py", "sac_single.py", "sac_sharedq.py", "sac_fulldec.py", "laser_sac.py", *COPY, *ROBOT_TASKS):
        with open(os.path.join(REPO, name)) as f:
            for line in f:
                words = line.split()
                if len(words) >= 2 and words[0] in ("import", "from") and words[1].split(".")[0] in project:
                    imported.add(words[1].split(".")[0] + ".py")
                imported.update(f"{m}.py" for m in re.findall(r'entry_point="(\w+):', line) if m in project)
    assert imported == set(COPY) | set(ROBOT_TASKS)
