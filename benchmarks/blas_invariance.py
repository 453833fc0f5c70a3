"""Does this machine's BLAS give a row the same bits whatever batch it sits in? (the premise of MIN_ROWS)

    python benchmarks/blas_invariance.py            # this process's configuration
    python benchmarks/blas_invariance.py --all      # also MKL's AVX2 / SSE4.2 code paths and 2 threads

The arena promises that an episode played alone through the AEC env (its agent batches padded to
``osrl_arena.env.play.MIN_ROWS`` rows, the row at position 0) and the same episode played among many in
the batched engine (row i of a batch of n) give the same record. That holds only if a row's MLP output and
input-gradient do not depend on the batch size or the row's position in it. For each batch size M this
prints how many sampled rows differ, bitwise, from the same row at position 0 of a MIN_ROWS batch (a
256-256 MLP with tanh output, forward and input-gradient, float32). 0 everywhere: the promise holds here.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

SIZES = (16, 32, 48, 64, 15, 50, 100, 256)


def probe(threads: int) -> dict[int, int]:
    import torch

    from osrl_arena.env.play import MIN_ROWS

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(11, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, 3),
        torch.nn.Tanh(),
    )

    def fwd(batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = batch.clone().requires_grad_(True)
        y = net(batch)
        (g,) = torch.autograd.grad(y.pow(2).sum(), batch)
        return y.detach(), g

    x = torch.randn(max(SIZES) + MIN_ROWS, 11)
    pad = x[-MIN_ROWS:]
    out = {}
    for m in SIZES:
        y, g = fwd(x[:m])
        bad = 0
        for p in range(0, m, 3):
            alone = pad.clone()
            alone[0] = x[p]
            y0, g0 = fwd(alone)
            bad += not (torch.equal(y[p], y0[0]) and torch.equal(g[p], g0[0]))
        out[m] = bad
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as tournaments use)")
    parser.add_argument("--all", action="store_true", help="also run MKL's AVX2 and SSE4.2 paths, 1 and 2 threads")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.json:
        import json

        print(json.dumps(probe(args.threads)))
        return 0
    configs = [("this machine's default", {}, args.threads)]
    if args.all:
        configs = [(isa, {} if isa == "default" else {"MKL_ENABLE_INSTRUCTIONS": isa}, t)
                   for isa in ("default", "AVX2", "SSE4_2") for t in (1, 2)]
    print(f"rows differing from the same row alone (sampled every 3rd row), by batch size {SIZES}")
    for name, env, threads in configs:
        proc = subprocess.run([sys.executable, __file__, "--json", "--threads", str(threads)], capture_output=True,
                              text=True, env={**os.environ, **env})
        if proc.returncode != 0:
            print(f"{name:>24} threads={threads}: failed: {proc.stderr.strip().splitlines()[-1:]}")
            continue
        import json

        res = {int(k): v for k, v in json.loads(proc.stdout).items()}
        verdict = "holds" if not any(res.values()) else "BROKEN"
        print(f"{name:>24} threads={threads}: " + " ".join(f"{m}:{res[m]}" for m in SIZES) + f"  -> {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
