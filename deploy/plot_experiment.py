"""Mean learning curve of an experiment with a band over runs: curves.csv (run, seed, episode,
return) → learning_curve.png. The band is ± one standard deviation over runs at each training
episode; thin lines are the single runs."""
import csv
import sys
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def main(curves_csv: str, out_png: str, title: str) -> None:
    runs = defaultdict(list)
    with open(curves_csv) as f:
        for row in csv.DictReader(f):
            runs[int(row["run"])].append((int(row["episode"]), float(row["return"])))
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if runs:
        length = min(len(v) for v in runs.values())
        matrix = np.array([[r for _, r in sorted(v)[:length]] for v in runs.values()])
        episodes = np.arange(1, length + 1)
        mean, std = matrix.mean(axis=0), matrix.std(axis=0)
        for row in matrix:
            ax.plot(episodes, row, lw=0.6, alpha=0.35)
        ax.plot(episodes, mean, lw=2, color="black", label=f"mean over {len(runs)} runs")
        ax.fill_between(episodes, mean - std, mean + std, alpha=0.25, color="tab:blue", label="± 1 std")
        ax.legend()
    ax.set_xlabel("training episode")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else "")
