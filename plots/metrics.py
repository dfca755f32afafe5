"""The thesis's metrics from run directories (evals.csv, config.json), shared by tables.py and curves.py.

Per run, from its online evaluations S(t) (thesis §2.2, Appendix F). The windows are the thesis's, either
scaled from its 400K-step online phase to the run's `online_steps` (windows="scaled", the default: a 8K run's
100K is 2K, its 350K 7K) or at the thesis's absolute steps (windows="thesis": a 100K run's F.5 window is the
whole run, and its F.1 at 400K is NaN, not reached):
  offline     S(0), the pretrained policy at online step 0 (Table F.3); this and the two catastrophic
              failures are NaN ("–" in the tables) for a run without pretraining (sac.py)
  cf_early    catastrophic failure S(0) - min S(t) over 0 <= t <= 100K (Table F.5)
  cf_all      the same over the whole online phase (Table F.4)
  asymptotic  mean S(t) over 350K <= t <= 400K
  final       S at 400K (Table F.1); final_350: S at 350K (Table F.2)
  end         S at the run's last online step (what F.1 is with scaled windows)
  hours       online wall time, first to last online evaluation (Table C.2)
Across seeds: mean, standard error and a 95 % percentile-bootstrap interval. Across tasks, with the rliable
package (Agarwal et al., NeurIPS 2021): the mean of the task means and the interquartile mean (IQM) of all
runs' scores with stratified-bootstrap 95 % intervals (runs resampled within each task); the probability
that one column improves on another (rliable's, from the Mann-Whitney statistic per task, averaged over
tasks) with its bootstrap interval; and performance profiles (the share of runs scoring above tau).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "algos"))
import data  # noqa: E402 (the tasks' default datasets)

THESIS_ONLINE_STEPS = 400_000
EARLY_WINDOW = 100_000 / THESIS_ONLINE_STEPS  # the catastrophic-failure window, as a fraction
LATE_START = 350_000 / THESIS_ONLINE_STEPS  # start of the asymptotic window and the F.2 step

# Run settings that never tell two variants apart: paths (`dataset` is compared by what it names: dataset_name), hardware, and what only logs or saves (a run's
# numbers are the same with and without --diagnostics, at any --log-every or --eval-envs; tested), and the
# speed options that compute the same function (--compile, and older runs' --factor-first-layer: other float rounding).
NOT_A_SETTING = {"seed", "run_dir", "resume", "load_offline", "threads", "device", "track", "wandb_project", "env",
                 "eval_starts",  # which start states the evaluations played: the table's --eval-starts picks one
                 "compile", "compile_mode", "diagnostics", "snapshot_every", "snapshot_until", "log_every",
                 "checkpoint_every", "eval_envs", "save_offline_every", "factor_first_layer", "overwrite"}
METRICS = ("offline", "cf_early", "cf_all", "asymptotic", "final", "final_350", "end", "hours", "floor_early")
WINDOWS = ("scaled", "thesis")
# --eval-starts: which evaluations a table reads. fixed: the same start states at every evaluation (evals.csv's
# success_rate, this project's bed); fresh: new ones at every evaluation, WSRL's protocol (fresh_success_rate)
EVAL_STARTS = {"fixed": "success_rate", "fresh": "fresh_success_rate"}


class RunError(ValueError):
    """A directory that gives no numbers, with the reason."""


@dataclass
class Run:
    dir: Path
    config: dict
    steps: np.ndarray  # online evaluation steps
    success: np.ndarray  # success rate at each of them
    wall: np.ndarray  # seconds trained at each: evals.csv's train_time (a stop between resumes not counted), or
    # wall_time where the run's evals.csv predates train_time (then C.2 includes a resumed run's stops)
    offline_steps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    offline_success: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def algo(self) -> str:
        return self.config.get("algo", "?")

    @property
    def task(self) -> str:
        return self.config["env"]  # read_run makes sure there is one

    @property
    def online_steps(self) -> int:
        return int(self.config["online_steps"])

    @property
    def pretrained(self) -> bool:
        """Whether online step 0 is a pretrained policy (sac.py's runs start from scratch)."""
        return bool(self.config.get("load_offline")) or self.config.get("offline_steps", 0) > 0

    @property
    def finished(self) -> bool:
        return len(self.steps) > 0 and self.steps[-1] >= self.online_steps


def read_run(run_dir: Path, starts: str = "fixed") -> Run:
    """A run's evaluations on the starts of --eval-starts (fixed or fresh); RunError says why a directory has none
    (not a run, not online yet, bad file, no evaluation on those starts)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError("not a directory")
    if not (run_dir / "config.json").is_file():
        raise RunError("no config.json, so not a run directory of algos/")
    try:
        config = json.loads((run_dir / "config.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunError(f"config.json is not valid JSON ({e})") from None
    if not isinstance(config, dict) or not isinstance(config.get("env"), str):
        raise RunError("config.json has no 'env', so it is not one a run of algos/ wrote")
    if not (run_dir / "evals.csv").is_file():
        raise RunError("no evals.csv (the run stopped before its first evaluation)")
    try:
        text = (run_dir / "evals.csv").read_text()
        rows = list(csv.DictReader(io.StringIO(text)))
    except (UnicodeDecodeError, csv.Error) as e:
        raise RunError(f"evals.csv is not a CSV file ({type(e).__name__}); expected columns "
                       "phase,step,success_rate,return,wall_time[,train_time]") from None
    if text and not text.endswith("\n"):  # the runs write whole files: a last line without its end was cut
        raise RunError(f"evals.csv ends inside a line (line {text.count(chr(10)) + 1}): a copy cut short? copy it again")
    try:
        timed = all(r.get("train_time") not in (None, "") for r in rows if r["phase"] == "online")
        column = EVAL_STARTS[starts]
        played = config.get("eval_starts", "fixed")
        if played not in (starts, "both") and any(r.get(column) in (None, "") for r in rows if r["phase"] == "online"):
            other = "fresh" if starts == "fixed" else "fixed"
            raise RunError(f"no evaluation on {starts} start states (evals.csv has no {column}: the run's --eval-starts "
                           f"was {played}); read its {other} ones with --eval-starts {other}")
        online = [(int(r["step"]), float(r[column]), float(r["train_time"]) if timed else float(r["wall_time"]))
                  for r in rows if r["phase"] == "online"]
        offline = [(int(r["step"]), float(r[column])) for r in rows if r["phase"] == "offline" and r.get(column)]
        odd = sorted({r["phase"] for r in rows} - {"offline", "online"})
    except RunError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise RunError(f"evals.csv is malformed ({e!r}); expected columns phase,step,success_rate,return,wall_time"
                       "[,train_time]") from None
    if odd:
        raise RunError(f"evals.csv has rows of phase {', '.join(map(repr, odd))}: a run writes 'offline' and 'online' "
                       "only (a hand-edited file?)")
    if not all(0 <= s <= 1 for s in [s for _, s, _ in online] + [s for _, s in offline]):  # NaN fails too
        raise RunError(f"evals.csv holds a {column} outside [0, 1] or NaN, which no run writes (a share of episodes): "
                       "a damaged or hand-edited file")
    for phase, steps in (("online", [s for s, _, _ in online]), ("offline", [s for s, _ in offline])):
        if any(later <= earlier for earlier, later in zip(steps, steps[1:])):
            raise RunError(f"evals.csv's {phase} steps do not increase (repeated or out of order): a damaged or "
                           "hand-edited file")
    times = np.array([t for _, _, t in online])
    if len(times) and (not np.isfinite(times).all() or (np.diff(times) < 0).any()):
        line = 2 + next((k for k, r in enumerate(rows) if r["phase"] == "online"), 0)
        raise RunError(f"evals.csv's online {'train_time' if timed else 'wall_time'} is not finite and increasing "
                       f"(online rows from line {line}): a damaged or hand-edited file")
    if not online or online[0][0] != 0:
        raise RunError("no online evaluation at step 0 yet (still in its offline phase?)")
    if config.get("online_steps", 0) == 0:
        raise RunError("an offline-only run (--online-steps 0): it has no online phase to measure")
    steps, success, wall = (np.array(c) for c in zip(*online))
    run = Run(run_dir, config, steps, success, wall)
    if offline:
        run.offline_steps, run.offline_success = (np.array(c) for c in zip(*offline))
    return run


def read_offline(job_dir: Path) -> tuple[str, str, np.ndarray, np.ndarray]:
    """An offline job's (task, algorithm, offline steps, success) from its offline-phase evaluations."""
    job_dir = Path(job_dir)
    try:
        config = json.loads((job_dir / "config.json").read_text())
        task = config["env"]
        with open(job_dir / "evals.csv") as f:
            rows = [(int(r["step"]), float(r["success_rate"])) for r in csv.DictReader(f) if r["phase"] == "offline"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise RunError(f"{job_dir}: no readable offline evaluations ({e})") from None
    if not rows:
        raise RunError(f"{job_dir}: no offline-phase evaluations (--offline-eval-every 0?)")
    steps, success = (np.array(c) for c in zip(*rows))
    return task, config.get("algo", "?"), steps, success


def run_metrics(run: Run, windows: str = "scaled") -> dict[str, float]:
    """The per-run metrics of the module docstring; NaN where the run has not reached the window."""
    if windows not in WINDOWS:
        raise ValueError(f"windows must be one of {WINDOWS}, not {windows!r}")
    steps, success, n = run.steps, run.success, run.online_steps
    span = n if windows == "scaled" else THESIS_ONLINE_STEPS  # the step that plays the thesis's 400K
    s0 = success[0]
    early = success[steps <= EARLY_WINDOW * span]
    late = success[(steps >= LATE_START * span) & (steps <= span)]
    reached_late = steps[-1] >= span

    def at(step: float) -> float:  # the evaluation at that step (the latest at or before it, within the run)
        if steps[-1] < step:
            return math.nan
        return float(success[steps <= step][-1])

    reached_early = steps[-1] >= EARLY_WINDOW * span
    pretrained = run.pretrained  # without pretraining there is no offline success to lose (the thesis's "–")
    return {"offline": float(s0) if pretrained else math.nan,
            "cf_early": float(s0 - early.min()) if reached_early and pretrained else math.nan,
            "cf_all": float(s0 - success[steps <= span].min()) if reached_late and pretrained else math.nan,
            "asymptotic": float(late.mean()) if reached_late and len(late) else math.nan,
            "final": at(span), "final_350": at(LATE_START * span), "end": at(n),
            "floor_early": noise_floor(float(s0), run.config.get("eval_episodes"), len(early))
            if reached_early and pretrained else math.nan,
            "hours": float(run.wall[-1] - run.wall[0]) / 3600 if steps[-1] >= n else math.nan}


def dataset_name(config: dict) -> str | None:
    """The data a run trained on, the same on every machine: the Minari id (the task's default where config.json
    says null), or a dataset file's name without its folder (files are stored absolute)."""
    dataset = config.get("dataset")
    if dataset is None:
        return data.TASKS[config["env"]].default_dataset if config.get("env") in data.TASKS else None
    if dataset.endswith((".hdf5", ".h5", ".npy")) or ".npy," in dataset:
        return ",".join(Path(part).name for part in dataset.split(","))
    return dataset


def settings(run: Run) -> dict:
    """What makes a variant: the run's config less seed/paths/device, plus its offline job's settings."""
    out = {k: v for k, v in run.config.items() if k not in NOT_A_SETTING}
    if "dataset" in out:
        out["dataset"] = dataset_name(run.config)
    offline_config = Path(run.config.get("load_offline") or "").parent / "config.json"
    if run.config.get("load_offline") and offline_config.is_file():
        for k, v in json.loads(offline_config.read_text()).items():
            if k not in NOT_A_SETTING and k not in ("online_steps", "eval_every", "eval_episodes", "dataset"):
                out[f"offline.{k}"] = v
    return out


def label_runs(runs: list[Run], ignore: frozenset[str] = frozenset()) -> dict[Path, str]:
    """Column label per run: the algorithm, plus the settings that differ between its runs of one task.

    Per-task presets (e.g. kitchen's and pen's learning rates) differ between tasks and do not split a
    column; two runs of one task with different flags always do. A setting missing from some runs'
    config.json (they predate the flag, so ran at its default) is not compared, nor the settings in ignore."""
    labels = {}
    for algo in sorted({r.algo for r in runs}):
        mine = [r for r in runs if r.algo == algo]
        varying = set()
        for task in {r.task for r in mine}:
            configs = [settings(r) for r in mine if r.task == task]
            keys = set.intersection(*(set(c) for c in configs)) - ignore  # a flag newer than some runs is not compared
            varying |= {k for k in keys if len({json.dumps(c.get(k), sort_keys=True) for c in configs}) > 1}
        for r in mine:
            s = settings(r)
            labels[r.dir] = algo + "".join(f" {k}={s.get(k)}" for k in sorted(varying))
    return labels


def parse_names(pairs: list[list[str]] | None) -> dict[str, str]:
    """--name LABEL NAME pairs -> {label: name}, in the order given (a name given twice would merge two columns)."""
    names = {}
    for label, name in pairs or []:
        if name in names.values() and names.get(label) != name:
            raise SystemExit(f"--name: {name!r} is given to two columns; give each column its own name")
        names[label] = name
    return names


def factor_keys(factor: str | None) -> frozenset[str]:
    """The settings a --factor names: the flag, and the same flag of the offline job the run loaded."""
    return frozenset({factor, f"offline.{factor}"}) if factor else frozenset()


def factor_level(run: Run, factor: str):
    """The run's value of the --factor setting (its offline job's when the run has none), or None."""
    s = settings(run)
    return s.get(factor, s.get(f"offline.{factor}"))


def level_text(factor: str, level) -> str:
    return f"{factor}={json.dumps(level) if isinstance(level, (list, dict)) else level}"


def column_labels(runs: list[Run], names: dict[str, str] | None = None,
                  factor: str | None = None) -> tuple[dict[Path, str], list[str], dict[Path, str]]:
    """The plots' columns: (column per run, the columns in order, base column per run).

    The base column is label_runs' label without the --factor settings, renamed by names (label -> name, a
    label not named keeps its own); with a factor the column appends its level ("ANCHOR num_critics=10").
    Order: the named columns in the order of names, then the others sorted; a factor's levels ascending.
    A name whose label matches no run is refused, listing the labels there are."""
    names = names or {}
    labels = label_runs(runs, factor_keys(factor))
    unknown = [label for label in names if label not in labels.values()]
    if unknown:
        raise SystemExit(f"--name {unknown[0]!r}: no column has that label; the labels: "
                         f"{', '.join(sorted(set(labels.values())))}")
    base = {d: names.get(label, label) for d, label in labels.items()}
    levels = {r.dir: factor_level(r, factor) for r in runs} if factor else {}
    if factor and all(v is None for v in levels.values()):
        raise SystemExit(f"--factor {factor}: no run has that setting in its config.json")
    column = {d: base[d] + (f" {level_text(factor, levels[d])}" if factor else "") for d in base}
    rank = {name: k for k, name in enumerate(names.values())}
    keys = {}  # column -> its place
    for d, c in column.items():
        level = levels.get(d)
        numeric = isinstance(level, (int, float))
        keys[c] = (rank.get(base[d], len(rank)), base[d], not numeric, level if numeric else json.dumps(level))
    return column, sorted(keys, key=keys.get), base


def noise_floor(success: float, episodes: int | None, evaluations: int) -> float:
    """F.5 of a policy that never changes: E[S(0) - min S(t)] over `evaluations` evaluations (step 0 included) of
    `episodes` episodes each, every one an independent draw of Binomial(episodes, success) / episodes, as fresh start
    states make them. A fresh-start F.5 near it is what sampling alone gives, not a drop. Exact: E[min] is the sum
    over k of P(min >= k) / episodes."""
    if not episodes or evaluations < 1 or math.isnan(success):
        return math.nan
    p = min(max(success, 0.0), 1.0)
    cdf = np.cumsum([math.comb(episodes, k) * p ** k * (1 - p) ** (episodes - k) for k in range(episodes + 1)])
    expected_min = sum(max(1.0 - cdf[k - 1], 0.0) ** evaluations for k in range(1, episodes + 1)) / episodes
    return p - expected_min


def paired_difference(a: dict, b: dict) -> dict:
    """b - a over the seeds both have (the same seed: the same pretraining and data), their mean with a 95 % t
    interval over those differences, and how many seeds show each sign. With 3 seeds the interval is wide (t 4.30):
    a bootstrap over three values would be far too narrow."""
    from scipy import stats

    diffs = np.array([b[s] - a[s] for s in sorted(set(a) & set(b)) if not (math.isnan(a[s]) or math.isnan(b[s]))])
    n = len(diffs)
    if n == 0:
        return {"diff": math.nan, "ci": (math.nan, math.nan), "n": 0, "above": 0, "below": 0}
    half = float(stats.t.ppf(0.975, n - 1) * diffs.std(ddof=1) / math.sqrt(n)) if n > 1 else math.inf
    return {"diff": float(diffs.mean()), "ci": (float(diffs.mean() - half), float(diffs.mean() + half)), "n": n,
            "above": int((diffs > 0).sum()), "below": int((diffs < 0).sum())}


def difference_ci(a: list[float], b: list[float], reps: int = 10_000, seed: int = 0) -> dict:
    """mean(b) - mean(a) of two independent sets of seeds, with a 95 % percentile-bootstrap interval (each set
    resampled on its own); NaN where either set has no finite value."""
    a = np.array([x for x in a if not math.isnan(x)], dtype=float)
    b = np.array([x for x in b if not math.isnan(x)], dtype=float)
    if not len(a) or not len(b):
        return {"change": math.nan, "ci": (math.nan, math.nan), "n": (len(a), len(b))}
    rng = np.random.default_rng(seed)
    boot = (b[rng.integers(0, len(b), size=(reps, len(b)))].mean(1)
            - a[rng.integers(0, len(a), size=(reps, len(a)))].mean(1))
    return {"change": float(b.mean() - a.mean()), "ci": (float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))),
            "n": (len(a), len(b))}


def bootstrap_ci(values: np.ndarray, stat=np.mean, reps: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of stat over the values (seeds)."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return (float(values[0]), float(values[0])) if len(values) else (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    samples = values[rng.integers(0, len(values), size=(reps, len(values)))]
    estimates = np.apply_along_axis(stat, 1, samples) if stat is not np.mean else samples.mean(1)
    return float(np.percentile(estimates, 2.5)), float(np.percentile(estimates, 97.5))


def seed_summary(values: list[float]) -> dict:
    """Mean, standard error (0 for one seed) and bootstrap interval over the seeds that have the value."""
    v = np.array([x for x in values if not math.isnan(x)], dtype=float)
    if len(v) == 0:
        return {"n": 0, "mean": math.nan, "se": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    se = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0
    low, high = bootstrap_ci(v)
    return {"n": len(v), "mean": float(v.mean()), "se": se, "ci_low": low, "ci_high": high}


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all the scores: rliable's aggregate_iqm, which is scipy's trim_mean (floor(n/4) cut
    from each end), computed as it does (the same partition, then the mean: the same float), without its per-call
    overhead, which dominated every bootstrap (2,000 replicates per cell; tests/test_plots.py checks the equality)."""
    scores = np.asarray(scores, dtype=float).ravel()
    if not len(scores):
        return math.nan
    cut = int(0.25 * len(scores))
    return float(np.mean(np.partition(scores, (cut, len(scores) - cut - 1))[cut:len(scores) - cut], axis=0))


@contextlib.contextmanager
def quiet_arch():
    """rliable hands arch's bootstrap a RandomState (for seeded intervals), which arch now warns about every call."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        yield


@contextlib.contextmanager
def seeded_global_numpy(seed: int):
    """rliable's StratifiedIndependentBootstrap (a list of score arrays) draws its resamples from numpy's global RNG
    (np.random.choice), not from the random_state it is handed: seed that RNG for the call, so that an interval
    does not depend on what drew from it before in the process, and give back its state after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def aggregate(per_task: dict[str, list[float]], reps: int = 2_000, seed: int = 0) -> dict:
    """Across tasks (rliable): mean of the task means and IQM of all runs' scores, stratified-bootstrap 95 % CIs."""
    from rliable import library as rly

    scores = [np.array([x for x in v if not math.isnan(x)], dtype=float) for v in per_task.values()]
    scores = [v for v in scores if len(v)]  # [runs] per task, the runs per task may differ
    if not scores:
        return {"mean": math.nan, "iqm": math.nan, "mean_ci": (math.nan, math.nan), "iqm_ci": (math.nan, math.nan)}

    def mean_and_iqm(*task_scores: np.ndarray) -> np.ndarray:
        return np.array([np.mean([t.mean() for t in task_scores]), iqm(np.concatenate(task_scores))])

    with quiet_arch(), seeded_global_numpy(seed):
        point, interval = rly.get_interval_estimates({"x": scores}, mean_and_iqm, reps=reps,
                                                     random_state=np.random.RandomState(seed))
    (mean_low, iqm_low), (mean_high, iqm_high) = interval["x"]
    return {"mean": float(point["x"][0]), "iqm": float(point["x"][1]), "mean_ci": (float(mean_low), float(mean_high)),
            "iqm_ci": (float(iqm_low), float(iqm_high))}


def as_matrix(per_task: dict[str, list[float]], tasks: list[str]) -> np.ndarray | None:
    """rliable's score matrix [runs, tasks], or None unless every task has the same number of finite scores."""
    columns = [[x for x in per_task.get(t, []) if not math.isnan(x)] for t in tasks]
    if not columns or len({len(c) for c in columns}) != 1 or not columns[0]:
        return None
    return np.array(columns, dtype=float).T


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int = 2_000, seed: int = 0) -> dict:
    """P(X > Y) of two score matrices [runs, tasks] (rliable), with its 95 % bootstrap interval (runs resampled)."""
    from rliable import library as rly
    from rliable import metrics as rlm

    with quiet_arch(), seeded_global_numpy(seed):
        point, interval = rly.get_interval_estimates({"x": [x, y]}, rlm.probability_of_improvement, reps=reps,
                                                     random_state=np.random.RandomState(seed))
    low, high = np.ravel(interval["x"])  # [2, 1]: the lower and upper bound
    return {"p": float(point["x"]), "ci": (float(low), float(high))}


def performance_profile(scores: dict[str, np.ndarray], taus: np.ndarray, reps: int = 2_000) -> tuple[dict, dict]:
    """rliable's score distributions: per column ([runs, tasks] scores), the share of runs above each tau, with
    95 % stratified-bootstrap bands [2, taus] (rliable seeds nothing here: the bands move a little between calls)."""
    from rliable import library as rly

    with quiet_arch():
        return rly.create_performance_profile(scores, taus, reps=reps)


def check_image_output(path: Path | None, flag: str) -> None:
    """An image file name whose extension names a format matplotlib writes, or a one-line refusal (exit status 2)
    before any work: a folder, or a name without such an extension, would fail only once the figure is drawn."""
    from matplotlib.backend_bases import FigureCanvasBase

    if path is None:
        return
    why = ("a folder: give a file name in it, such as curves.png" if Path(path).is_dir() else None
           if Path(path).suffix[1:].lower() in FigureCanvasBase.get_supported_filetypes() else
           "no image extension matplotlib knows (.png, .pdf, .svg, ...)")
    if why:
        print(f"error: {flag} {path}: {why}", file=sys.stderr)
        raise SystemExit(2)


def write_output(path: Path, write) -> None:
    """write(tmp) makes the file at a temporary name beside path (the same extension, for matplotlib), renamed over
    path once complete: an interrupted tool leaves the last whole file, and a path that cannot be written (or an
    image format matplotlib does not know) is said in one line with exit status 2."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except (OSError, ValueError) as e:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e).splitlines()[0]
        print(f"error: cannot write {path}: {why}", file=sys.stderr)
        raise SystemExit(2) from None


def load_runs(run_dirs: list[Path], starts: str = "fixed") -> tuple[list[Run], list[str]]:
    """The runs that give numbers, and a line per directory skipped with its reason."""
    runs, skipped = [], []
    for d in run_dirs:
        try:
            runs.append(read_run(d, starts))
        except RunError as e:
            skipped.append(f"skipping {d}: {e}")
    return runs, skipped


def one_run_per_seed(runs: list[Run], names: dict[str, str] | None = None, factor: str | None = None) -> list[Run]:
    """The rule of every table and curve: a directory named twice (overlapping globs) counts once, and two
    directories of one cell's settings and seed are refused (they would count one run twice)."""
    runs = list({r.dir.resolve(): r for r in runs}.values())
    labels, first = column_labels(runs, names, factor)[0], {}
    for r in runs:
        twin = first.setdefault((r.task, labels[r.dir], r.config["seed"]), r.dir)
        if twin != r.dir:
            raise SystemExit(f"{twin} and {r.dir}: the same settings and seed ({r.task}, {labels[r.dir]}, seed "
                             f"{r.config['seed']}), so a cell would count one run twice; pass one of them")
    return runs


def runs_from_arguments(run_dirs: list[Path], starts: str = "fixed") -> list[Run]:
    """The command-line scripts' load: the runs that give numbers, each skipped directory said on stderr, and a
    clear stop when none is left."""
    import sys

    runs, skipped = load_runs(run_dirs, starts)
    for line in skipped:
        print(line, file=sys.stderr)
    if not runs:
        raise SystemExit("no run directory with online evaluations among the arguments")
    return runs
