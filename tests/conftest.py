import getpass
import glob
import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import pytest
import torch

# One thread per process: two torch processes with a thread per core each slow down tenfold (OpenMP
# spin-waits) when a test runs one beside another, as the resume test does.
os.environ["OMP_NUM_THREADS"] = "1"
torch.set_num_threads(1)

# Inductor's compile cache stays where it is by default (the machine's temp dir), shared by every test and run, though
# each test gets a temp dir of its own below
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", os.path.join(tempfile.gettempdir(),
                                                              f"torchinductor_{getpass.getuser()}"))
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "algos"))
SHARED = ROOT.parent / "shared"
DAPG_DIR = SHARED / "data" / "dapg"

warnings.filterwarnings("ignore", category=DeprecationWarning)


def pytest_configure(config):
    """The suite's settings (here, so that the top level holds only the card's files): libraries' deprecation
    and user warnings (gymnasium, minari, torch) stay out of the report."""
    for category in ("DeprecationWarning", "UserWarning"):
        config.addinivalue_line("filterwarnings", f"ignore::{category}")


@pytest.fixture(autouse=True)
def minari_cache(tmp_path, monkeypatch):
    """Every test gets an empty Minari cache and a temp folder of its own (TMPDIR, for its subprocesses too), and must
    leave no maze xml in it: gymnasium-robotics writes one per maze env there, so another process's envs (a CI job
    beside this one) cannot trip the check."""
    cache = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(cache))
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setenv("TMPDIR", str(temp))
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    yield cache
    leaked = glob.glob(os.path.join(temp, "ant_maze*.xml"))
    assert not leaked, f"maze xml files left in the temp dir: {sorted(leaked)}"


# Every algorithm file in algos/; the tests that hold them all to the same promises run on each.
ALGO_FILES = ["cql", "anchor", "calql", "sac", "wsrl", "porl", "iql"]


def needs_dapg():
    return pytest.mark.skipif(not DAPG_DIR.exists(),
                              reason=f"needs the DAPG policies in {DAPG_DIR} (the project's shared/ folder; not in a user's clone)")


# The longest a test waits for a subprocess: a guard against a hang, not a speed check (no test may fail on a machine
# several times slower than this one; tests/README.md names the slowest tests and what each costs).
HANG_S = 1800


# Settings small enough for a smoke run of any algorithm file in a few seconds.
TINY = dict(offline_steps=60, online_steps=120, warmup_steps=40, batch_size=32, num_critics=3, critic_hidden=(16, 16),
            actor_hidden=(16, 16), eval_every=60, eval_episodes=1, offline_eval_every=30, log_every=20,
            checkpoint_every=30, cql_n_actions=2)


def tiny_args(module, tmp_path, name="run", **overrides):
    """The module's preset for a task (default pointmaze-umaze) shrunk to TINY, writing to tmp_path/name."""
    import dataclasses

    fields = {f.name for f in dataclasses.fields(module.Args)}  # sac.py has no offline or CQL settings
    args = dataclasses.replace(module.preset(overrides.pop("env", "pointmaze-umaze")),
                               **{k: v for k, v in TINY.items() if k in fields})
    return dataclasses.replace(args, run_dir=str(tmp_path / name), device="cpu", **overrides)


@pytest.fixture
def pointmaze_data(minari_cache):
    """A 2,000-transition PointMaze U-maze dataset in the test's Minari cache."""
    import make_dataset

    make_dataset.build_pointmaze("pointmaze-umaze", num_transitions=2000, seed=0)
    return minari_cache


class Beside:
    """A run in the background, its output in a log file: the uninterrupted run of a kill or signal test runs beside
    the interrupted one (a run is the same run under any load: one thread, no clock in its numbers)."""

    def __init__(self, argv, env, log: Path):
        self.log = log
        with open(log, "w") as out:
            self.proc = subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT)

    def finish(self) -> None:
        assert self.proc.wait(timeout=HANG_S) == 0, self.log.read_text()[-2000:]


@pytest.fixture
def beside(tmp_path):
    """beside(argv, env) starts a Beside run; one still running when the test ends (it failed) is killed."""
    started = []

    def start(argv, env):
        started.append(Beside(argv, env, tmp_path / f"beside{len(started)}.log"))
        return started[-1]

    yield start
    for run in started:
        if run.proc.poll() is None:
            run.proc.kill()
            run.proc.wait()
