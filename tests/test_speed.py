"""Throughput features that must keep the numbers: parallel evaluation, the sync-free finiteness check."""

import dataclasses
import importlib

import numpy as np
import pytest
import torch

import cql
import data
from conftest import ALGO_FILES, tiny_args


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
    guard_update = module.FiniteGuard.update
    calls = {"n": 0}

    def poisoned(self, losses, phase, step):  # the 45th update's first loss turns NaN
        calls["n"] += 1
        if calls["n"] == 45:
            calls["at"] = (phase, step)
            losses = dict(losses)
            first = next(iter(losses))
            losses[first] = losses[first] * float("nan")
        return guard_update(self, losses, phase, step)

    monkeypatch.setattr(module.FiniteGuard, "update", poisoned)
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
