"""The Chapter 3 toolkit: controls (LayerNorm, online learning rates, kept offline checkpoints), the
critic-shift penalty of Eq. 3.5 and the critic diagnostics (volatility, critic shift, SQOR / SQOG)."""

import copy
import dataclasses
import importlib
import math
import shutil
import sys
import types

import numpy as np
import pytest
import torch

import cql
from conftest import ALGO_FILES, ROOT, tiny_args
from test_cql import toy_batch

sys.path.insert(0, str(ROOT / "plots"))
import diagnostics as diag_plot  # noqa: E402


def tiny_agent(module=cql, **overrides):
    torch.manual_seed(0)
    args = dataclasses.replace(module.preset("pointmaze-umaze"), num_critics=2, critic_hidden=(16, 16),
                               actor_hidden=(16, 16), **overrides)
    return args, module.make_agent(args, 4, 2, torch.device("cpu"))


def weights(agent_state):
    return {f"{m}.{k}": v for m in ("actor", "critic") for k, v in agent_state[m].items()}


# ---- controls ----
def test_layernorm_flags_remove_the_norms_and_are_part_of_the_architecture(tmp_path):
    _, with_ln = tiny_agent()
    _, without = tiny_agent(critic_layernorm=False, actor_layernorm=False)
    assert any(isinstance(m, torch.nn.LayerNorm) for m in with_ln.actor.modules())
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in without.actor.modules())
    assert len(with_ln.critic.norm_scales) == 2 and len(without.critic.norm_scales) == 0
    # without LayerNorm each member is a plain ReLU MLP, under the output layer the members share (WSRL's)
    c = without.critic
    obs, act = torch.randn(5, 4), torch.randn(5, 2)
    x = torch.cat([obs, act], -1)
    for member in range(2):
        h = x
        for w, b in zip(c.weights, c.biases):
            h = (h @ w[member] + b[member]).relu()
        torch.testing.assert_close(c(obs, act)[member], (h @ c.head.weight.T + c.head.bias).squeeze(-1))
    args = tiny_agent(critic_layernorm=False)[0]
    arch = cql.architecture(args, 4, 2)
    assert arch["critic_layernorm"] is False and arch["actor_layernorm"] is True
    # an offline.pt with LayerNorm does not load into a run without; one without the entry is refused, naming it
    path = tmp_path / "offline.pt"
    torch.save({"agent": {"temperature_param": None}, "algo": "cql",
                "architecture": cql.architecture(tiny_agent()[0], 4, 2)}, path)
    def load(expected):  # restore_or_start refuses before it makes the run directory
        checkpoint = cql.load_offline_checkpoint(str(path), cql.STARTS_FROM)
        cql.restore_or_start(dataclasses.replace(args, load_offline=str(path)), tmp_path / "run", None, None,
                             checkpoint, expected, torch.device("cpu"))

    with pytest.raises(SystemExit, match="critic_layernorm: checkpoint True, this run False"):
        load(arch)
    old = {k: v for k, v in cql.architecture(tiny_agent()[0], 4, 2).items() if not k.endswith("layernorm")}
    torch.save({"agent": {"temperature_param": None}, "algo": "cql", "architecture": old}, path)
    with pytest.raises(SystemExit, match="critic_layernorm: checkpoint None, this run True"):
        load(cql.architecture(tiny_agent()[0], 4, 2))
    assert not (tmp_path / "run").exists()


def test_online_learning_rates_leave_the_offline_phase_alone(pointmaze_data, tmp_path):
    base = cql.main(tiny_args(cql, tmp_path, "base"))
    changed = cql.main(tiny_args(cql, tmp_path, "lr", online_actor_lr=3e-3, online_critic_lr=2e-3))
    off_base = torch.load(base / "offline.pt", weights_only=False)["agent"]
    off_changed = torch.load(changed / "offline.pt", weights_only=False)["agent"]
    assert all(torch.equal(v, weights(off_changed)[k]) for k, v in weights(off_base).items())  # offline: identical
    final = torch.load(changed / "final.pt", weights_only=False)["agent"]
    assert final["actor_optimizer"]["param_groups"][0]["lr"] == 3e-3
    assert final["critic_optimizer"]["param_groups"][0]["lr"] == 2e-3
    assert not all(torch.equal(v, weights(final)[k]) for k, v in
                   weights(torch.load(base / "final.pt", weights_only=False)["agent"]).items())
    # from a loaded offline.pt the run's learning rate wins over the one saved in the optimiser state
    loaded = cql.main(tiny_args(cql, tmp_path, "loaded", load_offline=str(base / "offline.pt"), critic_lr=7e-4))
    assert torch.load(loaded / "final.pt", weights_only=False)["agent"]["critic_optimizer"]["param_groups"][0]["lr"] == 7e-4


def test_save_offline_every_keeps_loadable_offline_checkpoints(pointmaze_data, tmp_path):
    run = cql.main(tiny_args(cql, tmp_path, "off", online_steps=0, save_offline_every=20))
    assert sorted(p.name for p in run.glob("offline*.pt")) == ["offline.pt", "offline_20.pt", "offline_40.pt"]
    early = torch.load(run / "offline_20.pt", weights_only=False)
    assert early["args"]["offline_steps"] == 60 and not torch.equal(
        early["agent"]["critic"]["weights.0"], torch.load(run / "offline.pt", weights_only=False)["agent"]["critic"]["weights.0"])
    out = cql.main(tiny_args(cql, tmp_path, "from20", load_offline=str(run / "offline_20.pt")))
    assert (out / "final.pt").exists()


# ---- the critic-shift penalty (Eq. 3.5) ----
def test_critic_shift_is_zero_at_the_first_online_step_and_pulls_after_an_update():
    args, agent = tiny_agent(critic_shift_alpha=1000.0)  # strong enough to show in two steps
    offline_critic = copy.deepcopy(agent.critic).requires_grad_(False)
    fixed = cql.fixed_shift_actions(args.critic_shift_actions, 2, seed=0, device=torch.device("cpu"))
    assert fixed.shape == (10, 2) and torch.equal(fixed, cql.fixed_shift_actions(10, 2, 0, torch.device("cpu")))
    batch = toy_batch(4, 2, 32)
    kl = cql.critic_shift_kl(agent.critic, offline_critic, batch["obs"], batch["actions"], fixed)
    assert kl.item() == 0.0
    kl.backward()
    assert all(p.grad is None or p.grad.abs().max() < 1e-6 for p in agent.critic.parameters())  # its minimum
    agent.critic.zero_grad(set_to_none=True)
    # the same two updates with and without the penalty: the first moves the critic alike (the penalty's
    # gradient vanishes at Q = Q_off), the second no longer
    _, twin = tiny_agent(critic_shift_alpha=0.0)
    for step in range(2):
        rng = torch.get_rng_state()
        losses = cql.update_step(agent, batch, 0.0, args, (offline_critic, fixed))
        torch.set_rng_state(rng)
        cql.update_step(twin, batch, 0.0, args)
        if step == 0:
            assert torch.equal(losses["losses/critic_shift"], torch.zeros(()))  # taken before this step's change
            torch.testing.assert_close(agent.critic.weights[0], twin.critic.weights[0], atol=1e-6, rtol=0)
    assert not torch.allclose(agent.critic.weights[0], twin.critic.weights[0], atol=1e-6, rtol=0)
    kl = cql.critic_shift_kl(agent.critic, offline_critic, batch["obs"], batch["actions"], fixed)
    assert kl.item() > 0
    kl.backward()
    assert sum(p.grad.abs().sum() for p in agent.critic.parameters() if p.grad is not None) > 0


def test_the_penalty_changes_a_run_and_is_logged(pointmaze_data, tmp_path):
    off = cql.main(tiny_args(cql, tmp_path, "off", online_steps=0))
    plain = cql.main(tiny_args(cql, tmp_path, "plain", load_offline=str(off / "offline.pt")))
    shifted = cql.main(tiny_args(cql, tmp_path, "shift", load_offline=str(off / "offline.pt"), critic_shift_alpha=10.0))
    a, b = (torch.load(d / "final.pt", weights_only=False)["agent"]["critic"]["weights.0"] for d in (plain, shifted))
    assert not torch.equal(a, b)


# ---- diagnostics ----
def test_volatility_is_zero_for_a_still_critic_and_matches_a_hand_computation():
    args, agent = tiny_agent(diagnostics=True)
    # the part of a Run that diagnosed uses
    run = types.SimpleNamespace(args=args, VOLATILITY_BETA=cql.Run.VOLATILITY_BETA,
                                state=dict(volatility_ema=torch.zeros(()), volatility_updates=0))
    batch = toy_batch(4, 2, 16)

    def shift_by(c):  # an update that moves every member's output by c: the ensemble-mean Q moves by exactly c
        def update(agent, batch):
            with torch.no_grad():
                agent.critic.head.bias.add_(c)
            return {"losses/critic": torch.zeros(())}
        return update

    losses = cql.diagnosed(run, shift_by(0.0), agent, batch)
    assert list(losses) == ["losses/critic", "diagnostics/q_volatility"] and float(losses["diagnostics/q_volatility"]) == 0
    for c in (0.5, -2.0):
        losses = cql.diagnosed(run, shift_by(c), agent, batch)
    m = 0.0
    for change in (0.0, 0.25, 4.0):
        m = 0.9 * m + 0.1 * change
    assert float(losses["diagnostics/q_volatility"]) == pytest.approx(math.sqrt(m / (1 - 0.9 ** 3)), rel=1e-5)
    assert run.state["volatility_updates"] == 3  # kept in the run's state: a resumed run continues the EMA
    run.args = dataclasses.replace(args, diagnostics=False)  # off: the update alone, nothing logged
    assert list(cql.diagnosed(run, shift_by(1.0), agent, batch)) == ["losses/critic"]
    assert run.state["volatility_updates"] == 3


def test_sqor_and_sqog_on_hand_built_critics():
    # Q_t prefers a_t (+1) where Q_final prefers a_off, on a known half of the states
    obs = torch.linspace(-1, 1, 8).unsqueeze(1)  # states -1 .. 1; the mismatch set: obs > 0
    a_t, a_off = torch.ones(8, 1), -torch.ones(8, 1)

    def critic_t(o, a):  # [1, N]: Delta_t = 2 everywhere
        return a.T

    def critic_final(o, a):  # Delta_final = 2 where obs <= 0, -2 * 3 = -6 where obs > 0
        return (a * torch.where(o > 0, -3.0, 1.0)).T

    delta_t = diag_plot.preference_gaps(critic_t, obs, a_t, a_off).numpy()
    delta_final = diag_plot.preference_gaps(critic_final, obs, a_t, a_off).numpy()
    assert delta_t.tolist() == [2.0] * 8 and delta_final.tolist() == [2.0] * 4 + [-6.0] * 4
    sqor, sqog = diag_plot.sqor_sqog(delta_t, delta_final)
    assert sqor == 0.5 and sqog == 8.0  # |2 - (-6)| on the 4 mismatched states
    assert diag_plot.sqor_sqog(delta_t, delta_t) == (0.0, 0.0)  # no mismatch: SQOG is 0
    # Delta_t < 0 < Delta_final is a mismatch (counts in SQOG) but not spurious optimism (not in SQOR)
    assert diag_plot.sqor_sqog([-1.0, 1.0], [1.0, 1.0]) == (0.0, 2.0)


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_diagnostics_change_no_number_of_a_run(pointmaze_data, tmp_path, algo):
    module = importlib.import_module(algo)
    # calql.py adds an episode's transitions when it ends: 400 steps see the first PointMaze episodes end
    extra = {"wsrl": dict(online_batch_size=64), "porl": dict(presample_steps=50),
             "calql": dict(online_steps=400, eval_every=200)}.get(algo, {})
    plain = module.main(tiny_args(module, tmp_path, "plain", **extra))
    watched = module.main(tiny_args(module, tmp_path, "watched", diagnostics=True, snapshot_every=40, **extra))
    a, b = (torch.load(d / "final.pt", weights_only=False)["agent"] for d in (plain, watched))
    assert all(torch.equal(v, weights(b)[k]) for k, v in weights(a).items())
    assert (plain / "evals.csv").read_text().split("\n")[1:] != [] and not (plain / "diagnostics").exists()
    rows = (watched / "diagnostics.csv").read_text().splitlines()
    assert rows[0] == "step,q_volatility" and len(rows) > 2  # the critic shift is computed from the snapshots
    steps = range(0, extra.get("online_steps", 120), 40)
    assert sorted(p.name for p in (watched / "diagnostics").iterdir()) == sorted(f"step_{t}.pt" for t in steps)
    if algo == "cql":  # the plot script's end-to-end path on this run
        marks = diag_plot.main([str(watched), "-o", str(tmp_path / "d.png"), "--states", "50"])
        assert list(marks) == ["pointmaze-umaze: cql"]
        sqor = np.genfromtxt(watched / "sqor_sqog.csv", delimiter=",", names=True)
        assert sqor["step"].tolist() == [40.0, 80.0] and ((0 <= sqor["sqor"]) & (sqor["sqor"] <= 1)).all()
        assert np.isfinite(sqor["delta_mean"]).all()  # Q_t(s, pi_t) - Q_t(s, pi_off), averaged over the states
        # the critic shift from the snapshots: 0 where Q_t is still Q_off (step 40: the warm-up's last step, before any
        # online update), > 0 after updates
        off = tmp_path / "off"
        cql.main(tiny_args(cql, tmp_path, "off", online_steps=0))
        loaded = module.main(tiny_args(module, tmp_path, "loaded", diagnostics=True, snapshot_every=40,
                                       load_offline=str(off / "offline.pt")))
        rows = diag_plot.run_diagnostics(loaded, 50)
        assert [r["step"] for r in rows] == [40, 80] and rows[0]["critic_shift"] == 0 < rows[1]["critic_shift"], rows
        agent_q_off = torch.load(off / "offline.pt", weights_only=True)["agent"]["critic"]
        snapshot = torch.load(loaded / "diagnostics" / "step_0.pt", weights_only=True)["critic"]
        assert all(torch.equal(agent_q_off[k], snapshot[k]) for k in agent_q_off)  # step 0: Q_t is Q_off
        copy = tmp_path / "committed"  # a result's small files only: the figure is drawn from its sqor_sqog.csv
        copy.mkdir()
        for name in ("config.json", "evals.csv", "diagnostics.csv", "sqor_sqog.csv"):
            shutil.copy(watched / name, copy / name)
        assert list(diag_plot.main([str(copy), "-o", str(tmp_path / "d2.png")])) == ["pointmaze-umaze: cql"]


def test_diagnostics_columns_merge_the_exported_scalars(tmp_path):
    (tmp_path / "diagnostics.csv").write_text("step,q_volatility,critic_shift\n250,0.5,0.01\n500,0.6,0.02\n")
    (tmp_path / "scalars.csv").write_text("step,anchor/kl,anchor/beta\n250,1.5,\n500,2.5,0.9\n")
    columns = diag_plot.read_diagnostics_csv(tmp_path)
    assert columns["q_volatility"][1].tolist() == [0.5, 0.6] and columns["anchor/kl"][0].tolist() == [250.0, 500.0]
    assert columns["anchor/beta"][0].tolist() == [500.0] and columns["anchor/beta"][1].tolist() == [0.9]
