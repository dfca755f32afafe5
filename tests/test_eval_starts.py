"""--eval-starts: the bed's fixed start states, WSRL's fresh ones at every evaluation, or both; training the same with
any value, and the tables reading either (issue 47, goal 3)."""

import csv
import dataclasses
import importlib
import sys

import pytest
import torch

from checkpoint_hash import agent_hash
from conftest import ROOT, tiny_args

sys.path.insert(0, str(ROOT / "plots"))


class SeedRecorder:
    """An evaluation env that records the reset seeds it is given and scores every episode 1 (return 2)."""

    def __init__(self):
        self.seeds = []

    def run_episodes(self, policy, seeds):
        self.seeds.append(list(seeds))
        return [(1.0, 2.0)] * len(seeds)


def test_fresh_starts_are_new_at_every_evaluation_and_the_same_again(tmp_path):
    import cql

    env = SeedRecorder()
    args = dataclasses.replace(cql.preset("pointmaze-umaze"), eval_starts="both", eval_episodes=3)
    cpu = torch.device("cpu")
    assert cql.evaluations(args, None, env, "online", 0, cpu) == (1.0, 2.0, 1.0, 2.0)
    cql.evaluations(args, None, env, "online", 2500, cpu)
    cql.evaluations(args, None, env, "online", 0, cpu)  # the same evaluation again, as a resumed run plays it
    cql.evaluations(dataclasses.replace(args, seed=1), None, env, "online", 0, cpu)
    (fixed0, fresh0), (fixed1, fresh1), (fixed0b, fresh0b), (fixed_s1, fresh_s1) = zip(env.seeds[::2], env.seeds[1::2])
    assert fixed0 == fixed1 == fixed0b == fixed_s1 == [cql.EVAL_SEED + k for k in range(3)]
    assert fresh0 == fresh0b and len({*fresh0, *fresh1, *fresh_s1, *fixed0}) == 12  # new starts, another seed's too
    env.seeds.clear()
    fresh_only = cql.evaluations(dataclasses.replace(args, eval_starts="fresh"), None, env, "online", 0, cpu)
    assert fresh_only[2:] == (1.0, 2.0) and all(x != x for x in fresh_only[:2]) and env.seeds == [fresh0]


@pytest.mark.parametrize("algo", ["cql", "sac"])
def test_training_is_the_same_with_any_eval_starts(pointmaze_data, tmp_path, algo):
    import metrics
    import tables

    module = importlib.import_module(algo)
    runs = {starts: module.main(tiny_args(module, tmp_path, starts, eval_starts=starts)) for starts in ("fixed", "both")}
    assert agent_hash(str(runs["fixed"] / "final.pt")) == agent_hash(str(runs["both"] / "final.pt"))
    rows = {k: list(csv.DictReader(open(run / "evals.csv"))) for k, run in runs.items()}
    assert [r["success_rate"] for r in rows["fixed"]] == [r["success_rate"] for r in rows["both"]]
    assert "fresh_success_rate" not in rows["fixed"][0] and all(r["fresh_success_rate"] for r in rows["both"])
    fresh = metrics.read_run(runs["both"], "fresh")
    assert [f"{s}" for s in fresh.success] == [f"{float(r['fresh_success_rate'])}" for r in rows["both"]
                                                 if r["phase"] == "online"]
    with pytest.raises(metrics.RunError, match="no evaluation on fresh start states"):
        metrics.read_run(runs["fixed"], "fresh")
    text = tables.main([str(runs["both"]), "--eval-starts", "fresh"])
    assert "fresh start states" in text
