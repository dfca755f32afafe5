"""Success curves from run directories, as the thesis's Fig. 5.1: one panel per task (and an aggregate).

  python plots/curves.py runs/sweeps/pen-binary-cpu/*/*-*/s*/ -o curves.png
  python plots/curves.py runs/sweeps/thesis/*/*-*/s*/ -o curves.png --offline   # also the offline phase

Per algorithm (and variant: the label names the settings that differ, as in tables.py): the mean success
over seeds at each online evaluation step with a shaded 95 % percentile-bootstrap interval. With several
tasks a last panel averages the tasks at each fraction of the online phase (tasks need not share a
schedule: each is interpolated onto 50 points), for the columns that have runs on every task. --offline adds a row with the offline-phase evaluations
of the offline jobs that the runs loaded (their --load-offline directories). --profile PATH also draws
the performance profile (rliable; Agarwal et al., NeurIPS 2021): per column, the share of its runs whose
success at the end of the run exceeds tau, over every task's runs, with a 95 % stratified-bootstrap band.
--eval-starts picks the evaluations drawn: fixed start states (the bed's, default), fresh ones (WSRL's), or both
(each column's fresh-start curve dotted beside its fixed one; --profile reads the fixed). --name LABEL NAME gives a
column a method's name, --group TITLE COLUMN... draws a row of panels per group
of columns (each panel with its own legend), --reference COLUMN repeats one column, dashed, in every row:
  python plots/curves.py RUNS -o c.png --name "anchor beta0=1.0" ANCHOR --name "anchor beta0=0.0" no-KL \
      --group "ANCHOR and its ablation" ANCHOR no-KL --group baselines cql wsrl --reference ANCHOR
"""

from __future__ import annotations

import argparse
import itertools
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import metrics  # noqa: E402


def mean_and_ci(curves: np.ndarray, reps: int = 2_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """curves [seeds, points] -> mean, and 2.5 / 97.5 percentiles of the bootstrap mean over seeds."""
    mean = curves.mean(0)
    if len(curves) < 2:
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    boot = curves[rng.integers(0, len(curves), size=(reps, len(curves)))].mean(1)  # [reps, points]
    return mean, np.percentile(boot, 2.5, axis=0), np.percentile(boot, 97.5, axis=0)


def seeds_text(n: int) -> str:
    return f"{n} seed" + "s" * (n != 1)


def on_common_steps(members: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """[(steps, success)] of several seeds -> (steps all of them evaluated, [seeds, points])."""
    common = sorted(set.intersection(*(set(s.tolist()) for s, _ in members)))
    return np.array(common), np.stack([v[np.isin(s, common)] for s, v in members])


def online_curves(runs: list[metrics.Run], names: dict[str, str] | None = None, factor: str | None = None,
                  drawn: list[metrics.Run] | None = None) -> dict:
    """(task, column) -> (steps, [seeds, points], the length of the online phase), in the columns' order; the
    columns are those of runs, the curves those of drawn (default runs: --eval-starts both reads each kind apart)."""
    labels, order, _ = metrics.column_labels(runs, names, factor)
    groups, length = defaultdict(list), {}
    for r in runs if drawn is None else drawn:
        groups[(r.task, labels[r.dir])].append((r.steps, r.success))
        length[(r.task, labels[r.dir])] = r.online_steps
    keys = sorted(groups, key=lambda key: (key[0], order.index(key[1])))
    return {key: (*on_common_steps(groups[key]), length[key]) for key in keys}


def offline_curves(runs: list[metrics.Run]) -> dict:
    """(task, "ALGO pretraining") -> (steps, [seeds, points]) from the offline jobs the runs loaded, each once."""
    groups = defaultdict(list)
    for job in sorted({Path(r.config["load_offline"]).parent for r in runs if r.config.get("load_offline")}):
        try:
            task, algo, steps, success = metrics.read_offline(job)
        except metrics.RunError:
            continue
        groups[(task, f"{algo} pretraining")].append((steps, success))
    return {key: on_common_steps(members) for key, members in groups.items()}


def group_rows(groups: list[list[str]], columns: list[str], base: dict[str, str],
               reference: str | None) -> list[tuple[str, list[str]]]:
    """--group TITLE [COLUMN ...] -> (title, columns) per row. A member may be a column or, with --factor, a base
    column (every level of it: "CQL" holds "CQL num_critics=2" and "CQL num_critics=10"); a group without members
    holds the column its title names. A name that is neither, and a --reference that is no column, are refused."""
    rows = []
    for title, *members in groups:
        chosen = []
        for name in members or [title]:
            matches = [name] if name in columns else [c for c in columns if base[c] == name]
            if not matches:
                raise SystemExit(f"{name!r} is not a column (give it with --name LABEL NAME, or use its label); the "
                                 f"columns: {', '.join(columns)}")
            chosen += [c for c in matches if c not in chosen]
        rows.append((title, chosen))
    if reference and reference not in columns:
        raise SystemExit(f"--reference {reference!r} is not a column; the columns: {', '.join(columns)}")
    return rows


def plot(runs: list[metrics.Run], path: Path, offline: bool = False, names: dict[str, str] | None = None,
         groups: list[list[str]] | None = None, reference: str | None = None, factor: str | None = None,
         fresh: list[metrics.Run] | None = None) -> dict[str, list[str]]:
    """Draw the figure; returns each panel's title and line labels (the tests read them).

    Without groups one row of panels (a panel per task, and the aggregate) holds every column, the legend
    beside the figure. With groups ([title, column, ...] each) a row per group holds its columns, the
    reference column dashed in each row that lacks it, each panel with its own legend under it. fresh
    (--eval-starts both): the same columns' fresh-start evaluations, dotted in the column's color beside its
    fixed-start curve (solid; runs: the fixed-start readings, a run with only fresh ones in fresh alone)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if fresh is not None:  # every run's columns, whichever kinds of starts it played
        fixed_dirs = {r.dir for r in runs}
        runs, drawn = runs + [r for r in fresh if r.dir not in fixed_dirs], runs
        online = online_curves(runs, names, factor, drawn)
        fresh_online = online_curves(runs, names, factor, fresh)
    else:
        online, fresh_online = online_curves(runs, names, factor), {}
    column, order, base = metrics.column_labels(runs, names, factor)
    keys = sorted({*online, *fresh_online}, key=lambda key: (key[0], order.index(key[1])))
    tasks = sorted({t for t, _ in keys})
    labels = list(dict.fromkeys(lab for _, lab in keys))  # the columns' order
    rows = group_rows(groups, labels, {column[d]: base[d] for d in column}, reference) if groups else [(None, labels)]
    colors = {lab: plt.cm.tab10(k % 10) for k, lab in enumerate(labels)}
    panels = tasks + (["all tasks (mean)"] if len(tasks) > 1 else [])
    side_by_side = len(panels) == 1 and not offline  # one task: the groups' panels side by side, 4 to a row
    wide = min(4, len(rows))
    shape = (-(-len(rows) // wide), wide) if side_by_side else (len(rows) + offline, len(panels))
    fig, axes = plt.subplots(*shape, squeeze=False, figsize=(4.2 * shape[1] + 1.5 * (not groups),
                                                             (3.4 + 0.9 * bool(groups)) * shape[0]))
    for ax in axes.flat[len(rows):] if side_by_side else ():
        ax.set_visible(False)  # the last row's places no group fills

    def axis(row: int, col: int):
        return axes[row // wide][row % wide] if side_by_side else axes[row][col]

    titles = {}
    grid = np.linspace(0, 1, 50)
    for row, (group, members) in enumerate(rows):
        drawn = members + ([reference] if reference and reference not in members else [])
        for col, panel in enumerate(panels):
            ax = axis(row, col)
            for lab, (kind, drawn_curves) in itertools.product(drawn, [("", online), (" fresh starts", fresh_online)]):
                if panel in tasks:
                    if (panel, lab) not in drawn_curves:
                        continue
                    x, curves, _ = drawn_curves[(panel, lab)]
                else:  # the aggregate: each task's curves on a common fraction-of-phase grid, then averaged
                    per_task = [np.stack([np.interp(grid, s / n, c, right=np.nan) for c in cs])
                                for (t, lb), (s, cs, n) in drawn_curves.items() if lb == lab and len(s) > 1]
                    if not per_task or len(per_task) < len(tasks):  # a column without every task has no aggregate
                        continue
                    seeds = min(len(c) for c in per_task)
                    x, curves = grid, np.mean([c[:seeds] for c in per_task], axis=0)
                mean, low, high = mean_and_ci(curves)
                is_reference = lab not in members
                # in a group the k-th member takes the k-th color, so a factor's levels look alike in every panel
                color = "black" if is_reference else plt.cm.tab10(members.index(lab) % 10) if group else colors[lab]
                ax.plot(x, mean, color=color, linestyle=":" if kind else "--" if is_reference else "-",
                        label=f"{lab}{kind} ({seeds_text(len(curves))})" + (" (reference)" if is_reference else ""))
                ax.fill_between(x, low, high, color=color, alpha=0.1 if is_reference or kind else 0.2, linewidth=0)
            title = panel if group is None else f"{group}: {panel}"
            ax.set(title=title, xlabel="online env step" if panel in tasks else "fraction of the online phase",
                   ylabel="success rate", ylim=(-0.05, 1.05))
            if group is not None and ax.lines:
                ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize=8, frameon=False)
            titles[title] = [line.get_label() for line in ax.lines]
    if offline:
        off = offline_curves(runs)
        for col, panel in enumerate(panels):
            ax = axes[-1][col]
            for k, ((task, lab), (x, curves)) in enumerate(sorted(off.items())):
                if task == panel:
                    mean, low, high = mean_and_ci(curves)
                    ax.plot(x, mean, color=plt.cm.Dark2(k % 8), label=f"{lab} ({seeds_text(len(curves))})")
                    ax.fill_between(x, low, high, color=plt.cm.Dark2(k % 8), alpha=0.2, linewidth=0)
            if ax.lines:
                ax.legend(fontsize=7)
            ax.set(title=f"{panel}: offline phase", xlabel="offline gradient step", ylabel="success rate",
                   ylim=(-0.05, 1.05))
            titles[f"{panel}: offline phase"] = [line.get_label() for line in ax.lines]
    if not groups:
        handles, names_shown = axes[0][0].get_legend_handles_labels()
        fig.legend(handles, names_shown, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    fig.tight_layout()
    metrics.write_output(path, lambda tmp: fig.savefig(tmp, dpi=100, bbox_inches="tight"))
    plt.close(fig)
    return titles


def plot_profile(runs: list[metrics.Run], path: Path, names: dict[str, str] | None = None,
                 factor: str | None = None) -> list[str]:
    """The performance profile of success at the end of each run; returns the columns drawn (the tests read them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, columns, _ = metrics.column_labels(runs, names, factor)
    tasks = sorted({r.task for r in runs})
    scores = {}
    for column in columns:
        per_task = {t: [metrics.run_metrics(r)["end"] for r in runs if labels[r.dir] == column and r.task == t]
                    for t in tasks}
        matrix = metrics.as_matrix(per_task, tasks)
        if matrix is None:
            print(f"profile: skipping {column}: not every task has the same number of finished runs", file=sys.stderr)
            continue
        scores[column] = matrix
    if not scores:
        raise SystemExit("--profile: no column has finished runs on every task")
    taus = np.linspace(0.0, 1.0, 41)
    profiles, bands = metrics.performance_profile(scores, taus)
    fig, ax = plt.subplots(figsize=(6, 4))
    for column in scores:
        ax.plot(taus, profiles[column], label=column)
        ax.fill_between(taus, bands[column][0], bands[column][1], alpha=0.2)
    ax.set(xlabel="success at the end of the run (tau)", ylabel="fraction of runs with success > tau",
           title=f"performance profile ({', '.join(tasks)})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    metrics.write_output(path, lambda tmp: fig.savefig(tmp, dpi=100, bbox_inches="tight"))
    plt.close(fig)
    return list(scores)


def main(argv: list[str] | None = None) -> dict[str, list[str]]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with config.json and evals.csv)")
    p.add_argument("-o", "--out", type=Path, required=True, help="image file to write (.png, .pdf, .svg)")
    p.add_argument("--eval-starts", choices=[*metrics.EVAL_STARTS, "both"], default="fixed",
                   help="which evaluations to draw: fixed start states (the bed's), fresh ones (WSRL's), or both "
                        "(fresh dotted beside fixed, from the runs that played each)")
    p.add_argument("--offline", action="store_true", help="add the offline-phase curves of the loaded offline jobs")
    p.add_argument("--profile", type=Path, default=None, help="also write the performance profile to this image file")
    p.add_argument("--name", nargs=2, action="append", metavar=("LABEL", "NAME"),
                   help="call the column labelled LABEL (as printed without --name) NAME (repeat for each column)")
    p.add_argument("--group", nargs="+", action="append", metavar="TITLE COLUMN",
                   help="a row of panels titled TITLE with these columns (names or labels; with --factor a name "
                        "holds all its levels; none: the column TITLE); repeat for each row")
    p.add_argument("--reference", default=None, metavar="COLUMN",
                   help="with --group: draw this column dashed in every row that does not hold it")
    p.add_argument("--factor", default=None, metavar="SETTING",
                   help="split each column by this setting (e.g. num_critics): columns become 'NAME num_critics=10'")
    a = p.parse_args(argv)
    metrics.check_image_output(a.out, "-o")
    metrics.check_image_output(a.profile, "--profile")
    if a.reference and not a.group:
        p.error("--reference needs --group (without groups every column is in the one row already)")
    fresh = None
    if a.eval_starts == "both":  # a run is drawn on each kind of starts it played; one that played neither is said
        runs, _ = metrics.load_runs(a.runs, "fixed")
        fresh, _ = metrics.load_runs(a.runs, "fresh")
        readable = {r.dir for r in runs + fresh}
        for d in a.runs:
            if Path(d) not in readable:
                try:
                    metrics.read_run(d)
                except metrics.RunError as e:
                    print(f"skipping {d}: {e}", file=sys.stderr)
        if not readable:
            raise SystemExit("no run directory with online evaluations among the arguments")
    else:
        runs = metrics.runs_from_arguments(a.runs, a.eval_starts)
    names = metrics.parse_names(a.name)
    runs = metrics.one_run_per_seed(runs, names, a.factor)  # tables.py's rule: no seed counted twice
    fresh = metrics.one_run_per_seed(fresh, names, a.factor) if fresh else fresh
    titles = plot(runs, a.out, offline=a.offline, names=names, groups=a.group, reference=a.reference, factor=a.factor,
                  fresh=fresh)
    print(f"wrote {a.out}: panels {', '.join(titles)}")
    if a.profile:
        titles["profile"] = plot_profile(runs, a.profile, names, a.factor)
        print(f"wrote {a.profile}: columns {', '.join(titles['profile'])}")
    return titles


if __name__ == "__main__":
    main()
