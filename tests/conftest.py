import glob
import os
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "algos"))
SHARED = ROOT.parent / "shared"
DAPG_DIR = SHARED / "data" / "dapg"

warnings.filterwarnings("ignore", category=DeprecationWarning)


@pytest.fixture(autouse=True)
def minari_cache(tmp_path, monkeypatch):
    """Every test gets an empty Minari cache of its own and must leave no maze xml behind."""
    cache = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(cache))
    pattern = os.path.join(tempfile.gettempdir(), "ant_maze*.xml")
    before = set(glob.glob(pattern))
    yield cache
    leaked = set(glob.glob(pattern)) - before
    assert not leaked, f"maze xml files left in the temp dir: {sorted(leaked)}"


def needs_dapg():
    return pytest.mark.skipif(not DAPG_DIR.exists(),
                              reason=f"needs the DAPG policies in {DAPG_DIR} (the project's shared/ folder; not in a user's clone)")
