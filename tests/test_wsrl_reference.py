"""The algorithm files' updates against WSRL's own JAX agents (zhouzypaul/wsrl, the code the thesis ran), on the same
weights, batches and random draws.

tests/wsrl_reference_side.py builds WSRL's agent from WSRL's config for a domain (10 critics of 2x32, actor 2x32,
LayerNorm: the thesis's REDQ setting at small sizes) and runs 100 of its updates with every draw made by numpy and
recorded by role (policy noise, uniform actions, member draws, dropout masks); it runs in a venv of its own
(tests/requirements-wsrl.txt: WSRL's JAX needs numpy 1.26, this project's gymnasium numpy 2). This side copies the
initial parameters into the file's agent, replays the draws by role and compares every loss, every gradient and
every parameter after the first update, and the parameters after the last.

  WSRL_PATH=<checkout of zhouzypaul/wsrl> WSRL_PYTHON=<venv of tests/requirements-wsrl.txt>/bin/python \\
      python -m pytest -q -s tests/test_wsrl_reference.py

-s prints the table of largest relative differences (also written to $WSRL_TABLE when set). Without WSRL_PATH or
with a WSRL_PYTHON that cannot import JAX, the tests skip.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import anchor
import calql
import cql
import iql
import porl
import sac
import wsrl
from conftest import ROOT

WSRL_PATH = os.environ.get("WSRL_PATH")
WSRL_PYTHON = os.environ.get("WSRL_PYTHON", sys.executable)
SIDE = ROOT / "tests" / "wsrl_reference_side.py"
STEPS = 100
TOLERANCE = 1e-5  # float32: the largest relative difference allowed after one update
# float64, after 100 updates: the same computation agrees to 1e-11 (IQL 1e-8: a float32 constant on one side of its
# Gaussian log-density, not found); a difference in the computation shows as 1e-3 or more. float32's rounding,
# amplified by Adam's normalisation of near-zero gradient elements, leaves up to 1e-3 after 100 updates
TOLERANCE_FLOAT64 = 1e-6


def wsrl_available() -> str | None:
    """Why the check cannot run here, or None."""
    if not WSRL_PATH:
        return "set WSRL_PATH to a checkout of zhouzypaul/wsrl (and WSRL_PYTHON to a venv of tests/requirements-wsrl.txt)"
    if not os.path.isfile(os.path.join(WSRL_PATH, "wsrl", "agents", "cql.py")):
        return f"WSRL_PATH={WSRL_PATH} holds no wsrl/agents/cql.py: not a checkout of zhouzypaul/wsrl"
    probe = subprocess.run([WSRL_PYTHON, "-c", "import jax, flax, distrax, optax, ml_collections"], capture_output=True)
    if probe.returncode:
        return f"WSRL_PYTHON={WSRL_PYTHON} cannot import JAX and WSRL's libraries: pip install -r tests/requirements-wsrl.txt"
    return None


pytestmark = pytest.mark.skipif(wsrl_available() is not None, reason=str(wsrl_available()))

# case -> (algorithm file, task whose preset gives the domain's settings, the settings WSRL's config has at the test's
# sizes, how the online update is called)
CASES = {
    "cql-adroit": (cql, "pen-binary", dict(alpha=1.0)),
    "cql-kitchen": (cql, "kitchen-mixed", dict(alpha=5.0)),
    "cql-antmaze": (cql, "antmaze-large-diverse", dict(alpha=5.0)),
    "calql-adroit": (calql, "pen-binary", dict(alpha=1.0)),
    "wsrl-adroit": (wsrl, "pen-binary", dict(alpha=0.0)),
    "wsrl-antmaze": (wsrl, "antmaze-large-diverse", dict(alpha=0.0)),
    "sac-adroit": (sac, "pen-binary", dict()),
    "sac-antmaze": (sac, "antmaze-large-diverse", dict()),
    "iql-adroit": (iql, "pen-binary", dict()),
}
TABLE: dict[str, dict[str, float]] = {}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """case -> the .npz of WSRL's run (made on first use)."""
    made = {}

    def run(case: str, precision: str) -> dict[str, np.ndarray]:
        if (case, precision) not in made:
            out = tmp_path_factory.mktemp("wsrl") / f"{case}-{precision}.npz"
            command = [WSRL_PYTHON, str(SIDE), case, str(out), "--steps", str(STEPS)] + (["--x64"] if precision == "float64" else [])
            result = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
            assert result.returncode == 0, result.stderr[-3000:]
            made[case, precision] = dict(np.load(out))
        return made[case, precision]

    return run


# ---- the draws, replayed by role ----
class DrawReplay:
    """torch.randn / rand / randint inside an update return the draws WSRL's run made for the same role: the role is
    the name of this project's loss function that asks (the counterpart of the WSRL function that asked there)."""

    def __init__(self, ref: dict[str, np.ndarray]):
        self.ref, self.step, self.counts = ref, 0, {}
        self.original = {name: getattr(torch, name) for name in ("randn", "rand", "randint")}

    def role(self, kind: str) -> str | None:
        names, frame = [], sys._getframe(2)
        while frame is not None:
            names.append(frame.f_code.co_name)
            frame = frame.f_back
        if "cql_gap" in names:
            prefix = "lagrange_" if "multiplier_loss" in names else "cql_"
            return prefix + {"rand": "uniform", "randint": "members", "randn": "policy"}[kind]
        for function, role in (("td_loss", "td"), ("temperature_loss", "temperature_next"), ("value_loss", "value"),
                               ("actor_loss", "actor")):
            if function in names:
                if kind == "randint":
                    return f"{role}_members"
                if kind == "rand":
                    return f"{role}_dropout"
                return "td_next" if role == "td" else role
        return None

    def draw(self, kind: str, shape) -> torch.Tensor | None:
        role = self.role(kind)
        if role is None:
            return None
        k = self.counts.get(role, 0)
        self.counts[role] = k + 1
        if role.endswith("_policy"):  # in cql_gap: the current-state samples, then the next-state ones
            role, k = role.replace("policy", "next" if k % 2 else "current"), k // 2
        name = f"draw/{self.step}/{role}#{k}"
        assert name in self.ref, f"this update draws {name}, which WSRL's does not"
        value = torch.from_numpy(self.ref[name])
        return value.long() if kind == "randint" else value.reshape(shape)

    def __enter__(self):
        def randn(*size, **kw):
            shape = size[0] if len(size) == 1 and not isinstance(size[0], int) else size
            return self.draw("randn", tuple(shape)) if self.draw_ok("randn") else self.original["randn"](*size, **kw)

        def rand(*size, **kw):
            shape = size[0] if len(size) == 1 and not isinstance(size[0], int) else size
            return self.draw("rand", tuple(shape)) if self.draw_ok("rand") else self.original["rand"](*size, **kw)

        def randint(*a, **kw):
            return self.draw("randint", None) if self.draw_ok("randint") else self.original["randint"](*a, **kw)

        torch.randn, torch.rand, torch.randint = randn, rand, randint
        return self

    def draw_ok(self, kind: str) -> bool:
        return self.role(kind) is not None

    def __exit__(self, *exc):
        torch.randn, torch.rand, torch.randint = (self.original[n] for n in ("randn", "rand", "randint"))

    def used_all(self) -> list[str]:
        """The draws of this step that WSRL made and this update did not."""
        made = {k for k in self.ref if k.startswith(f"draw/{self.step}/")}
        used = set()
        for role, count in self.counts.items():
            if role.endswith("_policy"):
                prefix = role[: -len("policy")]
                used |= {f"draw/{self.step}/{prefix}{half}#{j}" for j in range(count // 2) for half in ("current", "next")}
            else:
                used |= {f"draw/{self.step}/{role}#{j}" for j in range(count)}
        return sorted(made - used)


# ---- parameters: WSRL's flax tree <-> this project's modules ----
def actor_pairs(actor, prefix: str) -> list[tuple[str, torch.Tensor, bool]]:
    """(WSRL name, this project's tensor, transposed) of a Policy: MLP "network", then mean and log-std heads."""
    linears = [m for m in actor.trunk if isinstance(m, torch.nn.Linear)]
    norms = [m for m in actor.trunk if isinstance(m, torch.nn.LayerNorm)]
    pairs = []
    for i, layer in enumerate(linears):
        pairs += [(f"{prefix}/network/Dense_{i}/kernel", layer.weight, True), (f"{prefix}/network/Dense_{i}/bias", layer.bias, False)]
    for i, norm in enumerate(norms):
        pairs += [(f"{prefix}/network/LayerNorm_{i}/scale", norm.weight, False),
                  (f"{prefix}/network/LayerNorm_{i}/bias", norm.bias, False)]
    pairs += [(f"{prefix}/Dense_0/kernel", actor.mean.weight, True), (f"{prefix}/Dense_0/bias", actor.mean.bias, False)]
    if isinstance(actor.log_std, torch.nn.Linear):
        pairs += [(f"{prefix}/Dense_1/kernel", actor.log_std.weight, True), (f"{prefix}/Dense_1/bias", actor.log_std.bias, False)]
    else:
        pairs += [(f"{prefix}/log_stds", actor.log_std, False)]
    return pairs


def critic_pairs(critic, prefix: str, ensemble: bool = True) -> list[tuple[str, torch.Tensor, bool]]:
    """A CriticEnsemble as WSRL's Critic (an ensemblized MLP "network" and one Dense_0 head) or, ensemble False,
    as a ValueCritic (a plain MLP and its head)."""
    pairs = []
    for i, (w, b) in enumerate(zip(critic.weights, critic.biases)):
        pairs += [(f"{prefix}/network/Dense_{i}/kernel", w, False), (f"{prefix}/network/Dense_{i}/bias", b, False)]
    for i, (scale, shift) in enumerate(zip(critic.norm_scales, critic.norm_shifts)):
        pairs += [(f"{prefix}/network/LayerNorm_{i}/scale", scale, False), (f"{prefix}/network/LayerNorm_{i}/bias", shift, False)]
    pairs += [(f"{prefix}/Dense_0/kernel", critic.head.weight, True), (f"{prefix}/Dense_0/bias", critic.head.bias, False)]
    return pairs


def agent_pairs(module, agent) -> dict[str, list]:
    """network name in WSRL -> its parameters' pairs."""
    pairs = {"actor": actor_pairs(agent.actor, "modules_actor"), "critic": critic_pairs(agent.critic, "modules_critic")}
    if module is iql:
        pairs["value"] = critic_pairs(agent.value, "modules_value")
    else:
        pairs["temperature"] = [("modules_temperature/lagrange", agent.temperature_param, False)]
    if hasattr(agent, "cql_multiplier_param"):
        pairs["cql_alpha_lagrange"] = [("modules_cql_alpha_lagrange/lagrange", agent.cql_multiplier_param, False)]
    return pairs


def as_ours(value: np.ndarray, like: torch.Tensor, transposed: bool) -> torch.Tensor:
    value = torch.from_numpy(np.ascontiguousarray(value.T if transposed else value))
    return value.reshape(like.shape)


def load_reference(module, agent, ref: dict[str, np.ndarray]) -> None:
    """WSRL's initial parameters into the agent (critic and its target alike, as WSRL's target_params = params)."""
    with torch.no_grad():
        for network, pairs in agent_pairs(module, agent).items():
            for name, tensor, transposed in pairs:
                if f"init/{name}" in ref:
                    tensor.copy_(as_ours(ref[f"init/{name}"], tensor, transposed))
                elif network in ("temperature", "cql_alpha_lagrange"):
                    continue  # a multiplier WSRL's agent of this config does not have
                else:
                    raise AssertionError(f"WSRL's agent has no {name}")
        agent.target_critic.load_state_dict(agent.critic.state_dict())


def relative(ours: torch.Tensor, theirs: np.ndarray, transposed: bool) -> float:
    """max |ours - theirs| / max |theirs| (a zero reference: the absolute difference)."""
    theirs = as_ours(theirs, ours, transposed).double()
    scale = float(theirs.abs().max())
    return float((ours.detach().double() - theirs).abs().max()) / (scale if scale > 0 else 1.0)


def network_relative(pairs: list, ref: dict[str, np.ndarray], prefix: str) -> float:
    """max |ours - theirs| over a network's parameters / max |theirs| over them. Per network rather than per tensor:
    a bias that starts at 0 is lr x g / (|g| + eps) after Adam's first step, and an element whose gradient is near
    eps there carries float32's rounding of g (relative 1e-8 of the tensor's largest gradient) up to 1e-4 of itself."""
    found = [(tensor, as_ours(ref[f"{prefix}/{name}"], tensor, transposed).double())
             for name, tensor, transposed in pairs if f"{prefix}/{name}" in ref]
    if not found:
        return 0.0
    scale = max(float(theirs.abs().max()) for _, theirs in found)
    return max(float((ours.detach().double() - theirs).abs().max()) for ours, theirs in found) / (scale if scale > 0 else 1.0)


# ---- one case: 100 updates side by side ----
def reference_args(module, task: str, ref: dict[str, np.ndarray]):
    """The file's preset for the task at the check's sizes (WSRL's config at 10 critics of 2x32, actor 2x32)."""
    minibatch, utd = int(ref["meta/minibatch"]), int(ref["meta/utd"])
    args = module.preset(task)
    sizes = dict(num_critics=10, critic_hidden=(32, 32), actor_hidden=(32, 32), batch_size=minibatch, utd=utd)
    if module is wsrl:
        sizes["online_batch_size"] = minibatch * utd
    return dataclasses.replace(args, **sizes)


def make(module, args, obs_dim: int, act_dim: int):
    if module is iql:
        return iql.make_iql_agent(args, obs_dim, act_dim, torch.device("cpu"))
    return module.make_agent(args, obs_dim, act_dim, torch.device("cpu"))


def our_batch(ref: dict[str, np.ndarray], step: int) -> dict[str, torch.Tensor]:
    column = lambda k: torch.from_numpy(ref[f"batch/{step}/{k}"])  # noqa: E731
    return {"obs": column("observations"), "actions": column("actions"), "rewards": column("rewards"),
            "next_obs": column("next_observations"), "terminals": 1.0 - column("masks"), "mc_returns": column("mc_returns")}


def run_update(module, agent, batch, args, settings) -> dict[str, torch.Tensor]:
    """One update as the file runs it online (the CQL family at the online alpha; WSRL its online step)."""
    if module is wsrl:  # its main's online step
        args = wsrl.online_settings(args)
    if module in (sac, iql):
        return module.update_step(agent, batch, args)
    update = module.update_step if args.utd == 1 else module.high_utd_update_step
    return update(agent, batch, settings["alpha"], args)


# WSRL's logged losses (info) -> this project's
LOSSES = {"critic/td_loss": "losses/critic_td", "critic/cql_diff": "losses/cql_gap", "actor/actor_loss": "losses/actor",
          "temperature/temperature_loss": "losses/temperature", "value/value_loss": "losses/value"}
OPTIMIZERS = {"actor": "actor_optimizer", "critic": "critic_optimizer", "temperature": "temperature_optimizer",
              "cql_alpha_lagrange": "multiplier_optimizer", "value": "value_optimizer"}


def capture_gradients(agent) -> dict[str, list[dict[int, torch.Tensor]]]:
    """network -> the gradients its optimizer stepped on, one {id(param): grad} per step, in order."""
    seen = {}
    for network, name in OPTIMIZERS.items():
        optimizer = getattr(agent, name, None)
        if optimizer is None:
            continue
        seen[network] = []
        optimizer.register_step_pre_hook(lambda opt, a, kw, network=network: seen[network].append(
            {id(p): p.grad.clone() for group in opt.param_groups for p in group["params"] if p.grad is not None}))
    return seen


def compare_case(case: str, ref: dict[str, np.ndarray]) -> dict[str, float]:
    """The largest relative differences of one case; in float64 when WSRL's run was (--x64)."""
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64 if ref["batch/0/observations"].dtype == np.float64 else torch.float32)
    try:
        return compare_run(case, ref)
    finally:
        torch.set_default_dtype(default)


def compare_run(case: str, ref: dict[str, np.ndarray]) -> dict[str, float]:
    module, task, settings = CASES[case]
    args = reference_args(module, task, ref)
    obs_dim, act_dim = ref["batch/0/observations"].shape[1], ref["batch/0/actions"].shape[1]
    torch.manual_seed(0)
    agent = make(module, args, obs_dim, act_dim)
    load_reference(module, agent, ref)
    pairs = agent_pairs(module, agent)
    gradients = capture_gradients(agent)
    replay = DrawReplay(ref)
    worst = {"1 update: losses": 0.0, "1 update: gradients": 0.0, "1 update: parameters": 0.0,
             f"{STEPS} updates: losses": 0.0, f"{STEPS} updates: parameters": 0.0}
    utd = int(ref["meta/utd"])
    for step in range(int(ref["meta/steps"])):
        replay.step, replay.counts = step, {}
        with replay:
            losses = run_update(module, agent, our_batch(ref, step), args, settings)
        assert not replay.used_all(), f"WSRL drew {replay.used_all()}, which this update does not"
        for theirs, ours in LOSSES.items():
            if f"info/{step}/{theirs}" in ref and ours in losses:
                reference_value = float(ref[f"info/{step}/{theirs}"])
                difference = abs(float(losses[ours]) - reference_value) / max(abs(reference_value), 1e-12)
                key = "1 update: losses" if step == 0 else f"{STEPS} updates: losses"
                worst[key] = max(worst[key], difference)
        if step == 0:
            calls = sorted({k.split("/")[1] for k in ref if k.startswith("grad/")}, key=int)
            for network, network_pairs in pairs.items():
                if network not in gradients or not any(k.startswith(f"grad/0/{network}/") for k in ref):
                    continue  # a network WSRL's agent does not have (IQL's placeholders, a multiplier left off)
                steps_taken = gradients[network]
                # WSRL's k-th apply_gradients -> this network's k-th optimizer step (at UTD > 1 the critic's minibatch
                # steps, then the actor's; every optimizer steps in every call)
                assert len(steps_taken) == len(calls), f"{network}: {len(steps_taken)} optimizer steps, WSRL {len(calls)}"
                for call, grads in zip(calls, steps_taken):
                    for name, tensor, transposed in network_pairs:
                        key = f"grad/{call}/{network}/{name}"
                        if key in ref:
                            ours = grads.get(id(tensor), torch.zeros_like(tensor))
                            worst["1 update: gradients"] = max(worst["1 update: gradients"], relative(ours, ref[key], transposed))
            targets = critic_pairs(agent.target_critic, "modules_critic")
            worst["1 update: parameters"] = max([network_relative(p, ref, "step1/params") for p in pairs.values()]
                                                + [network_relative(targets, ref, "step1/target")])
    targets = critic_pairs(agent.target_critic, "modules_critic")
    worst[f"{STEPS} updates: parameters"] = max([network_relative(p, ref, "final/params") for p in pairs.values()]
                                               + [network_relative(targets, ref, "final/target")])
    return worst


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("case", list(CASES))
def test_update_equals_wsrl(case, precision, reference):
    """float32: every loss, gradient and parameter after one update within float32's rounding; float64: all of
    them, and the parameters after 100 updates, to 1e-8 (a difference in the computation shows at once there)."""
    worst = compare_case(case, reference(case, precision))
    TABLE[f"{case} ({precision})"] = worst
    print(f"\n{case} ({precision}): " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
    if precision == "float32":
        assert max(worst[k] for k in ("1 update: losses", "1 update: gradients", "1 update: parameters")) < TOLERANCE, worst
    else:
        assert max(worst.values()) < TOLERANCE_FLOAT64, worst


def test_print_table():
    """The table for algos/README.md, of the cases run before it (-s shows it; $WSRL_TABLE keeps it)."""
    if not TABLE:
        pytest.skip("no case ran")
    columns = list(next(iter(TABLE.values())))
    lines = ["| file × domain | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    lines += [f"| {case} | " + " | ".join(f"{v:.1e}" for v in worst.values()) + " |" for case, worst in TABLE.items()]
    print("\n" + "\n".join(lines))
    if os.environ.get("WSRL_TABLE"):
        with open(os.environ["WSRL_TABLE"], "w") as f:
            f.write("\n".join(lines) + "\n")
