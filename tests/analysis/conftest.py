"""Small synthetic study databases, with the platform's schema (`study.record.schema`)."""

from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest

from analysis.synthetic import SyntheticConfig, make_synthetic_tables, write_tables

SMALL = SyntheticConfig(n_participants=6, n_sets=2, control_rate_hz=8.0, seed=3)

Tables = dict[str, pd.DataFrame]


@pytest.fixture(scope="session")
def small_tables() -> Tables:
    return make_synthetic_tables(SMALL)


@pytest.fixture(scope="session")
def make_db(tmp_path_factory: pytest.TempPathFactory) -> Callable[[Tables, str], str]:
    def make(tables: Tables, name: str) -> str:
        path = tmp_path_factory.mktemp("db") / f"{name}.db"
        write_tables(f"sqlite:///{path}", tables)
        return f"sqlite:///{path}"

    return make


@pytest.fixture(scope="session")
def small_db(small_tables: Tables, make_db: Callable[[Tables, str], str]) -> str:
    return make_db(small_tables, "small")


def drop_cell(tables: Tables, code: str, method: str) -> Tables:
    """Return a copy of ``tables`` without any trial (sample, event) of participant x method."""
    pid = int(tables["participants"].set_index("code").at[code, "id"])
    trials = tables["trials"]
    gone = trials[(trials["participant_id"] == pid) & (trials["method"] == method)]["id"]
    out = dict(tables)
    out["trials"] = trials[~trials["id"].isin(gone)]
    out["samples"] = tables["samples"][~tables["samples"]["trial_id"].isin(gone)]
    out["events"] = tables["events"][~tables["events"]["trial_id"].isin(gone)]
    return out


def report_links(report: Path) -> set[str]:
    import re

    return set(re.findall(r"\]\(([^)\s]+)\)", report.read_text()))


def files_under(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
