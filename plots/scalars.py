"""TensorBoard scalars of run directories as small CSV files, so that a result can be committed and redrawn.

  python plots/scalars.py runs/sweeps/pen-binary-cpu/pen-binary/anchor-*/s*/ --tags anchor/kl anchor/beta

Writes RUN_DIR/scalars.csv (step, then one column per tag; empty where a tag has no value at that step) from
the run's event files, every logged point (TensorBoard's loader would otherwise keep a sample of 1,000).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import metrics  # noqa: E402


def read_scalars(run_dir: Path, tags: list[str]) -> dict[str, dict[int, float]]:
    """tag -> {step: value} from the run's TensorBoard events (the last value where a step repeats, as on resume)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    if not list(Path(run_dir).glob("events.out.tfevents.*")):
        raise SystemExit(f"{run_dir}: no TensorBoard event files")
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    logged = set(events.Tags()["scalars"])
    missing = [t for t in tags if t not in logged]
    if missing:
        raise SystemExit(f"{run_dir}: no scalar {', '.join(missing)}; it logged: {', '.join(sorted(logged))}")
    return {t: {e.step: e.value for e in events.Scalars(t)} for t in tags}


def write_scalars(run_dir: Path, tags: list[str]) -> Path:
    series = read_scalars(run_dir, tags)
    steps = sorted(set().union(*(s.keys() for s in series.values())))
    path = Path(run_dir) / "scalars.csv"

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["step", *tags])
            for step in steps:
                writer.writerow([step, *(f"{series[t][step]:.6g}" if step in series[t] else "" for t in tags)])

    metrics.write_output(path, write)
    return path


def main(argv: list[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run directories (with TensorBoard event files)")
    p.add_argument("--tags", nargs="+", required=True, help="scalar tags, e.g. anchor/kl anchor/beta losses/q_data")
    a = p.parse_args(argv)
    written = [write_scalars(d, a.tags) for d in a.runs]
    for path in written:
        print(f"wrote {path}", file=sys.stderr)
    return written


if __name__ == "__main__":
    main()
