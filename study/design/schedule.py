"""The counterbalanced schedule: who runs which method in which environment, in what order.

Design (paper, Section VII: "the random order of teleoperation was
predefined and balanced over the study"):

- **Sets and blocks.** A set runs every environment under every method
  once. Within a set the trials are blocked by method (one block per
  method, its environments back to back), so the participant gets used to
  one method at a time.
- **Method order** comes from a balanced Latin square (Williams 1949): for
  n methods, n rows in which every method takes every position once and
  every ordered pair of methods is adjacent exactly once. For odd n no such
  square exists; its mirror (every row reversed) is added, 2n rows, each
  ordered pair adjacent twice. Participant p gets row ``r_p``; set s uses
  row ``r_p + s - 1`` (mod the number of rows), so a participant does not
  start every set with the same method, and each set on its own is balanced.
- **Environment order** comes from a Williams square over the environments:
  in set s, method block k (0-based) uses row ``e_p + (s - 1) + k``. When
  there are as many methods as square rows (4 and 4 in the paper), every
  environment takes every position once per set and participant.
- **Practice** trials come first (``set_index`` 0), one block per method in
  the participant's first-set method order, cycling through the practice
  environments. They are not part of the balance.
- **Randomness.** Which method is which square symbol, which environment is
  which, and which participant gets which row are drawn from the protocol
  seed by SHA-256-based shuffles: the same protocol gives the same schedule
  byte for byte on any machine and any numpy or Python version.

Balance is verified on every schedule built (`verify_balance`): in every
set, every method in every block position equally often and every ordered
adjacent pair of methods equally often; and for every (set, block) the same
for environments. The rows are used equally often only when the participant
count is a multiple of both squares' row counts; other counts raise
`UnbalancedError` naming the nearest balanced counts, unless
``allow_unbalanced``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import TypeVar

from study.config.protocol import Protocol
from study.errors import ScheduleError, UnbalancedError

T = TypeVar("T")

CSV_COLUMNS = (
    "participant",
    "schedule_index",
    "set_index",
    "block_index",
    "episode_index",
    "practice",
    "method",
    "method_label",
    "environment",
    "controller_seed",
)


def williams_square(n: int) -> list[list[int]]:
    """Rows of a balanced Latin square over ``0..n-1``: n rows, or 2n (mirrored) for odd n.

    The first row is 0, 1, n-1, 2, n-2, ...; row r adds r (mod n) to it.
    """
    if n < 1:
        raise ScheduleError(f"a Latin square needs n >= 1, got {n}")
    first = [0]
    low, high = 1, n - 1
    for i in range(1, n):
        if i % 2 == 1:
            first.append(low)
            low += 1
        else:
            first.append(high)
            high -= 1
    rows = [[(x + r) % n for x in first] for r in range(n)]
    if n % 2 == 1 and n > 1:
        rows += [row[::-1] for row in rows]
    return rows


class SeededShuffler:
    """Uniform draws from SHA-256 of (seed, label, counter): stable across versions and machines."""

    def __init__(self, seed: int, label: str) -> None:
        self._prefix = f"{seed}:{label}:"
        self._counter = 0

    def below(self, n: int) -> int:
        """A uniform integer in [0, n), by rejection so there is no modulo bias."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        limit = (1 << 64) // n * n
        while True:
            digest = hashlib.sha256(f"{self._prefix}{self._counter}".encode()).digest()
            self._counter += 1
            x = int.from_bytes(digest[:8], "big")
            if x < limit:
                return x % n

    def shuffled(self, items: Iterable[T]) -> list[T]:
        """A Fisher-Yates shuffle of ``items``."""
        out = list(items)
        for i in range(len(out) - 1, 0, -1):
            j = self.below(i + 1)
            out[i], out[j] = out[j], out[i]
        return out


@dataclass(frozen=True)
class ScheduledTrial:
    """One trial of one participant's schedule (see `study.record.schema` for the columns)."""

    participant: str
    schedule_index: int
    set_index: int
    block_index: int
    episode_index: int
    practice: bool
    method: str
    method_label: str
    environment: str
    controller_seed: int


@dataclass(frozen=True)
class BalanceCheck:
    """One balance property over a group of sequences."""

    what: str
    ok: bool
    detail: str


@dataclass(frozen=True)
class BalanceReport:
    checks: tuple[BalanceCheck, ...]

    @property
    def balanced(self) -> bool:
        return all(c.ok for c in self.checks)

    def problems(self) -> list[str]:
        return [f"{c.what}: {c.detail}" for c in self.checks if not c.ok]

    def summary(self) -> list[str]:
        """One line per distinct property, for printing under the schedule."""
        lines: list[str] = []
        for c in self.checks:
            line = f"{'ok ' if c.ok else 'NOT'} {c.what}: {c.detail}"
            if line not in lines:
                lines.append(line)
        return lines


@dataclass(frozen=True)
class ParticipantPlan:
    code: str
    method_row: int
    environment_row: int
    trials: tuple[ScheduledTrial, ...]


@dataclass(frozen=True)
class Schedule:
    """Every participant's trials in run order, with the balance verified when built."""

    plans: tuple[ParticipantPlan, ...]
    balance: BalanceReport
    method_rows: int
    environment_rows: int
    notes: tuple[str, ...] = field(default=())

    @property
    def trials(self) -> list[ScheduledTrial]:
        return [t for p in self.plans for t in p.trials]

    def plan(self, code: str) -> ParticipantPlan:
        for p in self.plans:
            if p.code == code:
                return p
        raise ScheduleError(f"no participant {code!r} in the schedule")

    def to_csv(self) -> str:
        """The schedule as CSV text (``\\n`` line ends, fixed column order): deterministic bytes."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(CSV_COLUMNS)
        for t in self.trials:
            writer.writerow(
                [
                    t.participant,
                    t.schedule_index,
                    t.set_index,
                    t.block_index,
                    t.episode_index,
                    int(t.practice),
                    t.method,
                    t.method_label,
                    t.environment,
                    t.controller_seed,
                ]
            )
        return buf.getvalue()


def balanced_unit(n_methods: int, n_environments: int) -> int:
    """The participant counts that balance are exactly the multiples of this."""
    return math.lcm(len(williams_square(n_methods)), len(williams_square(n_environments)))


def participant_code(index: int, prefix: str = "P") -> str:
    """The pseudonymous code of the ``index``-th participant (1-based): P01, P02, ..., P100."""
    return f"{prefix}{index:02d}"


def _unbalanced_message(n: int, unit: int, n_methods: int, n_environments: int) -> str:
    below = n // unit * unit
    above = below + unit
    nearest = f"{below} or {above}" if below > 0 else f"{above}"
    return (
        f"{n} participants cannot be balanced for {n_methods} methods and {n_environments}"
        f" environments: the count must be a multiple of {unit} (Williams squares of"
        f" {len(williams_square(n_methods))} and {len(williams_square(n_environments))} rows);"
        f" nearest balanced counts: {nearest}; or pass --allow-unbalanced"
    )


def _position_and_pair_check(
    what: str, sequences: Sequence[Sequence[str]], items: Sequence[str]
) -> list[BalanceCheck]:
    n = len(items)
    positions: Counter[tuple[str, int]] = Counter()
    pairs: Counter[tuple[str, str]] = Counter()
    for seq in sequences:
        if sorted(seq) != sorted(items):
            return [BalanceCheck(what, False, f"sequence {list(seq)} is not a permutation")]
        for i, x in enumerate(seq):
            positions[(x, i)] += 1
        for a, b in itertools.pairwise(seq):
            pairs[(a, b)] += 1
    pos_counts = [positions[(x, i)] for x in items for i in range(n)]
    pair_counts = [pairs[(a, b)] for a in items for b in items if a != b]
    checks = []
    if min(pos_counts) == max(pos_counts):
        detail = f"each of {n} in each of {n} positions {pos_counts[0]}x"
        checks.append(BalanceCheck(f"{what} positions", True, detail))
    else:
        worst = min(positions, key=lambda k: positions[k]) if positions else None
        detail = f"position counts range {min(pos_counts)}..{max(pos_counts)} (e.g. {worst})"
        checks.append(BalanceCheck(f"{what} positions", False, detail))
    if n > 1:
        if min(pair_counts) == max(pair_counts):
            detail = f"each of {len(pair_counts)} ordered pairs adjacent {pair_counts[0]}x"
            checks.append(BalanceCheck(f"{what} adjacent pairs", True, detail))
        else:
            detail = f"ordered-pair counts range {min(pair_counts)}..{max(pair_counts)}"
            checks.append(BalanceCheck(f"{what} adjacent pairs", False, detail))
    return checks


@dataclass(frozen=True)
class ScheduleDesign:
    """What the schedule depends on; `ScheduleDesign.from_protocol` takes it from a protocol.

    Methods are plain names here, so the square machinery can be checked with
    any number of them, installed or not (`ngsc.registry`).
    """

    methods: tuple[str, ...]
    environments: tuple[str, ...]
    labels: dict[str, str]
    sets: int
    participants: int
    seed: int
    practice_trials_per_method: int = 0
    practice_environments: tuple[str, ...] = ()

    @classmethod
    def from_protocol(cls, protocol: Protocol, participants: int | None = None) -> ScheduleDesign:
        d = protocol.design
        return cls(
            methods=tuple(d.methods),
            environments=tuple(d.environments),
            labels=dict(protocol.labels),
            sets=d.sets,
            participants=d.participants if participants is None else participants,
            seed=protocol.seed,
            practice_trials_per_method=protocol.practice.trials_per_method,
            practice_environments=tuple(protocol.practice.environments),
        )


def verify_balance(
    schedule_plans: Sequence[ParticipantPlan], design: ScheduleDesign | Protocol
) -> BalanceReport:
    """Check every balance property of the module docstring over ``schedule_plans``."""
    if isinstance(design, Protocol):
        design = ScheduleDesign.from_protocol(design)
    methods = list(design.methods)
    envs = list(design.environments)
    checks: list[BalanceCheck] = []
    for s in range(1, design.sets + 1):
        method_orders: list[list[str]] = []
        env_orders: dict[int, list[list[str]]] = {}
        for plan in schedule_plans:
            trials = [t for t in plan.trials if t.set_index == s]
            cells = Counter((t.method, t.environment) for t in trials)
            expected = {(m, e) for m in methods for e in envs}
            if set(cells) != expected or any(c != 1 for c in cells.values()):
                checks.append(
                    BalanceCheck(
                        f"set {s} content",
                        False,
                        f"{plan.code} does not run every method x environment once",
                    )
                )
            order: list[str] = []
            for t in trials:
                if not order or order[-1] != t.method:
                    order.append(t.method)
                env_orders.setdefault(t.block_index, [])
            method_orders.append(order)
            for k in sorted({t.block_index for t in trials}):
                env_orders[k].append([t.environment for t in trials if t.block_index == k])
        checks += _position_and_pair_check(f"method order (set {s})", method_orders, methods)
        for k, orders in sorted(env_orders.items()):
            checks += _position_and_pair_check(
                f"environment order (set {s}, block {k})", orders, envs
            )
    return BalanceReport(tuple(checks))


def build_schedule(
    protocol: Protocol | ScheduleDesign,
    *,
    participants: int | None = None,
    allow_unbalanced: bool = False,
    prefix: str = "P",
) -> Schedule:
    """The schedule of ``protocol`` (``participants`` overrides the protocol's count).

    Raises `UnbalancedError` for a count that cannot balance unless
    ``allow_unbalanced``; the report then records what is unbalanced.
    """
    if isinstance(protocol, Protocol):
        design = ScheduleDesign.from_protocol(protocol, participants)
    else:
        design = protocol if participants is None else replace(protocol, participants=participants)
    n = design.participants
    if n < 1:
        raise ScheduleError(f"participants must be >= 1, got {n}")
    methods, envs = design.methods, design.environments
    method_square, env_square = williams_square(len(methods)), williams_square(len(envs))
    unit = balanced_unit(len(methods), len(envs))
    notes: list[str] = []
    if n % unit:
        message = _unbalanced_message(n, unit, len(methods), len(envs))
        if not allow_unbalanced:
            raise UnbalancedError(message)
        notes.append(message.removesuffix("; or pass --allow-unbalanced"))

    seed = design.seed
    method_of = SeededShuffler(seed, "method-symbols").shuffled(methods)
    env_of = SeededShuffler(seed, "environment-symbols").shuffled(envs)
    method_rows = SeededShuffler(seed, "method-rows").shuffled(
        i % len(method_square) for i in range(n)
    )
    env_rows = SeededShuffler(seed, "environment-rows").shuffled(
        i % len(env_square) for i in range(n)
    )
    # One controller seed for every trial: every participant meets the same NG
    # (its Fisher sample offsets come from this seed), so methods differ only by method.
    controller_seed = seed % 2**31
    practice_envs = design.practice_environments

    plans = []
    for i in range(n):
        code = participant_code(i + 1, prefix)
        r_m, r_e = method_rows[i], env_rows[i]
        trials: list[ScheduledTrial] = []

        def add(
            set_index: int,
            block: int,
            episode: int,
            method: str,
            env: str,
            trials: list[ScheduledTrial] = trials,
            code: str = code,
        ) -> None:
            trials.append(
                ScheduledTrial(
                    participant=code,
                    schedule_index=len(trials) + 1,
                    set_index=set_index,
                    block_index=block,
                    episode_index=episode,
                    practice=set_index == 0,
                    method=method,
                    method_label=design.labels[method],
                    environment=env,
                    controller_seed=controller_seed,
                )
            )

        first_order = [method_of[x] for x in method_square[r_m]]
        episode = 0
        for k, method in enumerate(first_order):
            for _ in range(design.practice_trials_per_method):
                add(0, k + 1, episode + 1, method, practice_envs[episode % len(practice_envs)])
                episode += 1
        for s in range(1, design.sets + 1):
            order = [method_of[x] for x in method_square[(r_m + s - 1) % len(method_square)]]
            episode = 0
            for k, method in enumerate(order):
                env_row = env_square[(r_e + s - 1 + k) % len(env_square)]
                for x in env_row:
                    episode += 1
                    add(s, k + 1, episode, method, env_of[x])
        plans.append(ParticipantPlan(code, r_m, r_e, tuple(trials)))

    report = verify_balance(plans, design)
    if not report.balanced and not allow_unbalanced:
        # Only reachable through a bug: a balanced count must give a balanced schedule.
        raise ScheduleError("schedule failed its balance check: " + "; ".join(report.problems()))
    return Schedule(tuple(plans), report, len(method_square), len(env_square), tuple(notes))
