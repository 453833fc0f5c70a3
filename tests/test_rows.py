"""The batch layout and the blocked forward (osrl_arena.rows): a row's numbers depend on its own inputs and its
position only. tests/test_engine.py plays whole episodes under other BLAS settings."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from osrl_arena.rows import BLOCK, PAD_SEED, blocked, layout, layout_seeds, live_blocks, occurrence, place, spread


def test_occurrence_counts_earlier_equal_entries():
    assert occurrence(np.array([5, 3, 5, 5, 3, 9])).tolist() == [0, 0, 1, 2, 1, 0]
    assert occurrence(np.array([], dtype=np.int64)).tolist() == []


def test_layout_puts_each_seed_at_its_residue():
    rows, n = layout([0, 1, 16, 3, 32, 17])
    assert rows.tolist() == [0, 1, 16, 3, 32, 17] and n == 48
    rows, n = layout(range(100, 164))  # 64 consecutive seeds fill four blocks exactly
    assert n == 64 and sorted(rows.tolist()) == list(range(64))
    assert all(r % BLOCK == s % BLOCK for r, s in zip(rows, range(100, 164)))
    rows, n = layout([2**62 + 5])  # big seeds: residue, not overflow
    assert rows.tolist() == [5] and n == BLOCK
    assert layout([])[1] == 0


def test_spread_and_layout_seeds_fill_the_other_rows():
    rows, n = layout([3, 19])
    batch = spread(np.array([[1.0, 2.0], [3.0, 4.0]]), rows, n)
    assert batch.shape == (32, 2) and batch[3].tolist() == [1.0, 2.0] and batch[19].tolist() == [3.0, 4.0]
    assert (batch[[0, 31]] == [1.0, 2.0]).all()  # filler repeats the first episode's row
    seeds = layout_seeds([111, 222], rows, n)
    assert seeds[3] == 111 and seeds[19] == 222 and seeds[0] == PAD_SEED and len(set(seeds)) == 32


def test_place_keeps_positions_and_separates_repeats():
    ids = np.array([5, 20, 5, 37, 20, 5])
    target, n = place(ids)
    assert (target % BLOCK == ids % BLOCK).all()
    assert len(set(target.tolist())) == len(ids)  # repeats get blocks of their own
    assert n == BLOCK * 6  # first occurrences: blocks of 5, 20, 37; second: of 5, 20; third: of 5
    with pytest.raises(ValueError, match="non-negative"):
        place(np.array([-1]))


def _net():
    torch.manual_seed(0)
    return torch.nn.Sequential(
        torch.nn.Linear(11, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.ReLU(), torch.nn.Linear(64, 3)
    )


def _out_grad(fn, x):
    x = x.clone().requires_grad_(True)
    y = fn(x)
    return y.detach(), torch.autograd.grad(y.pow(2).sum(), x)[0]


@pytest.mark.parametrize("m", [1, 5, 16, 17, 40, 64])
def test_blocked_rows_equal_the_row_alone_at_its_position(m):
    net, rng = _net(), np.random.default_rng(m)
    x = torch.as_tensor(rng.normal(size=(m, 11)), dtype=torch.float32)
    for ids in (None, rng.integers(0, 4 * BLOCK, size=m)):
        y, g = _out_grad(lambda t: blocked(net, t, row_ids=ids), x)
        assert y.shape == (m, 3) and g.shape == x.shape
        pos = np.arange(m) if ids is None else ids
        for k in range(m):
            block = torch.as_tensor(rng.normal(size=(BLOCK, 11)), dtype=torch.float32)  # any filler
            block[pos[k] % BLOCK] = x[k]
            yk, gk = _out_grad(net, block)
            assert torch.equal(yk[pos[k] % BLOCK], y[k]) and torch.equal(gk[pos[k] % BLOCK], g[k])


def test_blocked_calls_fn_on_full_blocks_only_and_takes_several_inputs():
    shapes = []

    def fn(a, b):
        shapes.append((a.shape[0], b.shape[0]))
        return a + b

    a, b = torch.randn(37, 2), torch.randn(37, 2)
    assert torch.equal(blocked(fn, a, b), a + b)
    assert shapes == [(BLOCK, BLOCK)] * 3
    shapes.clear()
    ids = np.array([0, 1, 40, 41])  # two used blocks of three: the empty one is not computed
    assert torch.equal(blocked(fn, a[:4], b[:4], row_ids=ids), a[:4] + b[:4])
    assert shapes == [(BLOCK, BLOCK)] * 2
    assert blocked(fn, a[:0], b[:0]).shape == (0, 2)  # no rows: one plain call
    with pytest.raises(ValueError, match="3 entries for 4 rows"):
        blocked(fn, a[:4], b[:4], row_ids=np.array([0, 1, 2]))


def test_finished_blocks_are_skipped_and_live_rows_keep_their_numbers():
    """Inside live_blocks, the dead blocks of a batch (and their rows among row_ids, copies included) are not
    computed and come back as zeros; every live row gets exactly the numbers of the full computation."""
    net, rng = _net(), np.random.default_rng(3)
    n_rows = 3 * BLOCK
    x = torch.as_tensor(rng.normal(size=(n_rows, 11)), dtype=torch.float32)
    live = np.array([False, True, True])
    calls = []

    def counted(t):
        calls.append(t.shape[0])
        return net(t)

    ids_cases = (None, np.r_[np.arange(n_rows), np.arange(n_rows)], np.array([1, 20, 40, 1, 47]))
    for ids in ids_cases:
        xs = x if ids is None else x[torch.as_tensor(ids)]
        full_y, full_g = _out_grad(lambda t: blocked(net, t, row_ids=ids), xs)
        calls.clear()
        with live_blocks(n_rows, live):
            y, g = _out_grad(lambda t: blocked(counted, t, row_ids=ids), xs)
        pos = np.arange(n_rows) if ids is None else ids
        on = torch.as_tensor(live[pos // BLOCK])
        assert torch.equal(y[on], full_y[on]) and torch.equal(g[on], full_g[on])
        assert not y[~on].any() and not g[~on].any()
        assert all(c == BLOCK for c in calls) and len(calls) < (len(pos) + BLOCK - 1) // BLOCK + 2
    calls.clear()
    with live_blocks(n_rows, live):
        blocked(counted, x[: 2 * BLOCK])  # not this batch's row count: every row computed
    assert calls == [BLOCK, BLOCK]
