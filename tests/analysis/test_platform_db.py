"""The analysis on a database written by the platform itself (study init + scripted runner).

The scripted runner writes synthetic trials through the real storage layer,
so this checks the schema contract end to end, not the numbers (its trials
are identical across methods, which the statistics must call undefined).
"""

from pathlib import Path

import pytest

from analysis.errors import AnalysisWarning
from analysis.report import Exclusion, analyze
from study.config import protocol
from study.runtime import registry as runners
from study.runtime import session
from tests.analysis.conftest import files_under, report_links
from tests.study.conftest import run_scheduled

PROTOCOL = Path(__file__).resolve().parents[2] / "protocols" / "ngsc_2020.toml"
RUN = ("S01", "S02", "S03")


@pytest.mark.slow
def test_analysis_of_a_platform_database(tmp_path: Path) -> None:
    db = tmp_path / "study.db"
    session.init_study(db, protocol.load_protocol(PROTOCOL), simulated=True)
    runner = runners.load_runner("scripted")
    for code in RUN:
        run_scheduled(db, code, runner)

    with pytest.warns(AnalysisWarning) as caught:
        res = analyze(f"sqlite:///{db}", tmp_path / "report")
    text = " ".join(str(w.message) for w in caught)
    assert "scripted" in text  # synthetic runner flagged
    assert "S04 (no data)" in text  # participants not run yet are not dropped silently
    m = res.trial_metrics
    assert set(m["participant"]) == set(RUN)
    assert len(m) == 48 * len(RUN)  # practice trials are not analysed
    assert m["n_samples"].gt(0).all()
    assert report_links(res.report_path) == files_under(tmp_path / "report") - {"report.md"}

    others = [Exclusion("participant", f"S{i:02d}", "not run yet") for i in range(4, 17)]
    with pytest.warns(AnalysisWarning) as caught:
        res = analyze(f"sqlite:///{db}", tmp_path / "r2", exclusions=others, figures=False)
    assert any("the ANOVA is undefined" in str(w.message) for w in caught)
    anova = res.stats["duration_s"].anova.iloc[0]
    assert (anova["df1"], anova["df2"]) == (3, 6)

    # the same in one flag: participants with no completed trial are left out, listed
    with pytest.warns(AnalysisWarning) as caught:
        res = analyze(f"sqlite:///{db}", tmp_path / "r3", exclude_not_run=True, figures=False)
    assert not any("missing participant x method" in str(w.message) for w in caught)
    anova = res.stats["duration_s"].anova.iloc[0]
    assert (anova["df1"], anova["df2"]) == (3, 6)
    text = res.report_path.read_text()
    for i in range(4, 17):
        assert f"participant S{i:02d}: no completed trial yet (--exclude-not-run)" in text
    # a participant part of the way through is not "not run": its empty cells still warn
    run_scheduled(db, "S04", runner, max_trials=8)
    with pytest.warns(AnalysisWarning) as caught:
        res = analyze(f"sqlite:///{db}", tmp_path / "r4", exclude_not_run=True, figures=False)
    assert any("S04" in str(w.message) and "missing" in str(w.message) for w in caught)
    assert "participant S04: no completed trial yet" not in res.report_path.read_text()


def test_the_report_says_where_the_data_came_from(tmp_path: Path) -> None:
    """Provenance: protocol and hash, people or simulated, runners; mixed data is a warning."""
    import sqlite3

    db = tmp_path / "study.db"
    pf = protocol.load_protocol(PROTOCOL)
    session.init_study(db, pf, simulated=True)
    runner = runners.load_runner("scripted")
    run_scheduled(db, "S01", runner)
    others = [Exclusion("participant", f"S{i:02d}", "not run yet") for i in range(2, 17)]
    with pytest.warns(AnalysisWarning):
        res = analyze(f"sqlite:///{db}", tmp_path / "r1", exclusions=others, figures=False)
    text = res.report_path.read_text()
    section = text[text.index("## Provenance") : text.index("## Data")]
    assert "0 people, 16 simulated" in section
    assert "Every participant is simulated" in section
    assert "scripted (48)" in section
    assert f"ngsc_2020 {pf.protocol.version}" in section and pf.hash in section
    assert "mixes" not in text

    # one participant marked as a person: the mix is a visible warning, not a footnote
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE participants SET simulated = 0 WHERE code = 'S02'")
    with pytest.warns(AnalysisWarning) as caught:
        res = analyze(f"sqlite:///{db}", tmp_path / "r2", exclusions=others, figures=False)
    assert any("mixes 15 simulated participant(s) with 1 person" in str(w.message) for w in caught)
    assert "1 person, 15 simulated" in res.report_path.read_text()
    assert "Every participant is simulated" not in res.report_path.read_text()
