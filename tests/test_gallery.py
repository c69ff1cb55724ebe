"""The sample gallery and `curate show`: the right cards, picked in SQL under a cap, boxes drawn where
they are, and the pages used as a person would, in headless Chromium."""

from __future__ import annotations

import os
import re
import shutil

import duckdb
import pytest
from PIL import Image
from test_tier import scored_workspace
from typer.testing import CliRunner

from core.views import select_runs
from core.workspace import Workspace
from curate import gallery
from curate.cards import (
    ANSWER_COLORS,
    FULL_MIN_WIDTH,
    GT_COLOR,
    Answer,
    Card,
    card_image,
    card_png,
    full_width,
)
from curate.cli import app
from curate.gallery import CAP, SECTIONS
from curate.report import run_report

runner = CliRunner()
NOISE = 3  # samples the fixture flags label_noise by hand (beside any the label quality flags)


def sql(ws: Workspace, query: str, params=None):
    con = duckdb.connect(str(ws.db_path), read_only=True)
    try:
        return con.execute(query, params or []).fetchall()
    finally:
        con.close()


@pytest.fixture(scope="module")
def reported(sample_workspace, tmp_path_factory):
    ws = scored_workspace(sample_workspace, tmp_path_factory.mktemp("gallery_ws"))
    con = duckdb.connect(str(ws.db_path))
    con.execute(
        """UPDATE tiers SET kept = false, filter_reason = 'label_noise'
           WHERE scorer = 'model' AND sample_id IN (SELECT sample_id FROM tiers WHERE scorer = 'model' AND kept
                                                    ORDER BY sample_id LIMIT ?)""",
        [NOISE],
    )
    con.close()
    return ws, run_report(ws, ["t"])


def page_cards(path) -> list[dict]:
    """Each card of a gallery page: its data-* attributes and image files."""
    text = path.read_text()
    out = []
    for m in re.finditer(
        r'<article class="card" (.*?)>\s*<a href="([^"]+)" target="_blank"><img src="([^"]+)"', text
    ):
        attrs = dict(re.findall(r'data-(\w+)="([^"]*)"', m.group(1)))
        out.append({**attrs, "full": m.group(2), "thumb": m.group(3)})
    return out


# ----------------------------------------------------------------------------------------------
# the pages


def test_every_section_has_its_page_linked_from_the_index(reported):
    ws, out = reported
    index = (out.out_dir / "index.html").read_text()
    for s in SECTIONS:
        assert f'href="{s.file}"' in index
        page = (out.out_dir / s.file).read_text()
        assert f"at most {CAP} cards" in page and 'href="index.html"' in page
        for c in page_cards(out.out_dir / s.file):
            assert (out.out_dir / c["thumb"]).is_file() and (out.out_dir / c["full"]).is_file()
    assert f"at most {CAP} cards" in index


def test_each_section_holds_the_right_cards_sorted_by_s_diff(reported):
    ws, out = reported
    pages = {s.key: page_cards(out.out_dir / s.file) for s in SECTIONS}
    top = sql(
        ws,
        "SELECT sample_id FROM tiers WHERE run_id = 't' AND scorer = 'model' AND kept "
        "ORDER BY s_diff DESC, sample_id LIMIT ?",
        [CAP],
    )
    assert [c["id"] for c in pages["hardest"]] == [r[0] for r in top]
    noise = sql(ws, "SELECT sample_id FROM tiers WHERE scorer = 'model' AND filter_reason = 'label_noise'")
    assert (
        sorted(c["id"] for c in pages["label_noise"]) == sorted(r[0] for r in noise) and len(noise) >= NOISE
    )
    (n_flat,) = sql(
        ws, "SELECT count(*) FROM tiers WHERE scorer = 'model' AND filter_reason LIKE 'no_signal%'"
    )[0]
    assert 0 < len(pages["no_signal"]) == min(CAP, n_flat)
    assert {c["reason"] for c in pages["no_signal"]} <= {"no_signal_right", "no_signal_wrong"}
    assert {c["reason"] for c in pages["random"]} == {"kept"}
    per_tier = {t: sum(c["tier"] == t for c in pages["random"]) for t in ("easy", "medium", "hard")}
    assert per_tier == {"easy": CAP // 3, "medium": CAP // 3, "hard": CAP // 3}
    for cards in pages.values():
        s_diff = [float(c["sdiff"]) for c in cards]
        assert s_diff == sorted(s_diff, reverse=True)


def test_a_card_shows_the_samples_numbers(reported):
    ws, out = reported
    text = (out.out_dir / "gallery-hardest.html").read_text()
    sid = page_cards(out.out_dir / "gallery-hardest.html")[0]["id"]
    prompt, s_diff, p_sem, iou_mean, iou_var, tier, dataset, condition = sql(
        ws,
        "SELECT s.prompt_text, c.s_diff, c.p_sem, c.iou_mean, c.iou_var, t.tier, s.dataset, s.condition "
        "FROM samples s JOIN scores c USING (sample_id) JOIN tiers t USING (run_id, sample_id) "
        "WHERE s.sample_id = ? AND t.scorer = 'model'",
        [sid],
    )[0]
    card = text[text.index(f'data-id="{sid}"') :].split("</article>")[0]
    for v in (f"{s_diff:.3f}", f"{p_sem:.3f}", f"{iou_mean:.3f}", f"{iou_var:.4f}", tier, dataset, condition):
        assert f"<td>{v}" in card
    ious = sql(
        ws, "SELECT iou FROM rollouts WHERE run_id = 't' AND sample_id = ? AND parsed_ok ORDER BY k", [sid]
    )
    assert card.count("IoU 0.") + card.count("IoU 1.") == len(ious) > 0
    assert prompt.split()[0] in card


@pytest.mark.slow
def test_a_rerun_draws_nothing_and_a_smaller_cap_removes_unused_images(reported, tmp_path):
    ws, _ = reported
    again = run_report(ws, ["t"])
    assert again.gallery.changed == [] and again.gallery.removed == []
    # a private copy of the database and reports: the cap bounds every page, old card files go
    own = Workspace(tmp_path)
    shutil.copy2(ws.db_path, own.db_path)
    shutil.copytree(ws.root / "reports", own.root / "reports")
    small = run_report(own, ["t"], cards=3)
    for s in SECTIONS:
        assert 0 < len(page_cards(own.root / "reports" / s.file)) <= 3
    assert small.gallery.removed and "at most 3 cards" in (own.root / "reports" / "index.html").read_text()
    left = {p.name for p in (own.root / "reports").glob("card-*.jpg")}
    used = {
        f
        for s in SECTIONS
        for c in page_cards(own.root / "reports" / s.file)
        for f in (c["thumb"], c["full"])
    }
    assert left == used
    none = run_report(own, ["t"], cards=0)
    assert none.gallery is None and "gallery" not in (own.root / "reports" / "index.html").read_text()


def test_the_cards_are_picked_in_sql_with_a_limit(reported):
    """Only the picked rows reach Python: every fetch is bounded by the cap, whatever the table sizes."""
    ws, _ = reported
    fetched: list[int] = []

    class Result:
        def __init__(self, rel):
            self.rel, self.description = rel, rel.description

        def fetchall(self):
            rows = self.rel.fetchall()
            fetched.append(len(rows))
            return rows

    class Counting:
        def __init__(self, con):
            self.con = con

        def execute(self, *a, **kw):
            return Result(self.con.execute(*a, **kw))

        def __getattr__(self, name):
            return getattr(self.con, name)

    con = duckdb.connect(str(ws.db_path), read_only=True)
    try:
        sections, totals = gallery.select(Counting(con), select_runs(con, ["t"]), cap=5)
    finally:
        con.close()
    (n_samples,) = sql(ws, "SELECT count(*) FROM tiers WHERE run_id = 't' AND scorer = 'model'")[0]
    assert totals["hardest"] > 100 and n_samples > 100
    g = 8  # answers per sample
    assert max(fetched) <= 4 * 5 * g, fetched  # the picks, the cards, their rollouts
    assert all(len(v) <= 5 for v in sections.values())


# ----------------------------------------------------------------------------------------------
# drawing


def synthetic_card(tmp_path, image=True) -> Card:
    path = tmp_path / "grey.png"
    Image.new("RGB", (320, 180), (60, 60, 60)).save(path)
    return Card(
        sample_id="s1",
        dataset="coda",
        split="val",
        task="rec",
        prompt_text="the red car",
        category="car",
        condition="night",
        image_path=str(path) if image else None,
        width=320,
        height=180,
        gt_boxes=[[40.0, 30.0, 120.0, 90.0]],
        run_id="r",
        iou_mean=0.1,
        iou_var=0.02,
        p_sem=0.5,
        s_diff=0.8,
        tier="hard",
        kept=True,
        answers=[
            Answer(0, "...", True, [[200.0, 100.0, 280.0, 160.0]], 0.0),
            Answer(1, "oops", False, [], 0.0, "no_box"),
        ],
    )


def colour_bbox(im, rgb):
    px = im.load()
    pts = [(x, y) for y in range(im.height) for x in range(im.width) if px[x, y] == rgb]
    if not pts:
        return None
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    return min(xs), min(ys), max(xs), max(ys)


def test_box_pixels_are_where_the_boxes_are(tmp_path):
    card = synthetic_card(tmp_path)
    path = tmp_path / "drawn.png"
    card_image(card, 640, labels=False).save(path)  # twice the original size
    with Image.open(path) as im:
        im = im.convert("RGB")
        assert im.size == (640, 360)
        # the ground truth: solid, exactly the box's pixels [80, 60, 240, 180) at scale 2
        assert colour_bbox(im, GT_COLOR) == (80, 60, 239, 179)
        px = im.load()
        assert all(px[80, y] == GT_COLOR for y in range(60, 180))
        assert all(px[x, 60] == GT_COLOR for x in range(80, 240))
        # the answer: dashed in its colour along [400, 200, 560, 320), nowhere else
        ans = ANSWER_COLORS[0]
        assert colour_bbox(im, ans) == (400, 200, 559, 319)
        top = [px[x, 200] == ans for x in range(400, 560)]
        assert 0.3 < sum(top) / len(top) < 0.9  # dashes and gaps
        # inside the boxes and far from them the image is untouched
        for x, y in ((160, 120), (480, 260), (10, 340), (630, 10)):
            assert px[x, y] == (60, 60, 60)


def test_an_unreadable_image_still_gives_a_card(tmp_path):
    card = synthetic_card(tmp_path, image=False)
    im = card_image(card, 360)
    assert im.size == (360, 202) and colour_bbox(im, GT_COLOR) is not None
    assert len(card_png(card)) > 1000


# ----------------------------------------------------------------------------------------------
# curate show


def test_show_writes_the_card_and_prints_its_numbers(reported, tmp_path):
    ws, _ = reported
    sid, x1, y1, x2, y2, width, s_diff = sql(
        ws,
        "SELECT s.sample_id, s.boxes[1][1], s.boxes[1][2], s.boxes[1][3], s.boxes[1][4], i.width, c.s_diff "
        "FROM samples s JOIN images i USING (image_id) JOIN scores c USING (sample_id) "
        "WHERE s.task = 'rec' AND s.dataset = 'coda' ORDER BY c.s_diff DESC, s.sample_id LIMIT 1",
    )[0]
    out = tmp_path / "card.png"
    res = runner.invoke(app, ["show", sid, "-w", str(ws.root), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert sid in res.output and f"{s_diff:.3f}" in res.output and "answer 7" in res.output
    with Image.open(out) as im:
        assert im.format == "PNG"
        im = im.convert("RGB")
        scale = full_width(gallery.load_card(ws, sid)[0]) / width
        # the image sits at the left; the panel's legend swatch is the only other green
        green = colour_bbox(im.crop((0, 0, round(width * scale), im.height)), GT_COLOR)
        assert green == pytest.approx((x1 * scale, y1 * scale, x2 * scale - 1, y2 * scale - 1), abs=1.5)
    # the default file lands in the workspace's reports
    res = runner.invoke(app, ["show", sid, "-w", str(ws.root)])
    assert res.exit_code == 0 and (ws.root / "reports" / f"sample-{sid.replace(':', '_')}.png").is_file()


@pytest.mark.parametrize(
    "args, message",
    [(["nope"], "no sample 'nope'"), (["--run-id", "zzz"], "--run-id zzz: no finished score run")],
)
def test_show_errors_are_one_line(reported, args, message):
    ws, _ = reported
    if args[0] == "--run-id":
        args = [sql(ws, "SELECT sample_id FROM samples ORDER BY sample_id LIMIT 1")[0][0], *args]
    res = runner.invoke(app, ["show", *args, "-w", str(ws.root)])
    assert res.exit_code == 1 and message in res.output
    assert len(res.output.strip().splitlines()) == 1


# ----------------------------------------------------------------------------------------------
# in a browser, as a person uses it


def chromium():
    """Debian's chromium driven by Playwright; skipped when absent, except under CI (.ci/run installs both)."""
    why = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        why, sync_playwright = "playwright is not installed (pip install -e '.[dev]')", None
    exe = shutil.which("chromium")
    if why is None and exe is None:
        why = "no chromium on PATH (apt-get install -y chromium)"
    if why:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI must run the browser test: {why}")
        pytest.skip(why)
    return sync_playwright, exe


@pytest.mark.slow
def test_the_gallery_in_a_browser(reported, tmp_path):
    sync_playwright, exe = chromium()
    ws, out = reported
    hardest = page_cards(out.out_dir / "gallery-hardest.html")
    datasets = sorted({c["dataset"] for c in hardest})
    assert len(datasets) >= 2  # else the filter would show every card
    pick = datasets[0]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, headless=True, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto((out.out_dir / "index.html").as_uri())
            page.wait_for_load_state("load")
            assert page.evaluate("[...document.images].every(i => i.complete && i.naturalWidth > 0)")
            page.click("text=hardest kept samples")
            page.wait_for_load_state("load")
            assert page.url.endswith("gallery-hardest.html")
            assert page.locator(".card:visible").count() == len(hardest)
            assert page.evaluate(
                "[...document.images].length > 0 && [...document.images].every(i => i.complete && i.naturalWidth > 0)"
            )
            # a filter: only that dataset's cards stay, and the counter says how many
            page.select_option("#f-dataset", pick)
            want = sorted(c["id"] for c in hardest if c["dataset"] == pick)
            shown = page.locator(".card:visible")
            assert sorted(shown.evaluate_all("cs => cs.map(c => c.dataset.id)")) == want
            assert page.inner_text("#count") == str(len(want))
            assert page.url.endswith(f"#dataset={pick}")
            page.screenshot(path=str(tmp_path / "gallery-filtered.png"), full_page=False)
            # a second filter narrows further; clearing brings every card back
            tier = next(c["tier"] for c in hardest if c["dataset"] == pick)
            page.select_option("#f-tier", tier)
            n = sum(c["dataset"] == pick and c["tier"] == tier for c in hardest)
            assert page.locator(".card:visible").count() == n
            page.click("#clear")
            assert page.locator(".card:visible").count() == len(hardest)
            # the easiest-first order reverses the S_diff order
            page.select_option("#order", "asc")
            got = page.locator(".card").evaluate_all("cs => cs.map(c => Number(c.dataset.sdiff))")
            assert got == sorted(got)
            # a link with a filter in its hash opens filtered; the full-size image opens
            page.goto((out.out_dir / "gallery-random.html").as_uri() + "#tier=hard")
            page.wait_for_load_state("load")
            tiers = page.locator(".card:visible").evaluate_all("cs => cs.map(c => c.dataset.tier)")
            assert tiers == ["hard"] * (CAP // 3) and page.locator(".card").count() == 3 * (CAP // 3)
            page.goto((out.out_dir / hardest[0]["full"]).as_uri())
            assert page.evaluate("document.images[0].naturalWidth") >= FULL_MIN_WIDTH
            assert errors == []
        finally:
            browser.close()
    with Image.open(tmp_path / "gallery-filtered.png") as im:
        assert im.size == (1400, 1000)
