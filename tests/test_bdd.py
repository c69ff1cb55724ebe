"""BDD100K reader: both label releases, every trap in formats.md, the generic fallback, accounting."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import write_images
from typer.testing import CliRunner

from curate.cli import app
from curate.convert import ConvertError, ConvertOptions, convert

NO_CHECK = ConvertOptions(check_images=False)
SIZE = {"image_size": (1280, 720)}
ATTRS = {"weather": "clear", "scene": "city street", "timeofday": "daytime"}


def box(x1, y1, x2, y2) -> dict:
    return {"x1": x1, "y1": y1, "x2": x2, "y2": y2}


def label(category, b=None, id="0", **attributes) -> dict:
    lab = {"id": id, "category": category, "attributes": attributes}
    if b is not None:
        lab["box2d"] = box(*b)
    return lab


def frame(name, labels=None, attributes=ATTRS, **kw) -> dict:
    fr = {"name": name, "attributes": attributes, "timestamp": 10000, **kw}
    if labels is not None:
        fr["labels"] = labels
    return fr


def write(path: Path, frames) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(frames))
    return path


def bdd(ann: Path, **kw):
    kw.setdefault("options", NO_CHECK)
    kw.setdefault("extra", SIZE)
    return convert("bdd100k", ann=ann, **kw)


def reasons(res, kind="object") -> dict[str, str]:
    return {r["record_key"]: r["reason"] for r in res.rejects.to_pylist() if r["kind"] == kind}


def by_key(res) -> dict[str, dict]:
    return {o["source_id"]: o for o in res.objects.to_pylist()}


def balanced(res) -> None:
    for kind, c in res.counts.items():
        assert c["in"] == c["out"] + c["rejected"], kind
    assert sum(c["rejected"] for c in res.counts.values()) == res.rejects.num_rows


# ----------------------------------------------------------------------------------------------
# the two releases


def test_det20_frame_becomes_image_and_boxes_with_exclusive_edges(tmp_path):
    ann = write(
        tmp_path / "det_val.json",
        [
            frame(
                "a.jpg",
                [
                    label(
                        "car",
                        (10.5, 20, 30.5, 60),
                        id="0",
                        occluded=True,
                        truncated=False,
                        trafficLightColor="NA",
                    ),
                    label(
                        "traffic light", (100, 100, 110, 130), id="1", occluded=False, trafficLightColor="G"
                    ),
                ],
                attributes={"weather": "rainy", "scene": "highway", "timeofday": "night"},
            )
        ],
    )
    res = bdd(ann)
    (img,) = res.images.to_pylist()
    assert (img["image_id"], img["split"], img["file_name"]) == ("bdd100k/val/a.jpg", "val", "a.jpg")
    assert (img["width"], img["height"]) == (1280, 720)
    assert (img["weather"], img["scene"], img["timeofday"]) == ("rainy", "highway", "night")
    objs = by_key(res)
    assert set(objs) == {"a.jpg:0", "a.jpg:1"}  # our own ids: frame name + label index
    car = objs["a.jpg:0"]
    assert car["bbox"] == [10.5, 20.0, 30.5, 60.0]
    assert car["area"] == 20 * 40  # exclusive right/bottom edge: no +1 (Scalabel's COCO export adds 1)
    assert (car["category"], car["occluded"], car["truncated"]) == ("car", True, False)
    assert car["object_id"] == "bdd100k/val/a.jpg#a.jpg:0"
    assert objs["a.jpg:1"]["truncated"] is None  # the source does not say
    assert {s["condition"] for s in res.samples.to_pylist()} == {"night"}
    balanced(res)


def test_2018_file_legacy_names_and_lane_labels_are_counted(tmp_path):
    legacy = ["bike", "motor", "person", "van", "caravan", "rider", "bus", "train", "truck", "traffic sign"]
    labels = [label(c, (10 * i, 10, 10 * i + 8, 30), id=i) for i, c in enumerate(legacy)]  # int ids
    labels += [
        {
            "id": 90,
            "category": "drivable area",
            "attributes": {"areaType": "direct"},
            "poly2d": [{"vertices": []}],
        },
        {
            "id": 91,
            "category": "lane",
            "attributes": {"laneStyle": "solid"},
            "poly2d": [{"vertices": [[0, 0]]}],
        },
    ]
    ann = write(tmp_path / "labels" / "bdd100k_labels_images_train.json", [frame("b.jpg", labels)])
    res = bdd(ann)
    cats = [o["category"] for o in sorted(res.objects.to_pylist(), key=lambda o: int(o["source_id"][6:]))]
    assert cats == [
        "bicycle",
        "motorcycle",
        "pedestrian",
        "car",
        "car",
        "rider",
        "bus",
        "train",
        "truck",
        "traffic sign",
    ]
    assert reasons(res) == {"b.jpg:10": "no_box2d", "b.jpg:11": "no_box2d"}
    details = {r["record_key"]: r["detail"] for r in res.rejects.to_pylist()}
    assert "drivable area" in details["b.jpg:10"] and "lane" in details["b.jpg:11"]
    assert res.counts["object"] == {"in": 12, "out": 10, "rejected": 2}
    assert res.images.column("split").to_pylist() == ["train"]
    balanced(res)


def test_scalabel_frames_wrapper_is_accepted(tmp_path):
    ann = tmp_path / "det_val.json"
    ann.write_text(json.dumps({"frames": [frame("a.jpg", [label("car", (1, 1, 9, 9))])], "config": {}}))
    assert bdd(ann).objects.num_rows == 1


# ----------------------------------------------------------------------------------------------
# categories and attributes


def test_ignored_classes_crowd_and_ignored_attributes(tmp_path):
    labels = [
        label("other person", (10, 10, 40, 90), id="0"),
        label("other vehicle", (100, 10, 200, 90), id="1"),
        label("trailer", (300, 10, 500, 90), id="2"),
        label("car", (600, 10, 700, 90), id="3", crowd=True),
        label("car", (800, 10, 900, 90), id="4", ignored=True),
        label("car", (1000, 10, 1100, 90), id="5"),
    ]
    res = bdd(write(tmp_path / "det_val.json", [frame("a.jpg", labels)]))
    o = by_key(res)
    assert [(o[f"a.jpg:{i}"]["category"], o[f"a.jpg:{i}"]["ignored"]) for i in range(3)] == [
        ("pedestrian", True),
        ("car", True),
        ("truck", True),
    ]
    assert o["a.jpg:3"]["iscrowd"] is True and o["a.jpg:3"]["ignored"] is False
    assert o["a.jpg:4"]["ignored"] is True and o["a.jpg:4"]["iscrowd"] is False
    assert o["a.jpg:5"]["iscrowd"] is False and o["a.jpg:5"]["ignored"] is False
    # ignored / crowd boxes are never targets: the only car target left is a.jpg:5
    ground = {s["prompt_text"]: s for s in res.samples.to_pylist() if s["task"] == "ground"}
    assert set(ground) == {"car"}
    assert ground["car"]["object_ids"] == ["bdd100k/val/a.jpg#a.jpg:5"]


def test_unknown_category_is_rejected_by_the_core_and_named_with_its_count(tmp_path):
    labels = [label("traffic cone", (10, 10, 20, 20), id="0"), label("car", (30, 10, 60, 40), id="1")]
    res = bdd(write(tmp_path / "det_val.json", [frame("a.jpg", labels)]))
    assert reasons(res) == {"a.jpg:0": "unknown_category"}
    assert res.unknown_categories == {"traffic cone": 1}  # the core's count, for every reader
    balanced(res)


def test_capitalised_attribute_keys_are_read(tmp_path):
    labels = [
        label("car", (10, 10, 50, 50), id="0", Occluded=True, TRUNCATED=True),
        label("car", (100, 10, 150, 50), id="1", Crowd=True),
        label("car", (200, 10, 250, 50), id="2", occluded="false", truncated=1),  # non-bool values
    ]
    attributes = {"Weather": "Snowy", "SCENE": "tunnel", "timeOfDay": "dawn/dusk"}
    res = bdd(write(tmp_path / "det_val.json", [frame("a.jpg", labels, attributes=attributes)]))
    o = by_key(res)
    assert (o["a.jpg:0"]["occluded"], o["a.jpg:0"]["truncated"]) == (True, True)
    assert o["a.jpg:1"]["iscrowd"] is True
    assert (o["a.jpg:2"]["occluded"], o["a.jpg:2"]["truncated"]) == (False, True)
    (img,) = res.images.to_pylist()
    assert (img["weather"], img["scene"], img["timeofday"]) == ("snowy", "tunnel", "dawn/dusk")


# ----------------------------------------------------------------------------------------------
# frames and boxes


def test_frames_without_labels_and_degenerate_boxes(tmp_path):
    frames = [
        frame("empty.jpg"),  # no labels key at all
        {**frame("null.jpg"), "labels": None},
        frame("none.jpg", []),
        frame("a.jpg", [label("car", (10, 10, 10, 50), id="0"), label("car", (20, 10, 60, 10), id="1")]),
        frame("noattr.jpg", [{"id": "0", "category": "bus", "box2d": box(5, 5, 300, 200)}], attributes=None),
    ]
    res = bdd(write(tmp_path / "det_val.json", frames))
    assert res.counts["image"] == {"in": 5, "out": 5, "rejected": 0}
    assert reasons(res) == {"a.jpg:0": "degenerate_box", "a.jpg:1": "degenerate_box"}  # x1 == x2, y1 == y2
    (bus,) = res.objects.to_pylist()
    assert bus["occluded"] is None and bus["image_id"] == "bdd100k/val/noattr.jpg"
    noattr = next(i for i in res.images.to_pylist() if i["file_name"] == "noattr.jpg")
    assert noattr["weather"] is None
    balanced(res)


def test_repeated_frame_name_rejects_the_copy_and_its_boxes(tmp_path):
    frames = [
        frame("a.jpg", [label("car", (10, 10, 50, 50))]),
        frame("a.jpg", [label("bus", (10, 10, 50, 50)), label("car", (60, 10, 90, 50), id="1")]),
    ]
    res = bdd(write(tmp_path / "det_val.json", frames))
    assert reasons(res, "image") == {"a.jpg": "duplicate_id"}
    assert reasons(res) == {"a.jpg:0": "image_rejected", "a.jpg:1": "image_rejected"}
    assert [o["category"] for o in res.objects.to_pylist()] == ["car"]
    balanced(res)


def test_size_comes_from_the_image_header_when_the_labels_lack_it(tmp_path):
    root = tmp_path / "bdd100k"
    write_images(root / "images" / "100k" / "val", ["a.png"], size=(64, 48))
    ann = write(
        root / "labels" / "det_20" / "det_val.json",
        [frame("a.png", [label("car", (10, 10, 30, 30))]), frame("gone.png", [label("car", (1, 1, 5, 5))])],
    )
    res = convert("bdd100k", root)  # images checked, sizes read from the files
    assert [(i["file_name"], i["width"], i["height"]) for i in res.images.to_pylist()] == [("a.png", 64, 48)]
    assert reasons(res, "image") == {"gone.png": "missing_image"}
    assert reasons(res) == {"gone.png:0": "image_rejected"}
    # a box past the real image border is clipped to the size read from the header
    ann.write_text(json.dumps([frame("a.png", [label("car", (10, 10, 70, 40))])]))
    (obj,) = convert("bdd100k", root).objects.to_pylist()
    assert obj["bbox"] == [10.0, 10.0, 64.0, 40.0] and obj["clipped"] is True
    balanced(res)


def test_image_size_option_and_frame_size_field(tmp_path):
    frames = [
        frame("a.jpg", [label("car", (10, 10, 90, 50))]),
        frame("b.jpg", size={"width": 320, "height": 180}),
    ]
    ann = write(tmp_path / "det_val.json", frames)
    res = bdd(ann, extra={"image_size": (100, 60)})
    sizes = {i["file_name"]: (i["width"], i["height"]) for i in res.images.to_pylist()}
    assert sizes == {"a.jpg": (100, 60), "b.jpg": (320, 180)}  # a frame's own size wins
    # without a size anywhere and no image files, the core says so
    res = bdd(ann, extra={})
    assert reasons(res, "image") == {"a.jpg": "missing_size"}
    with pytest.raises(ConvertError, match="image-size"):
        bdd(ann, extra={"image_size": (0, 720)})


# ----------------------------------------------------------------------------------------------
# files, folders and splits


@pytest.mark.parametrize(
    "name, split",
    [
        ("det_val.json", "val"),
        ("det_train.json", "train"),
        ("bdd100k_labels_images_train.json", "train"),
        ("bdd100k_labels_images_val.json", "val"),
        ("det_test.json", "test"),
        ("labels.json", "all"),
    ],
)
def test_split_is_inferred_from_the_file_name(tmp_path, name, split):
    res = bdd(write(tmp_path / name, [frame("a.jpg")]))
    assert res.images.column("split").to_pylist() == [split]


def test_split_flag_wins_over_the_file_name(tmp_path):
    res = bdd(write(tmp_path / "det_val.json", [frame("a.jpg")]), split="minival")
    assert res.images.column("image_id").to_pylist() == ["bdd100k/minival/a.jpg"]


def test_root_layouts_and_default_image_folder(tmp_path):
    root = tmp_path / "bdd100k"
    write(root / "labels" / "bdd100k_labels_images_val.json", [frame("old.jpg")])
    res = convert("bdd100k", root, split="val", options=NO_CHECK, extra=SIZE)
    assert res.images.column("file_name").to_pylist() == ["old.jpg"]  # the 2018 file when alone
    assert res.images.column("image_root").to_pylist() == [str(root / "images" / "100k" / "val")]
    write(root / "labels" / "det_20" / "det_val.json", [frame("new.jpg")])
    res = convert("bdd100k", root, split="val", options=NO_CHECK, extra=SIZE)
    assert res.images.column("file_name").to_pylist() == ["new.jpg"]  # det_20 preferred
    # with --ann only, images are found beside the labels folder of either layout
    (root / "images" / "100k" / "val").mkdir(parents=True)
    for ann in (
        root / "labels" / "det_20" / "det_val.json",
        root / "labels" / "bdd100k_labels_images_val.json",
    ):
        res = bdd(ann)
        assert res.images.column("image_root").to_pylist() == [str(root / "images" / "100k" / "val")]
    loose = write(tmp_path / "elsewhere" / "det_val.json", [frame("a.jpg")])
    assert bdd(loose).images.column("image_root").to_pylist() == [str(loose.parent)]
    assert bdd(loose, images=tmp_path).images.column("image_root").to_pylist() == [str(tmp_path)]


def test_root_without_split_needs_one_unambiguous_file(tmp_path):
    root = tmp_path / "bdd100k"
    write(root / "labels" / "det_20" / "det_train.json", [frame("t.jpg")])
    res = convert("bdd100k", root, options=NO_CHECK, extra=SIZE)
    assert res.images.column("split").to_pylist() == ["train"]
    write(root / "labels" / "det_20" / "det_val.json", [frame("v.jpg")])
    with pytest.raises(ConvertError, match="choose one with --split") as e:
        convert("bdd100k", root, options=NO_CHECK, extra=SIZE)
    assert "\n" not in str(e.value)
    with pytest.raises(ConvertError, match="no BDD100K labels"):
        convert("bdd100k", root, split="test")


# ----------------------------------------------------------------------------------------------
# malformed records and files


def test_malformed_records_are_rejected_one_by_one(tmp_path):
    good = [frame("a.jpg", [label("car", (10, 10, 50, 50), id="0"), label("bus", (60, 10, 200, 90), id="1")])]
    bad = [
        frame(
            "b.jpg",
            [
                label("car", (10, 10, 50, 50), id="0"),
                {"id": "1", "category": 7, "box2d": box(1, 1, 5, 5)},  # category not a string
                {"id": "2", "category": "car", "box2d": {"x1": "10", "y1": 1, "x2": 5, "y2": 5}},
                {"id": "3", "category": "car", "box2d": {"x1": 1, "y1": 1}},  # coordinates missing
                "not a label",
                label("car", (60, 10, 90, 50), id="5"),
            ],
        ),
        "not a frame",
        {"attributes": {}, "labels": [label("car", (1, 1, 9, 9))]},  # no name
        frame("c.jpg", {"0": "labels not a list"}),
        frame("d.jpg", [label("car", (1, 1, 9, 9))], attributes=["not", "a", "dict"]),
    ]
    clean = bdd(write(tmp_path / "clean" / "det_val.json", good))
    res = bdd(write(tmp_path / "det_val.json", good + bad))
    assert reasons(res) == {
        "b.jpg:1": "malformed_record",
        "b.jpg:2": "bad_box",
        "b.jpg:3": "bad_box",
        "b.jpg:4": "malformed_record",
        "frames[3]:0": "image_rejected",
        "c.jpg:labels": "malformed_record",
        "d.jpg:0": "image_rejected",
    }
    assert reasons(res, "image") == {
        "frames[2]": "malformed_record",
        "frames[3]": "malformed_record",
        "d.jpg": "malformed_record",
    }
    details = {r["record_key"]: r["detail"] for r in res.rejects.to_pylist()}
    assert "box2d.x1" in details["b.jpg:2"] and '"10"' in details["b.jpg:2"]  # why, and the raw record
    # the good records come out exactly as from a clean file, and ids do not shift
    kept = by_key(res)
    assert set(kept) == {"a.jpg:0", "a.jpg:1", "b.jpg:0", "b.jpg:5"}
    assert {k: v for k, v in kept.items() if k.startswith("a.jpg")} == by_key(clean)
    assert res.images.column("file_name").to_pylist() == ["a.jpg", "b.jpg", "c.jpg"]
    assert res.counts["object"]["in"] == 2 + 6 + 1 + 1 + 1
    balanced(res)


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "empty file"),
        (b'[{"name": "a.jpg", "labels": [', "not valid json"),
        (b'[{"name": "\xff\xfe.jpg"}]', "not valid json"),
        (b"\x00\x01garbage", "not valid json"),
        (b'{"name": "a.jpg"}', "expected a list of frames"),
        (b"42", "expected a list of frames"),
    ],
)
def test_wrongly_shaped_files_fail_with_one_line(tmp_path, content, message):
    ann = tmp_path / "det_val.json"
    ann.write_bytes(content)
    with pytest.raises(ConvertError, match=message) as e:
        bdd(ann)
    assert "\n" not in str(e.value) and "det_val.json" in str(e.value)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ConvertError, match="file not found"):
        bdd(tmp_path / "det_val.json")
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(ConvertError, match="is a directory"):
        bdd(tmp_path / "dir.json")


def test_utf8_bom_is_tolerated(tmp_path):
    ann = tmp_path / "det_val.json"
    ann.write_bytes(b"\xef\xbb\xbf" + json.dumps([frame("a.jpg", [label("car", (1, 1, 9, 9))])]).encode())
    assert bdd(ann).objects.num_rows == 1


def test_reconversion_gives_the_same_ids(tmp_path):
    frames = [
        frame(f"{i}.jpg", [label("car", (10, 10, 50, 50)), label("pedestrian", (200, 10, 220, 60), id="1")])
        for i in range(3)
    ]
    ann = write(tmp_path / "det_train.json", frames)
    a, b = bdd(ann), bdd(ann)
    assert a.objects.column("object_id").to_pylist() == b.objects.column("object_id").to_pylist()
    assert sorted(a.samples.column("sample_id").to_pylist()) == sorted(
        b.samples.column("sample_id").to_pylist()
    )
    assert len(set(a.objects.column("object_id").to_pylist())) == 6


def test_root_with_two_releases_of_one_split_names_the_file_and_takes_format(tmp_path):
    root = tmp_path / "bdd100k"
    write(root / "labels" / "bdd100k_labels_images_val.json", [frame("old.jpg")])
    write(root / "labels" / "det_20" / "det_val.json", [frame("new.jpg")])
    for split in (None, "val"):  # both are val: no "choose --split", det_20 read and said so
        res = convert("bdd100k", root, split=split, options=NO_CHECK, extra=SIZE)
        assert res.images.column("file_name").to_pylist() == ["new.jpg"]
        assert any("det_val.json (det_20)" in m for m in res.messages)
        assert any("--format 2018" in m for m in res.messages)
    res = convert("bdd100k", root, options=NO_CHECK, extra={**SIZE, "label_format": "2018"})
    assert res.images.column("file_name").to_pylist() == ["old.jpg"]
    assert res.images.column("split").to_pylist() == ["val"]
    with pytest.raises(ConvertError, match="choose one of det_20, 2018, box_track_20"):
        convert("bdd100k", root, options=NO_CHECK, extra={**SIZE, "label_format": "det20"})
    with pytest.raises(ConvertError, match="no box_track_20 labels"):
        convert("bdd100k", root, options=NO_CHECK, extra={**SIZE, "label_format": "box_track_20"})
    with pytest.raises(ConvertError, match="with --ann that file is read"):
        bdd(root / "labels" / "det_20" / "det_val.json", extra={**SIZE, "label_format": "2018"})


@pytest.mark.parametrize(
    "fields, file_name",
    [
        ({}, "a.jpg"),
        ({"url": "training/image_2/000.png"}, "training/image_2/000.png"),  # Scalabel's image location
        ({"url": "https://host/bucket/val/a.jpg"}, "a.jpg"),  # a web URL: the name is used
        ({"videoName": "v1"}, "v1/a.jpg"),  # tracking: images/track/<split>/<video>/<name>
        ({"video_name": "v1"}, "v1/a.jpg"),  # the older per-video files
        ({"videoName": "a"}, "a.jpg"),  # a 100k image named after its video
        ({"videoName": ""}, "a.jpg"),
    ],
)
def test_image_file_of_a_frame(tmp_path, fields, file_name):
    res = bdd(write(tmp_path / "det_val.json", [frame("a.jpg", [label("car", (1, 1, 9, 9))], **fields)]))
    assert res.images.column("file_name").to_pylist() == [file_name]
    assert res.objects.num_rows == 1


def test_web_url_names_and_flat_images_of_video_frames(tmp_path):
    res = bdd(write(tmp_path / "det_val.json", [frame("https://s3.example.com/bdd/val/x.jpg?v=2")]))
    assert res.images.column("file_name").to_pylist() == ["x.jpg"]
    # images checked: a videoName frame whose image sits directly in the folder is found there
    write_images(tmp_path / "imgs", ["v1-0001.jpg"], size=(64, 48))
    ann = write(
        tmp_path / "det_val.json", [frame("v1-0001.jpg", [label("car", (1, 1, 9, 9))], videoName="v1")]
    )
    res = convert("bdd100k", ann=ann, images=tmp_path / "imgs")
    assert res.images.column("file_name").to_pylist() == ["v1-0001.jpg"]
    assert res.notes == {"frames with a videoName found directly in the image folder": 1}


def test_config_image_size_frame_size_and_image_size_option(tmp_path):
    data = {
        "frames": [frame("a.jpg"), frame("b.jpg", size={"width": 320, "height": 180})],
        "config": {"imageSize": {"width": 1242, "height": 375}, "categories": [{"name": "car"}]},
    }
    ann = tmp_path / "det_val.json"
    ann.write_text(json.dumps(data))
    res = bdd(ann, extra={"image_size": (100, 60)})
    sizes = {i["file_name"]: (i["width"], i["height"]) for i in res.images.to_pylist()}
    assert sizes == {"a.jpg": (1242, 375), "b.jpg": (320, 180)}  # frame size > config > --image-size


def test_unknown_category_keeps_its_name_and_scores_are_counted(tmp_path):
    labels = [label("cyclist", (1, 1, 9, 9)), {**label("car", (20, 1, 29, 9), id="1"), "score": 0.5}]
    res = bdd(write(tmp_path / "det_val.json", [frame("a.jpg", labels)]))
    (rej,) = res.rejects.to_pylist()
    assert rej["reason"] == "unknown_category"
    assert json.loads(rej["detail"])["source_category"] == "cyclist"
    assert res.notes["labels with a score (predictions, not ground truth?)"] == 1


def test_folder_of_per_video_files_shares_one_image_set(tmp_path):
    folder = tmp_path / "labels" / "box_track_20" / "train"
    write(folder / "v1.json", [frame("v1-1.jpg", [label("car", (1, 1, 9, 9))], videoName="v1")])
    write(folder / "v2.json", [frame("v2-1.jpg", [label("bus", (1, 1, 9, 9))], videoName="v2")])
    (folder / "notes.txt").write_text("not labels")
    res = bdd(folder)
    balanced(res)
    assert res.images.column("file_name").to_pylist() == ["v1/v1-1.jpg", "v2/v2-1.jpg"]
    assert set(res.images.column("split").to_pylist()) == {"train"}  # the folder's name
    assert sorted(res.objects.column("category").to_pylist()) == ["bus", "car"] and res.rejects.num_rows == 0
    # a frame repeated in a second file is a duplicate image, its boxes go with it
    write(folder / "v3.json", [frame("v1-1.jpg", [label("car", (1, 1, 9, 9))], videoName="v1")])
    res = bdd(folder)
    assert reasons(res, "image") == {"v1/v1-1.jpg": "duplicate_id"}
    assert reasons(res) == {"v1/v1-1.jpg:0": "image_rejected"}
    balanced(res)


def test_format_flag_is_for_bdd100k_only(tmp_path):
    res = CliRunner().invoke(
        app, ["convert", "coda", "--ann", "x.json", "--format", "2018", "-w", str(tmp_path)]
    )
    assert res.exit_code != 0 and "--format picks BDD100K's label release" in res.stderr
