"""Bad input is refused in one line before anything loads: every numeric flag of every file (read from its Args, so
a new flag is covered without editing this test), the flags that must agree, checkpoints and run directories."""

import dataclasses
import importlib
import math
import subprocess
import sys
import typing

import pytest
import torch

import cql
import data
from conftest import ALGO_FILES, HANG_S, ROOT, tiny_args

# a value outside each domain (DOMAIN_TESTS keys, written on the flags' types)
BAD = {"int >= 2": 1, "int >= 1": 0, "int >= 0": -1, "> 0": 0.0, ">= 0": -1.0, "in [0, 1]": 1.5, "in (0, 1]": 0.0,
       "in (0, 1)": 1.0, "in [0, 1)": 1.0, "finite": math.nan, "int in [0, 2^32)": 2**32}


def numeric_fields(module):
    """Every int or float flag (tuples and Optionals of them too), from the types with their domains stripped."""
    hints = {name: str(hint) for name, hint in typing.get_type_hints(module.Args).items()}
    return {name: hint for name, hint in hints.items() if "int" in hint or "float" in hint}


def bad_value(module, name, allowed):
    value = BAD[allowed]
    if "tuple" in str(numeric_fields(module)[name]):  # one bad entry among good ones
        return (2, value) if name.startswith("maze") else (16, value)
    return value


@pytest.fixture
def no_dataset(monkeypatch):
    """A refusal must come before the dataset loads."""
    def load_dataset(*args, **kwargs):
        raise AssertionError("the dataset was loaded before the bad flag was refused")

    monkeypatch.setattr(data, "load_dataset", load_dataset)


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_every_numeric_flag_is_refused_outside_its_domain(algo, tmp_path, capsys, no_dataset):
    module = importlib.import_module(algo)
    assert set(module.flag_domains()) == set(numeric_fields(module)), "every numeric flag needs a domain on its type"
    for name, domain in module.flag_domains().items():
        value, allowed = bad_value(module, name, domain), module.DOMAIN_TESTS[domain][1]
        args = dataclasses.replace(tiny_args(module, tmp_path, name), **{name: value})
        with pytest.raises(SystemExit) as refused:
            module.main(args)
        err = capsys.readouterr().err.strip()
        assert refused.value.code == 2, (name, refused.value.code)
        assert len(err.splitlines()) == 1 and err.startswith(f"error: --{name.replace('_', '-')} "), (name, err)
        assert f"must be {allowed}" in err, err
        assert not (tmp_path / name).exists(), name  # and, by no_dataset, before the dataset loaded


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_a_maze_cell_that_is_a_wall_is_refused_before_the_data_loads(algo, tmp_path, capsys, no_dataset):
    module = importlib.import_module(algo)
    with pytest.raises(SystemExit) as refused:
        module.main(tiny_args(module, tmp_path, maze_goal=(0, 0)))
    err = capsys.readouterr().err.strip()
    assert refused.value.code == 2 and err.startswith("error: --maze-start / --maze-goal: cell (0, 0) is a wall"), err
    # a start on the goal's cell (or a goal on the start's): every episode would begin solved, success 1.00
    for cells in (dict(maze_start=(1, 1)), dict(maze_start=(3, 3), maze_goal=(3, 3))):
        with pytest.raises(SystemExit):
            module.main(tiny_args(module, tmp_path, **cells))
        assert "start and goal on the same cell (" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["tmp"]  # no run directory (tmp: this test's TMPDIR)


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_an_infinite_rate_or_weight_is_refused(algo, tmp_path, capsys, no_dataset):
    """inf passes "> 0" and ">= 0" as comparisons; a learning rate or loss weight of inf trains to a non-finite loss."""
    module = importlib.import_module(algo)
    for name, domain in module.flag_domains().items():
        if domain in ("> 0", ">= 0") and "tuple" not in str(numeric_fields(module)[name]):
            with pytest.raises(SystemExit) as refused:
                module.main(dataclasses.replace(tiny_args(module, tmp_path, name), **{name: math.inf}))
            err = capsys.readouterr().err.strip()
            assert refused.value.code == 2 and err == f"error: --{name.replace('_', '-')} inf: must be a finite number {domain}", err


@pytest.mark.parametrize("algo,overrides,says", [
    ("cql", dict(warmup_steps=5000, online_steps=100), "--warmup-steps 5000 exceeds --online-steps 100"),
    ("cql", dict(warmup_steps=0, online_steps=20, batch_size=32), "--online-steps 20 is below --batch-size 32"),
    ("anchor", dict(warmup_steps=500, online_steps=400), "--warmup-steps 500 exceeds"),
    ("wsrl", dict(online_batch_size=64, utd=3), "--online-batch-size 64: must split into --utd 3"),
    ("wsrl", dict(warmup_steps=10, online_steps=50, online_batch_size=64), "below --online-batch-size 64"),
    ("porl", dict(presample_steps=200, online_steps=100), "--presample-steps 200 exceeds --online-steps 100"),
    ("iql", dict(warmup_steps=130, online_steps=120), "--warmup-steps 130 exceeds"),
    ("sac", dict(warmup_steps=130, online_steps=120), "--warmup-steps 130 exceeds"),
])
def test_flags_that_cannot_go_together_are_refused(algo, overrides, says, tmp_path, capsys, no_dataset):
    module = importlib.import_module(algo)
    with pytest.raises(SystemExit) as refused:
        module.main(tiny_args(module, tmp_path, **overrides))
    err = capsys.readouterr().err.strip()
    assert refused.value.code == 2 and says in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_an_empty_hidden_size_list_is_refused(algo, tmp_path, capsys, no_dataset):
    module = importlib.import_module(algo)
    for name in ("critic_hidden", "actor_hidden"):
        with pytest.raises(SystemExit) as refused:
            module.main(tiny_args(module, tmp_path, name, **{name: ()}))
        err = capsys.readouterr().err.strip()
        assert refused.value.code == 2 and err == f"error: --{name.replace('_', '-')}: needs at least one value", err
        assert not (tmp_path / name).exists()


@pytest.mark.parametrize("algo", ALGO_FILES)
def test_a_device_that_is_not_there_is_refused_before_the_dataset(algo, tmp_path, capsys, no_dataset):
    module = importlib.import_module(algo)
    devices = {"nonsense": "not a device here"}
    if not torch.cuda.is_available():
        devices["cuda"] = "torch sees no CUDA device(s)"
    for device, says in devices.items():
        with pytest.raises(SystemExit) as refused:
            extra = {"wsrl": dict(online_batch_size=64), "porl": dict(presample_steps=60)}.get(algo, {})
            module.main(dataclasses.replace(tiny_args(module, tmp_path, device, **extra), device=device))
        err = capsys.readouterr().err.strip()
        assert refused.value.code == 2 and len(err.splitlines()) == 1 and err.startswith(f"error: --device {device}: ")
        assert says in err and not (tmp_path / device).exists(), err


def test_zero_where_it_means_something_is_accepted(tmp_path, no_dataset):
    """--online-steps 0 (offline only), --offline-eval-every 0, --beta0 0, warm-up = online steps: no refusal (the
    run gets as far as the dataset, which this test withholds)."""
    import anchor

    for module, overrides in ((cql, dict(online_steps=0)), (cql, dict(offline_eval_every=0)),
                              (anchor, dict(beta0=0.0)), (cql, dict(warmup_steps=120, online_steps=120))):
        with pytest.raises(AssertionError, match="the dataset was loaded"):
            module.main(tiny_args(module, tmp_path, **overrides))


def test_the_command_line_refuses_with_exit_status_2_and_no_run_directory(tmp_path):
    for algo, flags in (("cql", ["--batch-size", "0"]), ("anchor", ["--t-kl", "0"]), ("cql", ["--eval-episodes", "0"]),
                        ("cql", ["--offline-ratio", "1.5"]), ("cql", ["--utd", "0"])):
        run_dir = tmp_path / algo
        done = subprocess.run([sys.executable, str(ROOT / "algos" / f"{algo}.py"), *flags, "--run-dir", str(run_dir)],
                              capture_output=True, text=True, timeout=HANG_S)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1 and lines[0].startswith(f"error: {' '.join(flags)}: must be"), lines
        assert "Traceback" not in done.stderr and not run_dir.exists()


def test_checkpoints_and_run_directories_are_checked_for_what_they_are(pointmaze_data, tmp_path):
    import anchor
    import iql
    import wsrl

    source = cql.main(tiny_args(cql, tmp_path, "cql", online_steps=0))
    offline = source / "offline.pt"
    # a truncated copy: says so and which file, before the dataset loads
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(offline.read_bytes()[:1000])
    with pytest.raises(SystemExit, match=f"--load-offline {truncated}: not a checkpoint this torch can read"):
        anchor.main(tiny_args(anchor, tmp_path, "a", load_offline=str(truncated)))
    not_a_checkpoint = tmp_path / "config.pt"
    torch.save([1, 2, 3], not_a_checkpoint)
    with pytest.raises(SystemExit, match="not a checkpoint of algos/"):
        anchor.main(tiny_args(anchor, tmp_path, "b", load_offline=str(not_a_checkpoint)))
    torch.save({"agent": {}}, not_a_checkpoint)  # a hand-made one: nothing says what it fits
    with pytest.raises(SystemExit, match="not a checkpoint of algos/ \\(no 'agent' or no 'architecture' entry\\)"):
        cql.read_checkpoint(not_a_checkpoint, "--resume")
    # another algorithm's pretraining: refused by the files that cannot use it, naming those that can
    with pytest.raises(SystemExit, match=r"pretrained by cql.py, but iql.py starts from the pretraining of iql.py"):
        iql.main(tiny_args(iql, tmp_path, "c", load_offline=str(offline)))
    with pytest.raises(SystemExit, match=r"pretrained by cql.py, but wsrl.py starts from the pretraining of calql.py or wsrl.py"):
        wsrl.main(tiny_args(wsrl, tmp_path, "d", load_offline=str(offline), online_batch_size=64))
    iql_source = iql.main(tiny_args(iql, tmp_path, "iql", online_steps=0))
    with pytest.raises(SystemExit, match=r"pretrained by iql.py, but cql.py starts from the pretraining of cql.py or "):
        cql.main(tiny_args(cql, tmp_path, "e", load_offline=str(iql_source / "offline.pt")))
    assert not any((tmp_path / name).exists() for name in "abcde")
    # --resume of another file's run directory names the file that wrote it
    for module in (iql, anchor):
        with pytest.raises(SystemExit, match=f"no config.json there that a run of {module.ALGO}.py wrote \\(its algo: "
                                             "cql\\)$"):
            module.resolve_args(["--resume", str(source)])
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "config.json").write_text("{not json")
    with pytest.raises(SystemExit, match="no config.json there that a run of cql.py wrote$"):
        cql.resolve_args(["--resume", str(tmp_path / "broken")])
    # a truncated checkpoint.pt in a run directory
    (source / "checkpoint.pt").write_bytes((source / "checkpoint.pt").read_bytes()[:500])
    with pytest.raises(SystemExit, match="--resume .*checkpoint.pt: not a checkpoint this torch can read"):
        cql.main(cql.resolve_args(["--resume", str(source)]))


def test_more_eval_workers_than_episodes_are_capped(tmp_path, monkeypatch, capsys):
    """--eval-envs 64 with 2 episodes on 2 cores would spawn 64 workers for nothing (and hang the machine): 2."""
    import cql
    import data

    made = {}
    monkeypatch.setattr(data, "make_eval_env", lambda task, layout, workers, **maze: made.setdefault("workers", workers))
    args = dataclasses.replace(tiny_args(cql, tmp_path), eval_envs=64, eval_episodes=2)
    data.make_envs(args, "minari", 2)
    assert made["workers"] == 2 and "--eval-envs 64: 2 workers, one per evaluation episode" in capsys.readouterr().out
