"""`train eval`: greedy answers on a manifest or a dataset split, scored with the reward code.

One pass: batch the examples -> one greedy answer each (temperature 0, k = 1) -> ``score_answer``
(core.rewards, the same function that scores curation rollouts and GRPO rewards) -> metrics over the whole set and per task, dataset, category, condition and object size.

Metrics (every one in [0, 1]; the Markdown table prints them in %):
- ``format_rate``: share of samples whose answer parsed and survived ``sanitize``.
- ``miou``: mean per-sample IoU (``match_iou``: one-to-one matching over max(#pred, #gt), so
  extra and missing boxes both cost; a failed answer scores 0), over every sample of the group;
  ``miou_rec`` / ``miou_ground`` split it by task.
- ``acc50`` (``rec`` only): share of samples with IoU >= 0.5. A second box in a one-box answer
  halves its IoU, as in the reward.
- ``ap`` / ``ap50`` (``ground`` only): COCO AP@[.5:.95] and AP at IoU 0.5 from pycocotools, one
  COCO image per sample, the sample's category as the COCO category (a category the sample does
  not name gets no detections), each predicted box a detection scored exp(mean token log-prob)
  of its answer (every box of an answer shares the answer's score), at most 100 per image.
  A group's AP is AP over the images of that group, from one ``evaluate()`` of the whole set.
- Size buckets use COCO's area thresholds on original-image pixels: ``small`` < 32^2 <=
  ``medium`` < 96^2 <= ``large``. A ``rec`` sample's area is its box's; a ``ground`` sample's is
  the mean area of its targets (COCO buckets boxes, we bucket samples: one sample, one row).
- ``condition`` comes from the caller (the CLI passes ``samples.condition``: fog, night, rain,
  snow, dusk, day); samples it does not name are ``unknown``.

Deliberately left out: sampling-based metrics (pass@k), per-box size AP (COCO's APs/APm/APl).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa

from core.models.adapters import Adapter
from core.models.budget import RULE, batch_budget
from core.models.protocol import Completion, GenConfig
from core.rewards import score_answer
from core.samples import IMAGE_ERRORS, gt_boxes, load_rgb, requests_for
from core.workspace import WorkspaceError, write_file_atomic
from train.data import DataError, Example

SIZE_SMALL = 32**2  # COCO's area thresholds (pixels^2)
SIZE_MEDIUM = 96**2
SIZE_ORDER = ("small", "medium", "large", "unknown")
DIMENSIONS = ("task", "dataset", "category", "condition", "size")
NO_CATEGORY = "(none)"
UNKNOWN = "unknown"
JSON_VERSION = 1
MAX_DETS = 100  # COCO's per-image detection cap for AP


@dataclass(frozen=True)
class EvalConfig:
    """What `train eval` was asked, written beside its results (``config.toml``)."""

    model: str = "base"
    manifests: tuple[str, ...] = ()
    dataset: str | None = None
    split: str | None = None
    batch_size: int = 8
    max_new_tokens: int | None = None
    seed: int = 0
    engine: str = "transformers"
    tensor_parallel_size: int = 1
    trust_remote_code: bool = False


# ----------------------------------------------------------------------------------------------
# results
@dataclass(frozen=True)
class SampleResult:
    """One evaluated sample. ``boxes``: the sanitised predicted boxes ([M, 4] original pixels,
    empty when the answer failed); ``score``: exp(mean log-prob) of the answer, in [0, 1]."""

    sample_id: str
    dataset: str
    split: str
    task: str
    category: str
    condition: str
    size: str
    area: float | None  # the size bucket's area (mean target area for ground), None without targets
    n_gt: int
    ok: bool
    reason: str | None
    iou: float
    score: float
    boxes: list[list[float]]
    text: str
    truncated: bool = False  # cut at the token budget before EOS


@dataclass(frozen=True)
class Metrics:
    """Metrics of one group of samples; a metric is None where no sample of the group has it."""

    n: int
    n_rec: int
    n_ground: int
    acc50: float | None
    miou: float | None
    miou_rec: float | None
    miou_ground: float | None
    ap: float | None
    ap50: float | None
    format_rate: float | None
    truncated: float | None = None  # share of answers cut at the token budget


@dataclass(frozen=True)
class EvalResult:
    """``overall`` metrics, ``breakdown[dimension][group]`` for each of ``DIMENSIONS``, every
    sample's result and how the run was made (model, decoding)."""

    overall: Metrics
    breakdown: dict[str, dict[str, Metrics]]
    samples: list[SampleResult]
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": JSON_VERSION,
            "meta": self.meta,
            "overall": asdict(self.overall),
            "breakdown": {
                d: {g: asdict(m) for g, m in groups.items()} for d, groups in self.breakdown.items()
            },
            "samples": [asdict(s) for s in self.samples],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EvalResult:
        if d.get("version") != JSON_VERSION:
            raise ValueError(f"evaluation file version {d.get('version')!r}, expected {JSON_VERSION}")
        return cls(
            overall=Metrics(**d["overall"]),
            breakdown={
                dim: {g: Metrics(**m) for g, m in groups.items()} for dim, groups in d["breakdown"].items()
            },
            samples=[SampleResult(**s) for s in d["samples"]],
            meta=dict(d.get("meta") or {}),
        )

    def to_json(self, path: str | os.PathLike) -> Path:
        """Write the result as JSON via a temp file + rename (a reader never sees half a file)."""
        return write_file_atomic(Path(path), json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n")

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> EvalResult:
        path = Path(path)
        try:
            return cls.from_dict(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not an evaluation result: {e}") from None

    def to_markdown(self) -> str:
        """A results table as a paper prints one: a caption, then one row per group."""
        m = self.meta
        model = m.get("model") or "?"
        fp = (m.get("fingerprint") or "")[:12]
        caption = (
            f"Evaluation of `{model}`{f' ({fp})' if fp else ''}: greedy decoding, "
            f"{self.overall.n} samples ({self.overall.n_rec} rec, {self.overall.n_ground} ground). "
            "Acc@0.5 (`rec` only), mean IoU, COCO AP@[.5:.95] and AP50 (`ground` only) and the format "
            "rate, in %; — where no sample of the row has the metric. Size: COCO area buckets of the "
            "target box (mean target area for `ground`)."
        )
        head = "| by | group | n | Acc@0.5 | mean IoU | AP | AP50 | format |"
        rule = "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"
        lines = [caption, "", head, rule, _row("**all**", "", self.overall)]
        for dim in DIMENSIONS:
            for i, (group, metrics) in enumerate(self.breakdown.get(dim, {}).items()):
                lines.append(_row(dim if i == 0 else "", group, metrics))
        return "\n".join(lines) + "\n"


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f}"


def _cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def _row(dim: str, group: str, m: Metrics) -> str:
    cells = [dim, _cell(group), str(m.n), _pct(m.acc50), _pct(m.miou), _pct(m.ap), _pct(m.ap50)]
    return "| " + " | ".join(cells + [_pct(m.format_rate)]) + " |"


# ----------------------------------------------------------------------------------------------
# per-sample scoring
def size_bucket(area: float | None) -> str:
    if area is None or not math.isfinite(area):
        return UNKNOWN
    return "small" if area < SIZE_SMALL else "medium" if area < SIZE_MEDIUM else "large"


def _mean_area(gt: np.ndarray) -> float | None:
    if not len(gt):
        return None
    return float(np.mean((gt[:, 2] - gt[:, 0]) * (gt[:, 3] - gt[:, 1])))


def _score_of(mean_logprob: float) -> float:
    # A NaN mean (no tokens) ranks last rather than poisoning COCO's sort.
    return float(math.exp(min(0.0, mean_logprob))) if math.isfinite(mean_logprob) else 0.0


def score_sample(
    e: Example, completion: Completion, adapter: Adapter, condition: str = UNKNOWN
) -> SampleResult:
    """One example and its greedy answer (raw, from a backend with ``adapter``) -> its result,
    scored by ``score_answer`` as in `curate score`."""
    gt = gt_boxes(e.boxes)
    size = (int(e.width), int(e.height))
    s = score_answer(
        completion.text, gt, e.width, e.height, to_pixels=adapter.pixel_mapper(size, completion.input_size)
    )
    area = _mean_area(gt)
    return SampleResult(
        sample_id=e.sample_id,
        dataset=e.dataset,
        split=e.split,
        task=e.task,
        category=e.category or NO_CATEGORY,
        condition=condition or UNKNOWN,
        size=size_bucket(area),
        area=area,
        n_gt=len(gt),
        ok=s.ok,
        reason=None if s.ok else s.reason,
        iou=float(s.iou),
        score=_score_of(float(completion.mean_logprob)),
        boxes=s.boxes.tolist() if s.ok else [],
        text=str(completion.text),
        truncated=not completion.finished,
    )


# ----------------------------------------------------------------------------------------------
# COCO AP
class CocoAP:
    """pycocotools over the ``ground`` samples: ``evaluate()`` once, then AP of any subset.

    Each sample is one COCO image (id = its position + 1). COCOeval's ``accumulate`` reads
    ``evalImgs`` by position, so a subset is evaluated by blanking (None) the entries of other
    images, which ``accumulate`` skips, instead of re-running the per-image matching.
    """

    def __init__(self, results: Sequence[SampleResult], targets: Sequence[np.ndarray]):
        cat_id = {c: i + 1 for i, c in enumerate(sorted({r.category for r in results}))}
        self.n = len(results)
        self.categories = [{"id": i, "name": c} for c, i in cat_id.items()]
        self.images = [{"id": i} for i in range(1, self.n + 1)]
        self.gts, self.dts = [], []
        for img_id, (r, gt) in enumerate(zip(results, targets, strict=True), start=1):
            c = cat_id[r.category]
            for b in gt:
                self.gts.append(_coco_ann(len(self.gts) + 1, img_id, c, b))
            for b in r.boxes:
                self.dts.append(_coco_ann(len(self.dts) + 1, img_id, c, b, score=r.score))
        self._evaluated = None

    def _coco(self, anns: list[dict]):
        from pycocotools.coco import COCO

        coco = COCO()
        coco.dataset = {"images": self.images, "annotations": anns, "categories": self.categories}
        coco.createIndex()
        return coco

    def _run(self):
        from pycocotools.cocoeval import COCOeval

        if self._evaluated is None:
            with contextlib.redirect_stdout(io.StringIO()):  # pycocotools reports progress on stdout
                ev = COCOeval(self._coco(self.gts), self._coco(self.dts), iouType="bbox")
                ev.params.areaRng = [[0.0, 1e10]]  # sizes are bucketed per sample, not per box
                ev.params.areaRngLbl = ["all"]
                ev.params.maxDets = [MAX_DETS]
                ev.evaluate()
            self._evaluated = (ev, list(ev.evalImgs))
        return self._evaluated

    def ap(self, image_ids: Iterable[int] | None = None) -> tuple[float | None, float | None]:
        """(AP@[.5:.95], AP50) over the given images (all when None); (None, None) without targets."""
        if not self.n:
            return None, None
        ev, all_imgs = self._run()
        keep = None if image_ids is None else set(image_ids)
        ev.evalImgs = [
            e if e is not None and (keep is None or e["image_id"] in keep) else None for e in all_imgs
        ]
        with contextlib.redirect_stdout(io.StringIO()):
            ev.accumulate()
        p = ev.eval["precision"][:, :, :, 0, 0]  # [T iou thresholds, R recall points, K categories]
        valid = p > -1  # -1: a category with no target among these images
        if not valid.any():
            return None, None
        ap = float(np.mean(p[valid]))
        ap50 = float(np.mean(p[0][valid[0]])) if valid[0].any() else None
        return ap, ap50


def _coco_ann(ann_id: int, img_id: int, cat: int, box, score: float | None = None) -> dict:
    x1, y1, x2, y2 = (float(v) for v in box)
    w, h = x2 - x1, y2 - y1
    # ids from 1: COCOeval stores the matched gt id and treats 0 as "unmatched".
    ann = {"id": ann_id, "image_id": img_id, "category_id": cat, "bbox": [x1, y1, w, h], "area": w * h}
    if score is None:
        ann["iscrowd"] = 0
    else:
        ann["score"] = score
    return ann


# ----------------------------------------------------------------------------------------------
# metrics
def _mean(xs: Sequence[float]) -> float | None:
    return float(np.mean(xs)) if len(xs) else None


def _metrics(idx: Sequence[int], results: Sequence[SampleResult], coco: CocoAP | None, img_of) -> Metrics:
    rs = [results[i] for i in idx]
    rec = [r for r in rs if r.task == "rec"]
    ground_idx = [i for i in idx if results[i].task == "ground"]
    ground = [results[i] for i in ground_idx]
    ap = ap50 = None
    if coco is not None and ground_idx:
        ap, ap50 = coco.ap(img_of[i] for i in ground_idx)
    return Metrics(
        n=len(rs),
        n_rec=len(rec),
        n_ground=len(ground),
        acc50=_mean([float(r.iou >= 0.5) for r in rec]),
        miou=_mean([r.iou for r in rs]),
        miou_rec=_mean([r.iou for r in rec]),
        miou_ground=_mean([r.iou for r in ground]),
        ap=ap,
        ap50=ap50,
        format_rate=_mean([float(r.ok) for r in rs]),
        truncated=_mean([float(r.truncated) for r in rs]),
    )


def _group_order(dim: str, keys: Iterable[str]) -> list[str]:
    if dim == "size":
        return [k for k in SIZE_ORDER if k in set(keys)]
    if dim == "task":
        return sorted(keys, key=lambda k: ({"rec": 0, "ground": 1}.get(k, 2), k))
    return sorted(keys, key=lambda k: (k in (UNKNOWN, NO_CATEGORY), k))  # unknowns last


def summarize(results: Sequence[SampleResult], gt: Sequence[np.ndarray], meta=None) -> EvalResult:
    """Metrics over per-sample results (``gt``: each sample's target boxes, for COCO AP)."""
    ground_idx = [i for i, r in enumerate(results) if r.task == "ground"]
    coco = None
    img_of: dict[int, int] = {}
    if ground_idx:
        coco = CocoAP([results[i] for i in ground_idx], [gt[i] for i in ground_idx])
        img_of = {i: n + 1 for n, i in enumerate(ground_idx)}
    everything = list(range(len(results)))
    breakdown: dict[str, dict[str, Metrics]] = {}
    for dim in DIMENSIONS:
        groups: dict[str, list[int]] = {}
        for i, r in enumerate(results):
            groups.setdefault(getattr(r, dim), []).append(i)
        breakdown[dim] = {g: _metrics(groups[g], results, coco, img_of) for g in _group_order(dim, groups)}
    return EvalResult(
        overall=_metrics(everything, results, coco, img_of),
        breakdown=breakdown,
        samples=list(results),
        meta=dict(meta or {}),
    )


# ----------------------------------------------------------------------------------------------
# the pass
def _load_image(path: str):
    try:
        return load_rgb(path)
    except IMAGE_ERRORS as e:
        raise DataError(f"{path}: cannot read image: {type(e).__name__}: {e}") from None


def evaluate(
    backend,
    examples: Sequence[Example],
    *,
    batch_size: int = 8,
    max_new_tokens: int | None = None,
    seed: int = 0,
    conditions: Mapping[str, str] | None = None,
    image_loader: Callable[[str], Any] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    """Greedy answers for ``examples`` scored by the reward code; see the module docstring.

    ``conditions``: sample_id -> condition (missing ids are ``unknown``). ``image_loader``: path ->
    PIL image (default: the trainer's cached RGB loader; an unreadable image raises ``DataError``).
    ``progress(done, total)`` is called after each batch. ``max_new_tokens`` None: each batch's
    answer budget from its targets (core/models/budget.py); a number: that many for every answer.
    """
    if not examples:
        raise ValueError("nothing to evaluate: no examples")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    load = image_loader or _load_image
    conditions = conditions or {}
    results: list[SampleResult] = []
    for start in range(0, len(examples), batch_size):
        batch = list(examples[start : start + batch_size])
        requests = requests_for(batch, load)
        budget = batch_budget(backend, requests, max_new_tokens)
        groups = backend.sample(requests, 1, GenConfig(max_new_tokens=budget, temperature=0.0, seed=seed))
        if len(groups) != len(batch) or any(len(g) < 1 for g in groups):
            raise RuntimeError(f"backend returned {len(groups)} answer groups for {len(batch)} requests")
        for e, group in zip(batch, groups, strict=True):
            results.append(score_sample(e, group[0], backend.adapter, conditions.get(e.sample_id, UNKNOWN)))
        if progress is not None:
            progress(len(results), len(examples))
    meta = {
        "model": getattr(backend, "name", None),
        "engine": getattr(backend, "engine", "transformers"),
        "fingerprint": getattr(backend, "fingerprint", None),
        "prompt_version": getattr(backend, "prompt_version", None),
        "decoding": "greedy",
        "max_new_tokens": max_new_tokens or RULE,
        "truncated_share": _mean([float(r.truncated) for r in results]),
        "seed": seed,
        "batch_size": batch_size,
    }
    return summarize(results, [gt_boxes(e.boxes) for e in examples], meta)


def conditions_from_workspace(ws, sample_ids: Iterable[str]) -> dict[str, str]:
    """sample_id -> ``samples.condition`` from the workspace database (opened read-only)."""
    ids = pa.table({"sample_id": pa.array(list(dict.fromkeys(sample_ids)), pa.string())})
    with ws.connect(read_only=True) as con:
        try:
            con.register("eval_ids", ids)
            rows = con.execute(
                "SELECT s.sample_id, s.condition FROM samples s JOIN eval_ids USING (sample_id)"
            ).fetchall()
        except duckdb.Error as e:
            first = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise WorkspaceError(f"{ws.db_path}: cannot read sample conditions: {first}") from None
    return {sid: cond or UNKNOWN for sid, cond in rows}
