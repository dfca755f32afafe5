"""The CQL family: algos/anchor.py and algos/calql.py against algos/cql.py."""

import ast
import dataclasses
import functools
import importlib
import math
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import anchor
import calql
import cql
import data
from conftest import ALGO_FILES, HANG_S, ROOT, TINY, tiny_args
from test_cql import read_evals, toy_batch
from test_data import write_minari_for

ALGOS = ROOT / "algos"


BANNERS = ["config", "networks", "algorithm", "replay and evaluation", "main", "run bookkeeping"]  # style.md's order
# The file each algorithm file copies (the README's table): what diff against it shows is the method.
BASE = {"anchor": "cql", "calql": "cql", "wsrl": "calql", "porl": "cql", "sac": "cql", "iql": "cql"}
# The top-level definitions a file owns, which may differ from its base file's; every other definition it shares
# with its base is byte-identical, and so is every definition two files share that neither owns.
OWN = {
    "anchor": {"ALGO", "Args", "TASK_PRESETS", "preset", "actor_loss", "main"},
    "calql": {"ALGO", "Args", "preset", "cql_gap", "ReplayBuffer", "main"},
    "wsrl": {"ALGO", "Args", "STARTS_FROM", "preset", "check_flags", "main"},
    "porl": {"ALGO", "Args", "preset", "check_flags", "main"},
    # no offline phase, no CQL term or multiplier, no offline data in the buffer
    "sac": {"ALGO", "Args", "PRESETS", "TASK_PRESETS", "preset", "Agent", "make_agent", "backup_actions",
            "critic_objective", "actor_objective", "update_step", "high_utd_update_step", "ReplayBuffer", "agent_state",
            "load_agent_state", "main"},
    # the IQL losses; its optional KL term (thesis §5.4) is anchor.py's on IQL's Gaussian actor
    "iql": {"ALGO", "Args", "PRESETS", "STARTS_FROM", "preset", "actor_loss", "update_step",
            "gaussian_kl", "kl_weight_schedule", "main"},
}

@functools.lru_cache(maxsize=None)
def definitions(algo):
    """Top-level functions, classes and constants of algos/{algo}.py: name -> source, and the names it reads."""
    text = (ALGOS / f"{algo}.py").read_text()
    tree = ast.parse(text)
    lines = text.encode().splitlines(keepends=True)

    def source(node):  # ast.get_source_segment's text (offsets in UTF-8 bytes), without its split of the file per call
        chunk = lines[node.lineno - 1:node.end_lineno]
        chunk[-1] = chunk[-1][:node.end_col_offset]
        chunk[0] = chunk[0][node.col_offset:]
        return b"".join(chunk).decode()

    defined = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            defined[node.name] = source(node)
        elif isinstance(node, ast.Assign):
            defined.update({t.id: source(node) for t in node.targets if isinstance(t, ast.Name)})
    read = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)}
    read |= {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    return defined, read


def test_every_file_has_the_sections_in_order():
    for algo in ALGO_FILES:
        text = (ALGOS / f"{algo}.py").read_text()
        assert re.findall(r"^# ---- (.*) ----$", text, re.M) == BANNERS, algo


def test_the_reading_part_fits_two_columns_of_a_side_by_side_diff():
    """Above the run-bookkeeping banner (the method and the loop) no line is over 110 characters, so that `diff -y`
    or an editor split of two files fits a laptop screen; main keeps its bookkeeping to the calls on Run, and the
    reading part of cql.py and anchor.py stays inside issue 48's line budget."""
    for algo in ALGO_FILES:
        text = (ALGOS / f"{algo}.py").read_text()
        reading = text[:text.index("# ---- run bookkeeping ----")].splitlines()
        long = [(k + 1, len(line)) for k, line in enumerate(reading) if len(line) > 110]
        assert not long, (algo, long)
        main = text[text.index("def main("):text.index("# ---- run bookkeeping ----")]
        for bookkeeping in ("guard.", "stop.", "restore_or_start(", "save_run_file(", "last_log", "logger."):
            assert bookkeeping not in main, (algo, bookkeeping)
        # issue 67's budget for what a student reads (the method moved up): cql.py's in 740 lines, anchor.py's in 810
        assert len(reading) <= {"cql": 740, "anchor": 810}.get(algo, len(reading)), (algo, len(reading))
        # and the bookkeeping below the banner may not grow back: issue 67 cut it from 829 lines to 520-536 (its goal
        # is 450); wsrl.py's own check_flags is longer, sac.py lacks what an offline phase needs
        appendix = text[text.index("# ---- run bookkeeping ----"):].splitlines()
        assert len(appendix) <= 536, (algo, len(appendix))


def origin(algo, name, defined):
    """The file a definition comes from: up the BASE chain while the file neither owns it nor lacks it in its base."""
    while algo != "cql" and name not in OWN[algo] and name in defined[BASE[algo]]:
        algo = BASE[algo]
    return algo


def test_shared_definitions_are_byte_identical():
    defined = {algo: definitions(algo)[0] for algo in ALGO_FILES}
    for algo in BASE:
        assert OWN[algo] <= set(defined[algo]), f"OWN lists what {algo}.py does not define: {OWN[algo] - set(defined[algo])}"
    copies = {}  # (name, the file it comes from) -> {file: source}
    for algo in ALGO_FILES:
        for name, source in defined[algo].items():
            copies.setdefault((name, origin(algo, name, defined)), {})[algo] = source
    differ = [f"{name} (from {src}.py) in {', '.join(files)}" for (name, src), files in copies.items()
              if len(set(files.values())) > 1]
    assert not differ, f"copies that differ (make them equal, or list the name in OWN): {differ}"


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_no_file_defines_what_it_never_uses(algo):
    defined, read = definitions(algo)
    assert not [n for n in defined if n not in read and n != "main"], algo


# sac.py's diff is mostly deletions (the CQL term, the offline phase, the Chapter 3 controls that need one):
# its additions (its own preset table, the domains of its flags, its update without the CQL term in WSRL's plain and
# high-UTD forms) are held to 100 lines. iql.py lacks the critic-shift
# penalty and the CQL term (thesis §3.3 is CQL's) and has WSRL's IQL settings in its own preset table; wsrl.py its
# online backup flag; each file the domains of its own flags. (iql: 460 -> 470 when the reading part was
# wrapped at 110 columns, issue 48: its own preset lines break where cql.py's do not; 470 -> 480 when the critic
# shift of the diagnostics moved to plots/diagnostics.py, issue 67: iql.py dropped the shift's three functions, so
# only its deletions grew, and its additions fell from 214 to 207.)
@pytest.mark.parametrize("base,other,limit,added_limit", [("cql", "anchor", 120, 120), ("cql", "calql", 160, 160),
                                                          ("cql", "sac", 440, 100), ("calql", "wsrl", 135, 135),
                                                          ("cql", "porl", 130, 130), ("cql", "iql", 480, 345)])
def test_diff_against_the_base_file_stays_small(base, other, limit, added_limit):
    out = subprocess.run(["diff", str(ALGOS / f"{base}.py"), str(ALGOS / f"{other}.py")], capture_output=True,
                         text=True).stdout
    changed = sum(line.startswith(("<", ">")) for line in out.splitlines())
    added = sum(line.startswith(">") for line in out.splitlines())
    assert 0 < changed <= limit and added <= added_limit, (changed, added)


# ---- every algorithm file ----
# Per file: the flags that make the tiny run exercise its own stages (porl's pre-sample, then SAC).
TINY_EXTRA = {"wsrl": dict(online_batch_size=64), "porl": dict(presample_steps=350)}


def _cli(algo, run_dir, *extra):
    """Online checkpoints wait for an episode end: with the 300-step horizon, 700 steps hold two."""
    fields = {f.name for f in dataclasses.fields(importlib.import_module(algo).Args)}
    flags = []
    for k, v in {**TINY, "offline_steps": 300, "online_steps": 700, "checkpoint_every": 40, "eval_every": 100,
                 "offline_eval_every": 100, **TINY_EXTRA.get(algo, {})}.items():
        if k in fields:
            flags += [f"--{k.replace('_', '-')}", *(map(str, v) if isinstance(v, tuple) else [str(v)])]
    return [sys.executable, str(ALGOS / f"{algo}.py"), "--env", "pointmaze-umaze", "--device", "cpu",
            "--run-dir", str(run_dir), *flags, *extra]


def assert_same_tensors(a, b, where=""):
    """Bitwise equality of two nested checkpoint structures (dicts, lists, tensors, numbers)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same_tensors(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            assert_same_tensors(x, y, f"{where}/{k}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    else:
        assert a == b, where


@pytest.mark.parametrize("algo,kill_phase,flags", [("cql", "offline", ()), ("sac", "online", ("--act-before-update",))]
                         + [(algo, "online", ()) for algo in ALGO_FILES])
def test_resume_after_kill_gives_the_same_run(pointmaze_data, tmp_path, beside, algo, kill_phase, flags):
    """Killed and resumed, a run writes the uninterrupted run's evals.csv and ends with its weights, bit for bit
    (at these sizes every evaluation is success 0, so evals.csv alone cannot see a diverged run). With
    --act-before-update no picked action is pending at a checkpoint (they are written at episode ends)."""
    env = {**os.environ, "MINARI_DATASETS_PATH": str(pointmaze_data)}
    full = tmp_path / "full"
    uninterrupted = beside(_cli(algo, full, *flags), env)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_cli(algo, killed, *flags), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoint = killed / "checkpoint.pt"
    deadline = time.time() + HANG_S
    while time.time() < deadline and proc.poll() is None:
        if checkpoint.exists():
            try:
                state = torch.load(checkpoint, weights_only=False)["state"]
            except (EOFError, RuntimeError):  # caught between the write and the rename
                continue
            if state["phase"] == kill_phase and state["step"] > 0:
                break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert 0 < state["step"] < (300 if kill_phase == "offline" else 700)
    subprocess.run([sys.executable, str(ALGOS / f"{algo}.py"), "--resume", str(killed)], env=env, check=True,
                   capture_output=True, timeout=HANG_S)
    uninterrupted.finish()
    assert read_evals(killed) == read_evals(full)
    final = [torch.load(run / "final.pt", weights_only=False)["agent"] for run in (full, killed)]
    assert_same_tensors(*final)


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_a_refused_start_leaves_no_run_directory(pointmaze_data, tmp_path, algo, monkeypatch):
    module = importlib.import_module(algo)
    monkeypatch.setattr(data, "_network_reachable", lambda *a, **k: False)
    bad_starts = {"bad-maze-goal": dict(maze_goal=(0, 0))}
    if hasattr(module.Args, "dataset"):  # sac.py reads no dataset and loads no checkpoint
        bad_starts.update({
            "missing-minari-dataset": dict(env="door-binary"),  # not in the test's empty cache, and no network
            "missing-dataset-file": dict(dataset=str(tmp_path / "nope.hdf5")),
            "missing-offline-checkpoint": dict(load_offline=str(tmp_path / "nope.pt")),
        })
    for name, overrides in bad_starts.items():
        with pytest.raises((SystemExit, data.DatasetError)) as err:  # the command line: a one-line error for each
            module.main(tiny_args(module, tmp_path, name, **overrides))
        assert str(err.value), name
        assert not (tmp_path / name).exists(), f"{name}: {err.value}"
    sys.path.insert(0, str(ROOT / "plots"))
    import metrics

    (tmp_path / "started-and-stopped").mkdir()
    (tmp_path / "started-and-stopped" / "config.json").write_text('{"algo": "cql", "env": "pointmaze-umaze"}')
    (tmp_path / "empty").mkdir()
    runs, skipped = metrics.load_runs([tmp_path / "started-and-stopped", tmp_path / "empty"])
    assert runs == [] and len(skipped) == 2  # the tables skip both with a reason instead of failing
    assert "no evals.csv" in skipped[0] and "no config.json" in skipped[1]


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_openmp_threads_spin_when_idle_unless_the_user_says_otherwise(algo, capsys, monkeypatch):
    """A run alone on its cores keeps its idle OpenMP threads spinning (sleeping ones cost 1.3-3x): each file sets
    OMP_WAIT_POLICY=ACTIVE before torch loads OpenMP, leaves a value the user set alone, and warns a run of more
    than one thread when other processes keep the cores busy (spinning runs on shared cores: up to 20x slower)."""
    probe = (f"import sys; sys.path.insert(0, {str(ALGOS)!r}); import {algo}, os; "
             "print(os.environ['OMP_WAIT_POLICY'])")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=HANG_S)
    assert out.stdout.strip() == "ACTIVE", out.stderr
    out = subprocess.run([sys.executable, "-c", probe], env={**env, "OMP_WAIT_POLICY": "PASSIVE"}, capture_output=True,
                         text=True, timeout=HANG_S)
    assert out.stdout.strip() == "PASSIVE", out.stderr
    text = (ALGOS / f"{algo}.py").read_text()
    assert text.index('os.environ.setdefault("OMP_WAIT_POLICY", "ACTIVE")') < text.index("import torch")
    module = importlib.import_module(algo)
    threads, busy_cores = torch.get_num_threads(), module.busy_cores
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    try:
        for busy, warned in ((1.0, False), (2.6, True)):  # 2 threads: 2 free cores are needed
            monkeypatch.setattr(module, "busy_cores", lambda: busy)
            module.torch_device(dataclasses.replace(module.preset("pointmaze-umaze"), threads=2, device="cpu"))
            assert ("warning: other processes keep 2.6 of the 4 cores busy" in capsys.readouterr().out) == warned
        monkeypatch.setattr(module, "busy_cores", lambda: 3.0)  # one thread has no idle workers to spin
        module.torch_device(dataclasses.replace(module.preset("pointmaze-umaze"), threads=1, device="cpu"))
        assert "warning" not in capsys.readouterr().out
    finally:
        torch.set_num_threads(threads)
    assert 0 <= busy_cores(0.05) <= 4.5  # Linux's /proc/stat, read (os.cpu_count: 4 here)


# ---- ANCHOR ----
def test_closed_form_kl_matches_monte_carlo_of_the_squashed_policies():
    torch.manual_seed(0)
    mean, log_std = torch.tensor([[0.3, -0.5]], dtype=torch.float64), torch.tensor([[-0.7, -1.0]], dtype=torch.float64)
    mean_off, log_std_off = torch.tensor([[0.1, -0.2]], dtype=torch.float64), torch.tensor([[-0.9, -0.6]], dtype=torch.float64)
    closed = anchor.gaussian_kl(mean, log_std, mean_off, log_std_off)
    # Monte Carlo on the squashed actions: log pi(a) - log pi_off(a), each with its own tanh correction
    n = 200_000
    actions, log_p = anchor.Actor.sample_from(mean.expand(n, 2), log_std.expand(n, 2))
    pre_tanh = torch.atanh(actions.clamp(-1 + 1e-12, 1 - 1e-12))
    eps_off = (pre_tanh - mean_off) / log_std_off.exp()
    log_q = (-0.5 * eps_off.pow(2) - log_std_off - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_q = log_q - (2 * (math.log(2) - pre_tanh - torch.nn.functional.softplus(-2 * pre_tanh))).sum(-1)
    estimate = (log_p - log_q).mean()
    assert abs(float(estimate - closed)) < 0.02 * float(closed) + 0.005, (float(estimate), float(closed))
    assert float(anchor.gaussian_kl(mean, log_std, mean, log_std)) == pytest.approx(0.0, abs=1e-12)


def test_kl_schedules():
    args = dataclasses.replace(anchor.preset("pen-binary"), beta0=1.0, t_kl=80_000)
    linear = [anchor.kl_weight_schedule(t, args) for t in (0, 40_000, 80_000, 200_000)]
    assert linear == [1.0, 0.5, 0.0, 0.0]
    constant = dataclasses.replace(args, kl_schedule="constant")
    assert [anchor.kl_weight_schedule(t, constant) for t in (0, 40_000, 80_000, 200_000)] == [1.0] * 4
    assert anchor.kl_weight_schedule(10, dataclasses.replace(args, beta0=0.0)) == 0.0  # the no-KL ablation
    adaptive = dataclasses.replace(args, kl_schedule="adaptive", kl_budget0=0.5, kl_dual_lr=0.1)
    beta = torch.tensor(1.0)
    above = anchor.adaptive_kl_weight(beta, torch.tensor(2.0), 0, adaptive)
    below = anchor.adaptive_kl_weight(beta, torch.tensor(0.1), 0, adaptive)
    assert float(above) > 1.0 > float(below)
    # the budget loosens: the same KL raises beta less at T_KL/2 (budget 0.75) than at 0 (budget 0.5)
    assert float(anchor.adaptive_kl_weight(beta, torch.tensor(2.0), 40_000, adaptive)) < float(above)
    assert float(anchor.adaptive_kl_weight(beta, torch.tensor(2.0), 80_000, adaptive)) == 0.0
    assert float(anchor.adaptive_kl_weight(torch.tensor(0.0), torch.tensor(0.0), 0, adaptive)) == 0.0  # never negative


def test_presets_follow_table_c1():
    for env, (alpha_on, t_kl, beta0) in {"antmaze-large-diverse": (0.0, 80_000, 0.4), "antmaze-large-play": (0.0, 80_000, 0.2),
                                         "door-binary": (0.0, 40_000, 0.2), "pen-binary": (0.0, 80_000, 1.0),
                                         "kitchen-partial": (1.0, 160_000, 1.0), "kitchen-mixed": (1.0, 160_000, 1.0),
                                         "kitchen-complete": (0.0, 160_000, 0.0), "relocate-binary": (0.0, 80_000, 0.0),
                                         "antmaze-ultra-diverse": (0.0, 400_000, 1.0)}.items():
        args = anchor.resolve_args(["--env", env])
        assert (args.alpha_on, args.t_kl, args.beta0) == (alpha_on, t_kl, beta0), env
    assert anchor.resolve_args(["--env", "door-binary"]).utd == 16


def test_alpha_on_zero_critic_loss_is_td_only(monkeypatch):
    """With alpha_on = 0 the online critic loss is exactly the plain TD loss; the CQL term never runs."""
    args = dataclasses.replace(anchor.preset("pointmaze-umaze"), num_critics=2, critic_hidden=(8,), actor_hidden=(8,))
    agent = anchor.make_agent(args, 3, 2, torch.device("cpu"))
    monkeypatch.setattr(anchor, "cql_gap", lambda *a, **k: pytest.fail("the CQL term ran with alpha_on = 0"))
    seen = {}
    real_td = anchor.td_loss

    def spy(*a, **k):
        seen["td"] = real_td(*a, **k)
        return seen["td"]

    monkeypatch.setattr(anchor, "td_loss", spy)
    losses = anchor.update_step(agent, toy_batch(), 0.0, args)
    assert torch.equal(losses["losses/critic_td"], seen["td"].detach())
    assert float(losses["losses/cql_penalty"]) == 0.0 and float(losses["losses/cql_gap"]) == 0.0


def test_anchor_loads_a_cql_checkpoint_and_large_beta_keeps_the_actor_closer(pointmaze_data, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    source = cql.main(tiny_args(cql, tmp_path, "cql", offline_steps=200))
    kls = {}
    for beta0 in (0.0, 50.0):
        run = anchor.main(tiny_args(anchor, tmp_path, f"beta{beta0}", load_offline=str(source / "offline.pt"), beta0=beta0,
                               t_kl=10_000, online_steps=400, warmup_steps=50, log_every=25, actor_lr=3e-3))
        source_step0 = next(r for r in read_evals(source) if r[0] == "online")
        assert read_evals(run)[0] == source_step0  # online step 0 is the shared offline policy
        events = EventAccumulator(str(run)).Reload()
        kls[beta0] = np.mean([e.value for e in events.Scalars("anchor/kl")][-6:])
        betas = [e.value for e in events.Scalars("anchor/beta")]
        assert betas[0] == pytest.approx(beta0 * (1 - 75 / 10_000), rel=1e-3)
    assert kls[50.0] < 0.5 * kls[0.0], kls


def test_anchor_smoke_pointmaze_and_adroit(pointmaze_data, tmp_path):
    run = anchor.main(tiny_args(anchor, tmp_path, "pm", kl_schedule="adaptive", t_kl=100))
    assert len(read_evals(run)) == 4 and (run / "offline.pt").exists()
    write_minari_for("door-binary")
    assert len(read_evals(anchor.main(tiny_args(anchor, tmp_path, "door", env="door-binary", batch_size=4)))) == 4


# ---- Cal-QL ----
class FakeCritic:
    """Q = 0 on uniform actions and -100 on policy actions (uniform actions are the first n of each state)."""

    num_critics = 2

    def forward_actions(self, obs, actions, members=None):  # obs [B, o], actions [B, 3n, A] -> [M, B, 3n]
        q = torch.full((self.num_critics if members is None else len(members), *actions.shape[:2]), -100.0)
        q[..., : self.n] = 0.0
        return q


class FakeActor:
    """Policy samples of zeros, with log-probs 0."""

    def sample(self, obs, num_samples):
        return torch.zeros(len(obs), num_samples, 3), torch.zeros(len(obs), num_samples)


def test_calql_bound_touches_only_policy_actions():
    n, batch_size, act_dim = 2, 4, 3
    args = dataclasses.replace(calql.preset("pointmaze-umaze"), num_critics=2, cql_n_actions=n, cql_importance_sample=False)
    critic = FakeCritic()
    critic.n = n
    agent = type("A", (), {"critic": critic, "actor": FakeActor()})()
    batch = {"obs": torch.zeros(batch_size, 5), "next_obs": torch.zeros(batch_size, 5),
             "actions": torch.zeros(batch_size, act_dim), "mc_returns": torch.full((batch_size,), 50.0)}
    q_data = torch.zeros(2, batch_size)
    gap, logs = calql.cql_gap(agent, batch, q_data, args)
    # logits: uniform 0 (x n, untouched), data 0, current and next max(-100, 50) = 50 (x 2n), less log(3n + 1) (WSRL's)
    expected = torch.logsumexp(torch.tensor([0.0] * (n + 1) + [50.0] * (2 * n)), 0) - math.log(3 * n + 1)
    assert torch.allclose(gap, expected.expand(2), atol=1e-5)
    assert float(logs["losses/calql_bound_rate"]) == pytest.approx(2 / 3)  # of all 3n samples, as WSRL's
    batch["mc_returns"] = torch.full((batch_size,), -500.0)  # below every Q: CQL unchanged
    gap, logs = calql.cql_gap(agent, batch, q_data, args)
    expected = torch.logsumexp(torch.tensor([0.0] * (n + 1) + [-100.0] * (2 * n)), 0) - math.log(3 * n + 1)
    assert torch.allclose(gap, expected.expand(2))
    assert float(logs["losses/calql_bound_rate"]) == 0.0


def test_calql_online_buffer_holds_only_completed_episodes(pointmaze_data, tmp_path):
    args = tiny_args(calql, tmp_path, online_steps=700, warmup_steps=100)
    run = calql.main(args)
    buffer = torch.load(run / "checkpoint.pt", weights_only=False)["online_buffer"]
    size = buffer["size"]
    assert 0 < size < 700  # the episode running at the end never entered the buffer
    ends = (buffer["terminals"] > 0).numpy()
    ends[:-1] |= (buffer["next_obs"][:-1] != buffer["obs"][1:]).any(-1).numpy()
    ends[-1] = True
    assert (buffer["terminals"][-1] > 0) or size % 300 == 0  # the last stored transition ends an episode
    expected = data.mc_returns(buffer["rewards"].numpy(), ends, args.gamma, -5.0)
    np.testing.assert_allclose(buffer["mc_returns"].numpy(), expected, rtol=1e-5)


def test_calql_offline_checkpoint_restores_the_whole_agent(pointmaze_data, tmp_path):
    run = calql.main(tiny_args(calql, tmp_path, online_steps=60, warmup_steps=60))
    checkpoint = torch.load(run / "offline.pt", weights_only=False)
    args = tiny_args(calql, tmp_path)
    agent = calql.make_agent(args, 6, 2, torch.device("cpu"))
    calql.load_agent_state(agent, checkpoint["agent"])
    saved = checkpoint["agent"]
    assert len(saved["critic"]) and saved["critic"]["weights.0"].shape[0] == args.num_critics
    for part in ("actor", "critic", "target_critic"):
        for k, v in getattr(agent, part).state_dict().items():
            assert torch.equal(v, saved[part][k]), (part, k)
    assert not torch.equal(saved["critic"]["weights.0"], saved["target_critic"]["weights.0"])  # targets are their own
    assert float(agent.temperature_param) == float(saved["temperature_param"]) != math.log(math.e - 1)  # trained
    for name in ("actor_optimizer", "critic_optimizer", "temperature_optimizer"):
        state = getattr(agent, name).state_dict()["state"]
        assert state and all(torch.equal(state[k]["exp_avg"], saved[name]["state"][k]["exp_avg"]) for k in state)


def test_calql_smoke_pointmaze_and_adroit(pointmaze_data, tmp_path):
    run = calql.main(tiny_args(calql, tmp_path, "pm"))
    assert len(read_evals(run)) == 4
    write_minari_for("door-binary")
    assert len(read_evals(calql.main(tiny_args(calql, tmp_path, "door", env="door-binary", batch_size=4)))) == 4
