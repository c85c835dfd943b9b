"""VQ-Mamba benchmark: parameter counts, CPU forward latency at the paper preset, and the
selective scan's forward / forward+backward time against the plain sequential loop.

    python benchmarks/bench_vqmamba.py                 # everything
    python benchmarks/bench_vqmamba.py --skip-models   # scan only
    python benchmarks/bench_vqmamba.py --widths 64 256 --length 2500 --repeats 3

The baseline ("reference") is the sequential recurrence in eager PyTorch recorded by autograd,
run in the same process; the other forms are reported as time and as speed-up over it.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from fsfnet.models.predictor import Predictor, PredictorConfig
from fsfnet.models.scan import selective_scan
from fsfnet.models.tokenizer import Tokenizer, TokenizerConfig


def timed(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Median seconds of ``fn`` over ``repeats`` runs after one warm-up run."""
    fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def scan_inputs(width: int, length: int, state: int, device: torch.device) -> list[torch.Tensor]:
    """Inputs of a Mamba block's scan: ``width`` is d_inner (batch 1, as at batch size 1)."""
    gen = torch.Generator().manual_seed(0)
    u = torch.randn(1, width, length, generator=gen)
    delta = torch.randn(1, width, length, generator=gen) * 0.5 - 2.0
    A = -torch.arange(1.0, state + 1).repeat(width, 1)
    B = torch.randn(1, state, length, generator=gen)
    C = torch.randn(1, state, length, generator=gen)
    D = torch.ones(width)
    z = torch.randn(1, width, length, generator=gen)
    bias = torch.zeros(width)
    return [t.to(device) for t in (u, delta, A, B, C, D, z, bias)]


def bench_scan(
    widths: list[int], length: int, state: int, repeats: int, device: torch.device
) -> None:
    methods = ["reference", "loop", "chunked"] + (["fused"] if device.type == "cpu" else [])
    if device.type == "cuda":
        from fsfnet.models import scan

        if scan._mamba_ssm_scan is not None:
            methods.append("mamba_ssm")
    print(f"\n## Selective scan on {device} (L = {length}, N = {state}, batch 1)\n")
    print("| d_inner | form | forward ms | x ref | fwd+bwd ms | x ref |")
    print("| ---: | --- | ---: | ---: | ---: | ---: |")
    for width in widths:
        inputs = scan_inputs(width, length, state, device)
        base: dict[str, float] = {}
        for method in methods:

            def forward(method: str = method, inputs: list = inputs) -> None:
                with torch.no_grad():
                    selective_scan(*inputs, delta_softplus=True, method=method)

            def forward_backward(method: str = method, inputs: list = inputs) -> None:
                leaves = [t.clone().requires_grad_(i in (0, 1, 3, 4)) for i, t in enumerate(inputs)]
                selective_scan(*leaves, delta_softplus=True, method=method).sum().backward()

            fwd = timed(forward, repeats, device)
            both = timed(
                forward_backward, max(1, repeats // 2 if method == "reference" else repeats), device
            )
            base.setdefault("fwd", fwd)
            base.setdefault("both", both)
            print(
                f"| {width} | {method} | {fwd * 1e3:.1f} | {base['fwd'] / fwd:.2f} "
                f"| {both * 1e3:.1f} | {base['both'] / both:.2f} |"
            )


def bench_models(repeats: int, device: torch.device) -> None:
    print(f"\n## Paper preset on {device} (batch 1, 4 frames of 200 x 200 x 16)\n")
    torch.manual_seed(0)
    tokenizer = Tokenizer(TokenizerConfig.paper(), height=16).to(device).eval()
    sizes = {"num_codes": 512, "code_dim": 128, "history": 4, "future": 4}  # the paper's
    predictor = Predictor(PredictorConfig.paper(), **sizes).to(device).eval()
    frames = torch.randint(0, 18, (1, 4, 200, 200, 16), device=device)
    codes = torch.randint(0, 512, (1, 4, 50, 50), device=device)
    rows = [
        ("tokenizer", tokenizer, lambda: tokenizer(frames)),
        ("  encode", tokenizer, lambda: tokenizer.encode(frames)),
        ("  decode", tokenizer, lambda: tokenizer.decode(codes)),
        ("predictor", predictor, lambda: predictor(codes)),
    ]
    print("| part | parameters | forward s |")
    print("| --- | ---: | ---: |")
    for name, module, fn in rows:
        params = sum(p.numel() for p in module.parameters())

        def run(fn: Callable[[], object] = fn) -> None:
            with torch.no_grad():
                fn()

        print(f"| {name} | {params:,} | {timed(run, repeats, device):.2f} |")
    tiny = sum(p.numel() for p in Tokenizer(TokenizerConfig.tiny(), height=16).parameters())
    tiny_sizes = {**sizes, "code_dim": TokenizerConfig.tiny().code_dim}
    tiny_pred = sum(p.numel() for p in Predictor(PredictorConfig.tiny(), **tiny_sizes).parameters())
    print(f"\ntiny preset: tokenizer {tiny:,} parameters, predictor {tiny_pred:,}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--widths", type=int, nargs="+", default=[64, 256, 512])
    parser.add_argument("--length", type=int, default=2500)
    parser.add_argument("--state", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-models", action="store_true")
    parser.add_argument("--skip-scan", action="store_true")
    args = parser.parse_args()
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
    if not args.skip_scan:
        bench_scan(args.widths, args.length, args.state, args.repeats, device)
    if not args.skip_models:
        bench_models(args.repeats, device)


if __name__ == "__main__":
    main()
