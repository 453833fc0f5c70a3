"""Does this machine's BLAS give a row the same bits whatever batch it sits in? The arena does not rely on it.

    python benchmarks/blas_invariance.py            # this process's configuration
    python benchmarks/blas_invariance.py --all      # also MKL's AVX2 / SSE4.2 code paths and 2 threads

The arena promises that an episode played alone through the AEC env and the same episode played among many
in the batched engine give the same record. A plain forward would need a row's MLP output and input-gradient
not to depend on the batch size or the row's position in it; :func:`osrl_arena.rows.blocked` (16-row blocks,
each row at its own position) needs nothing of the BLAS. For each batch size M this prints how many sampled
rows differ, bitwise, from the same row alone (a 256-256 MLP with tanh output, forward and input-gradient,
float32): ``plain`` compares the plain forward of M rows with the row at the same position of a 16-row
batch, ``blocked`` the blocked forward. ``blocked`` must be 0 everywhere; ``plain`` is this BLAS's property.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

SIZES = (16, 32, 48, 64, 15, 50, 100, 256)


def probe(threads: int) -> dict[str, dict[int, int]]:
    import torch

    from osrl_arena.rows import BLOCK, blocked

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(11, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, 3),
        torch.nn.Tanh(),
    )

    def fwd(batch: torch.Tensor, fn) -> tuple[torch.Tensor, torch.Tensor]:
        batch = batch.clone().requires_grad_(True)
        y = fn(batch)
        (g,) = torch.autograd.grad(y.pow(2).sum(), batch)
        return y.detach(), g

    x = torch.randn(max(SIZES) + BLOCK, 11)
    pad = x[-BLOCK:]
    out: dict[str, dict[int, int]] = {"plain": {}, "blocked": {}}
    for kind, fn in (("plain", net), ("blocked", lambda t: blocked(net, t))):
        for m in SIZES:
            y, g = fwd(x[:m], fn)
            bad = 0
            for p in range(0, m, 3):
                alone = pad.clone()
                alone[p % BLOCK] = x[p]
                y0, g0 = fwd(alone, net)
                bad += not (torch.equal(y[p], y0[p % BLOCK]) and torch.equal(g[p], g0[p % BLOCK]))
            out[kind][m] = bad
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

        for kind, counts in json.loads(proc.stdout).items():
            res = {int(k): v for k, v in counts.items()}
            verdict = "same bits" if not any(res.values()) else "DIFFER"
            print(f"{name:>24} threads={threads} {kind:>8}: " + " ".join(f"{m}:{res[m]}" for m in SIZES) + f"  -> {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
