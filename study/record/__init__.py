"""The record of a study: the database schema, the database, an attempt's recorder, export.

- `schema`: every table, and `SAMPLE_COLUMNS` / `EVENT_COLUMNS`, the one
  declaration of the sample and event columns (imports SQLAlchemy only,
  so `analysis` can read it);
- `database`: opening, the schema check, the writes of a study's life cycle;
- `recorder`: `TrialRecorder`, an attempt's buffer, and `TrialOutcome`;
- `export`: every table as CSV and Parquet;
- `verify`: `verify_database`, the content hashes and triggers checked
  (missing, changed or orphaned data), behind `study verify`;
- `rescue`: `import_rescue_file`, a trial whose final write failed brought
  back from its rescue file, behind `study recover-unsaved`.

May import: `ngsc`, `study.errors` (and `study.__version__`, written into
a new database).
"""
