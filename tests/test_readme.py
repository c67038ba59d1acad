"""The README's set-up commands are the ones CI runs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Set-up and the two commands", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", section)


def test_readme_gives_two_commands_that_each_do_all_set_up():
    main, tests = readme_commands()[:2]
    for command in (main, tests):
        assert command.startswith("python3 -m venv .venv && . .venv/bin/activate")
        assert "pip install torch==2.13.0 && pip install -e " in command
    assert tests.endswith("pytest") or " pytest" in tests


def test_ci_runs_the_readme_test_command_verbatim():
    tests = readme_commands()[1]
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert tests in ci


def test_the_suite_keeps_its_order_under_xdist(request):
    # tests/conftest.py: files reach the workers in the order collected, the longest first
    if hasattr(request.config.option, "loadscopereorder"):
        assert request.config.option.loadscopereorder is False
    assert request.config.pluginmanager.has_plugin("xdist") == hasattr(
        request.config.option, "loadscopereorder"
    )
