"""algos/cql.py: smoke runs, the CQL term, the TD target, warm-up, resume, determinism, bad input."""

import csv
import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import cql
import data
import conftest
from conftest import ROOT, TINY
from test_data import write_minari_for

def tiny_args(tmp_path, name="run", **overrides) -> cql.Args:
    return conftest.tiny_args(cql, tmp_path, name, **overrides)


def read_evals(run_dir) -> list[tuple]:
    with open(Path(run_dir) / "evals.csv") as f:
        return [(r["phase"], r["step"], r["success_rate"], r["return"]) for r in csv.DictReader(f)]


def test_smoke_pointmaze(pointmaze_data, tmp_path):
    run_dir = cql.main(tiny_args(tmp_path))
    for name in ("config.json", "evals.csv", "offline.pt", "checkpoint.pt", "final.pt"):
        assert (run_dir / name).exists(), name
    assert list(run_dir.glob("events.out.tfevents.*"))
    rows = read_evals(run_dir)
    assert [(p, s) for p, s, *_ in rows] == [("offline", "30"), ("online", "0"), ("online", "60"), ("online", "120")]
    for _, _, success, ret in rows:
        assert 0.0 <= float(success) <= 1.0 and np.isfinite(float(ret))


def test_smoke_tiny_adroit(minari_cache, tmp_path):
    write_minari_for("door-binary")
    args = tiny_args(tmp_path, env="door-binary", batch_size=4, utd=2)
    run_dir = cql.main(args)
    assert len(read_evals(run_dir)) == 4


def toy_batch(obs_dim=3, act_dim=2, batch=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(batch, obs_dim, generator=g), "actions": torch.rand(batch, act_dim, generator=g) * 0.2,
            "rewards": torch.zeros(batch), "next_obs": torch.randn(batch, obs_dim, generator=g),
            "terminals": torch.ones(batch)}


def q_gap_data_minus_uniform(agent, batch) -> float:
    with torch.no_grad():
        q_data = agent.critic(batch["obs"], batch["actions"]).mean()
        uniform = torch.rand_like(batch["actions"]) * 2 - 1
        return float(q_data - agent.critic(batch["obs"], uniform).mean())


@pytest.mark.parametrize("importance_sample", [True, False])
def test_cql_term_lowers_q_of_uniform_actions(importance_sample):
    gaps = {}
    for alpha in (0.0, 5.0):
        torch.manual_seed(0)
        args = dataclasses.replace(cql.preset("pointmaze-umaze"), num_critics=2, critic_hidden=(32, 32),
                                   actor_hidden=(32, 32), cql_importance_sample=importance_sample, cql_n_actions=4)
        agent = cql.make_agent(args, 3, 2, torch.device("cpu"))
        batch = toy_batch()
        for _ in range(150):
            cql.update_step(agent, batch, alpha, args)
        gaps[alpha] = q_gap_data_minus_uniform(agent, batch)
    assert gaps[5.0] > 0.5 and gaps[5.0] > gaps[0.0] + 0.5, gaps


def test_td_target_and_cql_term_use_exactly_two_members(monkeypatch):
    args = dataclasses.replace(cql.preset("kitchen-mixed"), critic_hidden=(8,), actor_hidden=(8,), batch_size=16,
                               cql_n_actions=3)
    agent = cql.make_agent(args, 3, 2, torch.device("cpu"))
    calls = {"target": [], "critic": []}

    def recorder(module, key):
        original = module.forward

        def forward(obs, action, members=None, detach_params=False):
            out = original(obs, action, members, detach_params)
            calls[key].append((None if members is None else len(members), obs.shape[0], out.shape[0]))
            return out

        return forward

    monkeypatch.setattr(agent.target_critic, "forward", recorder(agent.target_critic, "target"))
    monkeypatch.setattr(agent.critic, "forward", recorder(agent.critic, "critic"))
    cql.update_step(agent, toy_batch(batch=16), 1.0, args)
    assert calls["target"] == [(2, 16, 2)]  # one target evaluation, of 2 members, on the batch
    # Q(s, a_data) on all 10, the CQL term on 2 members x 3 kinds x 3 actions, the actor's min over all 10
    assert calls["critic"] == [(None, 16, 10), (2, 16 * 9, 2), (None, 16, 10)]
    calls["target"].clear()
    cql.update_step(agent, toy_batch(batch=16), 1.0, dataclasses.replace(args, max_target_backup=True))
    assert calls["target"] == [(2, 16 * 3, 2)]  # max-target backup: 3 next actions, still 2 members


def test_warmup_performs_no_update(pointmaze_data, tmp_path):
    run_dir = cql.main(tiny_args(tmp_path, online_steps=100, warmup_steps=100))
    offline = torch.load(run_dir / "offline.pt", weights_only=False)["agent"]
    final = torch.load(run_dir / "final.pt", weights_only=False)["agent"]
    for part in ("actor", "critic", "target_critic"):
        for k, v in offline[part].items():
            assert torch.equal(v, final[part][k]), (part, k)


def test_same_seed_same_results(pointmaze_data, tmp_path):
    a = cql.main(tiny_args(tmp_path, "a"))
    b = cql.main(tiny_args(tmp_path, "b"))
    assert read_evals(a) == read_evals(b)
    fa, fb = (torch.load(d / "final.pt", weights_only=False)["agent"]["actor"] for d in (a, b))
    assert all(torch.equal(fa[k], fb[k]) for k in fa)
    c = cql.main(tiny_args(tmp_path, "c", seed=1))
    fc = torch.load(c / "final.pt", weights_only=False)["agent"]["actor"]
    assert not all(torch.equal(fa[k], fc[k]) for k in fa)


def test_load_offline_skips_pretraining_and_checks_architecture(pointmaze_data, tmp_path):
    source = cql.main(tiny_args(tmp_path, "source"))
    run = cql.main(tiny_args(tmp_path, "finetune", load_offline=str(source / "offline.pt")))
    phases = [p for p, *_ in read_evals(run)]
    assert "offline" not in phases and phases[0] == "online"
    # same online step 0 evaluation: the offline policy itself
    assert read_evals(run)[0] == read_evals(source)[1]
    with pytest.raises(SystemExit) as err:
        cql.main(tiny_args(tmp_path, "bad", critic_hidden=(32, 32), load_offline=str(source / "offline.pt")))
    assert "critic_hidden" in str(err.value) and "[16, 16]" in str(err.value) and "[32, 32]" in str(err.value)
    write_minari_for("door-binary")
    with pytest.raises(SystemExit) as err:
        cql.main(tiny_args(tmp_path, "other", env="door-binary", load_offline=str(source / "offline.pt")))
    assert "env: checkpoint 'pointmaze-umaze', this run 'door-binary'" in str(err.value)
    assert "obs_dim" in str(err.value)


def test_non_finite_loss_stops_at_once(pointmaze_data, tmp_path, monkeypatch):
    real_update, calls = cql.update_step, {"n": 0}

    def poisoned(agent, batch, alpha, args):
        calls["n"] += 1
        losses = real_update(agent, batch, alpha, args)
        if calls["n"] == 45:
            losses["losses/critic_td"] = torch.tensor(float("nan"))
        return losses

    monkeypatch.setattr(cql, "update_step", poisoned)
    args = tiny_args(tmp_path)
    with pytest.raises(cql.NonFiniteLoss) as err:
        cql.main(args)
    msg = str(err.value)
    assert "losses/critic_td" in msg and "offline step 44" in msg
    assert str(Path(args.run_dir) / "checkpoint.pt") in msg
    assert calls["n"] == 45  # it did not train on


def test_args_presets_and_flags():
    kitchen = cql.resolve_args(["--env", "kitchen-mixed"])
    assert (kitchen.num_critics, kitchen.critic_hidden, kitchen.actor_hidden, kitchen.batch_size) == (10, (512,) * 3, (512,) * 3, 512)
    assert (kitchen.offline_steps, kitchen.alpha_off, kitchen.alpha_on, kitchen.cql_importance_sample) == (250_000, 5.0, 5.0, False)
    antmaze = cql.resolve_args(["--env=antmaze-large-diverse", "--alpha-off", "2"])
    assert antmaze.cql_lagrange and antmaze.max_target_backup and antmaze.critic_hidden == (256,) * 4
    assert antmaze.alpha_off == 2.0
    assert cql.resolve_args(["--env", "door-binary"]).utd == 16
    with pytest.raises(SystemExit, match="valid tasks"):
        cql.resolve_args(["--env", "nope"])


def test_help_shows_the_values_in_force():
    out = subprocess.run([sys.executable, str(ROOT / "algos" / "cql.py"), "--env", "kitchen-mixed", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0
    assert "250000" in out.stdout and "512 512 512" in out.stdout


def _cli(run_dir, *extra):
    """Online checkpoints wait for an episode end: with the 300-step horizon, 700 steps hold two."""
    flags = []
    for k, v in {**TINY, "offline_steps": 300, "online_steps": 700, "checkpoint_every": 40, "eval_every": 100,
                 "offline_eval_every": 100}.items():
        flags += [f"--{k.replace('_', '-')}", *(map(str, v) if isinstance(v, tuple) else [str(v)])]
    return [sys.executable, str(ROOT / "algos" / "cql.py"), "--env", "pointmaze-umaze", "--device", "cpu",
            "--run-dir", str(run_dir), *flags, *extra]


@pytest.mark.parametrize("kill_phase", ["offline", "online"])
def test_resume_after_kill_gives_the_same_evals(pointmaze_data, tmp_path, kill_phase):
    env = {**os.environ, "MINARI_DATASETS_PATH": str(pointmaze_data)}
    full = tmp_path / "full"
    subprocess.run(_cli(full), env=env, check=True, capture_output=True, timeout=300)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_cli(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoint = killed / "checkpoint.pt"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if checkpoint.exists():
            state = torch.load(checkpoint, weights_only=False)["state"]
            if state["phase"] == kill_phase and state["step"] > 0:
                break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert 0 < state["step"] < (300 if kill_phase == "offline" else 700)
    subprocess.run([sys.executable, str(ROOT / "algos" / "cql.py"), "--resume", str(killed)], env=env, check=True,
                   capture_output=True, timeout=300)
    assert read_evals(killed) == read_evals(full)
