"""Project-level promises: CI runs exactly the README's test command."""

from conftest import ROOT


def test_ci_runs_the_readme_test_command():
    ci_command = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci_command in (ROOT / "README.md").read_text().splitlines()
    assert "pytest" in ci_command


def test_summarize_metrics(tmp_path, capsys):
    import json
    import sys

    sys.path.insert(0, str(ROOT / "plots"))
    import summarize

    run = tmp_path / "r"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algo": "cql", "env": "pointmaze-umaze", "seed": 0, "online_steps": 800}))
    rows = [("offline", 100, 0.2), ("online", 0, 0.8), ("online", 100, 0.3), ("online", 200, 0.5), ("online", 300, 0.1),
            ("online", 700, 0.9), ("online", 800, 0.7)]
    (run / "evals.csv").write_text("phase,step,success_rate,return,wall_time\n"
                                   + "".join(f"{p},{s},{v},0,0\n" for p, s, v in rows))
    m = summarize.metrics(summarize.read_run(run), 800, early_fraction=0.25, final_fraction=0.125)
    # offline = online step 0; CF = 0.8 - min over steps <= 200 (whole run: over all steps); final = mean over steps >= 700
    assert (m["offline"], round(m["catastrophic"], 6), m["final"], m["done"]) == (0.8, 0.5, 0.8, True)
    assert round(m["catastrophic_all"], 6) == 0.7
    sys.argv = ["summarize.py", str(run), "--markdown"]
    summarize.main()
    assert "| pointmaze-umaze | cql | 1 | 0.80" in capsys.readouterr().out
