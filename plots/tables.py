"""The thesis's result tables from run directories: tasks as rows, algorithms (and variants) as columns.

  python plots/tables.py runs/sweeps/pen-binary-cpu/*/*-*/s*/              # Markdown on stdout
  python plots/tables.py runs/sweeps/thesis/*/*-*/s*/ -o results/          # also results/tables.{md,csv}

Tables (metrics.py defines each; --windows scaled, the default, scales the thesis's windows from its 400K
online steps to the runs', --windows thesis keeps its absolute steps and adds the success at the runs' end):
  F.1 final success (400K)     F.2 final success (350K)     F.3 success at the end of the offline phase
  F.4 catastrophic failure (0-400K)    F.5 catastrophic failure (0-100K)    asymptotic success (350K-400K)
  C.2 online training hours per run
Cells are mean ± standard error over seeds, the best of a row in bold (highest success, lowest failure
or hours; ties all bold). Runs whose settings differ (other than seed and paths) are separate columns
named by the differing settings. A cell over fewer seeds than its row's most or its column's on any task is
marked (n=k); a column with unfinished runs is marked † and the runs are listed under the table. With several tasks the last
rows aggregate over them: mean and IQM with stratified-bootstrap 95 % intervals (rliable's estimators), over
only the tasks every column has (marked ‡ when that leaves some out). Two directories with the same settings
and seed are refused (a cell would count one run twice).
The CSV holds every cell with its bootstrap interval (the aggregate rows also for one task). With a
--reference column (default: the column named "anchor", if there is one), a last table gives the probability
that it improves on each other column (rliable's, with a 95 % bootstrap interval) in success at the end of
the run and in F.5's catastrophic failure (lower is better: the probability that it fails less).
--name LABEL NAME renames a column (the method's name for its settings string) and puts the named columns
first, in the order given. --factor SETTING (e.g. num_critics) splits every column by that setting, its
offline job's included, and adds a table of each column's change from the setting's first level to each
other one (F.5, success at the end, hours) with a 95 % bootstrap interval, the seeds of each level resampled
apart:
  python plots/tables.py 2critics/*/s*/ 10critics/*/s*/ --factor num_critics --name "anchor beta0=1.0" ANCHOR
--paired A B adds column B minus column A seed by seed (runs of one seed share their pretraining), with a 95 % t
interval over the seeds and how many seeds show each sign. On fresh start states (--eval-starts fresh) each F.5
cell also gives its noise floor, the F.5 that sampling alone gives a policy that never changes.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import metrics  # noqa: E402

# (key, metric, title, lower is better)
TABLES = [("F.1", "final", "final success (400K)", False),
          ("F.2", "final_350", "final success (350K)", False),
          ("F.3", "offline", "success at the end of the offline phase (online step 0)", False),
          ("F.4", "cf_all", "catastrophic failure (0-400K)", True),
          ("F.5", "cf_early", "catastrophic failure (0-100K)", True),
          ("asymptotic", "asymptotic", "asymptotic success (350K-400K)", False),
          ("C.2", "hours", "online training hours per run", True)]


END_TABLE = ("end", "end", "success at the end of the run", False)


def tables_for(windows: str) -> list[tuple]:
    return TABLES + [END_TABLE] if windows == "thesis" else TABLES


def windows_note(runs: list[metrics.Run], windows: str) -> str:
    """What the tables' windows are, said once above them."""
    if windows == "thesis":
        return "Windows: the thesis's absolute online steps (not scaled); – where a run ends before a window does."
    lengths = sorted({r.online_steps for r in runs})
    shown = ", ".join(f"{n:,}" for n in lengths)
    return (f"Windows: the thesis's, scaled from its 400K online steps to the runs' {shown} (100K of 400K is "
            f"{metrics.EARLY_WINDOW * lengths[0]:,.0f} of {lengths[0]:,}).")


def build(runs: list[metrics.Run], windows: str = "scaled", names: dict[str, str] | None = None,
          factor: str | None = None) -> dict:
    """Every cell: (table key, task, column) -> seed summary; plus the columns, tasks and unfinished runs.
    names renames columns (label -> name, metrics.column_labels); factor splits each column by that setting."""
    runs = metrics.one_run_per_seed(runs, names, factor)
    labels, columns, base = metrics.column_labels(runs, names, factor)
    tasks = sorted({r.task for r in runs})
    values = defaultdict(list)  # (metric, task, column) -> per-seed values
    by_seed = defaultdict(dict)  # (metric, task, column) -> {seed: value}, for paired differences
    seeds = defaultdict(set)
    unfinished = defaultdict(list)
    for r in runs:
        m = metrics.run_metrics(r, windows)
        col = labels[r.dir]
        seeds[(r.task, col)].add(r.config["seed"])
        if not r.finished:
            unfinished[col].append(f"{r.dir} (at online step {r.steps[-1]} of {r.online_steps})")
        for k in metrics.METRICS:
            values[(k, r.task, col)].append(m[k])
            by_seed[(k, r.task, col)][r.config["seed"]] = m[k]
    cells = {(key, task, col): metrics.seed_summary(values[(metric, task, col)])
             for key, metric, _, _ in tables_for(windows) for task in tasks for col in columns if seeds[(task, col)]}
    # across tasks only over the tasks every column has: columns over other task sets are not comparable
    common = [t for t in tasks if all(seeds[(t, col)] for col in columns)]
    aggregates = {(key, col): metrics.aggregate({t: values[(metric, t, col)] for t in common})
                  for key, metric, _, _ in tables_for(windows) for col in columns}
    return {"cells": cells, "aggregates": aggregates, "columns": columns, "tasks": tasks, "common_tasks": common,
            "unfinished": unfinished, "tables": tables_for(windows), "note": windows_note(runs, windows),
            "values": values, "by_seed": by_seed, "factor": factor, "base": {labels[r.dir]: base[r.dir] for r in runs},
            "levels": {labels[r.dir]: metrics.factor_level(r, factor) for r in runs} if factor else {}}


# the metrics a --factor table shows the change of: (metric, title)
FACTOR_METRICS = [("cf_early", "F.5 catastrophic failure (0-100K)"), ("end", "success at the end of the run"),
                  ("hours", "C.2 online training hours")]


def factor_changes(table: dict) -> list[dict]:
    """Per base column and task, the change of each FACTOR_METRICS metric from the factor's first level to each
    other level (metrics.difference_ci over the seeds); only base columns run at two levels or more."""
    out = []
    bases = list(dict.fromkeys(table["base"][c] for c in table["columns"]))
    for b in bases:
        columns = [c for c in table["columns"] if table["base"][c] == b]  # in level order
        for task in table["tasks"]:
            present = [c for c in columns if ("end", task, c) in table["values"]]  # the levels run on this task
            for c in present[1:]:
                out.append({"column": b, "task": task, "levels": (table["levels"][present[0]], table["levels"][c]),
                            "changes": {m: {"from": metrics.seed_summary(table["values"][(m, task, present[0])])["mean"],
                                            "to": metrics.seed_summary(table["values"][(m, task, c)])["mean"],
                                            **metrics.difference_ci(table["values"][(m, task, present[0])],
                                                                    table["values"][(m, task, c)])}
                                        for m, _ in FACTOR_METRICS}})
    return out


def factor_markdown(table: dict) -> list[str]:
    """Markdown rows of factor_changes, or a line saying why there are none."""
    factor, changes = table["factor"], factor_changes(table)
    if not changes:
        return [f"**Change with {factor}**: no column has runs at two levels of {factor}.", ""]
    out = [f"**Change with {factor}** (mean over seeds at each level, then the change with its 95 % bootstrap "
           "interval, the seeds of each level resampled apart; n = seeds at each level)", "",
           f"| column | task | {factor} | " + " | ".join(t for _, t in FACTOR_METRICS) + " |",
           "|---" * (len(FACTOR_METRICS) + 3) + "|"]
    for row in changes:
        cells = []
        for m, _ in FACTOR_METRICS:
            c = row["changes"][m]
            cells.append("–" if math.isnan(c["change"]) else
                         f"{c['from']:.2f} → {c['to']:.2f}: {c['change']:+.2f} [{c['ci'][0]:+.2f}, {c['ci'][1]:+.2f}] "
                         f"(n={c['n'][0]}, {c['n'][1]})")
        low, high = row["levels"]
        out.append(f"| {row['column']} | {row['task']} | {low} → {high} | " + " | ".join(cells) + " |")
    return out + [""]


# (metric, what the probability is of, the sign that makes "better" larger)
IMPROVEMENT = [("end", "higher success at the end of the run", 1.0), ("cf_early", "lower catastrophic failure (F.5)", -1.0)]


def improvement(table: dict, reference: str) -> list[str]:
    """Markdown rows: P(reference better than each other column), per metric of IMPROVEMENT, or why not."""
    out = [f"**Probability of improvement of `{reference}` over each column** (rliable; 95 % CI)", "",
           "| column | " + " | ".join(what for _, what, _ in IMPROVEMENT) + " |", "|---" * (len(IMPROVEMENT) + 1) + "|"]
    for column in table["columns"]:
        if column == reference:
            continue
        row = []
        for metric, _, sign in IMPROVEMENT:
            x, y = (metrics.as_matrix({t: [sign * v for v in table["values"][(metric, t, c)]] for t in table["tasks"]},
                                      table["tasks"]) for c in (reference, column))
            if x is None or y is None:  # no value at all (SAC has no pretrained success to lose), or uneven runs
                scored = all(any(not math.isnan(v) for t in table["tasks"] for v in table["values"][(metric, t, c)])
                             for c in (reference, column))
                row.append("– (not every task has the same number of finished runs)" if scored else "–")
                continue
            p = metrics.probability_of_improvement(x, y)
            row.append(f"{p['p']:.2f} [{p['ci'][0]:.2f}, {p['ci'][1]:.2f}]")
        out.append(f"| {column} | " + " | ".join(row) + " |")
    return out + [""]


# the metrics a --paired table shows the difference of: (metric, title)
PAIRED_METRICS = [("offline", "F.3 success at online step 0"), ("cf_early", "F.5 catastrophic failure (0-100K)"),
                  ("end", "success at the end of the run")]


def paired_markdown(table: dict, a: str, b: str) -> list[str]:
    """Markdown rows: column b minus column a, seed by seed (metrics.paired_difference), per task and metric."""
    for c in (a, b):
        if c not in table["columns"]:
            raise SystemExit(f"--paired: {c!r} is not a column; the columns: {', '.join(table['columns'])}")
    out = [f"**Paired difference `{b}` − `{a}`** (the same seeds: the same pretraining and data; mean of the per-seed "
           "differences, 95 % t interval over them, and the seeds whose difference is above / below 0)", "",
           "| task | " + " | ".join(t for _, t in PAIRED_METRICS) + " |", "|---" * (len(PAIRED_METRICS) + 1) + "|"]
    for task in table["tasks"]:
        cells = []
        for m, _ in PAIRED_METRICS:
            d = metrics.paired_difference(table["by_seed"].get((m, task, a), {}), table["by_seed"].get((m, task, b), {}))
            cells.append("–" if d["n"] == 0 else f"{d['diff']:+.2f} [{d['ci'][0]:+.2f}, {d['ci'][1]:+.2f}] "
                         f"({d['above']} above, {d['below']} below 0, of {d['n']} seeds)")
        out.append(f"| {task} | " + " | ".join(cells) + " |")
    return out + [""]


def fmt(x: float, key: str) -> str:
    return "–" if math.isnan(x) else f"{x:.2f}"


def best_columns(table: dict, key: str, task: str, lower: bool) -> set[str]:
    """The columns with the best mean of a row (rounded as printed, so that printed ties are all bold)."""
    means = {c: round(table["cells"][(key, task, c)]["mean"], 2) for c in table["columns"]
             if (key, task, c) in table["cells"] and not math.isnan(table["cells"][(key, task, c)]["mean"])}
    if len(means) < 2:
        return set()
    target = min(means.values()) if lower else max(means.values())
    return {c for c, v in means.items() if v == target}


def aggregate_label(table: dict) -> str:
    if table["common_tasks"] == table["tasks"]:
        return "all tasks"
    return f"the {len(table['common_tasks'])} of {len(table['tasks'])} tasks every column has ‡"


def markdown(table: dict) -> str:
    cols, out = table["columns"], [table["note"], ""]
    if table.get("eval_starts") == "fresh":  # the default (fixed starts) is the bed's and says nothing
        out[:1] = [table["note"] + " Every number is on **fresh start states** (new at each evaluation, as WSRL's "
                   "evaluation env draws them: the thesis's protocol), read from evals.csv's fresh_success_rate."]
    header = "| task | " + " | ".join(c + (" †" if table["unfinished"].get(c) else "") for c in cols) + " |"
    for key, metric, title, lower in table["tables"]:
        out += [f"**Table {key}: {title}** (mean ± SE over seeds)", "", header, "|---" * (len(cols) + 1) + "|"]
        for task in table["tasks"]:
            best = best_columns(table, key, task, lower)
            # a cell over fewer seeds than its row's most, or than its column has on any task, is marked
            most = max(table["cells"][(key, task, c)]["n"] for c in cols if (key, task, c) in table["cells"])
            column_most = {c: max(table["cells"][(key, t, c)]["n"] for t in table["tasks"] if (key, t, c) in table["cells"])
                           for c in cols if any((key, t, c) in table["cells"] for t in table["tasks"])}
            row = []
            for c in cols:
                cell = table["cells"].get((key, task, c))
                if cell is None or cell["n"] == 0:
                    row.append("–")
                    continue
                text = f"{fmt(cell['mean'], key)} ± {fmt(cell['se'], key)}"
                text = f"**{text}**" if c in best else text
                if key == "F.5" and table.get("eval_starts") == "fresh":  # what sampling alone gives (noise floor)
                    text += f" (floor {fmt(metrics.seed_summary(table['values'][('floor_early', task, c)])['mean'], key)})"
                row.append(text + (f" (n={cell['n']})" if cell["n"] < max(most, column_most[c]) else ""))
            out.append(f"| {task} | " + " | ".join(row) + " |")
        for name, point, interval in (("mean", "mean", "mean_ci"), ("IQM", "iqm", "iqm_ci")) * (len(table["tasks"]) > 1):
            row = []
            for c in cols:
                a = table["aggregates"][(key, c)]
                row.append("–" if math.isnan(a[point]) else
                           f"{a[point]:.2f} [{a[interval][0]:.2f}, {a[interval][1]:.2f}]")
            out.append(f"| {aggregate_label(table)}: {name} [95% CI] | " + " | ".join(row) + " |")
        out.append("")
        if key == "F.5" and table.get("eval_starts") == "fresh":
            out += ["floor: the F.5 of a policy that never changes, its success the column's F.3, scored on fresh starts "
                    "at the runs' evaluation grid (metrics.noise_floor): a drop near it is sampling, not forgetting.", ""]
        if len(table["tasks"]) > 1 and table["common_tasks"] != table["tasks"]:
            left_out = sorted(set(table["tasks"]) - set(table["common_tasks"]))
            out += [f"‡ aggregates over the tasks every column has ({', '.join(table['common_tasks']) or 'none'}); "
                    f"left out: {', '.join(left_out)}", ""]
    for a, b in table.get("paired", []):
        out += paired_markdown(table, a, b)
    if table.get("reference"):
        out += improvement(table, table["reference"])
    if table.get("factor"):
        out += factor_markdown(table)
    for c, runs in sorted(table["unfinished"].items()):
        out.append(f"† {c}: unfinished, counted only in the windows they reached: " + "; ".join(runs))
    return "\n".join(out).rstrip() + "\n"


def write_csv(table: dict, path: Path) -> None:
    metrics.write_output(path, lambda tmp: write_csv_to(table, tmp))


def write_csv_to(table: dict, path: Path) -> None:
    r = lambda x: "" if x == "" else round(x, 6)  # noqa: E731  (float noise out of the file)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["table", "task", "column", "n_seeds", "mean", "se", "ci_low", "ci_high", "unfinished_runs"])
        for (key, task, col), c in table["cells"].items():
            w.writerow([key, task, col, c["n"], r(c["mean"]), r(c["se"]), r(c["ci_low"]), r(c["ci_high"]),
                        len(table["unfinished"].get(col, []))])
        for (key, col), a in table["aggregates"].items():
            for name, point, interval in (("mean", "mean", "mean_ci"), ("IQM", "iqm", "iqm_ci")):
                label = aggregate_label(table).rstrip(" ‡")
                w.writerow([key, f"{label} ({name})", col, "", r(a[point]), "", *map(r, a[interval]), ""])
        for row in factor_changes(table) if table.get("factor") else []:
            low, high = row["levels"]
            for m, c in row["changes"].items():
                w.writerow([f"change {m} {table['factor']} {low}->{high}", row["task"], row["column"],
                            f"{c['n'][0]}/{c['n'][1]}", "" if math.isnan(c["change"]) else r(c["change"]), "",
                            *("" if math.isnan(x) else r(x) for x in c["ci"]), ""])


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with config.json and evals.csv)")
    p.add_argument("-o", "--out", type=Path, default=None, help="also write OUT/tables.md and OUT/tables.csv")
    p.add_argument("--eval-starts", choices=list(metrics.EVAL_STARTS), default="fixed",
                   help="which evaluations to read: fixed, the same start states at every evaluation (the bed's); "
                        "fresh, new ones at every evaluation (WSRL's, the thesis's; runs with --eval-starts fresh/both)")
    p.add_argument("--windows", choices=metrics.WINDOWS, default="scaled",
                   help="scaled: the thesis's windows scaled to the runs' online phase; thesis: its absolute steps")
    p.add_argument("--reference", default=None,
                   help="the column whose probability of improvement over each other column is tabled (default: anchor)")
    p.add_argument("--name", nargs=2, action="append", metavar=("LABEL", "NAME"),
                   help="call the column labelled LABEL (as printed without --name) NAME; named columns come first, "
                        "in the order given (repeat for each column)")
    p.add_argument("--factor", default=None, metavar="SETTING",
                   help="split each column by this setting (e.g. num_critics) and add a table of each column's change "
                        "between its levels; LABEL in --name is then the label without it")
    p.add_argument("--paired", nargs=2, action="append", metavar=("A", "B"), default=[],
                   help="add a table of column B minus column A seed by seed (the same pretraining), with a 95 %% t "
                        "interval (repeat for each pair; the names as printed, after --name)")
    a = p.parse_args(argv)
    runs = metrics.runs_from_arguments(a.runs, a.eval_starts)
    table = build(runs, a.windows, metrics.parse_names(a.name), a.factor)
    table["eval_starts"], table["paired"] = a.eval_starts, [tuple(pair) for pair in a.paired]
    for pair in table["paired"]:
        paired_markdown(table, *pair)  # a column that is not one is refused before anything is printed
    if a.reference is not None and a.reference not in table["columns"]:
        raise SystemExit(f"--reference {a.reference!r} is not a column; the columns: {', '.join(table['columns'])}")
    table["reference"] = a.reference or ("anchor" if "anchor" in table["columns"] else None)
    text = markdown(table)
    print(text)
    if a.out:
        try:
            a.out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            print(f"error: cannot make the folder {a.out}: {e.strerror or e}", file=sys.stderr)
            raise SystemExit(2) from None
        metrics.write_output(a.out / "tables.md", lambda tmp: tmp.write_text(text))
        write_csv(table, a.out / "tables.csv")
        print(f"wrote {a.out / 'tables.md'} and {a.out / 'tables.csv'}", file=sys.stderr)
    return text


if __name__ == "__main__":
    main()
