"""Bad inputs and faults a new user meets, each answered in one line before anything is written: a folder of the
user's is never taken for a run, a checkpoint says what wrote it, a dataset's bad row is named where it is in the
file, tables and sweeps refuse what would mislabel or hang (issue 46; algos/README.md, "What is refused")."""

import dataclasses
import importlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import data
from conftest import HANG_S, ROOT, tiny_args
from test_runs import no_dataset  # noqa: F401 (a fixture: the dataset must not load before a refusal)

ALGOS = ROOT / "algos"
sys.path.insert(0, str(ROOT / "plots"))


def refused(call, says):
    """call() exits with status 2 and a one-line message holding `says`."""
    with pytest.raises(SystemExit) as refusal:
        call()
    message = str(refusal.value)
    assert refusal.value.code == 2 and "\n" not in message and says in message, (refusal.value.code, message)
    return message


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ---- 1. a run never deletes anything ----
def test_a_folder_that_holds_files_is_never_written_into(pointmaze_data, tmp_path):
    """The user's folder and a finished run's alike: a start there is refused in one line and nothing changes;
    --overwrite no longer exists (rm -r the folder to start again)."""
    import cql

    mine = tmp_path / "mine"
    (mine / "diagnostics").mkdir(parents=True)
    (mine / "config.json").write_text(json.dumps({"env": "pointmaze-umaze", "lr": 3e-4}))  # the user's own settings
    (mine / "diagnostics" / "my_plot.png").write_text("the user's own")
    run = cql.main(tiny_args(cql, tmp_path, "run", online_steps=0))
    for folder in (mine, run):
        before = snapshot(folder)
        refused(lambda: cql.main(tiny_args(cql, tmp_path, folder.name, seed=1)), f"--run-dir {folder} holds files "
                f"already")
        assert snapshot(folder) == before
    with pytest.raises(SystemExit):
        cql.resolve_args(["--run-dir", str(run), "--overwrite"])  # tyro: no such flag


# ---- 2. --resume keeps every flag it is not given ----
def test_resume_keeps_the_runs_threads_and_device(tmp_path, no_dataset):
    import cql

    run = tmp_path / "run"
    run.mkdir()
    config = {"algo": "cql", **dataclasses.asdict(tiny_args(cql, tmp_path, "run", threads=1))}
    (run / "config.json").write_text(json.dumps(config))
    resumed = cql.resolve_args(["--resume", str(run)])
    assert (resumed.threads, resumed.device) == (1, "cpu")
    assert cql.resolve_args(["--resume", str(run), "--threads", "2"]).threads == 2  # passed: it applies


# ---- 3. and 6. datasets ----
def door_hdf5(path: Path, rows: int = 12, **columns):
    """A D4RL-format door-binary file: two 6-step trajectories, the first never succeeding (Cal-QL's processing drops
    it), the second succeeding at its step 3; columns overrides any key."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(rows + 1, 39)).astype(np.float32)
    rewards = -np.ones(rows)
    rewards[rows // 2 + 3] = 0.0
    cols = dict(observations=obs[:-1], next_observations=obs[1:], actions=rng.uniform(-1, 1, (rows, 28)),
                rewards=rewards, terminals=np.zeros(rows, bool), timeouts=np.arange(rows) % 6 == 5)
    cols.update(columns)
    with h5py.File(path, "w") as f:
        for key, value in cols.items():
            f[key] = value
    return cols


def refuses_dataset(path, says, task="door-binary"):
    with pytest.raises(data.DatasetError) as err:
        data.load_dataset(task, str(path))
    assert says in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_infinite_actions_are_refused_not_clipped(tmp_path):
    path = tmp_path / "inf.hdf5"
    actions = np.random.default_rng(1).uniform(-1, 1, (12, 28))
    actions[9, 4] = -np.inf
    door_hdf5(path, actions=actions)
    refuses_dataset(path, "key 'actions' holds a non-finite value (nan or inf), first at row 9 of the file")


def test_a_bad_value_is_named_at_its_row_in_the_file(tmp_path):
    """Row 8 of the file is row 2 of what Cal-QL's processing keeps (the first trajectory never succeeds)."""
    path = tmp_path / "nan.hdf5"
    cols = door_hdf5(path)
    cols["observations"][8, 0] = np.nan
    door_hdf5(path, observations=cols["observations"])
    refuses_dataset(path, "first at row 8 of the file")


@pytest.mark.parametrize("change, says", [
    (lambda c: dict(next_observations=c["next_observations"][:-1]), "key 'next_observations' has 11 rows but"),
    (lambda c: dict(next_observations=c["next_observations"][:, :38]), "each row needs the same width"),
    (lambda c: dict(rewards=np.array([b"-1"] * 12)), "key 'rewards' holds |S2 values, not numbers"),
])
def test_hdf5_columns_that_disagree_are_refused(tmp_path, change, says):
    path = tmp_path / "bad.hdf5"
    door_hdf5(path, **change(door_hdf5(path)))
    refuses_dataset(path, says)


def test_a_damaged_hdf5_is_refused_in_one_line(tmp_path):
    path = tmp_path / "damaged.hdf5"
    door_hdf5(path, rows=600)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2: len(raw) // 2 + 4096] = b"\xff" * 4096  # inside the data, past the header h5py opens
    path.write_bytes(bytes(raw))
    with pytest.raises(data.DatasetError) as err:
        data.load_dataset("door-binary", str(path))
    assert "\n" not in str(err.value) and ("cannot be read" in str(err.value) or "non-finite" in str(err.value)
                                           or "not a readable" in str(err.value)), str(err.value)


def awac_npy(path: Path, **changes):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(7, 39))
    rewards = -np.ones(6)
    rewards[4] = 0.0
    trajectory = dict(observations=obs[:-1], next_observations=obs[1:], actions=rng.uniform(-1, 1, (6, 28)),
                      rewards=rewards)
    trajectory.update(changes)
    np.save(path, np.array([trajectory], dtype=object), allow_pickle=True)


def test_awac_trajectories_whose_columns_disagree_are_refused(tmp_path):
    path = tmp_path / "demo.npy"
    awac_npy(path)
    assert len(data.load_dataset("door-binary", str(path))) == 5  # cut after its last success
    obs = np.random.default_rng(0).normal(size=(7, 39))
    awac_npy(path, actions=np.zeros((5, 28)))
    refuses_dataset(path, "trajectory 0: its keys disagree (observations 6, next_observations 6, actions 5")
    awac_npy(path, observations=np.roll(obs[:-1], 1, axis=0))  # observations shifted one row against the rest
    refuses_dataset(path, "next_observations[t] differs from observations[t + 1] at 5 of its 5 steps")
    actions = np.zeros((6, 28))
    actions[2, 3] = np.inf
    awac_npy(path, actions=actions)
    refuses_dataset(path, "key 'actions' holds a non-finite value (nan or inf), first at row 2 of trajectory 0")


def test_terminals_only_on_success_steps_and_what_the_processing_drops_is_said(tmp_path, capsys):
    """A terminal on a step that is not a success (here every step: the processing would keep 1 row of 12, silently
    for the wrong reason) is refused at its first row; the routine line gives rows and trajectories."""
    path = tmp_path / "terminal-everywhere.hdf5"
    door_hdf5(path, terminals=np.ones(12, bool))
    refuses_dataset(path, "a terminal on a step that is not a success, first at row 0 of the file (11 such rows)")
    door_hdf5(path := tmp_path / "plain.hdf5")
    loaded = data.load_dataset("door-binary", str(path))
    assert len(loaded) == 4 and "Cal-QL's processing kept 4 of 12 rows and 1 of 2 trajectories (it drops" in \
        capsys.readouterr().out


def test_a_fifo_a_device_a_repeated_file_and_an_empty_path_are_refused(tmp_path):
    """A FIFO as --dataset would hang for ever, /dev/zero never end; the same .npy twice doubles the data."""
    fifo = tmp_path / "fifo.hdf5"
    os.mkfifo(fifo)
    refuses_dataset(fifo, "not a regular file (a FIFO, a device or a socket)")
    os.mkfifo(tmp_path / "fifo.npy")
    refuses_dataset(tmp_path / "fifo.npy", "not a regular file")
    refuses_dataset("/dev/zero", "--dataset /dev/zero: not a regular file")
    demo = tmp_path / "demo.npy"
    awac_npy(demo)
    refuses_dataset(f"{demo},{demo}", f"names {demo} twice, which would count its transitions twice")
    refuses_dataset(f"{demo},", "holds an empty path (a comma too many?)")


def test_a_folder_or_an_unknown_file_as_dataset_is_refused(tmp_path):
    refuses_dataset(tmp_path, "a folder; give a D4RL-format .hdf5 file")
    (tmp_path / "data.csv").write_text("1,2,3")
    refuses_dataset(tmp_path / "data.csv", "a file neither .hdf5 / .h5 (D4RL format) nor .npy")


# ---- 4. and 5. checkpoints ----
@pytest.fixture
def pretrained(pointmaze_data, tmp_path):
    import cql

    return cql.main(tiny_args(cql, tmp_path, "offline", online_steps=0))


def test_a_checkpoint_with_nan_weights_is_refused(pretrained, tmp_path):
    import anchor

    for name in ("offline.pt", "checkpoint.pt"):
        checkpoint = torch.load(pretrained / name, weights_only=False)
        checkpoint["agent"]["actor"][next(iter(checkpoint["agent"]["actor"]))].view(-1)[0] = float("nan")
        torch.save(checkpoint, pretrained / name)
    refused(lambda: anchor.main(tiny_args(anchor, tmp_path, "online", load_offline=str(pretrained / "offline.pt"))),
            "1 of the agent's tensors hold NaN or inf (actor.")
    assert not (tmp_path / "online").exists()
    import cql

    refused(lambda: cql.main(cql.resolve_args(["--resume", str(pretrained)])), "hold NaN or inf")


def test_a_checkpoint_says_what_wrote_it(pretrained, tmp_path):
    import anchor
    import cql

    checkpoint = torch.load(pretrained / "checkpoint.pt", weights_only=False)
    assert (checkpoint["algo"], checkpoint["torch_version"]) == ("cql", torch.__version__)
    assert checkpoint["architecture"]["num_critics"] == 3
    other = tmp_path / "anchor-run"
    other.mkdir()
    config = json.loads((pretrained / "config.json").read_text())
    shutil.copy(pretrained / "checkpoint.pt", other)  # cql.py's checkpoint in a run directory of anchor.py
    (other / "config.json").write_text(json.dumps({**config, **{k: v for k, v in dataclasses.asdict(
        anchor.preset("pointmaze-umaze")).items() if k not in config}, "algo": "anchor", "run_dir": str(other)}))
    refused(lambda: anchor.main(anchor.resolve_args(["--resume", str(other)])),
            "another run's checkpoint than its folder's config.json says (algo: checkpoint 'cql', config.json 'anchor')")
    (pretrained / "config.json").write_text(json.dumps({**config, "num_critics": 4}))  # config.json edited
    refused(lambda: cql.main(cql.resolve_args(["--resume", str(pretrained)])),
            "checkpoint.pt does not fit this run: num_critics: checkpoint 3, this run 4 (pass the matching flags)")
    (pretrained / "config.json").write_text(json.dumps({**config, "alpha_on": 1.5}))
    refused(lambda: cql.main(cql.resolve_args(["--resume", str(pretrained)])),
            "another run's checkpoint than its folder's config.json says (alpha_on: checkpoint 5.0, config.json 1.5)")


class RunsCode:
    """Unpickled, it runs a shell command: what a shared offline.pt could hold (issue 67)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_checkpoint_that_would_run_code_is_refused_unrun(pretrained, tmp_path):
    import anchor
    import cql

    marker = tmp_path / "pwned"
    for name in ("offline.pt", "checkpoint.pt"):
        checkpoint = torch.load(pretrained / name, weights_only=True)
        torch.save({**checkpoint, "note": RunsCode(marker)}, pretrained / name)
    refused(lambda: anchor.main(tiny_args(anchor, tmp_path, "online", load_offline=str(pretrained / "offline.pt"))),
            "holds a pickled object, not only tensors and plain values (GLOBAL posix.system")
    refused(lambda: cql.main(cql.resolve_args(["--resume", str(pretrained)])), "unpickling it could run code")
    assert not marker.exists() and not (tmp_path / "online").exists()


def member_data_offset(path: Path, name_ends: str) -> tuple[int, int]:
    """(offset, size) of the stored bytes of the archive's largest member whose name ends with name_ends."""
    with zipfile.ZipFile(path) as archive:
        info = max((i for i in archive.infolist() if i.filename.endswith(name_ends)), key=lambda i: i.file_size)
    raw = path.read_bytes()
    name_len, extra_len = int.from_bytes(raw[info.header_offset + 26: info.header_offset + 28], "little"), \
        int.from_bytes(raw[info.header_offset + 28: info.header_offset + 30], "little")
    return info.header_offset + 30 + name_len + extra_len, info.compress_size


def test_a_damaged_checkpoint_is_refused_not_resumed(pretrained):
    import cql

    path = pretrained / "checkpoint.pt"
    whole = path.read_bytes()
    offset, size = member_data_offset(path, "/data/0")  # a tensor's bytes: torch itself would load them
    damaged = bytearray(whole)
    damaged[offset + size // 2] ^= 0x10
    path.write_bytes(bytes(damaged))
    refused(lambda: cql.main(cql.resolve_args(["--resume", str(pretrained)])), "fails its CRC check: damaged")
    path.write_bytes(whole[: len(whole) // 2])  # a partial copy: torch's own first line
    refused(lambda: cql.read_checkpoint(path, "--resume"), "not a checkpoint this torch can read (")
    refused(lambda: cql.read_checkpoint(pretrained, "--load-offline"), "not a checkpoint this torch can read (IsADirectoryError: ")


def test_another_runs_checkpoint_is_refused(pointmaze_data, tmp_path):
    """checkpoint.pt names its run: one of the same file and architecture but another seed, copied into a run's
    folder, is refused, and so is a config.json whose seed or learning rate was edited."""
    import cql

    runs = [cql.main(tiny_args(cql, tmp_path, f"s{seed}", seed=seed, online_steps=0)) for seed in (0, 1)]
    shutil.copy(runs[1] / "checkpoint.pt", runs[0] / "checkpoint.pt")
    refused(lambda: cql.main(cql.resolve_args(["--resume", str(runs[0])])), "is another run's checkpoint than its "
            "folder's config.json says (seed: checkpoint 1, config.json 0)")
    config = json.loads((runs[1] / "config.json").read_text())
    (runs[1] / "config.json").write_text(json.dumps({**config, "actor_lr": 0.125}))
    refused(lambda: cql.main(cql.resolve_args(["--resume", str(runs[1])])), f"actor_lr: checkpoint {config['actor_lr']}, "
            "config.json 0.125")


def test_resume_never_restarts_a_run_over_its_results(pointmaze_data, tmp_path):
    import cql

    run = cql.main(tiny_args(cql, tmp_path, "run"))
    evals = (run / "evals.csv").read_text()
    (run / "checkpoint.pt").unlink()  # deleted to free disk: it holds the online buffer
    refused(lambda: cql.main(cql.resolve_args(["--resume", str(run)])),
            "no checkpoint.pt to continue from, but the run's results are there (final.pt, offline.pt)")
    assert (run / "evals.csv").read_text() == evals and (run / "final.pt").exists()


@pytest.mark.parametrize("edit,says", [({"threads": "two"}, "Error parsing --threads"),
                                       ({"seed": 0.5}, "Error parsing --seed"),
                                       ({"eval_starts": "sideways"}, "invalid choice 'sideways' for argument '--eval-starts'"),
                                       ({"critic_hidden": 16}, "critic_hidden: checkpoint [16, 16], this run [16]"),
                                       ({"eval_episodes": 3}, "eval_episodes: checkpoint 1, config.json 3")])
def test_a_hand_edited_config_is_refused(pretrained, edit, says, capsys):
    """A wrong type gets tyro's own message, the file named below it; a value that parses but is not the run's is
    refused in one line by the checkpoint that names its run."""
    import cql

    config = json.loads((pretrained / "config.json").read_text())
    (pretrained / "config.json").write_text(json.dumps({**config, **edit}))
    capsys.readouterr()
    with pytest.raises(SystemExit) as refusal:
        cql.main(cql.resolve_args(["--resume", str(pretrained)]))
    err = capsys.readouterr().err
    assert refusal.value.code == 2 and says in err + str(refusal.value), err
    if "parsing" in says or "choice" in says:
        assert err.strip().endswith(f"error: --resume {pretrained}: its config.json (tyro's message above)"), err


def test_a_seed_numpy_cannot_take_and_an_overlong_name_are_refused(tmp_path, no_dataset):
    import cql

    refused(lambda: cql.main(tiny_args(cql, tmp_path, seed=2**32)), "--seed 4294967296: must be a whole number in [0, 2^32)")
    refused(lambda: cql.main(tiny_args(cql, tmp_path, "x" * 256)), "holds a name of over 255 bytes")
    assert [p.name for p in tmp_path.iterdir()] == ["tmp"]  # the test's own TMPDIR, and no run directory


def test_two_default_run_directories_started_in_one_second_differ(monkeypatch, tmp_path):
    import cql

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cql.time, "time", lambda: 1_800_000_000.0)
    first = cql.check_run_dir(cql.preset("pointmaze-umaze"))
    pid = os.getpid()
    monkeypatch.setattr(cql.os, "getpid", lambda: pid + 1)  # the second process
    assert cql.check_run_dir(cql.preset("pointmaze-umaze")) != first


def test_a_checkpoint_written_before_this_version_still_resumes(pointmaze_data, tmp_path, monkeypatch):
    """Checkpoints of the version before issue 67 held torch.__version__ itself (a TorchVersion, which weights_only
    allows by name) and named no run: such a checkpoint.pt still resumes, to the uninterrupted run's weights."""
    import cql

    full = cql.main(tiny_args(cql, tmp_path, "full"))
    end_offline = cql.Run.end_offline

    def stop_there(run):  # the run stops once the online phase's start is in checkpoint.pt
        end_offline(run)
        run.close()
        raise SystemExit(0)

    monkeypatch.setattr(cql.Run, "end_offline", stop_there)
    with pytest.raises(SystemExit):
        cql.main(tiny_args(cql, tmp_path, "stopped"))
    monkeypatch.undo()
    stopped = tmp_path / "stopped"
    checkpoint = torch.load(stopped / "checkpoint.pt", weights_only=True)
    del checkpoint["run"]
    checkpoint["torch_version"] = torch.__version__  # the TorchVersion object, as that version saved it
    torch.save(checkpoint, stopped / "checkpoint.pt")
    cql.main(cql.resolve_args(["--resume", str(stopped)]))
    a, b = (torch.load(run / "final.pt", weights_only=True)["agent"] for run in (full, stopped))
    assert all(torch.equal(a["actor"][k], b["actor"][k]) for k in a["actor"])
    assert all(torch.equal(a["critic"][k], b["critic"][k]) for k in a["critic"])


# ---- 7. tables ----
def write_run(folder: Path, config: dict, evals: str) -> Path:
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(config))
    (folder / "evals.csv").write_text(evals)
    return folder


CONFIG = {"algo": "cql", "env": "pointmaze-umaze", "online_steps": 100, "offline_steps": 10, "seed": 0}


def test_tables_refuse_a_cut_line_and_a_config_without_env(tmp_path):
    import metrics

    header = "phase,step,success_rate,return,wall_time\n"
    cut = write_run(tmp_path / "cut", CONFIG, header + "online,0,0.5,1.0,1766000000.5\nonline,100,0.5,1.0,17660")
    with pytest.raises(metrics.RunError, match="evals.csv ends inside a line"):
        metrics.read_run(cut)
    back = write_run(tmp_path / "back", CONFIG, header + "online,0,0.5,1.0,1766000000.5\nonline,100,0.5,1.0,17660\n")
    with pytest.raises(metrics.RunError, match="is not finite and increasing"):
        metrics.read_run(back)
    no_env = write_run(tmp_path / "no-env", {k: v for k, v in CONFIG.items() if k != "env"},
                       header + "online,0,0.5,1.0,1.0\nonline,100,0.5,1.0,2.0\n")
    with pytest.raises(metrics.RunError, match="config.json has no 'env'"):
        metrics.read_run(no_env)


def test_c2_counts_training_time_not_a_stop(tmp_path):
    import metrics

    rows = "phase,step,success_rate,return,wall_time,train_time\n" \
           "online,0,0.5,1.0,1000.0,10.0\nonline,100,0.5,1.0,8200.0,3610.0\n"  # stopped for an hour between the two
    run = metrics.read_run(write_run(tmp_path / "resumed", CONFIG, rows))
    assert metrics.run_metrics(run)["hours"] == pytest.approx(1.0)


def test_a_resumed_runs_train_time_excludes_the_stop(pointmaze_data, tmp_path, monkeypatch):
    import cql

    safe_point = cql.Run.safe_point

    def sigterm_at_30(self, phase, step):  # as a SIGTERM at offline step 30 would
        if (phase, step) == ("offline", 30):
            self.received = signal.SIGTERM
        safe_point(self, phase, step)

    monkeypatch.setattr(cql.Run, "safe_point", sigterm_at_30)
    with pytest.raises(SystemExit):
        cql.main(tiny_args(cql, tmp_path, "run"))
    monkeypatch.setattr(cql.Run, "safe_point", safe_point)
    time.sleep(1.5)  # stopped
    run = cql.main(cql.resolve_args(["--resume", str(tmp_path / "run")]))
    rows = [line.split(",") for line in (run / "evals.csv").read_text().splitlines()]
    assert rows[0][-2:] == ["wall_time", "train_time"] and rows[1][:2] == ["offline", "30"]
    (first_wall, first_train), (last_wall, last_train) = (map(float, rows[k][-2:]) for k in (1, -1))
    assert 0 < last_train - first_train < last_wall - first_wall - 1.0  # the 1.5 s stop is not training


def test_a_plot_refuses_an_output_it_cannot_write(tmp_path, capsys):
    import curves
    import tables

    run = write_run(tmp_path / "run", CONFIG, "phase,step,success_rate,return,wall_time\n"
                    "online,0,0.5,1.0,1.0\nonline,100,0.5,1.0,2.0\n")
    (tmp_path / "a-file").write_text("")
    for call in (lambda: curves.main([str(run), "-o", str(tmp_path / "a-file" / "out.png")]),
                 lambda: curves.main([str(run), "-o", str(tmp_path / "out.unknown-format")]),
                 lambda: tables.main([str(run), "-o", str(tmp_path / "a-file" / "tables")])):
        with pytest.raises(SystemExit) as err:
            call()
        assert err.value.code == 2
        lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
        assert len(lines) == 1 and ("cannot" in lines[0] or "no image extension matplotlib knows" in lines[0]), lines
    assert not list(tmp_path.glob(".*partial*"))


# ---- 8. sweeps ----
GRID = """root = "{root}"
tasks = ["pointmaze-umaze"]
seeds = [0, 1]
algos = ["cql"]
[flags]
offline-steps = 20
{extra}
"""


@pytest.mark.parametrize("extra, says", [("seed = 5", "`seed` cannot be a flag of a grid: it is set by `seeds`"),
                                         ("env = \"pointmaze-large\"", "`env` cannot be a flag of a grid"),
                                         ("run-dir = \"x\"", "`run-dir` cannot be a flag")])
def test_a_grid_cannot_set_what_names_its_folders(tmp_path, extra, says):
    import sweep

    grid = tmp_path / "grid.toml"
    grid.write_text(GRID.format(root=tmp_path / "runs", extra=extra))
    with pytest.raises(sweep.GridError, match=re.escape(says)):
        sweep.load_grid(grid)


@pytest.mark.parametrize("flags, says", [(["--max-parallel", "0"], "--max-parallel 0: must be a whole number >= 1"),
                                         (["--poll-s", "-1"], "--poll-s -1.0: must be a finite number of seconds > 0")])
def test_sweep_numbers_outside_their_domain_are_refused(tmp_path, flags, says):
    grid = tmp_path / "grid.toml"
    grid.write_text(GRID.format(root=tmp_path / "runs", extra=""))
    done = subprocess.run([sys.executable, str(ALGOS / "sweep.py"), str(grid), *flags], capture_output=True, text=True,
                          timeout=HANG_S)
    assert done.returncode == 2 and done.stderr.strip() == f"error: {says}", done.stderr
    assert not (tmp_path / "runs").exists()


def test_a_relative_root_is_under_the_repository_wherever_the_sweep_starts(tmp_path, monkeypatch):
    import sweep

    grid = tmp_path / "grid.toml"
    grid.write_text(GRID.format(root="runs/sweeps/relative", extra=""))
    monkeypatch.chdir(tmp_path)
    jobs = sweep.load_grid(grid)
    assert all(j.run_dir.is_absolute() and j.run_dir.is_relative_to(ROOT / "runs" / "sweeps" / "relative") for j in jobs)
    assert sweep.load_grid(grid, root="here")[0].run_dir.is_relative_to(tmp_path / "here")  # --root: from the cwd


# ---- 9. and 10. paths and messages ----
def test_a_relative_dataset_and_checkpoint_are_stored_absolute(tmp_path, monkeypatch):
    import cql

    monkeypatch.chdir(tmp_path)
    args = cql.resolve_args(["--env", "door-binary", "--dataset", "demos.npy,bc.npy", "--load-offline", "x/offline.pt"])
    assert args.dataset == f"{tmp_path / 'demos.npy'},{tmp_path / 'bc.npy'}"
    assert args.load_offline == str(tmp_path / "x" / "offline.pt")
    assert cql.resolve_args(["--env", "door-binary", "--dataset", "D4RL/door/human-v2"]).dataset == "D4RL/door/human-v2"


def test_messages_name_the_close_task_and_take_one_line(tmp_path, monkeypatch, capsys):
    import cql

    monkeypatch.setattr(data, "_network_reachable", lambda *a, **k: False)

    message = refused(lambda: cql.resolve_args(["--env", "kitchen-mixd"]), "did you mean 'kitchen-mixed'?")
    for argv, says in ((["--seed", "abc"], "Error parsing --seed: invalid literal"),  # tyro's own boxes
                       (["--sed", "1"], "Perhaps you meant:")):
        with pytest.raises(SystemExit) as refusal:
            cql.resolve_args(argv)
        assert refusal.value.code == 2 and says in capsys.readouterr().err
    assert all(name in message for name in data.TASKS)
    with pytest.raises(data.DatasetError) as err:
        data.load_dataset("kitchen-mixed")  # not in the test's empty cache
    assert "\n" not in str(err.value)
    monkeypatch.setattr(data, "load_dataset", lambda *a, **k: pytest.fail("the dataset was loaded before the refusal"))
    refused(lambda: cql.main(tiny_args(cql, tmp_path, env="pen-binary", maze_start=(1, 1))), "task 'pen-binary' has no maze")
    refused(lambda: cql.main(dataclasses.replace(tiny_args(cql, tmp_path), device="mps")), "not a device here (auto, cpu or cuda:N")


@pytest.mark.parametrize("algo", ["cql", "sac", "iql"])
def test_every_file_refuses_a_users_folder_and_keeps_resume_flags(algo, tmp_path, no_dataset):
    """The shared checks are in every file (sac.py has its own restore_or_start)."""
    module = importlib.import_module(algo)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text("{}")
    refused(lambda: module.main(tiny_args(module, tmp_path, "mine")), "holds files already (config.json)")
    assert (mine / "config.json").read_text() == "{}"
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algo": algo, **dataclasses.asdict(tiny_args(module, tmp_path, "run",
                                                                                               threads=1))}))
    assert module.resolve_args(["--resume", str(run)]).threads == 1
