"""The schedule: Williams squares, verified balance, refusals, determinism."""

from __future__ import annotations

import hashlib
import itertools
import subprocess
import sys
from collections import Counter
from dataclasses import replace

import pytest

from study.config.protocol import parse_protocol
from study.design.schedule import (
    ScheduleDesign,
    balanced_unit,
    build_schedule,
    verify_balance,
    williams_square,
)
from study.errors import UnbalancedError
from tests.study.conftest import REPO


def _design(methods, environments, participants, sets=3, seed=11):
    return ScheduleDesign(
        methods=tuple(methods),
        environments=tuple(environments),
        labels={m: f"Mode {chr(65 + i)}" for i, m in enumerate(methods)},
        sets=sets,
        participants=participants,
        seed=seed,
        practice_trials_per_method=1,
        practice_environments=("practice",),
    )


M3 = ["M1", "M2", "M3"]
M5 = ["M1", "M2", "M3", "M4", "M5"]
E3 = ["E1", "E2", "E3"]
E4 = ["E1", "E2", "E3", "E4"]


@pytest.mark.parametrize("n", range(2, 9))
def test_williams_square_is_balanced(n) -> None:
    rows = williams_square(n)
    assert len(rows) == (2 * n if n % 2 else n)
    positions = Counter((x, i) for row in rows for i, x in enumerate(row))
    pairs = Counter(p for row in rows for p in itertools.pairwise(row))
    assert all(sorted(row) == list(range(n)) for row in rows)
    assert set(positions.values()) == {len(rows) // n}
    assert len(pairs) == n * (n - 1)
    assert set(pairs.values()) == {1 if n % 2 == 0 else 2}


def _check_counts(schedule, methods, environments, n):
    """Count balance independently of verify_balance, from the trials themselves."""
    for s in {t.set_index for t in schedule.trials if not t.practice}:
        orders = []
        for plan in schedule.plans:
            order = []
            for t in plan.trials:
                if t.set_index == s and (not order or order[-1] != t.method):
                    order.append(t.method)
            orders.append(order)
            cells = Counter((t.method, t.environment) for t in plan.trials if t.set_index == s)
            assert set(cells.values()) == {1} and len(cells) == len(methods) * len(environments)
        positions = Counter((m, i) for o in orders for i, m in enumerate(o))
        pairs = Counter(p for o in orders for p in itertools.pairwise(o))
        assert len(positions) == len(methods) ** 2
        assert set(positions.values()) == {n // len(methods)}
        assert len(pairs) == len(methods) * (len(methods) - 1)
        assert len(set(pairs.values())) == 1


def test_paper_schedule_is_balanced(paper) -> None:
    schedule = build_schedule(paper.protocol)
    assert len(schedule.plans) == 16
    assert schedule.balance.balanced
    assert all(len(p.trials) == 48 + 4 for p in schedule.plans)
    assert [p.code for p in schedule.plans] == [f"P{i:02d}" for i in range(1, 17)]
    _check_counts(schedule, ["DC", "NG", "LB", "OA"], ["E1", "E2", "E3", "E4"], 16)
    # every ordered pair of methods adjacent exactly 4 times in each set (16 / 4 rows)
    assert "each of 12 ordered pairs adjacent 4x" in "\n".join(schedule.balance.summary())
    # with 4 blocks and 4 environments, every environment in every position once per set
    for plan in schedule.plans:
        for s in (1, 2, 3):
            blocks = [
                [t.environment for t in plan.trials if (t.set_index, t.block_index) == (s, k)]
                for k in (1, 2, 3, 4)
            ]
            for position in range(4):
                assert sorted(b[position] for b in blocks) == ["E1", "E2", "E3", "E4"]


def test_practice_is_first_and_follows_the_first_set_order(paper) -> None:
    plan = build_schedule(paper.protocol).plans[0]
    practice = [t for t in plan.trials if t.practice]
    first_set = []
    for t in plan.trials:
        if t.set_index == 1 and (not first_set or first_set[-1] != t.method):
            first_set.append(t.method)
    assert [t.schedule_index for t in practice] == [1, 2, 3, 4]
    assert [t.method for t in practice] == first_set
    assert {t.environment for t in practice} == {"practice"}


@pytest.mark.parametrize(
    ("methods", "environments", "n"),
    [
        (M3, E4, 12),
        (M3, E3, 6),
        (M3, E3, 18),
        (M5, E4, 20),
        (M5, E3, 30),
        (["DC", "NG", "LB", "OA"], E3, 12),
        (["M1", "M2"], ["E1"], 2),
    ],
)
def test_odd_and_small_designs_balance(methods, environments, n) -> None:
    # plain names: the square machinery alone (tests/study/test_plugins.py: real methods).
    schedule = build_schedule(_design(methods, environments, n))
    assert schedule.balance.balanced
    _check_counts(schedule, methods, environments, n)
    if len(methods) % 2:  # the mirrored square: twice as many rows as methods
        assert schedule.method_rows == 2 * len(methods)
        # each ordered pair adjacent n / len(methods) * ... = 2 n / (2 m) times per set
        assert f"adjacent {n // len(methods)}x" in "\n".join(schedule.balance.summary())


def test_balanced_units() -> None:
    assert balanced_unit(4, 4) == 4
    assert balanced_unit(3, 4) == 12
    assert balanced_unit(5, 4) == 20
    assert balanced_unit(5, 5) == 10


@pytest.mark.parametrize(
    ("methods", "environments", "n", "nearest"),
    [
        (["DC", "NG", "LB", "OA"], E4, 10, "8 or 12"),
        (["DC", "NG", "LB", "OA"], E4, 3, "nearest balanced counts: 4;"),
        (M3, E4, 16, "12 or 24"),
        (M3, E3, 4, "nearest balanced counts: 6;"),
        (M5, E4, 16, "nearest balanced counts: 20;"),
        (M5, E4, 45, "40 or 60"),
    ],
)
def test_counts_that_cannot_balance_are_refused(methods, environments, n, nearest) -> None:
    design = _design(methods, environments, n)
    with pytest.raises(UnbalancedError, match=nearest):
        build_schedule(design)
    schedule = build_schedule(design, allow_unbalanced=True)
    assert not schedule.balance.balanced
    assert schedule.notes and "cannot be balanced" in schedule.notes[0]
    assert len(schedule.plans) == n


def test_verify_balance_catches_a_swapped_trial(paper) -> None:
    schedule = build_schedule(paper.protocol)
    plans = list(schedule.plans)
    trials = list(plans[0].trials)
    # swap the first two method blocks of set 1 for participant 1 only
    set1 = [i for i, t in enumerate(trials) if t.set_index == 1]
    b1, b2 = set1[:4], set1[4:8]
    for i, j in zip(b1, b2, strict=True):
        trials[i], trials[j] = (
            replace(trials[j], schedule_index=trials[i].schedule_index),
            replace(trials[i], schedule_index=trials[j].schedule_index),
        )
    for i in b1:
        trials[i] = replace(trials[i], block_index=1)
    for j in b2:
        trials[j] = replace(trials[j], block_index=2)
    plans[0] = replace(plans[0], trials=tuple(trials))
    report = verify_balance(plans, paper.protocol)
    assert not report.balanced
    assert any("method order (set 1)" in p for p in report.problems())


# The paper protocol's schedule, fixed: a study in progress must never see its
# schedule change under it (a new numpy, Python, or a refactor of this module).
PAPER_SCHEDULE_SHA256 = "45e04ca1c6974652107c6a7afdbb7ad48651447753f4311bb1a5f288010e0ead"


def test_schedule_is_deterministic_byte_for_byte(paper, tmp_path) -> None:
    first = build_schedule(paper.protocol).to_csv()
    assert build_schedule(paper.protocol).to_csv() == first
    code = (
        "import sys; from study.config.protocol import load_protocol;"
        " from study.design.schedule import build_schedule;"
        " sys.stdout.write(build_schedule(load_protocol(sys.argv[1]).protocol).to_csv())"
    )
    other = subprocess.run(
        [sys.executable, "-c", code, str(REPO / "protocols" / "ngsc_2020.toml")],
        capture_output=True,
        env={"PYTHONHASHSEED": "12345", "PATH": "/usr/bin:/bin"},
        check=True,
    )
    assert other.stdout == first.encode()
    assert hashlib.sha256(first.encode()).hexdigest() == PAPER_SCHEDULE_SHA256


def test_another_seed_gives_another_schedule(paper) -> None:
    data = paper.protocol.model_dump(mode="json", by_alias=True)
    data["seed"] = 7
    assert build_schedule(parse_protocol(data)).to_csv() != build_schedule(paper.protocol).to_csv()
