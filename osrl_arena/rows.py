"""Batch invariance by construction: every network forward on 16-row blocks, every row at its own position.

An episode must give the same numbers played alone through the AEC env as among 63 others in lockstep. A
BLAS computes the rows of a matrix product independently, but *how* it computes one (kernel, tiling,
summation order) may depend on the matrix shape and on where in it the row sits: MKL's AVX-512 path gives a
row the same bits in any batch of 15 rows or more, its AVX2 and SSE4.2 paths do not
(``benchmarks/blas_invariance.py``). So the arena never relies on a BLAS property:

1. **One shape.** Every torch network the shipped agents play with runs through :func:`blocked`: ``fn`` is
   called on blocks of exactly :data:`BLOCK` rows, never on any other row count, so every operation inside it
   (GEMMs, activations, normalisers) always sees the same shapes.
2. **One position.** An episode's row sits at position ``seed % BLOCK`` of its block in every driver (the AEC
   env, :func:`osrl_arena.env.batch.play_batch`, the role views): :func:`layout`. The rows of one block
   never mix, so a row's result depends on its own inputs, its position and the BLAS configuration only.
3. **Subsets keep positions.** An attack that evaluates some rows only (those it may attack, or two copies
   of them) passes their positions in the agent's batch as ``row_ids``: :func:`blocked` puts each row back at
   its position (copies in separate blocks) and computes only the blocks that hold a row.

A driver whose batch holds finished episodes says which blocks still hold a live one (:func:`live_blocks`);
inside it, :func:`blocked` computes only those blocks and gives zeros for the rows of the others (a finished
row's output is discarded), so a batch whose episodes have ended costs nothing in the networks. A live block's
computation is unchanged: it is the same 16 rows at the same positions. Inside an agent's ``act``, a tensor of
exactly the batch's row count passed without ``row_ids`` is taken to be the batch's rows in order (as every
agent here passes it); anything else names its rows with ``row_ids``.

``tests/test_engine.py`` plays the same episodes alone and batched under MKL's AVX2 and SSE4.2 paths and two
threads, and compares every record bit for bit. A custom torch agent keeps the promise by calling its
network through :func:`blocked` too.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Any, Callable, Iterator, Sequence

import numpy as np

#: Rows per network call.
BLOCK = 16
#: RNG seed base of the filler rows of a layout (they never affect a real row: agents keep one RNG per row).
PAD_SEED = 0x05A1


def occurrence(keys: np.ndarray) -> np.ndarray:
    """For each entry of ``keys`` (1-D ints), how many equal entries come before it."""
    keys = np.asarray(keys, dtype=np.int64)
    order = np.argsort(keys, kind="stable")
    ranked = keys[order]
    starts = np.r_[0, np.flatnonzero(np.diff(ranked)) + 1] if len(keys) else np.zeros(0, np.int64)
    sizes = np.diff(np.r_[starts, len(keys)])
    occ = np.empty(len(keys), dtype=np.int64)
    occ[order] = np.arange(len(keys)) - np.repeat(starts, sizes)
    return occ


def layout(seeds: Sequence[int]) -> tuple[np.ndarray, int]:
    """The batch rows of episodes ``seeds``: ``(row of each seed, rows in all)``.

    Episode ``s`` sits at a row ``r`` with ``r % BLOCK == s % BLOCK``; the k-th seed of a residue goes into
    block k. ``BLOCK`` consecutive seeds fill one block exactly. The other rows are filler.
    """
    residue = np.array([int(s) % BLOCK for s in seeds], dtype=np.int64)
    if len(residue) == 0:
        return residue, 0
    block = occurrence(residue)
    return block * BLOCK + residue, int(block.max() + 1) * BLOCK


def spread(values: np.ndarray, rows: np.ndarray, n_rows: int, fill: np.ndarray | None = None) -> np.ndarray:
    """``values`` (n, ...) at ``rows`` of an (n_rows, ...) batch; filler rows repeat ``fill`` (default values[0])."""
    values = np.asarray(values)
    out = np.empty((n_rows, *values.shape[1:]), dtype=values.dtype)
    out[...] = values[0] if fill is None else fill
    out[rows] = values
    return out


def layout_seeds(role_seeds: Sequence[int], rows: np.ndarray, n_rows: int) -> list[int]:
    """One RNG seed per batch row: ``role_seeds[i]`` at ``rows[i]``, ``PAD_SEED + row`` on filler rows."""
    out = [PAD_SEED + r for r in range(n_rows)]
    for seed, row in zip(role_seeds, rows):
        out[int(row)] = int(seed)
    return out


def place(row_ids: np.ndarray) -> tuple[np.ndarray, int]:
    """Where :func:`blocked` puts each row: ``(target row of each, rows in all)``.

    Row k goes to position ``row_ids[k] % BLOCK`` of a block; rows sharing a block of the agent's batch share
    a block here, a repeated id goes to a block of its own. Blocks that hold no row are left out.
    """
    ids = np.asarray(row_ids, dtype=np.int64)
    if ids.ndim != 1 or (len(ids) and ids.min() < 0):
        raise ValueError(f"row_ids must be a 1-D array of non-negative row positions, got {row_ids!r}")
    if len(ids) and (len(ids) == 1 or bool(np.all(ids[1:] > ids[:-1]))):
        # Increasing ids (the usual case: some rows of the batch, in order): no repeats, so each used block of
        # the batch is one block here, in order; the same answer as below without its sort.
        blocks = ids // BLOCK
        dense = np.concatenate([[0], np.cumsum(blocks[1:] != blocks[:-1])])
        return dense * BLOCK + ids % BLOCK, (int(dense[-1]) + 1) * BLOCK
    key = occurrence(ids) * (int(ids.max()) // BLOCK + 1) + ids // BLOCK
    _, block = np.unique(key, return_inverse=True)
    return block.reshape(-1) * BLOCK + ids % BLOCK, (int(block.max()) + 1) * BLOCK


#: The live blocks of the batch being acted on (:func:`live_blocks`): ``(rows in the batch, bool per block)``.
_LIVE: tuple[int, np.ndarray] | None = None


@contextmanager
def live_blocks(n_rows: int, live: np.ndarray | None) -> Iterator[None]:
    """Within this context, :func:`blocked` computes only the blocks of an ``n_rows`` batch where ``live`` (one
    bool per block) is set: on tensors of ``n_rows`` rows, or on rows given by ``row_ids`` into such a batch.
    ``live=None`` (or every block live) changes nothing."""
    global _LIVE
    before = _LIVE
    _LIVE = None if live is None or bool(np.all(live)) else (int(n_rows), np.asarray(live, dtype=bool))
    try:
        yield
    finally:
        _LIVE = before


def _dead_rows(n: int, row_ids: np.ndarray | None) -> np.ndarray | None:
    """Per row of a :func:`blocked` call, whether it lies in a block the driver marked finished (None: none do)."""
    if _LIVE is None:
        return None
    n_rows, live = _LIVE
    if row_ids is None:
        if n != n_rows:
            return None
        dead = ~np.repeat(live, BLOCK)
    else:
        ids = np.asarray(row_ids, dtype=np.int64)
        if len(ids) != n or (len(ids) and (ids.min() < 0 or ids.max() >= n_rows)):
            return None
        dead = ~live[ids // BLOCK]
    return dead if dead.any() else None


def blocked(fn: Callable[..., Any], *xs: Any, row_ids: np.ndarray | None = None) -> Any:
    """``fn(*xs)`` (torch tensors with a leading row axis) computed on :data:`BLOCK`-row blocks only.

    Without ``row_ids`` row k sits at position ``k % BLOCK`` (the batch is padded with zero rows to whole
    blocks); with them, at ``row_ids[k] % BLOCK`` (see :func:`place`). Differentiable: the blocks' graphs
    are joined by ``torch.cat`` and indexing.
    """
    import torch

    n = xs[0].shape[0]
    dead = _dead_rows(n, row_ids)
    if dead is None:
        return _blocked(fn, *xs, row_ids=row_ids)
    keep = np.flatnonzero(~dead)
    ids = np.arange(n) if row_ids is None else np.asarray(row_ids)
    k = torch.as_tensor(keep)
    out = _blocked(fn, *(x[k] for x in xs), row_ids=ids[keep])
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"blocked: fn must return a tensor with a leading row axis, got {type(out).__name__}")
    return out.new_zeros((n, *out.shape[1:])).index_copy(0, k, out)


def _blocked(fn: Callable[..., Any], *xs: Any, row_ids: np.ndarray | None = None) -> Any:
    """:func:`blocked` on every row given (no live-block test: the rows are what they are)."""
    import torch

    n = xs[0].shape[0]
    if n == 0 or (row_ids is None and n == BLOCK):
        return fn(*xs)  # no rows, or exactly one block: one call
    if row_ids is None and n % BLOCK == 0:
        return torch.cat([fn(*(x[i : i + BLOCK] for x in xs)) for i in range(0, n, BLOCK)])
    ids = np.arange(n) if row_ids is None else np.asarray(row_ids)
    if len(ids) != n:
        raise ValueError(f"row_ids has {len(ids)} entries for {n} rows")
    target, n_rows = place(ids)
    if n_rows == n and np.array_equal(target, np.arange(n)):  # already in place (e.g. all rows, or copies of them)
        return _blocked(fn, *xs)
    t = torch.as_tensor(target)
    full = [x.new_zeros((n_rows, *x.shape[1:])).index_copy(0, t, x) for x in xs]
    return _blocked(fn, *full)[t]


def numerics_fingerprint() -> str:
    """A short hash of the bits this process's floating point gives for what the agents compute: a 16-row blocked
    float32 MLP (GEMM, ReLU, tanh) forward and input gradient, as the torch and BLAS configuration of this
    process (CPU's kernel paths, threads) computes them, and a float64 numpy reduction.

    An episode's last bits depend on this, and through a chaotic task on far more than the last bits, so a
    figure recorded as a replay (a card's episode played again) is keyed by the fingerprint it was recorded
    under: two processes with different fingerprints do not replay each other's episodes.
    """
    import hashlib

    import torch

    gen = torch.Generator().manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(17, 400), torch.nn.ReLU(), torch.nn.Linear(400, 300), torch.nn.ReLU(), torch.nn.Linear(300, 6),
        torch.nn.Tanh(),
    )
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.1)
    x = torch.randn(3 * BLOCK, 17, generator=gen).requires_grad_(True)
    with torch.enable_grad():
        y = blocked(net, x)
        (g,) = torch.autograd.grad(y.pow(2).sum(), x)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(64, 111))
    h = hashlib.sha256()
    for a in (y.detach().numpy(), g.numpy(), np.sum(np.square(z), axis=1), z @ z[0]):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]
