"""The shared validation core, exercised through the CODA reader (the simplest real format)."""

from __future__ import annotations

import json
import math
import os

import pyarrow as pa
import pytest
from conftest import coda_ann, coda_image

import data_schemas as ds
from curate.convert import ConvertError, ConvertOptions, convert


def reasons(res, kind):
    rj = res.rejects.to_pylist()
    return {r["record_key"]: r["reason"] for r in rj if r["kind"] == kind}


def balanced(res):
    for kind, c in res.counts.items():
        assert c["in"] == c["out"] + c["rejected"], kind
    assert sum(c["rejected"] for c in res.counts.values()) == res.rejects.num_rows


def test_xywh_becomes_xyxy_pixels_and_attributes_are_kept(coda_root):
    root = coda_root(
        [coda_image(0, period="night", weather="rainy")],
        [coda_ann(1, 0, [10, 20, 30, 40], category_id=29, corner_case=True, iscrowd=False)],
    )
    res = convert("coda", root)
    (obj,) = res.objects.to_pylist()
    assert obj["bbox"] == [10.0, 20.0, 40.0, 60.0]
    assert obj["area"] == 1200.0
    assert obj["category"] == "suitcase"  # the source's misspelling "suitcace", normalised
    assert obj["corner_case"] is True and obj["iscrowd"] is False
    (img,) = res.images.to_pylist()
    assert (img["timeofday"], img["weather"], img["split"]) == ("night", "rainy", "val")
    assert img["image_id"] == "coda/val/0"
    balanced(res)


def test_every_reject_rule_has_its_reason_and_nothing_is_lost(coda_root):
    images = [coda_image(i) for i in range(3)] + [
        {"id": 9, "file_name": "../../etc/passwd", "width": 3, "height": 3},
        {"id": 10, "file_name": "missing.jpg", "width": 3, "height": 3},
        coda_image(2),  # duplicate id
        {"id": 11, "file_name": "/abs/path.jpg", "width": 3, "height": 3},
    ]
    anns = [
        coda_ann(1, 0, [10, 10, 30, 60]),
        coda_ann(2, 0, [100, 100, 50, 200]),  # 40% inside: out_of_image
        coda_ann(3, 0, [300, 100, 50, 50]),  # 40% inside
        coda_ann(4, 0, [280, 10, 50, 20]),  # 80% inside: clipped, kept
        coda_ann(5, 0, [10, 10, 0, 5]),  # zero width
        coda_ann(6, 0, [10, 10, -5, 5]),  # reversed
        coda_ann(7, 77, [10, 10, 5, 5]),  # dangling image
        coda_ann(8, 1, [10, 10, 5, 5], category_id=99),
        coda_ann(9, 1, [10, 10, 5, 5]),
        coda_ann(16, 1, [10, 10, 5, 5]),  # duplicate box
        coda_ann(10, 2, [50, 50, 5, 5]),
        coda_ann(12, 9, [0, 0, 1, 1]),  # its image was rejected
        coda_ann(13, 1, [10, "x", 5, 5]),
        coda_ann(14, 1, [10, 10, 0.5, 5]),  # tiny
        coda_ann(15, 1, [float("nan"), 10, 5, 5]),
        coda_ann(10, 2, [60, 60, 5, 5]),  # duplicate id
    ]
    res = convert("coda", coda_root(images, anns))
    assert reasons(res, "image") == {
        "9": "path_escape",
        "10": "missing_image",
        "2": "duplicate_id",
        "11": "path_escape",
    }
    assert reasons(res, "object") == {
        "2": "out_of_image",
        "3": "out_of_image",
        "5": "degenerate_box",
        "6": "degenerate_box",
        "7": "dangling_image",
        "8": "unknown_category",
        "16": "duplicate_box",
        "10": "duplicate_id",
        "12": "image_rejected",
        "13": "bad_box",
        "14": "tiny_box",
        "15": "bad_box",
    }
    by = res.by_reason["object"]
    assert by["duplicate_box"] == 1 and by["duplicate_id"] == 1
    kept = {o["source_id"]: o for o in res.objects.to_pylist()}
    assert set(kept) == {"1", "4", "9", "10"}
    assert kept["4"]["bbox"] == [280.0, 10.0, 320.0, 30.0] and kept["4"]["clipped"] is True
    assert kept["1"]["clipped"] is False
    balanced(res)
    # the raw record travels with the reject
    detail = next(r["detail"] for r in res.rejects.to_pylist() if r["record_key"] == "8")
    assert '"image_source_id":"1"' in detail


def test_clip_threshold_is_a_flag(coda_root):
    root = coda_root([coda_image(0)], [coda_ann(1, 0, [300, 100, 50, 50])])  # 40% inside
    assert convert("coda", root).objects.num_rows == 0
    res = convert("coda", root, options=ConvertOptions(min_overlap=0.3))
    assert res.objects.to_pylist()[0]["bbox"] == [300.0, 100.0, 320.0, 150.0]


def test_symlink_out_of_the_root_is_rejected(coda_root, tmp_path):
    outside = tmp_path / "secret.jpg"
    outside.write_bytes(b"x")
    root = coda_root([coda_image(0), {"id": 1, "file_name": "link.jpg", "width": 320, "height": 180}], [])
    (root / "images" / "link.jpg").unlink()
    os.symlink(outside, root / "images" / "link.jpg")
    assert reasons(convert("coda", root), "image") == {"1": "path_escape"}


def test_size_is_read_from_the_image_when_the_labels_lack_it(coda_root):
    root = coda_root([{"id": 0, "file_name": "0000.jpg"}, {"id": 1, "file_name": "bad.jpg"}], [])
    (root / "images" / "bad.jpg").write_bytes(b"not an image")
    res = convert("coda", root)
    assert [(r["width"], r["height"]) for r in res.images.to_pylist()] == [(320, 180)]
    assert reasons(res, "image") == {"1": "unreadable_image"}


def test_missing_sizes_without_image_check(coda_root):
    root = coda_root([{"id": 0, "file_name": "none.jpg"}, coda_image(1, file_name="gone.jpg")], [])
    for name in ("none.jpg", "gone.jpg"):
        (root / "images" / name).unlink()
    res = convert("coda", root, options=ConvertOptions(check_images=False))
    assert reasons(res, "image") == {"0": "missing_size"}  # gone.jpg has a size: not checked
    assert res.images.num_rows == 1


def test_samples_ground_and_templated_rec(coda_root):
    anns = [
        coda_ann(1, 0, [10, 10, 30, 60], category_id=1),
        coda_ann(2, 0, [200, 10, 30, 60], category_id=1),
        coda_ann(3, 0, [100, 50, 60, 40], category_id=3),
        coda_ann(4, 0, [150, 60, 20, 20], category_id=3, iscrowd=1),
    ]
    res = convert("coda", coda_root([coda_image(0, period="night")], anns))
    samples = res.samples.to_pylist()
    ground = {s["prompt_text"]: s for s in samples if s["task"] == "ground"}
    assert set(ground) == {"pedestrian", "car"}
    assert ground["pedestrian"]["n_targets"] == 2
    assert ground["car"]["n_targets"] == 1  # crowd boxes are never targets
    assert math.isclose(ground["car"]["rel_size"], 60 * 40 / (320 * 180))
    rec = sorted(s["prompt_text"] for s in samples if s["task"] == "rec")
    # the crowd car is never a target, but a reader sees two cars: not "the car", the largest one
    assert rec == ["the largest car", "the pedestrian on the far left", "the pedestrian on the far right"]
    (largest,) = (s for s in samples if s["prompt_text"] == "the largest car")
    assert largest["boxes"] == [[100.0, 50.0, 160.0, 90.0]] and largest["expr_attr"] == 1
    far_left = next(s for s in samples if s["prompt_text"].endswith("far left"))
    assert far_left["boxes"] == [[10.0, 10.0, 40.0, 70.0]]
    assert far_left["expr_spatial"] == 2 and far_left["expr_tokens"] == 6
    assert {s["condition"] for s in samples} == {"night"}
    # stable ids: a second conversion yields the same ids
    again = convert("coda", coda_root([coda_image(0, period="night")], anns, name="val"))
    assert sorted(s["sample_id"] for s in again.samples.to_pylist()) == sorted(
        s["sample_id"] for s in samples
    )


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "empty file"),
        (b'{"images": [', "not valid json"),
        (b"[1, 2]", "expected a COCO json object"),
        (b'{"images": [], "annotations": {}}', "no 'annotations' list"),
        (b"\xff\xfe\x00garbage", "not valid json"),
    ],
)
def test_wrongly_shaped_files_fail_with_one_line(tmp_path, content, message):
    root = tmp_path / "val"
    root.mkdir()
    (root / "annotations.json").write_bytes(content)
    with pytest.raises(ConvertError, match=message) as e:
        convert("coda", root)
    assert "\n" not in str(e.value) and "annotations.json" in str(e.value)


def test_directory_instead_of_file(tmp_path):
    (tmp_path / "val" / "annotations.json").mkdir(parents=True)
    with pytest.raises(ConvertError, match="is a directory"):
        convert("coda", tmp_path / "val")


def test_unknown_dataset_and_missing_root(tmp_path):
    with pytest.raises(ConvertError, match="unknown dataset"):
        convert("kitti", tmp_path)
    with pytest.raises(ConvertError, match="not a directory"):
        convert("coda", tmp_path / "nope")


def test_outputs_match_their_schemas(coda_root):
    res = convert("coda", coda_root([coda_image(0)], [coda_ann(1, 0, [10, 10, 30, 60])]))
    for table, schema in ((res.images, ds.IMAGES), (res.objects, ds.OBJECTS), (res.samples, ds.SAMPLES)):
        assert table.schema.equals(schema, check_metadata=True)
    assert res.rejects.schema.equals(ds.REJECTS)


def test_conform_refuses_nulls_in_required_columns():
    t = pa.table(
        {
            "dataset": ["x", None],
            "split": [None, None],
            "source": ["a", "b"],
            "record_key": ["1", "2"],
            "kind": ["file", "file"],
            "reason": ["r", "r"],
            "detail": ["", ""],
        }
    )
    with pytest.raises(ValueError, match="dataset has 1 nulls"):
        ds.conform(t, ds.REJECTS)
    with pytest.raises(ValueError, match="missing columns"):
        ds.conform(t.drop(["detail"]), ds.REJECTS)


# ----------------------------------------------------------------------------------------------
# --ann alone, splits, optional COCO keys, what a reject keeps


def test_ann_alone_finds_images_beside_it_and_takes_the_split_from_names(coda_root, tmp_path):
    root = coda_root(
        [coda_image(0)], [coda_ann(1, 0, [10, 10, 30, 60])]
    )  # CODA/val/{annotations.json,images}
    res = convert("coda", ann=root / "annotations.json")
    assert res.images.column("image_root").to_pylist() == [str((root / "images").resolve())]
    assert res.images.column("split").to_pylist() == ["val"]  # the folder is a split word
    elsewhere = tmp_path / "downloads" / "instances_val2017.json"
    elsewhere.parent.mkdir()
    elsewhere.write_text((root / "annotations.json").read_text())
    no_check = ConvertOptions(check_images=False)
    res = convert("coda", ann=elsewhere, options=no_check)
    assert res.images.column("split").to_pylist() == ["val"]  # from the file name, not "downloads"
    plain = elsewhere.with_name("coco.json")
    plain.write_text(elsewhere.read_text())
    res = convert("coda", ann=plain, options=no_check)
    assert res.images.column("split").to_pylist() == ["all"]
    assert res.images.column("image_root").to_pylist() == [str(plain.parent.resolve())]
    assert convert("coda", ann=plain, split="test", options=no_check).images.column("split").to_pylist() == [
        "test"
    ]
    # images checked and absent: every image is missing_image (the command then says so in one line)
    assert convert("coda", ann=plain).by_reason["image"] == {"missing_image": 1}


def test_occluded_truncated_and_mmdet_ignore_are_kept(coda_root):
    anns = [
        coda_ann(1, 0, [10, 10, 30, 60], occluded=True, truncated=False),
        coda_ann(2, 0, [100, 10, 30, 60], ignore=1),
        coda_ann(3, 0, [200, 10, 30, 60], category_id=7),
    ]
    res = convert("coda", coda_root([coda_image(0)], anns))
    objs = {o["source_id"]: o for o in res.objects.to_pylist()}
    assert (objs["1"]["occluded"], objs["1"]["truncated"], objs["1"]["ignored"]) == (True, False, False)
    assert (objs["2"]["occluded"], objs["2"]["ignored"]) == (None, True)
    (ground,) = (s for s in res.samples.to_pylist() if s["task"] == "ground")
    assert ground["boxes"] == [[10.0, 10.0, 40.0, 70.0]]  # the ignored box is no target
    (rej,) = res.rejects.to_pylist()
    assert rej["reason"] == "unknown_category"
    detail = json.loads(rej["detail"])
    assert detail["category"] is None and detail["source_category"] == "7"  # the id stays


def test_image_size_fills_sizes_the_labels_lack(coda_root):
    root = coda_root([{"id": 0, "file_name": "missing0.jpg"}], [coda_ann(1, 0, [10, 10, 30, 60])])
    no_check = ConvertOptions(check_images=False)
    assert convert("coda", root, options=no_check).by_reason["image"] == {"missing_size": 1}
    res = convert("coda", root, options=no_check, extra={"image_size": (640, 360)})
    assert [(i["width"], i["height"]) for i in res.images.to_pylist()] == [(640, 360)]
    assert json.loads(res.options.as_json())["image_size"] == [640.0, 360.0]
    with pytest.raises(ConvertError, match="--image-size must be two positive numbers"):
        convert("coda", root, options=no_check, extra={"image_size": (640, float("nan"))})
