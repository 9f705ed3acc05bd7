"""One core's f32 matrix-product rate, the ceiling of a one-thread learner update.

Runs torch.mm on one thread at the shapes the learner's updates use (a batch of 256 rows through
256- and 128-wide layers) and at a large square size, and prints GFLOP/s per second of CPU time
the thread got (what an idle core gives, also when the machine is shared) and per wall second.
Beside each, the same product as a Linear layer through oneDNN's fp32 kernels (what
`learner.fp32_matmul` chooses between), the conversions to and from oneDNN's layout included.

    .venv-bench/bin/python deploy/benchmarks/gemm_peak.py
"""

import time

import torch

SHAPES = [
    ("2048 x 2048 x 2048", 2048, 2048, 2048),
    ("256 x 256 x 256 (HalfCheetah-sized hidden layer, batch 256)", 256, 256, 256),
    ("256 x 23 x 256 (HalfCheetah critic's first layer)", 256, 23, 256),
    ("256 x 128 x 128 (quadrotor-sized hidden layer)", 256, 128, 128),
]


def rate(m: int, k: int, n: int) -> tuple[float, float]:
    a, b, out = torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)
    flops = 2.0 * m * k * n
    for _ in range(5):
        torch.mm(a, b, out=out)
    reps = max(3, int(2e10 / flops))
    cpu0, wall0 = time.thread_time(), time.perf_counter()
    for _ in range(reps):
        torch.mm(a, b, out=out)
    cpu, wall = time.thread_time() - cpu0, time.perf_counter() - wall0
    return flops * reps / cpu / 1e9, flops * reps / wall / 1e9


def onednn_rate(m: int, k: int, n: int) -> float:
    """GFLOP/s per CPU second of x·wᵀ with x [m, k], w [n, k] through oneDNN, dense in and out."""
    x, w = torch.randn(m, k), torch.randn(n, k)
    flops = 2.0 * m * k * n

    def product() -> torch.Tensor:
        return torch._C._nn.mkldnn_linear(x.to_mkldnn(), w, None).to_dense()

    for _ in range(5):
        product()
    reps = max(3, int(2e10 / flops))
    cpu0 = time.thread_time()
    for _ in range(reps):
        product()
    return flops * reps / (time.thread_time() - cpu0) / 1e9


def main() -> None:
    torch.set_num_threads(1)
    for label, m, k, n in SHAPES:
        per_cpu, per_wall = rate(m, k, n)
        onednn = onednn_rate(m, k, n) if torch.backends.mkldnn.is_available() else float("nan")
        print(
            f"{label}: {per_cpu:.1f} GFLOP/s per CPU second, {per_wall:.1f} per wall second; "
            f"oneDNN {onednn:.1f} per CPU second"
        )


if __name__ == "__main__":
    main()
