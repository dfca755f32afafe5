"""algos/sweep.py: grid expansion, dependencies, run directories, and real tiny sweeps on the local executor."""

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

import sweep
from conftest import HANG_S, ROOT

GRIDS = ROOT / "algos" / "grids"

TINY_GRID = """
root = "{root}"
tasks = ["pointmaze-umaze"]
seeds = [0]
algos = {algos}
[flags]
num-critics = 2
critic-hidden = [16, 16]
actor-hidden = [16, 16]
batch-size = 32
eval-episodes = 1
log-every = 20
checkpoint-every = {checkpoint_every}
device = "cpu"
[offline]
offline-steps = 60
offline-eval-every = 30
[online]
online-steps = {online_steps}
eval-every = {eval_every}
[algo.cql]
cql-n-actions = 2
warmup-steps = 40
[algo.anchor]
cql-n-actions = 2
warmup-steps = 40
[algo.sac]
warmup-steps = 40
"""


def write_grid(tmp_path, algos=("cql", "anchor"), online_steps=120, checkpoint_every=30, eval_every=60):
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "grid.toml"
    path.write_text(TINY_GRID.format(root=tmp_path / "runs", algos=list(algos), online_steps=online_steps,
                                     checkpoint_every=checkpoint_every, eval_every=eval_every).replace("'", '"'))
    return path


def launch(grid, *flags, **kw):
    return subprocess.run([sys.executable, str(ROOT / "algos" / "sweep.py"), str(grid), "--poll-s", "0.5", *flags],
                          capture_output=True, text=True, cwd=ROOT, **kw)


def flags_in_force(job) -> dict:
    """A job's flags as {name: value}: the last value given wins (a variant's comes after its algorithm's)."""
    values, name = {}, None
    for f in job.flags:
        if f.startswith("--"):
            name = f[2:]
            values[name] = ""
        else:
            values[name] = f"{values[name]} {f}".strip()
    return values


def test_the_pen_grid_pretrains_once_per_pretraining_algorithm_and_seed(tmp_path):
    jobs = sweep.load_grid(GRIDS / "pen_binary_cpu.toml", root=str(tmp_path))  # no run there has started
    offline = [j for j in jobs if j.kind == "offline"]
    online = [j for j in jobs if j.kind == "online"]
    assert len(offline) == 9 and len(online) == 21  # cql, calql, iql x 3 seeds; 7 algorithms x 3 seeds
    assert jobs[:9] == offline  # offline jobs come first
    for job in online:
        pre = sweep.PRETRAINED_BY[job.algo]
        if pre is None:
            assert job.after is None
        else:
            assert (job.after.algo, job.after.seed, job.after.task) == (pre, job.seed, job.task)
            argv = job.argv("python", 1)
            assert argv[argv.index("--load-offline") + 1] == str(job.after.run_dir / "offline.pt")
    for job in offline:
        argv = job.argv("python", 1)
        assert argv[argv.index("--online-steps") + 1] == "0" and "--load-offline" not in argv
    # anchor, cql and porl share seed 0's CQL job
    shared = {j.after.run_dir for j in online if j.seed == 0 and j.algo in ("cql", "anchor", "porl")}
    assert len(shared) == 1
    assert len({j.run_dir for j in jobs}) == len(jobs)


def test_the_chapter3_grid_reuses_the_pen_grids_cql_offline_jobs_and_its_cql_run():
    pen = {j.run_dir for j in sweep.load_grid(GRIDS / "pen_binary_cpu.toml")}
    chapter3 = sweep.load_grid(GRIDS / "pen_binary_chapter3.toml")
    shared = [j for j in chapter3 if j.run_dir in pen]
    assert [(j.kind, j.variant) for j in shared] == [("offline", "offline")] * 3 + [("online", "default")] * 3
    assert len(chapter3) == 3 + 6 * 3


def test_the_thesis_clock_grid_shares_every_offline_job_and_separates_warm_up_from_anchor():
    pen = {j.run_dir for j in sweep.load_grid(GRIDS / "pen_binary_cpu.toml") if j.kind == "offline"}
    jobs = sweep.load_grid(GRIDS / "pen_binary_thesis_clock.toml")
    offline, online = [j for j in jobs if j.kind == "offline"], [j for j in jobs if j.kind == "online"]
    assert {j.run_dir for j in offline} == pen and len(online) == 10 * 3  # 10 columns, 3 seeds

    def flag(job, name):
        return flags_in_force(job).get(name)

    s0 = {(j.algo, j.variant): j for j in online if j.seed == 0}
    assert all(flag(j, "online-steps") == "100000" and flag(j, "eval-every") == "2500" for j in online)
    anchor = s0[("anchor", "default")]
    assert (flag(anchor, "beta0"), flag(anchor, "t-kl"), flag(anchor, "warmup-steps")) == ("1.0", "80000", "5000")
    assert (flag(s0[("anchor", "nokl")], "beta0"), flag(s0[("anchor", "nokl")], "warmup-steps")) == ("0.0", "5000")
    assert (flag(s0[("anchor", "nokl-nowarmup")], "beta0"), flag(s0[("anchor", "nokl-nowarmup")], "warmup-steps")) \
        == ("0.0", "0")
    assert flag(s0[("cql", "default")], "warmup-steps") == "0" and "--compile" in s0[("cql", "default")].flags
    assert not any("--compile" in j.flags for j in offline)


def test_the_thesis_grid_expands_to_the_papers_comparison():
    jobs = sweep.load_grid(GRIDS / "thesis.toml")
    assert sum(j.kind == "offline" for j in jobs) == 9 * 5 * 3 and sum(j.kind == "online" for j in jobs) == 7 * 9 * 5


# ANCHOR's control in the CQL (a) grid: the bed's ANCHOR with the grid's CQL actions (unused online at alpha_on 0)
# and without the diagnostics, which only read
ANCHOR_CONTROL = {"cql-n-actions": ("4", "10"), "diagnostics": ("", None), "snapshot-every": ("2500", None),
                  "snapshot-until": ("100000", None)}


@pytest.mark.parametrize("grid, changed, controls", [
    ("iql", {"critic-hidden": ("128 128", "256 256"), "batch-size": ("256", "512"), "offline-steps": ("20000", "40000")},
     {}),
    ("cql_actions", {"cql-n-actions": ("4", "10"), "offline-steps": ("20000", "40000")}, {"anchor": ANCHOR_CONTROL}),
    ("cql_width", {"critic-hidden": ("128 128", "256 256"), "compile": ("", None)}, {}),  # eager online: faster at 2x256
])
def test_each_thesis_size_grid_moves_only_its_own_factors_from_the_10_critic_bed(grid, changed, controls):
    """Issue 47's grids: every job is the 10-critic bed's job of the same seed with only the named settings changed
    (to the thesis's values; offline-steps in the offline jobs; CQL (b)'s online runs eager), plus evaluations on
    both kinds of starts and checkpoints; a control fine-tunes from the grid's own pretrainings."""
    bed_jobs = sweep.load_grid(GRIDS / "pen_binary_thesis_clock_10critics.toml")
    bed = {(j.kind, j.algo, j.variant, j.seed): flags_in_force(j) for j in bed_jobs}
    jobs = sweep.load_grid(GRIDS / f"pen_binary_thesis_sizes_{grid}.toml")
    own = grid[:3]  # the grid's own algorithm: iql or cql
    kinds = [(k, a, s) for k, a in [("offline", None), ("online", own), *(("online", c) for c in controls)]
             for s in (0, 1, 2)]
    assert sorted((j.kind, None if j.kind == "offline" else j.algo, j.seed) for j in jobs) == sorted(kinds)
    for job in jobs:
        ours, theirs = flags_in_force(job), bed[(job.kind, job.algo, job.variant, job.seed)]
        differ = {k: (theirs.get(k), ours.get(k)) for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k)}
        only = {"offline-steps": "offline", "compile": "online"}  # flags only that kind of job is given
        expected = {k: v for k, v in controls.get(job.algo, changed).items() if only.get(k, job.kind) == job.kind}
        if job.kind == "online":  # every online run starts from the grid's own pretraining of its seed
            assert job.after in jobs and job.after.seed == job.seed, job.name
        assert differ == {**expected, "eval-starts": (None, "both"), "checkpoint-every": (None, "10000")}, job.name
    assert not {j.run_dir for j in jobs} & {j.run_dir for j in bed_jobs}  # the bed's runs are not touched


def sweep_until_a_checkpoint(grid, run_dir, stdout):
    """A sweep of one run, in a session of its own, once that run has written a checkpoint: (the sweep, the run's pid)."""
    proc = subprocess.Popen([sys.executable, str(ROOT / "algos" / "sweep.py"), str(grid), "--poll-s", "0.5"], cwd=ROOT,
                            stdout=stdout, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    deadline = time.time() + HANG_S
    while not (run_dir / "checkpoint.pt").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    time.sleep(1.0)
    return proc, int((run_dir.parent / f"{run_dir.name}.pid").read_text())


def assert_the_run_stops(run_pid, sweep, how):
    """The run ends once its sweep is gone; else the whole session is killed and the test fails."""
    for _ in range(HANG_S * 10):
        try:
            os.kill(run_pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.killpg(sweep.pid, signal.SIGKILL)
    pytest.fail(f"the run outlived its {how} sweep")


def test_run_directories_are_deterministic_and_follow_the_settings(tmp_path):
    grid = write_grid(tmp_path)
    first, again = sweep.load_grid(grid), sweep.load_grid(grid)
    assert [j.run_dir for j in first] == [j.run_dir for j in again]
    grid.write_text(grid.read_text().replace("offline-steps = 60", "offline-steps = 70"))
    changed = sweep.load_grid(grid)
    # a new offline setting makes a new offline job and new online runs (they start from it)
    assert all(a.run_dir != b.run_dir for a, b in zip(first, changed))
    grid.write_text(grid.read_text().replace("[algo.anchor]\n", "[algo.anchor]\nt-kl = 30\n"))
    anchor_only = sweep.load_grid(grid)
    assert [j.run_dir != k.run_dir for j, k in zip(changed, anchor_only)] == [False, False, True]


@pytest.mark.parametrize("edit,message", [
    (("cql-n-actions = 2\nwarmup-steps", "cql-n-actionz = 2\nwarmup-steps"), "--cql-n-actionz is not a flag of algos/cql.py"),
    (('tasks = ["pointmaze-umaze"]', 'tasks = ["pen-binaryy"]'), "unknown task 'pen-binaryy'"),
    (('algos = ["cql", "anchor"]', 'algos = ["cql", "ddpg"]'), "unknown algorithm 'ddpg'"),
    (("seeds = [0]", "seeds = [0"), "not valid TOML"),
    (("seeds = [0]", "seeds = []"), "`seeds` must be a non-empty list"),
    (("[online]", "[onlin]"), "unknown key(s) ['onlin']"),
    (("seeds = [0]", 'seeds = ["zero"]'), "`seeds` must be whole numbers in [0, 2^32)"),
    (("seeds = [0]", "seeds = [4294967296]"), "`seeds` must be whole numbers in [0, 2^32)"),
    (("seeds = [0]", "seeds = [0, 0]"), "`seeds` names 0 twice; each run needs its own"),
    (('algos = ["cql", "anchor"]', 'algos = ["cql", "anchor", "cql"]'), "`algos` names 'cql' twice"),
    (('tasks = ["pointmaze-umaze"]', 'tasks = ["pointmaze-umaze", "pointmaze-umaze"]'), "`tasks` names 'pointmaze-umaze' twice"),
    (("[algo.sac]", "[algo.anchor.variants.'../../../escape']\n[algo.sac]"), "variant name '../../../escape' of anchor"),
    (("[algo.sac]", "[algo.anchor.variants.'lr/2e-4']\n[algo.sac]"), "is one name of letters, digits and . _ + -"),
    (("[algo.sac]", "[algo.anchor.variants]\n[algo.sac]"), "[algo.anchor.variants] holds no variant, so anchor would not run"),
    # what the run itself would refuse, by the file's own checks
    (("[algo.anchor]\n", "[algo.anchor]\nactor-lr = 0\n"), "anchor/default: algos/anchor.py refuses these flags: --actor-lr 0.0: must be a finite number > 0"),
    (("[algo.anchor]\n", "[algo.anchor.variants.big]\nt-kl = -5\n[algo.anchor]\n"), "anchor/big: algos/anchor.py refuses these flags: --t-kl -5: must be"),
    (("warmup-steps = 40\n[algo.anchor]", "warmup-steps = 400\n[algo.anchor]"), "--warmup-steps 400 exceeds --online-steps 120"),
])
def test_a_bad_grid_is_refused_with_what_is_wrong(tmp_path, edit, message):
    grid = write_grid(tmp_path)
    grid.write_text(grid.read_text().replace(*edit, 1))
    with pytest.raises(SystemExit) as err:
        sweep.load_grid(grid)
    assert message in str(err.value)
    with pytest.raises(SystemExit, match="no such file"):
        sweep.load_grid(tmp_path / "nope.toml")


def test_a_root_under_a_file_is_refused_before_any_run(tmp_path):
    grid = write_grid(tmp_path)
    (tmp_path / "runs").write_text("a file where the root would be")
    with pytest.raises(SystemExit, match="is under .*runs, a file, so no run folder can be made"):
        sweep.load_grid(grid)


@pytest.mark.parametrize("content", ["garbage", "", "-1", "1099511627776", str(os.getpid())])
def test_sweep_pid_is_a_lock_not_a_number_to_trust(tmp_path, content):
    """What a killed sweep's sweep.pid holds (garbage, nothing, -1, a huge or a reused pid) does not stop the next
    sweep: the lock is an flock held for the sweep's life; a sweep that holds it is refused."""
    import fcntl

    grid = write_grid(tmp_path)
    jobs = sweep.load_grid(grid)
    folder = jobs[0].run_dir.parents[2] / ".submitit"
    folder.mkdir(parents=True)
    (folder / "sweep.pid").write_text(content)
    for job in jobs:  # every job finished: the sweep has nothing to run
        job.run_dir.mkdir(parents=True)
        (job.run_dir / "final.pt").write_text("")
    out = launch(grid, "--max-parallel", "1")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    with open(folder / "sweep.pid", "a+") as held:  # a live sweep holds it
        fcntl.flock(held, fcntl.LOCK_EX)
        held.write("12345")
        held.flush()
        out = launch(grid, "--max-parallel", "1")
    assert out.returncode == 2 and out.stderr.strip() == (f"error: another sweep (pid 12345) is running on "
                                                          f"{folder.parent}; wait for it or stop it"), out.stderr


def test_dry_run_prints_every_command_in_order_with_its_dependency(tmp_path):
    out = launch(write_grid(tmp_path), "--dry-run")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "[1] offline cql pointmaze-umaze s0: new"
    assert lines[2] == "[2] cql/default pointmaze-umaze s0: new, after [1]"
    assert lines[4] == "[3] anchor/default pointmaze-umaze s0: new, after [1]"
    assert "algos/anchor.py --env pointmaze-umaze --seed 0" in lines[5] and "--load-offline" in lines[5]
    assert not (tmp_path / "runs").exists()  # nothing ran


def test_local_sweep_shares_the_offline_checkpoint_skips_finished_runs_and_resumes_a_killed_one(pointmaze_data,
                                                                                                tmp_path):
    grid = write_grid(tmp_path)
    out = launch(grid, "--max-parallel", "2", timeout=HANG_S)
    assert out.returncode == 0, out.stdout + out.stderr
    jobs = sweep.load_grid(grid)
    offline, cql_run, anchor_run = (j.run_dir for j in jobs)
    assert (offline / "offline.pt").exists() and all((d / "final.pt").exists() for d in (cql_run, anchor_run))
    loaded = {torch.load(d / "final.pt", weights_only=False)["args"]["load_offline"] for d in (cql_run, anchor_run)}
    assert loaded == {str(offline / "offline.pt")}
    stamps = {p: p.stat().st_mtime_ns for p in tmp_path.glob("runs/pointmaze-umaze/**/*") if p.is_file()}

    again = launch(grid, "--max-parallel", "2", timeout=HANG_S)
    assert again.returncode == 0 and "3 of 3 jobs already finished; 0 to run" in again.stdout
    assert stamps == {p: p.stat().st_mtime_ns for p in tmp_path.glob("runs/pointmaze-umaze/**/*")
                      if p.is_file()}  # no run file written or added

    # a longer SAC run (2,000 steps: its sweep is stopped by step 800 or so, at the first checkpoint past step 100, an
    # episode end of at most 300 steps, then 1 s); the sweep is stopped (SIGTERM to it alone) once the run has saved a
    # checkpoint
    grid = write_grid(tmp_path / "sac", algos=("sac",), online_steps=2000, checkpoint_every=100, eval_every=500)
    run_dir = sweep.load_grid(grid)[0].run_dir
    proc, run_pid = sweep_until_a_checkpoint(grid, run_dir, stdout=subprocess.PIPE)
    proc.send_signal(signal.SIGTERM)
    said = proc.communicate(timeout=HANG_S)[0]
    # its lines and nothing else: no traceback of a cancelled submitit controller (the run stopped, and it with it)
    assert "interrupted: the same command continues" in said and "Traceback" not in said, said[-3000:]
    assert_the_run_stops(run_pid, proc, "stopped")  # with the sweep, instead of going on unwatched
    assert (run_dir / "config.json").exists() and not (run_dir / "final.pt").exists()
    assert "interrupted: resumes" in launch(grid, "--dry-run").stdout
    out = launch(grid, timeout=HANG_S)
    assert out.returncode == 0, out.stdout + out.stderr
    log = (run_dir.parent / f"{run_dir.name}.log").read_text()
    assert f"--resume {run_dir}" in log and "resumed from" in log and (run_dir / "final.pt").exists()


def test_dry_run_refuses_a_bad_grid_in_one_line_with_exit_status_2(tmp_path):
    grid = write_grid(tmp_path)
    grid.write_text(grid.read_text().replace("[algo.anchor]\n", "[algo.anchor]\nactor-lr = 0\n", 1))
    out = launch(grid, "--dry-run")
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "--actor-lr 0.0: must be" in lines[0], out.stderr
    assert not (tmp_path / "runs").exists()


def test_a_failed_run_shows_its_own_error_and_a_locked_run_is_not_resumed(pointmaze_data, tmp_path):
    import fcntl

    grid = write_grid(tmp_path, algos=("cql",))  # a dataset file that is not there: refused by the run, not the grid
    grid.write_text(grid.read_text().replace("[algo.cql]\n", f"[algo.cql]\ndataset = \"{tmp_path / 'nope.hdf5'}\"\n"))
    out = launch(grid, timeout=HANG_S)
    assert out.returncode == 1 and "FAILED offline cql pointmaze-umaze s0" in out.stdout, out.stdout
    assert f"| error: D4RL-format file '{tmp_path / 'nope.hdf5'}' for task 'pointmaze-umaze' does not exist" in out.stdout, out.stdout

    grid = write_grid(tmp_path / "locked", algos=("sac",))
    run_dir = sweep.load_grid(grid)[0].run_dir
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text("{}")  # a started run ...
    with open(run_dir / "run.lock", "w") as lock:  # ... that another process still writes (this test holds its lock)
        lock.write("12345\n")
        lock.flush()
        fcntl.flock(lock, fcntl.LOCK_EX)
        assert "still being written by process 12345: skipped" in launch(grid, "--dry-run").stdout
        out = launch(grid, timeout=HANG_S)
    assert out.returncode == 1 and f"process 12345 is still writing {run_dir}" in out.stdout, out.stdout
    assert (run_dir / "config.json").read_text() == "{}" and not (run_dir.parent / f"{run_dir.name}.log").exists()


def test_a_sweep_killed_with_sigkill_leaves_no_run_behind(pointmaze_data, tmp_path):
    """kill -9 of the sweep: its run notices, checkpoints at its next safe point and exits; the relaunch resumes it."""
    grid = write_grid(tmp_path, algos=("sac",), online_steps=2000, checkpoint_every=100, eval_every=500)  # as above
    run_dir = sweep.load_grid(grid)[0].run_dir
    proc, run_pid = sweep_until_a_checkpoint(grid, run_dir, stdout=subprocess.DEVNULL)
    proc.kill()
    proc.wait()
    assert_the_run_stops(run_pid, proc, "killed")
    log = (run_dir.parent / f"{run_dir.name}.log").read_text()
    assert "SIGTERM: stopped at online step" in log and not (run_dir / "final.pt").exists(), log[-2000:]
    out = launch(grid, timeout=HANG_S)
    assert out.returncode == 0 and (run_dir / "final.pt").exists(), out.stdout


@pytest.mark.parametrize("share_cores, expected", [(False, None), (True, "PASSIVE")])
def test_local_runs_that_share_cores_get_sleeping_openmp_threads(tmp_path, monkeypatch, share_cores, expected):
    """Spinning OpenMP threads (the files' ACTIVE default) of runs on the same cores slow each other down up to 20x:
    a local sweep whose runs x --threads exceed the cores starts them with OMP_WAIT_POLICY=PASSIVE (a value the user
    set wins); runs that have their cores keep ACTIVE's speed."""
    job = sweep.load_grid(write_grid(tmp_path))[0]
    seen = {}

    class Done:
        pid = 1

        def wait(self, timeout=None):
            return 0

    def popen(argv, env, **kw):
        seen.update(env)
        return Done()

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.setattr(sweep.subprocess, "Popen", popen)
    sweep.RunJob(job, sys.executable, 2, share_cores=share_cores)()
    assert seen["OMP_NUM_THREADS"] == "2" and seen.get("OMP_WAIT_POLICY") == expected
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    sweep.RunJob(job, sys.executable, 2, share_cores=share_cores)()
    assert seen["OMP_WAIT_POLICY"] == "ACTIVE"
