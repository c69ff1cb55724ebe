"""VLM-R1 JSONL and lmms-lab parquet importers."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import write_images
from PIL import Image

from curate.convert import ConvertError, ConvertOptions, convert
from curate.convert.coco import split_from_name
from curate.convert.lmms import safe_image_name
from curate.convert.vlmr1 import extract_expression, parse_box

VLMR1_PROMPT = (
    "<image>Please provide the bounding box coordinate of the region this sentence describes: {}. "
    "First output the thinking process in <think> </think> tags and then output the final answer in "
    "<answer> </answer> tags. Output the final answer in JSON format."
)


def reasons(res, kind="expression"):
    return {(r["source"], r["record_key"]): r["reason"] for r in res.rejects.to_pylist() if r["kind"] == kind}


def balanced(res):
    for kind, c in res.counts.items():
        assert c["in"] == c["out"] + c["rejected"], kind
    assert sum(c["rejected"] for c in res.counts.values()) == res.rejects.num_rows


# ----------------------------------------------------------------------------------------------
# pieces


@pytest.mark.parametrize(
    "prompt, expr",
    [
        (
            VLMR1_PROMPT.format("woman in gray shirt facing camera on right"),
            "woman in gray shirt facing camera on right",
        ),
        ("<image>\nLocate the house in this image.", "the house"),
        ("<image>Find the red car on the left", "the red car on the left"),
        ("<image>Output the bounding box of the man with a hat in the image.", "the man with a hat"),
        ("<image>Where is the dog?", "the dog"),
        ("<image>Give the <ref>zebra behind</ref> box", "zebra behind"),
        ("<image>man in red, 2nd from left", "man in red, 2nd from left"),  # no wrapper: kept whole
        ("<image>describes: 'the café'.", "the café"),
    ],
)
def test_expression_is_cut_out_of_its_instruction(prompt, expr):
    assert extract_expression(prompt) == expr


@pytest.mark.parametrize(
    "answer, box, problem",
    [
        ("[72.32, 2.16, 353.85, 472.97]", (72.32, 2.16, 353.85, 472.97), None),
        ("<think>it is there</think><answer>[1, 2, 3, 4]</answer>", (1.0, 2.0, 3.0, 4.0), None),
        ('```json\n{"bbox_2d": [10, 20, 30, 40], "label": "car"}\n```', (10.0, 20.0, 30.0, 40.0), None),
        ({"bbox_2d": [1, 2, 3, 4]}, (1.0, 2.0, 3.0, 4.0), None),
        ([[1, 2, 3, 4]], (1.0, 2.0, 3.0, 4.0), None),
        ("[1, 2, 3, 4] and [1, 2, 3, 4]", (1.0, 2.0, 3.0, 4.0), None),  # the same box twice is one box
        ("[1, 2, 3, 4] or [5, 6, 7, 8]", None, "multiple_boxes"),
        ("the left one", None, "unparseable_box"),
        ("<ref>man</ref><box>[[120, 40, 560, 990]]</box>", None, "normalised_box"),  # InternVL 0-1000
        ("<|box_start|>(12,40),(56,99)<|box_end|>", None, "normalised_box"),  # Qwen2-VL 0-1000
        ("[1, 2, 3]", None, "unparseable_box"),
        ([1, "2", 3, 4], None, "unparseable_box"),
    ],
)
def test_box_is_found_in_any_usual_wrapping(answer, box, problem):
    assert parse_box(answer) == (box, problem)


def test_split_comes_from_the_file_name():
    assert split_from_name("refcoco_testA.jsonl") == "testA"
    assert split_from_name("refcoco+_val.jsonl") == "val"
    assert split_from_name("val-00000-of-00002.parquet") == "val"
    assert split_from_name("testB-00000-of-00001.parquet") == "testB"
    assert split_from_name("refs.jsonl") is None


@pytest.mark.parametrize(
    "name", ["../../etc/evil.jpg", "/abs/x.jpg", "..", "a\\..\\b.jpg", "we ird?.jpg", ""]
)
def test_sanitised_image_names_stay_in_their_folder(name):
    clean = safe_image_name(name)
    assert clean and "/" not in clean and "\\" not in clean and not clean.startswith(".")
    assert safe_image_name("COCO_train2014_000000000009.jpg") == "COCO_train2014_000000000009.jpg"
    assert safe_image_name("x/a.jpg") != safe_image_name("y/a.jpg")  # different sources never share


# ----------------------------------------------------------------------------------------------
# vlmr1-jsonl end to end


def line(i, image, expr, answer) -> str:
    return json.dumps(
        {
            "id": i,
            "image": image,
            "conversations": [
                {"from": "human", "value": VLMR1_PROMPT.format(expr)},
                {"from": "gpt", "value": answer},
            ],
        },
        ensure_ascii=False,
    )


@pytest.fixture
def vlmr1(tmp_path):
    write_images(tmp_path / "coco" / "train2014", ["a.jpg", "b.jpg", "c.jpg"])
    train = tmp_path / "ann" / "refcoco_train.jsonl"
    val = tmp_path / "ann" / "refcoco_val.jsonl"
    train.parent.mkdir()
    train.write_text(
        "\n".join(
            [
                line(0, "train2014/a.jpg", "man on the left", "[10, 10, 50, 40]"),
                line(1, "./train2014/a.jpg", "person in red", "<answer>[10.001, 10, 50, 40]</answer>"),
                line(2, "train2014/a.jpg", "the café car", '{"bbox_2d": [100, 20, 160, 80]}'),
                "{not json",
                json.dumps({"id": 4, "image": "train2014/b.jpg"}),
                line(5, "train2014/b.jpg", "tree", "no box here"),
                "",
                line(7, "train2014/b.jpg", "two", "[1, 1, 9, 9], [20, 20, 30, 30]"),
                line(8, "train2014/b.jpg", "sky", "[0, 0, 100, 50]"),
            ]
        )
        + "\n",
        encoding="utf-8",
    )
    val.write_text(
        "\n".join(
            [
                line(0, "train2014/c.jpg", "dog", "[5, 5, 55, 55]"),
                line(1, "train2014/a.jpg", "man on the left again", "[10, 10, 50, 40]"),
                line(2, "train2014/missing.jpg", "ghost", "[5, 5, 55, 55]"),
            ]
        )
        + "\n"
    )
    return tmp_path, train, val


def test_vlmr1_joins_files_dedupes_boxes_and_rejects_bad_lines(vlmr1):
    tmp_path, train, val = vlmr1
    res = convert("vlmr1-jsonl", ann=Path(f"{train}:{val}"), images=tmp_path / "coco")
    balanced(res)
    samples = {s["prompt_text"]: s for s in res.samples.to_pylist()}
    assert set(samples) == {
        "man on the left",
        "person in red",
        "the café car",
        "sky",
        "dog",
        "man on the left again",
    }
    # same image (./ normalised) and same box to 0.01 px: one object shared by three expressions
    shared = {
        tuple(samples[t]["object_ids"]) for t in ("man on the left", "person in red", "man on the left again")
    }
    assert len(shared) == 1
    assert samples["man on the left"]["boxes"] == [[10.0, 10.0, 50.0, 40.0]]
    assert samples["the café car"]["boxes"] == [[100.0, 20.0, 160.0, 80.0]]
    assert samples["the café car"]["category"] == "object"
    # splits from the file names; an image used by both files is "mixed"
    assert {t: s["split"] for t, s in samples.items()}["dog"] == "val"
    assert samples["man on the left"]["split"] == "train"
    splits = {im["file_name"]: im["split"] for im in res.images.to_pylist()}
    assert splits == {"train2014/a.jpg": "mixed", "train2014/b.jpg": "train", "train2014/c.jpg": "val"}
    # sizes were read from the image headers
    assert {(im["width"], im["height"]) for im in res.images.to_pylist()} == {(320, 180)}
    assert reasons(res) == {
        ("refcoco_train.jsonl", "line 4"): "invalid_json",
        ("refcoco_train.jsonl", "line 5"): "malformed_record",
        ("refcoco_train.jsonl", "line 6"): "unparseable_box",
        ("refcoco_train.jsonl", "line 8"): "multiple_boxes",
        ("refcoco_val.jsonl", "refcoco_val.jsonl:2"): "object_rejected",  # its image file is missing
    }
    bad = next(r for r in res.rejects.to_pylist() if r["record_key"] == "line 4")
    assert "{not json" in bad["detail"]
    assert res.by_reason["image"] == {"missing_image": 1}
    assert res.counts["expression"] == {"in": 11, "out": 6, "rejected": 5}


def test_vlmr1_split_option_and_default_image_root(vlmr1):
    tmp_path, train, _ = vlmr1
    write_images(train.parent / "train2014", ["a.jpg", "b.jpg"])  # default root: the jsonl's folder
    res = convert("vlmr1-jsonl", ann=train, split="custom")
    balanced(res)
    assert set(res.samples.column("split").to_pylist()) == {"custom"}
    assert set(res.images.column("split").to_pylist()) == {"custom"}
    assert set(res.images.column("image_root").to_pylist()) == {str(train.parent)}
    assert res.samples.num_rows == 4


def test_vlmr1_root_with_split_reads_only_that_split(vlmr1):
    tmp_path, _, _ = vlmr1
    res = convert("vlmr1-jsonl", tmp_path / "ann", images=tmp_path / "coco", split="val")
    assert set(res.rejects.column("source").to_pylist()) <= {"refcoco_val.jsonl"}
    assert set(res.samples.column("prompt_text").to_pylist()) == {"dog", "man on the left again"}
    with pytest.raises(ConvertError, match="no file for split 'testA'"):
        convert("vlmr1-jsonl", tmp_path / "ann", split="testA")


def test_vlmr1_missing_file_is_one_line_error(tmp_path):
    with pytest.raises(ConvertError, match="nope.jsonl: file not found"):
        convert("vlmr1-jsonl", ann=tmp_path / "nope.jsonl")


# ----------------------------------------------------------------------------------------------
# lmms-parquet end to end


def jpeg(size=(64, 48), color=(200, 30, 30)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", size, color).save(buf, format="JPEG")
    return buf.getvalue()


LMMS_SCHEMA = pa.schema(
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


def lmms_row(qid, name, data, answer, bbox, iscrowd=0):
    return {
        "question_id": qid,
        "image": None if data is None else {"bytes": data, "path": None},
        "question": "Please carefully observe the area circled in the image and come up with a caption.",
        "answer": answer,
        "segmentation": [0.0, 0.0, 1.0, 1.0],
        "bbox": bbox,
        "iscrowd": iscrowd,
        "file_name": name,
    }


def write_parquet(path: Path, rows: list[dict], row_group_size: int = 2) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows, schema=LMMS_SCHEMA), path, row_group_size=row_group_size)
    return path


@pytest.fixture
def lmms(tmp_path):
    a, b = jpeg(), jpeg((80, 60), (0, 0, 255))
    rows = [
        lmms_row("1", "COCO_val_a.jpg", a, ["man on the left", "guy left", "  "], [10, 10, 20, 20]),
        lmms_row("2", "COCO_val_a.jpg", a, ["the café sign"], [30, 5, 20, 20]),
        lmms_row("3", "../../escape.jpg", b, ["blue thing"], [1, 1, 30, 30]),
        lmms_row("4", "COCO_val_a.jpg", a, ["bad box"], [1, 2]),
        lmms_row("5", "COCO_val_c.jpg", None, ["no image"], [1, 1, 5, 5]),
        lmms_row("6", "COCO_val_a.jpg", a, [], [1, 1, 5, 5]),
        lmms_row("7", "COCO_val_a.jpg", a, ["same box again"], [10, 10, 20, 20]),
    ]
    return write_parquet(tmp_path / "data" / "val-00000-of-00001.parquet", rows), tmp_path


def test_lmms_explodes_answers_and_extracts_images(lmms):
    path, tmp_path = lmms
    ws = tmp_path / "ws_images"
    res = convert("lmms-parquet", ann=path, extra={"workspace_images": ws})
    balanced(res)
    samples = res.samples.to_pylist()
    texts = {s["prompt_text"]: s for s in samples}
    assert set(texts) == {"man on the left", "guy left", "the café sign", "blue thing", "same box again"}
    assert texts["man on the left"]["boxes"] == [[10.0, 10.0, 30.0, 30.0]]  # xywh -> xyxy
    assert texts["man on the left"]["object_ids"] == texts["same box again"]["object_ids"]
    assert {s["split"] for s in samples} == {"val"}  # from "val-00000-of-00001.parquet"
    # one file per image, inside the workspace folder, sizes read from the written headers
    written = sorted(p.name for p in ws.iterdir())
    assert len(written) == 2 and "COCO_val_a.jpg" in written
    assert not list(tmp_path.glob("escape*")) and not list(tmp_path.parent.glob("escape*"))
    images = {im["source_id"]: im for im in res.images.to_pylist()}
    assert (images["COCO_val_a.jpg"]["width"], images["COCO_val_a.jpg"]["height"]) == (64, 48)
    assert (images["../../escape.jpg"]["width"], images["../../escape.jpg"]["height"]) == (80, 60)
    assert images["../../escape.jpg"]["file_name"] in written
    assert {im["image_root"] for im in images.values()} == {str(ws)}
    assert reasons(res) == {
        ("val-00000-of-00001.parquet", "1#2"): "empty_expression",
        ("val-00000-of-00001.parquet", "4"): "unparseable_box",
        ("val-00000-of-00001.parquet", "5"): "missing_image_bytes",
        ("val-00000-of-00001.parquet", "6"): "no_expression",
    }
    assert res.counts["expression"] == {"in": 9, "out": 5, "rejected": 4}
    assert res.counts["object"] == {"in": 3, "out": 3, "rejected": 0}


def test_lmms_rerun_keeps_files_and_split_option_wins(lmms):
    path, tmp_path = lmms
    ws = tmp_path / "ws_images"
    first = convert("lmms-parquet", ann=path, extra={"workspace_images": ws})
    before = {p.name: p.stat().st_mtime_ns for p in ws.iterdir()}
    again = convert("lmms-parquet", ann=path, split="testA", extra={"workspace_images": ws})
    assert {p.name: p.stat().st_mtime_ns for p in ws.iterdir()} == before  # identical files not rewritten
    assert set(again.samples.column("split").to_pylist()) == {"testA"}
    assert again.samples.num_rows == first.samples.num_rows


def test_lmms_root_of_shards_and_images_fallback(tmp_path):
    a = jpeg()
    write_parquet(
        tmp_path / "d" / "data" / "testA-00000-of-00001.parquet",
        [lmms_row("1", "x.jpg", a, ["a"], [1, 1, 9, 9])],
    )
    write_parquet(
        tmp_path / "d" / "data" / "testB-00000-of-00001.parquet",
        [lmms_row("2", "y.jpg", a, ["b"], [1, 1, 9, 9])],
    )
    res = convert("lmms-parquet", tmp_path / "d", images=tmp_path / "out")
    assert {s["prompt_text"]: s["split"] for s in res.samples.to_pylist()} == {"a": "testA", "b": "testB"}
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["x.jpg", "y.jpg"]
    only_b = convert("lmms-parquet", tmp_path / "d", images=tmp_path / "out", split="testB")
    assert only_b.samples.column("prompt_text").to_pylist() == ["b"]


def test_lmms_needs_somewhere_to_put_images(lmms):
    path, _ = lmms
    with pytest.raises(ConvertError, match="give --images"):
        convert("lmms-parquet", ann=path)


def test_lmms_bad_files_are_one_line_errors(tmp_path):
    junk = tmp_path / "val.parquet"
    junk.write_bytes(b"definitely not parquet")
    with pytest.raises(ConvertError, match="val.parquet: not a readable parquet file"):
        convert("lmms-parquet", ann=junk, images=tmp_path / "o")
    other = tmp_path / "other.parquet"
    pq.write_table(pa.table({"x": [1]}), other)
    with pytest.raises(ConvertError, match="no column"):
        convert("lmms-parquet", ann=other, images=tmp_path / "o")


def test_vlmr1_image_lists_and_ids(tmp_path):
    write_images(tmp_path, ["a.jpg", "b.jpg"])
    rec = json.loads(line(0, ["a.jpg"], "one image in a list", "[1, 1, 9, 9]"))
    two = json.loads(line(1, ["a.jpg", "b.jpg"], "two images", "[1, 1, 9, 9]"))
    no_id = json.loads(line(2, "b.jpg", "no id", "[1, 1, 9, 9]"))
    del no_id["id"]
    f = tmp_path / "mine.jsonl"
    f.write_text("\n".join(json.dumps(r) for r in (rec, two, no_id)))
    res = convert("vlmr1-jsonl", ann=f)
    balanced(res)
    assert reasons(res) == {("mine.jsonl", "line 2"): "multi_image"}
    assert set(res.samples.column("prompt_text").to_pylist()) == {"one image in a list", "no id"}
    assert set(res.samples.column("split").to_pylist()) == {"all"}  # no split in the name


def rec_record(image, caption, solution, **kw) -> dict:
    """One record of VLM-R1's released ``rec_jsons_processed/*.json`` (their field names)."""
    problem = f"Please provide the bounding box coordinate of the region this sentence describes: {caption}."
    return {"image": image, "problem": problem, "normal_caption": caption, "solution": solution, **kw}


def test_vlmr1_released_rec_json_problem_solution_normal_caption(tmp_path):
    write_images(tmp_path / "coco" / "train2014", ["a.jpg", "b.jpg"], size=(640, 480))
    records = [
        rec_record("train2014/a.jpg", "man in red", [10, 20, 110, 220], width=640, height=480),
        # the expression cut out of the problem when normal_caption is absent; the box as an answer
        {**rec_record("train2014/b.jpg", "x", "<answer>[5, 5, 50, 60]</answer>"), "normal_caption": None},
        rec_record("train2014/a.jpg", "two boxes", "[1, 1, 9, 9] [20, 20, 30, 30]"),
        {"image": "train2014/a.jpg", "normal_caption": "no box"},
        rec_record(["train2014/a.jpg", "train2014/b.jpg"], "two images", [1, 1, 9, 9]),
    ]
    ann = tmp_path / "refcoco_val.json"
    ann.write_text(json.dumps(records))
    res = convert("vlmr1-jsonl", ann=ann, images=tmp_path / "coco")
    balanced(res)
    samples = {s["prompt_text"]: s for s in res.samples.to_pylist()}
    assert set(samples) == {"man in red", "x"}
    assert samples["man in red"]["boxes"] == [[10.0, 20.0, 110.0, 220.0]]
    assert samples["x"]["boxes"] == [[5.0, 5.0, 50.0, 60.0]]
    assert set(res.samples.column("split").to_pylist()) == {"val"}  # from the file name
    assert reasons(res) == {
        ("refcoco_val.json", "[2]"): "multiple_boxes",
        ("refcoco_val.json", "[3]"): "malformed_record",
        ("refcoco_val.json", "[4]"): "multi_image",
    }
    # a json file that is not an array of records is one line
    (tmp_path / "bad.json").write_text('{"problem": 1}')
    with pytest.raises(ConvertError, match="bad.json: expected a json array"):
        convert("vlmr1-jsonl", ann=tmp_path / "bad.json")


def test_vlmr1_sizes_from_records_or_image_size(tmp_path):
    """No image files: sizes come from the records' width/height, else --image-size."""
    recs = [
        rec_record("a.jpg", "car", [1, 1, 90, 50], width=100, height=60),
        rec_record("b.jpg", "cat", [1, 1, 9, 9]),
    ]
    jsonl = tmp_path / "rec.jsonl"
    jsonl.write_text("\n".join(json.dumps(r) for r in recs))
    no_check = ConvertOptions(check_images=False)
    res = convert("vlmr1-jsonl", ann=jsonl, options=no_check)
    assert {i["file_name"]: (i["width"], i["height"]) for i in res.images.to_pylist()} == {"a.jpg": (100, 60)}
    assert res.by_reason["image"] == {"missing_size": 1}
    res = convert("vlmr1-jsonl", ann=jsonl, options=no_check, extra={"image_size": (320, 240)})
    sizes = {i["file_name"]: (i["width"], i["height"]) for i in res.images.to_pylist()}
    assert sizes == {"a.jpg": (100, 60), "b.jpg": (320, 240)}  # the record's own size wins
    balanced(res)
