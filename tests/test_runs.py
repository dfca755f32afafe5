"""No run is lost, overwritten or mislabelled: a run directory belongs to one run and one process, SIGTERM / SIGUSR1
checkpoint and exit, --resume takes only the flags it can honour, a full disk is said in one line."""

import dataclasses
import errno
import fcntl
import importlib
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import data
from checkpoint_hash import agent_hash
from conftest import HANG_S, ROOT, tiny_args
from test_cql import read_evals
from test_cql_family import _cli, assert_same_tensors

ALGOS = ROOT / "algos"


def run_cli(*argv, env=None):
    return subprocess.run([sys.executable, *map(str, argv)], env=env, capture_output=True, text=True, timeout=HANG_S)


def one_line_refusal(done, says):
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and says in lines[0], (done.returncode, done.stderr[-2000:])


@pytest.fixture
def no_dataset(monkeypatch):
    def load_dataset(*args, **kwargs):
        raise AssertionError("the dataset was loaded before the refusal")

    monkeypatch.setattr(data, "load_dataset", load_dataset)


@pytest.mark.parametrize("algo", ["cql", "sac"])  # sac.py has its own restore_or_start
def test_a_run_directory_holds_one_run(pointmaze_data, tmp_path, algo, monkeypatch):
    module = importlib.import_module(algo)
    run = module.main(tiny_args(module, tmp_path, "run"))
    first = agent_hash(str(run / "final.pt"))
    with pytest.raises(SystemExit) as again:  # the same command again, or another seed into the same directory
        module.main(tiny_args(module, tmp_path, "run", seed=1))
    assert again.value.code == 2 and f"holds files already (checkpoint.pt, config.json, evals.csv ...): continue its " \
        f"run with --resume {run}" in str(again.value)
    assert agent_hash(str(run / "final.pt")) == first and '"seed": 0' in (run / "config.json").read_text()

    def load_dataset(*args, **kwargs):
        raise AssertionError("the dataset was loaded before the refusal")

    monkeypatch.setattr(data, "load_dataset", load_dataset)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text("the user's own")  # a folder of the user's that happens to hold one
    (mine / "notes.txt").write_text("the user's own")
    with pytest.raises(SystemExit) as theirs:
        module.main(tiny_args(module, tmp_path, "mine"))
    assert theirs.value.code == 2 and (mine / "config.json").read_text() == "the user's own"
    (mine / "config.json").unlink()
    with pytest.raises(SystemExit, match=r"holds files already \(notes.txt\)"):
        module.main(tiny_args(module, tmp_path, "mine"))


def test_a_second_process_on_a_run_directory_is_refused(pointmaze_data, tmp_path):
    """This process ran there and holds the lock, as a live run does: another start or --resume is refused before its
    dataset loads; once the lock is free, --resume goes on."""
    import cql

    run = cql.main(tiny_args(cql, tmp_path, "run", online_steps=0))
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "no-datasets")}  # a refusal after the load would say so
    one_line_refusal(run_cli(ALGOS / "cql.py", "--resume", run), f"is being written by another process (pid {os.getpid()})")
    one_line_refusal(run_cli(ALGOS / "cql.py", "--run-dir", run, env=env), "being written by another")
    lock = cql.HELD_LOCKS.pop(run.resolve())
    lock.close()  # as when this process ends
    done = run_cli(ALGOS / "cql.py", "--resume", run)
    assert done.returncode == 0 and "already finished" in done.stdout, done.stderr[-2000:]
    with open(run / "run.lock") as held:  # and the lock is free again
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)


def test_resume_takes_only_the_flags_it_can_honour(pointmaze_data, tmp_path, no_dataset):
    import cql

    run = tmp_path / "run"
    run.mkdir()
    config = {"algo": "cql", **dataclasses.asdict(tiny_args(cql, tmp_path, "run"))}
    (run / "config.json").write_text(json.dumps(config))
    argv = ["--resume", str(run)]
    assert cql.resolve_args([*argv, "--online-steps", "400", "--threads", "1"]).online_steps == 400
    assert cql.resolve_args([*argv, "--seed", "0", "--env", "pointmaze-umaze"]).seed == 0  # the run's own values
    for flags, says in [(["--seed", "7"], "--seed 7 (the run's: 0) cannot apply"),
                        (["--no-critic-layernorm"], "--critic-layernorm False (the run's: True)")]:
        with pytest.raises(SystemExit, match=re.escape(f"continues a run with the settings of its config.json, so {says}")):
            cql.resolve_args([*argv, *flags])
    (run / "final.pt").write_text("")  # its results, with no checkpoint.pt to continue from: never trained again
    with pytest.raises(SystemExit, match="no checkpoint.pt to continue from, but the run's results are there"):
        cql.main(cql.resolve_args([*argv, "--online-steps", "400"]))


@pytest.mark.parametrize("algo,phase,signum,lengthen", [("cql", "offline", signal.SIGTERM, False),
                                                        ("anchor", "online", signal.SIGUSR1, True),
                                                        ("sac", "online", signal.SIGINT, False)])
def test_a_signal_checkpoints_and_the_resumed_run_is_the_same_run(pointmaze_data, tmp_path, beside, algo, phase,
                                                                  signum, lengthen):
    """Signalled mid-phase, the run checkpoints at its next safe point and exits 128 + signal; resumed (and, online,
    lengthened from 500 to 700 steps with --online-steps), it ends with the uninterrupted run's weights, bit for bit.
    ANCHOR's runs keep --diagnostics: the volatility's EMA resumes with the run, so diagnostics.csv is the same."""
    env = {**os.environ, "MINARI_DATASETS_PATH": str(pointmaze_data)}
    long = ["--offline-steps", "600"] if phase == "offline" else ["--diagnostics"] if algo == "anchor" else []
    full = tmp_path / "full"
    uninterrupted = beside(_cli(algo, full, *long), env)
    stopped = tmp_path / "stopped"
    proc = subprocess.Popen(_cli(algo, stopped, *long, *(["--online-steps", "500"] if lengthen else [])), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:
        if line.startswith(f"[{phase} ") and "/" in line.split("]")[0]:  # a progress line of the phase
            proc.send_signal(signum)
            break
    out = proc.stdout.read()
    assert proc.wait(timeout=HANG_S) == 128 + signum, out[-2000:]
    assert f"{signum.name}: stopped at {phase} step" in out and f"--resume {stopped}" in out, out[-2000:]
    state = torch.load(stopped / "checkpoint.pt", weights_only=False)["state"]
    assert state["phase"] == phase and 0 < state["step"] < (600 if phase == "offline" else 500), state
    assert not (stopped / "final.pt").exists()
    resumed = run_cli(ALGOS / f"{algo}.py", "--resume", stopped, *(["--online-steps", "700"] if lengthen else []),
                      env=env)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    uninterrupted.finish()
    assert read_evals(stopped) == read_evals(full)
    assert_same_tensors(*[torch.load(run / "final.pt", weights_only=False)["agent"] for run in (full, stopped)])
    if "--diagnostics" in long:
        rows = (full / "diagnostics.csv").read_text()
        assert rows.count("\n") > 10 and (stopped / "diagnostics.csv").read_text() == rows


def test_a_signal_to_the_process_group_reaches_the_run_not_its_evaluation_workers(pointmaze_data, tmp_path):
    """scancel and a terminal's kill signal the whole process group: the --eval-envs workers ignore SIGTERM and
    SIGUSR1 (their run closes them), so the run checkpoints as when it alone is signalled, and resumes."""
    env = {**os.environ, "MINARI_DATASETS_PATH": str(pointmaze_data)}
    run = tmp_path / "run"
    proc = subprocess.Popen(_cli("cql", run, "--eval-envs", "2", "--eval-every", "200"), env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    for line in proc.stdout:
        if line.startswith("[online ") and "eval success" in line:  # the workers have played an evaluation
            os.killpg(proc.pid, signal.SIGTERM)
            break
    out = proc.stdout.read()
    assert proc.wait(timeout=HANG_S) == 128 + signal.SIGTERM, out[-2000:]
    assert "SIGTERM: stopped at online step" in out and "Traceback" not in out, out[-2000:]
    resumed = run_cli(ALGOS / "cql.py", "--resume", run, env=env)
    assert resumed.returncode == 0 and (run / "final.pt").exists(), resumed.stderr[-2000:]
    # the run itself keeps its signals (AsyncVectorEnv builds one env in it too; compared with what the run had
    # before, which is not Python's default where pytest started with SIGINT ignored, as a script's background job), and
    # a run that fails with its workers open still exits: they ignore SIGTERM, so multiprocessing's exit handler
    # alone would wait on them
    failing = ("import signal, sys; sys.path.insert(0, sys.argv[1]); import data\n"
               "if __name__ == '__main__':\n"
               "    kinds = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)\n"
               "    before = [signal.getsignal(s) for s in kinds]\n"
               "    envs = data.make_eval_env('pointmaze-umaze', 'minari', 2)\n"
               "    assert [signal.getsignal(s) for s in kinds] == before, before\n"
               "    assert before[1:] == [signal.SIG_DFL, signal.SIG_DFL]\n"
               "    raise RuntimeError('a run that fails')\n")
    (tmp_path / "failing.py").write_text(failing)
    failed = run_cli(tmp_path / "failing.py", ALGOS, env=env)
    assert failed.returncode == 1 and failed.stderr.strip().endswith("RuntimeError: a run that fails"), failed.stderr


def test_a_full_disk_leaves_the_last_complete_file(pointmaze_data, tmp_path, monkeypatch):
    """Every file a run writes goes through a temporary file renamed over it; here, once checkpoint.pt exists, each
    such write stops half-way with ENOSPC, as on a disk that fills: the OS's error stops the run, no partial file is
    left, and the last checkpoint.pt is whole."""
    import cql

    real_open, run = open, tmp_path / "run"

    class FillsUp:
        def __init__(self, path, mode):
            self.file = real_open(path, mode)

        def write(self, content):
            self.file.write(content[: len(content) // 2])
            self.file.flush()
            raise OSError(errno.ENOSPC, "No space left on device")

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.file.close()

    def open_on_full_disk(path, mode="r", *args, **kwargs):
        full = str(path).endswith(".tmp") and (run / "checkpoint.pt").exists()
        return FillsUp(path, mode) if full else real_open(path, mode, *args, **kwargs)

    monkeypatch.setattr(cql, "open", open_on_full_disk, raising=False)
    with pytest.raises(OSError, match="No space left on device"):
        cql.main(tiny_args(cql, tmp_path, "run"))
    monkeypatch.undo()
    assert not list(run.glob("*.tmp"))
    assert cql.read_checkpoint(run / "checkpoint.pt", "--resume")["state"]["phase"] == "offline"


def test_resume_refuses_a_flag_newer_than_the_runs_config(tmp_path):
    """A run of a version before --eval-starts has no such key: it ran at the default, and --resume may not change it."""
    import cql

    run = tmp_path / "run"
    run.mkdir()
    config = {"algo": "cql", **dataclasses.asdict(cql.preset("pointmaze-umaze")), "run_dir": str(run)}
    del config["eval_starts"]
    (run / "config.json").write_text(json.dumps(config))
    assert cql.resolve_args(["--resume", str(run)]).eval_starts == "fixed"
    with pytest.raises(SystemExit, match=r"--eval-starts both \(the run's: fixed\) cannot apply"):
        cql.resolve_args(["--resume", str(run), "--eval-starts", "both"])


def test_a_missing_dataset_is_one_line_on_the_command_line(tmp_path):
    """main raises data.DatasetError; the command line turns it into one line and exit status 2, as any refusal."""
    done = run_cli(ALGOS / "cql.py", "--dataset", tmp_path / "nope.hdf5", "--run-dir", tmp_path / "run")
    one_line_refusal(done, "nope.hdf5' for task 'pointmaze-umaze' does not exist")
    assert not (tmp_path / "run").exists()
