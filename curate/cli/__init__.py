"""`curate`: the command line around the pure curation stages. Each command parses, calls, writes.

One module per command (or pair of commands), registered here in the order `curate --help` lists
them. The stages that load torch, scipy or matplotlib (score, tier, manifest, report) are imported
in their command, so that `curate sql` and `curate convert` start without them.
"""

from __future__ import annotations

import typer

from curate.cli import convert, manifest, report, score, sql, tier

app = typer.Typer(
    help="Curate driving-perception grounding data: convert, score, tier, manifest, query.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
for command in (
    convert.convert,
    score.score,
    sql.sql,
    tier.tier,
    tier.noise,
    manifest.manifest,
    report.report,
    report.show,
):
    app.command()(command)
