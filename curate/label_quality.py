"""Label quality from the G answers: how likely a sample's annotation is wrong, and how.

For one sample with annotated boxes A (its category c) and G scored answers k = 1..G:

    w_k      = ok_k exp(mean token log-prob of answer k)     (1 for exp without a log-prob; 0 unparsed)
    medoid   = the parsed answer k* maximising sum_j w_j IoU(k, j)    (matched IoU, as the reward)
    clusters = one per box of k*: every other answer joins with its box matched to it (one-to-one,
               Hungarian) at IoU >= JOIN_IOU
    C_b      = the w-weighted mean of cluster b's boxes             (the consensus box)
    s_b      = (1/G) sum_{k in b} w_k                               (support: share of confident answers)
    rho_b    = w-weighted mean IoU of cluster b's boxes with C_b    (how tightly the answers agree)

The consensus boxes are matched one-to-one to A (Hungarian on IoU, a pair counts at IoU > 0).
Three kinds of evidence that the annotation, not the model, is wrong, each in [0, 1]:

    location  a matched pair (C_b, a) at IoU u:        s_b * max(0, 1 - u / rho_b)
              (the annotation sits further from the consensus than the answers sit from each other)
    label     a matched pair at u >= JOIN_IOU:         (1/G) sum_{k in b} w_k [label of k disagrees with c]
              (the answers find the annotated box and name it otherwise)
    missing   a consensus box matched to no annotated box: s_b
              (the answers agree on an object the annotation does not have)

    label_quality = 1 - max(every evidence of the sample)      (1 when there is none; lower = likelier wrong)
    label_issue   = the kind of that largest evidence, null when it is 0

Both are stored beside S_diff in ``scores`` (docs/curation.md defines them once for users). A
sample whose answers scatter has clusters of low support, and so a high label quality whatever its
IoU: hard is not the same as mislabelled.

``cleanlab_scores`` puts the same answers through cleanlab's object-detection label-quality scores
(``pip install '.[noise]'``), for comparison; ``noise_table(greedy=...)`` also puts a greedy score
run's one answer per sample (temperature 0) through them, its exp(mean log-prob) as the confidence.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import polars as pl
from scipy.optimize import linear_sum_assignment

from core.errors import CurateError
from core.rewards import iou_matrix, match_iou
from core.views import Selection, select_runs
from core.workspace import stored_label_quality

ISSUES = ("location", "label", "missing")
JOIN_IOU = 0.5  # an answer's box joins a consensus cluster at this IoU (Acc@0.5's threshold)
FORMULA = (
    "label_quality = 1 - max(location: s*max(0, 1 - u/rho); label: (1/G) sum w [label disagrees] "
    "at u >= 0.5; missing: s of an unmatched consensus box); s = (1/G) sum_k w_k of a cluster, "
    "w_k = ok_k exp(mean_logprob_k), rho = its answers' mean IoU with its consensus box"
)


class CleanlabMissing(CurateError):
    """cleanlab is an optional extra: one line naming it."""


class GreedyRunError(CurateError):
    """``--greedy-run`` names no finished score run of one answer per sample at temperature 0."""


@dataclass(frozen=True)
class Consensus:
    """What the answers agree on, per consensus box b (arrays of length B)."""

    boxes: np.ndarray  # [B, 4] w-weighted mean box of each cluster
    support: np.ndarray  # [B] (1/G) sum of the members' weights
    rho: np.ndarray  # [B] members' weighted mean IoU with their consensus box
    disagree: np.ndarray  # [B] (1/G) sum of the weights of members whose label disagrees


@dataclass(frozen=True)
class LabelQuality:
    quality: float
    issue: str | None
    consensus: Consensus


def consensus(
    answers: Sequence[np.ndarray], weights: np.ndarray, label_ok: np.ndarray, g: int | None = None
) -> Consensus:
    """The consensus boxes of one sample's parsed answers (module docstring). ``answers``: one
    [m_k, 4] pixel box array per parsed answer; ``weights``: w_k of each; ``label_ok``: whether
    each one's label agrees with the sample; ``g``: G (default: the number of answers)."""
    g = g or len(answers)
    w = np.asarray(weights, dtype=np.float64)
    ok = np.asarray(label_ok, dtype=bool)
    keep = [i for i, a in enumerate(answers) if len(a)]
    empty = Consensus(np.zeros((0, 4)), np.zeros(0), np.zeros(0), np.zeros(0))
    if not keep or g <= 0:
        return empty
    answers = [np.asarray(answers[i], dtype=np.float64).reshape(-1, 4) for i in keep]
    w, ok = w[keep], ok[keep]
    n = len(answers)
    if all(len(a) == 1 for a in answers):  # the common case: one box each, matched IoU = IoU
        agree = iou_matrix(np.concatenate(answers), np.concatenate(answers))  # [n, n]
    else:
        agree = np.array([[match_iou(answers[a], answers[b]) for b in range(n)] for a in range(n)])
    medoid = int(np.argmax(agree @ w))
    seeds = answers[medoid]  # [B, 4]
    nb = len(seeds)
    members: list[list[tuple[np.ndarray, float, bool]]] = [
        [(seeds[b], w[medoid], ok[medoid])] for b in range(nb)
    ]
    single = nb == 1 and all(len(a) == 1 for a in answers)
    for j in range(n):
        if j == medoid:
            continue
        if single:  # the IoU is in ``agree`` already
            if agree[medoid, j] >= JOIN_IOU:
                members[0].append((answers[j][0], w[j], ok[j]))
            continue
        m = iou_matrix(seeds, answers[j])  # [B, m_j]
        rows, cols = linear_sum_assignment(m, maximize=True)
        for r, c in zip(rows, cols, strict=True):
            if m[r, c] >= JOIN_IOU:
                members[r].append((answers[j][c], w[j], ok[j]))
    boxes, support, rho, disagree = [], [], [], []
    for mem in members:
        bx = np.stack([b for b, _, _ in mem])  # [M, 4]
        ww = np.array([x for _, x, _ in mem])
        agrees = np.array([a for _, _, a in mem])
        tot = ww.sum()
        c = (ww[:, None] * bx).sum(0) / tot if tot > 0 else bx.mean(0)
        ious = iou_matrix(bx, c[None])[:, 0]
        boxes.append(c)
        support.append(tot / g)
        rho.append(float((ww * ious).sum() / tot) if tot > 0 else float(ious.mean()))
        disagree.append(float(ww[~agrees].sum() / g))
    return Consensus(np.array(boxes), np.array(support), np.array(rho), np.array(disagree))


def label_quality(
    gt_boxes: np.ndarray,
    answers: Sequence[np.ndarray],
    weights: np.ndarray,
    label_ok: np.ndarray,
    g: int | None = None,
) -> LabelQuality:
    """Label quality and the suspected kind of one sample (module docstring)."""
    cons = consensus(answers, weights, label_ok, g)
    gt = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    ev: list[tuple[float, str]] = []
    matched = np.zeros(len(cons.boxes), dtype=bool)
    if len(cons.boxes) and len(gt):
        m = iou_matrix(cons.boxes, gt)  # [B, A]
        rows, cols = linear_sum_assignment(m, maximize=True)
        for b, a in zip(rows, cols, strict=True):
            u = float(m[b, a])
            if u <= 0:
                continue
            matched[b] = True
            rho = cons.rho[b]
            ev.append((float(cons.support[b] * max(0.0, 1.0 - u / rho)) if rho > 0 else 0.0, "location"))
            if u >= JOIN_IOU:
                ev.append((float(cons.disagree[b]), "label"))
    ev += [(float(cons.support[b]), "missing") for b in np.flatnonzero(~matched)]
    top, kind = max(ev, default=(0.0, None), key=lambda e: e[0])
    top = min(1.0, max(0.0, top))
    return LabelQuality(1.0 - top, kind if top > 0 else None, cons)


def answer_weight(mean_logprob: float | None, parsed_ok: bool) -> float:
    """w_k of one answer (``answer_weights`` for one value)."""
    if not parsed_ok:
        return 0.0
    if mean_logprob is None or np.isnan(mean_logprob):
        return 1.0
    return float(np.exp(min(0.0, max(-50.0, mean_logprob))))


def answer_weights(mean_logprob: pl.Expr, parsed_ok: pl.Expr) -> pl.Expr:
    """w_k = ok_k exp(mean_logprob_k), exp taken as 1 where the log-prob is unknown (as P_sem)."""
    p = mean_logprob.clip(-50.0, 0.0).exp().fill_null(1.0).fill_nan(1.0)
    return p * parsed_ok.cast(pl.Float64)


def label_quality_frame(rollouts: pl.DataFrame, samples: pl.DataFrame) -> pl.DataFrame:
    """One row per sample of ``rollouts`` (sample_id, k, parsed_ok, boxes, mean_logprob, label_ok):
    sample_id, label_quality, label_issue. ``samples``: sample_id and boxes (the annotation)."""
    schema = {"sample_id": pl.String, "label_quality": pl.Float64, "label_issue": pl.String}
    if rollouts.height == 0:
        return pl.DataFrame(schema=schema)
    r = rollouts.with_columns(
        answer_weights(pl.col("mean_logprob"), pl.col("parsed_ok")).alias("_w"),
        pl.col("label_ok").fill_null(True).alias("_ok"),
    ).sort("sample_id", "k")
    grouped = r.group_by("sample_id", maintain_order=True).agg(
        pl.len().alias("_g"), pl.col("boxes"), pl.col("_w"), pl.col("_ok"), pl.col("parsed_ok")
    )
    gt = dict(zip(samples["sample_id"].to_list(), samples["boxes"].to_list(), strict=True))  # the annotations
    out_q, out_i = [], []
    for sid, g, boxes, w, ok, parsed in grouped.iter_rows():
        ans = [
            np.asarray(b, dtype=np.float64).reshape(-1, 4) if p else np.zeros((0, 4))
            for b, p in zip(boxes, parsed, strict=True)
        ]
        lq = label_quality(np.asarray(gt.get(sid) or [], dtype=np.float64), ans, np.array(w), np.array(ok), g)
        out_q.append(lq.quality)
        out_i.append(lq.issue)
    return pl.DataFrame(
        {"sample_id": grouped["sample_id"], "label_quality": out_q, "label_issue": out_i}, schema=schema
    )


# ----------------------------------------------------------------------------------------------
# cleanlab, side by side on the same answers


def _cleanlab():
    try:
        from cleanlab.object_detection import filter as cl_filter
        from cleanlab.object_detection import rank as cl_rank
    except ImportError:
        raise CleanlabMissing(
            "cleanlab is not installed: pip install '.[noise]' (the optional extra, cleanlab==2.9.0)"
        ) from None
    return cl_rank, cl_filter


CONFIDENCES = ("agreement", "logprob")


def _agreement(boxes: list[np.ndarray], g: int) -> list[np.ndarray]:
    """Per answer, per box: the share of the G answers with a box at IoU >= JOIN_IOU to it (itself
    included): how often the model draws that box, a detector-like confidence in [0, 1]."""
    out = []
    for a in boxes:
        hits = np.zeros(len(a))
        for b in boxes:
            if len(a) and len(b):
                hits += iou_matrix(a, b).max(1) >= JOIN_IOU
        out.append(hits / g)
    return out


def cleanlab_inputs(
    rollouts: pl.DataFrame, samples: pl.DataFrame, confidence: str = "agreement"
) -> tuple[list[str], list[dict], list[list[np.ndarray]], list[str]]:
    """cleanlab.object_detection's (labels, predictions) for the samples of ``rollouts``: one
    "image" per sample. labels[i]: the annotated boxes, all in the sample's category; predictions[i]:
    per class, every box of every parsed answer as [x1, y1, x2, y2, conf], in the sample's class when
    the answer's label agrees with the sample, else in a class "other". ``conf``: ``agreement``, the
    share of the G answers that draw the box (IoU >= 0.5), or ``logprob``, the answer's
    exp(mean_logprob) (1 where unknown), which cleanlab's fixed 0.5 / 0.95 cut-offs mostly ignore
    for sampled answers. Returns (sample ids, labels, predictions, class names)."""
    if confidence not in CONFIDENCES:
        raise CurateError(f"confidence {confidence!r}: choose {' or '.join(CONFIDENCES)}")
    cats = sorted({c or "" for c in samples["category"].to_list()})
    classes = [*cats, "other"]
    index = {c: i for i, c in enumerate(classes)}
    info = {
        sid: (boxes, cat or "")
        for sid, boxes, cat in samples.select("sample_id", "boxes", "category").iter_rows()
    }
    r = rollouts.with_columns(
        pl.col("mean_logprob").clip(-50.0, 0.0).exp().fill_null(1.0).fill_nan(1.0).alias("_p"),
        pl.col("label_ok").fill_null(True).alias("_ok"),
    ).sort("sample_id", "k")
    per: dict[str, tuple[int, list]] = {}
    for (sid,), grp in r.group_by("sample_id", maintain_order=True):
        parsed = grp.filter(pl.col("parsed_ok"))
        bxs = [np.asarray(b, dtype=np.float64).reshape(-1, 4) for b in parsed["boxes"].to_list()]
        per[sid] = (grp.height, list(zip(bxs, parsed["_p"].to_list(), parsed["_ok"].to_list(), strict=True)))
    ids = sorted(set(per) & set(info))
    labels, preds = [], []
    for sid in ids:
        boxes, cat = info[sid]
        gt = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        labels.append({"bboxes": gt, "labels": np.full(len(gt), index[cat], dtype=int), "image_name": sid})
        g, answers = per[sid]
        agree = _agreement([a for a, _, _ in answers], g) if confidence == "agreement" else None
        rows: list[list[list[float]]] = [[] for _ in classes]
        for i, (bxs, p, ok) in enumerate(answers):
            k = index[cat] if ok else index["other"]
            conf = agree[i] if agree is not None else np.full(len(bxs), p)
            rows[k] += [[*b, c] for b, c in zip(bxs.tolist(), conf.tolist(), strict=True)]
        preds.append([np.asarray(x, dtype=np.float32).reshape(-1, 5) for x in rows])
    return ids, labels, preds, classes


def cleanlab_scores(
    rollouts: pl.DataFrame, samples: pl.DataFrame, confidence: str = "agreement"
) -> pl.DataFrame:
    """Per sample (sample_id, cleanlab_quality, cleanlab_issue): cleanlab's
    ``object_detection.rank.get_label_quality_scores`` and ``filter.find_label_issues`` at their
    defaults, on ``cleanlab_inputs``. A CleanlabMissing error where cleanlab is not installed."""
    cl_rank, cl_filter = _cleanlab()
    ids, labels, preds, _ = cleanlab_inputs(rollouts, samples, confidence)
    schema = {"sample_id": pl.String, "cleanlab_quality": pl.Float64, "cleanlab_issue": pl.Boolean}
    if not ids:
        return pl.DataFrame(schema=schema)
    scores = cl_rank.get_label_quality_scores(labels, preds, verbose=False)
    issues = cl_filter.find_label_issues(labels, preds)
    return pl.DataFrame(
        {
            "sample_id": ids,
            "cleanlab_quality": np.asarray(scores, dtype=np.float64),
            "cleanlab_issue": issues,
        },
        schema=schema,
    )


# ----------------------------------------------------------------------------------------------
# the workspace side: `curate noise`


GREEDY_HOW = "curate score --samples 1 --temperature 0 --run-id"  # how to make a greedy run
ROLLOUT_COLUMNS = "r.sample_id, r.k, r.parsed_ok, r.boxes, r.mean_logprob, r.label_ok"


def check_greedy_run(con, ws, run_id: str, sel: Selection | None = None) -> None:
    """A one-line GreedyRunError unless ``run_id`` is a finished score run of one answer per sample
    at temperature 0 (a greedy run), and not a run of the selection ``sel`` (the G answers)."""
    rows = con.execute(
        "SELECT finished_at, n_samples, temperature FROM score_runs WHERE run_id = ?", [run_id]
    ).fetchall()
    if not rows or rows[0][0] is None:
        if rows or ws.score_dir(run_id).is_dir():  # started, not folded
            raise GreedyRunError(
                f"--greedy-run {run_id}: the score run is not finished (rerun its `curate score` to finish it)"
            )
        raise GreedyRunError(
            f"--greedy-run {run_id}: no score run of that id (make it: {GREEDY_HOW} {run_id})"
        )
    _, g, temperature = rows[0]
    if g != 1:
        raise GreedyRunError(
            f"--greedy-run {run_id}: the run has {g} answers per sample, not one (make a greedy run: "
            f"{GREEDY_HOW} ID)"
        )
    if temperature != 0:
        raise GreedyRunError(
            f"--greedy-run {run_id}: the run sampled at temperature {temperature:g}, not greedy (0): "
            f"{GREEDY_HOW} ID"
        )
    if sel is not None and run_id in sel.run_ids:
        raise GreedyRunError(
            f"--greedy-run {run_id}: the run selection reads it as the G-answer run too "
            f"({sel.line()}): name the G-answer run with --run-id"
        )


def _rollouts_of(con, picked: str, run_id: str | None = None) -> pl.DataFrame:
    """The rollouts of the samples ``picked`` (a query with run_id and sample_id) lists: from each
    sample's own run, or from the run ``run_id`` (those it scored)."""
    on = "p.run_id = r.run_id" if run_id is None else "r.run_id = $run"
    sql = f"SELECT {ROLLOUT_COLUMNS} FROM rollouts r JOIN ({picked}) p ON {on} AND p.sample_id = r.sample_id"
    return pl.from_arrow(con.sql(sql, params=None if run_id is None else {"run": run_id}).to_arrow_table())


def noise_table(
    ws,
    run_ids: Sequence[str] = (),
    model: str | None = None,
    with_cleanlab: bool = False,
    confidence: str = "agreement",
    greedy: str | None = None,
):
    """(selection, frame): one row per sample of the score runs the run-selection rule picks, with
    its label_quality and label_issue (computed from its rollouts where the run was folded before
    they were kept) and, ``with_cleanlab``, cleanlab's score and flag on the same answers; lowest
    label quality first. ``greedy``: a greedy run's id (``check_greedy_run``): cleanlab's score and
    flag from its answer to each of the same samples, confidence ``logprob`` (with one answer,
    ``agreement`` is always 1), as cleanlab_greedy_quality and cleanlab_greedy_issue (null for the
    samples it did not score). The selection may not read the greedy run itself."""
    with ws.connect(read_only=True) as con:
        sel = select_runs(con, run_ids, model)
        if greedy is not None:
            check_greedy_run(con, ws, greedy, sel)
        sel.register(con)
        lq = stored_label_quality(con)
        picked = f"""
            SELECT sc.run_id, s.sample_id, s.dataset, s.split, s.task, s.category, s.prompt_text, s.boxes,
                   sc.iou_mean, sc.s_diff, {lq}
            FROM scores sc JOIN samples s USING (sample_id)
            JOIN score_selection x ON x.run_id = sc.run_id AND x.dataset = s.dataset AND x.split = s.split"""
        samples = pl.from_arrow(con.sql(picked).to_arrow_table())
        rollouts = None
        if with_cleanlab or samples["label_quality"].null_count():
            rollouts = _rollouts_of(con, picked)
        greedy_rollouts = None if greedy is None else _rollouts_of(con, picked, greedy)
    if rollouts is not None and samples["label_quality"].null_count():
        old = samples.filter(pl.col("label_quality").is_null())
        fresh = label_quality_frame(
            rollouts.filter(pl.col("sample_id").is_in(old["sample_id"].implode())), old
        )
        samples = samples.update(fresh, on="sample_id", how="left", include_nulls=False)
    if with_cleanlab:
        samples = samples.join(cleanlab_scores(rollouts, samples, confidence), on="sample_id", how="left")
    if greedy_rollouts is not None:
        named = {"cleanlab_quality": "cleanlab_greedy_quality", "cleanlab_issue": "cleanlab_greedy_issue"}
        greedy_scores = cleanlab_scores(greedy_rollouts, samples, "logprob").rename(named)
        samples = samples.join(greedy_scores, on="sample_id", how="left")
    return sel, samples.drop("boxes").sort("label_quality", "sample_id", nulls_last=True)
