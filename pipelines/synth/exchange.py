"""The exchange formats built from RefCOCO val: VLM-R1 JSONL and the lmms-lab parquet."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

if TYPE_CHECKING:
    from pipelines.synth.refer import Ref
from pipelines.synth.common import (
    Shot,
    from_xywh,
    instances_box,
    jpeg_bytes,
    json_bytes,
    latent_row,
    write_bytes,
)

REC_PROMPT = "<image>Please provide the bounding box coordinate of the region this sentence describes: {}."
LMMS_QUESTION = (
    "Please carefully observe the area circled in the image and come up with a caption for the area."
)


def write_exchange(out: Path, val: list[tuple[Ref, Shot]], boxes, cats, cat_name) -> list[dict[str, Any]]:
    """VLM-R1 REC JSONL (one line per sentence) and an lmms-lab parquet (one row per ref)."""
    rows: list[dict[str, Any]] = []
    lines = []
    table: dict[str, list] = {
        k: []
        for k in (
            "question_id",
            "image",
            "question",
            "answer",
            "segmentation",
            "bbox",
            "iscrowd",
            "file_name",
        )
    }
    for r, s in val:
        key = (r.image_index, r.obj)
        x1, y1, x2, y2 = boxes[key]
        o = s.scene.objects[r.obj]
        ib = [math.floor(v + 0.5) for v in (x1, y1, x2, y2)]
        for sid, e in r.sents:
            lines.append(
                json_bytes(
                    {
                        "id": sid,
                        "image": s.file_name,
                        "conversations": [
                            {"from": "human", "value": REC_PROMPT.format(e.sent)},
                            {"from": "gpt", "value": f"[{ib[0]}, {ib[1]}, {ib[2]}, {ib[3]}]"},
                        ],
                    }
                )
            )
            rows.append(
                latent_row(
                    "vlmr1-jsonl",
                    "val",
                    f"coco/train2014/{s.file_name}",
                    s.file_name,
                    s.scene,
                    o,
                    str(sid),
                    cat_name[cats[key]],
                    [float(v) for v in ib],
                    exprs=[(sid, e.sent, e.complexity)],
                    ref_id=r.ref_id,
                )
            )
        xywh = instances_box(boxes[key])
        qid = f"refcoco_val_{r.ref_id}"
        table["question_id"].append(qid)
        table["image"].append({"bytes": jpeg_bytes(s.scene.image), "path": s.file_name})
        table["question"].append(LMMS_QUESTION)
        table["answer"].append([e.sent for _, e in r.sents])
        table["segmentation"].append([x1, y1, x2, y1, x2, y2, x1, y2])
        table["bbox"].append([float(v) for v in xywh])
        table["iscrowd"].append(0)
        table["file_name"].append(s.file_name)
        rows.append(
            latent_row(
                "lmms-parquet",
                "val",
                f"coco/train2014/{s.file_name}",
                s.file_name,
                s.scene,
                o,
                qid,
                cat_name[cats[key]],
                from_xywh(xywh),
                ref_id=r.ref_id,
                exprs=[(sid, e.sent, e.complexity) for sid, e in r.sents],
            )
        )
    write_bytes(out / "vlmr1" / "rec_val.jsonl", b"".join(line + b"\n" for line in lines))
    schema = pa.schema(
        [
            ("question_id", pa.string()),
            ("image", pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
            ("question", pa.string()),
            ("answer", pa.list_(pa.string())),
            ("segmentation", pa.list_(pa.float64())),
            ("bbox", pa.list_(pa.float64())),
            ("iscrowd", pa.int8()),
            ("file_name", pa.string()),
        ]
    )
    path = out / "lmms" / "val-00000-of-00001.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(table, schema=schema), path, compression="none")  # bytes independent of codecs
    return rows
