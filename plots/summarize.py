"""Tables and curves from run directories (their evals.csv and config.json).

  python plots/summarize.py runs/pointmaze-umaze__cql__s*            # table on stdout
  python plots/summarize.py runs/* --plot curves.png --markdown       # and success curves

Per run: the offline success (online step 0, the pretrained policy), the catastrophic failure (the
drop from the online-step-0 success to the minimum over the first --early-fraction of the online
phase, thesis §2.2; Table F.5), the same drop over the whole online phase (Table F.4's 0-400K window)
and the final success (mean over the last --final-fraction). Runs are grouped by
(env, algorithm label); --label-by adds config fields to the label (e.g. beta0 kl_schedule).
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def read_run(run_dir: Path) -> dict:
    config = json.loads((run_dir / "config.json").read_text())
    with open(run_dir / "evals.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "online"]
    steps = np.array([int(r["step"]) for r in rows])
    success = np.array([float(r["success_rate"]) for r in rows])
    return {"dir": run_dir, "config": config, "steps": steps, "success": success}


def why_skip(run_dir: Path) -> str | None:
    """Why run_dir gives no row (None if it does): runs that failed to start, or have not reached the online phase."""
    if not (run_dir / "config.json").is_file():
        return "no config.json, so not a run directory of algos/"
    try:
        json.loads((run_dir / "config.json").read_text())
    except json.JSONDecodeError as e:
        return f"config.json is not valid JSON ({e})"
    if not (run_dir / "evals.csv").is_file():
        return "no evals.csv (the run stopped before its first evaluation)"
    with open(run_dir / "evals.csv") as f:
        started_online = any(r.get("phase") == "online" and r.get("step") == "0" for r in csv.DictReader(f))
    if not started_online:
        return "no online evaluation yet (still in its offline phase?)"
    return None


def metrics(run: dict, online_steps: int, early_fraction: float, final_fraction: float) -> dict:
    steps, success = run["steps"], run["success"]
    if len(steps) == 0 or steps[0] != 0:
        raise SystemExit(f"{run['dir']}: evals.csv has no online step-0 evaluation (an unfinished run?)")
    early = success[steps <= early_fraction * online_steps]
    final = success[steps >= (1 - final_fraction) * online_steps]
    return {"offline": success[0], "catastrophic": max(0.0, success[0] - early.min()),
            "catastrophic_all": max(0.0, success[0] - success.min()),
            "final": final.mean() if len(final) else float("nan"), "done": steps[-1] >= online_steps}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run directories")
    p.add_argument("--early-fraction", type=float, default=0.25, help="window of the catastrophic failure (thesis: 100K of 400K)")
    p.add_argument("--final-fraction", type=float, default=0.125, help="window of the final success (thesis: 50K of 400K)")
    p.add_argument("--label-by", nargs="*", default=[], help="config fields that tell variants apart")
    p.add_argument("--markdown", action="store_true", help="print a markdown table")
    p.add_argument("--plot", type=Path, default=None, help="write mean success curves to this image")
    a = p.parse_args()
    groups = defaultdict(list)
    for run_dir in a.runs:
        problem = why_skip(run_dir)
        if problem:
            print(f"skipping {run_dir}: {problem}")
            continue
        run = read_run(run_dir)
        cfg = run["config"]
        label = cfg.get("algo", run_dir.name.split("__")[1] if "__" in run_dir.name else "?")
        label += "".join(f" {k}={cfg[k]}" for k in a.label_by if k in cfg)  # fields this algorithm has
        run["metrics"] = metrics(run, cfg["online_steps"], a.early_fraction, a.final_fraction)
        groups[(cfg["env"], label)].append(run)
    sep = " | " if a.markdown else "  "
    header = ["env", "variant", "seeds", "offline success", f"catastrophic failure (first {a.early_fraction:.0%})",
              "catastrophic failure (whole run)", "final success", "per seed (offline/CF/final)"]
    print(("| " if a.markdown else "") + sep.join(header) + (" |" if a.markdown else ""))
    if a.markdown:
        print("|" + "---|" * len(header))
    columns = ("offline", "catastrophic", "catastrophic_all", "final")
    for (env, label), runs in sorted(groups.items()):
        m = {k: np.array([r["metrics"][k] for r in runs]) for k in columns}
        per_seed = ", ".join(f"s{r['config']['seed']}: {r['metrics']['offline']:.2f}/{r['metrics']['catastrophic']:.2f}/"
                             f"{r['metrics']['final']:.2f}" + ("" if r["metrics"]["done"] else " (unfinished)") for r in runs)
        cells = [env, label, str(len(runs))] + [f"{m[k].mean():.2f} ± {m[k].std(ddof=1) / np.sqrt(len(runs)) if len(runs) > 1 else 0:.2f}"
                                               for k in columns] + [per_seed]
        print(("| " if a.markdown else "") + sep.join(cells) + (" |" if a.markdown else ""))
    if a.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        envs = sorted({env for env, _ in groups})
        fig, axes = plt.subplots(1, len(envs), figsize=(6 * len(envs), 5), squeeze=False)
        for ax, env in zip(axes[0], envs):
            for (e, label), runs in sorted(groups.items()):
                if e != env:
                    continue
                length = min(len(r["steps"]) for r in runs)
                curves = np.stack([r["success"][:length] for r in runs])
                mean, se = curves.mean(0), curves.std(0) / np.sqrt(len(runs))
                ax.plot(runs[0]["steps"][:length], mean, label=label)
                ax.fill_between(runs[0]["steps"][:length], mean - se, mean + se, alpha=0.2)
            ax.set(title=env, xlabel="online env step", ylabel="success rate", ylim=(-0.05, 1.05))
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15))  # below the axes, off the curves
        fig.tight_layout()
        fig.savefig(a.plot, dpi=120)
        print(f"wrote {a.plot}")


if __name__ == "__main__":
    main()
