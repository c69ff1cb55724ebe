"""Every published annotation file in ``../shared/data/real`` (see its PROVENANCE.md), converted as
a user would, command line included.

What each conversion must give is worked out here from the source file itself (json, ElementTree,
``str.split``) and the format facts of formats.md, never from the converter's own output: records
per kind, rejects per reason, and a few boxes. Files that cannot be converted on purpose (the CCTSDB
placeholder, VLM-R1's two-image GUI task, a bare Scalabel frame) must fail with one line naming
the file. No real images exist for most files: they convert with ``--no-check-images`` and a frame
size, or over blank stand-in images laid out in ``tmp_path``.
"""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import duckdb
import pytest
from PIL import Image
from typer.testing import CliRunner

from curate.cli import app
from curate.convert import ConvertError, ConvertOptions, convert

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
pytestmark = pytest.mark.skipif(
    not REAL.is_dir(),
    reason=f"{REAL} is absent (the real annotation files sit beside the checkout in CI; .ci/run requires them)",
)

NO_CHECK = ConvertOptions(check_images=False)
BDD_SIZE = (1280, 720)  # formats.md: every BDD100K image
runner = CliRunner()

# formats.md, BDD100K det_20: the classes, the legacy names, the ignored classes
DET_CLASSES = {
    "pedestrian",
    "rider",
    "car",
    "truck",
    "bus",
    "train",
    "motorcycle",
    "bicycle",
    "traffic light",
    "traffic sign",
}
LEGACY = {"bike": "bicycle", "motor": "motorcycle", "person": "pedestrian", "van": "car", "caravan": "car"}
IGNORED = {"other person": "pedestrian", "other vehicle": "car", "trailer": "truck"}


def balanced(res) -> None:
    """Rows in = rows out + rows rejected, for every kind, and every rejected row is stored."""
    for kind, c in res.counts.items():
        assert c["in"] == c["out"] + c["rejected"], (kind, c)
    assert sum(c["rejected"] for c in res.counts.values()) == res.rejects.num_rows


def by_reason(res) -> Counter:
    return Counter((r["kind"], r["reason"]) for r in res.rejects.to_pylist())


def details(res, reason: str) -> list[dict]:
    return [json.loads(r["detail"]) for r in res.rejects.to_pylist() if r["reason"] == reason]


def cli(*args) -> object:
    return runner.invoke(app, ["convert", *map(str, args)])


def one_line_error(res, *needles: str) -> str:
    assert res.exit_code != 0, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    err = res.stderr.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in res.output, err
    for n in needles:
        assert n in err, (n, err)
    return err


def db(ws: Path, sql: str) -> list[tuple]:
    con = duckdb.connect(str(ws / "curate.duckdb"), read_only=True)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def blank_images(folder: Path, names, size) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / n).parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", size).save(folder / n)


# ----------------------------------------------------------------------------------------------
# BDD100K and Scalabel frames


def frames_of(path: Path) -> tuple[list[dict], dict | None]:
    data = json.loads(path.read_text())
    if isinstance(data, dict):
        return data["frames"], (data.get("config") or {}).get("imageSize")
    return data, None


def declared(path: Path) -> set[str]:
    """The category names a Scalabel file declares in ``config.categories`` (flat here)."""
    data = json.loads(path.read_text())
    cats = (data.get("config") or {}).get("categories") or [] if isinstance(data, dict) else []
    return {c["name"] for c in cats}


def det_class(name: str, known: set[str] = frozenset()) -> str | None:
    n = " ".join(name.lower().split())
    if n in IGNORED:
        return IGNORED[n]
    d = LEGACY.get(n, n)
    return d if d in DET_CLASSES else n if n in known else None


def expected_bdd(path: Path) -> dict:
    """Records and rejects a BDD100K/Scalabel file must give, read from the file."""
    frames, _ = frames_of(path)
    known = declared(path)
    image_names = [(f.get("videoName") or f.get("video_name"), f["name"], f.get("url")) for f in frames]
    repeated = {i for i, key in enumerate(image_names) if key in image_names[:i]}
    labels = [(i, lab) for i, f in enumerate(frames) for lab in (f.get("labels") or [])]
    reasons: Counter = Counter()
    for i, lab in labels:
        box = lab.get("box2d")
        if box is None:
            reasons[("object", "no_box2d")] += 1
        elif i in repeated:
            reasons[("object", "image_rejected")] += 1
        elif det_class(lab["category"], known) is None:
            reasons[("object", "unknown_category")] += 1
        elif box["x2"] <= box["x1"] or box["y2"] <= box["y1"]:
            reasons[("object", "degenerate_box")] += 1
    if repeated:
        reasons[("image", "duplicate_id")] = len(repeated)
    return dict(images=len(frames), objects=len(labels), reasons=reasons, labels=labels, known=known)


BDD_FILES = {
    # file: (frames, labels) as PROVENANCE.md states them, cross-checked against the parse below
    "bdd100k/unitest_val_bdd_2020.json": (1, 34),
    "bdd100k/unitest_val_bdd_2021.json": (1, 34),
    "bdd100k/track_sample_anns.json": (202, 3241),
    "bdd100k/b1c66a42-6f7d68ca_capitalised_attrs.json": (202, 3241),
    "bdd100k/example_ignore_annotation.json": (2, 2),
    "scalabel/kitti_detection_frames_wrapper.json": (4, None),
    "scalabel/image_list_with_auto_labels.json": (None, None),
    "scalabel/scalabel_box_track.json": (2, None),
    "scalabel/det_bbox_predictions.json": (202, 5372),
    "scalabel/scalabel_ins_seg.json": (1, None),
}


@pytest.mark.parametrize("name", sorted(BDD_FILES))
def test_bdd_and_scalabel_files(name):
    path = REAL / name
    want = expected_bdd(path)
    n_frames, n_labels = BDD_FILES[name]
    assert n_frames in (None, want["images"]) and n_labels in (None, want["objects"])
    res = convert("bdd100k", ann=path, options=NO_CHECK, extra={"image_size": BDD_SIZE})
    balanced(res)
    assert res.counts["image"]["in"] == want["images"]
    assert res.counts["object"]["in"] == want["objects"]
    assert by_reason(res) == want["reasons"]
    # boxes: the first and the last labelled box of the file, as they are (exclusive edges, no +1)
    boxes = [
        (lab["box2d"], det_class(lab["category"], want["known"]))
        for _, lab in want["labels"]
        if lab.get("box2d")
    ]
    kept = {(tuple(o["bbox"]), o["category"]) for o in res.objects.to_pylist()}
    for b, category in (boxes[0], boxes[-1]):
        if category is not None:
            assert ((b["x1"], b["y1"], b["x2"], b["y2"]), category) in kept
    assert res.samples.num_rows > 0
    assert all(s["boxes"] for s in res.samples.to_pylist())


def test_capitalised_attributes_read_like_the_lower_case_file():
    lower = convert(
        "bdd100k",
        ann=REAL / "bdd100k/track_sample_anns.json",
        options=NO_CHECK,
        extra={"image_size": BDD_SIZE},
    )
    caps = convert(
        "bdd100k",
        ann=REAL / "bdd100k/b1c66a42-6f7d68ca_capitalised_attrs.json",
        options=NO_CHECK,
        extra={"image_size": BDD_SIZE},
    )
    frames, _ = frames_of(REAL / "bdd100k/b1c66a42-6f7d68ca_capitalised_attrs.json")
    src = [lab["attributes"] for f in frames for lab in f["labels"]]
    for key, col in (("Occluded", "occluded"), ("Truncated", "truncated"), ("Crowd", "iscrowd")):
        assert sum(caps.objects.column(col).to_pylist()) == sum(a[key] for a in src), key
    # video_name (older file) and videoName (newer) give the same image files and the same boxes
    assert caps.images.column("file_name").to_pylist() == lower.images.column("file_name").to_pylist()
    assert caps.images.column("file_name").to_pylist()[0] == "b1c66a42-6f7d68ca/" + frames[0]["name"]
    assert caps.objects.column("bbox").to_pylist() == lower.objects.column("bbox").to_pylist()


def test_ignored_box_makes_the_only_pedestrian_ambiguous():
    path = REAL / "bdd100k/example_ignore_annotation.json"
    frames, _ = frames_of(path)
    other, person = frames[0]["labels"]
    assert (other["category"], person["category"]) == ("other person", "person")
    res = convert("bdd100k", ann=path, options=NO_CHECK, extra={"image_size": BDD_SIZE})
    objs = {o["source_id"].rsplit(":", 1)[1]: o for o in res.objects.to_pylist()}
    assert (objs["0"]["category"], objs["0"]["ignored"], objs["0"]["occluded"]) == ("pedestrian", True, True)
    assert (objs["1"]["category"], objs["1"]["ignored"], objs["1"]["occluded"]) == ("pedestrian", False, True)
    texts = {s["prompt_text"] for s in res.samples.to_pylist() if s["task"] == "rec"}
    assert "the occluded pedestrian" not in texts  # a reader also sees the ignored one
    # the person is clearly left of the other person (centres 1000 px apart, > 10% of 1280)
    assert texts == {"the occluded pedestrian on the far left"}
    (ground,) = (s for s in res.samples.to_pylist() if s["task"] == "ground")
    b = person["box2d"]
    assert ground["boxes"] == [[b["x1"], b["y1"], b["x2"], b["y2"]]]  # the ignored box is no target
    # a frame with "labels": null is an image without objects
    assert res.counts["image"] == {"in": 2, "out": 2, "rejected": 0}


def test_scalabel_specifics():
    kitti = REAL / "scalabel/kitti_detection_frames_wrapper.json"
    frames, _ = frames_of(kitti)
    res = convert("bdd100k", ann=kitti, options=NO_CHECK)  # each frame has its own size
    sizes = {f["url"]: (f["size"]["width"], f["size"]["height"]) for f in frames}
    assert {i["file_name"]: (i["width"], i["height"]) for i in res.images.to_pylist()} == sizes
    # KITTI's cyclist is no det_20 class, but the file declares it in config.categories: known
    assert "cyclist" in declared(kitti) and not details(res, "unknown_category")
    n_cyclists = sum(lab["category"] == "cyclist" for f in frames for lab in f["labels"] or [])
    assert res.objects.column("category").to_pylist().count("cyclist") == n_cyclists == 2

    urls = REAL / "scalabel/image_list_with_auto_labels.json"
    frames, _ = frames_of(urls)
    res = convert("bdd100k", ann=urls, options=NO_CHECK, extra={"image_size": BDD_SIZE})
    assert res.images.column("file_name").to_pylist() == [f["name"].rsplit("/", 1)[1] for f in frames]
    assert sum(o["occluded"] is not None for o in res.objects.to_pylist()) == res.objects.num_rows

    preds = REAL / "scalabel/det_bbox_predictions.json"
    res = convert("bdd100k", ann=preds, options=NO_CHECK, extra={"image_size": BDD_SIZE})
    n_scored = sum("score" in lab for f in frames_of(preds)[0] for lab in f["labels"] or [])
    assert res.notes == {"labels with a score (predictions, not ground truth?)": n_scored}


def test_scalabel_config_image_size(tmp_path):
    """Scalabel's ``config.imageSize``: one size for every frame that has none of its own."""
    data = json.loads((REAL / "scalabel/kitti_detection_frames_wrapper.json").read_text())
    for f in data["frames"]:
        f.pop("size")
    data["config"]["imageSize"] = {"width": 1242, "height": 375}
    ann = tmp_path / "kitti.json"
    ann.write_text(json.dumps(data))
    res = convert("bdd100k", ann=ann, options=NO_CHECK)
    assert {(i["width"], i["height"]) for i in res.images.to_pylist()} == {(1242, 375)}
    balanced(res)


def test_box_track_folder_of_per_video_files(tmp_path):
    """BDD100K box_track_20 layout: ``labels/box_track_20/<split>/<video>.json``, images under
    ``images/track/<split>/<video>/``; here over blank stand-in images."""
    src = REAL / "bdd100k/track_sample_anns.json"
    frames, _ = frames_of(src)
    root = tmp_path / "bdd100k"
    folder = root / "labels" / "box_track_20" / "val"
    folder.mkdir(parents=True)
    half = len(frames) // 2  # two "videos": the same sequence cut in two files
    (folder / "a.json").write_text(json.dumps(frames[:half]))
    (folder / "b.json").write_text(json.dumps(frames[half:]))
    names = [f"{f['videoName']}/{f['name']}" for f in frames]
    blank_images(root / "images" / "track" / "val", names, (64, 36))
    res = convert("bdd100k", root, extra={"image_size": BDD_SIZE})  # images checked
    balanced(res)
    assert res.counts["image"] == {"in": len(frames), "out": len(frames), "rejected": 0}
    assert res.images.column("file_name").to_pylist() == names
    assert set(res.images.column("split").to_pylist()) == {"val"}
    assert res.images.column("image_root").to_pylist()[0] == str(
        (root / "images" / "track" / "val").resolve()
    )
    assert any("box_track_20" in m for m in res.messages)
    # the same folder through --ann
    again = convert(
        "bdd100k", ann=folder, images=root / "images" / "track" / "val", extra={"image_size": BDD_SIZE}
    )
    assert again.objects.column("bbox").to_pylist() == res.objects.column("bbox").to_pylist()


def test_root_with_det_20_and_2018_labels_of_one_split(tmp_path):
    root = tmp_path / "bdd100k"
    (root / "labels" / "det_20").mkdir(parents=True)
    shutil.copy(REAL / "bdd100k/example_ignore_annotation.json", root / "labels" / "det_20" / "det_val.json")
    shutil.copy(
        REAL / "bdd100k/unitest_val_bdd_2020.json", root / "labels" / "bdd100k_labels_images_val.json"
    )
    args = ("bdd100k", "--root", root, "--no-check-images", "--image-size", "1280x720")
    res = cli(*args, "-w", tmp_path / "ws")
    assert res.exit_code == 0, res.output
    assert "labels/det_20/det_val.json (det_20)" in res.output and "--format 2018" in res.output
    res = cli(*args, "--format", "2018", "-w", tmp_path / "ws2")
    assert res.exit_code == 0 and "bdd100k_labels_images_val.json (2018)" in res.output, res.output
    assert db(tmp_path / "ws2", "SELECT count(*) FROM objects")[0][0] == 34
    one_line_error(cli(*args, "--format", "box_track_20", "-w", tmp_path / "ws3"), "no box_track_20 labels")


def test_bare_frame_is_refused_with_one_line(tmp_path):
    path = REAL / "bdd100k/example_annotation_poly2d_single_frame.json"
    assert isinstance(json.loads(path.read_text()), dict)
    with pytest.raises(ConvertError, match="one bare frame") as e:
        convert("bdd100k", ann=path, options=NO_CHECK, extra={"image_size": BDD_SIZE})
    assert "\n" not in str(e.value) and path.name in str(e.value)
    one_line_error(cli("bdd100k", "--ann", path, "--no-check-images", "-w", tmp_path / "ws"), path.name)


# ----------------------------------------------------------------------------------------------
# COCO files (read as CODA, the COCO-format detection reader)


def expected_coco(path: Path) -> dict:
    d = json.loads(path.read_text())
    cats = {c["id"] for c in d["categories"]}
    sizes = {im["id"]: (im["width"], im["height"]) for im in d["images"]}
    reasons: Counter = Counter()
    seen = set()
    for a in d["annotations"]:
        x, y, w, h = a["bbox"]
        W, H = sizes[a["image_id"]]
        cw, ch = min(x + w, W) - max(x, 0), min(y + h, H) - max(y, 0)
        key = (a["image_id"], a["category_id"], x, y, w, h)
        if a["category_id"] not in cats:
            reasons[("object", "unknown_category")] += 1
        elif w <= 0 or h <= 0:
            reasons[("object", "degenerate_box")] += 1
        elif cw < 1 or ch < 1:
            reasons[("object", "tiny_box")] += 1
        elif key in seen:
            reasons[("object", "duplicate_box")] += 1
        seen.add(key)
    return dict(data=d, reasons=reasons)


@pytest.mark.parametrize(
    "name", ["coco/bdd100k_cocoformat_track_sample_annotations.json", "coco/mmyolo_coco_sample.json"]
)
def test_coco_files_with_ann_alone(name, tmp_path):
    path = REAL / name
    want = expected_coco(path)
    d = want["data"]
    res = convert("coda", ann=path, options=NO_CHECK)  # --ann alone: no TypeError, no --images needed
    balanced(res)
    assert res.counts["image"] == {"in": len(d["images"]), "out": len(d["images"]), "rejected": 0}
    assert res.counts["object"]["in"] == len(d["annotations"])
    assert by_reason(res) == want["reasons"]
    assert set(res.images.column("split").to_pylist()) == {"all"}  # not the folder name "coco"
    objs = {o["source_id"]: o for o in res.objects.to_pylist()}
    a = d["annotations"][0]
    x, y, w, h = a["bbox"]
    assert objs[str(a["id"])]["bbox"] == [x, y, x + w, y + h]
    for key, col in (("occluded", "occluded"), ("truncated", "truncated"), ("iscrowd", "iscrowd")):
        src = {str(a["id"]): bool(a[key]) for a in d["annotations"] if key in a}
        assert {k: objs[k][col] for k in src if k in objs} == {k: v for k, v in src.items() if k in objs}, key
    # from the command line: without --no-check-images the images are missing, said in one line
    err = one_line_error(cli("coda", "--ann", path, "-w", tmp_path / "ws"), path.name, "no usable record")
    assert "missing_image" in err and "--images" in err
    assert not (tmp_path / "ws" / "curate.duckdb").exists()
    assert cli("coda", "--ann", path, "--no-check-images", "-w", tmp_path / "ws").exit_code == 0


def test_mmdet_ignore_flag_and_unknown_category_id():
    path = REAL / "coco/mmyolo_coco_sample.json"
    d = json.loads(path.read_text())
    res = convert("coda", ann=path, options=NO_CHECK)
    (unknown,) = details(res, "unknown_category")
    (src,) = (a for a in d["annotations"] if a["category_id"] not in {c["id"] for c in d["categories"]})
    assert unknown["source_category"] == str(src["category_id"]) and unknown["category"] is None
    flagged = {str(a["id"]) for a in d["annotations"] if a.get("ignore")}
    ignored = {o["source_id"] for o in res.objects.to_pylist() if o["ignored"]}
    ignored |= {
        r["source_id"] for r in map(json.loads, res.rejects.column("detail").to_pylist()) if r["ignored"]
    }
    assert ignored == flagged and flagged
    crowd = {str(a["id"]) for a in d["annotations"] if a["iscrowd"]}
    assert {o["source_id"] for o in res.objects.to_pylist() if o["iscrowd"]} == crowd


def test_coco_root_with_its_real_image(tmp_path):
    root = REAL / "coco/mmyolo_color"
    want = expected_coco(root / "annotations.json")
    res = convert("coda", root)  # images checked: color.jpg is there (4 image ids, one file)
    balanced(res)
    assert res.counts["image"] == {"in": 4, "out": 4, "rejected": 0}
    assert by_reason(res) == want["reasons"]
    assert set(res.images.column("split").to_pylist()) == {"mmyolo_color"}  # --root: the folder's name
    res = cli("coda", "--root", root, "--split", "val", "-w", tmp_path / "ws")
    assert res.exit_code == 0, res.output
    assert db(tmp_path / "ws", "SELECT DISTINCT split FROM images") == [("val",)]


def test_coda_image_size_for_files_without_sizes(tmp_path):
    d = json.loads((REAL / "coco/mmyolo_coco_sample.json").read_text())
    for im in d["images"]:
        del im["width"], im["height"]
    ann = tmp_path / "no_sizes.json"
    ann.write_text(json.dumps(d))
    res = convert("coda", ann=ann, options=NO_CHECK)
    assert by_reason(res)[("image", "missing_size")] == len(d["images"])
    res = convert("coda", ann=ann, options=NO_CHECK, extra={"image_size": (800, 600)})
    assert {(i["width"], i["height"]) for i in res.images.to_pylist()} == {(800, 600)}
    balanced(res)


# ----------------------------------------------------------------------------------------------
# Pascal VOC XML (read by the CCTSDB reader: VOC is its XML layout)


def voc_objects(xml: Path) -> list[tuple[str, tuple[float, ...]]]:
    root = ET.parse(xml).getroot()
    return [
        (
            o.findtext("name"),
            tuple(float(o.find("bndbox").findtext(t)) for t in ("xmin", "ymin", "xmax", "ymax")),
        )
        for o in root.iter("object")
    ]


@pytest.mark.parametrize("year", ["2007", "2012"])
def test_voc_layout_with_jpegimages(year, tmp_path):
    root = REAL / f"voc/mmyolo_VOC{year}"
    xml = root / "Annotations" / "000001.xml"
    objs = voc_objects(xml)
    res = convert("cctsdb", root)  # images checked: JPEGImages/ is the default image folder
    balanced(res)
    (img,) = res.images.to_pylist()
    el = ET.parse(xml).getroot()
    assert img["file_name"] == "000001.jpg" and img["image_root"].endswith("JPEGImages")
    assert (img["width"], img["height"]) == (int(el.findtext("size/width")), int(el.findtext("size/height")))
    # VOC classes are not CCTSDB's three: every box is unknown_category, its name kept
    assert by_reason(res) == {("object", "unknown_category"): len(objs)}
    rejected = details(res, "unknown_category")
    assert [d["source_category"] for d in rejected] == [n for n, _ in objs]
    for d, (_, (xmin, ymin, xmax, ymax)) in zip(rejected, objs, strict=True):
        assert (d["x1"], d["y1"], d["x2"], d["y2"]) == (xmin - 1, ymin - 1, xmax, ymax)  # 1-based inclusive
    if year == "2012":  # <filename> says 000002.jpg: the devkit's and mmdet's stem is used, and said
        assert el.findtext("filename") == "000002.jpg"
        assert res.notes == {"voc_filename_from_stem": 1}
        assert any("000002.jpg" in m and "000001.jpg" in m for m in res.messages)
    else:
        assert res.notes == {}
    # one usable image: the command writes it and records the fallback with the run
    ws = tmp_path / "ws"
    assert cli("cctsdb", "--root", root, "-w", ws).exit_code == 0
    (options,) = db(ws, "SELECT DISTINCT options FROM convert_runs")[0]
    assert json.loads(options).get("notes", {}) == res.notes


# ----------------------------------------------------------------------------------------------
# CCTSDB TXT: the official file's first lines, and its placeholder

TXT = REAL / "cctsdb/groundtruth0000-9999_first74lines.txt"
PLACEHOLDER = REAL / "cctsdb/groundtruth_placeholder_771f53e.txt"


def txt_lines() -> list[list[str]]:
    return [line.split(";") for line in TXT.read_text().splitlines() if line.strip()]


def test_cctsdb_txt_with_image_size():
    lines = txt_lines()
    files = sorted({f[0] for f in lines})
    assert (len(lines), len(files)) == (74, 51)  # PROVENANCE.md: images 00000-00050
    res = convert("cctsdb", ann=TXT, options=NO_CHECK, extra={"image_size": (1280, 768)})
    balanced(res)
    assert res.counts["image"] == {"in": 51, "out": 51, "rejected": 0}  # not missing_size
    assert res.counts["object"] == {"in": 74, "out": 74, "rejected": 0}
    assert {(i["width"], i["height"]) for i in res.images.to_pylist()} == {(1280, 768)}
    kept = Counter(
        (o["image_id"].rsplit("/", 1)[1], tuple(o["bbox"]), o["category"]) for o in res.objects.to_pylist()
    )
    src = Counter((f[0].split(".")[0], tuple(float(v) for v in f[1:5]), f[5].strip()) for f in lines)
    assert kept == src  # every box verbatim (TXT corners are 0-based edges), its class as written
    # without a size nor images, one line says what to give; nothing is written
    res = convert("cctsdb", ann=TXT, options=NO_CHECK)
    assert by_reason(res)[("image", "missing_size")] == 51


def test_cctsdb_txt_over_stand_in_images(tmp_path):
    files = sorted({f[0] for f in txt_lines()})
    blank_images(tmp_path / "images", files, (1280, 768))
    res = convert("cctsdb", ann=TXT, images=tmp_path / "images")  # sizes read from the headers
    balanced(res)
    assert res.counts["image"]["out"] == 51 and res.counts["object"]["out"] == 74


def test_cctsdb_placeholder_fails_and_keeps_the_earlier_conversion(tmp_path):
    assert "upload it later" in PLACEHOLDER.read_text() and ";" not in PLACEHOLDER.read_text()
    with pytest.raises(ConvertError, match="no label line") as e:
        convert("cctsdb", ann=PLACEHOLDER, options=NO_CHECK)
    assert "\n" not in str(e.value) and PLACEHOLDER.name in str(e.value)

    ws = tmp_path / "ws"
    res = cli("cctsdb", "--ann", TXT, "--no-check-images", "--image-size", "1280x768", "-w", ws)
    assert res.exit_code == 0, res.output
    before = db(ws, "SELECT (SELECT count(*) FROM objects), (SELECT count(*) FROM convert_runs)")
    assert before[0][0] == 74
    for extra in ([], ["--image-size", "1280x768"]):
        one_line_error(
            cli("cctsdb", "--ann", PLACEHOLDER, "--no-check-images", *extra, "-w", ws), PLACEHOLDER.name
        )
        assert db(ws, "SELECT (SELECT count(*) FROM objects), (SELECT count(*) FROM convert_runs)") == before
    # a conversion that keeps nothing (no size for any image) must not replace the rows either
    err = one_line_error(
        cli("cctsdb", "--ann", TXT, "--no-check-images", "-w", ws), TXT.name, "no usable record"
    )
    assert "missing_size 51" in err and "--image-size" in err
    assert db(ws, "SELECT (SELECT count(*) FROM objects), (SELECT count(*) FROM convert_runs)") == before


# ----------------------------------------------------------------------------------------------
# VLM-R1's own JSONL: a two-image GUI task, not REC

GUI = REAL / "vlmr1/gui_multi-image_first20.jsonl"


def test_vlmr1_gui_multi_image_jsonl_is_refused(tmp_path):
    lines = [json.loads(line) for line in GUI.read_text().splitlines() if line.strip()]
    assert len(lines) == 20 and all(isinstance(r["image"], list) and len(r["image"]) == 2 for r in lines)
    res = convert("vlmr1-jsonl", ann=GUI, options=NO_CHECK)
    balanced(res)
    assert res.counts["expression"] == {"in": 20, "out": 0, "rejected": 20}
    assert by_reason(res) == {("expression", "multi_image"): 20}
    err = one_line_error(
        cli("vlmr1-jsonl", "--ann", GUI, "--no-check-images", "-w", tmp_path / "ws"), GUI.name
    )
    assert "no usable record" in err and "multi_image 20" in err
    assert not (tmp_path / "ws" / "curate.duckdb").exists()


def test_every_real_file_is_covered():
    """A file added to the folder must get a test here."""
    covered = set(BDD_FILES) | {
        "bdd100k/example_annotation_poly2d_single_frame.json",
        "coco/bdd100k_cocoformat_track_sample_annotations.json",
        "coco/mmyolo_coco_sample.json",
        "coco/mmyolo_color/annotations.json",
        "coco/mmyolo_color/images/color.jpg",
        "voc/mmyolo_VOC2007/Annotations/000001.xml",
        "voc/mmyolo_VOC2007/JPEGImages/000001.jpg",
        "voc/mmyolo_VOC2012/Annotations/000001.xml",
        "voc/mmyolo_VOC2012/JPEGImages/000001.jpg",
        "cctsdb/groundtruth0000-9999_first74lines.txt",
        "cctsdb/groundtruth_placeholder_771f53e.txt",
        "vlmr1/gui_multi-image_first20.jsonl",
        "PROVENANCE.md",
    }
    present = {p.relative_to(REAL).as_posix() for p in REAL.rglob("*") if p.is_file()}
    assert present == covered
