#!/usr/bin/env python3
"""The kernel figures behind docs/benchmarks.md's notes on the 64x64 update ("Update at 64x64:
what the tables say, and what was tried"), timed in PyTorch on the libtorch the agent links
(.venv's torch), one thread, at dmc-cpu v2's shapes (batch 128, 9x64x64 pixels, 16 channels,
a 16x25x25 encoder output):

- the trunk's 10000->50 product in fp32 and bf16, and a 2048^2 product in fp32 (MKL's sgemm);
- a 256^3 float32 product on MKL and on oneDNN (`torch.backends.mkldnn.matmul.fp32_precision`
  "ieee" against "bf16", what `cp3er_agent::matmul` sets), with each one's error against float64;
- the same product as a 25x25 convolution over the encoder's map, forward and backward;
- ReLU's backward on a conv output, fp32 and bf16;
- the random shift as one gather, against replicate padding by index_select plus per-sample
  crops (the dropped variant).

    GLIBC_TUNABLES=glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=536870912 \\
        OMP_NUM_THREADS=1 taskset -c 1 .venv/bin/python scripts/experiments/update_kernels.py

(The tunables are the agent's heap settings, `cp3er_agent::heap`; without them the large
temporaries fault their pages in again and the shift's figures double.) Rerun with
MKL_ENABLE_INSTRUCTIONS=AVX512 or MKL_DEBUG_CPU_TYPE=5 to see MKL's path not change.
"""
from __future__ import annotations

import time

import torch


def ms(f, n: int = 20) -> float:
    """Median milliseconds of `f` over `n` calls after two warm-ups."""
    f()
    f()
    ts = []
    for _ in range(n):
        s = time.perf_counter()
        f()
        ts.append(time.perf_counter() - s)
    return sorted(ts)[n // 2] * 1e3


def main() -> None:
    torch.set_num_threads(1)
    b, c, o = 128, 16, 25
    cl = torch.channels_last
    x = torch.randn(b, c * o * o)
    w = torch.randn(50, c * o * o)
    for dt in (torch.float32, torch.bfloat16):
        xx, ww = x.to(dt), w.to(dt)
        t = ms(lambda: xx @ ww.t())
        print(f"trunk 10000->50 {dt}: {t:.2f} ms, {2 * b * 10000 * 50 / t / 1e6:.0f} GFLOP/s")
    a = torch.randn(2048, 2048)
    print(f"2048^2 fp32 product: {2 * 2048 ** 3 / ms(lambda: a @ a, 5) / 1e6:.0f} GFLOP/s")
    p, q = torch.randn(256, 256), torch.randn(256, 256)
    ref = p.double() @ q.double()
    for name, prec in (("MKL", "ieee"), ("oneDNN", "bf16")):
        torch.backends.mkldnn.matmul.fp32_precision = prec
        err = ((p @ q).double() - ref).abs().max() / ref.abs().max()
        t = ms(lambda: p @ q, 200)
        print(f"256^3 fp32 product on {name}: {t:.3f} ms, {2 * 256 ** 3 / t / 1e6:.0f} GFLOP/s, "
              f"error {err:.1e} of the result's scale")
    torch.backends.mkldnn.matmul.fp32_precision = "ieee"

    h = torch.randn(b, c, o, o).contiguous(memory_format=cl).requires_grad_()
    wt = torch.randn(50, c * o * o, requires_grad=True)
    bias = torch.zeros(50, requires_grad=True)

    def linear_fb():
        y = torch.nn.functional.linear(h.flatten(1), wt, bias)
        torch.autograd.grad(y.sum(), [h, wt, bias])

    def conv_fb():
        y = torch.conv2d(h, wt.view(50, c, o, o), bias)
        torch.autograd.grad(y.sum(), [h, wt, bias])

    with torch.no_grad():
        lf = ms(lambda: torch.nn.functional.linear(h.flatten(1), wt, bias))
        cf = ms(lambda: torch.conv2d(h, wt.view(50, c, o, o), bias))
    lb, cb = ms(linear_fb) - lf, ms(conv_fb) - cf
    print(f"trunk as product: forward {lf:.2f} ms, backward {lb:.2f} ms; "
          f"as a 25x25 conv: forward {cf:.2f} ms, backward {cb:.2f} ms")

    for dt in (torch.float32, torch.bfloat16):
        y = torch.randn(b, c, 31, 31).contiguous(memory_format=cl).to(dt).relu()
        g = torch.randn_like(y)
        t = ms(lambda: torch.ops.aten.threshold_backward(g, y, 0))
        print(f"ReLU backward on a 16x31x31 map, {dt}: {t:.2f} ms")

    px = torch.randint(0, 256, (b, 9, 64, 64), dtype=torch.uint8)
    s = torch.randint(-4, 5, (b, 2))
    sl = s.tolist()

    def gather():
        dy, dx = s[:, 0].view(b, 1, 1), s[:, 1].view(b, 1, 1)
        rows = (torch.arange(64).view(1, 64, 1) + dy).clamp(0, 63)
        cols = (torch.arange(64).view(1, 1, 64) + dx).clamp(0, 63)
        idx = (rows * 64 + cols).view(b, 1, 64 * 64).expand(b, 9, 64 * 64)
        return px.view(b, 9, 64 * 64).gather(2, idx)

    pad_idx = (torch.arange(72) - 4).clamp(0, 63)
    padded = px.index_select(2, pad_idx).index_select(3, pad_idx)

    def crops():
        return torch.stack([padded[i, :, 4 + sl[i][0]:68 + sl[i][0], 4 + sl[i][1]:68 + sl[i][1]]
                            for i in range(b)])

    print(f"shift as one gather: {ms(gather):.2f} ms; as replicate padding by index_select "
          f"{ms(lambda: px.index_select(2, pad_idx).index_select(3, pad_idx)):.2f} ms "
          f"plus crops {ms(crops):.2f} ms")


if __name__ == "__main__":
    main()
