"""What the algorithm scripts' tests share: reading a run's TensorBoard scalars back."""

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def scalars(run_dir, without=("charts/SPS",)):
    """{tag: [(step, value), ...]} as TensorBoard reads the run directory (purges included)."""
    accumulator = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    accumulator.Reload()
    return {
        tag: [(event.step, event.value) for event in accumulator.Scalars(tag)]
        for tag in accumulator.Tags()["scalars"] if tag not in without
    }


def only_after(logs, step):
    return {tag: [(s, v) for s, v in events if s > step] for tag, events in logs.items()}
