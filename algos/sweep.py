"""Sweeps: algorithms x tasks x seeds x named flag variants, run through submitit on this machine or Slurm.

  python algos/sweep.py algos/grids/pen_binary_cpu.toml --dry-run        # every command, in order
  python algos/sweep.py algos/grids/pen_binary_cpu.toml --max-parallel 2 # here, 2 runs at a time
  python algos/sweep.py algos/grids/thesis.toml --cluster slurm --partition gpu --gpus-per-run 1

The offline phase runs once per (pretraining algorithm, task, seed, offline settings): CQL pretraining
feeds cql, anchor and porl, Cal-QL's feeds calql and wsrl, IQL's feeds iql; sac has none. Every online
run starts from that job's offline.pt with --load-offline (locally once the offline job has finished,
on Slurm through an afterok dependency). Each run gets a directory named from its settings:

  ROOT/TASK/offline-cql-<hash>/s0          the offline job (--online-steps 0)
  ROOT/TASK/anchor-default-<hash>/s0       an online run; <hash> covers every flag and its offline job

so launching the same grid again skips what finished (final.pt written) and continues what was
interrupted (config.json there, no final.pt) with --resume; on Slurm a timeout or preemption requeues
the job (submitit's checkpointing) and the requeued job resumes the same way. Each run's output goes
to RUN_DIR.log beside its directory.

Grid file (TOML):
  root = "runs/sweeps/NAME"            tasks = [...]    seeds = [...]    algos = [...]
  [flags]    every job (offline and online)        [offline]  offline jobs only
  [online]   online runs only                      [algo.NAME]  that algorithm's jobs
  [algo.NAME.variants.VARIANT]  extra flags of one named online variant (default: one called "default")
Flags are written as in the command line without the dashes: `critic-hidden = [128, 128]`, `compile = true`.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import importlib
import io
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import tyro

ALGOS_DIR = Path(__file__).resolve().parent
REPO = ALGOS_DIR.parent
STOP_WAIT_S = 120.0  # a stopped sweep waits this long for its runs to save and exit (an episode, a checkpoint)
sys.path.insert(0, str(ALGOS_DIR))

# Which algorithm's offline phase each algorithm fine-tunes from (thesis §4: WSRL starts from Cal-QL,
# PORL and ANCHOR from CQL); sac.py has no offline phase.
PRETRAINED_BY = {"cql": "cql", "anchor": "cql", "porl": "cql", "calql": "calql", "wsrl": "calql", "iql": "iql",
                 "sac": None}
GRID_KEYS = {"root", "tasks", "seeds", "algos", "flags", "offline", "online", "algo"}
# Flags the sweep sets itself: what names and places each run (a grid's `tasks`, `seeds` and `root`) and how it runs
SWEEP_SETS = {"env": "`tasks`", "seed": "`seeds`", "run-dir": "`root`", "resume": "the sweep (an interrupted run resumes)",
              "load-offline": "the sweep (each run starts from its offline job)", "threads": "the sweep's --threads"}


@dataclass
class SweepArgs:
    grid: tyro.conf.Positional[Path]
    """the grid file (TOML); algos/grids/ holds examples"""
    cluster: Literal["local", "slurm"] = "local"
    """local: submitit's local executor on this machine; slurm: one Slurm job per run"""
    dry_run: bool = False
    """print every job, in order, with its state, dependencies and command; run nothing"""
    root: Optional[str] = None
    """where the runs go; default the grid's `root`"""
    max_parallel: int = 2
    """local: runs at the same time"""
    threads: int = 0
    """CPU threads per run (OMP_NUM_THREADS and --threads); 0: the cores split between --max-parallel runs
    (local) or --cpus-per-run (Slurm)"""
    poll_s: float = 5.0
    """local: seconds between looks at the running jobs"""
    gpus_per_run: int = 0
    """GPUs per run (local: runs see GPU 0..N-1, none with 0; Slurm: --gpus-per-node)"""
    partition: Optional[str] = None
    """Slurm partition"""
    account: Optional[str] = None
    """Slurm account"""
    time_min: int = 720
    """Slurm time limit per job in minutes (also the local timeout); a job that reaches it is requeued and resumes"""
    mem_gb: int = 32
    """Slurm memory per job"""
    cpus_per_run: int = 4
    """Slurm CPUs per job"""
    python: str = sys.executable
    """the Python that runs the algorithm files"""


# ---- the grid ----
@dataclass(eq=False)  # compared and hashed by identity: a job is one node of the dependency graph
class Job:
    """One algorithm-file invocation: an offline job or an online run."""

    kind: str  # "offline" or "online"
    algo: str
    variant: str
    task: str
    seed: int
    flags: list[str]
    run_dir: Path
    after: Optional["Job"] = None  # the offline job this run starts from
    index: int = 0
    dependents: list = field(default_factory=list)

    @property
    def name(self) -> str:
        what = f"offline {self.algo}" if self.kind == "offline" else f"{self.algo}/{self.variant}"
        return f"{what} {self.task} s{self.seed}"

    @property
    def finished(self) -> bool:
        return (self.run_dir / "final.pt").exists()

    @property
    def started(self) -> bool:
        return (self.run_dir / "config.json").exists()

    @property
    def writer(self) -> Optional[str]:
        """The pid holding the run directory's lock (a run still writing there, e.g. an orphan of a killed sweep)."""
        lock = self.run_dir / "run.lock"
        if not lock.exists():
            return None
        with open(lock) as f:
            try:
                fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return f.read().strip() or "?"
        return None

    def argv(self, python: str, threads: int) -> list[str]:
        script = str(ALGOS_DIR / f"{self.algo}.py")
        if self.started:  # an interrupted run continues with the settings it started with
            return [python, script, "--resume", str(self.run_dir), "--threads", str(threads)]
        load = ["--load-offline", str(self.after.run_dir / "offline.pt")] if self.after else []
        return [python, script, "--env", self.task, "--seed", str(self.seed), *self.flags, *load,
                "--run-dir", str(self.run_dir), "--threads", str(threads)]


class GridError(SystemExit):
    """A grid that cannot run, said in one line (exit status 2 from the command line)."""


def as_flags(table: dict, where: str) -> list[str]:
    """TOML key/values as command-line flags: lists become several values, booleans --x / --no-x."""
    out = []
    for key, value in table.items():
        if isinstance(value, dict):
            raise GridError(f"{where}: {key!r} is a table; flags are key = value (a list for several values)")
        if key.replace("_", "-") in SWEEP_SETS:
            raise GridError(f"{where}: `{key}` cannot be a flag of a grid: it is set by {SWEEP_SETS[key.replace('_', '-')]}"
                            ", which names each run's folder")
        if isinstance(value, bool):
            out.append(f"--{key}" if value else f"--no-{key}")
        elif isinstance(value, list):
            out += [f"--{key}", *map(str, value)]
        else:
            out += [f"--{key}", str(value)]
    return out


@functools.lru_cache(maxsize=None)
def algo_fields(algo: str) -> frozenset[str]:
    """The flags of an algorithm file (its Args fields, as --kebab-case), read without running it (once per file:
    parsing it for each of a grid's jobs took most of a large grid's expansion)."""
    import ast

    tree = ast.parse((ALGOS_DIR / f"{algo}.py").read_text())
    args = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Args")
    return frozenset(n.target.id.replace("_", "-") for n in args.body if isinstance(n, ast.AnnAssign))


@functools.lru_cache(maxsize=None)
def _checked(algo: str, flags: tuple[str, ...], task: str) -> Optional[str]:
    """What algos/{algo}.py says of these flags (None: it takes them); the same flags recur across seeds."""
    module = importlib.import_module(algo)
    said = io.StringIO()
    try:
        with contextlib.redirect_stderr(said):
            module.check_flags(module.resolve_args(["--env", task, *flags]))
    except SystemExit:
        lines = [line.strip(" │╭╰─") for line in said.getvalue().splitlines()]
        reason = next((line for line in lines if line.startswith("error:")), None) or " ".join(l for l in lines if l)
        return reason.removeprefix("error: ")
    return None


def check_flags(algo: str, flags: list[str], where: str, task: str) -> None:
    """Every flag one of the file's, and every value one it accepts: parsed and checked by the file's own
    resolve_args and check_flags, so that --dry-run refuses what the run would refuse."""
    known = algo_fields(algo)
    for f in flags:
        if f.startswith("--"):
            name = f[2:]
            if name not in known and not (name.startswith("no-") and name[3:] in known):
                raise GridError(f"{where}: --{name} is not a flag of algos/{algo}.py "
                                f"(`python algos/{algo}.py --help` lists them)")
    reason = _checked(algo, tuple(flags), task)
    if reason:
        raise GridError(f"{where}: algos/{algo}.py refuses these flags: {reason}")


def short_hash(parts: list[str]) -> str:
    return hashlib.sha1("\0".join(parts).encode()).hexdigest()[:8]


def load_grid(path: Path, root: Optional[str] = None) -> list[Job]:
    """Expand a grid file into jobs: offline jobs first, then online runs, each knowing what it waits for."""
    import data

    if not path.is_file():
        raise GridError(f"grid {path}: no such file (algos/grids/ holds examples)")
    try:
        grid = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise GridError(f"grid {path}: not valid TOML: {e}") from None
    unknown = set(grid) - GRID_KEYS
    if unknown:
        raise GridError(f"grid {path}: unknown key(s) {sorted(unknown)}; a grid has {sorted(GRID_KEYS)}")
    for key in ("tasks", "seeds", "algos"):
        if not isinstance(grid.get(key), list) or not grid[key]:
            raise GridError(f"grid {path}: `{key}` must be a non-empty list")
        twice = next((v for v in grid[key] if grid[key].count(v) > 1), None)
        if twice is not None:  # two jobs on one run directory
            raise GridError(f"grid {path}: `{key}` names {twice!r} twice; each run needs its own")
    if not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**32 for s in grid["seeds"]):
        raise GridError(f"grid {path}: `seeds` must be whole numbers in [0, 2^32), not {grid['seeds']}")
    for task in grid["tasks"]:
        if task not in data.TASKS:
            raise GridError(f"grid {path}: unknown task {task!r}; valid tasks: {', '.join(data.TASKS)}")
    for algo in list(grid["algos"]) + list(grid.get("algo", {})):
        if algo not in PRETRAINED_BY:
            raise GridError(f"grid {path}: unknown algorithm {algo!r}; valid: {', '.join(PRETRAINED_BY)}")
    # absolute before anything: the runs start in the repository, the sweep looks from wherever it was launched. A grid's
    # relative root is under the repository (the shipped grids' runs/sweeps/...), a --root under the current directory
    root_dir = Path(root).absolute() if root else REPO / (grid.get("root") or f"runs/sweeps/{path.stem}")
    existing = next(p for p in (root_dir, *root_dir.parents) if p.exists())
    if not existing.is_dir():
        raise GridError(f"grid {path}: its root {root_dir} is under {existing}, a file, so no run folder can be made")
    common = as_flags(grid.get("flags", {}), f"{path} [flags]")
    offline_flags = as_flags(grid.get("offline", {}), f"{path} [offline]")
    online_flags = as_flags(grid.get("online", {}), f"{path} [online]")

    def own(algo: str) -> tuple[list[str], dict]:
        table = dict(grid.get("algo", {}).get(algo, {}))
        variants = table.pop("variants", {"default": {}})
        if not isinstance(variants, dict) or not variants:
            raise GridError(f"grid {path}: [algo.{algo}.variants] holds no variant, so {algo} would not run; remove it "
                            f"(one run called \"default\") or add [algo.{algo}.variants.NAME] tables")
        for name in variants:  # one path component: the run folder is named after it
            if not re.fullmatch(r"[A-Za-z0-9_.+-]+", name) or set(name) == {"."}:
                raise GridError(f"grid {path}: variant name {name!r} of {algo}: a variant names its run folder, so it "
                                "is one name of letters, digits and . _ + - (no / and not . or ..)")
        return as_flags(table, f"{path} [algo.{algo}]"), variants

    jobs, offline_jobs = [], {}
    for task in grid["tasks"]:
        for seed in grid["seeds"]:
            for algo in grid["algos"]:
                pre = PRETRAINED_BY[algo]
                if pre and (pre, task, seed) not in offline_jobs:
                    flags = common + own(pre)[0] + offline_flags + ["--online-steps", "0"]
                    check_flags(pre, flags, f"{path}: the offline job of {pre}", task)
                    run_dir = root_dir / task / f"offline-{pre}-{short_hash([pre, *flags])}" / f"s{seed}"
                    offline_jobs[(pre, task, seed)] = Job("offline", pre, "offline", task, seed, flags, run_dir)
    for task in grid["tasks"]:
        for seed in grid["seeds"]:
            for algo in grid["algos"]:
                flags, variants = own(algo)
                after = offline_jobs.get((PRETRAINED_BY[algo], task, seed))
                for variant, extra in variants.items():
                    run_flags = common + online_flags + flags + as_flags(extra, f"{path} [algo.{algo}.variants.{variant}]")
                    check_flags(algo, run_flags, f"{path}: {algo}/{variant}", task)
                    key = [algo, variant, *run_flags, str(after.run_dir.parent.name if after else "")]
                    run_dir = root_dir / task / f"{algo}-{variant}-{short_hash(key)}" / f"s{seed}"
                    jobs.append(Job("online", algo, variant, task, seed, run_flags, run_dir, after=after))
    ordered = list(offline_jobs.values()) + jobs
    for k, job in enumerate(ordered, 1):
        job.index = k
        if job.after:
            job.after.dependents.append(job)
    return ordered


# ---- running one job ----
try:
    import submitit
    from submitit.helpers import Checkpointable
except ImportError:  # --dry-run works without it
    submitit, Checkpointable = None, object


class RunJob(Checkpointable):
    """What a submitit job executes: the algorithm file in a subprocess, its output appended to RUN_DIR.log.
    Requeued after a timeout or preemption, it is called again and then resumes from the run's checkpoint."""

    def __init__(self, job: Job, python: str, threads: int, sweep_pid: Optional[int] = None, share_cores=False):
        self.job, self.python, self.threads = job, python, threads
        self.sweep_pid = sweep_pid  # local: the sweep's pid; its run is stopped when the sweep is gone (even kill -9)
        self.share_cores = share_cores  # local runs x threads exceed the cores: idle OpenMP threads must sleep

    def __call__(self) -> str:
        argv = self.job.argv(self.python, self.threads)
        env = {**os.environ, "OMP_NUM_THREADS": str(self.threads)}
        if self.share_cores:  # spinning threads of runs on the same cores slow each other down up to 20x
            env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        log = self.job.run_dir.parent / f"{self.job.run_dir.name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        pid_file = log.with_suffix(".pid")  # how a stopped local sweep finds the run to stop it too
        with open(log, "a") as f:
            f.write(f"$ {shlex.join(argv)}\n")
            f.flush()
            process = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=REPO,
                                       preexec_fn=_stop_with_parent)
            pid_file.write_text(str(process.pid))
            try:
                rc = self.wait(process)
            finally:
                pid_file.unlink(missing_ok=True)
        if rc != 0:
            raise RuntimeError(f"{self.job.name} exited with status {rc}; its output: {log}")
        return str(self.job.run_dir)

    def wait(self, process: subprocess.Popen) -> int:
        """The run's exit status; a run whose local sweep has gone is sent SIGTERM (it checkpoints and exits)."""
        while True:
            try:
                return process.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                if self.sweep_pid is not None and not _alive(self.sweep_pid):
                    process.terminate()
                    return process.wait()


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie (a killed sweep whose shell has not reaped it yet)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().rsplit(")", 1)[-1].split()[0] == "Z")


def _stop_with_parent() -> None:
    """In the run's process before it starts (Linux): SIGTERM when the process that started it dies."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _log_tail(job: Job, lines: int = 8) -> str:
    """The last lines of the run's own log, where its error is (submitit's log holds only the exit status)."""
    log = job.run_dir.parent / f"{job.run_dir.name}.log"
    tail = log.read_text(errors="replace").rstrip().splitlines()[-lines:] if log.exists() else ["(no log written)"]
    return "\n".join(f"    | {line}" for line in tail)


def describe(job: Job, python: str, threads: int) -> str:
    state = ("done (skipped)" if job.finished else f"still being written by process {job.writer}: skipped"
             if job.writer else "interrupted: resumes" if job.started else "new")
    wait = f", after [{job.after.index}]" if job.after and not job.after.finished else ""
    return f"[{job.index}] {job.name}: {state}{wait}\n    {shlex.join(job.argv(python, threads))}"


def threads_per_run(a: SweepArgs) -> int:
    if a.threads:
        return a.threads
    if a.cluster == "slurm":
        return a.cpus_per_run
    return max(1, (os.cpu_count() or 1) // max(1, a.max_parallel))


def run_local(jobs: list[Job], a: SweepArgs, threads: int, folder: Path) -> int:
    """At most --max-parallel jobs at once; an online run starts once its offline job has finished."""
    executor = submitit.LocalExecutor(folder=folder)
    gpus = dict(gpus_per_node=a.gpus_per_run, visible_gpus=tuple(range(a.gpus_per_run))) if a.gpus_per_run else {}
    executor.update_parameters(timeout_min=a.time_min, **gpus)
    todo = [j for j in jobs if not j.finished]
    done, failed, running = [], [], {}
    start, total = time.time(), len(todo)
    share_cores = threads * a.max_parallel > (os.cpu_count() or 1)  # --threads above the cores' split
    # Ctrl-C, or a kill of this process, stops the runs too (a background shell ignores SIGINT unless reset)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    print(f"[sweep] {len(jobs) - total} of {len(jobs)} jobs already finished; {total} to run, "
          f"{a.max_parallel} at a time, {threads} thread(s) each", flush=True)
    try:
        while todo or running:
            for job, handle in list(running.items()):
                if not handle.done():
                    continue
                del running[job]
                try:
                    handle.result()
                    done.append(job)
                    print(f"[sweep {time.time() - start:7.0f}s] finished {job.name}", flush=True)
                except Exception as e:  # noqa: BLE001 (the job's own error, reported and the sweep goes on)
                    failed.append(job)
                    print(f"[sweep] FAILED {job.name}: {str(e).strip().splitlines()[-1]}", flush=True)
                    print(_log_tail(job), flush=True)
            for job in list(todo):
                if job.after in failed:
                    todo.remove(job)
                    failed.append(job)
                    print(f"[sweep] skipping {job.name}: its offline job failed", flush=True)
                elif job.writer and len(running) < a.max_parallel:
                    todo.remove(job)
                    failed.append(job)
                    print(f"[sweep] skipping {job.name}: process {job.writer} is still writing {job.run_dir} (a run "
                          "of a sweep that was killed?); stop it, then launch again", flush=True)
                elif len(running) < a.max_parallel and (job.after is None or job.after.finished):
                    todo.remove(job)
                    running[job] = executor.submit(RunJob(job, a.python, threads, os.getpid(), share_cores))
                    print(f"[sweep {time.time() - start:7.0f}s] started {job.name} ({total - len(todo)}/{total}) "
                          f"-> {job.run_dir}", flush=True)
            if todo or running:
                time.sleep(a.poll_s)
    except KeyboardInterrupt:
        for job in running:
            pid_file = job.run_dir.parent / f"{job.run_dir.name}.pid"
            try:
                os.kill(int(pid_file.read_text()), signal.SIGTERM)  # the algorithm file; its checkpoints stay
            except (OSError, ValueError):
                pass
        # each run saves at its next safe point and exits, and its submitit controller with it; a controller still
        # running after STOP_WAIT_S (or at a second Ctrl-C) is cancelled, which it reports with a traceback
        try:
            deadline = time.time() + STOP_WAIT_S
            while time.time() < deadline and not all(handle.done() for handle in running.values()):
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        for handle in running.values():
            if not handle.done():
                handle.cancel()
        print("[sweep] interrupted: the same command continues (finished runs are skipped, the others resume)",
              flush=True)
        return 130
    print(f"[sweep] {len(done)} finished, {len(failed)} failed, in {(time.time() - start) / 60:.1f} min", flush=True)
    return 1 if failed else 0


def run_slurm(jobs: list[Job], a: SweepArgs, threads: int, folder: Path) -> int:
    """Every job submitted at once; online runs carry afterok dependencies on their offline job."""
    executor = submitit.SlurmExecutor(folder=folder, max_num_timeout=20)
    base = dict(time=a.time_min, cpus_per_task=a.cpus_per_run, mem=f"{a.mem_gb}G", ntasks_per_node=1)
    base.update({k: v for k, v in dict(partition=a.partition, account=a.account).items() if v})
    if a.gpus_per_run:
        base["gpus_per_node"] = a.gpus_per_run
    ids = {}
    for job in jobs:
        if job.finished:
            continue
        dependency = f"afterok:{ids[job.after.index]}" if job.after and job.after.index in ids else None
        executor.update_parameters(**base, job_name=f"{job.algo}-{job.task}-s{job.seed}", dependency=dependency)
        ids[job.index] = executor.submit(RunJob(job, a.python, threads)).job_id
        print(f"[sweep] submitted {job.name} as Slurm job {ids[job.index]}"
              + (f" ({dependency})" if dependency else ""), flush=True)
    print(f"[sweep] {len(ids)} jobs submitted; logs beside each run directory and in {folder}")
    return 0


def check_args(a: SweepArgs) -> None:
    """The sweep's own numbers in their domains, said in one line (a --max-parallel 0 would wait forever)."""
    for name, low in (("max_parallel", 1), ("threads", 0), ("gpus_per_run", 0), ("time_min", 1), ("mem_gb", 1),
                      ("cpus_per_run", 1)):
        if getattr(a, name) < low:
            raise GridError(f"--{name.replace('_', '-')} {getattr(a, name)}: must be a whole number >= {low}")
    if not (a.poll_s > 0 and a.poll_s < float("inf")):
        raise GridError(f"--poll-s {a.poll_s}: must be a finite number of seconds > 0")


def main(a: SweepArgs) -> int:
    check_args(a)
    jobs = load_grid(a.grid, a.root)
    threads = threads_per_run(a)
    if a.dry_run:
        for job in jobs:
            print(describe(job, a.python, threads))
        print(f"{len(jobs)} jobs, {sum(j.finished for j in jobs)} finished")
        return 0
    if submitit is None:
        raise GridError("algos/sweep.py needs submitit: pip install -r requirements.txt")
    folder = jobs[0].run_dir.parents[2] / ".submitit"
    folder.mkdir(parents=True, exist_ok=True)
    # the sweep holds an flock on sweep.pid for its life: a second sweep of the root is refused, and a file a killed
    # sweep left (or one holding anything at all) is taken over, whatever pid it names
    lock = open(folder / "sweep.pid", "a+")
    if a.cluster == "local":
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip()[:20] or "?"
            lock.close()
            raise GridError(f"another sweep (pid {holder}) is running on {folder.parent}; wait for it or stop it")
    lock.seek(0)
    lock.truncate()
    lock.write(str(os.getpid()))
    lock.flush()
    (folder / "jobs.json").write_text(json.dumps([dict(index=j.index, name=j.name, run_dir=str(j.run_dir),
                                                       after=j.after.index if j.after else None,
                                                       argv=j.argv(a.python, threads)) for j in jobs], indent=1))
    try:
        return (run_local if a.cluster == "local" else run_slurm)(jobs, a, threads, folder)
    finally:
        (folder / "sweep.pid").unlink(missing_ok=True)
        lock.close()


if __name__ == "__main__":
    try:
        sys.exit(main(tyro.cli(SweepArgs, description=__doc__)))
    except GridError as refused:  # a bad grid: one line and exit status 2, as the algorithm files' refusals
        print(f"error: {refused}", file=sys.stderr)
        sys.exit(2)
