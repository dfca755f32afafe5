"""Throughput features: parallel evaluation, the sync-free finiteness check, torch.compile, the acting order and glibc's
malloc kept from handing freed memory back."""

import copy
import ctypes
import dataclasses
import importlib

import numpy as np
import pytest
import torch

import cql
import data
from conftest import ALGO_FILES, HANG_S, tiny_args
from test_cql import toy_batch


class ToGoal:
    """A PointMaze controller toward the goal (obs: x, y, vx, vy, goal x, goal y) that records every observation
    it is shown: the same episodes played in any order show it the same multiset of observations."""

    def __init__(self):
        self.seen = []

    def __call__(self, obs):
        self.seen.append(tuple(np.round(obs, 12)))
        return np.clip(3.0 * (obs[4:6] - obs[:2]) - 0.5 * obs[2:4], -1, 1).astype(np.float32)


def test_parallel_evaluation_gives_the_sequential_episodes():
    seeds = [1000 + k for k in range(7)]
    one, three = ToGoal(), ToGoal()
    sequential = data.make_eval_env("pointmaze-medium", "minari", 1).run_episodes(one, seeds)
    env = data.make_eval_env("pointmaze-medium", "minari", 3)
    try:
        assert isinstance(env, data.VectorEvalEnv)
        parallel = env.run_episodes(three, seeds)
        again = env.run_episodes(ToGoal(), seeds[:2])  # a second evaluation on the same workers
    finally:
        env.close()
    assert parallel == sequential and again == sequential[:2]
    assert sorted(one.seen) == sorted(three.seen) and len(set(one.seen)) > 100  # step for step the same episodes


def test_auto_eval_envs_uses_the_cores_left_free(monkeypatch):
    monkeypatch.setattr(data.os, "cpu_count", lambda: 16)
    assert data.default_eval_envs(episodes=20, threads=4) == 12
    assert data.default_eval_envs(episodes=5, threads=4) == 5
    monkeypatch.setattr(data.os, "cpu_count", lambda: 2)
    assert data.default_eval_envs(episodes=20, threads=2) == 1  # nothing free: sequential, in the run's process


@pytest.mark.parametrize("algo", ["cql", "sac"])
def test_a_run_with_eval_workers_has_the_evaluations_of_a_sequential_one(pointmaze_data, tmp_path, algo):
    module = importlib.import_module(algo)
    runs = [module.main(tiny_args(module, tmp_path, f"n{n}", eval_envs=n, eval_episodes=3)) for n in (1, 2)]
    one, two = ((r / "evals.csv").read_text().splitlines() for r in runs)
    strip = lambda rows: [",".join(row.split(",")[:4]) for row in rows]  # noqa: E731  (wall_time differs)
    assert strip(one) == strip(two) and len(one) > 3
    a, b = (torch.load(r / "final.pt", weights_only=False)["agent"]["actor"] for r in runs)
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_a_non_finite_loss_stops_the_run_before_anything_trained_after_it_is_saved(pointmaze_data, tmp_path,
                                                                                monkeypatch, algo):
    module = importlib.import_module(algo)
    updated = module.Run.updated
    calls = {"n": 0}

    def poisoned(self, losses, phase, step, count):  # the 45th update's first loss turns NaN
        calls["n"] += 1
        if calls["n"] == 45:
            calls["at"] = (phase, step)
            losses = dict(losses)
            first = next(iter(losses))
            losses[first] = losses[first] * float("nan")
        return updated(self, losses, phase, step, count)

    monkeypatch.setattr(module.Run, "updated", poisoned)
    extra = {"wsrl": dict(online_batch_size=64), "porl": dict(presample_steps=50)}.get(algo, {})
    with pytest.raises(module.NonFiniteLoss) as err:
        module.main(tiny_args(module, tmp_path, "nan", checkpoint_every=40, log_every=20, **extra))
    phase, step = calls["at"]
    message = str(err.value)
    assert "non-finite" in message and f"{phase} step" in message and "--resume" in message, message
    run = tmp_path / "nan"
    order = {"offline": 0, "online": 1}
    if (run / "checkpoint.pt").exists():  # what was saved was trained before the bad update
        saved = torch.load(run / "checkpoint.pt", weights_only=False)["state"]
        assert (order[saved["phase"]], saved["step"]) <= (order[phase], step), (saved["phase"], saved["step"], phase, step)
    assert not (run / "final.pt").exists()
    assert phase == "online" or not (run / "offline.pt").exists()


def test_compile_mode_reaches_torch_compile_and_capturable_adam_only_for_cuda_graphs(pointmaze_data, tmp_path,
                                                                                      monkeypatch):
    modes = []
    monkeypatch.setattr(torch, "compile", lambda fn, mode=None: modes.append(mode) or fn)
    cql.main(tiny_args(cql, tmp_path, "c", compile=True, compile_mode="reduce-overhead", online_steps=40))
    assert modes == ["reduce-overhead"]
    args = dataclasses.replace(tiny_args(cql, tmp_path, "d"), compile=True, compile_mode="reduce-overhead")
    agent = cql.make_agent(args, 6, 2, torch.device("cpu"))
    assert not agent.critic_optimizer.defaults["capturable"]  # on the CPU no graph is captured


@pytest.mark.parametrize("layernorm", [True, False])
def test_forward_actions_is_the_critic_on_every_state_action_pair(layernorm):
    """forward_actions (the CQL term, the max-target backup, the critic-shift softmax) scores each state with each of
    its actions: the critic on every pair, in values and in every parameter's gradient, all members and a subset."""
    torch.manual_seed(0)
    critic = cql.CriticEnsemble(6 + 2, (16, 16), 3, layernorm)
    obs, actions = torch.randn(5, 6), torch.rand(5, 4, 2) * 2 - 1
    for members in (None, torch.tensor([2, 0])):
        per_pair = torch.stack([critic(obs, actions[:, j], members) for j in range(4)], -1)  # [M, 5, 4]
        expected = torch.autograd.grad(per_pair.square().sum(), list(critic.parameters()))
        q = critic.forward_actions(obs, actions, members)
        assert q.shape == per_pair.shape and torch.allclose(q, per_pair, atol=1e-6)
        grads = torch.autograd.grad(q.square().sum(), list(critic.parameters()))
        assert all(torch.allclose(g, e, rtol=1e-5, atol=1e-5) for g, e in zip(grads, expected))


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_act_before_update_picks_each_action_before_the_previous_update(pointmaze_data, tmp_path, monkeypatch, algo):
    """Without the flag a step acts after the previous step's update (act, env, update); with it the next action
    is picked between the env step and its update (env, act, update), one action per env step either way."""
    module = importlib.import_module(algo)
    events = []
    monkeypatch.setattr(module, "evaluate", lambda *a, **k: (0.0, 0.0))  # only the training env's steps
    real_step, real_update = data.TaskEnv.step, module.Run.updated
    monkeypatch.setattr(data.TaskEnv, "step", lambda self, action: events.append("env") or real_step(self, action))
    monkeypatch.setattr(module.Run, "updated",
                        lambda self, *a: (events.append("update") if events else None) or real_update(self, *a))
    for name in ("Actor", "GaussianActor"):  # iql.py acts with its Gaussian actor
        if hasattr(module, name):
            real_act = getattr(module, name).act

            def act(self, obs, deterministic, real_act=real_act):
                events.append("act")
                return real_act(self, obs, deterministic)

            monkeypatch.setattr(getattr(module, name), "act", act)
    # calql.py's buffer takes whole episodes (300 steps here) and updates only once it holds one
    # (wsrl.py updates once the buffer holds an online batch: 32 here, so that the updates start after the warm-up)
    extra = {"wsrl": dict(online_batch_size=32), "porl": dict(presample_steps=50),
             "calql": dict(online_steps=400)}.get(algo, {})
    orders = {}
    for flag in (False, True):
        events.clear()
        args = tiny_args(module, tmp_path, f"flag{flag}", act_before_update=flag, **extra)
        module.main(args)
        collapsed = [e for k, e in enumerate(events) if e != "update" or events[k - 1] != "update"]
        orders[flag] = " ".join(collapsed)
    assert orders[False].count("env") == orders[True].count("env") == args.online_steps
    behaviour_acts = args.online_steps - (args.warmup_steps if algo == "sac" else 0)  # sac.py's warm-up: uniform
    assert orders[False].count("act") == orders[True].count("act") == behaviour_acts
    updating = {flag: order[order.index("update"):] for flag, order in orders.items()}  # after the warm-up
    assert "env act" not in updating[False] and updating[False].count("act env update") > 60
    assert "act env" not in updating[True].replace("update act env", "") and updating[True].count("env act update") > 60


def test_the_prepared_gpu_check_runs_every_part_at_toy_sizes(tmp_path):
    """tests/gpu_check.sh is run on a GPU machine only when a session is lent one: --smoke keeps it working."""
    import os
    import subprocess
    import sys

    from conftest import ROOT

    out = tmp_path / "out"
    env = {**os.environ, "PYTHON": sys.executable}
    done = subprocess.run(["bash", str(ROOT / "tests" / "gpu_check.sh"), str(out), "--smoke"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=HANG_S)  # the default: the paper part alone
    log = (out / "gpu_check.txt").read_text()
    assert done.returncode == 0 and "(exit" not in log, log[-3000:]
    assert log.count("## ") == 1 and "projected online phase of cql.py" in log and "pointmaze-medium" in log
    parts = ["acting", "pointmaze-run", "cql-updates", "anchor-updates", "graph-run"]
    done = subprocess.run(["bash", str(ROOT / "tests" / "gpu_check.sh"), str(out), "--smoke", *parts], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=HANG_S)
    log = (out / "gpu_check.txt").read_text().split("parts: acting", 1)[1]
    assert done.returncode == 0 and "(exit" not in log, log[-3000:]
    titles = [line for line in log.splitlines() if line.startswith("## ")]
    assert len(titles) == 6, titles  # five parts, the first PointMaze one in two steps (dataset, run)
    assert log.count("ms per step") == 4 and log.count("plain bmm") == 2  # two orders, two alone; two update rows
    assert (out / "anchor_pointmaze_evals.csv").read_text().startswith("phase,step")
    bad = subprocess.run(["bash", str(ROOT / "tests" / "gpu_check.sh"), str(tmp_path / "bad"), "--smoke", "nope"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=HANG_S)
    assert bad.returncode == 2 and "unknown part 'nope'" in bad.stdout


FAULTS_PER_UPDATE = """
import dataclasses, resource
import torch
import benchmark_update, cql
args = dataclasses.replace(cql.preset("pen-binary"), num_critics=10, critic_hidden=(128, 128), actor_hidden=(256, 256),
                           batch_size=256, cql_n_actions=4, threads=1, device="cpu")  # the 10-critic pen bed
cql.torch_device(args)  # as a run sets up: its threads, and glibc's malloc through keep_freed_memory
learn = benchmark_update.online_update(cql, args, 45, 24, torch.device("cpu"), "eager")[1]
faults = []
for _ in range(15):  # the first updates grow the heap to what an update needs
    start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    learn()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start)
print(sorted(faults[5:])[5])  # the median of the last 10
"""


@pytest.mark.skipif(not hasattr(ctypes.CDLL(None), "mallopt"), reason="glibc's mallopt: not this libc")
def test_an_update_faults_no_pages_in_once_glibc_keeps_what_it_frees():
    """keep_freed_memory, which every file's torch_device calls. glibc's default hands the blocks an update frees
    back to the OS, and the next update faults them in again page by page: 1,500-4,600 faults per update here
    (the median of 10 updates, in each of 5 processes). With it, an eager update faults in none."""
    import os
    import subprocess
    import sys

    from conftest import ROOT

    env = {name: value for name, value in os.environ.items() if not name.startswith("MALLOC_")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "algos"), str(ROOT / "tests")])
    done = subprocess.run([sys.executable, "-c", FAULTS_PER_UPDATE], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=HANG_S)
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout.split()[-1]) < 20, done.stdout
