"""``study serve``: the participant's questionnaire pages and the experimenter's live dashboard.

A local web application (FastAPI, server-rendered Jinja2 pages, a few lines
of JavaScript that poll once a second), reading and writing the study
database through the same functions the sessions use:

- `app`: the application factory `create_app(db_url, token=None)` and its
  routes: ``/station/{name}`` (the questionnaire due now for the participant
  at that station, answered through `study.runtime.questionnaires.submit`)
  and ``/dashboard`` (every participant's progress, every station's state,
  aborted attempts, warnings; ``/api/status`` the same as JSON);
- `dashboard`: what the dashboard shows, read with SQLAlchemy Core queries
  (SQLite and PostgreSQL alike);
- `participant`: the station's participant, the questionnaire due, and the
  posted form turned into an answer;
- `protocols`: the stored protocols, parsed once per hash;
- `security`: the bind check (a public address needs a token), the token
  guard, the per-page form tokens (CSRF) and the response headers;
- ``templates/``: the pages (plain HTML, CSS inline, no build step).

A participant's page shows the mode's neutral label, never the method, and
only the data of the participant at that station.

May import: ngsc, study.errors, study.strict, study.record, study.config,
study.design, study.runtime.
"""
