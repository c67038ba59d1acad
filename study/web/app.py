"""The web application of ``study serve``: `create_app` and its routes.

Every route is behind `study.web.security.TokenGuard` (the token when one is
set, loopback host names otherwise, the security headers).

**The participant's pages**, one per station; no route takes a
participant, and any query parameter but ``token`` is refused (400):

- ``GET /station/{name}``: the questionnaire due now for the participant at
  station ``name`` (`study.web.participant.asked_now`), in the
  participant's view: its title with the mode's neutral label, the
  instructions, each item as a row of radio buttons between its anchors (a
  slider past `MAX_RADIOS` values), a ranking as one choice per rank; or
  "Please wait" when nothing is due (the station runs a trial, or no
  participant is there);
- ``GET /station/{name}/thanks``: "Thank you", then the next questionnaire;
- ``GET /station/{name}/poll``: ``{"page": fingerprint}`` of what the page
  should show; the pages poll it every second and reload when it changes
  (the fingerprint is an opaque HMAC: it says nothing of the study), but a
  form stops polling once it is submitted, so the answer's redirect to the
  thanks page is never cut short by the poll seeing the answer stored;
- ``POST /station/{name}/answer``: the form, with its hidden ``instrument``,
  ``occasion`` and ``csrf``. Stored (or stored already: a repeated submit
  stores nothing), 303 to the thanks page; refused by the instrument, 422
  with the form again and every reason, nothing stored; a form token that
  is not this form's, 403; a questionnaire that is not the one due now at
  this station, 409.

**The experimenter's pages**: ``GET /dashboard`` (`study.web.dashboard`),
which reloads its live part, ``GET /dashboard/live``, every second;
``GET /api/status``, the same as JSON; ``GET /`` leads to the dashboard.

Example::

    import uvicorn
    from study.web.app import create_app

    uvicorn.run(create_app("study.db"), host="127.0.0.1", port=8765)
"""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import (
    HTMLResponse,
    JSONResponse,
    PlainTextResponse,
    RedirectResponse,
    Response,
)
from fastapi.templating import Jinja2Templates
from sqlalchemy import Engine
from sqlalchemy.exc import SQLAlchemyError
from starlette.concurrency import run_in_threadpool
from starlette.middleware.base import BaseHTTPMiddleware

from study import __version__
from study.errors import Error as StudyError
from study.errors import QuestionnaireError
from study.record import answers
from study.record import database as storage
from study.runtime.questionnaires import Due, submit
from study.web import dashboard as board
from study.web import participant as pages
from study.web.protocols import Protocols
from study.web.security import TOKEN_PARAMETER, FormSigner, TokenGuard, check_token

TEMPLATES = Path(__file__).with_name("templates")
#: how long the thanks page shows before it moves on to a questionnaire due (ms)
THANKS_MS = 1500

log = logging.getLogger("study.web")


def _seconds(value: float | None) -> str:
    if value is None:
        return "\u2013"
    s = max(0, round(value))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def _hz(value: float | None) -> str:
    return "\u2013" if value is None else f"{value:.1f} Hz"


def _clock(value: Any) -> str:
    return "\u2013" if value is None else value.strftime("%Y-%m-%d %H:%M:%S")


def _number(value: float) -> str:
    return f"{value:g}"


class _Study:
    """What the routes share: the engine, the protocols, the form signer, the templates."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.protocols = Protocols(engine)
        self.signer = FormSigner()
        self.occasions = board.OccasionCache()
        self.templates = Jinja2Templates(directory=str(TEMPLATES))
        env = self.templates.env
        env.filters["seconds"] = _seconds
        env.filters["hz"] = _hz
        env.filters["clock"] = _clock
        env.filters["number"] = _number

    # ---------------------------------------------------------------- participant pages

    def page_id(self, asked: pages.Asked) -> str:
        item, station = asked.item, asked.station
        if item is None or station.participant is None:
            return self.signer.page_id(station.name, _resting(station))
        return self.signer.page_id(
            station.name, station.participant, item.instrument.id, item.occasion.key
        )

    def wait_page(
        self, request: Request, asked: pages.Asked, thanks: bool = False, delay_ms: int = 0
    ) -> Response:
        resting = "thanks" if thanks else _resting(asked.station)
        heading, text = _RESTING_TEXT[resting]
        # the thanks page has a fingerprint of its own, so its poll always moves on to
        # what is due now: with the resting one, a browser that followed the last
        # answer's redirect after the session ended would keep "Thank you" for good
        page_id = (
            self.signer.page_id(asked.station.name, resting) if thanks else self.page_id(asked)
        )
        return self.render(
            request,
            "station_wait.html",
            station=asked.station.name,
            heading=heading,
            text=text,
            page_id=page_id,
            delay_ms=delay_ms,
        )

    def form_page(
        self,
        request: Request,
        asked: pages.Asked,
        values: dict[str, str] | None = None,
        problems: list[str] | None = None,
        status_code: int = 200,
    ) -> Response:
        item, station = asked.item, asked.station
        assert item is not None and station.participant is not None
        values = values or {}
        shown, marked = pages.shown_problems(item, problems or [])
        return self.render(
            request,
            "station_form.html",
            status_code=status_code,
            station=station.name,
            title=item.title(),
            instructions=item.instrument.instructions,
            kind=item.instrument.kind,
            items=_form_items(item, values, marked),
            ranks=_form_ranks(item, values),
            problems=shown,
            instrument=item.instrument.id,
            occasion=item.occasion.key,
            csrf=self.signer.form_token(
                station.name, station.participant, item.instrument.id, item.occasion.key
            ),
            page_id=self.page_id(asked),
        )

    def message_page(
        self, request: Request, station: str, heading: str, text: str, status_code: int
    ) -> Response:
        return self.render(
            request,
            "station_message.html",
            status_code=status_code,
            station=station,
            heading=heading,
            text=text,
        )

    def render(
        self, request: Request, name: str, status_code: int = 200, **context: Any
    ) -> Response:
        context.setdefault("nonce", getattr(request.state, "nonce", ""))
        return self.templates.TemplateResponse(request, name, context, status_code=status_code)


#: what a station's page says when nothing is asked: (heading, text)
_RESTING_TEXT = {
    "wait": ("Please wait", "The next part will appear here by itself."),
    "thanks": ("Thank you", "Your answers are saved. The next part will appear here by itself."),
    "finished": ("Thank you", "That was the last part. Thank you for taking part."),
}


def _resting(station: pages.AtStation) -> str:
    """What a station's page shows when nothing is asked: ``wait``, or ``finished`` at the end."""
    return "finished" if station.state == "finished" else "wait"


def _form_items(item: Due, values: dict[str, str], marked: set[str]) -> list[dict[str, Any]]:
    out = []
    for it in item.instrument.items:
        given = values.get(f"item_{it.id}", "")
        try:
            chosen: float | None = float(given) if given else None
        except ValueError:
            chosen = None
        allowed = it.values()
        options = (
            [{"value": _number(v), "checked": chosen is not None and v == chosen} for v in allowed]
            if len(allowed) <= pages.MAX_RADIOS
            else None
        )
        out.append(
            {
                "id": it.id,
                "text": it.text,
                "low": it.anchors[0],
                "high": it.anchors[1],
                "options": options,
                "min": _number(it.min),
                "max": _number(it.max),
                "step": _number(it.step),
                "value": "" if chosen is None else _number(chosen),
                "problem": it.id in marked,
            }
        )
    return out


def _form_ranks(item: Due, values: dict[str, str]) -> list[dict[str, Any]]:
    if item.instrument.kind != "ranking":
        return []
    return [
        {
            "rank": r,
            "name": f"rank_{r}",
            "options": [
                {"label": label, "selected": values.get(f"rank_{r}") == label}
                for label in item.labels
            ],
        }
        for r in range(1, len(item.labels) + 1)
    ]


def freeze_setup_objects() -> None:
    """Take every object alive now out of the garbage collector's walks (once, before serving).

    The imports and the set-up (SQLAlchemy's tables, the protocol's models,
    the templates) are never garbage; left in view, every full collection
    walks them all, a pause of about 100 ms inside some request
    (benchmarks/dashboard_speed.py). ``study serve`` calls this just before
    it starts listening.
    """
    gc.collect()
    gc.freeze()


def create_app(db_url: str, token: str | None = None) -> FastAPI:
    """The ``study serve`` application on the study database ``db_url`` (module docstring).

    ``token`` None serves loopback host names only, without a token; with a
    token (`study.web.security.check_token`) every request must carry it.
    Raises `study.errors.StorageError` for a database that is not a study
    database of this schema version.
    """
    if token is not None:
        check_token(token)
    engine = storage.open_engine(db_url)
    study = _Study(engine)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        try:
            yield
        finally:
            engine.dispose()

    app = FastAPI(
        title="study serve",
        version=__version__,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        lifespan=lifespan,
    )
    app.state.study = study
    app.add_middleware(BaseHTTPMiddleware, dispatch=TokenGuard(token))

    def station_route(
        handler: Callable[[Request, str], Response],
    ) -> Callable[[Request, str], Response]:
        """A participant's route: its name checked, no query parameters, errors neutral."""

        def wrapped(request: Request, name: str) -> Response:
            if not pages.STATION_NAME.fullmatch(name):
                return study.message_page(
                    request, "", "Not found", "There is no such page.", status_code=404
                )
            extra = sorted(k for k in request.query_params if k != TOKEN_PARAMETER)
            if extra:
                return study.message_page(
                    request, name, "Not found", "This page takes no parameters.", status_code=400
                )
            try:
                return handler(request, name)
            except (StudyError, SQLAlchemyError) as e:
                # the participant sees a neutral page; the experimenter's terminal the reason
                log.error("station %s: %s", name, e)
                return study.message_page(
                    request,
                    name,
                    "Please wait",
                    "Please tell the experimenter that this page cannot be shown.",
                    status_code=503,
                )

        return wrapped

    @app.get("/", include_in_schema=False)
    def index() -> Response:
        return RedirectResponse("/dashboard", status_code=303)

    @station_route
    def station_page(request: Request, name: str) -> Response:
        asked = pages.asked_now(study.engine, study.protocols, name)
        if asked.item is None:
            return study.wait_page(request, asked)
        return study.form_page(request, asked)

    @station_route
    def station_thanks(request: Request, name: str) -> Response:
        asked = pages.asked_now(study.engine, study.protocols, name)
        return study.wait_page(request, pages.Asked(asked.station), True, THANKS_MS)

    @station_route
    def station_poll(request: Request, name: str) -> Response:
        asked = pages.asked_now(study.engine, study.protocols, name)
        return JSONResponse({"page": study.page_id(asked)})

    app.add_api_route("/station/{name}", station_page, methods=["GET"], response_class=HTMLResponse)
    app.add_api_route("/station/{name}/thanks", station_thanks, methods=["GET"])
    app.add_api_route("/station/{name}/poll", station_poll, methods=["GET"])

    def answer(request: Request, name: str, fields: list[tuple[str, Any]]) -> Response:
        given = {k: v for k, v in fields if k in pages.HIDDEN_FIELDS and isinstance(v, str)}
        station = pages.at_station(study.engine, name)
        code = station.participant
        thanks = RedirectResponse(f"/station/{name}/thanks", status_code=303)
        if code is None:
            return study.message_page(
                request, name, "Nothing to answer", "Nothing is asked at this station now.", 409
            )
        instrument, occasion = given.get("instrument", ""), given.get("occasion", "")
        if not study.signer.check_form_token(
            given.get("csrf", ""), name, code, instrument, occasion
        ):
            return study.message_page(
                request,
                name,
                "This form has expired",
                "This form was not the one shown here now; the page will show the current one.",
                403,
            )
        if (instrument, occasion) in answers.answered(study.engine, code):
            return thanks  # a repeated submit: stored once already, nothing stored now
        asked = pages.asked_now(study.engine, study.protocols, name)
        item = asked.item
        if item is None or asked.pf is None or item.key != (instrument, occasion):
            return study.message_page(
                request,
                name,
                "This questionnaire is closed",
                "This questionnaire is not the one asked now; the page will show the current one.",
                409,
            )
        answer_value, read_problems = pages.answer_from_form(item, fields)
        problems = pages.problems_of(item, answer_value, read_problems)
        values = {k: v for k, v in fields if isinstance(v, str) and k not in pages.HIDDEN_FIELDS}
        if problems:
            return study.form_page(request, asked, values, problems, status_code=422)
        try:
            submit(study.engine, asked.pf, item, answer_value, "browser")
        except QuestionnaireError as e:
            return study.form_page(request, asked, values, [str(e)], status_code=422)
        return thanks

    @station_route
    def _answer_sync(request: Request, name: str) -> Response:
        return answer(request, name, request.state.form_fields)

    async def station_answer(request: Request, name: str) -> Response:
        form = await request.form()
        request.state.form_fields = list(form.multi_items())
        return await run_in_threadpool(_answer_sync, request, name)

    app.add_api_route("/station/{name}/answer", station_answer, methods=["POST"])

    def dashboard_or_error(
        render: Callable[[board.Dashboard], Response], as_json: bool = False
    ) -> Response:
        """``render`` of the dashboard read now, or the database's problem (503)."""
        try:
            data = board.read_dashboard(study.engine, study.protocols, cache=study.occasions)
        except (StudyError, SQLAlchemyError) as e:
            log.error("dashboard: %s", e)
            message = f"the study database cannot be read: {e}"
            if as_json:
                return JSONResponse({"error": message}, status_code=503)
            return PlainTextResponse(message, status_code=503)
        return render(data)

    @app.get("/dashboard", response_class=HTMLResponse)
    def dashboard_page(request: Request) -> Response:
        return dashboard_or_error(
            lambda d: study.render(request, "dashboard.html", d=d, version=__version__)
        )

    @app.get("/dashboard/live", response_class=HTMLResponse)
    def dashboard_live(request: Request) -> Response:
        return dashboard_or_error(lambda d: study.render(request, "_dashboard_live.html", d=d))

    @app.get("/api/status")
    def api_status(request: Request) -> Response:
        return dashboard_or_error(lambda d: JSONResponse(d.as_json()), as_json=True)

    return app
