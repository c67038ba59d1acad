"""The pydantic base of every table a protocol file holds: strict, closed, frozen.

Strict types (a string where a number belongs is an error, not a
conversion), no unknown keys (a misspelt field is refused), and frozen
values, so a validated protocol cannot change under the code that reads it.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class StrictModel(BaseModel):
    """A validated table of a protocol file (module docstring)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
