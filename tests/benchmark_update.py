"""Time the update step of an algorithm file on random data (not collected by pytest).

  python tests/benchmark_update.py                 # cql.py: kitchen and antmaze paper configs, CORL's CQL config, PointMaze
  python tests/benchmark_update.py --algo anchor --modes eager,default,reduce-overhead --device cuda
  python tests/benchmark_update.py --only corl --compile                        # eager and compiled
  python tests/benchmark_update.py --only corl --compile --corl CORL/algorithms/offline/cql.py   # against CORL's own
  python tests/benchmark_update.py --project       # projected wall time of each domain's full online phase
  python tests/benchmark_update.py --project --only kitchen --modes eager,default,reduce-overhead --device cuda
  python tests/benchmark_update.py --eval kitchen-mixed --episodes 6 --eval-envs 2   # evaluation, 1 vs N workers
  python tests/benchmark_update.py --acting kitchen-mixed --device cuda   # online step with --act-before-update or not
  python tests/benchmark_update.py --layernorm --only corl,kitchen   # the update with LayerNorm / without, in turn
  python tests/benchmark_update.py --only corl --compile --profile 12   # where an update's time goes, per op or kernel

Prints updates/s and the matmul GFLOP/s the update achieves, as a fraction of the rate of the same
matmuls (forward and backward shapes) run back to back as plain batched matmuls in this process (counted
per (state, action) pair); several modes (or --corl) are timed turn about in one process, the best of 3
windows each, since the machine's speed drifts between runs; with --corl it also counts both updates' matmul
work (FlopCounterMode) and the rate this file's update would need to run at 1.3x CORL's. The update and
acting timings take the CQL family's update_step(agent, batch, alpha, args): cql, anchor, calql, porl.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "ACTIVE")  # as the algorithm files set it, before torch loads OpenMP

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "algos"))


def matmul_shapes(args, obs_dim: int, act_dim: int, alpha: float) -> list[tuple[int, int, int, int]]:
    """(batch, rows, in, out) of every matmul one update runs, backward included."""
    b, n = args.batch_size, args.cql_n_actions
    critic = [obs_dim + act_dim, *args.critic_hidden, 1]
    actor = [obs_dim, *args.actor_hidden]
    heads = 2 * act_dim  # mean and log-std heads
    shapes = []

    def mlp(members, rows, sizes, grad_input=False, grad_weight=False):
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            shapes.append((members, rows, fan_in, fan_out))
            if grad_input:
                shapes.append((members, rows, fan_out, fan_in))
            if grad_weight:
                shapes.append((members, fan_in, rows, fan_out))

    def actor_mlp(rows, backward):
        mlp(1, rows, actor, grad_input=backward, grad_weight=backward)
        mlp(1, rows, [actor[-1], heads], grad_input=backward, grad_weight=backward)

    use_cql = alpha > 0
    actor_mlp(2 * b, backward=False)  # policy samples at s and s'
    mlp(args.num_critics, b, critic, grad_input=True, grad_weight=True)  # Q(s, a_data)
    mlp(2, b * (n if args.max_target_backup else 1), critic)  # TD target, 2 target members
    if use_cql:
        mlp(2, b * 3 * n, critic, grad_input=True, grad_weight=True)  # CQL term, 2 members
    actor_mlp(b, backward=True)  # actor loss
    mlp(args.num_critics, b, critic, grad_input=True)  # dQ/da only
    return shapes


def online_extras(module, agent, device) -> dict:
    """The actor terms the file's online update takes after (agent, batch, alpha_on, args): anchor.py's pi_off and KL
    weight (a copy of the actor and beta 1: the KL term's cost is the same at any beta_t > 0)."""
    if module.ALGO == "anchor":
        return dict(offline_actor=copy.deepcopy(agent.actor).requires_grad_(False), kl_weight=torch.ones((), device=device))
    return {}


def online_update(module, args, obs_dim: int, act_dim: int, device, mode: str):
    """A fresh agent at args and a function running one online update of it (alpha_on, and anchor.py's KL
    term) on a batch of a 100K-transition buffer of uniform noise, eager or compiled as the file runs it
    (--compile --compile-mode MODE: capturable Adam for CUDA graphs)."""
    if mode != "eager":
        args = dataclasses.replace(args, compile=True, compile_mode=mode)
    torch.manual_seed(0)
    agent = module.make_agent(args, obs_dim, act_dim, device)
    buffer = module.ReplayBuffer(100_000, obs_dim, act_dim, device)
    for column in buffer.columns.values():
        column.uniform_(-1, 1)
    buffer.columns["terminals"].zero_()
    buffer.size = 100_000
    update = module.compiled(module.update_step, args)  # as the file compiles it (or not, in eager mode)
    extras = online_extras(module, agent, device)

    def learn():
        update(agent, buffer.sample(args.batch_size), args.alpha_on, args, **extras)

    return agent, learn


def plain_matmul_seconds(shapes, device, reps: int) -> float:
    tensors = [(torch.randn(m, r, i, device=device), torch.randn(m, i, o, device=device)) for m, r, i, o in shapes]
    for _ in range(2):
        for x, w in tensors:
            torch.bmm(x, w)
    sync(device)
    t0 = time.perf_counter()
    for _ in range(reps):
        for x, w in tensors:
            torch.bmm(x, w)
    sync(device)
    return (time.perf_counter() - t0) / reps


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def benchmark(module, args, obs_dim: int, act_dim: int, device, seconds: float, mode: str, label: str,
              quiet: bool = False) -> float:
    """Seconds per online update (online_update; the GFLOP count leaves out anchor.py's pi_off passes), the best
    of ROUNDS windows, in mode "eager" or a torch.compile mode; prints the rates unless quiet."""
    _, learn = online_update(module, args, obs_dim, act_dim, device, mode)
    for _ in range(3):  # warm-up (and compilation)
        learn()
    shapes = matmul_shapes(args, obs_dim, act_dim, args.alpha_on)
    flops = sum(2 * m * r * i * o for m, r, i, o in shapes)
    # Interleave the two timings and keep the best of each: the machine's speed drifts over seconds.
    per_update, plain = float("inf"), float("inf")
    for _ in range(ROUNDS):
        sync(device)
        count, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / ROUNDS or count < 2:
            learn()
            count += 1
        sync(device)
        per_update = min(per_update, (time.perf_counter() - t0) / count)
        plain = min(plain, plain_matmul_seconds(shapes, device, reps=max(2, count // 2)))
    if not quiet:
        print(f"{label:56s} {1 / per_update:8.1f} updates/s  {flops / per_update / 1e9:7.1f} GFLOP/s  "
              f"plain bmm {flops / plain / 1e9:7.1f} GFLOP/s  fraction {plain / per_update:.2f}", flush=True)
    return per_update


def corl_learner(path: str, obs_dim: int, act_dim: int, batch_size: int, device):
    """One update of CORL's own CQL (algorithms/offline/cql.py of tinkoff-ai/CORL, given as path) at its config: 2
    critics 3x256, actor 3x256, 10 + 10 + 10 CQL actions, importance sampling, SAC's actor loss (bc_steps 0), on a
    batch drawn from a 100K buffer of uniform noise. Its imports that only its training script needs (d4rl, gym,
    pyrallis, wandb) are stubbed; nothing of CORL is copied here."""
    import importlib.util
    import types

    def stub_attribute(attr: str):  # pyrallis.wrap(): a decorator that changes nothing; gym.Env & co.: a type
        if attr.startswith("__"):
            raise AttributeError(attr)
        return (lambda *a, **k: (lambda f: f)) if attr == "wrap" else object

    for name in ("d4rl", "gym", "pyrallis", "wandb"):
        if name not in sys.modules:
            stub = types.ModuleType(name)
            stub.__getattr__ = stub_attribute
            sys.modules[name] = stub
    spec = importlib.util.spec_from_file_location("corl_cql", path)
    corl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(corl)
    torch.manual_seed(0)
    critics = [corl.FullyConnectedQFunction(obs_dim, act_dim, True, 3).to(device) for _ in range(2)]
    actor = corl.TanhGaussianPolicy(obs_dim, act_dim, 1.0, orthogonal_init=True).to(device)
    agent = corl.ContinuousCQL(
        critic_1=critics[0], critic_1_optimizer=torch.optim.Adam(critics[0].parameters(), 3e-4),
        critic_2=critics[1], critic_2_optimizer=torch.optim.Adam(critics[1].parameters(), 3e-4),
        actor=actor, actor_optimizer=torch.optim.Adam(actor.parameters(), 1e-4), target_entropy=-float(act_dim),
        bc_steps=0, cql_n_actions=10, cql_importance_sample=True, device=str(device))
    n = 100_000
    columns = [torch.rand(n, obs_dim, device=device) * 2 - 1, torch.rand(n, act_dim, device=device) * 2 - 1,
               torch.rand(n, 1, device=device) * 2 - 1, torch.rand(n, obs_dim, device=device) * 2 - 1,
               torch.zeros(n, 1, device=device)]

    def learn():
        indices = torch.randint(0, n, (batch_size,), device=device)
        agent.train([column[indices] for column in columns])

    return learn


def turn_about(module, args, obs_dim: int, act_dim: int, device, seconds: float, modes: list[str], label: str,
               corl_path: str | None = None) -> None:
    """This file's update in each of modes (and, given corl_path, CORL's own CQL update at CORL's config), timed
    turn about in this one process (the same OpenMP policy and threads; the machine's speed drifts over
    seconds), the best of ROUNDS windows each; rates against the first learner, and the achieved matmul
    GFLOP/s as a fraction of the same matmuls run as plain batched matmuls in each round."""
    learners = {}
    if corl_path:
        learners["CORL's own update (eager)"] = corl_learner(corl_path, obs_dim, act_dim, args.batch_size, device)
    for mode in modes:
        learners[f"{module.ALGO}.py {mode}"] = online_update(module, args, obs_dim, act_dim, device, mode)[1]
    for learn in learners.values():  # warm-up (and compilation)
        for _ in range(3):
            learn()
    shapes = matmul_shapes(args, obs_dim, act_dim, args.alpha_on)
    flops = sum(2 * m * r * i * o for m, r, i, o in shapes)
    best, plain = dict.fromkeys(learners, float("inf")), float("inf")
    for _ in range(ROUNDS):
        for name, learn in learners.items():
            sync(device)
            count, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds / ROUNDS or count < 2:
                learn()
                count += 1
            sync(device)
            best[name] = min(best[name], (time.perf_counter() - t0) / count)
        plain = min(plain, plain_matmul_seconds(shapes, device, reps=2))
    first_name, first = next(iter(best.items()))
    for name, per_update in best.items():
        work = "" if name.startswith("CORL") else (f"  {flops / per_update / 1e9:6.1f} GFLOP/s, {plain / per_update:.2f} "
                                                  f"of plain bmm ({flops / plain / 1e9:.1f})")
        print(f"{label}, {name:28s} {1 / per_update:8.1f} updates/s  {first / per_update:5.2f}x {first_name}{work}",
              flush=True)
    if corl_path:
        corl_flops = counted_flops(learners[first_name])
        ours_flops = counted_flops(online_update(module, args, obs_dim, act_dim, device, "eager")[1])
        print(f"{label}: counted work per update (torch's FlopCounterMode, eager): CORL's {corl_flops / 1e9:.2f} GFLOP "
              f"at {corl_flops / first / 1e9:.1f} GFLOP/s, {module.ALGO}.py's {ours_flops / 1e9:.2f} GFLOP; {module.ALGO}.py "
              f"at 1.3x CORL's rate would sustain {1.3 * ours_flops / first / 1e9:.1f} GFLOP/s over its whole update, "
              f"against {flops / plain / 1e9:.1f} for its matmuls run plainly", flush=True)


def counted_flops(learn) -> int:
    """The floating-point operations of one call of learn, as torch's FlopCounterMode counts them (matmuls)."""
    from torch.utils.flop_counter import FlopCounterMode
    learn()
    with FlopCounterMode(display=False) as counter:
        learn()
    return counter.get_total_flops()


def env_step_seconds(task_name: str, steps: int = 300) -> float:
    """Seconds per training-env step (physics and the task's rules) under uniform random actions."""
    import numpy as np

    import data

    env = data.make_env(task_name)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_dim).astype(np.float32))
        if terminated or truncated:
            env.reset()
    seconds = (time.perf_counter() - t0) / steps
    env.close()
    return seconds


def time_evaluation(module, task_name: str, episodes: int, eval_envs: int) -> None:
    """Wall time of one evaluation (module.evaluate, a fresh actor of the task's preset) in the run's process
    and on eval_envs workers; the results must agree."""
    import data

    args, task = module.preset(task_name), data.get_task(task_name)
    agent = module.make_agent(args, data.observation_dim(task, "minari"), task.action_dim, torch.device("cpu"))
    results = {}
    for n in (1, eval_envs):
        env = data.make_eval_env(task_name, "minari", n)
        module.evaluate(agent.actor, env, 1, torch.device("cpu"))  # the workers' first episode starts them up
        t0 = time.perf_counter()
        results[n] = module.evaluate(agent.actor, env, episodes, torch.device("cpu"))
        print(f"{task_name}: {episodes} episodes on {n} worker(s): {time.perf_counter() - t0:.1f} s "
              f"(success {results[n][0]:.2f}, return {results[n][1]:.1f})", flush=True)
        env.close()
    assert results[1] == results[eval_envs], results


def time_acting(module, task_name: str, device, steps: int, mode: str) -> None:
    """Seconds per online step (act, env step, update) at the task's preset, in the default order (the action
    after the previous update) and with --act-before-update (the env step first, while the device still runs
    the previous update). The env step is a busy wait of the task's measured env-step time, so the device's
    work and its overlap are what differ; the acting sync is timed alone too."""
    import data

    args, task = module.preset(task_name), data.get_task(task_name)
    obs_dim, act_dim = data.observation_dim(task, "minari"), task.action_dim
    env_s = env_step_seconds(task_name)
    agent, learn = online_update(module, args, obs_dim, act_dim, device, mode)
    obs = torch.randn(1, obs_dim).numpy()

    def act():
        return agent.actor.act(torch.as_tensor(obs, device=device), deterministic=False)[0].cpu().numpy()

    def env_step():
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < env_s:
            pass

    orders = {"act, env, update": (act, env_step, learn), "env, act, update (--act-before-update)": (env_step, act, learn),
              "act alone (idle device)": (act,), "update alone (synced)": (learn, lambda: sync(device))}
    print(f"{module.ALGO}.py online step at the {task_name} preset on {device} ({mode}), env step {env_s * 1e3:.2f} ms:")
    for name, parts in orders.items():
        for _ in range(5):  # warm-up (and compilation)
            for part in parts:
                part()
        sync(device)
        t0 = time.perf_counter()
        for _ in range(steps):
            for part in parts:
                part()
        sync(device)
        print(f"  {name:40s} {(time.perf_counter() - t0) / steps * 1e3:8.2f} ms per step", flush=True)


def layernorm_ratio(module, args, obs_dim: int, act_dim: int, device, seconds: float, mode: str, label: str) -> None:
    """Seconds per update with LayerNorm in critic and actor (the file's default) and without, timed in turn in
    ROUNDS windows each (the best of each kept), and their ratio."""
    without = dataclasses.replace(args, critic_layernorm=False, actor_layernorm=False)
    torch._dynamo.config.recompile_limit = 64  # two agents' update steps compiled in one process
    learns = {"with": online_update(module, args, obs_dim, act_dim, device, mode)[1],
              "without": online_update(module, without, obs_dim, act_dim, device, mode)[1]}
    for learn in learns.values():
        for _ in range(3):  # warm-up (and compilation)
            learn()
    best = dict.fromkeys(learns, float("inf"))
    for _ in range(ROUNDS):
        for name, learn in learns.items():
            sync(device)
            count, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds / (2 * ROUNDS) or count < 2:
                learn()
                count += 1
            sync(device)
            best[name] = min(best[name], (time.perf_counter() - t0) / count)
    print(f"{label:56s} with LayerNorm {best['with'] * 1e3:8.1f} ms  without {best['without'] * 1e3:8.1f} ms  "
          f"ratio {best['with'] / best['without']:.2f}", flush=True)


def profile_update(module, args, obs_dim: int, act_dim: int, device, mode: str, label: str, top: int,
                   updates: int = 5) -> None:
    """The top ops of one update by self time (torch.profiler over updates updates after a warm-up), compiled
    ones as Inductor's fused C++ kernels (cpp.enable_kernel_profile): where eager and compiled spend it."""
    import torch._inductor.config

    torch._inductor.config.cpp.enable_kernel_profile = mode != "eager"
    _, learn = online_update(module, args, obs_dim, act_dim, device, mode)
    for _ in range(3):  # warm-up (and compilation)
        learn()
    sync(device)
    activities = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=activities) as profiler:
        for _ in range(updates):
            learn()
        sync(device)
    key = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
    events = sorted(profiler.key_averages(), key=lambda e: -getattr(e, key))
    total = sum(getattr(e, key) for e in events)
    print(f"{label:56s} {total / updates / 1e3:8.1f} ms per update ({key.removesuffix('_total')}), top {top}:")
    for e in events[:top]:
        print(f"  {getattr(e, key) / updates / 1e3:8.2f} ms {getattr(e, key) / total:6.1%}  x{e.count // updates:<4d}"
              f" {e.key[:110]}", flush=True)


PROJECT_TASKS = {"pointmaze": "pointmaze-medium", "antmaze": "antmaze-large-diverse", "kitchen": "kitchen-mixed",
                 "adroit": "pen-binary"}


def project(module, device, seconds: float, modes: list[str], eval_envs: int, domains: list[str]) -> None:
    """Per domain and mode: env steps x env-step cost + updates x update cost + evaluations x episodes x horizon x
    env-step cost / eval_envs, at the algorithm file's preset for that domain's task."""
    import data

    print(f"projected online phase of {module.ALGO}.py at each domain's preset on {device}, evaluation on "
          f"{eval_envs} worker(s); evaluation episodes counted at full length (an upper bound)")
    print(f"{'task':24s} {'mode':>15s} {'env step':>9s} {'update':>9s} {'updates/s':>9s} {'online steps':>13s} "
          f"{'updates':>9s} {'eval steps':>11s} {'env':>7s} {'updates':>8s} {'eval':>7s} {'total':>8s}")
    for domain in domains:
        task_name = PROJECT_TASKS[domain]
        args = module.preset(task_name)
        task = data.get_task(task_name)
        obs_dim = data.observation_dim(task, "minari")
        step_s = env_step_seconds(task_name)
        for mode in modes:
            update_s = benchmark(module, dataclasses.replace(args), obs_dim, task.action_dim, device, seconds, mode,
                                 task_name, quiet=True)
            warmup = getattr(args, "warmup_steps", 0)
            updates = args.utd * max(args.online_steps - warmup, 0)
            evaluations = args.online_steps // args.eval_every + 1
            eval_steps = evaluations * args.eval_episodes * task.horizon
            env_h, update_h = args.online_steps * step_s / 3600, updates * update_s / 3600
            eval_h = eval_steps * step_s / max(1, min(eval_envs, args.eval_episodes)) / 3600
            print(f"{task_name:24s} {mode:>15s} {step_s * 1e3:7.2f}ms {update_s * 1e3:7.1f}ms {1 / update_s:9.1f} "
                  f"{args.online_steps:13,d} {updates:9,d} {eval_steps:11,d} {env_h:6.2f}h {update_h:7.2f}h "
                  f"{eval_h:6.2f}h {env_h + update_h + eval_h:7.2f}h", flush=True)
            if env_h + update_h + eval_h > 24 and updates:  # the thesis's sizes (adroit: 10 critics of 3x512) on a CPU
                budget_s = 24 * 3600 - (env_h + eval_h) * 3600  # what a one-day run leaves the updates
                need = (f"an update in {budget_s / updates * 1e3:.1f} ms ({updates / budget_s:.0f} updates/s)"
                        if budget_s > 0 else "faster env steps than these")
                print(f"  {task_name}: {(env_h + update_h + eval_h) / 24:.1f} days here, out of reach; a one-day run "
                      f"needs {need}: a GPU's job (tests/gpu_check.sh measures its rate)", flush=True)


ROUNDS = 3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", default="cql")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seconds", type=float, default=20.0, help="timing window per configuration")
    p.add_argument("--modes", default="eager",
                   help="comma-separated: eager and torch.compile modes (default, reduce-overhead, max-autotune)")
    p.add_argument("--compile", action="store_true", help="shorthand for --modes eager,default")
    p.add_argument("--only", default=None, help="comma-separated configs: kitchen, antmaze, corl, pointmaze, pen, pen10 "
                   "(with --project: domains, pointmaze, antmaze, kitchen, adroit)")
    p.add_argument("--project", action="store_true",
                   help="project each domain's full online phase instead (in each of --modes)")
    p.add_argument("--eval-envs", type=int, default=1, help="with --project or --eval: evaluation workers")
    p.add_argument("--eval", default=None, metavar="TASK", help="time one evaluation on TASK instead")
    p.add_argument("--episodes", type=int, default=20, help="with --eval: episodes")
    p.add_argument("--acting", default=None, metavar="TASK", help="time an online step's order on TASK instead")
    p.add_argument("--steps", type=int, default=200, help="with --acting: online steps per order")
    p.add_argument("--corl", default=None, metavar="PATH",
                   help="with --only corl: CORL's algorithms/offline/cql.py, timed turn about with this file's update")
    p.add_argument("--layernorm", action="store_true",
                   help="time each config with LayerNorm and without, in turn, and print the ratio")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="print each config's N costliest ops (compiled: Inductor's kernels) per update instead")
    p.add_argument("--default-malloc", action="store_true",
                   help="leave glibc's malloc as it starts (the files' runs call keep_freed_memory; so does this "
                        "script without the flag): its setting is the whole process's, so compare two processes")
    a = p.parse_args()
    modes = ["eager", "default"] if a.compile else a.modes.split(",")
    unknown = set(modes) - {"eager", "default", "reduce-overhead", "max-autotune"}
    if unknown:
        p.error(f"unknown mode(s) {sorted(unknown)}: use eager, default, reduce-overhead or max-autotune")
    module = importlib.import_module(a.algo)
    if not a.default_malloc:
        module.keep_freed_memory()  # as a run of the file sets it
    device = torch.device(a.device)
    if a.eval:
        time_evaluation(module, a.eval, a.episodes, max(2, a.eval_envs))
        return
    if a.acting:
        time_acting(module, a.acting, device, a.steps, modes[-1])
        return
    if a.project:  # --only names domains here
        domains = a.only.split(",") if a.only else list(PROJECT_TASKS)
        if set(domains) - set(PROJECT_TASKS):
            p.error(f"--project --only: unknown domain(s) {sorted(set(domains) - set(PROJECT_TASKS))}: choose from "
                    f"{', '.join(PROJECT_TASKS)}")
        project(module, device, a.seconds, modes, a.eval_envs, domains)
        return
    print(f"{a.algo}.py update step on {device} ({torch.get_num_threads()} threads, OMP_WAIT_POLICY "
          f"{os.environ['OMP_WAIT_POLICY']}, torch {torch.__version__}, malloc "
          f"{'as glibc starts it' if a.default_malloc else 'keeping freed memory'})")
    configs = {
        # the kitchen paper config: 10 critics 3x512, actor 3x512, batch 512, 10 + 10 + 10 CQL actions
        "kitchen": (module.preset("kitchen-mixed"), 59, 9),
        # the antmaze paper config (Table C.1): 10 critics 4x256, actor 2x256, batch 512, max-target backup
        "antmaze": (module.preset("antmaze-large-diverse"), 31, 8),
        # CORL's CQL (algorithms/offline/cql.py) on kitchen's shapes: 2 critics 3x256, actor 3x256, batch 256, 10+10+10
        # (its TD target takes one next action, and its logsumexp is importance-sampled: the same work as CORL's)
        "corl": (dataclasses.replace(module.preset("kitchen-mixed"), num_critics=2, critic_hidden=(256, 256, 256),
                                     actor_hidden=(256, 256, 256), batch_size=256, max_target_backup=False,
                                     cql_importance_sample=True), 59, 9),
        "pointmaze": (module.preset("pointmaze-medium"), 6, 2),
        # the pen-binary comparison bed (algos/grids/pen_binary_cpu.toml): 2 critics 2x128, actor 2x256, batch 256, 4+4+4
        "pen": (dataclasses.replace(module.preset("pen-binary"), num_critics=2, critic_hidden=(128, 128),
                                    actor_hidden=(256, 256), batch_size=256, cql_n_actions=4), 45, 24),
        # the same bed with the thesis's 10 critics (algos/grids/pen_binary_thesis_clock_10critics.toml)
        "pen10": (dataclasses.replace(module.preset("pen-binary"), num_critics=10, critic_hidden=(128, 128),
                                      actor_hidden=(256, 256), batch_size=256, cql_n_actions=4), 45, 24),
    }
    only = a.only.split(",") if a.only else list(configs)
    if set(only) - set(configs):
        p.error(f"unknown config(s) {sorted(set(only) - set(configs))}: choose from {', '.join(configs)}")
    for name in only:
        args, obs_dim, act_dim = configs[name]
        label = f"{name} ({args.num_critics}x{list(args.critic_hidden)}, batch {args.batch_size})"
        if not (a.profile or a.layernorm) and (len(modes) > 1 or (name == "corl" and a.corl)):
            turn_about(module, args, obs_dim, act_dim, device, a.seconds, modes, label,
                       a.corl if name == "corl" else None)
            continue
        for mode in modes:
            mode_label = label if mode == "eager" else f"{label} {mode}"
            if a.profile:
                profile_update(module, args, obs_dim, act_dim, device, mode, mode_label, a.profile)
            elif a.layernorm:
                layernorm_ratio(module, args, obs_dim, act_dim, device, a.seconds, mode, mode_label)
            else:
                benchmark(module, args, obs_dim, act_dim, device, a.seconds, mode, mode_label)


if __name__ == "__main__":
    main()
