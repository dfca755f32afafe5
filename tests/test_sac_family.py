"""The SAC family: algos/sac.py, algos/wsrl.py and algos/porl.py."""

import dataclasses

import pytest
import torch

import calql
import cql
import porl
import sac
import wsrl
from conftest import tiny_args
from test_cql import read_evals, toy_batch
from test_cql_family import assert_same_tensors
from test_data import write_minari_for


def load_agent(run_dir, name):
    return torch.load(run_dir / name, weights_only=False)["agent"]


def parameters(*modules):
    return [p.detach().clone() for m in modules for p in m.parameters()]


def same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("module", [sac, wsrl, porl], ids=lambda m: m.ALGO)
def test_smoke_pointmaze_and_adroit(module, pointmaze_data, tmp_path):
    extra = dict(online_batch_size=64) if module is wsrl else dict(presample_steps=50) if module is porl else {}
    assert len(read_evals(module.main(tiny_args(module, tmp_path, "pm", **extra)))) == (3 if module is sac else 4)
    write_minari_for("door-binary")
    run = module.main(tiny_args(module, tmp_path, "door", env="door-binary", batch_size=4, **extra))
    assert len(read_evals(run)) == (3 if module is sac else 4)


# ---- SAC ----
def test_sac_needs_no_dataset(minari_cache, tmp_path):
    """pen-binary's dataset is absent from the (empty) cache: SAC runs anyway and builds none."""
    minari_cache.mkdir(parents=True, exist_ok=True)
    run = sac.main(tiny_args(sac, tmp_path, env="pen-binary", online_steps=60, warmup_steps=30))
    assert [r[:2] for r in read_evals(run)] == [("online", "0"), ("online", "60")]
    assert not any(minari_cache.iterdir())


def test_sac_warmup_acts_uniformly_and_changes_no_parameter(pointmaze_data, tmp_path):
    args = tiny_args(sac, tmp_path, online_steps=300, warmup_steps=300, checkpoint_every=100)
    run = sac.main(args)
    torch.manual_seed(args.seed)  # the agent is the first thing main draws
    initial = sac.make_agent(args, 6, 2, torch.device("cpu"))
    final = load_agent(run, "final.pt")
    for part in ("actor", "critic", "target_critic"):
        for k, v in getattr(initial, part).state_dict().items():
            assert torch.equal(v, final[part][k]), (part, k)
    actions = torch.load(run / "checkpoint.pt", weights_only=False)["online_buffer"]["actions"]
    assert actions.shape == (300, 2)
    assert actions.min() < -0.9 and actions.max() > 0.9 and abs(float(actions.mean())) < 0.1
    assert float(actions.std()) == pytest.approx(1 / 3 ** 0.5, abs=0.05)  # uniform on [-1, 1]


# ---- WSRL ----
def test_wsrl_online_step_is_four_critic_steps_on_quarters_then_one_actor_step(monkeypatch):
    args = dataclasses.replace(wsrl.preset("pointmaze-umaze"), num_critics=2, critic_hidden=(8,), actor_hidden=(8,),
                               utd=4, online_batch_size=16)
    agent = wsrl.make_agent(args, 3, 2, torch.device("cpu"))
    events, seen = [], []
    real_critic_step, real_soft_update = wsrl.critic_step, wsrl.soft_update

    def critic_step(agent_, minibatch, *rest):
        events.append("critic")
        seen.append(minibatch["obs"])
        return real_critic_step(agent_, minibatch, *rest)

    def soft_update(agent_, tau):
        events.append("target")
        real_soft_update(agent_, tau)

    monkeypatch.setattr(wsrl, "critic_step", critic_step)
    monkeypatch.setattr(wsrl, "soft_update", soft_update)
    for name in ("actor_optimizer", "temperature_optimizer"):
        optimizer = getattr(agent, name)
        real_step = optimizer.step
        monkeypatch.setattr(optimizer, "step", lambda *a, _s=real_step, _n=name, **k: (events.append(_n), _s(*a, **k)))
    batch = toy_batch(batch=16)
    wsrl.high_utd_update_step(agent, batch, 0.0, wsrl.online_settings(args))
    # as WSRL's update_high_utd, whose every update steps every optimizer: the actor's and the temperature's on zero
    # gradients in the critic steps
    assert events == ["critic", "actor_optimizer", "temperature_optimizer", "target"] * 4 + [
        "actor_optimizer", "temperature_optimizer"]
    assert [len(obs) for obs in seen] == [4] * 4
    assert torch.equal(torch.cat(seen), batch["obs"])  # 4 disjoint quarters, in order, covering the batch


def test_wsrl_restores_the_whole_calql_agent_and_warmup_changes_nothing(pointmaze_data, tmp_path):
    source = calql.main(tiny_args(calql, tmp_path, "calql", online_steps=0))
    offline = torch.load(source / "offline.pt", weights_only=False)
    assert offline["algo"] == "calql"
    run = wsrl.main(tiny_args(wsrl, tmp_path, "wsrl", load_offline=str(source / "offline.pt"), online_steps=80,
                              warmup_steps=80))
    assert_same_tensors(offline["agent"], load_agent(run, "final.pt"))  # weights, temperature, optimiser moments
    assert offline["agent"]["critic_optimizer"]["state"]  # (which are there to restore)
    assert read_evals(run)[0] == next(r for r in read_evals(source) if r[0] == "online")


def test_wsrl_refuses_a_cql_checkpoint(pointmaze_data, tmp_path):
    source = cql.main(tiny_args(cql, tmp_path, "cql", online_steps=0))
    with pytest.raises(SystemExit) as err:
        wsrl.main(tiny_args(wsrl, tmp_path, "wsrl", load_offline=str(source / "offline.pt"), online_batch_size=64))
    assert "pretrained by cql.py" in str(err.value) and "calql.py" in str(err.value)
    assert not (tmp_path / "wsrl").exists()


# ---- PORL ----
def test_porl_keeps_only_the_actor():
    args = dataclasses.replace(porl.preset("pointmaze-umaze"), num_critics=2, critic_hidden=(8,), actor_hidden=(8,))
    pretrained = porl.make_agent(args, 3, 2, torch.device("cpu"))
    for _ in range(3):
        porl.update_step(pretrained, toy_batch(), 1.0, args)
    fresh = porl.keep_only_the_actor(pretrained, dataclasses.replace(args, keep_temperature=False), 3, 2,
                                     torch.device("cpu"))
    assert same(parameters(fresh.actor), parameters(pretrained.actor))
    assert not same(parameters(fresh.critic), parameters(pretrained.critic))
    assert same(parameters(fresh.critic), parameters(fresh.target_critic))  # its targets start at the new critic
    temperature = lambda agent: float(torch.nn.functional.softplus(agent.temperature_param))  # noqa: E731
    assert temperature(fresh) == pytest.approx(args.init_temperature) and temperature(pretrained) != temperature(fresh)
    assert not fresh.critic_optimizer.state and not fresh.actor_optimizer.state


def test_porl_presample_step_trains_the_critic_alone():
    args = dataclasses.replace(porl.preset("pointmaze-umaze"), num_critics=2, critic_hidden=(8,), actor_hidden=(8,))
    agent = porl.make_agent(args, 3, 2, torch.device("cpu"))
    actor, critic = parameters(agent.actor), parameters(agent.critic)
    temperature = agent.temperature_param.detach().clone()
    porl.critic_step(agent, toy_batch(), 0.0, args)  # the pre-sample stage's update
    assert same(parameters(agent.actor), actor) and torch.equal(agent.temperature_param.detach(), temperature)
    assert not same(parameters(agent.critic), critic)
    porl.update_step(agent, toy_batch(), 0.0, args)
    assert not same(parameters(agent.actor), actor)


def test_porl_epsilon_greedy():
    args = dataclasses.replace(porl.preset("pointmaze-umaze"), actor_hidden=(8,))
    actor = porl.Actor(3, 2, args.actor_hidden)
    with torch.no_grad():  # a policy far from the uniform's mean: tanh(0.9) = 0.72, with little spread
        actor.mean.bias.fill_(0.9)
        actor.log_std.bias.fill_(-4.0)
        actor.mean.weight.zero_()
    obs = torch.zeros(3).numpy()
    torch.manual_seed(0)
    greedy = [porl.explore_action(actor, obs, 0.0, torch.device("cpu")) for _ in range(3)]
    torch.manual_seed(0)
    policy = [actor.act(torch.zeros(1, 3), deterministic=False)[0].numpy() for _ in range(1)]
    assert (greedy[0] == policy[0]).all()  # epsilon 0: the policy's own sample
    uniform = torch.tensor([porl.explore_action(actor, obs, 1.0, torch.device("cpu")) for _ in range(2000)])
    assert abs(float(uniform.mean())) < 0.05 and float(uniform.std()) == pytest.approx(1 / 3 ** 0.5, abs=0.03)
    assert uniform.min() < -0.95 and uniform.max() > 0.95


def test_porl_run_keeps_the_pretrained_actor_through_the_presample_stage(pointmaze_data, tmp_path):
    source = cql.main(tiny_args(cql, tmp_path, "cql", online_steps=0))
    offline = torch.load(source / "offline.pt", weights_only=False)["agent"]
    run = porl.main(tiny_args(porl, tmp_path, "porl", load_offline=str(source / "offline.pt"), online_steps=100,
                              presample_steps=100))
    final = load_agent(run, "final.pt")
    assert_same_tensors(offline["actor"], final["actor"])
    assert not all(torch.equal(v, final["critic"][k]) for k, v in offline["critic"].items())
    # the pretrained temperature (--keep-temperature), untouched by the pre-sample stage
    assert torch.equal(final["temperature_param"], offline["temperature_param"])
