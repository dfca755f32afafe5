"""The task and dataset layer (algos/data.py, algos/make_dataset.py), all offline."""


import os

import h5py
import numpy as np
import pytest

import data
import make_dataset
from conftest import DAPG_DIR, SHARED, needs_dapg

SUCCESS_STEP = 3  # episode 0 of every recorded dataset succeeds at this step
STEPS = 6


def _stack(items):
    """Stack a list of (nested dict) observations along a new first axis."""
    if isinstance(items[0], dict):
        return {k: _stack([x[k] for x in items]) for k in items[0]}
    return np.stack(items)


def record_episodes(task_name: str, layout: str = "minari", seed: int = 0):
    """Two random-action episodes of the real env (raw gym observations); episode 0 is made to succeed
    at SUCCESS_STEP (the raw signal a success would give), episode 1 never succeeds."""
    task = data.get_task(task_name)
    env = data.TaskEnv(task, layout, train=False)
    env.env.action_space.seed(seed)
    episodes = []
    for e in range(2):
        obs, _ = env.env.reset(seed=seed + e)
        observations, actions, rewards, successes = [obs], [], [], [False]
        for t in range(STEPS):
            obs, _, _, _, _ = env.env.step(env.env.action_space.sample())
            success = e == 0 and t == SUCCESS_STEP
            observations.append(obs)
            actions.append(np.full(task.action_dim, 1.5))  # out of range: clipped on load
            rewards.append({"kitchen": 4.0 if success else 1.0, "adroit": 0.0 if success else -1.0}.get(task.domain, float(success)))
            successes.append(success)
            if success and task.domain != "adroit":  # goal and kitchen episodes end at success
                break
        n = len(actions)
        episodes.append(dict(observations=_stack(observations), actions=np.stack(actions).astype(np.float32),
                             rewards=np.asarray(rewards), terminations=np.array(successes[1:]) & (task.domain != "adroit"),
                             truncations=(np.arange(n) == n - 1) & ~np.array(successes[1:]),
                             infos={"success": np.array(successes)}))
    space = env.env.observation_space
    env.close()
    return episodes, space


def write_minari_for(task_name: str, dataset_id: str | None = None):
    import gymnasium as gym

    task = data.get_task(task_name)
    episodes, space = record_episodes(task_name)
    make_dataset.write_minari(dataset_id or task.default_dataset, episodes, space,
                              gym.spaces.Box(-1, 1, (task.action_dim,), np.float32), "test data")
    return episodes


def write_hdf5(path, task_name: str, layout: str = "d4rl", drop=()):
    task = data.get_task(task_name)
    episodes, _ = record_episodes(task_name, layout)
    cols = {k: [] for k in ("observations", "next_observations", "actions", "rewards", "terminals", "timeouts")}
    for ep in episodes:
        obs = data.map_observation(task, layout, ep["observations"])
        cols["observations"].append(obs[:-1])
        cols["next_observations"].append(obs[1:])
        cols["actions"].append(ep["actions"])
        cols["rewards"].append(ep["rewards"])
        cols["terminals"].append(ep["terminations"])
        cols["timeouts"].append(ep["truncations"])
    with h5py.File(path, "w") as f:
        for k, v in cols.items():
            if k not in drop:
                f[k] = np.concatenate(v)
    return episodes


def check_loaded(task_name: str, loaded: data.OfflineData, episodes, layout: str):
    task = data.get_task(task_name)
    env = data.make_env(task_name, loaded.layout)
    reset_obs = env.reset(seed=0)  # the recorded episode 0 started from this seed
    env.close()
    # shapes fit the real env, and the mapped reset observation has the dataset's layout
    assert loaded.observations.shape[1] == env.observation_dim == reset_obs.shape[0]
    assert loaded.next_observations.shape == loaded.observations.shape
    assert loaded.actions.shape[1] == env.action_dim == task.action_dim
    np.testing.assert_allclose(loaded.observations[0], reset_obs, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(loaded.next_observations[0], loaded.observations[1], rtol=1e-6)
    assert np.abs(loaded.actions).max() <= data.ACTION_CLIP
    # train rewards and terminals (protocol §2): episode 0 succeeds at SUCCESS_STEP
    fail, win = {"kitchen": (-3.0, 0.0), "adroit": (-5.0, 5.0)}.get(task.domain, (-5.0, 5.0))
    ep0 = loaded.rewards[: SUCCESS_STEP + 1]
    np.testing.assert_array_equal(ep0, [fail] * SUCCESS_STEP + [win])
    np.testing.assert_array_equal(loaded.terminals[: SUCCESS_STEP + 1], [0] * SUCCESS_STEP + [1])
    assert loaded.trajectory_ends[SUCCESS_STEP]
    if task.domain == "adroit":  # Cal-QL processing: the never-succeeding episode 1 is dropped
        assert len(loaded) == SUCCESS_STEP + 1
    else:
        assert len(loaded) == SUCCESS_STEP + 1 + STEPS
        assert loaded.terminals.sum() == 1 and loaded.trajectory_ends.sum() == 2
        assert loaded.rewards[-1] == fail


@pytest.mark.parametrize("task_name", list(data.TASKS))
def test_every_task_loads_its_source_format(task_name, tmp_path):
    task = data.get_task(task_name)
    if task.default_dataset.endswith(".hdf5"):
        path = tmp_path / task.default_dataset
        episodes = write_hdf5(path, task_name)
        loaded = data.load_dataset(task_name, str(path))
        assert loaded.layout == "d4rl"
    else:
        episodes = write_minari_for(task_name)
        loaded = data.load_dataset(task_name)
        assert loaded.layout == "minari"
    check_loaded(task_name, loaded, episodes, loaded.layout)
    # the success metric: kitchen counts the last step's tasks, the others any success
    if task.domain == "kitchen":
        assert data.episode_success(task_name, [0.5, 1.0, 0.25]) == 0.25
    else:
        assert data.episode_success(task_name, [0.0, 1.0, 0.0]) == 1.0
        assert data.episode_success(task_name, [0.0, 0.0]) == 0.0


@pytest.mark.parametrize("task_name", ["kitchen-mixed", "antmaze-large-diverse"])
def test_d4rl_hdf5_layout(task_name, tmp_path):
    path = tmp_path / "d.hdf5"
    episodes = write_hdf5(path, task_name, drop=("next_observations",))
    loaded = data.load_dataset(task_name, str(path))
    assert loaded.observations.shape[1] == {"kitchen-mixed": 60, "antmaze-large-diverse": 29}[task_name]
    env = data.make_env(task_name, "d4rl")
    np.testing.assert_allclose(loaded.observations[0], env.reset(seed=0), atol=1e-6)
    env.close()
    # without next_observations, the time-limit end of the last episode has no next row and is dropped
    assert len(loaded) == SUCCESS_STEP + STEPS


def test_kitchen_d4rl_layout_is_qpos_and_goal():
    task = data.get_task("kitchen-mixed")
    env = data.make_env("kitchen-mixed", "d4rl")
    obs = env.reset(seed=0)
    qpos = env.env.unwrapped.data.qpos
    np.testing.assert_allclose(obs[:9], qpos[:9], atol=0.05)  # robot joints (the env adds small noise)
    np.testing.assert_allclose(obs[9:30], qpos[9:30], atol=0.05)  # object joints
    goal = obs[30:]
    assert goal[22] == np.float32(-0.75) and goal[19] == 0.0  # microwave is a task of mixed, slide cabinet is not
    assert np.count_nonzero(data.kitchen_goal_vector(task)) > 0
    env.close()


@pytest.mark.parametrize("task_name", ["antmaze-large-diverse", "antmaze-ultra-diverse"])
def test_antmaze_d4rl_frame_is_a_translation(task_name):
    """The goal cell's centre maps onto D4RL's goal coordinates; the ant's body is left as it is."""
    task = data.get_task(task_name)
    env = data.make_env(task_name, "d4rl")
    obs = env.reset(seed=0)
    maze = env.env.unwrapped.maze
    (i_r, j_r), = data.maze_cells(task.maze, "r")
    (i_g, j_g), = data.maze_cells(task.maze, "g")
    height = len(task.maze)
    gym_goal_centre = maze.cell_rowcol_to_xy(np.array([height - 1 - i_g, j_g]))  # the maze is built row-reversed
    np.testing.assert_allclose(gym_goal_centre + data.d4rl_offset(task), [(j_g - j_r) * 4.0, (i_g - i_r) * 4.0])
    sim = env.env.unwrapped.data
    np.testing.assert_allclose(obs[:2], sim.qpos[:2] + data.d4rl_offset(task), atol=1e-5)
    np.testing.assert_allclose(obs[2:], np.concatenate([sim.qpos[2:15], sim.qvel[:14]]), atol=1e-5)
    assert np.linalg.norm(obs[:2]) < 1.5  # the start cell is D4RL's origin (plus the reset noise)
    env.close()


@pytest.mark.parametrize("task_name", ["pen-binary", "door-binary", "relocate-binary"])
def test_awac_npy(task_name, tmp_path):
    task = data.get_task(task_name)
    episodes, _ = record_episodes(task_name)
    trajs = []
    for k, ep in enumerate(episodes):
        obs = ep["observations"]
        states = [{"state_observation": o} for o in obs] if k == 0 else list(obs)  # demos store dicts
        trajs.append(dict(observations=states[:-1], next_observations=states[1:], actions=ep["actions"],
                          rewards=ep["rewards"], terminals=np.zeros(len(ep["actions"]), bool)))
    demos, bc = tmp_path / f"{task_name}2_sparse.npy", tmp_path / f"{task_name}_bc_sparse4.npy"
    np.save(demos, np.array(trajs[:1], dtype=object), allow_pickle=True)
    np.save(bc, np.array(trajs[1:], dtype=object), allow_pickle=True)
    loaded = data.load_dataset(task_name, f"{demos},{bc}")
    check_loaded(task_name, loaded, episodes, "minari")
    assert task.sparse_negative_reward == -5.0


def test_mc_returns_dense_sparse_and_never_succeeding():
    gamma = 0.9
    # dense: two trajectories, plain discounted sums, no bootstrap across the boundary
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    ends = np.array([False, False, True, False, True])
    np.testing.assert_allclose(data.mc_returns(rewards, ends, gamma), [1 + 0.9 * 2 + 0.81 * 3, 2 + 0.9 * 3, 3, 4 + 0.9 * 5, 5],
                               rtol=1e-6)
    # sparse with success: -5, -5, +5 (success)
    np.testing.assert_allclose(data.mc_returns([-5.0, -5.0, 5.0], [False, False, True], gamma, -5.0),
                               [-5 - 4.5 + 0.81 * 5, -5 + 4.5, 5], rtol=1e-6)
    # sparse never succeeding: r_neg / (1 - gamma) everywhere; the next trajectory is unaffected
    out = data.mc_returns([-5.0, -5.0, -5.0, 5.0], [False, False, True, True], gamma, -5.0)
    np.testing.assert_allclose(out, [-50.0, -50.0, -50.0, 5.0])


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError) as err:
        data.load_dataset("kitchen-mixd")
    assert "kitchen-mixd" in str(err.value) and all(name in str(err.value) for name in data.TASKS)


def test_missing_minari_dataset_fails_fast_and_explains(monkeypatch, minari_cache):
    import minari

    monkeypatch.setattr(data, "_network_reachable", lambda *a, **k: False)

    def download_dataset(*args, **kwargs):  # the ~20 s of retries that the network check is there to skip
        raise AssertionError("tried to download without a network")

    monkeypatch.setattr(minari, "download_dataset", download_dataset)
    with pytest.raises(data.DatasetError) as err:
        data.load_dataset("kitchen-mixed")
    msg = str(err.value)
    assert "D4RL/kitchen/mixed-v2" in msg and str(minari_cache) in msg
    assert "minari download D4RL/kitchen/mixed-v2" in msg
    assert "--dataset PATH.hdf5" in msg
    with pytest.raises(data.DatasetError) as err:
        data.load_dataset("door-binary")
    assert "python algos/make_dataset.py door-binary" in str(err.value) and ".npy" in str(err.value)


def test_network_check_is_one_connection_with_a_timeout(monkeypatch):
    """One socket connection bounded by its timeout (3 s), not the hf client's retries; measured without a clock."""
    import socket

    tried = []

    def create_connection(address, timeout=None):
        tried.append((address, timeout))
        raise OSError("network unreachable")

    monkeypatch.setattr(socket, "create_connection", create_connection)
    assert data._network_reachable("huggingface.co", timeout=3.0) is False
    assert tried == [(("huggingface.co", 443), 3.0)]


def test_hdf5_missing_key_and_wrong_shape(tmp_path):
    path = tmp_path / "bad.hdf5"
    write_hdf5(path, "antmaze-large-diverse", drop=("timeouts",))
    with pytest.raises(data.DatasetError, match="missing key 'timeouts'"):
        data.load_dataset("antmaze-large-diverse", str(path))
    # a 31-d (Minari layout) observation in a D4RL file: the key and both shapes are named
    write_hdf5(path, "antmaze-large-diverse", layout="minari")
    with pytest.raises(data.DatasetError) as err:
        data.load_dataset("antmaze-large-diverse", str(path))
    assert "'observations'" in str(err.value) and "(10, 31)" in str(err.value) and "(N, 29)" in str(err.value)
    with pytest.raises(data.DatasetError, match="does not exist"):
        data.load_dataset("antmaze-large-diverse", str(tmp_path / "nope.hdf5"))
    (tmp_path / "junk.hdf5").write_text("not hdf5")
    with pytest.raises(data.DatasetError, match="not a readable hdf5"):
        data.load_dataset("antmaze-large-diverse", str(tmp_path / "junk.hdf5"))


@pytest.mark.parametrize("key", ["observations", "actions", "rewards"])
def test_non_finite_values_are_refused_naming_the_key_and_row(tmp_path, key):
    path = tmp_path / "nan.hdf5"
    write_hdf5(path, "antmaze-large-diverse")
    with h5py.File(path, "r+") as f:
        column = f[key][...]
        column[3] = np.inf if key == "rewards" else np.nan
        f[key][...] = column
    with pytest.raises(data.DatasetError) as err:
        data.load_dataset("antmaze-large-diverse", str(path))
    message = str(err.value)
    assert str(path) in message and f"key {key!r}" in message and "non-finite" in message and "row 3" in message


def test_an_empty_hdf5_and_an_npy_of_the_wrong_kind_are_refused(tmp_path):
    path = tmp_path / "empty.hdf5"
    write_hdf5(path, "antmaze-large-diverse")
    with h5py.File(path, "r+") as f:
        for key in list(f.keys()):
            if isinstance(f[key], h5py.Dataset):
                shape = f[key].shape
                del f[key]
                f.create_dataset(key, shape=(0, *shape[1:]))
    with pytest.raises(data.DatasetError, match="'observations' has no rows: the file holds no transitions"):
        data.load_dataset("antmaze-large-diverse", str(path))
    for name, content, says in [("dict", dict(observations=np.zeros((2, 39))), "holds one dict, not a non-empty list"),
                                ("empty", [], r"holds a \(0,\) array"),
                                ("arrays", [np.zeros(3)], "trajectory 0 is a ndarray, not a dict")]:
        npy = tmp_path / f"{name}.npy"
        np.save(npy, np.array(content, dtype=object) if name != "arrays" else np.array(content + [None], dtype=object)[:1],
                allow_pickle=True)
        with pytest.raises(data.DatasetError, match=says):
            data.load_dataset("door-binary", str(npy))


def test_awac_missing_key(tmp_path):
    path = tmp_path / "x.npy"
    np.save(path, np.array([dict(observations=np.zeros((2, 39)), actions=np.zeros((2, 28)))], dtype=object),
            allow_pickle=True)
    with pytest.raises(data.DatasetError, match="missing key 'next_observations'"):
        data.load_dataset("door-binary", str(path))


def _awac_demo(path, rewards, steps=6):
    """One AWAC-format demonstration as pen2_sparse.npy stores it: per-step dicts, `steps` steps, the given rewards."""
    obs = np.random.default_rng(3).normal(size=(steps + 1, 45))
    states = [{"observation": o, "state_observation": o} for o in obs]
    traj = dict(observations=states[:-1], next_observations=states[1:], actions=np.zeros((steps, 24)),
                rewards=np.asarray(rewards, dtype=np.float64), terminals=np.zeros(steps))
    np.save(path, np.array([traj], dtype=object), allow_pickle=True)
    return obs


def test_awac_one_reward_more_than_steps_is_read_as_wsrl_reads_it(tmp_path):
    """AWAC's real demonstration files hold steps + 1 rewards; WSRL keeps the first `steps` of them
    (wsrl/envs/adroit_binary_dataset.py, `rewards[:N]`). Dropping the first instead would keep 6 rows here, its
    successes one step earlier."""
    path = tmp_path / "pen2_sparse.npy"
    obs = _awac_demo(path, [-1, -1, -1, -1, 0, -1, 0])  # 6 steps, 7 rewards: the last success is the extra reward
    loaded = data.load_dataset("pen-binary", str(path))
    assert len(loaded) == 5  # cut after step 4, the last success of rewards[:6]
    np.testing.assert_array_equal(loaded.terminals, [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(loaded.observations, obs[:5].astype(np.float32))
    np.testing.assert_array_equal(loaded.next_observations, obs[1:6].astype(np.float32))
    for rewards, held in (([-1] * 5 + [0] * 3, "rewards 8"), ([-1, -1, 0, -1, 0], "rewards 5")):  # any other count
        _awac_demo(path, rewards)
        with pytest.raises(data.DatasetError) as err:
            data.load_dataset("pen-binary", str(path))
        assert "trajectory 0: its keys disagree" in str(err.value) and held in str(err.value), str(err.value)
        assert "\n" not in str(err.value)


AWAC_PEN = SHARED / "data" / "awac" / "pen2_sparse.npy"


@pytest.mark.skipif(not AWAC_PEN.exists(), reason=f"needs AWAC's pen demonstrations {AWAC_PEN} (the project's shared/ "
                                                   "folder; not in a user's clone)")
def test_awac_pen_demonstrations_load(capsys):
    """The thesis's own pen data: 25 human demonstrations of 199 steps (200 rewards each), 17 of them reaching a
    success; Cal-QL's processing keeps those 17, each up to its last success: 2,939 of the 4,975 rows."""
    raw = np.load(AWAC_PEN, allow_pickle=True)
    assert len(raw) == 25 and {len(t["actions"]) for t in raw} == {199} and {len(t["rewards"]) for t in raw} == {200}
    loaded = data.load_dataset("pen-binary", str(AWAC_PEN))
    jumps = np.any(loaded.next_observations[:-1] != loaded.observations[1:], axis=1)  # where one trajectory ends
    assert len(loaded) == 2939 and int(jumps.sum()) + 1 == 17 and loaded.trajectory_ends[:-1][jumps].all()
    assert loaded.success_fraction() == 1.0 and int(loaded.terminals.sum()) == int(sum(
        (np.asarray(t["rewards"][:199]) == 0)[:np.flatnonzero(np.asarray(t["rewards"][:199]) == 0)[-1] + 1].sum()
        for t in raw if (np.asarray(t["rewards"][:199]) == 0).any()))
    assert "kept 2,939 of 4,975 rows and 17 of 25 trajectories" in capsys.readouterr().out


def test_minari_wrong_shape_names_key_and_shapes():
    write_minari_for("door-binary", dataset_id="generated/pen-binary-v0")  # 39-d door data for the 45-d pen task
    with pytest.raises(data.DatasetError) as err:
        data.load_dataset("pen-binary")
    assert "'observations'" in str(err.value) and "(N, 45)" in str(err.value) and ", 39)" in str(err.value)


def test_interrupted_build_writes_nothing(minari_cache, monkeypatch):
    def fail(*args, **kwargs):
        raise RuntimeError("interrupted")

    import minari

    monkeypatch.setattr(minari, "create_dataset_from_buffers", fail)
    with pytest.raises(RuntimeError):
        make_dataset.build_pointmaze("pointmaze-umaze", num_transitions=500)
    leftovers = [p for p in minari_cache.rglob("*") if p.is_file()]
    assert leftovers == [], leftovers


@pytest.mark.parametrize("task_name", ["pointmaze-umaze", "pointmaze-medium", "pointmaze-large"])
def test_pointmaze_noiseless_controller_reaches_goal(task_name):
    task = data.get_task(task_name)
    maze = tuple(r.replace("r", "0").replace("g", "0") for r in task.maze)
    env = data.TaskEnv(task, "minari", train=False)
    env.env.reset(seed=0)
    rng = np.random.default_rng(0)
    free = data.maze_cells(maze, "0")
    wins = 0
    for _ in range(20):
        start, goal = (free[k] for k in rng.choice(len(free), size=2, replace=False))
        wins += make_dataset.pointmaze_episode(env, maze, rng, start, goal, noise=0.0, degraded=False)["infos"]["success"].any()
    env.close()
    assert wins >= 18, f"{task_name}: {wins}/20"


def test_pointmaze_build_is_reproducible_and_has_failures():
    a, *_ = make_dataset.generate_pointmaze("pointmaze-medium", 4000, seed=3)
    b, *_ = make_dataset.generate_pointmaze("pointmaze-medium", 4000, seed=3)
    c, *_ = make_dataset.generate_pointmaze("pointmaze-medium", 4000, seed=4)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["actions"], y["actions"])
        np.testing.assert_array_equal(x["observations"]["observation"], y["observations"]["observation"])
    assert not np.array_equal(a[0]["actions"][:5], c[0]["actions"][:5])


def test_missing_pointmaze_dataset_is_built_on_first_use(monkeypatch):
    monkeypatch.setitem(make_dataset.POINTMAZE_SIZES, "pointmaze-umaze", 2000)
    loaded = data.load_dataset("pointmaze-umaze")
    assert len(loaded) >= 2000 and data.dataset_present(data.get_task("pointmaze-umaze"))
    assert 0.0 < loaded.success_fraction() < 1.0


@needs_dapg()
def test_dapg_policies_load_and_door_expert_succeeds():
    for name in ("door", "pen", "relocate", "hammer"):
        policy = make_dataset.DapgPolicy(DAPG_DIR / f"{name}-v0.pickle")
        assert policy.std.ndim == 1 and len(policy.layers) == 3
    policy = make_dataset.DapgPolicy(DAPG_DIR / "door-v0.pickle")
    env = data.make_env("door-binary", train=False)
    wins = 0
    for seed in range(10):
        obs, successes = env.reset(seed=seed), []
        for _ in range(env.horizon):
            obs, _, terminated, truncated, info = env.step(policy.mean_action(obs))
            successes.append(info["success"])
            if terminated or truncated:
                break
        wins += data.episode_success("door-binary", successes)
    env.close()
    assert wins >= 8, wins


@needs_dapg()
def test_tiny_adroit_build_loads():
    make_dataset.build_adroit("door-binary", num_expert=2, num_bc=2, bc_steps=50)
    loaded = data.load_dataset("door-binary")
    assert loaded.observations.shape[1] == 39 and loaded.terminals.sum() > 0


def test_missing_dapg_policy_says_so(tmp_path):
    with pytest.raises(SystemExit, match="not found"):
        make_dataset.DapgPolicy(tmp_path / "door-v0.pickle")


def test_data_cli_lists_twelve_tasks(capsys):
    data.main()
    out = capsys.readouterr().out
    assert sum(name in out for name in data.TASKS) == 12


def test_maze_start_and_goal_can_be_moved():
    env = data.make_env("pointmaze-medium", start_cell=(1, 1), goal_cell=(3, 4))
    obs = env.reset(seed=0)
    np.testing.assert_allclose(obs[4:], [0.5, 0.5], atol=0.26)  # the goal cell's centre, plus reset noise
    env.close()
    with pytest.raises(ValueError, match=r"cell \(0, 0\) is a wall.*free cells: \[\(1, 1\)"):
        data.make_env("pointmaze-medium", goal_cell=(0, 0))


def test_dataset_build_is_quiet_and_records_its_env(minari_cache):
    """A new user's first build used to print five Minari UserWarnings (author, code link, env spec, ...)."""
    import warnings

    import minari

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        make_dataset.build_pointmaze("pointmaze-umaze", num_transitions=600, seed=0)
    assert not [w for w in caught if issubclass(w.category, UserWarning)], [str(w.message) for w in caught]
    dataset = minari.load_dataset("generated/pointmaze-umaze-v0")
    assert dataset.spec.env_spec.id == "PointMaze_UMaze-v3"
    assert "make_dataset.py" in dataset.storage.metadata["code_permalink"]


# ---- make_dataset.py's bad inputs and interrupted builds (issue 68) ----
def _refused_build(argv, says, capsys):
    with pytest.raises(SystemExit) as refusal:
        make_dataset.main(argv)
    err = capsys.readouterr().err.strip()
    assert refusal.value.code == 2 and len(err.splitlines()) == 1 and says in err, err


def test_a_build_refuses_numbers_outside_their_domain_before_anything_is_written(minari_cache, capsys, tmp_path):
    make_dataset.build_pointmaze("pointmaze-umaze", num_transitions=500, seed=0)
    built = {p: p.read_bytes() for p in minari_cache.rglob("*") if p.is_file()}
    for argv, says in ((["--num-transitions", "-5", "--force"], "--num-transitions -5: must be a whole number >= 1"),
                       (["--noise", "nan", "--force"], "--noise nan: must be a finite number >= 0"),
                       (["--degraded-fraction", "2", "--force"], "--degraded-fraction 2.0: must be in [0, 1]"),
                       ([], "generated/pointmaze-umaze-v0 already exists")):
        _refused_build(["pointmaze-umaze", *argv], says, capsys)
    assert {p: p.read_bytes() for p in minari_cache.rglob("*") if p.is_file()} == built
    not_a_pickle = tmp_path / "policy.pickle"
    not_a_pickle.write_text("not a pickle")
    _refused_build(["door-binary", "--policy-path", str(not_a_pickle)], "not a DAPG policy pickle (UnpicklingError", capsys)
    _refused_build(["door-binary", "--policy-path", str(tmp_path / "none.pickle")], "none.pickle not found", capsys)


def test_a_killed_builds_staging_is_removed_and_a_running_ones_kept(minari_cache, monkeypatch, capsys):
    """SIGTERM during the write runs the cleanup (no staging folder left, exit 143); a folder a SIGKILL-ed build left
    is removed by the next build, which says so, while one whose build still holds its lock is kept."""
    import fcntl
    import signal

    import minari

    make_dataset.build_pointmaze("pointmaze-umaze", num_transitions=500, seed=0)
    stale, running = minari_cache / ".staging-killed", minari_cache / ".staging-running"
    for folder in (stale, running):
        folder.mkdir()
        (folder / "part.hdf5").write_bytes(b"half a dataset")
    held = open(running / "build.lock", "w")
    fcntl.flock(held, fcntl.LOCK_EX)
    create = minari.create_dataset_from_buffers

    def killed_mid_write(dataset_id, *args, **kwargs):
        create(dataset_id, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(minari, "create_dataset_from_buffers", killed_mid_write)
    before = signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(SystemExit) as stopped:
            make_dataset.main(["pointmaze-umaze", "--num-transitions", "500", "--force"])
    finally:
        signal.signal(signal.SIGTERM, before)
    assert stopped.value.code == 128 + signal.SIGTERM
    assert f"removed {stale}, left by a build that was killed" in capsys.readouterr().out
    assert sorted(p.name for p in minari_cache.glob(".staging-*")) == [".staging-running"]
    held.close()


def test_mujoco_warnings_write_no_log_file_into_the_current_folder(tmp_path, monkeypatch, capfd):
    """A NaN action makes MuJoCo warn; it goes to stderr, not to MUJOCO_LOG.TXT in the folder the run started in."""
    monkeypatch.chdir(tmp_path)
    env = data.make_env("pointmaze-umaze", train=False)
    env.reset(seed=0)
    env.step(np.full(env.action_dim, np.nan, dtype=np.float32))
    env.close()
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert "[mujoco] warning: Nan, Inf or huge value" in capfd.readouterr().err
