"""``python -m study.cli``: the ``study`` command without its console script."""

from study.cli import app

app(prog_name="study")
