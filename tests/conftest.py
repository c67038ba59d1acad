"""The suite's order: the longest file first.

Under the README's ``pytest -n 2 --dist loadfile`` each file runs whole on
one worker, in the order collected (``--no-loadscope-reorder`` in
pyproject.toml; xdist would otherwise put the files with the most tests
first). The parameter-recovery file is about 17 minutes of the suite's 25
on 2 cores: started first, it runs while the other worker takes the rest.
"""

from __future__ import annotations

import pytest

#: the files that go first, longest first
FIRST = ("test_calibration_recovery.py",)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(FIRST)))
