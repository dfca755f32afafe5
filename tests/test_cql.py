"""algos/cql.py: smoke runs, the CQL term, the TD target, warm-up, resume, determinism, bad input."""

import csv
import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import cql
import data
import conftest
from conftest import HANG_S, ROOT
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
                               cql_n_actions=3, max_target_backup=False)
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
    assert not (tmp_path / "bad").exists()  # a refused start leaves no run directory
    write_minari_for("door-binary")
    with pytest.raises(SystemExit) as err:
        cql.main(tiny_args(tmp_path, "other", env="door-binary", load_offline=str(source / "offline.pt")))
    assert "env: checkpoint 'pointmaze-umaze', this run 'door-binary'" in str(err.value)
    assert "obs_dim" in str(err.value)


def test_non_finite_loss_stops_at_the_next_check(pointmaze_data, tmp_path, monkeypatch):
    real_update, calls = cql.update_step, {"n": 0}

    def poisoned(agent, batch, alpha, args):
        calls["n"] += 1
        losses = real_update(agent, batch, alpha, args)
        if calls["n"] == 45:
            losses["losses/critic_td"] = torch.tensor(float("nan"))
        return losses

    monkeypatch.setattr(cql, "update_step", poisoned)
    args = tiny_args(tmp_path)  # log every 20 steps, checkpoint every 30
    with pytest.raises(cql.NonFiniteLoss) as err:
        cql.main(args)
    msg = str(err.value)
    # the flags are read every --log-every steps and before each save: the NaN of update 45 (offline step 44)
    # shows at the log of step 60, before that step's checkpoint, whose last good one is step 30's
    assert "losses/critic_td" in msg and "between offline step 40 and offline step 60" in msg, msg
    assert str(Path(args.run_dir) / "checkpoint.pt") in msg
    assert calls["n"] == 60
    assert torch.load(Path(args.run_dir) / "checkpoint.pt", weights_only=False)["state"]["step"] == 30


def test_args_presets_and_flags():
    kitchen = cql.resolve_args(["--env", "kitchen-mixed"])
    assert (kitchen.num_critics, kitchen.critic_hidden, kitchen.actor_hidden, kitchen.batch_size) == (10, (512,) * 3, (512,) * 3, 512)
    assert (kitchen.offline_steps, kitchen.alpha_off, kitchen.alpha_on, kitchen.cql_importance_sample) == (250_000, 5.0, 5.0, False)
    antmaze = cql.resolve_args(["--env=antmaze-large-diverse", "--alpha-off", "2"])
    assert antmaze.cql_lagrange and antmaze.max_target_backup and antmaze.critic_hidden == (256,) * 4
    assert antmaze.alpha_off == 2.0
    assert cql.resolve_args(["--env", "door-binary"]).utd == 1  # WSRL's CQL launcher; Table C.1's 16 is ANCHOR's
    with pytest.raises(SystemExit, match="valid tasks"):
        cql.resolve_args(["--env", "nope"])


def test_help_shows_the_values_in_force():
    out = subprocess.run([sys.executable, str(ROOT / "algos" / "cql.py"), "--env", "kitchen-mixed", "--help"],
                         capture_output=True, text=True, timeout=HANG_S)
    assert out.returncode == 0
    assert "250000" in out.stdout and "512 512 512" in out.stdout


@pytest.mark.parametrize("num_critics,hidden", [(2, (16, 16)), (2, (16, 16, 16)), (3, (16, 16)), (10, (16, 16, 16))])
def test_compiled_update_gives_the_eager_losses(num_critics, hidden):
    """--compile with 2 critics crashed in inductor (a randperm indexing pattern); it must compile at every
    ensemble size and depth, compute the eager losses on a fixed batch and apply the same update."""
    import torch._inductor.config

    args = dataclasses.replace(cql.preset("pointmaze-umaze"), num_critics=num_critics, critic_hidden=hidden,
                               actor_hidden=hidden, cql_n_actions=3)
    losses, params = {}, {}
    for mode in ("eager", "compiled"):
        torch.manual_seed(0)
        agent = cql.make_agent(args, 3, 2, torch.device("cpu"))
        update = cql.compiled(cql.update_step, dataclasses.replace(args, compile=mode == "compiled"))  # as --compile
        with torch._inductor.config.patch(fallback_random=True):  # eager's random numbers when compiled
            losses[mode] = update(agent, toy_batch(), 1.0, args)
        params[mode] = [p.detach().clone() for m in (agent.actor, agent.critic, agent.target_critic) for p in m.parameters()]
    torch._dynamo.reset()
    for name, eager in losses["eager"].items():  # fused kernels round differently: ~1e-4 relative seen
        assert torch.allclose(eager, losses["compiled"][name], rtol=1e-3, atol=1e-4), (name, eager, losses["compiled"][name])
    torch.manual_seed(0)
    initial = [p.detach() for m in cql.make_agent(args, 3, 2, torch.device("cpu")).modules().values()
               if isinstance(m, torch.nn.Module) for p in m.parameters()]
    # Adam's first step moves each weight by about lr * sign(gradient); where a gradient is ~0 its rounding
    # can flip that sign, so the two updates agree within 2 lr per weight, and most weights agree exactly.
    bound = 2 * max(args.actor_lr, args.critic_lr) + 1e-6
    for eager, compiled, start in zip(params["eager"], params["compiled"], initial):
        assert (eager - compiled).abs().max() <= bound
        assert not torch.equal(compiled, start) or torch.equal(eager, start)  # compiled applied the update
    agree = torch.cat([(e - c).abs().flatten() < 1e-6 for e, c in zip(params["eager"], params["compiled"])]).float()
    assert agree.mean() > 0.9, agree.mean()


def test_random_members():
    """2 of 10 drawn with replacement, as WSRL's jax.random.randint: the same member twice in about 1 draw of 10."""
    torch.manual_seed(0)
    draws = [cql.random_members(10, 2, torch.device("cpu")) for _ in range(2000)]
    assert all(d.shape == (2,) and 0 <= int(d.min()) and int(d.max()) < 10 for d in draws)
    assert 0.07 < sum(int(d[0]) == int(d[1]) for d in draws) / 2000 < 0.13
    torch.manual_seed(0)
    cql.random_members(10, 2, torch.device("cpu"))
    assert cql.random_members(2, 2, torch.device("cpu")) is None  # all members: no index for inductor to trip on
    after = torch.rand(1)
    torch.manual_seed(0)
    torch.randint(10, (2,))
    assert torch.equal(after, torch.rand(1))  # and nothing drawn for them


def tiny_run(args: cql.Args) -> cql.Run:
    """A fresh Run of args on PointMaze, as main makes it."""
    env, eval_env = data.make_envs(args, "minari", 1)
    obs_dim, act_dim, cpu = env.observation_dim, env.action_dim, torch.device("cpu")
    agent, online_buffer = cql.make_agent(args, obs_dim, act_dim, cpu), cql.ReplayBuffer(args.online_steps, obs_dim,
                                                                                          act_dim, cpu)
    return cql.Run(args, Path(args.run_dir), agent, online_buffer, None, cpu, env, eval_env)


def test_the_eta_waits_for_an_update_then_counts_the_steps_left_at_the_last_rate(tmp_path, monkeypatch, capsys):
    """Offline, 1,000 updates in 6 s: 9,000 left, 54 s. Online at --log-every 1,000: 1,000 warm-up steps at 1 ms
    give no ETA (a warm-up step is cheaper than the steps to come, which update); then 1,000 steps of 3 ms with an
    update each: the 13,000 steps left take 39 s (the warm-up's rate would have said 13 s)."""
    clock = [100.0]
    monkeypatch.setattr(cql.time, "time", lambda: clock[0])
    run = tiny_run(tiny_args(tmp_path, offline_steps=10_000, online_steps=15_000, log_every=1000))
    capsys.readouterr()
    loss = {"loss": torch.zeros(())}
    clock[0] += 6.0
    run.updated(loss, "offline", 1000, 1000)
    run.log("offline", 1000)
    assert "[offline 1000/10000] 166.7 updates/s  0.0 env steps/s  ETA 0.9 min" in capsys.readouterr().out
    run.end_offline()
    clock[0] += 1.0
    run.log("online", 1000)
    assert "[online 1000/15000] 0.0 updates/s  1000.0 env steps/s  ETA ? (no update timed yet)" in capsys.readouterr().out
    clock[0] += 3.0
    run.updated(loss, "online", 2000, 1000)
    run.log("online", 2000)
    assert "ETA 0.7 min" in capsys.readouterr().out  # 39 s
    run.close()


def test_a_progress_line_comes_every_30_s(tmp_path, monkeypatch, capsys):
    """A slow run (an update every 2 s, --log-every far off): lines on stdout 30 s apart, with the
    step, the rate since the last line and the ETA; TensorBoard gets its scalars at the --log-every line only."""
    clock = [100.0]
    monkeypatch.setattr(cql.time, "time", lambda: clock[0])
    run = tiny_run(tiny_args(tmp_path, offline_steps=100, log_every=60))
    logged = []
    monkeypatch.setattr(run, "scalars", lambda values, step: logged.append((step, values)))
    capsys.readouterr()
    lines = {}
    for step in range(1, 61):
        clock[0] += 2.0
        run.updated({"loss": torch.zeros(())}, "offline", step, 1)
        run.log("offline", step)
        out = capsys.readouterr().out
        if out:
            lines[step] = out
    assert list(lines) == [15, 30, 45, 60]  # at 30 s, 60 s, 90 s, then the --log-every line
    assert "[offline 15/100]" in lines[15] and "0.5 updates/s" in lines[15] and "ETA 2.8 min" in lines[15]
    assert "0.5 updates/s" in lines[60] and "ETA 1.3 min" in lines[60]
    assert [step for step, _ in logged] == [60, 60] and logged[0][1] == {"loss": torch.zeros(())}
    assert logged[1][1]["charts/updates_per_s"] == pytest.approx(0.5)
    run.close()


def test_progress_lines_between_log_lines_change_no_number(pointmaze_data, tmp_path, monkeypatch, capsys):
    from checkpoint_hash import agent_hash

    run = cql.main(tiny_args(tmp_path, "quiet"))
    quiet = capsys.readouterr().out
    monkeypatch.setattr(cql.Run, "LINE_EVERY_S", 0.0)  # a line at every step
    chatty = cql.main(tiny_args(tmp_path, "chatty"))
    assert capsys.readouterr().out.count("updates/s") > quiet.count("updates/s") + 100
    assert agent_hash(str(run / "final.pt")) == agent_hash(str(chatty / "final.pt"))
    assert read_evals(run) == read_evals(chatty)
