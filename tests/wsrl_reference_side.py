"""WSRL's side of tests/test_wsrl_reference.py: run in a venv of tests/requirements-wsrl.txt (JAX), never imported by
this project's own code. It builds one of WSRL's agents from WSRL's own config for a domain (imported from
$WSRL_PATH, a checkout of zhouzypaul/wsrl), at small sizes, and runs its own update on a fixed stream of batches,
with every random draw of the update (policy noise, uniform actions, member draws, dropout masks) taken from numpy
and recorded by role, so that the torch side can replay the same draws. It writes an .npz with the initial
parameters, the batches, the draws, the losses, the gradients of the first update and the parameters after the
first and after the last update.

  WSRL_PATH=... python tests/wsrl_reference_side.py CASE OUT.npz [--steps 100]

CASE is one of CASES below. The update is jitted once, its draws as inputs (DrawTape).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

# Each case: (WSRL agent name, train_config entry, domain sizes, how its update is called). The sizes are small
# (10 critics of 2x32, actor 2x32) and the observation / action widths the domain's.
CASES = {
    "cql-adroit": dict(agent="cql", config="adroit_cql", obs=45, act=24, utd=1),
    "cql-kitchen": dict(agent="cql", config="kitchen_cql", obs=59, act=9, utd=1),
    "cql-antmaze": dict(agent="cql", config="antmaze_cql", obs=29, act=8, utd=1),
    "calql-adroit": dict(agent="calql", config="adroit_cql", obs=45, act=24, utd=1),
    "wsrl-adroit": dict(agent="sac", config="adroit_wsrl", obs=45, act=24, utd=4),
    "wsrl-antmaze": dict(agent="sac", config="antmaze_wsrl", obs=29, act=8, utd=4),
    "sac-adroit": dict(agent="sac", config="adroit_wsrl", obs=45, act=24, utd=1),
    "sac-antmaze": dict(agent="sac", config="antmaze_wsrl", obs=29, act=8, utd=1),
    "iql-adroit": dict(agent="iql", config="adroit_iql", obs=45, act=24, utd=1),
}
HIDDEN = [32, 32]
MINIBATCH = 16  # transitions per (mini)batch: at UTD 4 a batch of 64


class DrawTape:
    """The update's random draws by role, named by the WSRL function that asks for them ("td_next#0": the first
    draw of that role in one update). A first, abstract pass (jax.eval_shape) finds each draw's shape; numpy then
    makes the values of every update, which enter the jitted update as inputs: each call of a patched jax.random
    function returns its input."""

    def __init__(self):
        self.discover = True
        self.specs: dict[str, tuple] = {}  # name -> (kind, shape, extra)
        self.inputs: dict = {}
        self.counts: dict[str, int] = {}

    @staticmethod
    def role(kind: str) -> str | None:
        """The draw's role, from the names of the functions it is called from; None for a parameter initialiser
        (flax's lifted vmap traces them abstractly in every apply), which keeps JAX's own function."""
        names, frame = [], sys._getframe(3)
        while frame is not None:
            if frame.f_code.co_filename.endswith("initializers.py"):
                return None
            names.append(frame.f_code.co_name)
            frame = frame.f_back
        if "_get_cql_q_diff" in names:
            prefix = "lagrange_" if "cql_alpha_loss_fn" in names else "cql_"
            return prefix + {"uniform": "uniform", "randint": "members", "normal": "policy"}[kind]
        if "_compute_next_actions" in names:
            return "temperature_next" if "temperature_loss_fn" in names else "td_next"
        if "_get_ensemble_q_value" in names:  # IQL's member draw
            return "value_members" if "value_loss_fn" in names else "actor_members"
        if kind == "randint" and "critic_loss_fn" in names:
            return "td_members"
        if "policy_loss_fn" in names:
            return {"normal": "actor", "bernoulli": "actor_dropout"}[kind]
        raise RuntimeError(f"a {kind} draw from an unexpected place: {' < '.join(names[:8])}")

    def draw(self, kind: str, shape: tuple, extra: tuple, dtype):
        import jax.numpy as jnp

        role = self.role(kind)
        if role is None:
            return None
        k = self.counts.get(role, 0)
        self.counts[role] = k + 1
        if role.endswith("_policy"):  # in _get_cql_q_diff: the current-state samples, then the next-state ones
            role, k = role.replace("policy", "next" if k % 2 else "current"), k // 2
        name = f"{role}#{k}"
        if self.discover:
            self.specs[name] = (kind, tuple(shape), extra)
            return jnp.zeros(shape, dtype if kind != "bernoulli" else bool)
        value = self.inputs[name]
        if kind == "uniform":
            return (value * (extra[1] - extra[0]) + extra[0]).astype(dtype)
        if kind == "bernoulli":
            return value < extra[0]
        return value.astype(dtype)

    def values(self, rng: np.random.Generator, dtype=np.float32) -> dict[str, np.ndarray]:
        """One update's draws, as they enter it: normals and [0, 1) uniforms (also under the dropout masks, which
        are uniform < keep probability, as jax.random.bernoulli's own) and integers."""
        out = {}
        for name, (kind, shape, extra) in self.specs.items():
            if kind == "normal":
                out[name] = rng.standard_normal(shape).astype(np.float32).astype(dtype)
            elif kind == "randint":
                out[name] = rng.integers(extra[0], extra[1], shape).astype(np.int32)
            else:
                out[name] = rng.random(shape, dtype=np.float32).astype(dtype)
        return out

    def record(self, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        # WSRL draws n policy samples per state as [n, B, A] and transposes them: the record is in the [B, n, A] order
        return {name: v.transpose(1, 0, 2) if v.ndim == 3 and self.specs[name][0] == "normal" else v
                for name, v in values.items()}


def install(tape: DrawTape):
    """jax.random's four samplers through the tape; jax.lax.scan unrolled and the agents' methods unjitted, so that
    each draw of a high-UTD update's minibatches is a draw of its own."""
    import jax
    import jax.numpy as jnp

    original = {name: getattr(jax.random, name) for name in ("normal", "uniform", "randint", "bernoulli")}

    def normal(key, shape=(), dtype=jnp.float32):
        value = tape.draw("normal", shape, (), dtype)
        return original["normal"](key, shape, dtype) if value is None else value

    def uniform(key, shape=(), dtype=jnp.float32, minval=0.0, maxval=1.0):
        value = tape.draw("uniform", shape, (minval, maxval), dtype)
        return original["uniform"](key, shape, dtype, minval, maxval) if value is None else value

    def randint(key, shape, minval, maxval, dtype=jnp.int32):
        value = tape.draw("randint", shape, (minval, maxval), dtype)
        return original["randint"](key, shape, minval, maxval, dtype) if value is None else value

    def bernoulli(key, p=0.5, shape=None):
        value = tape.draw("bernoulli", shape, (p,), None)
        return original["bernoulli"](key, p, shape) if value is None else value

    def unrolled_scan(body, init, xs, length=None, **unused):
        carry, ys = init, []
        for i in range(jax.tree_util.tree_leaves(xs)[0].shape[0]):
            carry, y = body(carry, jax.tree_util.tree_map(lambda x: x[i], xs))
            ys.append(y)
        return carry, jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ys)

    jax.random.normal, jax.random.uniform, jax.random.randint, jax.random.bernoulli = normal, uniform, randint, bernoulli
    jax.lax.scan = unrolled_scan
    from wsrl import agents

    for cls in (agents.SACAgent, agents.CQLAgent, agents.IQLAgent):
        for name, attr in list(vars(cls).items()):
            if hasattr(attr, "__wrapped__") and hasattr(attr, "lower"):  # a jax.jit of a method
                setattr(cls, name, attr.__wrapped__)


def flat(tree, prefix: str) -> dict[str, np.ndarray]:
    import jax

    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = "/".join(str(getattr(p, "key", getattr(p, "name", p))) for p in path)
        out[f"{prefix}/{name}"] = np.asarray(leaf)
    return out


def make_batch(rng: np.random.Generator, size: int, obs: int, act: int) -> dict[str, np.ndarray]:
    terminals = (rng.random(size) < 0.1).astype(np.float32)
    return {"observations": rng.standard_normal((size, obs)).astype(np.float32),
            "actions": rng.uniform(-0.99, 0.99, (size, act)).astype(np.float32),
            "rewards": rng.choice([-5.0, 5.0], size).astype(np.float32),
            "next_observations": rng.standard_normal((size, obs)).astype(np.float32),
            "masks": 1.0 - terminals,
            "mc_returns": rng.uniform(-50.0, 50.0, size).astype(np.float32)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("case", choices=sorted(CASES))
    parser.add_argument("out")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--x64", action="store_true", help="run in float64 (parameters, optimiser states, batches, draws)")
    cli = parser.parse_args()
    case = CASES[cli.case]
    sys.path.insert(0, os.environ["WSRL_PATH"])
    import jax

    jax.config.update("jax_platform_name", "cpu")
    jax.config.update("jax_enable_x64", cli.x64)
    from experiments.configs.ensemble_config import add_redq_config
    from experiments.configs.train_config import get_config
    from wsrl.agents import agents
    from wsrl.common import common

    config = add_redq_config(get_config(case["config"]).agent_kwargs)  # the thesis's 10 critics and LayerNorm (§C.3)
    config.critic_network_kwargs.hidden_dims = HIDDEN
    config.policy_network_kwargs.hidden_dims = HIDDEN
    if case["agent"] == "iql":
        config.critic_ensemble_size, config.critic_subsample_size = 10, 2
    rng = np.random.default_rng(cli.seed)
    batch_size = MINIBATCH * case["utd"]
    example = make_batch(rng, 4, case["obs"], case["act"])
    agent = agents[case["agent"]].create(rng=jax.random.PRNGKey(cli.seed), observations=example["observations"],
                                         actions=example["actions"], encoder_def=None, **config)
    if case["agent"] in ("cql", "calql"):  # finetune.py's switch to the online phase sets the online alpha
        agent.update_config({"cql_alpha": config.get("online_cql_alpha", config["cql_alpha"])})
    if cli.x64:  # every float array of the agent's state in float64: flax's layers then compute in float64 too
        import jax.numpy as jnp

        widen = lambda tree: jax.tree_util.tree_map(  # noqa: E731
            lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)
        agent = agent.replace(state=agent.state.replace(params=widen(agent.state.params),
                                                        target_params=widen(agent.state.target_params),
                                                        opt_states=widen(agent.state.opt_states)))
    out = {**flat(agent.state.params, "init"), "meta/minibatch": np.asarray(MINIBATCH),
           "meta/utd": np.asarray(case["utd"]), "meta/steps": np.asarray(cli.steps),
           "meta/config": np.asarray(repr(dict(agent.config)))}

    captured = []
    apply_gradients = common.JaxRLTrainState.apply_gradients

    def capture(self, *, grads):  # the gradients of every network, as apply_loss_fns computed them
        captured.append(grads)
        return apply_gradients(self, grads=grads)

    common.JaxRLTrainState.apply_gradients = capture
    tape = DrawTape()
    install(tape)

    def one_update(agent, batch, draws):
        tape.inputs, tape.counts = draws, {}
        captured.clear()
        if case["utd"] > 1:
            agent, info = agent.update_high_utd(batch, utd_ratio=case["utd"])
        else:
            agent, info = agent.update(batch)
        return agent, info, list(captured)

    batches = [make_batch(rng, batch_size, case["obs"], case["act"]) for _ in range(cli.steps)]
    if cli.x64:
        batches = [{k: v.astype(np.float64) for k, v in batch.items()} for batch in batches]
    jax.eval_shape(one_update, agent, batches[0], {})  # finds the draws
    tape.discover = False
    update = jax.jit(one_update)
    draw_rng = np.random.default_rng(cli.seed + 1)
    for step, batch in enumerate(batches):
        draws = tape.values(draw_rng, np.float64 if cli.x64 else np.float32)
        out.update({f"batch/{step}/{k}": v for k, v in batch.items()})
        out.update({f"draw/{step}/{k}": v for k, v in tape.record(draws).items()})
        agent, info, grads = update(agent, batch, draws)
        out.update({k: v for k, v in flat(info, f"info/{step}").items() if v.ndim == 0})
        if step == 0:
            for k, g in enumerate(grads):
                out.update(flat(g, f"grad/{k}"))
            out.update(flat(agent.state.params, "step1/params"))
            out.update(flat(agent.state.target_params, "step1/target"))
        if step in (1, 2, 9):
            out.update(flat(agent.state.params, f"step{step + 1}/params"))
            for k, g in enumerate(grads):
                out.update(flat(g, f"grad{step}/{k}"))
    out.update(flat(agent.state.params, "final/params"))
    out.update(flat(agent.state.target_params, "final/target"))
    np.savez(cli.out, **out)


if __name__ == "__main__":
    main()
