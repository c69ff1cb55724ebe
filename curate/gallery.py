"""The sample gallery of `curate report` and the card loader of `curate show`: which cards, their pages.

Under ``workspace/reports/``, beside the report's pictures (static files, no server):

    gallery-hardest.html      the hardest kept samples (highest S_diff)
    gallery-label-noise.html  samples flagged label_noise, drawn at random (fixed seed)
    gallery-no-signal.html    samples flagged no_signal_right / no_signal_wrong, at random, reasons interleaved
    gallery-random.html       a random sample (fixed seed) of the kept samples of each tier
    card-<digest>.jpg         a card's thumbnail with its boxes drawn; card-<digest>-full.jpg at full size

What a card shows and how it is drawn is curate/cards.py's; the label-noise page draws the answers'
consensus boxes and names the suspected kind with the label quality. Every page holds at most
``CAP`` cards (48), picked in DuckDB with ``ORDER BY ... LIMIT``: only the picked samples' rows and
rollouts reach Python, so the cost is the same on a thousand samples or a million. Cards are shown
by S_diff, hardest first; the filters (dataset, tier, reason, category) are plain JavaScript.

Image files are named by a digest of everything drawn on them, so a rerun draws nothing it drew
before and a changed score gets a new file; card files no page uses any more are removed.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from core.errors import CurateError
from core.views import NoScoreRunError, Selection, select_runs
from core.workspace import Workspace, stored_label_quality, write_file_atomic
from curate.cards import ANSWER_COLORS, Answer, Card, card_image, digest, fmt, full_width, jpeg

CAP = 48  # cards per page (the random page: CAP // 3 per tier)
SEED = "gallery-v1"  # the "random" picks: md5(seed || sample_id) order, the same on every run
THUMB_WIDTH = 360
TIERS = ("easy", "medium", "hard")


class GalleryError(CurateError):
    pass


@dataclass(frozen=True)
class Section:
    key: str
    file: str
    title: str
    picks: str  # how the cards are chosen, for the page


SECTIONS = (
    Section(
        "hardest",
        "gallery-hardest.html",
        "Hardest kept samples",
        f"the {CAP} kept samples with the highest S_diff",
    ),
    Section(
        "label_noise",
        "gallery-label-noise.html",
        "Flagged label_noise",
        f"up to {CAP} samples flagged label_noise (label quality below the threshold: the answers' "
        "confident consensus, drawn solid white, disagrees with the annotation), drawn at random with a "
        "fixed seed",
    ),
    Section(
        "no_signal",
        "gallery-no-signal.html",
        "No learning signal",
        f"up to {CAP} samples flagged no_signal_right or no_signal_wrong (all G answers score alike), "
        "drawn at random with a fixed seed, the two reasons interleaved",
    ),
    Section(
        "random",
        "gallery-random.html",
        "Random sample per tier",
        f"up to {CAP // 3} kept samples of each tier, drawn at random with a fixed seed",
    ),
)


# ----------------------------------------------------------------------------------------------
# selection: every pick is made in SQL, with a LIMIT


# the model tiers of the selected runs, one row per sample: each (dataset, split) reads the run the
# run-selection rule gives it (``score_selection``, registered by ``select``)
TIERED_SQL = """
SELECT t.run_id, t.sample_id, t.tier, t.s_diff, t.kept, t.filter_reason, t.dataset
FROM tiers t JOIN samples s USING (sample_id)
JOIN score_selection x ON x.run_id = t.run_id AND x.dataset = s.dataset AND x.split = s.split
WHERE t.scorer = 'model'"""


def picks_sql() -> str:
    """Each section's (section, run_id, sample_id) picks. Every pick is a top-N (``ORDER BY ... LIMIT``,
    which DuckDB keeps in a heap of N rows), never a sort or a window over all rows."""
    rnd = "md5($seed || sample_id)"

    def top(where: str, order: str, limit: str = "$cap", group: str = "") -> str:
        return (
            f"(SELECT run_id, sample_id, {order} AS o, '{group}' AS g FROM t WHERE {where} "
            f"ORDER BY o, sample_id LIMIT {limit})"
        )

    def interleaved(parts: list[str]) -> str:  # the first of each part, then the second, ...: at most $cap
        rows = " UNION ALL ".join(parts)
        return (
            f"(SELECT run_id, sample_id FROM (SELECT *, row_number() OVER (PARTITION BY g ORDER BY o, sample_id) "
            f"AS n FROM ({rows})) ORDER BY n, g LIMIT $cap)"
        )

    flat = interleaved(
        [top(f"filter_reason = '{r}'", rnd, group=r) for r in ("no_signal_right", "no_signal_wrong")]
    )
    tiers = interleaved([top(f"kept AND tier = '{t}'", rnd, "$per_tier", t) for t in TIERS])
    return f"""
WITH t AS ({TIERED_SQL})
SELECT 'hardest' AS section, run_id, sample_id FROM {top("kept", "-s_diff")}
UNION ALL SELECT 'label_noise', run_id, sample_id FROM {top("filter_reason = 'label_noise'", rnd)}
UNION ALL SELECT 'no_signal', * FROM {flat}
UNION ALL SELECT 'random', * FROM {tiers}
"""


def totals_sql() -> str:
    return f"""
WITH t AS ({TIERED_SQL})
SELECT count(*) FILTER (kept) AS hardest, count(*) FILTER (filter_reason = 'label_noise') AS label_noise,
       count(*) FILTER (filter_reason IN ('no_signal_right', 'no_signal_wrong')) AS no_signal,
       count(*) FILTER (kept) AS random
FROM t
"""


# the picked samples' rows; `_picked` is a registered (run_id, sample_id) table of at most 4 CAP rows
CARDS_SQL = """
SELECT p.run_id, p.sample_id, s.dataset, s.split, s.task, s.prompt_text, s.category, s.condition, s.boxes,
       i.image_root || '/' || i.file_name AS image_path, i.width, i.height,
       sc.iou_mean, sc.iou_var, sc.p_sem, sc.s_diff, t.tier, t.kept, t.filter_reason, {label_quality}
FROM _picked p
JOIN samples s ON s.sample_id = p.sample_id
LEFT JOIN images i ON i.image_id = s.image_id
LEFT JOIN scores sc ON sc.run_id = p.run_id AND sc.sample_id = p.sample_id
LEFT JOIN tiers t ON t.run_id = p.run_id AND t.sample_id = p.sample_id AND t.scorer = 'model'
"""

ANSWERS_SQL = """
SELECT r.run_id, r.sample_id, r.k, r.text, r.parsed_ok, r.boxes, r.iou, r.fail_reason, r.mean_logprob,
       r.label_ok
FROM rollouts r JOIN _picked p ON r.run_id = p.run_id AND r.sample_id = p.sample_id
ORDER BY r.run_id, r.sample_id, r.k
"""


def _load_cards(con, picked: list[tuple[str | None, str]]) -> dict[tuple[str | None, str], Card]:
    """Cards of the ``(run_id, sample_id)`` pairs (run None: the sample alone), with their answers."""
    pairs = sorted(set(picked), key=lambda p: (p[0] or "", p[1]))
    con.register(
        "_picked",
        pa.table(
            {
                "run_id": pa.array([r for r, _ in pairs], pa.string()),
                "sample_id": pa.array([s for _, s in pairs], pa.string()),
            }
        ),
    )
    try:
        lq = stored_label_quality(con)
        rel = con.execute(CARDS_SQL.format(label_quality=lq))
        cols = [d[0] for d in rel.description]
        cards: dict[tuple[str | None, str], Card] = {}
        for row in rel.fetchall():
            r = dict(zip(cols, row, strict=True))
            scored = r["iou_mean"] is not None
            cards[(r["run_id"], r["sample_id"])] = Card(
                sample_id=r["sample_id"],
                dataset=r["dataset"],
                split=r["split"],
                task=r["task"],
                prompt_text=r["prompt_text"],
                category=r["category"],
                condition=r["condition"],
                image_path=r["image_path"],
                width=int(r["width"] or 0),
                height=int(r["height"] or 0),
                gt_boxes=[list(b) for b in r["boxes"]],
                run_id=r["run_id"] if scored else None,
                iou_mean=r["iou_mean"],
                iou_var=r["iou_var"],
                p_sem=r["p_sem"],
                s_diff=r["s_diff"],
                tier=r["tier"],
                kept=r["kept"],
                filter_reason=r["filter_reason"],
                label_quality=r["label_quality"],
                label_issue=r["label_issue"],
            )
        for run_id, sid, k, text, ok, boxes, iou, reason, lp, lab in con.execute(ANSWERS_SQL).fetchall():
            card = cards.get((run_id, sid))
            if card is not None:
                card.answers.append(
                    Answer(k, text, ok, [list(b) for b in boxes or []], iou, reason, lp, bool(lab))
                )
    finally:
        con.unregister("_picked")
    return cards


def select(con, selection: Selection, cap: int = CAP) -> tuple[dict[str, list[Card]], dict[str, int]]:
    """The cards of every section (each sorted by S_diff, hardest first) and each section's total."""
    selection.register(con)
    params = {"cap": cap, "per_tier": max(1, cap // 3), "seed": SEED}
    picks = con.execute(picks_sql(), params).fetchall()
    (total_row,) = con.execute(totals_sql()).fetchall()
    totals = dict(zip([s.key for s in SECTIONS], total_row, strict=True))
    cards = _load_cards(con, [(r, s) for _, r, s in picks])
    out: dict[str, list[Card]] = {s.key: [] for s in SECTIONS}
    for section, r, s in picks:
        if (r, s) in cards:
            out[section].append(cards[(r, s)])
    for v in out.values():
        v.sort(key=lambda c: (-(c.s_diff if c.s_diff is not None else -1.0), c.sample_id))
    return out, totals


def load_card(
    ws: Workspace, sample_id: str, run_ids: Sequence[str] = (), model: str | None = None
) -> tuple[Card, Selection | None]:
    """One sample's card, from the score run the run-selection rule gives the sample's (dataset,
    split), and that selection (None: no finished run scored its split, so the card is the sample alone)."""
    import duckdb

    with ws.connect(read_only=True) as con:
        try:
            found = con.execute(
                "SELECT dataset, split FROM samples WHERE sample_id = ?", [sample_id]
            ).fetchall()
            if not found:
                raise GalleryError(f"no sample {sample_id!r} in {ws.db_path} (find ids with `curate sql`)")
            dataset, split = found[0]
            try:
                sel = select_runs(con, run_ids, model, datasets=[dataset], split=split)
            except NoScoreRunError:
                if run_ids or model:
                    raise
                sel = None  # never scored: the card shows the ground truth alone
            run = sel.slices[0].run_id if sel else None
            card = _load_cards(con, [(run, sample_id)])[(run, sample_id)]
        except duckdb.Error as e:
            raise GalleryError(f"{ws.db_path}: {str(e).splitlines()[0]}") from None
    if run_ids and card.run_id is None:
        raise GalleryError(f"score run {run} did not score sample {sample_id}")
    return card, sel


# ----------------------------------------------------------------------------------------------
# pages

CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1560px; color: #222; padding: 0 1em; }
nav a { margin-right: 1.2em; } nav a.here { font-weight: bold; color: #222; text-decoration: none; }
.filters { display: flex; gap: 1em; flex-wrap: wrap; align-items: center; margin: 1em 0; padding: .6em .8em;
  background: #f3f4f6; border-radius: 6px; position: sticky; top: 0; z-index: 1; }
.filters label { font-size: 90%; } .legend { font-size: 90%; color: #444; }
.legend .gt { border-top: 3px solid rgb(0,200,0); display: inline-block; width: 26px; vertical-align: middle; }
.legend .cons { border-top: 3px solid #fff; outline: 1px solid #999; display: inline-block; width: 26px; vertical-align: middle; }
.legend .ans { border-top: 3px dashed #e6194b; display: inline-block; width: 26px; vertical-align: middle; }
#cards { display: grid; grid-template-columns: repeat(auto-fill, minmax(372px, 1fr)); gap: 14px; }
.card { border: 1px solid #ddd; border-radius: 6px; padding: 6px; background: #fff; font-size: 13px; }
.card[hidden] { display: none !important; }
.card img { display: block; width: 100%; height: auto; }
.card .prompt { font-weight: 600; margin: 6px 0 2px; }
.card .chip { font-size: 11px; background: #eef; border-radius: 8px; padding: 1px 7px; margin-left: 4px; font-weight: normal; }
.card .flag { background: #fde2e2; }
.card table { border-collapse: collapse; width: 100%; margin: 4px 0; }
.card td { padding: 1px 4px; } .card td:nth-child(odd) { color: #666; }
.card ol { margin: 2px 0; padding-left: 0; list-style: none; columns: 2; font-size: 12px; }
.card li { padding-left: 4px; margin: 1px 0; border-left: 12px solid; }
.card li.bad { color: #999; }
.card .id { font-family: monospace; font-size: 11px; color: #666; }
.empty { color: #666; font-style: italic; }
"""

JS = """
const cards = [...document.querySelectorAll('.card')];
const filters = [...document.querySelectorAll('select[data-filter]')];
const grid = document.getElementById('cards'), count = document.getElementById('count');
const none = document.getElementById('none'), order = document.getElementById('order');
function apply() {
  let n = 0;
  for (const c of cards) {
    const ok = filters.every(f => f.value === '' || c.dataset[f.dataset.filter] === f.value);
    c.hidden = !ok; n += ok;
  }
  count.textContent = n; none.hidden = n > 0;
  const h = filters.filter(f => f.value !== '').map(f => f.dataset.filter + '=' + encodeURIComponent(f.value));
  history.replaceState(null, '', h.length ? '#' + h.join('&') : location.pathname);
}
function sort() {
  const sign = order.value === 'asc' ? 1 : -1;
  cards.sort((a, b) => sign * (a.dataset.sdiff - b.dataset.sdiff) || a.dataset.id.localeCompare(b.dataset.id));
  for (const c of cards) grid.appendChild(c);
}
for (const part of location.hash.slice(1).split('&')) {
  const [k, v] = part.split('=');
  const f = filters.find(f => f.dataset.filter === k);
  if (f && v !== undefined) f.value = decodeURIComponent(v);
}
filters.forEach(f => f.addEventListener('change', apply));
order.addEventListener('change', sort);
document.getElementById('clear').addEventListener('click', () => { filters.forEach(f => f.value = ''); apply(); });
apply();
"""

FILTERS = (("dataset", "dataset"), ("tier", "tier"), ("reason", "reason"), ("category", "category"))


def _e(v) -> str:
    return html.escape(str(v), quote=True)


def _card_html(c: Card, thumb: str, full: str, thumb_size: tuple[int, int]) -> str:
    reason = c.reason
    flag = "" if reason == "kept" else " flag"
    answers = "".join(
        f'<li style="border-color: rgb{ANSWER_COLORS[a.k % len(ANSWER_COLORS)]}"'
        f'{"" if a.parsed_ok else " class=bad"} title="{_e(a.text)}">{a.k}: '
        f"{_e(f'IoU {a.iou:.2f}' if a.parsed_ok else 'unparsed')}</li>"
        for a in c.answers
    )
    cells = [
        ("S_diff", fmt(c.s_diff)),
        ("tier", c.tier or "-"),
        ("P_sem", fmt(c.p_sem)),
        ("IoU mean", fmt(c.iou_mean)),
        ("IoU var", fmt(c.iou_var, 4)),
        ("reason", reason),
        ("label quality", fmt(c.label_quality)),
        ("label issue", c.label_issue or "-"),
        ("dataset", f"{c.dataset}/{c.split}"),
        ("condition", c.condition),
    ]
    rows = "".join(
        "<tr>" + "".join(f"<td>{_e(k)}</td><td>{_e(v)}</td>" for k, v in cells[i : i + 2]) + "</tr>"
        for i in range(0, len(cells), 2)
    )
    cat = c.category or "(none)"
    suspect = (
        f'<span class="chip flag" title="label quality {fmt(c.label_quality)}">suspected: {_e(c.label_issue)}</span>'
        if c.consensus_boxes
        else ""
    )
    w, h = thumb_size
    return f"""<article class="card" data-dataset="{_e(c.dataset)}" data-tier="{_e(c.tier or "")}" \
data-reason="{_e(reason)}" data-category="{_e(cat)}" data-sdiff="{_e(fmt(c.s_diff, 6))}" data-id="{_e(c.sample_id)}">
<a href="{_e(full)}" target="_blank"><img src="{_e(thumb)}" width="{w}" height="{h}" alt="sample {_e(c.sample_id)}"></a>
<div class="prompt">{_e(c.prompt_text)}<span class="chip">{_e(cat)}</span><span class="chip{flag}">{_e(reason)}</span>{suspect}</div>
<table>{rows}</table>
<ol>{answers}</ol>
<div class="id" title="curate show {_e(c.sample_id)}">{_e(c.sample_id)} · {_e(c.task)} · run {_e(c.run_id or "-")}</div>
</article>"""


def render_page(
    section: Section,
    cards: list[Card],
    total: int,
    images: dict[str, tuple[str, str, tuple[int, int]]],
    run_ids: list[str],
    cap: int,
) -> str:
    nav = " ".join(
        f'<a href="{s.file}"{" class=here" if s is section else ""}>{_e(s.title)}</a>' for s in SECTIONS
    )
    selects = []
    for key, label in FILTERS:
        values = sorted({getattr(c, "reason" if key == "reason" else key) or "" for c in cards} - {""})
        if key == "category":
            values = sorted({c.category or "(none)" for c in cards})
        if key == "tier":
            values = [t for t in TIERS if t in values] + [v for v in values if v not in TIERS]
        opts = "".join(f'<option value="{_e(v)}">{_e(v)}</option>' for v in values)
        selects.append(
            f'<label>{label} <select id="f-{key}" data-filter="{key}"><option value="">all</option>{opts}</select></label>'
        )
    body = "\n".join(_card_html(c, *images[c.sample_id + "|" + (c.run_id or "")]) for c in cards)
    consensus = (
        ' &nbsp; <span class="cons"></span> the answers\' consensus (solid white), where the card names a '
        "suspected label issue"
        if any(c.consensus_boxes for c in cards)
        else ""
    )
    empty = (
        f'<p class="empty">No sample in this section ({_e(section.title.lower())}): none in the run.</p>'
        if not cards
        else ""
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{_e(section.title)}: sample gallery</title>
<style>{CSS}</style></head><body>
<nav><a href="index.html">report</a> {nav}</nav>
<h1>{_e(section.title)}</h1>
<p>{len(cards)} cards of the {total} samples this page draws from: {_e(section.picks)}; score run(s) <code>{_e(", ".join(run_ids))}</code>.
Every gallery page shows at most {cap} cards, picked in SQL, so it stays fast on any workspace size;
<code>curate sql</code> finds the others and <code>curate show SAMPLE_ID</code> draws any one.
Click an image for the full size.</p>
<p class="legend"><span class="gt"></span> ground truth (solid green) &nbsp; <span class="ans"></span> the G answers
(dashed, one colour each, listed under the image with their IoU; labelled <i>k: IoU</i> at full size){consensus}</p>
<div class="filters">{"".join(selects)}
<label>order <select id="order"><option value="desc">S_diff, hardest first</option><option value="asc">S_diff, easiest first</option></select></label>
<button id="clear" type="button">clear filters</button> <span>showing <b id="count">{len(cards)}</b> of {len(cards)}</span></div>
{empty}<p id="none" class="empty" hidden>No card matches these filters.</p>
<div id="cards">
{body}
</div>
<script>{JS}</script>
</body></html>
"""


# ----------------------------------------------------------------------------------------------
# files


@dataclass
class GalleryOutcome:
    pages: list[Path]
    n_cards: int
    changed: list[str]  # pages and card images written
    removed: list[str]  # card images no page uses any more
    totals: dict[str, int]


def _write_if_changed(path: Path, data: bytes) -> bool:
    if path.exists() and path.read_bytes() == data:
        return False
    write_file_atomic(path, data)
    return True


def write(ws: Workspace, selection: Selection, out: Path, cap: int = CAP) -> GalleryOutcome:
    """Pick the cards in SQL, draw the ones not drawn yet, write the pages."""
    with ws.connect(read_only=True) as con:
        sections, totals = select(con, selection, cap)
    changed: list[str] = []
    images: dict[str, tuple[str, str, tuple[int, int]]] = {}
    for cards in sections.values():
        for c in cards:
            key = c.sample_id + "|" + (c.run_id or "")
            if key in images:
                continue
            d = digest(c)
            thumb, full = f"card-{d}.jpg", f"card-{d}-full.jpg"
            tw = THUMB_WIDTH
            size = (tw, max(1, round((c.height or 360) * tw / (c.width or 640))))
            if not (out / thumb).exists():
                write_file_atomic(out / thumb, jpeg(card_image(c, tw, labels=False)))
                changed.append(thumb)
            if not (out / full).exists():
                write_file_atomic(out / full, jpeg(card_image(c, full_width(c))))
                changed.append(full)
            images[key] = (thumb, full, size)
    used = {f for t, f, _ in images.values() for f in (t, f)}
    removed = []
    for p in sorted(out.glob("card-*.jpg")):
        if p.name not in used:
            p.unlink(missing_ok=True)
            removed.append(p.name)
    pages = []
    for s in SECTIONS:
        page = render_page(s, sections[s.key], totals[s.key], images, selection.run_ids, cap)
        if _write_if_changed(out / s.file, page.encode()):
            changed.append(s.file)
        pages.append(out / s.file)
    return GalleryOutcome(pages, sum(len(v) for v in sections.values()), changed, removed, totals)


def index_html(outcome: GalleryOutcome, cap: int = CAP) -> str:
    """The report index's gallery paragraph."""
    links = " · ".join(
        f'<a href="{s.file}">{_e(s.title.lower())}</a> ({outcome.totals[s.key]})' for s in SECTIONS
    )
    return (
        f'<h2 id="gallery">Sample gallery</h2><p>See what the scorer saw: {links}. Each card draws the '
        f"ground truth (solid green) and the G answers (dashed, with their IoU) over the image. Every page "
        f"shows at most {cap} cards, picked in SQL; the numbers in brackets count the samples each page "
        f"draws from.</p>\n"
    )
