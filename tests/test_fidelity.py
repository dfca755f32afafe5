"""The settings of the code the thesis ran (zhouzypaul/wsrl): loss weighting, presets per domain and method, the
policy std, the initialisation, the warm-up, PORL's temperature, WSRL's online backup."""

import math
import os
import re
import subprocess
import sys

import pytest
import torch

import anchor
import calql
import cql
import iql
import porl
import sac
import wsrl
from conftest import ROOT, tiny_args
from test_cql import toy_batch


def help_defaults(algo, env):
    """{flag: default} as `python algos/{algo}.py --env ENV --help` prints them."""
    out = subprocess.run([sys.executable, str(ROOT / "algos" / f"{algo}.py"), "--env", env, "--help"], text=True,
                         capture_output=True, env={**os.environ, "COLUMNS": "250"}, check=True).stdout
    defaults, flag = {}, None
    for line in out.splitlines():
        match = re.match(r"[│| ]*\s(--[a-z0-9-]+)", line)
        if match:
            flag = match.group(1)
        found = re.search(r"\(default: ([^)]*)\)", line)
        if flag and found:
            defaults.setdefault(flag, found.group(1))
    return defaults


@pytest.mark.parametrize("algo,env,expected", [
    # max-target backup in every domain for the CQL family (WSRL's cql_config.py); warm-up per method's launcher
    ("cql", "kitchen-mixed", {"--max-target-backup": "True", "--warmup-steps": "0", "--std-parameterization": "exp",
                              "--kernel-scale-final": "None"}),
    ("cql", "pen-binary", {"--max-target-backup": "True", "--warmup-steps": "0", "--kernel-scale-final": "0.01"}),
    ("calql", "pen-binary", {"--max-target-backup": "True", "--warmup-steps": "0"}),
    ("anchor", "pen-binary", {"--max-target-backup": "True", "--warmup-steps": "5000", "--t-kl": "80000"}),
    ("anchor", "antmaze-large-diverse", {"--std-parameterization": "uniform", "--kernel-scale-final": "0.01",
                                         "--cql-lagrange": "True", "--warmup-steps": "5000"}),
    ("wsrl", "antmaze-large-diverse", {"--online-max-target-backup": "True", "--warmup-steps": "5000"}),
    ("wsrl", "kitchen-mixed", {"--online-max-target-backup": "False", "--max-target-backup": "True"}),
    ("porl", "door-binary", {"--max-target-backup": "True", "--presample-steps": "5000", "--keep-temperature": "True"}),
    # IQL at WSRL's iql_config.py in every domain
    ("iql", "kitchen-mixed", {"--actor-hidden": "256 256", "--critic-hidden": "256 256", "--actor-lr": "0.0003",
                              "--critic-lr": "0.0003", "--std-parameterization": "uniform", "--warmup-steps": "0",
                              "--num-critics": "10"}),
])
def test_presets_per_domain_and_method_as_help_shows_them(algo, env, expected):
    defaults = help_defaults(algo, env)
    for flag, value in expected.items():
        assert defaults.get(flag) == value, (flag, defaults.get(flag))


def flat_grads(loss, params):
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, params, retain_graph=True)])


@pytest.mark.parametrize("lagrange", [False, True])
def test_critic_loss_weighs_td_and_cql_as_the_wsrl_code_at_10_critics(monkeypatch, lagrange):
    """Gradient of the critic loss per member = c * gradient of (1/10) sum_m TD_m + alpha (1/2) sum_drawn gap_m
    (Lagrange: lambda (1/2) sum_drawn (gap_m - target)), one c for the whole ensemble."""
    args = cql.Args(num_critics=10, critic_hidden=(16, 16), actor_hidden=(16, 16), cql_n_actions=3,
                    max_target_backup=True, cql_lagrange=lagrange, alpha_off=1.0)
    agent = cql.make_agent(args, 3, 2, torch.device("cpu"))
    with torch.no_grad():
        agent.cql_multiplier_param.fill_(1.7)  # lambda = softplus(1.7), not 1, so that a missing lambda shows
        for p in agent.target_critic.parameters():  # a target that differs from the critic
            p.add_(0.1 * torch.randn_like(p))
    drawn = torch.tensor([3, 7])
    monkeypatch.setattr(cql, "random_members", lambda num_critics, k, device: drawn)
    batch = toy_batch()
    batch["terminals"] = torch.zeros(64)
    batch["rewards"] = torch.randn(64)
    params = list(agent.critic.parameters())

    torch.manual_seed(5)  # the CQL term's own draws
    q_data = agent.critic(batch["obs"], batch["actions"])
    gap = cql.cql_gap(agent, batch, q_data, args)[0]
    penalty = cql.cql_penalty(agent, gap, args.alpha_off, args)
    torch.manual_seed(6)  # the TD target's own next-state samples
    ours = flat_grads(cql.td_loss(agent, batch, q_data, args) + penalty, params)

    # WSRL's form, written out: TD as the mean over (10 members x batch), the CQL term over (2 drawn x batch)
    torch.manual_seed(6)
    with torch.no_grad():
        next_actions = agent.actor.sample(batch["next_obs"], 3)[0]
        next_q = agent.target_critic.forward_actions(batch["next_obs"], next_actions, drawn).min(0).values.max(-1).values
        target = batch["rewards"] + args.gamma * next_q
    td_per_member = (q_data - target).pow(2).mean(1)  # [10]
    weight = torch.nn.functional.softplus(torch.tensor(1.7)) if lagrange else args.alpha_off
    shift = args.cql_target_gap if lagrange else 0.0
    reference = flat_grads(td_per_member.sum() / 10 + weight * (gap - shift).sum() / 2, params)

    c = float(ours @ reference / (reference @ reference))
    assert c > 0
    torch.testing.assert_close(ours, c * reference, rtol=1e-4, atol=1e-7)
    if lagrange:  # lambda rises while the gap exceeds its target: WSRL's LeqLagrangeMultiplier, on a gap of its own draws
        torch.manual_seed(7)
        multiplier_loss = cql.multiplier_loss(agent, batch, args)
        torch.manual_seed(7)
        own_gap = cql.cql_gap(agent, batch, q_data.detach(), args)[0].detach()
        expected = -torch.nn.functional.softplus(agent.cql_multiplier_param) * (own_gap.mean() - args.cql_target_gap)
        torch.testing.assert_close(multiplier_loss, expected)


def test_iql_q_loss_is_the_mean_over_members_and_batch():
    args = iql.preset("pen-binary")
    args = iql.Args(**{**vars(args), "num_critics": 4, "critic_hidden": (8,), "actor_hidden": (8,)})
    agent = iql.make_iql_agent(args, 3, 2, torch.device("cpu"))
    batch = toy_batch()
    next_v = torch.randn(64)
    target = batch["rewards"] + args.gamma * (1 - batch["terminals"]) * next_v
    expected = (agent.critic(batch["obs"], batch["actions"]) - target).pow(2).mean()
    torch.testing.assert_close(iql.q_loss(agent, batch, next_v, args), expected)


@pytest.mark.parametrize("module", [cql, iql])
def test_std_parameterization_uniform_is_one_log_std_per_action_dimension(module):
    make = (lambda a: module.make_iql_agent(a, 3, 2, torch.device("cpu"))) if module is iql else (
        lambda a: module.make_agent(a, 3, 2, torch.device("cpu")))
    obs = torch.randn(5, 3)
    for std in ("exp", "uniform"):
        args = module.Args(std_parameterization=std, actor_hidden=(8, 8), critic_hidden=(8,), num_critics=2)
        actor = make(args).actor
        _, log_std = actor(obs)
        assert log_std.shape == (5, 2)
        if std == "uniform":
            assert isinstance(actor.log_std, torch.nn.Parameter) and actor.log_std.shape == (2,)
            assert torch.equal(log_std, torch.zeros(5, 2))  # initialised at std 1, the same in every state
        else:
            assert not torch.allclose(log_std[0], log_std[1])
    # WSRL's clip of the std to [1e-5, 10]
    actor = cql.Actor(3, 2, (8,), std_parameterization="uniform")
    with torch.no_grad():
        actor.log_std.copy_(torch.tensor([-30.0, 30.0]))
    _, log_std = actor(obs)
    torch.testing.assert_close(log_std.exp()[0], torch.tensor([1e-5, 10.0]))
    # an offline.pt of one parameterisation does not load into a run of the other
    assert cql.architecture(cql.Args(std_parameterization="uniform"), 3, 2)["std_parameterization"] == "uniform"


def test_kernel_scale_final_makes_the_last_hidden_layers_small_and_orthogonal():
    gain = 1e-2
    for layernorm in (True, False):
        actor = cql.Actor(6, 2, (16, 8), layernorm, kernel_scale_final=gain)
        last = [m for m in actor.trunk if isinstance(m, torch.nn.Linear)][-1]  # [8, 16]
        torch.testing.assert_close(last.weight @ last.weight.T, gain ** 2 * torch.eye(8))
        assert torch.equal(last.bias, torch.zeros(8))
        first = [m for m in actor.trunk if isinstance(m, torch.nn.Linear)][0]
        assert first.weight.abs().max() > 10 * gain  # the other layers keep PyTorch's init
    critic = cql.CriticEnsemble(8, (16, 8), 3, kernel_scale_final=gain)
    w = critic.weights[-1]  # [3, 16, 8]: each member's last hidden layer (the output layer is the shared head)
    for member in range(3):
        torch.testing.assert_close(w[member].T @ w[member], gain ** 2 * torch.eye(8))
    assert not torch.allclose(w[0], w[1])  # drawn per member
    assert torch.equal(critic.biases[-1], torch.zeros(3, 1, 8))
    default = cql.CriticEnsemble(8, (16, 8), 3)
    assert default.biases[-1].abs().max() > 0 and default.weights[-1].abs().max() > 10 * gain


@pytest.mark.parametrize("warmup,expected_online_updates", [(0, 120 - 32 + 1), (100, 20)])
def test_updates_start_at_the_first_full_batch(pointmaze_data, tmp_path, monkeypatch, warmup, expected_online_updates):
    """warm-up 0 (CQL's launchers): the first update when the buffer holds one batch; a longer warm-up: after it."""
    calls = []
    original = cql.update_step

    def spy(agent, batch, cql_alpha, args, critic_shift=None, **actor_terms):
        calls.append(cql_alpha)
        return original(agent, batch, cql_alpha, args, critic_shift, **actor_terms)

    monkeypatch.setattr(cql, "update_step", spy)
    cql.main(tiny_args(cql, tmp_path, online_steps=120, warmup_steps=warmup, alpha_on=0.5))
    assert calls.count(0.5) == expected_online_updates


def test_porl_keeps_or_resets_the_pretrained_temperature():
    args = porl.Args(num_critics=2, critic_hidden=(8,), actor_hidden=(8,), init_temperature=1.0)
    pretrained = porl.make_agent(args, 3, 2, torch.device("cpu"))
    with torch.no_grad():
        pretrained.temperature_param.fill_(math.log(math.expm1(0.02)))  # a temperature of 0.02
    kept = porl.keep_only_the_actor(pretrained, args, 3, 2, torch.device("cpu"))
    assert torch.equal(kept.temperature_param, pretrained.temperature_param)
    assert kept.temperature_param.requires_grad
    assert kept.temperature_optimizer.param_groups[0]["params"][0] is kept.temperature_param
    for k, v in pretrained.actor.state_dict().items():
        assert torch.equal(kept.actor.state_dict()[k], v)
    assert not torch.equal(kept.critic.weights[0], pretrained.critic.weights[0])  # a new critic
    reset = porl.keep_only_the_actor(pretrained, porl.Args(**{**vars(args), "keep_temperature": False}), 3, 2,
                                     torch.device("cpu"))
    assert float(torch.nn.functional.softplus(reset.temperature_param)) == pytest.approx(1.0)


@pytest.mark.parametrize("online_max", [False, True])
def test_wsrl_online_backup_draws_one_or_cql_n_actions_next_actions(monkeypatch, online_max):
    args = wsrl.Args(num_critics=4, critic_hidden=(8,), actor_hidden=(8,), cql_n_actions=3, utd=2, online_batch_size=64,
                     online_max_target_backup=online_max)
    agent = wsrl.make_agent(args, 3, 2, torch.device("cpu"))
    drawn = []
    original = wsrl.backup_actions
    monkeypatch.setattr(wsrl, "backup_actions", lambda a: drawn.append(original(a)) or original(a))
    wsrl.high_utd_update_step(agent, toy_batch(), 0.0, wsrl.online_settings(args))
    assert drawn == [3 if online_max else 1] * 3  # the TD target of each of the 2 critic steps, the temperature's


def test_every_file_takes_the_new_network_flags():
    for module in (cql, anchor, calql, sac, wsrl, porl, iql):
        fields = module.Args.__dataclass_fields__
        assert "std_parameterization" in fields and "kernel_scale_final" in fields, module.__name__


@pytest.mark.parametrize("module", [cql, anchor, calql, sac, wsrl, porl, iql])
def test_a_mistyped_preset_key_is_an_error(monkeypatch, module):
    """Each file owns its preset table: a key that is not one of its flags fails, it is not dropped."""
    monkeypatch.setitem(module.PRESETS["pointmaze"], "cql_alhpa", 1.0)
    with pytest.raises(TypeError, match="cql_alhpa"):
        module.preset("pointmaze-umaze")
