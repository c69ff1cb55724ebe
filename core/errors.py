"""The one error base of every stage: a CLI catches ``CurateError`` and prints its one line.

Each stage raises its own subclass (``ConvertError``, ``ScoreError``, ``TrainingError``, ...), with a
message that names the file, the record and the reason; anything else escaping a stage is a bug
and keeps its traceback.
"""

from __future__ import annotations


class CurateError(Exception):
    """A user-facing failure of a stage: bad input, a missing table or file, a refused setting."""
