"""tools.bench.count: the operations are the kernels' instructions x columns, the categories add up, and floor (a)
is below the time measured (by construction: the best rate seen times the operations asked for)."""

import numpy as np
import pytest

from dmpc.problem import kernel_instructions, kernels
from tools.bench.count import CATEGORIES, Count, category, count, floor_rows, ops_rows, time_rows

AGENTS, HORIZON = 2, 5


@pytest.fixture(scope="module")
def counted() -> Count:
    linalg = dict(vars(np.linalg))
    got = count(AGENTS, HORIZON, "none", warm_steps=2, steps=2)
    assert dict(vars(np.linalg)) == linalg, "numpy.linalg's functions were not restored"
    assert not any("get" in vars(m) for m in kernels(AGENTS, HORIZON).all()), "a kernel's get was not restored"
    return got


def test_every_kernel_is_in_one_category():
    assert {category(k) for k in kernel_instructions(AGENTS, HORIZON)} == set(CATEGORIES)


def test_operations_are_instructions_per_column_times_columns(counted):
    instructions = kernel_instructions(AGENTS, HORIZON)
    assert counted.instructions == instructions
    assert set(counted.columns) == set(instructions)
    assert counted.ops == {k: instructions[k] * counted.columns[k] for k in instructions}


def test_the_categories_add_up_to_the_total_and_every_count_is_positive(counted):
    assert counted.iterations == 2 * 3
    for table in (counted.calls, counted.columns, counted.computed, counted.ops, counted.native_s):
        parts = [counted.per_iteration(table, c) for c in CATEGORIES]
        assert sum(parts) == pytest.approx(counted.per_iteration(table))
        assert all(p > 0 for p in parts), parts
    assert min(counted.wall_s, counted.cpu_s, counted.linalg_s, counted.codec_s, counted.rate_ns,
               counted.one_column_ns) > 0
    assert min(counted.needed_ops.values()) > 0 and counted.forward_over_reverse > 0


def test_a_call_computes_at_least_the_columns_it_was_asked_for(counted):
    for k in counted.columns:
        assert counted.calls[k] <= counted.columns[k] <= counted.computed[k]


def test_floor_a_is_below_the_native_time_and_the_measured_time(counted):
    native = sum(counted.native_s.values()) / counted.iterations
    assert 0 < counted.best_ns <= min(counted.rate_ns, counted.one_column_ns)
    assert 0 < counted.floor_a_s <= native <= counted.wall_s / counted.iterations
    assert 0 < counted.floor_b_s(senders_values=True) < counted.floor_b_s()
    assert counted.python_s == pytest.approx(counted.wall_s - counted.iterations * native - counted.codec_s
                                             - counted.linalg_s)


def test_each_table_has_a_row_per_count_with_its_header_cells(counted):
    for rows, n in ((ops_rows([counted, counted]), 2), (time_rows([counted]), 1), (floor_rows([counted]), 1)):
        cells = rows[0].count("|")
        assert len(rows) == 2 + n and all(r.count("|") == cells for r in rows)
