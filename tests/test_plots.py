"""plots/metrics.py, tables.py and curves.py on synthetic run directories with known numbers."""

import json
import math
import re
import sys

import numpy as np
import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "plots"))
import curves  # noqa: E402
import metrics  # noqa: E402
import tables  # noqa: E402

# online success at steps 0, 100, ..., 800 of an 800-step online phase: the thesis's windows scale to
# early <= 200, late >= 700, final at 800, the 350K point at 700
CURVE = [0.8, 0.3, 0.5, 0.1, 0.6, 0.7, 0.4, 0.9, 0.7]


def write_run(path, algo="cql", env="pen-binary", seed=0, success=CURVE, online_steps=800, every=100, offline=(),
              wall_per_step=4.5, **config):
    path.mkdir(parents=True)
    pretraining = {} if algo == "sac" else {"offline_steps": 100}
    (path / "config.json").write_text(json.dumps({"algo": algo, "env": env, "seed": seed, "online_steps": online_steps,
                                                  "run_dir": str(path), "alpha_on": 1.0, **pretraining, **config}))
    rows = [f"offline,{s},{v},0,0" for s, v in offline]
    rows += [f"online,{k * every},{v},-1,{1000 + k * every * wall_per_step}" for k, v in enumerate(success)]
    (path / "evals.csv").write_text("phase,step,success_rate,return,wall_time\n" + "\n".join(rows) + "\n")
    return path


def test_every_metric_equals_its_hand_computed_value(tmp_path):
    m = metrics.run_metrics(metrics.read_run(write_run(tmp_path / "r")))
    assert m["offline"] == 0.8
    assert m["cf_early"] == pytest.approx(0.8 - 0.3)  # min over steps 0..200
    assert m["cf_all"] == pytest.approx(0.8 - 0.1)  # min over the whole run
    assert m["asymptotic"] == pytest.approx((0.9 + 0.7) / 2)  # steps 700 and 800
    assert (m["final"], m["final_350"]) == (0.7, 0.9)
    assert m["hours"] == pytest.approx(800 * 4.5 / 3600)


def test_an_unfinished_run_has_no_final_numbers_but_keeps_its_early_window(tmp_path):
    run = metrics.read_run(write_run(tmp_path / "r", success=CURVE[:4]))  # stopped at step 300
    m = metrics.run_metrics(run)
    assert not run.finished and m["cf_early"] == pytest.approx(0.5)
    assert all(math.isnan(m[k]) for k in ("cf_all", "asymptotic", "final", "final_350", "hours"))
    early = metrics.run_metrics(metrics.read_run(write_run(tmp_path / "r2", success=CURVE[:2])))
    assert math.isnan(early["cf_early"])  # has not reached the end of the early window


def test_the_thesis_absolute_windows_on_a_100k_run(tmp_path):
    # 100K online steps evaluated every 12.5K: scaled, F.5's window is 0-25K (steps 0, 12.5K, 25K); at the thesis's
    # absolute steps it is the whole run, and the 400K / 350K points are not reached
    curve = [0.8, 0.7, 0.6, 0.2, 0.5, 0.1, 0.9, 0.4, 0.6]
    run = metrics.read_run(write_run(tmp_path / "r", success=curve, online_steps=100_000, every=12_500))
    scaled, thesis = metrics.run_metrics(run), metrics.run_metrics(run, "thesis")
    assert scaled["cf_early"] == pytest.approx(0.8 - 0.6) and thesis["cf_early"] == pytest.approx(0.8 - 0.1)
    assert scaled["final"] == scaled["end"] == thesis["end"] == 0.6
    assert all(math.isnan(thesis[k]) for k in ("cf_all", "asymptotic", "final", "final_350"))
    assert thesis["hours"] == scaled["hours"]
    text = tables.main([str(tmp_path / "r"), "--windows", "thesis"])
    assert "absolute online steps" in text.splitlines()[0]
    assert "| pen-binary | 0.70 ± 0.00 |" in text.split("**Table F.5")[1].split("**Table")[0]
    assert "| pen-binary | 0.60 ± 0.00 |" in text.split("**Table end")[1]
    assert "scaled from its 400K online steps to the runs' 100,000 (100K of 400K is 25,000" in tables.main([str(tmp_path / "r")])
    with pytest.raises(ValueError, match="windows"):
        metrics.run_metrics(run, "absolute")


@pytest.mark.parametrize("case,expected", [("missing", "not a directory"), ("no-config", "no config.json"),
                                           ("bad-json", "not valid JSON"), ("no-evals", "no evals.csv"),
                                           ("bad-evals", "malformed"), ("offline-only", "offline-only"),
                                           ("binary-evals", "evals.csv is not a CSV file")])
def test_a_directory_without_numbers_says_why(tmp_path, case, expected):
    d = tmp_path / case
    if case != "missing":
        d.mkdir()
    if case in ("bad-json",):
        (d / "config.json").write_text("{")
    if case in ("no-evals", "bad-evals", "offline-only", "binary-evals"):
        (d / "config.json").write_text(json.dumps({"algo": "cql", "env": "pen-binary",
                                                   "online_steps": 0 if case == "offline-only" else 800}))
    if case == "bad-evals":
        (d / "evals.csv").write_text("phase,step\nonline,zero\n")
    if case == "binary-evals":
        (d / "evals.csv").write_bytes(bytes(range(256)) * 4)
    if case == "offline-only":
        (d / "evals.csv").write_text("phase,step,success_rate,return,wall_time\nonline,0,0.5,0,0\n")
    with pytest.raises(metrics.RunError, match=expected):
        metrics.read_run(d)


def test_seed_summary_and_aggregates():
    s = metrics.seed_summary([0.2, 0.4, 0.6, float("nan")])
    assert s["n"] == 3 and s["mean"] == pytest.approx(0.4) and s["se"] == pytest.approx(0.2 / math.sqrt(3))
    assert 0.2 <= s["ci_low"] < 0.4 < s["ci_high"] <= 0.6
    assert metrics.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # the middle four of eight: 3, 4, 5, 6
    assert metrics.iqm([0, 0, 0, 1, 1, 100, 1, 1]) == pytest.approx(0.75)  # the 100 is cut: mean of 0, 1, 1, 1
    agg = metrics.aggregate({"a": [0.0, 0.2], "b": [1.0, 1.0]})
    assert agg["mean"] == pytest.approx(0.55) and agg["iqm"] == pytest.approx(0.6)  # middle of 0, .2, 1, 1
    # stratified: every bootstrap sample keeps both of b's 1.0s, so the mean can never fall below 0.5
    assert agg["mean_ci"][0] >= 0.5 - 1e-9 and agg["mean_ci"][1] <= 0.6 + 1e-9


def comparison(tmp_path):
    """Two tasks; cql 4 seeds (one with a flag the others predate), anchor with two settings (3 seeds and 1
    unfinished), sac missing a seed."""
    runs = []
    for task, lr in (("pen-binary", 3e-4), ("door-binary", 1e-4)):  # per-task presets differ: no column split
        for seed in range(3):
            runs.append(write_run(tmp_path / task / f"cql{seed}", "cql", task, seed, critic_lr=lr,
                                  success=[0.8, 0.6, 0.6, 0.6, 0.7, 0.7, 0.7, 0.7, 0.7 + 0.1 * seed]))
            runs.append(write_run(tmp_path / task / f"anchor{seed}", "anchor", task, seed, critic_lr=lr, t_kl=1600,
                                  success=[0.8, 0.8, 0.8, 0.8, 0.9, 0.9, 0.9, 0.9, 0.9]))
            if seed < 2:
                runs.append(write_run(tmp_path / task / f"sac{seed}", "sac", task, seed, success=[0.0] * 9))
        runs.append(write_run(tmp_path / task / "anchor-long", "anchor", task, 0, critic_lr=lr, t_kl=4000,
                              success=[0.8, 0.2, 0.2]))
        runs.append(write_run(tmp_path / task / "cql-newer", "cql", task, 3, critic_lr=lr, newer_flag=True,
                              success=[0.8, 0.6, 0.6, 0.6, 0.7, 0.7, 0.7, 0.7, 0.8]))  # a flag the others predate
    return runs


def test_tables_refuse_one_run_counted_twice_and_aggregate_over_the_tasks_every_column_has(tmp_path):
    runs = comparison(tmp_path)
    copy = write_run(tmp_path / "copy-of-cql0", "cql", "pen-binary", 0, critic_lr=3e-4)  # same settings, same seed
    with pytest.raises(SystemExit, match="the same settings and seed .*a cell would count one run twice"):
        tables.main([str(r) for r in runs + [copy]])
    full = tables.build([metrics.read_run(r) for r in runs + [runs[0]]])  # a directory named twice counts once
    assert full["cells"][("F.1", "pen-binary", "cql")]["n"] == 4 and full["common_tasks"] == ["door-binary", "pen-binary"]
    assert "‡" not in tables.markdown(full)
    # sac without door-binary: every column's aggregate is then over pen-binary alone, and the rows say so
    fewer = [r for r in runs if not (r.parent.name == "door-binary" and r.name in ("sac0", "sac1", "cql0", "cql1", "cql2"))]
    for seed in range(3):  # cql's door-binary runs unlike its pen-binary ones, so that an aggregate over both differs
        fewer.append(write_run(tmp_path / "door-binary" / f"cql{seed}-low", "cql", "door-binary", seed, critic_lr=1e-4,
                               success=[0.1] * 9))
    table = tables.build([metrics.read_run(r) for r in fewer])
    text = tables.markdown(table)
    assert "| the 1 of 2 tasks every column has ‡: mean [95% CI] |" in text
    assert "‡ aggregates over the tasks every column has (pen-binary); left out: door-binary" in text
    assert table["aggregates"][("F.1", "cql")]["mean"] == pytest.approx(table["cells"][("F.1", "pen-binary", "cql")]["mean"])


def test_two_datasets_are_two_columns_and_the_default_is_named(tmp_path):
    """config.json's dataset tells the stand-in (null: the task's default) from the thesis's data; a dataset file is
    compared by its name, not by the folder it was read from on one machine."""
    stand_in = write_run(tmp_path / "a" / "s0", dataset=None)
    human = write_run(tmp_path / "b" / "s0", dataset="generated/pen-binary-human-v0")
    named = write_run(tmp_path / "c" / "s0", dataset="generated/pen-binary-v0")  # the default, given by name
    labels = metrics.label_runs([metrics.read_run(r) for r in (stand_in, human, named)])
    assert labels[stand_in] == labels[named] == "cql dataset=generated/pen-binary-v0"
    assert labels[human] == "cql dataset=generated/pen-binary-human-v0"
    files = [write_run(tmp_path / f"d{k}" / "s0", seed=k, dataset=f"/machine{k}/data/pen2_sparse.npy") for k in (1, 2)]
    assert len(set(metrics.label_runs([metrics.read_run(r) for r in files]).values())) == 1


def test_the_noise_floor_is_what_sampling_alone_gives():
    """A policy that never changes, scored by fresh draws: E[S(0) - min S(t)] exactly, here beside a simulation and a
    case by hand (one episode per evaluation, two evaluations: p - p^2)."""
    rng = np.random.default_rng(0)
    draws = rng.binomial(20, 0.7, size=(100_000, 41)) / 20
    assert metrics.noise_floor(0.7, 20, 41) == pytest.approx((draws[:, 0] - draws.min(1)).mean(), abs=0.002)
    assert metrics.noise_floor(0.3, 1, 2) == pytest.approx(0.3 - 0.09)
    assert metrics.noise_floor(1.0, 20, 41) == 0.0 and math.isnan(metrics.noise_floor(0.5, None, 41))


def test_a_paired_difference_is_seed_by_seed_with_a_t_interval(tmp_path):
    a, b = {0: 0.1, 1: 0.2, 2: 0.3, 3: 0.9}, {0: 0.3, 1: 0.3, 2: 0.6}  # seed 3 has no partner: left out
    d = metrics.paired_difference(a, b)
    diffs = np.array([0.2, 0.1, 0.3])
    half = 4.302652729911275 * diffs.std(ddof=1) / math.sqrt(3)
    assert d["n"] == 3 and (d["above"], d["below"]) == (3, 0) and d["diff"] == pytest.approx(0.2)
    assert d["ci"] == pytest.approx((0.2 - half, 0.2 + half))
    runs = [write_run(tmp_path / f"{algo}{seed}", algo, seed=seed, success=[0.8, 0.8 - 0.1 * seed * (algo == "anchor"),
                                                                            *CURVE[2:]]) for algo in ("cql", "anchor")
            for seed in range(3)]
    text = tables.main([*map(str, runs), "--paired", "cql", "anchor"])
    assert "**Paired difference `anchor` − `cql`**" in text
    with pytest.raises(SystemExit, match="--paired: 'iql' is not a column"):
        tables.main([*map(str, runs), "--paired", "cql", "iql"])


def test_tables_columns_best_cells_and_flags(tmp_path, capsys):
    runs = comparison(tmp_path)
    text = tables.main([str(r) for r in runs] + ["-o", str(tmp_path / "out")])
    header = next(line for line in text.splitlines() if line.startswith("| task"))
    assert header == "| task | anchor t_kl=1600 | anchor t_kl=4000 † | cql | sac |"
    f1 = text.split("**Table F.1")[1].split("**Table")[0]
    pen = next(line for line in f1.splitlines() if line.startswith("| pen-binary"))
    # anchor t_kl=1600 ends at 0.9 on every seed: best and bold; cql 0.7/0.8/0.9/0.8 -> 0.80 ± 0.04; sac (n=2)
    assert pen == "| pen-binary | **0.90 ± 0.00** (n=3) | – | 0.80 ± 0.04 | 0.00 ± 0.00 (n=2) |"
    f5 = text.split("**Table F.5")[1].split("**Table")[0]
    pen = next(line for line in f5.splitlines() if line.startswith("| pen-binary"))
    # lowest failure is best: anchor t_kl=1600 never drops; the unfinished run's early window is complete
    # (steps 0-200), so it counts there; sac has no pretrained policy to lose (the thesis's "–")
    assert pen == "| pen-binary | **0.00 ± 0.00** (n=3) | 0.60 ± 0.00 (n=1) | 0.20 ± 0.00 | – |"
    assert "all tasks: IQM [95% CI]" in text and "† anchor t_kl=4000: unfinished" in text
    csv_text = (tmp_path / "out" / "tables.csv").read_text()
    assert "F.1,pen-binary,cql,4,0.8" in csv_text and (tmp_path / "out" / "tables.md").read_text() == text


def test_the_figure_has_a_panel_per_task_and_the_aggregate_with_a_line_per_column(tmp_path):
    runs = comparison(tmp_path)
    panels = curves.main([str(r) for r in runs] + ["-o", str(tmp_path / "c.png")])
    assert list(panels) == ["door-binary", "pen-binary", "all tasks (mean)"]
    for lines in panels.values():
        assert lines == ["anchor t_kl=1600 (3 seeds)", "anchor t_kl=4000 (1 seed)", "cql (4 seeds)", "sac (2 seeds)"]
    assert (tmp_path / "c.png").stat().st_size > 10_000


def test_offline_curves_come_from_the_loaded_offline_jobs(tmp_path):
    job = write_run(tmp_path / "off" / "s0", online_steps=0, success=[0.5], offline=[(100, 0.1), (200, 0.4)])
    runs = [write_run(tmp_path / f"r{k}", algo, load_offline=str(job / "offline.pt")) for k, algo in
            enumerate(["cql", "anchor"])]
    panels = curves.main([str(r) for r in runs] + ["-o", str(tmp_path / "c.png"), "--offline"])
    assert panels["pen-binary: offline phase"] == ["cql pretraining (1 seed)"]  # one job, counted once
    steps, success = curves.offline_curves([metrics.read_run(r) for r in runs])[("pen-binary", "cql pretraining")]
    assert steps.tolist() == [100, 200] and success.tolist() == [[0.1, 0.4]]


def test_both_kinds_of_starts_draw_a_dotted_fresh_curve_beside_each_fixed_one(tmp_path, monkeypatch):
    import matplotlib.axes

    drawn, plot = {}, matplotlib.axes.Axes.plot  # every line's points and style, by label

    def recording(ax, x, y, *rest, **keywords):
        drawn[keywords["label"]] = (list(y), keywords["linestyle"])
        return plot(ax, x, y, *rest, **keywords)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", recording)
    both = write_run(tmp_path / "both")  # fixed starts CURVE, fresh ones its reverse (evals.csv as --eval-starts both)
    lines = (both / "evals.csv").read_text().splitlines()
    rows = [f"{row},{v},-2" for row, v in zip(lines[1:], CURVE[::-1])]
    (both / "evals.csv").write_text("\n".join([lines[0] + ",fresh_success_rate,fresh_return", *rows]) + "\n")
    fixed_only = write_run(tmp_path / "fixed", algo="iql")
    panels = curves.main([str(both), str(fixed_only), str(tmp_path / "none"), "-o", str(tmp_path / "c.png"),
                          "--eval-starts", "both"])
    assert panels["pen-binary"] == ["cql (1 seed)", "cql fresh starts (1 seed)", "iql (1 seed)"]
    assert drawn["cql (1 seed)"] == (CURVE, "-") and drawn["cql fresh starts (1 seed)"] == (CURVE[::-1], ":")
    assert curves.main([str(both), "-o", str(tmp_path / "f.png"), "--eval-starts", "fresh"])["pen-binary"] == [
        "cql (1 seed)"]


def test_bootstrap_intervals_do_not_depend_on_numpy_global_rng():
    """rliable resamples a list of score arrays with np.random.choice: the interval must come from the seed alone
    (tables rebuilt from a clone print the committed intervals), and the global state must be given back."""
    x, y = np.array([[0.25], [0.45], [0.35]]), np.array([[0.35], [0.45], [0.30]])  # [runs, tasks]
    per_task = {"a": [0.1, 0.5, 0.3], "b": [0.9, 0.4]}
    results = []
    for global_seed in (1, 2):
        np.random.seed(global_seed)
        results.append((metrics.probability_of_improvement(x, y)["ci"], metrics.aggregate(per_task)["mean_ci"]))
        assert np.random.randint(1 << 30) == np.random.RandomState(global_seed).randint(1 << 30)  # state given back
    assert results[0] == results[1]


def test_iqm_is_rliables_to_the_last_bit():
    """metrics.iqm computes rliable's aggregate_iqm (scipy's trim_mean) itself, for speed: the same float."""
    from rliable import metrics as rlm

    rng = np.random.default_rng(0)
    for n in [*range(1, 40), 100, 257]:
        for scores in (rng.random(n), rng.integers(0, 21, n) / 20, rng.random((n, 3))):  # [runs] or [runs, tasks]
            assert metrics.iqm(scores) == float(rlm.aggregate_iqm(scores)), (n, scores)
    assert metrics.iqm(np.array([0.1, 0.9, 0.5, 0.2])) == pytest.approx(0.35)  # the middle two of four


def test_rliable_estimators_on_known_scores(tmp_path):
    better, worse = np.array([[0.9], [0.8], [0.7]]), np.array([[0.1], [0.2], [0.3]])  # [runs, tasks]
    assert metrics.probability_of_improvement(better, worse)["p"] == 1.0
    assert metrics.probability_of_improvement(worse, better)["p"] == 0.0
    assert metrics.probability_of_improvement(better, better)["p"] == 0.5
    assert metrics.aggregate({"a": [0.0, 0.2, 0.4], "b": [1.0]})["mean"] == pytest.approx(0.6)  # the task means' mean
    assert metrics.as_matrix({"a": [0.1, 0.2], "b": [0.3]}, ["a", "b"]) is None  # uneven runs: no matrix
    profile, band = metrics.performance_profile({"x": better}, np.array([0.0, 0.75, 1.0]))
    assert profile["x"] == pytest.approx([1.0, 2 / 3, 0.0]) and np.shape(band["x"]) == (2, 3)
    for seed, (a, c) in enumerate([(0.9, 0.2), (0.8, 0.3), (0.7, 0.1)]):  # anchor ends higher in every seed
        write_run(tmp_path / f"a{seed}", algo="anchor", seed=seed, success=CURVE[:-1] + [a])
        write_run(tmp_path / f"c{seed}", algo="cql", seed=seed, success=CURVE[:-1] + [c])
    text = tables.main([str(p) for p in sorted(tmp_path.glob("[ac]*"))])
    assert "| cql | 1.00 [1.00, 1.00] | 0.50" in text.split("Probability of improvement of `anchor`")[1]
    titles = curves.main([*map(str, sorted(tmp_path.glob("[ac]*"))), "-o", str(tmp_path / "c.png"), "--profile",
                          str(tmp_path / "p.png")])
    assert titles["profile"] == ["anchor", "cql"] and (tmp_path / "p.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="not a column"):
        tables.main([str(tmp_path / "a0"), "--reference", "ancho"])


def two_ensembles(tmp_path):
    """anchor at num_critics 2 (3 seeds, F.5 0.5 each) and 10 (2 seeds, F.5 0.2 and 0.4); cql at 2 only."""
    runs = []
    for seed in range(3):
        runs.append(write_run(tmp_path / f"anchor2-{seed}", "anchor", seed=seed, num_critics=2, t_kl=1600))
        runs.append(write_run(tmp_path / f"cql2-{seed}", "cql", seed=seed, num_critics=2))
    for seed, low in enumerate([0.6, 0.4]):
        runs.append(write_run(tmp_path / f"anchor10-{seed}", "anchor", seed=seed, num_critics=10, t_kl=1600,
                              success=[0.8, low, 0.7, 0.8, 0.8, 0.9, 0.9, 0.9, 1.0]))
    return [str(r) for r in runs]


def test_named_columns_come_first_and_a_factor_table_gives_each_columns_change(tmp_path):
    runs = two_ensembles(tmp_path)
    text = tables.main(runs + ["--factor", "num_critics", "--name", "cql", "CQL", "--name", "anchor", "ANCHOR", "-o",
                               str(tmp_path / "out")])
    header = next(line for line in text.splitlines() if line.startswith("| task"))
    assert header == "| task | CQL num_critics=2 | ANCHOR num_critics=2 | ANCHOR num_critics=10 |"  # as named, 2 < 10
    change = text.split("**Change with num_critics**")[1]
    row = next(line for line in change.splitlines() if line.startswith("| ANCHOR"))
    # F.5: 0.5 at 2 critics, (0.2 + 0.4) / 2 at 10; the bootstrap means of {0.2, 0.4} lie in [0.2, 0.4]
    assert row.startswith("| ANCHOR | pen-binary | 2 → 10 | 0.50 → 0.30: -0.20 [-0.30, -0.10] (n=3, 2) | "
                          "0.70 → 1.00: +0.30 [+0.30, +0.30] (n=3, 2) |")
    assert "| CQL |" not in change  # one level only: no change to give
    assert "change cf_early num_critics 2->10,pen-binary,ANCHOR,3/2,-0.2," in (tmp_path / "out" / "tables.csv").read_text()
    without = tables.main(runs)  # without the factor the setting splits the columns as any other
    assert "| task | anchor num_critics=10 | anchor num_critics=2 | cql |" in without and "Change with" not in without
    for argv, message in ((["--name", "anchr", "A"], "'anchr': no column has that label; the labels: anchor, cql"),
                          (["--name", "anchor", "A", "--name", "cql", "A"], "'A' is given to two columns"),
                          (["--factor", "num_critic"], "--factor num_critic: no run has that setting")):
        with pytest.raises(SystemExit, match=message):
            tables.main(runs + ["--factor", "num_critics"] * (argv[0] != "--factor") + argv)


def test_curves_in_groups_with_the_reference_in_every_row(tmp_path):
    runs = two_ensembles(tmp_path)
    named = ["--factor", "num_critics", "--name", "anchor", "ANCHOR", "--name", "cql", "CQL"]
    # "--group ANCHOR": the column its title names, every level; "CQL" in a group: its levels (one here)
    panels = curves.main(runs + ["-o", str(tmp_path / "g.png"), *named, "--group", "ANCHOR", "--group", "baselines",
                                 "CQL", "--reference", "ANCHOR num_critics=10"])
    assert panels == {"ANCHOR: pen-binary": ["ANCHOR num_critics=2 (3 seeds)", "ANCHOR num_critics=10 (2 seeds)"],
                      "baselines: pen-binary": ["CQL num_critics=2 (3 seeds)",
                                                "ANCHOR num_critics=10 (2 seeds) (reference)"]}
    assert (tmp_path / "g.png").stat().st_size > 10_000
    one = curves.main(runs + ["-o", str(tmp_path / "one.png"), *named, "--group", "tens", "ANCHOR num_critics=10"])
    assert one == {"tens: pen-binary": ["ANCHOR num_critics=10 (2 seeds)"]}  # a level by its column name
    for argv, message in ((["--group", "baselines", "SAC"], "'SAC' is not a column .*the columns: ANCHOR num_critics=2, "),
                          (["--group", "ANCHOR", "--reference", "ANCHOR"], "--reference 'ANCHOR' is not a column")):
        with pytest.raises(SystemExit, match=message):
            curves.main(runs + ["-o", str(tmp_path / "h.png"), *named, *argv])


def test_scalars_export_every_logged_point(tmp_path):
    import scalars
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(tmp_path))
    for step in range(0, 3000, 2):  # more points than TensorBoard's default sample of 1,000
        writer.add_scalar("anchor/kl", step / 1000, step)
        if step % 4 == 0:
            writer.add_scalar("anchor/beta", 1 - step / 3000, step)
    writer.close()
    (path,) = scalars.main([str(tmp_path), "--tags", "anchor/kl", "anchor/beta"])
    rows = path.read_text().splitlines()
    assert rows[0] == "step,anchor/kl,anchor/beta" and len(rows) == 1 + 1500
    assert rows[2] == "2,0.002," and rows[3] == "4,0.004,0.998667"
    with pytest.raises(SystemExit, match="no scalar anchor/klx"):
        scalars.main([str(tmp_path), "--tags", "anchor/klx"])


def test_curves_count_a_seed_once_as_tables_do(tmp_path):
    """A folder named twice is drawn once; a copy with the same settings and seed is refused, the same rule as the
    tables' (metrics.one_run_per_seed)."""
    runs = comparison(tmp_path)
    panels = curves.main([str(r) for r in runs + [runs[0]]] + ["-o", str(tmp_path / "c.png")])
    assert "cql (4 seeds)" in panels["pen-binary"]
    copy = write_run(tmp_path / "copy-of-cql0", "cql", "pen-binary", 0, critic_lr=3e-4)
    with pytest.raises(SystemExit, match="the same settings and seed .*a cell would count one run twice"):
        curves.main([str(r) for r in runs + [copy]] + ["-o", str(tmp_path / "d.png")])
    assert not (tmp_path / "d.png").exists()


@pytest.mark.parametrize("rows,says", [
    (["online,0,7.5,0,0", "online,100,0.5,0,1"], "outside [0, 1] or NaN"),
    (["online,0,-3,0,0", "online,100,0.5,0,1"], "outside [0, 1] or NaN"),
    (["online,0,inf,0,0", "online,100,0.5,0,1"], "outside [0, 1] or NaN"),
    (["online,0,nan,0,0", "online,100,0.5,0,1"], "outside [0, 1] or NaN"),
    (["online,0,0.5,0,0", "online,200,0.5,0,1", "online,100,0.5,0,2"], "online steps do not increase"),
    (["online,0,0.5,0,0", "online,0,0.5,0,1"], "online steps do not increase"),
    (["offline,500,0.5,0,0", "offline,500,0.5,0,0", "online,0,0.5,0,1"], "offline steps do not increase"),
    (["Online,0,0.5,0,0", "online,0,0.5,0,1"], "rows of phase 'Online'")])
def test_an_evals_csv_no_run_writes_is_skipped_with_the_reason(tmp_path, rows, says):
    d = write_run(tmp_path / "r")
    (d / "evals.csv").write_text("phase,step,success_rate,return,wall_time\n" + "\n".join(rows) + "\n")
    with pytest.raises(metrics.RunError, match=re.escape(says)):
        metrics.read_run(d)


def test_a_cell_with_fewer_seeds_than_its_column_elsewhere_is_marked(tmp_path):
    """cql has 3 seeds on pen and 1 on door, the only column: door's cell says (n=1) though its row has no more."""
    runs = [write_run(tmp_path / "pen" / f"s{s}", seed=s) for s in range(3)]
    runs.append(write_run(tmp_path / "door" / "s0", env="door-binary"))
    text = tables.markdown(tables.build([metrics.read_run(r) for r in runs]))
    f1 = text.split("**Table F.1")[1].split("**Table")[0]
    assert "| door-binary | 0.70 ± 0.00 (n=1) |" in f1 and "| pen-binary | 0.70 ± 0.00 |" in f1


def test_an_image_output_without_a_known_extension_is_refused_before_any_work(tmp_path, capsys):
    run = write_run(tmp_path / "r")
    for out in (tmp_path, tmp_path / "curves", tmp_path / "curves.partial"):
        with pytest.raises(SystemExit) as refused:
            curves.main([str(run), "-o", str(out)])
        err = capsys.readouterr().err.strip()
        assert refused.value.code == 2 and len(err.splitlines()) == 1 and err.startswith(f"error: -o {out}: "), err
    with pytest.raises(SystemExit):
        curves.main([str(run), "-o", str(tmp_path / "c.png"), "--profile", str(tmp_path / "p")])
    assert "error: --profile" in capsys.readouterr().err and not (tmp_path / "c.png").exists()


def test_a_run_of_the_other_starts_says_what_is_missing_not_malformed(tmp_path, capsys):
    d = write_run(tmp_path / "fresh-only", eval_starts="fresh")
    (d / "evals.csv").write_text("phase,step,success_rate,return,fresh_success_rate,fresh_return,wall_time\n"
                                 "online,0,,,0.5,1,1\nonline,100,,,0.6,1,2\n")
    with pytest.raises(SystemExit):
        curves.main([str(d), "-o", str(tmp_path / "c.png")])
    err = capsys.readouterr().err
    assert "malformed" not in err and "no evaluation on fixed start states" in err
    assert "the run's --eval-starts was fresh); read its fresh ones with --eval-starts fresh" in err
    assert metrics.read_run(d, "fresh").success.tolist() == [0.5, 0.6]
