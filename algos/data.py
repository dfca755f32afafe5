"""Tasks and offline datasets: the one module every algorithm file in algos/ shares.

For a task name (protocol §2) and an optional dataset override it gives
  - `load_dataset`: the offline transitions as numpy arrays, with train rewards, terminals and the
    trajectory structure that Monte-Carlo returns need (`mc_returns`, Cal-QL, protocol §6);
  - `make_env`: the training or evaluation env, with the task's reward transform, termination rule,
    horizon and the mapping of the env's observation onto the dataset's layout;
  - `episode_success`: the task's success metric for one episode.

Dataset sources (`--dataset`): a Minari id (local cache, downloaded where the network allows), a
D4RL-format `.hdf5` file, or comma-separated AWAC-format `.npy` files (adroit binary tasks).

`python algos/data.py` lists the tasks, their default dataset and whether it is present locally.
"""

from __future__ import annotations

import atexit
import difflib
import os
import socket
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ACTION_CLIP = 1.0 - 1e-5  # protocol §2: data actions are clipped before log-probabilities are taken


class DatasetError(Exception):
    """A dataset that is missing, unreadable or does not fit its task; the message says how to fix it."""


# ---- tasks ----
@dataclass(frozen=True)
class Task:
    name: str
    domain: str  # "kitchen" | "antmaze" | "adroit" | "pointmaze"
    env_id: str
    horizon: int
    default_dataset: str
    obs_dim: int  # the agent's observation: Minari / AWAC layout
    action_dim: int
    d4rl_obs_dim: int | None = None  # the layout of D4RL-format hdf5 files (None: no such files)
    maze: tuple[str, ...] = ()  # maze rows ("1" wall, "0" free, "r" start, "g" goal), maze tasks only
    kitchen_tasks: tuple[str, ...] = ()

    @property
    def goal_task(self) -> bool:
        return self.domain in ("antmaze", "pointmaze")

    @property
    def reward_scale_bias(self) -> tuple[float, float]:
        """train reward = scale * raw + bias (protocol §2)."""
        return {"kitchen": (1.0, -4.0), "adroit": (10.0, 5.0)}.get(self.domain, (10.0, -5.0))

    @property
    def sparse_negative_reward(self) -> float | None:
        """The train reward of a step that is not a success, for sparse tasks (None: dense)."""
        if self.domain == "kitchen":
            return None
        scale, bias = self.reward_scale_bias
        return scale * (-1.0 if self.domain == "adroit" else 0.0) + bias

    def train_reward(self, raw: np.ndarray) -> np.ndarray:
        scale, bias = self.reward_scale_bias
        return (scale * np.asarray(raw, dtype=np.float32) + bias).astype(np.float32)


# Mazes in the row order of D4RL and gymnasium-robotics maps.py (row 0 at the top of the listing).
LARGE_MAZE = (
    "111111111111",
    "1r0001000001",
    "101101010101",
    "100000010001",
    "101111011101",
    "100101000001",
    "110101010111",
    "100100010g01",
    "111111111111",
)
ULTRA_MAZE = (  # protocol §7
    "1111111111111111",
    "1r00000010000001",
    "1011101010110101",
    "1011101000010101",
    "1000101101110101",
    "1010001000000001",
    "1000100010111011",
    "1010111010001011",
    "1000000010100001",
    "1101101000111101",
    "11010010100000g1",
    "1111111111111111",
)
POINT_UMAZE = ("11111", "1g001", "11101", "1r001", "11111")
POINT_MEDIUM = (
    "11111111",
    "1r011001",
    "10010001",
    "11000111",
    "10010001",
    "10100101",
    "100010g1",
    "11111111",
)
POINT_LARGE = (
    "111111111111",
    "1r0001000001",
    "101101010101",
    "100000010001",
    "101111011101",
    "100101000001",
    "110101010111",
    "1001000100g1",
    "111111111111",
)

_KITCHEN_MIXED = ("microwave", "kettle", "bottom burner", "light switch")
_KITCHEN_PARTIAL = ("microwave", "kettle", "light switch", "slide cabinet")


def _tasks() -> dict[str, Task]:
    tasks = [
        Task("kitchen-mixed", "kitchen", "FrankaKitchen-v1", 280, "D4RL/kitchen/mixed-v2", 59, 9, 60, kitchen_tasks=_KITCHEN_MIXED),
        Task("kitchen-partial", "kitchen", "FrankaKitchen-v1", 280, "D4RL/kitchen/partial-v2", 59, 9, 60, kitchen_tasks=_KITCHEN_PARTIAL),
        Task("kitchen-complete", "kitchen", "FrankaKitchen-v1", 280, "D4RL/kitchen/complete-v2", 59, 9, 60, kitchen_tasks=_KITCHEN_PARTIAL),
        Task("antmaze-large-diverse", "antmaze", "AntMaze_Large-v4", 1000, "D4RL/antmaze/large-diverse-v1", 31, 8, 29, maze=LARGE_MAZE),
        Task("antmaze-large-play", "antmaze", "AntMaze_Large-v4", 1000, "D4RL/antmaze/large-play-v1", 31, 8, 29, maze=LARGE_MAZE),
        # No public Minari dataset: a D4RL-format hdf5 must be given with --dataset.
        Task("antmaze-ultra-diverse", "antmaze", "AntMaze_Large-v4", 700, "antmaze-ultra-diverse-v0.hdf5", 31, 8, 29, maze=ULTRA_MAZE),
        Task("pen-binary", "adroit", "AdroitHandPenSparse-v1", 100, "generated/pen-binary-v0", 45, 24, 45),
        Task("door-binary", "adroit", "AdroitHandDoorSparse-v1", 200, "generated/door-binary-v0", 39, 28, 39),
        Task("relocate-binary", "adroit", "AdroitHandRelocateSparse-v1", 200, "generated/relocate-binary-v0", 39, 30, 39),
        Task("pointmaze-umaze", "pointmaze", "PointMaze_UMaze-v3", 300, "generated/pointmaze-umaze-v0", 6, 2, maze=POINT_UMAZE),
        Task("pointmaze-medium", "pointmaze", "PointMaze_Medium-v3", 600, "generated/pointmaze-medium-v0", 6, 2, maze=POINT_MEDIUM),
        Task("pointmaze-large", "pointmaze", "PointMaze_Large-v3", 800, "generated/pointmaze-large-v0", 6, 2, maze=POINT_LARGE),
    ]
    return {t.name: t for t in tasks}


TASKS = _tasks()


def unknown_task(name: str) -> str:
    """The refusal of a task name that is not one of the 12, with the closest names first."""
    close = difflib.get_close_matches(name, TASKS, n=1, cutoff=0.6)
    guess = f"did you mean {' or '.join(map(repr, close))}? " if close else ""
    return f"unknown task {name!r}; {guess}valid tasks: {', '.join(TASKS)}"


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(unknown_task(name))
    return TASKS[name]


# ---- environments ----
def maze_cells(maze: tuple[str, ...], symbol: str) -> list[tuple[int, int]]:
    return [(i, j) for i, row in enumerate(maze) for j, c in enumerate(row) if c == symbol]


def maze_map(maze: tuple[str, ...]) -> list[list]:
    """The gymnasium-robotics `maze_map` (ints for walls/free cells, "r"/"g" for start/goal)."""
    return [[c if c in "rg" else int(c) for c in row] for row in maze]


def d4rl_offset(task: Task) -> np.ndarray:
    """(x, y) to add to a gymnasium-robotics position to get D4RL's maze frame (protocol §2).

    D4RL puts cell (i, j) at ((j - j_r) * s, (i - i_r) * s); gymnasium-robotics, given the map with
    its rows reversed, puts it at ((j + 1/2) s - W s / 2, (i + 1/2) s - H s / 2). The difference is
    the constant s * ((W - 1) / 2 - j_r, (H - 1) / 2 - i_r), with s = 4 for the ant.
    """
    (i_r, j_r), = maze_cells(task.maze, "r")
    height, width = len(task.maze), len(task.maze[0])
    return 4.0 * np.array([(width - 1) / 2 - j_r, (height - 1) / 2 - i_r])


def kitchen_goal_vector(task: Task) -> np.ndarray:
    """D4RL's 30-d kitchen goal: the task elements' goal joint values at their qpos indices, else 0."""
    _gym()
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    goal = np.zeros(30)
    for element in task.kitchen_tasks:
        goal[OBS_ELEMENT_INDICES[element]] = OBS_ELEMENT_GOALS[element]
    return goal


def map_observation(task: Task, layout: str, obs) -> np.ndarray:
    """Map an env observation (or a Minari batch of them, [T, ...]) onto the dataset's layout.

    layout "minari": the gymnasium-robotics observation flattened in a fixed order;
    layout "d4rl":   the observation layout of the D4RL hdf5 files (kitchen 60-d, antmaze 29-d).
    """
    if task.domain == "adroit":
        return np.asarray(obs, dtype=np.float32)
    if task.domain == "kitchen":
        state = np.asarray(obs["observation"])  # robot qpos 9, robot qvel 9, object qpos 21, object qvel 20
        if layout == "minari":
            return state.astype(np.float32)
        goal = np.broadcast_to(kitchen_goal_vector(task), state.shape[:-1] + (30,))
        return np.concatenate([state[..., :9], state[..., 18:39], goal], axis=-1).astype(np.float32)
    body, xy, goal = (np.asarray(obs[k]) for k in ("observation", "achieved_goal", "desired_goal"))
    if layout == "d4rl":  # antmaze: x, y (D4RL frame) then the 27 body values
        return np.concatenate([xy + d4rl_offset(task), body], axis=-1).astype(np.float32)
    if task.domain == "pointmaze":
        return np.concatenate([body, goal], axis=-1).astype(np.float32)
    return np.concatenate([body, xy, goal], axis=-1).astype(np.float32)


def observation_dim(task: Task, layout: str) -> int:
    return task.d4rl_obs_dim if layout == "d4rl" else task.obs_dim


def _gym():
    import farama_notifications
    import gymnasium as gym

    # gymnasium-robotics prints a notice about the *Dense* adroit rewards at import; we use the sparse
    # envs and compute the reward from info["success"], so it does not apply here.
    farama_notifications.notifications.pop("gymnasium_robotics", None)
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym


class TaskEnv:
    """A gymnasium env with the task's rules on top (protocol §2).

    step() returns the mapped float32 observation, the train reward (training env) or the raw reward
    (evaluation env), `terminated` per the task's rule (success; kitchen: all 4 tasks solved now),
    `truncated` at the task's horizon, and info["success"]: 0/1, or for kitchen the fraction of the 4
    tasks solved now.
    """

    def __init__(self, task: Task, layout: str, train: bool, horizon: int | None = None,
                 start_cell: tuple[int, int] | None = None, goal_cell: tuple[int, int] | None = None):
        gym = _gym()
        kwargs: dict = {}
        if task.domain == "kitchen":
            kwargs = dict(tasks_to_complete=list(task.kitchen_tasks), remove_task_when_completed=False,
                          terminate_on_tasks_completed=False)
        elif task.goal_task:
            # A D4RL-format file lives in D4RL's frame: build the maze with its rows reversed, so the
            # two frames differ by a translation only (a y-flip would mirror the ant's body state).
            rows = with_start_and_goal(task.maze, start_cell, goal_cell)
            rows = rows[::-1] if layout == "d4rl" else rows
            kwargs = dict(maze_map=maze_map(rows), continuing_task=False, reward_type="sparse")
        self.task, self.layout, self.train = task, layout, train
        self.horizon = horizon or task.horizon
        self.env = gym.make(task.env_id, max_episode_steps=self.horizon, disable_env_checker=True, **kwargs)
        xml = getattr(self.env.unwrapped, "tmp_xml_file_path", None)
        if xml and os.path.exists(xml):  # gymnasium-robotics leaves one maze xml per make in the temp dir
            os.remove(xml)
        self.observation_dim = observation_dim(task, layout)
        self.action_dim = task.action_dim

    def reset(self, seed: int | None = None) -> np.ndarray:
        obs, _ = self.env.reset(seed=seed)
        if seed is not None:
            self.env.action_space.seed(seed)
        return map_observation(self.task, self.layout, obs)

    def step(self, action: np.ndarray):
        obs, reward, _, truncated, info = self.env.step(np.asarray(action, dtype=np.float64))
        if self.task.domain == "kitchen":
            raw = float(reward)  # number of the 4 tasks solved now
            success = raw / 4.0
            terminated = raw >= 4.0
        else:
            terminated = bool(info["success"])
            success = float(terminated)
            raw = success - 1.0 if self.task.domain == "adroit" else success
        reward = float(self.task.train_reward(raw)) if self.train else raw
        return map_observation(self.task, self.layout, obs), reward, terminated, bool(truncated), {"success": success}

    def run_episodes(self, policy, seeds: list[int]) -> list[tuple[float, float]]:
        """(success, raw return) of one episode per reset seed, one after the other; policy: obs [o] -> action [A]."""
        results = []
        for seed in seeds:
            obs, done, step_successes, total = self.reset(seed=seed), False, [], 0.0
            while not done:
                obs, reward, terminated, truncated, info = self.step(policy(obs))
                step_successes.append(info["success"])
                total += reward
                done = terminated or truncated
            results.append((episode_success(self.task.name, step_successes), total))
        return results

    def close(self):
        self.env.close()


def check_maze_cells(task_name: str, start_cell=None, goal_cell=None) -> None:
    """--maze-start / --maze-goal: a maze task's free cells, not the same one (ValueError saying what is wrong)."""
    if start_cell is None and goal_cell is None:
        return
    maze = get_task(task_name).maze
    if not maze:
        raise ValueError(f"task {task_name!r} has no maze (they apply to pointmaze and antmaze)")
    with_start_and_goal(maze, start_cell, goal_cell)  # each cell a free one
    start, goal = tuple(start_cell or maze_cells(maze, "r")[0]), tuple(goal_cell or maze_cells(maze, "g")[0])
    if start == goal:
        raise ValueError(f"start and goal on the same cell {start}: every episode would begin at its goal")


def with_start_and_goal(maze: tuple[str, ...], start_cell=None, goal_cell=None) -> tuple[str, ...]:
    """The maze with its start ("r") and/or goal ("g") cell moved to the given (row, column)."""
    rows = [list(r) for r in maze]
    for symbol, cell in (("r", start_cell), ("g", goal_cell)):
        if cell is None:
            continue
        i, j = cell
        if not (0 <= i < len(rows) and 0 <= j < len(rows[0])) or rows[i][j] == "1":
            free = maze_cells(maze, "0") + maze_cells(maze, "r") + maze_cells(maze, "g")
            raise ValueError(f"cell {tuple(cell)} is a wall or outside the maze; free cells: {sorted(free)}")
        rows = [["0" if c == symbol else c for c in r] for r in rows]
        rows[i][j] = symbol
    return tuple("".join(r) for r in rows)


def make_env(task_name: str, layout: str = "minari", *, train: bool = True, horizon: int | None = None,
             start_cell: tuple[int, int] | None = None, goal_cell: tuple[int, int] | None = None) -> TaskEnv:
    """The training env (train rewards) or, with train=False, the evaluation env (raw rewards).

    Maze tasks start and end in the task's fixed cells unless start_cell / goal_cell move them.
    """
    keep_mujoco_log_out_of_cwd()
    return TaskEnv(get_task(task_name), layout, train, horizon, start_cell, goal_cell)


def keep_mujoco_log_out_of_cwd() -> None:
    """MuJoCo's warnings (NaN controls, an unstable simulation) to stderr, one line each: without a handler MuJoCo
    appends them to MUJOCO_LOG.TXT in the current folder, the user's (or the repository, in tests)."""
    import mujoco

    mujoco.set_mju_user_warning(lambda message: print(f"[mujoco] warning: {message}", file=sys.stderr, flush=True))


def episode_success(task_name: str, step_successes: list[float]) -> float:
    """kitchen: tasks solved at the last step / 4; other tasks: 1 if any step succeeded."""
    if not step_successes:
        return 0.0
    if get_task(task_name).domain == "kitchen":
        return float(step_successes[-1])
    return float(max(step_successes))


def default_eval_envs(episodes: int, threads: int) -> int:
    """--eval-envs 0 (auto): one evaluation worker per core the run's torch threads leave free, at most one per
    episode; 1 (sequential, in the run's process) when no core is free."""
    spare = (os.cpu_count() or 1) - max(threads, 1)
    return max(1, min(episodes, spare))


def _eval_gym_env(task_name: str, layout: str, start_cell, goal_cell):
    """An evaluation TaskEnv as a gymnasium.Env, built inside a vector-env worker.

    The worker ignores SIGTERM, SIGUSR1 and SIGINT: a signal to the whole process group (scancel, kill -- -PGID,
    a terminal's Ctrl-C) is the run's to act on (SIGTERM / SIGUSR1: a checkpoint at its next safe point; SIGINT:
    the run stops), and the run closes its workers (VectorEvalEnv.close, at the latest at exit); a worker whose
    run is gone ends at its closed pipe."""
    import multiprocessing
    import signal

    if multiprocessing.parent_process() is not None:  # a worker: AsyncVectorEnv also builds one env in the run itself
        for signum in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT):
            signal.signal(signum, signal.SIG_IGN)
    gym = _gym()

    class EvalEnv(gym.Env):
        def __init__(self):
            self.inner = make_env(task_name, layout, train=False, start_cell=start_cell, goal_cell=goal_cell)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.inner.observation_dim,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (self.inner.action_dim,), np.float32)

        def reset(self, *, seed=None, options=None):
            return self.inner.reset(seed=seed), {}

        def step(self, action):
            return self.inner.step(action)

        def close(self):
            self.inner.close()

    return EvalEnv()


class VectorEvalEnv:
    """num_envs evaluation envs in subprocess workers (gymnasium's AsyncVectorEnv, autoreset off).

    run_episodes plays episode k from reset seed seeds[k] on whichever worker is free and asks the policy for
    one env's action at a time, so every episode meets exactly the arithmetic of a sequential evaluation: the
    per-episode results equal TaskEnv's, N workers just play N episodes at once.
    """

    def __init__(self, task_name: str, layout: str, num_envs: int, start_cell=None, goal_cell=None):
        import functools

        gym = _gym()
        self.task = get_task(task_name)
        self.num_envs = num_envs
        self.observation_dim, self.action_dim = observation_dim(self.task, layout), self.task.action_dim
        factory = functools.partial(_eval_gym_env, task_name, layout, start_cell, goal_cell)
        # spawn, not fork: the parent holds torch (and perhaps CUDA) state that a forked worker must not inherit
        self.envs = gym.vector.AsyncVectorEnv([factory] * num_envs, context="spawn", shared_memory=False,
                                              autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        # a run that ends by an exception closes its workers at exit, before multiprocessing's own exit handler
        # (registered earlier, so run later) would try to terminate them: they ignore SIGTERM
        atexit.register(self.close)

    def run_episodes(self, policy, seeds: list[int]) -> list[tuple[float, float]]:
        """(success, raw return) of one episode per seed; policy maps one observation [o] to one action [A]."""
        n = self.num_envs
        results: list = [None] * len(seeds)
        episode_of = [-1] * n  # the episode each worker plays (-1: idle)
        successes: list[list[float]] = [[] for _ in range(n)]
        returns = [0.0] * n
        next_episode = 0

        def start(mask):
            nonlocal next_episode
            reset_seeds = [None] * n
            for i in np.flatnonzero(mask):
                if next_episode < len(seeds):
                    episode_of[i], reset_seeds[i] = next_episode, seeds[next_episode]
                    successes[i], returns[i] = [], 0.0
                    next_episode += 1
                else:
                    episode_of[i] = -1
            return self.envs.reset(seed=reset_seeds, options={"reset_mask": np.asarray(mask, dtype=bool)})[0]

        obs = start(np.ones(n, dtype=bool))
        while any(e >= 0 for e in episode_of):
            actions = np.zeros((n, self.action_dim), dtype=np.float32)  # idle workers step with zeros, ignored
            for i in range(n):
                if episode_of[i] >= 0:
                    actions[i] = policy(obs[i])
            obs, rewards, terminated, truncated, info = self.envs.step(actions)
            finished = np.zeros(n, dtype=bool)
            for i in range(n):
                if episode_of[i] < 0:
                    continue
                successes[i].append(float(info["success"][i]))
                returns[i] += float(rewards[i])
                if terminated[i] or truncated[i]:
                    results[episode_of[i]] = (episode_success(self.task.name, successes[i]), returns[i])
                    finished[i] = True
            if finished.any():
                fresh = start(finished)
                obs = np.where(finished[:, None], fresh, obs)
        return results

    def close(self):
        atexit.unregister(self.close)
        self.envs.close()


def make_eval_env(task_name: str, layout: str, num_envs: int, start_cell=None, goal_cell=None):
    """The evaluation env: a TaskEnv (num_envs 1) or a VectorEvalEnv of num_envs workers."""
    if num_envs <= 1:
        return make_env(task_name, layout, train=False, start_cell=start_cell, goal_cell=goal_cell)
    return VectorEvalEnv(task_name, layout, num_envs, start_cell, goal_cell)


def make_envs(args, layout: str, threads: int):
    """A run's training env and evaluation env from its flags (args: an algorithm file's Args): --eval-envs workers,
    or default_eval_envs' for threads torch threads; one episode each at least, said in one line when capped."""
    maze = dict(start_cell=args.maze_start, goal_cell=args.maze_goal)
    workers = args.eval_envs or default_eval_envs(args.eval_episodes, threads)
    if workers > args.eval_episodes:
        print(f"[data] --eval-envs {workers}: {args.eval_episodes} workers, one per evaluation episode", flush=True)
        workers = args.eval_episodes
    return make_env(args.env, layout, train=True, **maze), make_eval_env(args.env, layout, workers, **maze)


# ---- offline data ----
@dataclass
class OfflineData:
    """Offline transitions; N rows, float32 unless noted."""

    observations: np.ndarray  # [N, obs_dim]
    actions: np.ndarray  # [N, act_dim], clipped to ±ACTION_CLIP
    rewards: np.ndarray  # [N] train reward (protocol §2)
    next_observations: np.ndarray  # [N, obs_dim]
    terminals: np.ndarray  # [N] 1.0 where the episode ended by success (never on a time limit)
    trajectory_ends: np.ndarray  # [N] bool: last transition of a trajectory (MC returns stop here)
    layout: str  # "minari" or "d4rl": how make_env must map observations
    source: str

    def __len__(self) -> int:
        return len(self.rewards)

    def success_fraction(self) -> float:
        """Fraction of trajectories that end in a success step."""
        return float(self.terminals[self.trajectory_ends].mean()) if len(self) else 0.0


def mc_returns(rewards: np.ndarray, trajectory_ends: np.ndarray, gamma: float,
               sparse_negative_reward: float | None = None) -> np.ndarray:
    """Discounted return-to-go of each step within its trajectory, no bootstrap (Cal-QL, protocol §6).

    A sparse-reward trajectory that never succeeds (every reward equals `sparse_negative_reward`)
    gets r_neg / (1 - gamma) at every step, the value of failing forever.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    ends = np.asarray(trajectory_ends, dtype=bool).copy()
    if len(ends):
        ends[-1] = True
    returns = np.zeros_like(rewards)
    end_idx = np.flatnonzero(ends)
    start = 0
    for end in end_idx:
        segment = rewards[start:end + 1]
        if sparse_negative_reward is not None and np.all(segment == sparse_negative_reward):
            returns[start:end + 1] = sparse_negative_reward / (1.0 - gamma)
        else:
            acc = 0.0
            for t in range(end, start - 1, -1):
                acc = rewards[t] + gamma * acc
                returns[t] = acc
        start = end + 1
    return returns.astype(np.float32)


def minari_root() -> Path:
    return Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")


def dataset_present(task: Task, dataset: str | None = None) -> bool:
    dataset = dataset or task.default_dataset
    if dataset.endswith((".hdf5", ".h5", ".npy")) or ".npy," in dataset:
        return all(Path(p).exists() for p in dataset.split(","))
    return (minari_root() / dataset / "data").exists()


def _network_reachable(host: str = "huggingface.co", timeout: float = 3.0) -> bool:
    try:
        socket.create_connection((host, 443), timeout=timeout).close()
        return True
    except OSError:
        return False


def _missing_minari_message(task: Task, dataset_id: str, why: str) -> str:
    generated = dataset_id.startswith("generated/")
    ways = [f"build it: python algos/make_dataset.py {task.name}"] if generated else [
        f"download it where there is a network (minari download {dataset_id}) and copy it to "
        f"{minari_root() / dataset_id} (or set MINARI_DATASETS_PATH)"]
    ways.append("give a local file: --dataset PATH.hdf5 (D4RL format)"
                + (" or --dataset demos.npy,bc.npy (AWAC format)" if task.domain == "adroit" else ""))
    if not generated and task.domain in ("adroit", "pointmaze"):
        ways.append(f"build one here: python algos/make_dataset.py {task.name}")
    return (f"Minari dataset {dataset_id!r} for task {task.name!r} is not in the local cache ({minari_root()}): "
            f"{why}; " + "; or ".join(ways))


def load_dataset(task_name: str, dataset: str | None = None) -> OfflineData:
    """The task's offline data from `dataset` (Minari id, .hdf5 path, or .npy paths; default per task)."""
    task = get_task(task_name)
    dataset = dataset or task.default_dataset
    refuse_non_regular(dataset)
    if Path(dataset).is_dir():
        raise DatasetError(f"--dataset {dataset}: a folder; give a D4RL-format .hdf5 file, AWAC-format .npy files or a "
                           f"Minari id (a dataset in a folder of Minari datasets: set MINARI_DATASETS_PATH to that folder)")
    if Path(dataset).is_file() and not dataset.endswith((".npy", ".hdf5", ".h5")):
        raise DatasetError(f"--dataset {dataset}: a file neither .hdf5 / .h5 (D4RL format) nor .npy (AWAC format)")
    if dataset.endswith(".npy") or ".npy," in dataset:
        if task.domain != "adroit":
            raise DatasetError(f"AWAC-format .npy files are for the adroit binary tasks, not {task.name!r}")
        paths = dataset.split(",")
        if "" in paths:
            raise DatasetError(f"--dataset {dataset}: holds an empty path (a comma too many?); give the .npy files "
                               "separated by single commas")
        resolved = [os.path.realpath(p) for p in paths]
        twice = next((p for p, r in zip(paths, resolved) if resolved.count(r) > 1), None)
        if twice is not None:
            raise DatasetError(f"--dataset {dataset}: names {twice} twice, which would count its transitions twice")
        for path in paths:
            refuse_non_regular(path)
        data = _load_awac(task, paths)
    elif dataset.endswith((".hdf5", ".h5")):
        data = _load_d4rl_hdf5(task, dataset)
    else:
        data = _load_minari(task, dataset)
    _check_fits(task, data)
    return data


def refuse_non_regular(path: str) -> None:
    """A path that exists but is neither a regular file nor a folder (a FIFO, a device: reading it would hang or never
    end) is refused."""
    if Path(path).exists() and not (Path(path).is_file() or Path(path).is_dir()):
        raise DatasetError(f"--dataset {path}: not a regular file (a FIFO, a device or a socket); give a dataset file "
                           "(copy it to one first)")


def refuse_stray_terminals(task: Task, source: str, terminals: np.ndarray, success: np.ndarray, rows: str,
                           offset: int = 0) -> None:
    """Terminals come only on success steps (never on a time limit): a terminal elsewhere would cut the data
    silently in Cal-QL's processing and bootstrap nothing from a state that goes on. Kitchen's terminals are the
    files' own (D4RL marks episode ends there) and are not checked."""
    if task.domain == "kitchen":
        return
    stray = np.asarray(terminals, dtype=bool) & ~np.asarray(success, dtype=bool)
    if stray.any():
        raise DatasetError(f"{source}: a terminal on a step that is not a success, first at row "
                           f"{offset + int(np.argmax(stray))} {rows} ({int(stray.sum()):,} such rows): terminals mark "
                           "success steps only; clear the others (a time limit is a timeout, not a terminal)")


def _load_minari(task: Task, dataset_id: str) -> OfflineData:
    import minari

    if not (minari_root() / dataset_id / "data").exists():
        if dataset_id.startswith("generated/pointmaze-") and dataset_id == task.default_dataset:
            import make_dataset  # a missing PointMaze dataset is built the first time a task needs it

            print(f"[data] {dataset_id} not found in {minari_root()}: building it now")
            make_dataset.build_pointmaze(task.name)
        elif dataset_id.startswith("generated/"):
            raise DatasetError(_missing_minari_message(task, dataset_id, "it is built locally, not downloaded"))
        elif not _network_reachable():
            raise DatasetError(_missing_minari_message(task, dataset_id, "no network to download it from"))
        else:
            try:
                minari.download_dataset(dataset_id)
            except Exception as e:  # unknown id on the server, interrupted download, ...
                raise DatasetError(_missing_minari_message(task, dataset_id, f"download failed ({e})")) from e
    try:
        ds = minari.load_dataset(dataset_id)
    except Exception as e:
        raise DatasetError(f"Minari dataset {dataset_id!r} at {minari_root() / dataset_id} cannot be read: {e}") from e
    parts, rows = [], 0
    for ep in ds.iterate_episodes():
        obs = map_observation(task, "minari", ep.observations)  # [T + 1, obs_dim]
        source = f"minari:{dataset_id}"
        rewards = numbers(source, "rewards", ep.rewards).reshape(-1)
        for key, arr in (("rewards", rewards), ("actions", numbers(source, "actions", ep.actions)),
                         ("observations", numbers(source, "observations", obs[:-1]))):
            refuse_non_finite(source, key, arr, "of the dataset's steps", rows)
        rows += len(rewards)
        if task.domain == "kitchen":
            raw = rewards
            success = rewards >= 4.0
        elif task.domain == "adroit":
            if "success" not in ep.infos:
                raise DatasetError(f"Minari dataset {dataset_id!r} has no infos['success'], which {task.name!r} needs "
                                   "for its binary reward")
            success = np.asarray(ep.infos["success"], dtype=bool)[1:]  # infos[t + 1] belongs to step t
            raw = success - 1.0
        else:
            success = (rewards > 0) | np.asarray(ep.infos.get("success", np.zeros(len(rewards) + 1)), dtype=bool)[1:]
            raw = success.astype(np.float64)
        refuse_stray_terminals(task, source, ep.terminations, success, "of the dataset's steps", rows - len(rewards))
        terminals = success | np.asarray(ep.terminations, dtype=bool)
        ends = np.asarray(ep.truncations, dtype=bool) | terminals
        parts.append((obs[:-1], np.asarray(ep.actions), raw, obs[1:], terminals, ends))
    if not parts:
        raise DatasetError(f"Minari dataset {dataset_id!r} holds no episodes")
    return _assemble(task, parts, "minari", f"minari:{dataset_id}")


def _load_d4rl_hdf5(task: Task, path: str) -> OfflineData:
    import h5py

    if not Path(path).exists():
        raise DatasetError(f"D4RL-format file {path!r} for task {task.name!r} does not exist; pass the file "
                           "with --dataset PATH.hdf5 (observations, actions, rewards, terminals, timeouts)")
    if task.d4rl_obs_dim is None:
        raise DatasetError(f"task {task.name!r} has no D4RL-format data; give a Minari id (python algos/data.py lists them)")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path!r} is not a readable hdf5 file: {e}") from e
    source = f"hdf5:{path}"
    try:
        with f:
            for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
                if key not in f:
                    raise DatasetError(f"{path}: missing key {key!r} (a D4RL-format file needs observations, actions, "
                                       f"rewards, terminals, timeouts; it has {sorted(f.keys())})")
            columns = {key: f[key][()] for key in ("observations", "actions", "rewards", "terminals", "timeouts",
                                                    "next_observations", "infos/goal_achieved") if key in f}
    except (OSError, RuntimeError, ValueError, TypeError, KeyError) as e:  # h5py's errors on a damaged file
        raise DatasetError(f"{path}: the hdf5 file cannot be read ({type(e).__name__}: {str(e)[:120]}): damaged or "
                           "cut short? copy it again") from None
    columns = {key: numbers(source, key, arr) for key, arr in columns.items()}
    obs, actions = columns["observations"], columns["actions"]
    if obs.ndim == 0 or len(obs) == 0:
        raise DatasetError(f"{path}: 'observations' has no rows: the file holds no transitions")
    n = len(obs)
    for key, arr in columns.items():
        if arr.ndim == 0 or len(arr) != n:
            raise DatasetError(f"{path}: key {key!r} has {arr.shape[0] if arr.ndim else 'no'} rows but 'observations' "
                               f"has {n}")
    next_obs = columns.get("next_observations")
    if next_obs is not None and next_obs.shape[1:] != obs.shape[1:]:
        raise DatasetError(f"{path}: 'next_observations' has shape {next_obs.shape}, 'observations' {obs.shape}: "
                           "each row needs the same width")
    for key in ("observations", "actions", "rewards", "next_observations"):
        if key in columns:
            refuse_non_finite(source, key, columns[key], "of the file")
    rewards = columns["rewards"].reshape(-1)
    terminals = columns["terminals"].astype(bool).reshape(-1)
    timeouts = columns["timeouts"].astype(bool).reshape(-1)
    goal_achieved = columns["infos/goal_achieved"].astype(bool) if "infos/goal_achieved" in columns else None
    if next_obs is None:  # D4RL files without next_observations: the next row, within an episode
        keep = np.ones(n, dtype=bool)
        keep[-1] = False
        keep &= ~timeouts | terminals
        next_obs = np.concatenate([obs[1:], obs[-1:]])
    else:
        keep = np.ones(n, dtype=bool)
    if task.domain == "kitchen":
        raw, success = rewards, rewards >= 4.0
    elif task.domain == "adroit":
        if goal_achieved is not None:
            success = goal_achieved.reshape(-1)
        elif np.isin(rewards, (-1.0, 0.0)).all():
            success = rewards == 0.0
        else:
            raise DatasetError(f"{path}: the adroit binary tasks need rewards in {{-1, 0}} or infos/goal_achieved")
        raw = success - 1.0
    else:
        success = rewards > 0
        raw = success.astype(np.float64)
    refuse_stray_terminals(task, source, terminals, success, "of the file")
    terminals = terminals | success
    ends = timeouts | terminals
    part = (obs, actions, raw, next_obs, terminals, ends)
    part = tuple(a[keep] for a in part)
    # A dropped row (a time-limit end without its next observation) closes the trajectory before it.
    dropped_next = np.concatenate([~keep[1:], [True]])[keep]
    part = part[:5] + (part[5] | dropped_next,)
    return _assemble(task, [part], "d4rl", f"hdf5:{path}")


def _load_awac(task: Task, paths: list[str]) -> OfflineData:
    parts = []
    for path in paths:
        if not Path(path).exists():
            raise DatasetError(f"AWAC-format file {path!r} for task {task.name!r} does not exist")
        for obs, actions, rewards, next_obs in awac_trajectories(path):
            success = rewards == 0.0  # AWAC binary rewards are -1 / 0
            parts.append((obs, actions, success - 1.0, next_obs, success, np.zeros_like(success)))
    return _assemble(task, parts, "minari", "awac:" + ",".join(paths))


def awac_trajectories(path: str) -> list[tuple[np.ndarray, ...]]:
    """(observations, actions, rewards, next_observations) of each trajectory of an AWAC-format .npy file, checked,
    before Cal-QL's processing (make_dataset.py's --demos build reads the demonstrations through it too)."""
    out = []
    try:
        trajectories = np.load(path, allow_pickle=True)
    except Exception as e:
        raise DatasetError(f"{path!r} is not a readable AWAC .npy file (a pickled list of trajectory dicts): {e}") from e
    if not (isinstance(trajectories, np.ndarray) and trajectories.ndim == 1 and len(trajectories)):
        held = f"a {trajectories.shape} array" if isinstance(trajectories, np.ndarray) else type(trajectories).__name__
        if isinstance(trajectories, np.ndarray) and trajectories.ndim == 0:
            held = f"one {type(trajectories.item()).__name__}"
        raise DatasetError(f"{path}: holds {held}, not a non-empty list of trajectory dicts (AWAC's format)")
    for k, traj in enumerate(trajectories):
        if not isinstance(traj, dict):
            raise DatasetError(f"{path}: trajectory {k} is a {type(traj).__name__}, not a dict (AWAC's format)")
        for key in ("observations", "next_observations", "actions", "rewards"):
            if key not in traj:
                raise DatasetError(f"{path}: trajectory {k} is missing key {key!r}")

        def states(key):  # demo observations may be per-step dicts holding state_observation
            try:
                seq = [s["state_observation"] if isinstance(s, dict) else s for s in traj[key]]
                return numbers(where, key, np.stack(seq) if len(seq) else np.zeros((0, 0)))
            except (KeyError, TypeError, ValueError) as e:
                raise DatasetError(f"{where}: key {key!r} is not a list of same-width state vectors ({e})") from None

        where = f"{path}: trajectory {k}"
        obs, next_obs = states("observations"), states("next_observations")
        actions = numbers(where, "actions", traj["actions"])
        rewards = numbers(where, "rewards", traj["rewards"]).reshape(-1)
        if len(rewards) == len(actions) + 1:
            # AWAC's demonstration files (pen2_sparse.npy, ...) hold one reward more than steps; WSRL keeps the
            # first one per step and drops the last (wsrl/envs/adroit_binary_dataset.py, lines 101-105, from
            # Cal-QL's JaxCQL/replay_buffer.py): rewards[t] stays with actions[t] and next_observations[t].
            rewards = rewards[:len(actions)]
        lengths = {"observations": len(obs), "next_observations": len(next_obs), "actions": len(actions),
                   "rewards": len(rewards)}
        if len(set(lengths.values())) > 1 or obs.shape[1:] != next_obs.shape[1:]:
            raise DatasetError(f"{where}: its keys disagree ({', '.join(f'{key} {n}' for key, n in lengths.items())} "
                               f"steps; widths {obs.shape[1:]} and {next_obs.shape[1:]}): every step needs one of each")
        for key, arr in (("observations", obs), ("next_observations", next_obs), ("actions", actions),
                         ("rewards", rewards)):
            refuse_non_finite(where.split(": ")[0], key, arr, f"of trajectory {k}")
        # within a trajectory each step starts where the last one ended; a shifted column breaks every link
        broken = int(np.any(next_obs[:-1] != obs[1:], axis=-1).sum()) if len(obs) > 1 else 0
        if broken > (len(obs) - 1) // 2:
            raise DatasetError(f"{where}: next_observations[t] differs from observations[t + 1] at {broken} of its "
                               f"{len(obs) - 1} steps: a column shifted against the others?")
        out.append((obs, actions, rewards, next_obs))
    return out


def _assemble(task: Task, parts: list[tuple], layout: str, source: str) -> OfflineData:
    """Concatenate trajectories; adroit gets Cal-QL's processing; everything gets checked shapes."""
    if task.domain == "adroit":
        trajectories = _split_trajectories(parts)  # pieces: they end at every success step too
        rows = sum(len(p[0]) for p in trajectories)
        # a piece that starts where the last one ended, at a success, continues its trajectory
        starts = [k == 0 or not (trajectories[k - 1][2][-1] == 0.0
                                 and np.array_equal(trajectories[k - 1][3][-1], trajectories[k][0][0]))
                  for k in range(len(trajectories))]
        trajectory_of = np.cumsum(starts) - 1
        processed = list(map(_calql_adroit_processing, trajectories))
        parts = [p for p in processed if p is not None]
        if not parts:
            raise DatasetError(f"{source}: no trajectory ever succeeds, so Cal-QL's processing leaves nothing")
        kept = sum(len(p[0]) for p in parts)
        if kept < 0.9 * rows:  # more than a small share dropped: said, so that a mislabelled file shows
            kept_trajectories = len({trajectory_of[k] for k, p in enumerate(processed) if p is not None})
            print(f"[data] {source}: Cal-QL's processing kept {kept:,} of {rows:,} rows and {kept_trajectories:,} of "
                  f"{trajectory_of[-1] + 1:,} trajectories (it drops the steps after a trajectory's last success, and "
                  "trajectories that never succeed)", flush=True)
    obs, actions, raw, next_obs, terminals, ends = (np.concatenate([np.asarray(p[i]) for p in parts]) for i in range(6))
    terminals = terminals.astype(bool)
    ends = ends.astype(bool) | terminals
    if len(obs) > 1:  # an observation jump between consecutive rows also separates trajectories
        ends[:-1] |= np.any(next_obs[:-1] != obs[1:], axis=-1)
    if len(ends):
        ends[-1] = True
    return OfflineData(
        observations=obs.astype(np.float32),
        actions=np.clip(actions, -ACTION_CLIP, ACTION_CLIP).astype(np.float32),
        rewards=task.train_reward(raw),
        next_observations=next_obs.astype(np.float32),
        terminals=terminals.astype(np.float32),
        trajectory_ends=ends,
        layout=layout,
        source=source,
    )


def _split_trajectories(parts: list[tuple]) -> list[tuple]:
    out = []
    for part in parts:
        ends = np.asarray(part[5], dtype=bool).copy()
        if len(ends):
            ends[-1] = True
        start = 0
        for end in np.flatnonzero(ends):
            out.append(tuple(np.asarray(a)[start:end + 1] for a in part))
            start = end + 1
    return out


def _calql_adroit_processing(traj: tuple) -> tuple | None:
    """Cal-QL: drop a trajectory that never succeeds, cut it after its last success, success = terminal."""
    obs, actions, raw, next_obs, _, _ = traj
    success = np.asarray(raw) == 0.0
    if not success.any():
        return None
    last = int(np.flatnonzero(success)[-1]) + 1
    ends = np.zeros(last, dtype=bool)
    ends[-1] = True
    return obs[:last], actions[:last], raw[:last], next_obs[:last], success[:last], ends


def _check_fits(task: Task, data: OfflineData) -> None:
    want_obs, want_act = observation_dim(task, data.layout), task.action_dim
    for key, arr, want in (("observations", data.observations, want_obs), ("next_observations", data.next_observations, want_obs),
                           ("actions", data.actions, want_act)):
        if arr.ndim != 2 or arr.shape[1] != want:
            raise DatasetError(f"{data.source}: key {key!r} has shape {arr.shape}, but task {task.name!r} "
                               f"({task.env_id}, {data.layout} layout) needs (N, {want})")


def numbers(source: str, key: str, arr) -> np.ndarray:
    """A column as float64 (booleans and integers too), or a one-line refusal of one that holds text or objects."""
    arr = np.asarray(arr)
    if arr.dtype.kind not in "biuf":
        raise DatasetError(f"{source}: key {key!r} holds {arr.dtype} values, not numbers")
    return arr.astype(np.float64)


def refuse_non_finite(source: str, key: str, arr: np.ndarray, rows: str, offset: int = 0) -> None:
    """A NaN or inf in the data would train until the first non-finite loss (and --resume would meet it again):
    refused, naming the source, the key and the first bad row (offset: the rows of arr's part before it)."""
    bad = ~np.isfinite(np.asarray(arr, dtype=np.float64).reshape(len(arr), -1)).all(1)
    if bad.any():
        raise DatasetError(f"{source}: key {key!r} holds a non-finite value (nan or inf), first at row "
                           f"{offset + int(np.argmax(bad))} {rows}: fix or drop those transitions")


# ---- command line ----
def main() -> None:
    print(f"Minari cache: {minari_root()}")
    print(f"{'task':24s} {'environment':30s} {'default dataset':34s} present")
    for task in TASKS.values():
        present = "yes" if dataset_present(task) else "no"
        print(f"{task.name:24s} {task.env_id:30s} {task.default_dataset:34s} {present}")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
