"""Simulated participants' answers: valid for every instrument, stored, seeded, going right."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import tomli_w
from sqlalchemy import select

from analysis.load import load_study
from analysis.metrics import trial_metrics
from analysis.synthetic import SyntheticConfig, make_synthetic_tables, write_tables
from study.config.protocol import ProtocolFile, parse_protocol_text
from study.config.questionnaires import BUILTIN_INSTRUMENTS, Instrument, Item
from study.errors import ParticipantConfigError, QuestionnaireError
from study.participants.answers import (
    AnswerModel,
    AnswerModelParams,
    ItemSpec,
    TrialSummary,
    item_construct,
)
from study.participants.traits import PopulationSpec
from study.record import database
from study.record.answers import Occasion, response_items
from study.record.export import export_database
from study.record.schema import Response, ResponseItem
from study.runtime.questionnaires import Due, ask_due, due, submit
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import init_study, run_participant
from study.runtime.simulated_answers import (
    SimulatedAsker,
    item_specs,
    mode_summaries,
    occasion_summaries,
)
from tests.study.conftest import PAPER_PROTOCOL

TRAITS = PopulationSpec().sample(np.random.default_rng(0))

#: every built-in instrument, asked as the paper's protocol will ask them (and SUS beside TLX)
QUESTIONNAIRES = {
    "ask": [
        {"instrument": "trial_items", "after": "trial"},
        {"instrument": "nasa_tlx", "after": "block", "sets": [3]},
        {"instrument": "sus", "after": "block", "sets": [3]},
        {"instrument": "mode_ranking", "after": "session"},
    ],
}
#: an instrument of a protocol's own, with a half step and negative values
CALM = Instrument(
    id="calm",
    title="Calm",
    scale="interval",
    score="mean",
    items=[
        Item(id="calm", text="I was calm.", min=-3, max=3, step=0.5, anchors=["No", "Very"]),
        Item(id="sure", text="I was sure.", min=0, max=10, step=2, anchors=["No", "Very"]),
    ],
)


def _protocol(path: Path) -> ProtocolFile:
    data = tomllib.loads(PAPER_PROTOCOL.read_text(encoding="utf-8"))
    data["questionnaires"] = QUESTIONNAIRES
    text = tomli_w.dumps(data)
    path.write_text(text, encoding="utf-8")
    return parse_protocol_text(text, str(path))


@pytest.fixture(scope="module")
def ran(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ProtocolFile]:
    """A study of the paper's protocol with questionnaires; P01's whole session run, unanswered."""
    folder = tmp_path_factory.mktemp("answers")
    pf = _protocol(folder / "protocol.toml")
    db = folder / "study.db"
    init_study(db, pf)
    run_participant(db, "P01", ScriptedRunner(), pf, allow_simulated_input=True)
    return db, pf


@pytest.fixture
def fresh(ran: tuple[Path, ProtocolFile], tmp_path: Path) -> tuple[Path, ProtocolFile]:
    """A copy of ``ran``'s database, for a test that stores answers."""
    db, pf = ran
    copy = tmp_path / "study.db"
    copy.write_bytes(db.read_bytes())
    return copy, pf


def test_answers_are_valid_for_every_instrument_and_are_stored(fresh) -> None:
    db, pf = fresh
    engine = database.open_engine(db)
    asker = SimulatedAsker(engine, TRAITS, seed=[7, 1, 2])
    items = due(engine, pf, "P01")
    assert {i.instrument.id for i in items} == set(BUILTIN_INSTRUMENTS)
    items.append(Due("P01", CALM, Occasion("session"), items[-1].labels))
    answers = {}
    for item in items:
        answer = asker.ask(item)
        assert item.instrument.problems(answer, list(item.labels)) == [], item.key
        stored = submit(engine, pf, item, answer, asker.source)
        assert stored.created
        answers[item.key] = (stored.response_id, answer)
    assert due(engine, pf, "P01") == []
    with engine.connect() as conn:
        rows = conn.execute(select(Response.id, Response.source, Response.score)).all()
        rank_rows = conn.execute(
            select(ResponseItem.item, ResponseItem.value, ResponseItem.method)
            .join(Response, Response.id == ResponseItem.response_id)
            .where(Response.instrument == "mode_ranking")
        ).all()
    assert len(rows) == len(items) and {r.source for r in rows} == {"simulated"}
    assert {r.score for r in rows if r.id == answers[("calm", "session")][0]} == {
        CALM.score_of(answers[("calm", "session")][1])
    }
    for (instrument, _), (rid, answer) in answers.items():
        if instrument != "mode_ranking":
            assert response_items(engine, rid) == answer
    ranking = answers[("mode_ranking", "session")][1]
    assert sorted(ranking) == sorted(pf.protocol.labels.values())
    by_label = {m: label for m, label in pf.protocol.labels.items()}
    assert {(r.item, r.value, by_label[r.method]) for r in rank_rows} == {
        (label, float(k + 1), label) for k, label in enumerate(ranking)
    }
    # a protocol's own instrument: the values sit on its own steps
    calm = answers[("calm", "session")][1]
    assert calm["calm"] in [-3 + 0.5 * k for k in range(13)] and calm["sure"] in range(0, 11, 2)
    engine.dispose()


def test_ask_due_with_the_simulated_asker_answers_everything_once(fresh) -> None:
    db, pf = fresh
    engine = database.open_engine(db)
    asker = SimulatedAsker(engine, TRAITS, seed=3)
    n_due = len(due(engine, pf, "P01"))
    assert ask_due(engine, pf, "P01", asker) == n_due > 50
    assert ask_due(engine, pf, "P01", asker) == 0
    engine.dispose()


def test_answers_are_a_function_of_the_seed_and_the_occasion(ran) -> None:
    db, pf = ran
    engine = database.open_engine(db)
    items = due(engine, pf, "P01")

    def answers(seed: list[int], order: list) -> dict:
        asker = SimulatedAsker(engine, TRAITS, seed=seed)
        return {i.key: asker.ask(i) for i in order}

    first = answers([1, 2], items)
    assert first == answers([1, 2], list(reversed(items)))  # the order of asking does not matter
    other = answers([1, 3], items)
    assert other.keys() == first.keys() and other != first
    engine.dispose()


def test_a_bad_answer_is_refused_by_submit_not_stored(fresh) -> None:
    db, pf = fresh
    engine = database.open_engine(db)
    item = next(i for i in due(engine, pf, "P01") if i.instrument.id == "nasa_tlx")
    answer = SimulatedAsker(engine, TRAITS, seed=1).ask(item)
    answer["mental"] += 1.0  # off the step of 5
    with pytest.raises(QuestionnaireError, match="mental"):
        submit(engine, pf, item, answer, "simulated")
    engine.dispose()


def test_the_export_includes_the_answers(fresh, tmp_path: Path) -> None:
    db, pf = fresh
    engine = database.open_engine(db)
    n = ask_due(engine, pf, "P01", SimulatedAsker(engine, TRAITS, seed=5))
    with engine.connect() as conn:
        n_items = len(conn.execute(select(ResponseItem.response_id)).all())
    engine.dispose()
    export_database(db, tmp_path / "export")
    responses = pd.read_csv(tmp_path / "export" / "responses.csv")
    assert len(responses) == n and set(responses["source"]) == {"simulated"}
    items = pq.read_table(tmp_path / "export" / "response_items.parquet")
    assert items.num_rows == n_items
    assert str(items.schema.field("value").type) == "double"
    assert not (tmp_path / "export" / "stations.csv").exists()


# ------------------------------------------------------------------ what the model reads


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory):
    """A synthetic study: trials whose executed command disagrees with the user's by method."""
    path = tmp_path_factory.mktemp("synthetic") / "s.db"
    tables = make_synthetic_tables(SyntheticConfig(n_participants=4, n_sets=1, seed=2,
                                                   control_rate_hz=8.0))  # fmt: skip
    engine = write_tables(f"sqlite:///{path}", tables)
    return engine, tables


def test_trial_summaries_are_the_trials_duration_success_and_cosine_distance(synthetic) -> None:
    engine, tables = synthetic
    study = load_study(engine)
    metrics = trial_metrics(study.trials, study.samples, study.environments).set_index("trial_id")
    trials = tables["trials"]
    mine = trials[(trials["participant_id"] == 2) & (trials["status"] == "completed")]
    for _, t in mine.head(6).iterrows():
        occasion = Occasion("trial", int(t["set_index"]), int(t["block_index"]),
                            int(t["schedule_index"]), int(t["id"]), t["method"])  # fmt: skip
        (summary,) = occasion_summaries(engine, "P02", occasion)
        assert summary.duration_s == pytest.approx(t["duration_s"])
        assert summary.success == bool(t["success"])
        assert 100 * summary.cosine_distance == pytest.approx(metrics.at[t["id"], "cosine_e2"])
        before = mine[mine["schedule_index"] <= t["schedule_index"]]["duration_s"]
        assert summary.reference_duration_s == pytest.approx(before.median())
    session = occasion_summaries(engine, "P02", Occasion("session"))
    assert len(session) == len(mine)
    labels = ("Mode A", "Mode B", "Mode C", "Mode D")
    modes = mode_summaries(engine, "P02", Occasion("session"), labels)
    assert list(modes) == list(labels)
    assert [len(v) for v in modes.values()] == [
        int((mine["method_label"] == label).sum()) for label in labels
    ]


def test_through_the_database_more_disagreement_means_less_control(synthetic) -> None:
    """LB's executed command disagrees most with the user's, DC's not at all (synthetic data)."""
    engine, tables = synthetic
    trials = tables["trials"]
    done = trials[trials["status"] == "completed"]
    instrument = BUILTIN_INSTRUMENTS["trial_items"]
    values: dict[str, list[float]] = {"DC": [], "LB": []}
    for _, t in done[done["method"].isin(["DC", "LB"])].iterrows():
        code = f"P{int(t['participant_id']):02d}"
        asker = SimulatedAsker(engine, TRAITS, seed=int(t["participant_id"]))
        occasion = Occasion("trial", int(t["set_index"]), int(t["block_index"]),
                            int(t["schedule_index"]), int(t["id"]), t["method"])  # fmt: skip
        answer = asker.ask(Due(code, instrument, occasion, ()))
        values[t["method"]].append(answer["in_control"])
    assert np.mean(values["LB"]) < np.mean(values["DC"]) - 1.0


# ------------------------------------------------------------------ the model's directions

LIKERT = [ItemSpec("in_control", 1, 7), ItemSpec("robot_helped", 1, 7)]
TLX = item_specs(BUILTIN_INSTRUMENTS["nasa_tlx"])
SUS = item_specs(BUILTIN_INSTRUMENTS["sus"])
N = 300


def _mean_answers(instrument: str, items, trials, traits=TRAITS, seed: int = 0) -> dict:
    model = AnswerModel(traits)
    rng = np.random.default_rng(seed)
    draws = [model.answer_scale(instrument, items, trials, rng) for _ in range(N)]
    return {k: float(np.mean([d[k] for d in draws])) for k in draws[0]}


def _trial(duration: float = 10.0, success: bool = True, d: float = 0.0) -> TrialSummary:
    return TrialSummary(duration, success, d, reference_duration_s=10.0)


def test_in_control_falls_with_disagreement() -> None:
    agree = _mean_answers("trial_items", LIKERT, [_trial(d=0.0)])
    disagree = _mean_answers("trial_items", LIKERT, [_trial(d=0.15)])
    assert disagree["in_control"] < agree["in_control"] - 1.0


def test_robot_helped_rises_with_assistance_that_shortened_the_trial() -> None:
    none = _mean_answers("trial_items", LIKERT, [_trial(8.0, d=0.0)])
    quicker = _mean_answers("trial_items", LIKERT, [_trial(8.0, d=0.1)])
    slower = _mean_answers("trial_items", LIKERT, [_trial(12.0, d=0.1)])
    assert quicker["robot_helped"] > slower["robot_helped"] + 0.5
    assert quicker["robot_helped"] > none["robot_helped"] + 0.5


def test_tlx_rises_with_duration_and_failures() -> None:
    score = BUILTIN_INSTRUMENTS["nasa_tlx"].score_of
    base = _mean_answers("nasa_tlx", TLX, [_trial(10.0)])
    longer = _mean_answers("nasa_tlx", TLX, [_trial(15.0)])
    failed = _mean_answers("nasa_tlx", TLX, [_trial(10.0, success=False)])
    assert score(longer) > score(base) + 5 and score(failed) > score(base) + 5
    # performance (0 perfect, 100 failure) reads failures beyond the other subscales
    assert failed["performance"] - base["performance"] > failed["mental"] - base["mental"]


def test_sus_follows_satisfaction() -> None:
    score = BUILTIN_INSTRUMENTS["sus"].score_of
    good = _mean_answers("sus", SUS, [_trial(8.0, d=0.06)])
    bad = _mean_answers("sus", SUS, [_trial(14.0, success=False, d=0.3)])
    assert score(good) > score(bad) + 10
    # negatively worded (even) items go the other way
    assert good["q1"] > bad["q1"] and good["q2"] < bad["q2"]


def test_the_ranking_prefers_the_mode_that_went_well() -> None:
    model = AnswerModel(TRAITS)
    rng = np.random.default_rng(4)
    modes = {
        "Mode A": [_trial(14.0, success=False, d=0.3)],
        "Mode B": [_trial(8.0, d=0.06)],
        "Mode C": [],
    }
    firsts = [model.answer_ranking(modes, rng)[0] for _ in range(N)]
    assert firsts.count("Mode B") > 0.8 * N and firsts.count("Mode A") < 0.05 * N
    assert sorted(model.answer_ranking(modes, rng)) == sorted(modes)


def test_a_noisier_participant_feels_less_in_control() -> None:
    calm = PopulationSpec().sample(np.random.default_rng(0))
    noisy = type(calm)(**{**calm.as_dict(), "motor_noise": 0.3, "reaction_delay_s": 0.4})
    steady = type(calm)(**{**calm.as_dict(), "motor_noise": 0.03, "reaction_delay_s": 0.15})
    a = _mean_answers("trial_items", LIKERT, [_trial()], traits=steady)
    b = _mean_answers("trial_items", LIKERT, [_trial()], traits=noisy)
    assert b["in_control"] < a["in_control"] - 0.3


def test_the_same_generator_state_gives_the_same_answer() -> None:
    model = AnswerModel(TRAITS)
    trials = [_trial(11.0, d=0.05)]
    one = model.answer_scale("nasa_tlx", TLX, trials, np.random.default_rng(9))
    two = model.answer_scale("nasa_tlx", TLX, trials, np.random.default_rng(9))
    assert one == two
    assert one != model.answer_scale("nasa_tlx", TLX, trials, np.random.default_rng(10))


@pytest.mark.parametrize(
    "instrument", sorted(i for i in BUILTIN_INSTRUMENTS if i != "mode_ranking")
)
def test_every_answer_is_on_an_items_step_and_in_range(instrument: str) -> None:
    """Extreme trials push the logistic to both ends: the answers stay allowed values."""
    inst = BUILTIN_INSTRUMENTS[instrument]
    model = AnswerModel(TRAITS, AnswerModelParams(noise_sd=3.0))
    rng = np.random.default_rng(0)
    for trials in ([], [_trial(60.0, False, 2.0)], [_trial(1.0, True, 0.0)]):
        for _ in range(50):
            answer = model.answer_scale(instrument, item_specs(inst), trials, rng)
            assert inst.problems(answer, []) == []


def test_items_read_their_documented_constructs() -> None:
    assert item_construct("trial_items", "in_control") == ("control", 1.0)
    assert item_construct("trial_items", "robot_helped") == ("helped", 1.0)
    assert item_construct("nasa_tlx", "effort") == ("workload", 1.0)
    assert item_construct("sus", "q3") == ("satisfaction", 1.0)
    assert item_construct("sus", "q4") == ("satisfaction", -1.0)
    assert item_construct("anything", "else") == ("satisfaction", 1.0)


def test_bad_inputs_are_refused_with_their_value() -> None:
    with pytest.raises(ParticipantConfigError, match="cosine_distance must be in"):
        TrialSummary(10.0, True, 2.5)
    with pytest.raises(ParticipantConfigError, match="duration_s must be finite"):
        TrialSummary(-1.0, True, 0.0)
    with pytest.raises(ParticipantConfigError, match="min must be below max"):
        ItemSpec("x", 5, 5)
    with pytest.raises(ParticipantConfigError, match="noise_sd must be >= 0"):
        AnswerModelParams(noise_sd=-1.0)
    with pytest.raises(QuestionnaireError, match="seed must be >= 0"):
        SimulatedAsker(None, TRAITS, seed=[-1])  # type: ignore[arg-type]
