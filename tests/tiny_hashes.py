"""Final weights of tiny runs of every algorithm file, hashed, to show that a change keeps numbers bitwise (a tool, not
collected by pytest).

  OMP_NUM_THREADS=1 python tests/tiny_hashes.py > before.txt   # on the commit before the change
  OMP_NUM_THREADS=1 python tests/tiny_hashes.py > after.txt    # on the change
  diff before.txt after.txt                                     # empty: every final.pt is the same, tensor for tensor

Each case is a tiny PointMaze run (the suite's TINY settings) of one file, with variants that reach the branches a
default run does not: --utd 2 (the high-UTD update), CQL's Lagrange multiplier, ANCHOR's adaptive KL and its residual
CQL, PORL's offline replay, SAC's max-target backup. Hashes are those of tests/checkpoint_hash.py: deterministic on one
machine and thread count, not across machines.
"""

import dataclasses
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "algos"))
sys.path.insert(0, str(ROOT / "tests"))

CASES = [  # (file, name, overrides of the TINY settings)
    ("cql", "default", {}),
    ("cql", "lagrange-utd2", dict(cql_lagrange=True, utd=2)),
    ("anchor", "default", {}),
    ("anchor", "adaptive-residual-utd2", dict(kl_schedule="adaptive", alpha_on=0.5, utd=2)),
    ("calql", "default", {}),
    ("wsrl", "default", dict(online_batch_size=32)),
    ("wsrl", "utd2", dict(utd=2, online_batch_size=64)),
    ("porl", "default", dict(presample_steps=40)),
    ("porl", "offline-replay", dict(presample_steps=40, offline_ratio=0.5)),
    ("sac", "default", {}),
    ("sac", "max-backup", dict(max_target_backup=True)),
    ("iql", "default", {}),
]


def main() -> None:
    import importlib
    import contextlib
    import io

    import torch

    torch.set_num_threads(1)
    from checkpoint_hash import agent_hash
    from conftest import tiny_args

    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(tmp) / "minari")
        import make_dataset

        with contextlib.redirect_stdout(io.StringIO()):
            make_dataset.build_pointmaze("pointmaze-umaze", num_transitions=2000, seed=0)
        for algo, name, overrides in CASES:
            module = importlib.import_module(algo)
            fields = {f.name for f in dataclasses.fields(module.Args)}
            unknown = set(overrides) - fields
            if unknown:
                raise SystemExit(f"{algo}.py has no flag {sorted(unknown)} (case {name})")
            with contextlib.redirect_stdout(io.StringIO()):
                run_dir = module.main(tiny_args(module, Path(tmp), f"{algo}-{name}", **overrides))
            print(f"{algo:7s} {name:24s} {agent_hash(str(run_dir / 'final.pt'))}", flush=True)


if __name__ == "__main__":
    main()
