"""The suite's order: the longest file first.

Under the README's ``pytest -n 2 --dist loadfile`` each file runs whole on
one worker, in the order collected (`pytest_configure` turns xdist's
loadscope reordering off; xdist would otherwise put the files with the
most tests first). Set here, not in pyproject.toml's ``addopts``: there
``--no-loadscope-reorder`` would make ``pytest -p no:xdist`` refuse to
start. The parameter-recovery file is most of the suite's time on 2 cores
(benchmarks/RESULTS.md): started first, it runs while the other worker
takes the rest.
"""

from __future__ import annotations

import pytest

#: the files that go first, longest first
FIRST = ("test_calibration_recovery.py",)


def pytest_configure(config: pytest.Config) -> None:
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist is loaded
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(FIRST)))
