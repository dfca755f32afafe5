"""Critic diagnostics of thesis §3.3 (Fig. 3.6-3.7) from runs made with --diagnostics.

  python plots/diagnostics.py runs/sweeps/pen-binary-cpu/pen-binary/cql-noalpha-*/s*/ -o diag.png

Per run and per saved snapshot t (diagnostics/step_{t}.pt: actor pi_t and critic Q_t), on up to --states
states of the online buffer collected by step t (drawn with a fixed seed from the final checkpoint's buffer):
  Delta_t(s)     = Q_t(s, a_t) - Q_t(s, a_off)          a_t ~ pi_t(.|s), a_off ~ pi_off(.|s)
  Delta_final(s) = Q_final(s, a_t) - Q_final(s, a_off)  Q_final: the critic of final.pt
  SQOR(t) = share of states with Delta_t > 0 and Delta_final < 0
  SQOG(t) = mean |Delta_t - Delta_final| over the states where the two signs differ (0 if none)
  delta_mean(t) = the mean of Delta_t: how much Q_t prefers pi_t's actions to pi_off's on the online states
  critic_shift(t) = KL(softmax Q_off || softmax Q_t) over each state's buffer action and the fixed uniform actions
                 of Eq. 3.5 (the files' critic_shift_kl; a run with an offline phase)
Q is the ensemble mean; pi_off the offline checkpoint's actor (--load-offline, else the run's offline.pt), Q_off
its critic. Writes RUN_DIR/sqor_sqog.csv (a run without snapshots, such as a committed result, is drawn from the
one it has) and a figure: success, SQOR, SQOG, the mean of Delta_t, the critic shift (from diagnostics.csv where
a run of an earlier version logged it there, on its last batch), and from diagnostics.csv
the Q-update volatility (and anchor.py's KL to pi_off and its weight beta where
plots/scalars.py has written them to scalars.csv), mean over the seeds of each variant (shaded: min to max),
the step of the largest drop of the mean success marked by a dashed line in every row.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import importlib
import re
import sys
import textwrap
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "algos"))
import metrics  # noqa: E402


def preference_gaps(critic, obs, a_t, a_off):
    """Q(s, a_t) - Q(s, a_off) with Q the ensemble mean: [N]."""
    return critic(obs, a_t).mean(0) - critic(obs, a_off).mean(0)


def sqor_sqog(delta_t, delta_final) -> tuple[float, float]:
    """The spurious Q-optimism ratio and gap of §3.3 from the two preference gaps over the same states."""
    delta_t, delta_final = np.asarray(delta_t, dtype=float), np.asarray(delta_final, dtype=float)
    sqor = float(np.mean((delta_t > 0) & (delta_final < 0)))
    mismatch = np.sign(delta_t) != np.sign(delta_final)
    sqog = float(np.abs(delta_t - delta_final)[mismatch].mean()) if mismatch.any() else 0.0
    return sqor, sqog


def build_agent(run_dir: Path, device="cpu"):
    """The run's algorithm module and a fresh agent of its architecture (weights are loaded by the caller)."""
    import torch

    config = metrics.read_run(run_dir).config
    module = importlib.import_module(config["algo"])
    fields = {f.name: f for f in dataclasses.fields(module.Args)}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items() if k in fields}
    args = module.Args(**values)
    final = torch.load(run_dir / "final.pt", map_location=device, weights_only=True)
    arch = final["architecture"]
    make = getattr(module, "make_iql_agent", None) or module.make_agent
    return module, args, make(args, arch["obs_dim"], arch["act_dim"], torch.device(device)), final


def run_diagnostics(run_dir: Path, num_states: int = 1000, seed: int = 0) -> list[dict]:
    """SQOR and SQOG at every snapshot of a --diagnostics run; also written to RUN_DIR/sqor_sqog.csv."""
    import torch

    run_dir = Path(run_dir)
    snapshots = sorted((run_dir / "diagnostics").glob("step_*.pt"), key=lambda p: int(re.findall(r"\d+", p.name)[0]))
    if not snapshots:
        raise metrics.RunError("no diagnostics/step_*.pt snapshots (run it with --diagnostics)")
    if not (run_dir / "final.pt").exists():
        raise metrics.RunError("no final.pt yet (SQOR / SQOG need the final critic)")
    module, args, agent, final = build_agent(run_dir)
    offline_path = Path(args.load_offline) if args.load_offline else run_dir / "offline.pt"
    offline_actor = copy.deepcopy(agent.actor)
    offline_actor.load_state_dict(torch.load(offline_path, map_location="cpu", weights_only=True)["agent"]["actor"])
    final_critic = copy.deepcopy(agent.critic)
    final_critic.load_state_dict(final["agent"]["critic"])
    buffer = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True)["online_buffer"]
    shift_kl = getattr(module, "critic_shift_kl", None) or importlib.import_module("cql").critic_shift_kl
    offline_critic, fixed_actions = None, None
    if args.load_offline or (getattr(args, "offline_steps", 0) and offline_path.exists()):  # sac.py has no Q_off
        offline_critic = copy.deepcopy(agent.critic)
        offline_critic.load_state_dict(torch.load(offline_path, map_location="cpu", weights_only=True)["agent"]["critic"])
        fixed_actions = importlib.import_module("cql").fixed_shift_actions(
            getattr(args, "critic_shift_actions", 10), buffer["actions"].shape[1], args.seed, torch.device("cpu"))
    rows = []
    for path in snapshots:
        snapshot = torch.load(path, map_location="cpu", weights_only=True)
        step = snapshot["step"]
        available = min(step, buffer["size"])
        if available == 0:
            continue  # no online state has been collected at step 0
        generator = torch.Generator().manual_seed(seed + step)
        idx = torch.randperm(available, generator=generator)[:num_states]
        obs = buffer["obs"][idx]
        agent.actor.load_state_dict(snapshot["actor"])
        agent.critic.load_state_dict(snapshot["critic"])
        with torch.no_grad():
            torch.manual_seed(seed + step)  # the policies sample from torch's global stream
            a_t, a_off = agent.actor.eval().act(obs, deterministic=False), offline_actor.eval().act(obs, deterministic=False)
            delta_t = preference_gaps(agent.critic, obs, a_t, a_off).numpy()
            delta_final = preference_gaps(final_critic, obs, a_t, a_off).numpy()
            shift = (float(shift_kl(agent.critic, offline_critic, obs, buffer["actions"][idx], fixed_actions))
                     if offline_critic is not None else float("nan"))
        sqor, sqog = sqor_sqog(delta_t, delta_final)
        rows.append({"step": step, "sqor": sqor, "sqog": sqog, "delta_mean": float(delta_t.mean()), "states": len(idx),
                     "critic_shift": shift})

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, ["step", "sqor", "sqog", "delta_mean", "states", "critic_shift"])
            writer.writeheader()
            writer.writerows(rows)

    metrics.write_output(run_dir / "sqor_sqog.csv", write)
    return rows


def read_sqor_csv(run_dir: Path) -> list[dict] | None:
    """The rows run_diagnostics wrote earlier (a committed result has the CSV, not the snapshots); None if absent."""
    path = Path(run_dir) / "sqor_sqog.csv"
    if not path.exists():
        return None
    with open(path) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def read_diagnostics_csv(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """column -> (steps, values) from diagnostics.csv, and from scalars.csv (plots/scalars.py) where there is one."""
    columns = {}
    for name in ("diagnostics.csv", "scalars.csv"):
        path = Path(run_dir) / name
        if not path.exists():
            continue
        with open(path) as f:
            rows = list(csv.DictReader(f))
        for key in (rows[0] if rows else {}):
            kept = [r for r in rows if r[key] != ""]
            if key != "step":
                columns[key] = (np.array([float(r["step"]) for r in kept]), np.array([float(r[key]) for r in kept]))
    return columns


def largest_drop_step(steps: np.ndarray, success: np.ndarray) -> int:
    """The evaluation step right after the largest fall between two consecutive evaluations."""
    drops = success[:-1] - success[1:]
    return int(steps[1:][np.argmax(drops)]) if len(drops) else int(steps[0])


def plot(groups: dict, path: Path) -> dict[str, int]:
    """groups: label -> [(run, sqor rows, diagnostics columns)]; returns the marked step per label."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [("success", "success rate"), ("sqor", "SQOR"), ("sqog", "SQOG"), ("delta_mean", "Q(s, pi) - Q(s, pi_off)"),
            ("q_volatility", "Q-update volatility"), ("critic_shift", "critic shift KL(Q_off || Q)"),
            ("anchor/kl", "KL(pi || pi_off)"), ("anchor/beta", "beta")]
    logged = set().union(*(d for members in groups.values() for _, _, d in members))
    rows = [row for row in rows if row[0] in ("success", "sqor", "sqog", "delta_mean") or row[0] in logged]
    fig, axes = plt.subplots(len(rows), len(groups), figsize=(4.5 * len(groups), 2.2 * len(rows)), squeeze=False,
                             sharex="col")
    marks = {}
    for col, (label, members) in enumerate(sorted(groups.items())):
        def band(ax, series):  # series: [(x, y)] per seed, on their common x
            common = sorted(set.intersection(*(set(x.tolist()) for x, _ in series)))
            if not common:
                return
            ys = np.stack([y[np.isin(x, common)] for x, y in series])
            ax.plot(common, ys.mean(0))
            ax.fill_between(common, ys.min(0), ys.max(0), alpha=0.2, linewidth=0)
        success = [(r.steps, r.success) for r, _, _ in members]
        common = sorted(set.intersection(*(set(x.tolist()) for x, _ in success)))
        mean_success = np.stack([y[np.isin(x, common)] for x, y in success]).mean(0)
        marks[label] = largest_drop_step(np.array(common), mean_success)
        for row, (key, title) in enumerate(rows):
            ax = axes[row][col]
            if key == "success":
                band(ax, success)
            elif key in ("sqor", "sqog", "delta_mean"):
                band(ax, [(np.array([x["step"] for x in s]), np.array([x[key] for x in s])) for _, s, _ in members if s])
            else:
                band(ax, [d[key] for _, _, d in members if key in d])
            if key == "critic_shift" and ax.lines and all((line.get_ydata() > 0).all() for line in ax.lines):
                ax.set_yscale("log")  # it spans orders of magnitude between penalty strengths
            ax.axvline(marks[label], color="k", linestyle="--", linewidth=0.8)
            ax.set_ylabel(title, fontsize=8)
            if row == 0:
                title = f"{label} ({len(members)} seed{'s' * (len(members) != 1)})"
                ax.set_title(textwrap.fill(title, 48), fontsize=9)
        axes[-1][col].set_xlabel("online env step")
    fig.tight_layout()
    metrics.write_output(path, lambda tmp: fig.savefig(tmp, dpi=72))  # up to 8 rows per variant: a small file still
    plt.close(fig)
    return marks


def main(argv: list[str] | None = None) -> dict[str, int]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run directories made with --diagnostics")
    p.add_argument("-o", "--out", type=Path, required=True, help="image file to write")
    p.add_argument("--states", type=int, default=1000, help="online-buffer states per snapshot")
    a = p.parse_args(argv)
    metrics.check_image_output(a.out, "-o")
    runs, skipped = metrics.load_runs(a.runs)
    labels = metrics.label_runs(runs)
    groups = defaultdict(list)
    for run in runs:
        try:
            rows = run_diagnostics(run.dir, a.states)
        except metrics.RunError as e:
            rows = read_sqor_csv(run.dir)  # no snapshots (a committed result): the SQOR / SQOG computed before
            if rows is None:
                skipped.append(f"skipping {run.dir}: {e}")
                continue
            print(f"{run.dir}: {e}; using its sqor_sqog.csv", file=sys.stderr)
        columns = read_diagnostics_csv(run.dir)
        shifts = [(r["step"], r["critic_shift"]) for r in rows if "critic_shift" in r and not np.isnan(r["critic_shift"])]
        if "critic_shift" not in columns and shifts:  # computed from the snapshots (runs of earlier versions logged it)
            columns["critic_shift"] = tuple(np.array(c, dtype=float) for c in zip(*shifts))
        groups[f"{run.task}: {labels[run.dir]}"].append((run, rows, columns))
    for line in skipped:
        print(line, file=sys.stderr)
    if not groups:
        raise SystemExit("no run with diagnostics snapshots and a final.pt among the arguments")
    marks = plot(groups, a.out)
    for label, step in marks.items():
        print(f"{label}: largest drop of the mean success at online step {step}")
    print(f"wrote {a.out}")
    return marks


if __name__ == "__main__":
    main()
