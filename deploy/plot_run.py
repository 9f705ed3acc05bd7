"""Plots of one run folder: learning_curve.png (from metrics.csv) and trajectories.png (from
trajectories.json: y, z and roll against time for the evaluation episodes, target dashed)."""
import csv
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def learning_curve(run: Path) -> None:
    series = {}
    with open(run / "metrics.csv") as f:
        for row in csv.DictReader(f):
            series.setdefault(row["name"], []).append((int(row["env_steps"]), float(row["value"])))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    returns = series.get("charts/episodic_return", [])
    if returns:
        xs = [x for x, _ in returns]
        ys = [y for _, y in returns]
        window = 10
        smooth = [sum(ys[max(0, i - window + 1): i + 1]) / len(ys[max(0, i - window + 1): i + 1]) for i in range(len(ys))]
        axes[0].plot(xs, ys, ".", alpha=0.15, label="episode return")
        axes[0].plot(xs, smooth, label=f"mean of last {window} episodes")
    evals = series.get("eval/mean_return", [])
    if evals:
        axes[0].plot([x for x, _ in evals], [y for _, y in evals], "o-", label="greedy evaluation")
    axes[0].set_xlabel("env steps")
    axes[0].set_ylabel("return")
    axes[0].legend()
    axes[0].grid(alpha=0.3)
    success = series.get("eval/success_rate", [])
    if success:
        axes[1].plot([x for x, _ in success], [y for _, y in success], "o-", color="tab:green")
    axes[1].set_ylim(-0.05, 1.05)
    axes[1].set_xlabel("env steps")
    axes[1].set_ylabel("greedy success rate")
    axes[1].grid(alpha=0.3)
    fig.suptitle(run.name)
    fig.tight_layout()
    fig.savefig(run / "learning_curve.png", dpi=110)


def trajectories(run: Path) -> None:
    path = run / "trajectories.json"
    if not path.exists():
        return
    data = json.loads(path.read_text())
    episodes = data["episodes"]
    if not episodes or not data["env"].startswith("quadrotor"):
        return
    dt_s = 0.01
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    labels = [("y [m]", 0, 6), ("z [m]", 1, 7), ("roll φ [rad]", 2, 8)]
    for k, episode in enumerate(episodes):
        t = [i * dt_s for i in range(len(episode))]
        for ax, (label, i, target) in zip(axes, labels):
            (line,) = ax.plot(t, [o[i] for o in episode], label=f"episode {k}")
            ax.plot(t, [o[target] for o in episode], "--", color=line.get_color(), alpha=0.6)
            ax.set_ylabel(label)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"{run.name}: best checkpoint, 5 evaluation episodes (target dashed)")
    fig.tight_layout()
    fig.savefig(run / "trajectories.png", dpi=110)


if __name__ == "__main__":
    run = Path(sys.argv[1])
    learning_curve(run)
    trajectories(run)
