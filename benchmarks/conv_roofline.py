"""How close the `cpu` preset's convolutions run to this CPU's float32 matrix-multiply speed.

    python benchmarks/conv_roofline.py [--threads 2] [--repeats 15]

The peer is a 2048 x 2048 float32 matrix product (``torch.mm``, the same oneDNN/BLAS threads),
measured in the same run: the practical float32 peak of the machine. Each row is one of the
VUNet's costliest convolutions at the `cpu` preset's batch (16), in the memory format
``exdof train`` uses (channels-last) and in NCHW, forward and backward (input and weight
gradients), in GFLOP/s (a multiply-add counted as 2 FLOPs; backward as twice the forward's).
A convolution near the peer's rate cannot be made much faster in float32: a training step
dominated by such convolutions gains speed only from a lower precision (bf16 where the CPU has
it, see ``OptimConfig.precision``) or from fewer FLOPs. Medians over ``--repeats`` timings.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

#: (batch, in channels, out channels, kernel, stride, input height, input width): the VUNet
#: encoder/decoder convolutions that take most of a `cpu` preset step (torch.profiler).
CONVS = (
    (16, 256, 128, 3, 1, 16, 16),
    (16, 32, 64, 4, 2, 64, 64),
    (16, 64, 128, 4, 2, 32, 32),
    (16, 256, 128, 3, 1, 8, 8),
)


def _median_s(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def conv_rates(spec: tuple[int, ...], channels_last: bool, repeats: int) -> tuple[float, float]:
    """Forward and backward GFLOP/s of one convolution."""
    b, cin, cout, k, stride, h, w = spec
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    conv = torch.nn.Conv2d(cin, cout, k, stride=stride, padding=(k - 1) // 2).to(memory_format=fmt)
    x = torch.randn(b, cin, h, w).to(memory_format=fmt).requires_grad_(True)
    y = conv(x)
    flops = 2.0 * y.numel() * cin * k * k
    grad = torch.ones_like(y)
    fwd = _median_s(lambda: conv(x), repeats)

    def backward():
        torch.autograd.grad(conv(x), (x, conv.weight), grad)

    both = _median_s(backward, repeats)
    return flops / fwd / 1e9, 2 * flops / max(both - fwd, 1e-9) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    peak = 2 * 2048**3 / _median_s(lambda: torch.mm(a, b), args.repeats) / 1e9
    bf16 = torch.ops.mkldnn._is_mkldnn_bf16_supported()
    print(f"torch {torch.__version__}, {args.threads} threads, native bf16: {bf16}")
    print(
        "| convolution (B, Cin, Cout, k, stride, H, W) | format | forward GFLOP/s | backward GFLOP/s"
        " | forward / peer | backward / peer |"
    )
    print("|---|---|---:|---:|---:|---:|")
    print(f"| peer: 2048x2048 float32 matmul | - | {peak:.0f} | - | 1.00x | - |")
    for spec in CONVS:
        for cl in (True, False):
            f, bw = conv_rates(spec, cl, args.repeats)
            fmt = "channels-last" if cl else "NCHW"
            print(f"| {spec} | {fmt} | {f:.0f} | {bw:.0f} | {f / peak:.2f}x | {bw / peak:.2f}x |")


if __name__ == "__main__":
    main()
