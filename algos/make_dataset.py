"""Build offline datasets here, with no network, as real Minari datasets in the local Minari cache.

  python algos/make_dataset.py pointmaze-medium   # planner + PD controller data (protocol §4)
  python algos/make_dataset.py door-binary        # AWAC recipe from the DAPG expert (protocol §3)
  python algos/make_dataset.py pen-binary --demos ../shared/data/awac/pen2_sparse.npy   # AWAC's human demos + BC

A build writes into a staging folder next to the cache and moves the finished dataset into place,
so an interrupted build leaves nothing in the cache: SIGTERM and Ctrl-C remove the staging folder, and a later
build removes those a killed build left (a build holds a lock on its own). `--force` replaces an existing dataset.
A bad flag or a missing or unreadable policy is refused in one line with exit status 2, before anything is written.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import math
import os
import pickle
import shutil
import signal
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import data  # noqa: E402

DAPG_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dapg"
# transitions per PointMaze dataset: each builds in well under 2 minutes on 2 cores
POINTMAZE_SIZES = {"pointmaze-umaze": 100_000, "pointmaze-medium": 200_000, "pointmaze-large": 300_000}


def refuse(message: str):
    """Bad input: one line on stderr and exit status 2, as the algorithm files' refusals."""
    print(f"error: {message}", file=sys.stderr)
    refusal = SystemExit(message)
    refusal.code = 2
    raise refusal


# ---- writing a Minari dataset atomically ----
def remove_stale_staging(root: Path) -> None:
    """Staging folders of builds that were killed (SIGKILL: no cleanup ran) are removed, and said: a build holds
    an flock on its folder's lock file, so a running build's folder is left alone."""
    for staging in sorted(root.glob(".staging-*")):
        lock_path = staging / "build.lock"
        try:
            with open(lock_path, "a") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held: a running build's own
        except BlockingIOError:
            continue
        except OSError:  # not a folder of ours to look into: leave it
            continue
        shutil.rmtree(staging, ignore_errors=True)
        print(f"[make_dataset] removed {staging}, left by a build that was killed", flush=True)


@contextlib.contextmanager
def _staged_minari_path(dataset_id: str, force: bool):
    """Point Minari at a staging folder; on success move the dataset into the real cache."""
    root = data.minari_root()
    final = root / dataset_id
    if (final / "data").exists() and not force:
        refuse(f"{dataset_id} already exists in {root}; pass --force to rebuild it")
    root.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(root)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=root))
    build_lock = open(staging / "build.lock", "w")  # held for the build's life: its folder is not stale
    fcntl.flock(build_lock, fcntl.LOCK_EX)
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(staging)
    try:
        yield
        if final.exists():
            shutil.rmtree(final)
        final.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(staging / dataset_id), str(final))
        # Minari keeps namespace metadata next to the datasets; carry it over.
        for meta in staging.rglob("namespace_metadata.json"):
            target = root / meta.relative_to(staging)
            if not target.exists():
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(meta, target)
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
        shutil.rmtree(staging, ignore_errors=True)
        build_lock.close()


def code_permalink() -> str:
    """This file at the commit of the checkout it runs from (Minari's code_permalink metadata)."""
    import subprocess

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                                text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"algos/make_dataset.py at commit {commit}" if commit else "algos/make_dataset.py (not in a git checkout)"


def write_minari(dataset_id: str, episodes: list[dict], observation_space, action_space, description: str,
                 force: bool = False, env=None) -> None:
    """env: the gymnasium env the episodes were recorded in; its spec is stored, also as the evaluation env's
    (the env object, not its spec: given a spec, Minari would build the env again and never close it)."""
    import warnings

    import minari
    from minari.data_collector import EpisodeBuffer

    buffers = [EpisodeBuffer(id=k, **ep) for k, ep in enumerate(episodes)]
    with _staged_minari_path(dataset_id, force), warnings.catch_warnings():
        # Minari asks for a contact e-mail; the project has none to give (the author names the builder instead)
        warnings.filterwarnings("ignore", message="`author_email` is set to None", category=UserWarning)
        minari.create_dataset_from_buffers(
            dataset_id, buffers, env=env, eval_env=env.spec if env is not None else None,
            observation_space=observation_space, action_space=action_space, algorithm_name="algos/make_dataset.py",
            description=description, author="anchor-o2o reference implementations (algos/make_dataset.py)", code_permalink=code_permalink())


# ---- PointMaze: planner + PD controller (protocol §4) ----
def bfs_distances(maze: tuple[str, ...], goal: tuple[int, int]) -> dict[tuple[int, int], int]:
    """Steps from every free cell to `goal` over 4-connected free cells."""
    dist = {goal: 0}
    queue = deque([goal])
    while queue:
        i, j = queue.popleft()
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (i + di, j + dj)
            if maze[n[0]][n[1]] != "1" and n not in dist:
                dist[n] = dist[(i, j)] + 1
                queue.append(n)
    return dist


def next_waypoint(cell: tuple[int, int], dist: dict) -> tuple[int, int]:
    """The neighbouring cell one step closer to the goal (the goal cell itself at the goal)."""
    if dist.get(cell, 0) == 0:
        return cell
    i, j = cell
    return min(((i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)) if (i + di, j + dj) in dist),
               key=dist.get)


def pd_action(target_xy, xy, velocity, kp: float = 10.0, kd: float = 1.0) -> np.ndarray:
    return np.clip(kp * (target_xy - xy) - kd * velocity, -1.0, 1.0)


def pointmaze_episode(env, maze, rng: np.random.Generator, start, goal, noise: float, degraded: bool,
                      random_stretch: tuple[int, int] = (40, 120)) -> dict:
    """One episode. A degraded one is steered to a decoy cell and acts at random in long stretches."""
    gym_env = env.env.unwrapped
    obs, _ = env.env.reset(options={"reset_cell": np.array(start), "goal_cell": np.array(goal)})
    free = data.maze_cells(maze, "0")
    target_cell = free[rng.integers(len(free))] if degraded else goal
    dist = bfs_distances(maze, target_cell)
    random_left = 0
    observations, actions, rewards, terminations, truncations, successes = [obs], [], [], [], [], [False]
    for _ in range(env.horizon):
        xy, velocity = obs["observation"][:2], obs["observation"][2:]
        if degraded and random_left == 0 and rng.random() < 0.02:
            random_left = int(rng.integers(*random_stretch))
        if random_left > 0:
            action = rng.uniform(-1.0, 1.0, size=2)
            random_left -= 1
        else:
            cell = tuple(int(c) for c in gym_env.maze.cell_xy_to_rowcol(xy))
            waypoint = next_waypoint(cell, dist)
            target_xy = obs["desired_goal"] if waypoint == goal and cell == goal else gym_env.maze.cell_rowcol_to_xy(np.array(waypoint))
            action = np.clip(pd_action(target_xy, xy, velocity) + noise * rng.standard_normal(2), -1.0, 1.0)
        obs, reward, terminated, truncated, info = env.env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        terminations.append(terminated)
        truncations.append(truncated and not terminated)
        successes.append(bool(info["success"]))
        if terminated or truncated:
            break
    return dict(
        observations={k: np.stack([o[k] for o in observations]) for k in ("observation", "achieved_goal", "desired_goal")},
        actions=np.stack(actions).astype(np.float32), rewards=np.asarray(rewards, dtype=np.float64),
        terminations=np.asarray(terminations), truncations=np.asarray(truncations),
        infos={"success": np.asarray(successes)})


def generate_pointmaze(task_name: str, num_transitions: int, seed: int, noise: float = 0.5,
                       degraded_fraction: float = 0.33) -> tuple[list[dict], object]:
    """Diverse data: random start and goal cells per episode; a share of degraded episodes. Returns the
    episodes and the (closed) gymnasium env that recorded them."""
    task = data.get_task(task_name)
    maze = tuple(row.replace("r", "0").replace("g", "0") for row in task.maze)
    env = data.TaskEnv(task, "minari", train=False)
    # Random start/goal per episode come from reset options; the env's own cells are not used.
    env.env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    free = data.maze_cells(maze, "0")
    episodes, total = [], 0
    while total < num_transitions:
        start, goal = (free[k] for k in rng.choice(len(free), size=2, replace=False))
        ep = pointmaze_episode(env, maze, rng, start, goal, noise, degraded=rng.random() < degraded_fraction)
        episodes.append(ep)
        total += len(ep["actions"])
    env.close()
    return episodes, env.env


def build_pointmaze(task_name: str, num_transitions: int | None = None, seed: int = 0, noise: float = 0.5,
                    degraded_fraction: float = 0.33, force: bool = False) -> None:
    task = data.get_task(task_name)
    num_transitions = num_transitions or POINTMAZE_SIZES[task_name]
    t0 = time.time()
    episodes, recording_env = generate_pointmaze(task_name, num_transitions, seed, noise, degraded_fraction)
    import gymnasium as gym

    success = np.mean([ep["infos"]["success"].any() for ep in episodes])
    write_minari(task.default_dataset, episodes, recording_env.observation_space, gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
                 f"{task_name}: planner + PD controller, noise {noise}, degraded share {degraded_fraction}, seed {seed}",
                 force=force, env=recording_env)
    n = sum(len(ep["actions"]) for ep in episodes)
    print(f"[make_dataset] {task.default_dataset}: {len(episodes)} episodes, {n} transitions, "
          f"success fraction {success:.2f}, built in {time.time() - t0:.0f}s -> {data.minari_root() / task.default_dataset}")


# ---- adroit binary: AWAC recipe from the DAPG expert policies (protocol §3) ----
class _Placeholder:
    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self.__dict__.update(state if isinstance(state, dict) else {"state": state})


class _DapgUnpickler(pickle.Unpickler):
    """Reads the old mjrl policy pickles without mjrl (see shared/data/dapg/README.md)."""

    def find_class(self, module, name):
        if module.startswith("mjrl"):
            return _Placeholder
        if name == "_get_thnn_function_backend":
            return lambda *args, **kwargs: None
        if module == "numpy.core.multiarray":
            module = "numpy._core.multiarray"
        return super().find_class(module, name)


class DapgPolicy:
    """The DAPG Gaussian MLP policy as numpy: mean action and the per-dimension std."""

    def __init__(self, path: Path):
        if not path.is_file():
            refuse(f"DAPG policy {path} not found. It ships in the project's shared/data/dapg/ folder (not in a "
                   "user's clone); pass --policy-path to point at a copy.")
        try:
            with open(path, "rb") as f:
                policy = _DapgUnpickler(f).load()
            model = policy.model
        except Exception as e:  # not a pickle, or not an mjrl policy's
            refuse(f"--policy-path {path}: not a DAPG policy pickle ({type(e).__name__}: {str(e)[:120]})")
        as_np = lambda t: t.detach().cpu().numpy().astype(np.float64)  # noqa: E731
        self.in_shift, self.in_scale = as_np(model.in_shift), as_np(model.in_scale)
        self.out_shift, self.out_scale = as_np(model.out_shift), as_np(model.out_scale)
        layers = model._modules["fc_layers"]._modules
        self.layers = [(as_np(layers[k]._parameters["weight"]), as_np(layers[k]._parameters["bias"]))
                       for k in sorted(layers, key=int)]
        self.std = np.exp(as_np(policy.log_std))

    def mean_action(self, obs: np.ndarray) -> np.ndarray:
        x = (obs - self.in_shift) / (self.in_scale + 1e-8)
        for k, (w, b) in enumerate(self.layers):
            x = x @ w.T + b
            if k < len(self.layers) - 1:
                x = np.tanh(x)
        return np.clip(x * self.out_scale + self.out_shift, -1.0, 1.0)


def adroit_rollout(env: data.TaskEnv, act, rng: np.random.Generator, noise_std) -> dict:
    """One full-horizon episode (AWAC data ran to the horizon; Cal-QL processing cuts it on load)."""
    gym_env = env.env
    obs, _ = gym_env.reset(seed=int(rng.integers(2**31)))
    observations, actions, successes = [obs], [], [False]
    for _ in range(env.horizon):
        action = np.clip(act(obs) + noise_std * rng.standard_normal(env.action_dim), -1.0, 1.0)
        obs, _, _, truncated, info = gym_env.step(action)
        observations.append(obs)
        actions.append(action)
        successes.append(bool(info["success"]))
        if truncated:
            break
    successes = np.asarray(successes)
    n = len(actions)
    return dict(observations=np.stack(observations).astype(np.float32), actions=np.stack(actions).astype(np.float32),
                rewards=successes[1:].astype(np.float64) - 1.0, terminations=np.zeros(n, bool),
                truncations=np.arange(n) == n - 1, infos={"success": successes})


def train_bc(observations: np.ndarray, actions: np.ndarray, steps: int, seed: int):
    """BC policy: MLP 2x256, tanh output, MSE, Adam, batch 256, on normalised observations."""
    import torch

    torch.manual_seed(seed)
    mean, std = observations.mean(0), observations.std(0) + 1e-3
    obs_t = torch.as_tensor((observations - mean) / std, dtype=torch.float32)
    act_t = torch.as_tensor(actions, dtype=torch.float32)
    net = torch.nn.Sequential(torch.nn.Linear(obs_t.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                              torch.nn.ReLU(), torch.nn.Linear(256, act_t.shape[1]), torch.nn.Tanh())
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(len(obs_t), (256,), generator=gen)
        loss = ((net(obs_t[idx]) - act_t[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    def act(obs):
        with torch.no_grad():
            return net(torch.as_tensor((obs - mean) / std, dtype=torch.float32)).numpy().astype(np.float64)

    return act


def human_demo_episodes(path: str) -> list[dict]:
    """AWAC's demonstrations (e.g. pen2_sparse.npy) as Minari episodes, read through the loader's checks and with its
    alignment of rewards (data.awac_trajectories: the first reward per step, as WSRL reads them)."""
    episodes = []
    for obs, actions, rewards, next_obs in data.awac_trajectories(path):
        success = rewards == 0.0
        n = len(actions)
        episodes.append(dict(observations=np.concatenate([obs, next_obs[-1:]]).astype(np.float32),
                             actions=actions.astype(np.float32), rewards=success - 1.0, terminations=np.zeros(n, bool),
                             truncations=np.arange(n) == n - 1, infos={"success": np.concatenate([[False], success])}))
    return episodes


def action_stats(episodes: list[dict]) -> tuple[float, float, float, float]:
    """How widely and how fast a half's actions move: the std of each action dimension within a trajectory (its mean,
    min and max over dimensions, averaged over trajectories) and the mean step-to-step change |a[t+1] - a[t]|."""
    spread = np.mean([ep["actions"].std(0) for ep in episodes], axis=0)  # [A]
    change = np.mean(np.concatenate([np.abs(np.diff(ep["actions"], axis=0)).mean(1) for ep in episodes]))
    return float(spread.mean()), float(spread.min()), float(spread.max()), float(change)


def _half_line(name: str, episodes: list[dict]) -> str:
    success = np.mean([ep["infos"]["success"].any() for ep in episodes])
    mean, low, high, change = action_stats(episodes)
    return (f"  {name:28s} {len(episodes):4d} episodes  success {success:.2f}  action spread {mean:.3f} "
            f"(dimensions {low:.3f}-{high:.3f})  step-to-step change {change:.3f}")


def _stand_in_halves(task, num_expert: int = 25) -> list[tuple[str, list[dict]]]:
    """The stand-in dataset's two halves from the local cache, for the comparison lines (none if not built)."""
    if not (data.minari_root() / task.default_dataset / "data").exists():
        return []
    import minari

    episodes = [dict(actions=np.asarray(ep.actions), infos={"success": np.asarray(ep.infos["success"])})
                for ep in minari.load_dataset(task.default_dataset).iterate_episodes()]
    return [("stand-in: DAPG expert + noise", episodes[:num_expert]), ("stand-in: its BC rollouts", episodes[num_expert:])]


# AWAC's launchers roll the hand tasks out for max_path_length 200 steps (pen-binary-v0 included: its demonstrations
# hold 199 steps); a --demos build's BC half uses it, where the stand-in's uses the task's horizon.
AWAC_MAX_PATH_LENGTH = 200


def build_adroit(task_name: str, policy_path: Path | None = None, num_expert: int = 25, num_bc: int = 500,
                 bc_noise: float = 0.1, bc_steps: int = 3000, seed: int = 0, force: bool = False,
                 demos: str | None = None, bc_horizon: int | None = None) -> None:
    """The stand-in (demos None): DAPG expert rollouts + BC rollouts, as generated/{task}-v0. With `demos` (AWAC's
    human demonstrations, e.g. pen2_sparse.npy): those demonstrations + rollouts of a BC policy trained on them, as
    generated/{task}-human-v0 (the thesis's data, its BC half rebuilt)."""
    import gymnasium as gym

    task = data.get_task(task_name)
    if demos is None:
        policy_path = policy_path or DAPG_DIR / f"{task_name.split('-')[0]}-v0.pickle"
        expert = DapgPolicy(Path(policy_path))
        env = data.TaskEnv(task, "minari", train=False, horizon=bc_horizon)
    else:
        try:
            expert_eps = human_demo_episodes(demos)
        except data.DatasetError as e:
            refuse(f"--demos {demos}: {e}")
        num_expert = len(expert_eps)
        env = data.TaskEnv(task, "minari", train=False, horizon=bc_horizon or AWAC_MAX_PATH_LENGTH)
    rng = np.random.default_rng(seed)
    t0 = time.time()
    if demos is None:
        expert_eps = [adroit_rollout(env, expert.mean_action, rng, expert.std) for _ in range(num_expert)]
    obs = np.concatenate([ep["observations"][:-1] for ep in expert_eps])
    act = np.concatenate([ep["actions"] for ep in expert_eps])
    bc_policy = train_bc(obs, act, bc_steps, seed)
    bc_eps = [adroit_rollout(env, bc_policy, rng, bc_noise) for _ in range(num_bc)]
    env.close()
    expert_success = np.mean([ep["infos"]["success"].any() for ep in expert_eps])
    bc_success = np.mean([ep["infos"]["success"].any() for ep in bc_eps])
    episodes = expert_eps + bc_eps
    space = gym.spaces.Box(-np.inf, np.inf, (task.obs_dim,), np.float32)
    if demos is None:
        dataset_id = task.default_dataset
        description = (f"{task_name}: {num_expert} DAPG expert episodes (noise = policy std) + {num_bc} BC rollouts "
                       f"(noise {bc_noise}), binary rewards, seed {seed}")
    else:
        dataset_id = human_dataset_id(task_name)
        description = (f"{task_name}: the {num_expert} AWAC human demonstrations of {Path(demos).name} + {num_bc} "
                       f"rollouts of a BC policy trained on them ({bc_steps} steps; action noise {bc_noise}; "
                       f"{env.horizon} steps each), binary rewards, seed {seed}")
        stand_in = _stand_in_halves(task)  # read before the write: a --force build of another id leaves it alone
    write_minari(dataset_id, episodes, space, gym.spaces.Box(-1.0, 1.0, (task.action_dim,), np.float32),
                 description, force=force, env=env.env)
    n = sum(len(ep["actions"]) for ep in episodes)
    if demos is None:
        print(f"[make_dataset] {task.default_dataset}: expert part {num_expert} episodes, success {expert_success:.2f}; "
              f"BC part {num_bc} episodes, success {bc_success:.2f}; {n} transitions "
              f"before Cal-QL processing, built in {time.time() - t0:.0f}s")
        return
    print(f"[make_dataset] {dataset_id}: {n} transitions before Cal-QL processing, built in {time.time() - t0:.0f}s "
          f"-> {data.minari_root() / dataset_id}")
    print(_half_line("human demonstrations", expert_eps))
    print(_half_line("their BC rollouts", bc_eps))
    for name, half in stand_in:
        print(_half_line(name, half))
    if not stand_in:
        print(f"  (the stand-in {task.default_dataset} is not in {data.minari_root()}: build it with "
              f"python algos/make_dataset.py {task_name} for its lines)")


def human_dataset_id(task_name: str) -> str:
    """The Minari id of a --demos build: AWAC's human demonstrations + their BC rollouts (pass it as --dataset)."""
    return f"generated/{task_name}-human-v0"


def main(argv: list[str] | None = None) -> None:
    builders = [n for n, t in data.TASKS.items() if t.domain in ("pointmaze", "adroit")]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("task", help=f"one of: {', '.join(builders)}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true", help="replace an existing dataset of that id")
    p.add_argument("--num-transitions", type=int, default=None, help=f"PointMaze size (default {POINTMAZE_SIZES})")
    p.add_argument("--noise", type=float, default=0.5, help="PointMaze Gaussian action noise")
    p.add_argument("--degraded-fraction", type=float, default=0.33, help="PointMaze share of degraded episodes")
    p.add_argument("--policy-path", type=Path, default=None, help=f"DAPG policy pickle (default {DAPG_DIR}/<task>-v0.pickle)")
    p.add_argument("--num-expert", type=int, default=None, help="adroit: expert episodes (default 25; not with --demos)")
    p.add_argument("--demos", default=None, help="adroit: AWAC's human demonstrations (e.g. ../shared/data/awac/"
                   "pen2_sparse.npy): build generated/<task>-human-v0 from them and rollouts of a BC policy trained on "
                   "them, instead of the DAPG expert's stand-in")
    p.add_argument("--bc-horizon", type=int, default=None,
                   help=f"adroit: steps per rollout (default: the task's horizon; with --demos {AWAC_MAX_PATH_LENGTH}, "
                        "AWAC's max_path_length)")
    p.add_argument("--num-bc", type=int, default=500, help="adroit: BC-policy rollouts")
    p.add_argument("--bc-noise", type=float, default=0.1, help="adroit: Gaussian noise on the BC policy's actions")
    p.add_argument("--bc-steps", type=int, default=3000, help="adroit: BC training steps")
    args = p.parse_args(argv)
    domains = [("--seed", args.seed, 0 <= args.seed < 2**32, "a whole number in [0, 2^32)"),
               ("--num-transitions", args.num_transitions, args.num_transitions is None or args.num_transitions >= 1,
                "a whole number >= 1"),
               ("--noise", args.noise, math.isfinite(args.noise) and args.noise >= 0, "a finite number >= 0"),
               ("--degraded-fraction", args.degraded_fraction, 0 <= args.degraded_fraction <= 1, "in [0, 1]"),
               ("--num-expert", args.num_expert, args.num_expert is None or args.num_expert >= 1, "a whole number >= 1"),
               ("--num-bc", args.num_bc, args.num_bc >= 0, "a whole number >= 0"),
               ("--bc-noise", args.bc_noise, math.isfinite(args.bc_noise) and args.bc_noise >= 0, "a finite number >= 0"),
               ("--bc-steps", args.bc_steps, args.bc_steps >= 1, "a whole number >= 1"),
               ("--bc-horizon", args.bc_horizon, args.bc_horizon is None or args.bc_horizon >= 1, "a whole number >= 1")]
    for flag, value, ok, allowed in domains:  # before anything is read or written
        if not ok:
            refuse(f"{flag} {value}: must be {allowed}")
    # SIGTERM (a kill, Slurm) ends the build through its cleanup, as Ctrl-C does: no staging folder is left
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    if args.task not in builders:
        p.error(f"cannot build {args.task!r} here; buildable tasks: {', '.join(builders)}")
    dataset_id = human_dataset_id(args.task) if args.demos else data.get_task(args.task).default_dataset
    if (data.minari_root() / dataset_id / "data").exists() and not args.force:  # before the build, not after it
        refuse(f"{dataset_id} already exists in {data.minari_root()}; pass --force to rebuild it")
    if data.get_task(args.task).domain == "pointmaze":
        if args.demos is not None or args.bc_horizon is not None:
            p.error("--demos and --bc-horizon are for the adroit binary tasks")
        build_pointmaze(args.task, args.num_transitions, args.seed, args.noise, args.degraded_fraction, args.force)
    else:
        if args.demos is not None and (args.num_expert is not None or args.policy_path is not None):
            p.error("--demos takes the demonstrations from its file: --num-expert and --policy-path are for the "
                    "DAPG expert's stand-in")
        build_adroit(args.task, args.policy_path, 25 if args.num_expert is None else args.num_expert, args.num_bc,
                     args.bc_noise, args.bc_steps, args.seed, args.force, args.demos, args.bc_horizon)


if __name__ == "__main__":
    main()
