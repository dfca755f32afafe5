"""algos/iql.py: the expectile and AWR losses, the Gaussian actor, the optional KL anchor, smoke runs."""

import dataclasses

import numpy as np
import pytest
import torch

import iql
from conftest import tiny_args
from test_cql import read_evals, toy_batch
from test_data import write_minari_for


def small_args(**overrides):
    return dataclasses.replace(iql.preset("pointmaze-umaze"), num_critics=2, critic_hidden=(16,), actor_hidden=(16,),
                               **overrides)


def test_expectile_loss_is_half_the_squared_error_at_one_half_and_fits_the_max_near_one():
    diff = torch.tensor([-2.0, -0.5, 0.0, 1.0, 3.0])
    assert torch.allclose(iql.expectile_loss(diff, 0.5), 0.5 * diff.pow(2))
    targets = torch.tensor([1.0, 2.0, 3.0, 10.0])
    fitted = {}
    for tau in (0.5, 0.9, 0.99):
        v = torch.zeros((), requires_grad=True)
        optimizer = torch.optim.Adam([v], lr=0.05)
        for _ in range(3000):
            optimizer.zero_grad()
            iql.expectile_loss(targets - v, tau).mean().backward()
            optimizer.step()
        fitted[tau] = float(v)
    assert fitted[0.5] == pytest.approx(4.0, abs=0.05)  # the mean
    assert fitted[0.5] < fitted[0.9] < fitted[0.99]
    assert 9.0 < fitted[0.99] < 10.0, fitted  # toward the max of the targets


def given_advantage(monkeypatch, agent, batch, advantage):
    """The actor loss's advantage Q - V(s) set to a given one: its target members' Q replaced by advantage + V(s)."""
    v = agent.value(batch["obs"], batch["obs"][:, :0])[0].detach()
    monkeypatch.setattr(iql, "advantage_target", lambda agent, batch, args: advantage + v)


def test_awr_weights_are_clipped_and_the_actor_loss_reaches_neither_q_nor_v(monkeypatch):
    args = small_args()
    agent = iql.make_iql_agent(args, 3, 2, torch.device("cpu"))
    batch = toy_batch()
    advantage = torch.linspace(-1.0, 5.0, 64)  # exp(10 * 5) far above the clip
    given_advantage(monkeypatch, agent, batch, advantage)
    loss, weights, _ = iql.actor_loss(agent, batch, args)
    assert float(weights.max()) == 100.0
    assert float(weights.min()) == pytest.approx(np.exp(-10.0))
    loss.backward()
    assert all(p.grad is None for m in (agent.critic, agent.target_critic, agent.value) for p in m.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())
    # and in a whole update the advantage enters the actor loss detached
    monkeypatch.undo()
    agent = iql.make_iql_agent(args, 3, 2, torch.device("cpu"))
    losses = iql.update_step(agent, batch, args)
    assert set(losses) >= {"losses/value", "losses/critic_td", "losses/actor"}


def test_gaussian_actor_acts_clipped_without_dropout_and_trains_with_it():
    actor = iql.GaussianActor(3, 2, (32, 32), dropout=0.5)
    # WSRL's MLP: Dense, Dropout, LayerNorm, ReLU
    assert [type(m).__name__ for m in actor.trunk] == ["Linear", "Dropout", "LayerNorm", "ReLU"] * 2
    assert all(isinstance(m, iql.Dropout) for m in actor.trunk if type(m).__name__ == "Dropout")
    with torch.no_grad():
        actor.mean.bias.fill_(3.0)  # a mean outside the action box
    obs = torch.randn(8, 3)
    act = actor.act(obs, deterministic=True)
    assert torch.equal(act, actor.act(obs, deterministic=True))  # no dropout when acting
    assert float(act.max()) <= 1.0 and actor.training  # clipped; training mode restored
    torch.manual_seed(0)
    assert not torch.equal(actor(obs)[0], actor(obs)[0])  # dropout in training
    actor.eval()
    assert torch.allclose(actor(obs)[0].clamp(-1, 1), act)


def test_kl_term_enters_the_actor_loss_with_its_weight_and_only_when_asked():
    args = small_args()
    agent = iql.make_iql_agent(args, 3, 2, torch.device("cpu"))
    offline_actor = iql.GaussianActor(3, 2, args.actor_hidden, 0.0).requires_grad_(False)  # a different policy
    batch = toy_batch()
    awr, _, policy = iql.actor_loss(agent, batch, args)
    no_kl = iql.offline_policy_kl(policy, batch["obs"], None)
    kl = iql.offline_policy_kl(policy, batch["obs"], offline_actor)
    assert float(no_kl) == 0.0 and float(kl) > 0.0
    kl.backward()  # the term's gradient reaches the actor, not pi_off
    assert all(p.grad is None for p in offline_actor.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())
    # in an update the actor loss is the AWR loss plus the scheduled weight times the KL: the same agent and draws
    # with weight 0.7 and 0 differ in the actor loss by 0.7 KL
    steps = []
    for weight in (0.7, 0.0):
        torch.manual_seed(0)
        agent = iql.make_iql_agent(args, 3, 2, torch.device("cpu"))
        steps.append(iql.update_step(agent, batch, args, offline_actor, torch.tensor(weight)))
    anchored, plain = steps
    assert float(anchored["anchor/kl"]) > 0.0 and float(anchored["anchor/beta"]) == pytest.approx(0.7)
    assert torch.allclose(anchored["losses/actor"] - plain["losses/actor"], 0.7 * anchored["anchor/kl"])
    assert iql.kl_weight_schedule(0, dataclasses.replace(args, beta0=5.0, t_kl=100)) == 5.0
    assert iql.kl_weight_schedule(50, dataclasses.replace(args, beta0=5.0, t_kl=100)) == 2.5
    assert iql.kl_weight_schedule(150, dataclasses.replace(args, beta0=5.0, t_kl=100)) == 0.0
    assert iql.kl_weight_schedule(150, dataclasses.replace(args, beta0=5.0, t_kl=100, kl_schedule="constant")) == 5.0


def test_kl_anchor_run_logs_the_scheduled_weight_online_only(pointmaze_data, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = iql.main(tiny_args(iql, tmp_path, beta0=5.0, t_kl=200))
    events = EventAccumulator(str(run)).Reload()
    beta = [(e.step, e.value) for e in events.Scalars("anchor/beta")]  # in the order logged: offline, then online
    kl = [e.value for e in events.Scalars("anchor/kl")]
    # logged every 20 steps: offline at 20, 40, 60; online from 60 on (the 40-step warm-up logs no losses)
    assert [step for step, _ in beta] == [20, 40, 60, 60, 80, 100, 120]
    assert all(value == 0.0 for _, value in beta[:3]) and kl[:3] == [0.0] * 3  # no KL term offline
    for step, value in beta[3:]:
        assert value == pytest.approx(5.0 * (1 - step / 200))
    assert all(value > 0.0 for value in kl[3:])


def test_iql_smoke_pointmaze_and_adroit(pointmaze_data, tmp_path):
    run = iql.main(tiny_args(iql, tmp_path, "pm"))
    assert len(read_evals(run)) == 4 and (run / "offline.pt").exists()
    write_minari_for("door-binary")
    door = iql.main(tiny_args(iql, tmp_path, "door", env="door-binary", batch_size=4))
    assert len(read_evals(door)) == 4
    args = iql.resolve_args(["--env", "door-binary"])
    assert (args.expectile, args.awr_temperature, args.actor_dropout) == (0.7, 0.5, 0.1)
    assert iql.resolve_args(["--env", "antmaze-large-play"]).expectile == 0.9
    saved = torch.load(door / "offline.pt", weights_only=False)["agent"]
    assert "value" in saved and "value_optimizer" in saved  # V is part of the checkpoint
