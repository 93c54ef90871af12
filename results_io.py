"""What the tools (benchmark.py, evaluate.py, plot.py, speed.py) share: the list of algorithm scripts, atomic file
writes and the reading of a run's TensorBoard scalars.

    from results_io import ALGORITHMS, atomic_write, read_scalars
    atomic_write("evaluation/sweep.md", table)              # a temporary file in the folder, then a rename
    read_scalars("runs/dual-arm-lift__sac_single__1__1700000000")["eval/episodic_return"]

Every output of the tools is written atomically, so a file that exists is complete; every run directory is read
by TensorBoard's own reader, which applies the purges a resumed run asks for (run_utils.Run's purge_step).
"""

import contextlib
import os
import tempfile

# The algorithm scripts, by file name without .py, sorted: each defines ALGORITHM = its own name, which its run
# directories (exp_name) and checkpoints ("algorithm") carry. The one list: benchmark.py (--algos), evaluate.py (a
# checkpoint's algorithm), speed.py (--algorithms) and the tests read it; tests/test_benchmark.py checks it against
# the scripts in the repository.
ALGORITHMS = ("clas_sac", "laser_sac", "sac_fulldec", "sac_sharedq", "sac_single")


@contextlib.contextmanager
def atomic_path(path, suffix=".tmp"):
    """A temporary file's path next to `path`, renamed onto `path` when the block ends (removed if it raises), so a
    reader never sees half a file. `suffix`: for writers that pick the format from the name (OpenCV's video)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a figure is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write(path, data):
    """Write `data` (text, bytes, or a function of the open binary file) to `path` atomically (atomic_path)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        if callable(data):
            data(f)
        else:
            f.write(data.encode() if isinstance(data, str) else data)


def has_event_file(path):
    """Whether the folder `path` holds a TensorBoard event file."""
    return any(name.startswith("events.out.tfevents") for name in os.listdir(path))


def read_scalars(path):
    """{tag: [ScalarEvent(wall_time, step, value), ...] in logged order} of one run directory, read by TensorBoard's
    own reader, which applies the purges a resumed run asks for. The tools and the tests read runs with it."""
    # imported here: benchmark.py and evaluate.py, which read no event file, do not load TensorBoard
    from tensorboard.backend.event_processing import event_accumulator

    accumulator = event_accumulator.EventAccumulator(path, size_guidance={event_accumulator.SCALARS: 0})
    accumulator.Reload()
    return {tag: accumulator.Scalars(tag) for tag in accumulator.Tags()["scalars"]}
