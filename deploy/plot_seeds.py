"""Greedy success of several runs in one figure: `plot_seeds.py OUT.png TITLE RUN_DIR...`.

`plot_seeds.py --metric eval/success_without_crash_rate OUT.png TITLE RUN_DIR...` plots another
periodic-evaluation metric of metrics.csv instead (no 0.9 / 0.8 lines then).

Each run's periodic evaluations (`eval/success_rate` in its metrics.csv) against env steps, one
line per run labelled with its seed, with the 0.9 and 0.8 levels that the stability criterion
names (once a run reaches 0.9, no later evaluation may fall below 0.8)."""
import csv
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def evaluations(run: Path, metric: str):
    points = []
    with open(run / "metrics.csv") as f:
        for row in csv.DictReader(f):
            if row["name"] == metric:
                points.append((int(row["env_steps"]), float(row["value"])))
    return points


def main() -> None:
    args = sys.argv[1:]
    metric = "eval/success_rate"
    if args[0] == "--metric":
        metric, args = args[1], args[2:]
    out, title, runs = Path(args[0]), args[1], [Path(p) for p in args[2:]]
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for run in runs:
        summary = json.loads((run / "summary.json").read_text())
        points = evaluations(run, metric)
        ax.plot([x for x, _ in points], [y for _, y in points], "o-", ms=3,
                label=f"{run.name} (seed {summary['seed']})")
    if metric == "eval/success_rate":
        ax.axhline(0.9, color="grey", ls="--", lw=0.8)
        ax.axhline(0.8, color="grey", ls=":", lw=0.8)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"greedy {metric.removeprefix('eval/')} (periodic evaluation)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main()
