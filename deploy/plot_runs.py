"""Learning curves of one or more runs in one figure (`shmrl plot`).

`plot_runs.py OUT.png RUN_DIR... TITLE`: left, each run's training episode returns against env
steps (a running mean over 20 episodes); right, its greedy periodic evaluations (success rate
where the env logs one that is not always 0, else mean return). With two or more runs, their
mean on a common env-step grid is drawn over them with a band of ± one standard error across
runs (the runs interpolated onto the grid, each only within its own range)."""
import csv
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def series(run: Path):
    rows = {}
    with open(run / "metrics.csv") as f:
        for row in csv.DictReader(f):
            rows.setdefault(row["name"], []).append((int(row["env_steps"]), float(row["value"])))
    return rows


def running_mean(points, window=20):
    if not points:
        return [], []
    xs = np.array([x for x, _ in points], dtype=float)
    ys = np.array([y for _, y in points], dtype=float)
    kernel = np.ones(min(window, len(ys))) / min(window, len(ys))
    smooth = np.convolve(ys, kernel, mode="valid")
    return xs[len(xs) - len(smooth):], smooth


def mean_band(ax, curves, color):
    """Mean ± se across runs on a common grid, where at least two runs have data."""
    curves = [(x, y) for x, y in curves if len(x) >= 2]
    if len(curves) < 2:
        return
    lo = min(x[0] for x, _ in curves)
    hi = max(x[-1] for x, _ in curves)
    grid = np.linspace(lo, hi, 200)
    stack = np.full((len(curves), len(grid)), np.nan)
    for i, (x, y) in enumerate(curves):
        inside = (grid >= x[0]) & (grid <= x[-1])
        stack[i, inside] = np.interp(grid[inside], x, y)
    count = np.sum(~np.isnan(stack), axis=0)
    keep = count >= 2
    mean = np.nanmean(stack[:, keep], axis=0)
    se = np.nanstd(stack[:, keep], axis=0, ddof=1) / np.sqrt(count[keep])
    ax.plot(grid[keep], mean, color=color, lw=2.2, label=f"mean of {len(curves)} runs")
    ax.fill_between(grid[keep], mean - se, mean + se, color=color, alpha=0.25, label="± se")


def main() -> None:
    out, runs, title = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:-1]], sys.argv[-1]
    data = [series(r) for r in runs]
    success = any(any(v != 0 for _, v in d.get("eval/success_rate", [])) for d in data)
    eval_name = "eval/success_rate" if success else "eval/mean_return"
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 4.5))
    train_curves, eval_curves = [], []
    for run, d in zip(runs, data):
        x, y = running_mean(d.get("charts/episodic_return", []))
        left.plot(x, y, lw=1, alpha=0.7, label=run.name)
        train_curves.append((x, y))
        points = d.get(eval_name, [])
        ex = np.array([p[0] for p in points], dtype=float)
        ey = np.array([p[1] for p in points], dtype=float)
        right.plot(ex, ey, "o-", ms=3, lw=1, alpha=0.7, label=run.name)
        eval_curves.append((ex, ey))
    mean_band(left, train_curves, "black")
    mean_band(right, eval_curves, "black")
    left.set_xlabel("env steps")
    left.set_ylabel("training episode return (running mean of 20)")
    right.set_xlabel("env steps")
    right.set_ylabel(f"greedy {eval_name.removeprefix('eval/')} (periodic evaluation)")
    for ax in (left, right):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main()
