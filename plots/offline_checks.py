"""Two checks of offline checkpoints that need no online run (issue 47, goal 4).

  python plots/offline_checks.py runs/.../offline-cql-*/s*/ runs/.../offline-calql-*/s*/ runs/.../offline-iql-*/s*/

Each argument is an offline run directory (its config.json and offline.pt). On the run's own offline data
(data.load_dataset, so Cal-QL's processing where the task has it):
  q: Q(s, a) of the dataset's actions (ensemble mean) against the Monte-Carlo return-to-go G(s, a) of the same
     row (data.mc_returns, the run's gamma), over all rows and over the rows before a success (a sparse task's
     r_neg steps), and Q(s, pi(s)) of the policy's mean action against the same G. Cal-QL's argument (Nakamoto
     et al. 2023, §4): a CQL critic far below G has to unlearn that pessimism online, and its actor follows the
     rising Q for a while, which is CQL's early drop.
  std: (IQL's runs) the learned action std, mean over the data's states, against the data's own spread per
     action dimension.
Prints one table per check (markdown) and, with -o, writes them to a CSV.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "algos"))
import metrics  # noqa: E402

ALGOS = ("cql", "calql", "anchor", "wsrl", "porl", "iql", "sac")


def read_config(run_dir: Path) -> dict:
    """config.json of an offline run of algos/ with its offline.pt, or RunError saying what is missing."""
    try:
        config = json.loads((run_dir / "config.json").read_text())
    except OSError:
        raise metrics.RunError("no readable config.json, so not a run directory of algos/") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise metrics.RunError(f"config.json is not valid JSON ({e})") from None
    if not isinstance(config, dict) or config.get("algo") not in ALGOS:
        raise metrics.RunError(f"config.json names no algo of algos/ ({', '.join(ALGOS)})")
    if not (run_dir / "offline.pt").is_file():
        raise metrics.RunError("no offline.pt (its offline phase has not finished)")
    return config


def load_offline_agent(run_dir: Path):
    """The run's module, Args, its agent with offline.pt's weights (in eval mode) and its offline data."""
    import torch

    import data

    config = read_config(run_dir)
    module = importlib.import_module(config["algo"])
    fields = {f.name for f in dataclasses.fields(module.Args)}
    args = module.Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in config.items() if k in fields})
    try:
        checkpoint = torch.load(run_dir / "offline.pt", map_location="cpu", weights_only=True)
    except Exception as e:  # torch speaks of zip archives and pickles
        raise metrics.RunError(f"offline.pt is not a readable checkpoint ({type(e).__name__}): a partial copy?") from None
    weights = [(f"{name}.{k}", v) for name, part in checkpoint.get("agent", {}).items()
               for k, v in (part.items() if isinstance(part, dict) else [("", part)]) if torch.is_tensor(v)]
    bad = [name for name, v in weights if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:  # its checks would print nan: refused, as the algorithm files refuse it
        raise metrics.RunError(f"offline.pt: {len(bad)} of the agent's tensors hold NaN or inf ({', '.join(bad[:3])}): "
                               "a diverged or damaged checkpoint")
    arch = checkpoint["architecture"]
    make = getattr(module, "make_iql_agent", None) or module.make_agent
    agent = make(args, arch["obs_dim"], arch["act_dim"], torch.device("cpu"))
    module.load_agent_state(agent, checkpoint["agent"])
    agent.actor.eval()
    agent.critic.eval()
    return module, args, agent, data.load_dataset(args.env, args.dataset)


def batched(fn, *arrays, size: int = 4096) -> np.ndarray:
    """fn over row chunks of the arrays (as float32 tensors), concatenated along the last axis."""
    import torch

    out = []
    with torch.no_grad():
        for start in range(0, len(arrays[0]), size):
            out.append(fn(*(torch.as_tensor(a[start:start + size], dtype=torch.float32) for a in arrays)).numpy())
    return np.concatenate(out, axis=-1)


def correlation(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson's r, NaN where either side is constant."""
    return float(np.corrcoef(x, y)[0, 1]) if x.std() > 0 and y.std() > 0 else float("nan")


def q_check(run_dir: Path, loaded) -> dict:
    """Q on the dataset's rows against their MC returns, over every row and over the rows that are not a success
    step (sparse tasks: reward r_neg; there the critic's value is a guess about the future, not the reward), and
    Q(s, pi(s)) of the policy's mean action against the same returns. loaded: load_offline_agent(run_dir)."""
    import data

    module, args, agent, offline = loaded
    task = data.get_task(args.env)
    returns = data.mc_returns(offline.rewards, offline.trajectory_ends, args.gamma, task.sparse_negative_reward)
    q_data = batched(lambda o, a: agent.critic(o, a).mean(0), offline.observations, offline.actions)  # [N]
    q_policy = batched(lambda o: agent.critic(o, agent.actor.act(o, deterministic=True)).mean(0),
                       offline.observations)  # [N]
    gap = q_data - returns
    before = offline.rewards == task.sparse_negative_reward if task.sparse_negative_reward is not None else \
        np.ones(len(returns), bool)  # the rows that are not a success step
    return {"run": str(run_dir), "algo": module.ALGO, "seed": args.seed, "rows": len(returns),
            "mc_return": float(returns.mean()), "q_data": float(q_data.mean()), "q_minus_mc": float(gap.mean()),
            "share_q_below_mc": float((gap < 0).mean()), "corr_q_mc": correlation(q_data, returns),
            "rows_before_success": int(before.sum()), "mc_return_before": float(returns[before].mean()),
            "q_minus_mc_before": float(gap[before].mean()), "share_below_before": float((gap[before] < 0).mean()),
            "q_pi": float(q_policy.mean()), "q_pi_minus_mc": float((q_policy - returns).mean())}


def std_check(run_dir: Path, loaded) -> dict:
    """The actor's learned std on the data's states against the data's action spread, per action dimension.
    loaded: load_offline_agent(run_dir)."""
    import torch

    module, args, agent, offline = loaded

    def stds(o: torch.Tensor) -> torch.Tensor:
        return agent.actor(o)[1].exp().T  # (mean, log_std): [A, chunk]

    learned = batched(stds, offline.observations).mean(1)  # [A]: mean over the states
    spread = offline.actions.std(0)  # [A]
    return {"run": str(run_dir), "algo": module.ALGO, "seed": args.seed, "rows": len(offline),
            "learned_std": float(learned.mean()), "learned_std_min": float(learned.min()),
            "learned_std_max": float(learned.max()), "data_action_std": float(spread.mean()),
            "ratio": float((learned / np.maximum(spread, 1e-6)).mean())}


def table(rows: list[dict], columns: list[str]) -> str:
    def cell(v) -> str:
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r[c]) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    import data

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="offline run directories (config.json, offline.pt)")
    parser.add_argument("-o", "--output", type=Path, help="a CSV of both checks' rows")
    args = parser.parse_args(argv)
    q_rows, std_rows = [], []
    for run_dir in args.runs:
        try:
            loaded = load_offline_agent(run_dir)
            q_rows.append(q_check(run_dir, loaded))
            if loaded[0].ALGO == "iql":  # the one Gaussian actor whose std is learned apart
                std_rows.append(std_check(run_dir, loaded))
        except (metrics.RunError, data.DatasetError) as e:  # a missing dataset says how to get it
            raise SystemExit(f"error: {run_dir}: {e}")
    if q_rows:
        print(table(q_rows, ["algo", "seed", "mc_return", "q_data", "q_minus_mc", "share_q_below_mc", "corr_q_mc",
                             "mc_return_before", "q_minus_mc_before", "share_below_before", "q_pi", "q_pi_minus_mc"]))
    if std_rows:
        print(table(std_rows, ["algo", "seed", "learned_std", "learned_std_min", "learned_std_max",
                               "data_action_std", "ratio"]))
    if args.output:
        rows = [{"check": "q", **r} for r in q_rows] + [{"check": "std", **r} for r in std_rows]
        fields = list(dict.fromkeys(k for r in rows for k in r))

        def write(tmp: Path) -> None:
            with open(tmp, "w", newline="") as f:
                writer = csv.DictWriter(f, fields)
                writer.writeheader()
                writer.writerows(rows)

        metrics.write_output(args.output, write)


if __name__ == "__main__":
    main()
