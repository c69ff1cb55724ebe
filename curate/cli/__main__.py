"""``python -m curate.cli``: the library's `curate` commands."""

from curate.cli import app

app()
