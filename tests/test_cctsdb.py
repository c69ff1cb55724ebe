"""CCTSDB reader: VOC XML and TXT layouts, conventions, untrusted-XML handling, accounting."""

from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from curate.convert import convert
from curate.convert.cctsdb import folder_conditions
from curate.convert.core import ConvertError, ConvertOptions

W, H = 320, 180


def write_image(path: Path, size=(W, H)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, (90, 90, 90)).save(path)


def voc(filename: str, objects: list[tuple], size: tuple[int, int] | None = (W, H)) -> str:
    """objects: (name, xmin, ymin, xmax, ymax[, difficult])"""
    objs = []
    for o in objects:
        name, x1, y1, x2, y2 = o[:5]
        diff = o[5] if len(o) > 5 else 0
        objs.append(
            f"<object><name>{name}</name><pose>Unspecified</pose><truncated>0</truncated>"
            f"<difficult>{diff}</difficult><bndbox><xmin>{x1}</xmin><ymin>{y1}</ymin>"
            f"<xmax>{x2}</xmax><ymax>{y2}</ymax></bndbox></object>"
        )
    size_xml = (
        f"<size><width>{size[0]}</width><height>{size[1]}</height><depth>3</depth></size>" if size else ""
    )
    return (
        f'<?xml version="1.0" encoding="utf-8"?>\n<annotation><folder>images</folder>'
        f"<filename>{filename}</filename><path>C:\\labels\\{filename}</path>{size_xml}{''.join(objs)}</annotation>"
    )


def xml_root(tmp_path: Path, files: dict[str, str | bytes], images: list[str]) -> Path:
    root = tmp_path / "CCTSDB"
    (root / "XML").mkdir(parents=True)
    for name, body in files.items():
        p = root / "XML" / name
        p.write_bytes(body if isinstance(body, bytes) else body.encode())
    for im in images:
        write_image(root / "images" / im)
    return root


def txt_root(tmp_path: Path, text: str, images: list[str], name: str = "GroundTruth.txt") -> Path:
    root = tmp_path / "CCTSDB2017"
    root.mkdir(parents=True)
    (root / name).write_text(text)
    for im in images:
        write_image(root / "images" / im)
    return root


def rows(table) -> list[dict]:
    return table.to_pylist()


def reasons(res) -> dict[str, str]:
    return {r["record_key"]: r["reason"] for r in rows(res.rejects)}


def assert_balanced(res) -> None:
    for kind, c in res.counts.items():
        assert c["in"] == c["out"] + c["rejected"], (kind, c)


# ----------------------------------------------------------------------------------------------
# VOC XML


def test_voc_one_based_inclusive_box_becomes_zero_based_exclusive(tmp_path):
    root = xml_root(tmp_path, {"00001.xml": voc("00001.png", [("mandatory", 11, 21, 50, 60)])}, ["00001.png"])
    res = convert("cctsdb", root)
    (obj,) = rows(res.objects)
    # pixels 11..50 (1-based, inclusive) are 0-based 10..49, i.e. edges [10, 50): width stays 40
    assert obj["bbox"] == [10.0, 20.0, 50.0, 60.0]
    assert obj["area"] == 40.0 * 40.0
    assert obj["category"] == "mandatory" and obj["ignored"] is False and obj["clipped"] is False
    (img,) = rows(res.images)
    assert (img["image_id"], img["source_id"], img["split"]) == ("cctsdb/all/00001", "00001", "all")
    assert (img["width"], img["height"], img["file_name"]) == (W, H, "00001.png")
    assert_balanced(res)


def test_box_reaching_the_last_pixel_is_not_clipped(tmp_path):
    # a 1-based box covering the whole image is (1, 1, W, H): exactly the image, nothing to clip
    root = xml_root(tmp_path, {"a.xml": voc("a.png", [("warning", 1, 1, W, H)])}, ["a.png"])
    (obj,) = rows(convert("cctsdb", root).objects)
    assert obj["bbox"] == [0.0, 0.0, float(W), float(H)] and obj["clipped"] is False


def test_class_names_normalised_and_unknown_rejected(tmp_path):
    objs = [
        (" Mandatoty ", 11, 11, 40, 40),
        ("PROHIBITORY", 101, 11, 140, 40),
        ("speed_limit", 201, 11, 240, 40),
    ]
    root = xml_root(tmp_path, {"00002.xml": voc("00002.png", objs)}, ["00002.png"])
    res = convert("cctsdb", root)
    assert sorted(o["category"] for o in rows(res.objects)) == ["mandatory", "prohibitory"]
    assert reasons(res) == {"00002:2": "unknown_category"}
    assert res.counts["object"] == {"in": 3, "out": 2, "rejected": 1}


def test_difficult_box_is_ignored_and_never_a_target(tmp_path):
    objs = [("warning", 11, 11, 40, 40, 1), ("warning", 201, 11, 260, 70, 0)]
    root = xml_root(tmp_path, {"d.xml": voc("d.png", objs)}, ["d.png"])
    res = convert("cctsdb", root)
    by_id = {o["source_id"]: o for o in rows(res.objects)}
    assert by_id["d:0"]["ignored"] is True and by_id["d:1"]["ignored"] is False
    (ground,) = [s for s in rows(res.samples) if s["task"] == "ground"]
    assert ground["boxes"] == [[200.0, 10.0, 260.0, 70.0]]


def test_extension_fallback_between_releases(tmp_path):
    # the XML names .jpg, the release ships .png (and the other way round)
    files = {
        "e1.xml": voc("e1.jpg", [("warning", 11, 11, 40, 40)]),
        "e2.xml": voc("e2.png", [("warning", 11, 11, 40, 40)]),
    }
    root = xml_root(tmp_path, files, ["e1.png", "e2.jpg"])
    res = convert("cctsdb", root)
    assert sorted(i["file_name"] for i in rows(res.images)) == ["e1.png", "e2.jpg"]
    assert res.counts["image"] == {"in": 2, "out": 2, "rejected": 0}


def test_truly_missing_image_is_rejected_by_the_core(tmp_path):
    root = xml_root(tmp_path, {"m.xml": voc("m.png", [("warning", 11, 11, 40, 40)])}, [])
    res = convert("cctsdb", root)
    assert reasons(res) == {"m": "missing_image", "m:0": "image_rejected"}
    assert_balanced(res)


def test_size_missing_from_xml_is_read_from_the_image(tmp_path):
    root = tmp_path / "r"
    (root / "XML").mkdir(parents=True)
    (root / "XML" / "s.xml").write_text(voc("s.png", [("warning", 11, 11, 40, 40)], size=None))
    write_image(root / "images" / "s.png", size=(200, 100))
    (img,) = rows(convert("cctsdb", root).images)
    assert (img["width"], img["height"]) == (200, 100)


def test_malformed_xml_is_one_reject_and_the_rest_converts(tmp_path):
    files = {
        "good1.xml": voc("good1.png", [("warning", 11, 11, 40, 40)]),
        "broken.xml": "<annotation><filename>x.png</filename><object>",
        "empty.xml": "",
        "notvoc.xml": "<html><body/></html>",
        "good2.xml": voc("good2.png", [("prohibitory", 11, 11, 40, 40)]),
    }
    root = xml_root(tmp_path, files, ["good1.png", "good2.png"])
    res = convert("cctsdb", root)
    assert reasons(res) == {
        "broken.xml": "malformed_xml",
        "empty.xml": "malformed_xml",
        "notvoc.xml": "malformed_xml",
    }
    assert sorted(i["source_id"] for i in rows(res.images)) == ["good1", "good2"]
    assert res.counts["image"] == {"in": 5, "out": 2, "rejected": 3}
    assert_balanced(res)


BILLION_LAUGHS = """<?xml version="1.0"?>
<!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">]>
<annotation><filename>&lol3;</filename></annotation>"""
EXTERNAL = """<?xml version="1.0"?>
<!DOCTYPE a [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>
<annotation><filename>&xxe;</filename></annotation>"""


def test_doctype_and_entities_are_refused_in_any_encoding(tmp_path):
    files = {
        "laughs.xml": BILLION_LAUGHS,
        "xxe.xml": EXTERNAL,
        # a byte-level "<!DOCTYPE" search would miss this one
        "utf16.xml": BILLION_LAUGHS.replace('version="1.0"', 'version="1.0" encoding="utf-16"').encode(
            "utf-16"
        ),
        "ok.xml": voc("ok.png", [("warning", 11, 11, 40, 40)]),
    }
    root = xml_root(tmp_path, files, ["ok.png"])
    res = convert("cctsdb", root)
    assert reasons(res) == {k: "xml_doctype_refused" for k in ("laughs.xml", "xxe.xml", "utf16.xml")}
    assert [i["source_id"] for i in rows(res.images)] == ["ok"]
    assert "passwd" not in str(rows(res.rejects))


def test_unparseable_box_coordinates_are_rejected(tmp_path):
    body = voc("b.png", [("warning", "abc", 11, 40, 40), ("warning", 51, 11, 80, 40)])
    root = xml_root(tmp_path, {"b.xml": body}, ["b.png"])
    res = convert("cctsdb", root)
    assert reasons(res) == {"b:0": "bad_box"}
    assert res.counts["object"] == {"in": 2, "out": 1, "rejected": 1}


def test_ground_and_templated_rec_samples(tmp_path):
    objs = [("mandatory", 141, 61, 180, 100), ("warning", 11, 11, 40, 40), ("warning", 261, 11, 300, 40)]
    root = xml_root(tmp_path, {"00007.xml": voc("00007.png", objs)}, ["00007.png"])
    res = convert("cctsdb", root, options=ConvertOptions())
    samples = rows(res.samples)
    ground = {s["prompt_text"]: s["boxes"] for s in samples if s["task"] == "ground"}
    assert ground == {
        "mandatory": [[140.0, 60.0, 180.0, 100.0]],
        "warning": [[10.0, 10.0, 40.0, 40.0], [260.0, 10.0, 300.0, 40.0]],
    }
    rec = {s["prompt_text"]: s["boxes"] for s in samples if s["task"] == "rec"}
    assert rec == {
        "the mandatory": [[140.0, 60.0, 180.0, 100.0]],
        "the warning on the far left": [[10.0, 10.0, 40.0, 40.0]],
        "the warning on the far right": [[260.0, 10.0, 300.0, 40.0]],
    }
    assert all(s["expr_source"] == "template" for s in samples)
    # stable ids: a rerun gives the same sample ids
    again = convert("cctsdb", root)
    assert sorted(s["sample_id"] for s in samples) == sorted(s["sample_id"] for s in rows(again.samples))


def test_split_option_names_the_split(tmp_path):
    root = xml_root(tmp_path, {"t.xml": voc("t.png", [("warning", 11, 11, 40, 40)])}, ["t.png"])
    res = convert("cctsdb", root, split="test")
    assert rows(res.images)[0]["image_id"] == "cctsdb/test/t"
    assert {s["split"] for s in rows(res.samples)} == {"test"}


# ----------------------------------------------------------------------------------------------
# weather / lighting from test-group folders


def test_condition_folders_set_weather_and_timeofday(tmp_path):
    files = {n + ".xml": voc(n + ".png", [("warning", 11, 11, 40, 40)]) for n in ("n1", "f1", "r1", "p1")}
    root = tmp_path / "r"
    (root / "XML").mkdir(parents=True)
    for name, body in files.items():
        (root / "XML" / name).write_text(body)
    for rel in ("test/night/n1.png", "test/Foggy_day/f1.png", "test/rain/r1.png", "train/p1.png"):
        write_image(root / "images" / rel)
    res = convert("cctsdb", root)
    imgs = {i["source_id"]: i for i in rows(res.images)}
    assert imgs["n1"]["file_name"] == "test/night/n1.png"
    got = {k: (v["weather"], v["timeofday"]) for k, v in imgs.items()}
    # "train" contains the letters of "rain" but is not the word
    assert got == {
        "n1": (None, "night"),
        "f1": ("foggy", "daytime"),
        "r1": ("rainy", None),
        "p1": (None, None),
    }
    cond = {
        s["image_id"].rsplit("/", 1)[1]: s["condition"] for s in rows(res.samples) if s["task"] == "ground"
    }
    assert cond == {"n1": "night", "f1": "fog", "r1": "rain", "p1": "unknown"}


def test_folder_conditions_words_and_chinese_names():
    assert folder_conditions("测试/夜晚/a.png") == {"timeofday": "night"}
    assert folder_conditions("snowy/a.png") == {"weather": "snowy"}
    assert folder_conditions("train/rainy.png") == {}  # the file name itself says nothing


# ----------------------------------------------------------------------------------------------
# TXT labels


TXT = """filename;x1;y1;x2;y2;class

00001.png;10;20;50;60;warning
 00001.png ; 100.5 ; 20 ; 140 ; 60 ; Mandatoty
00002.jpg;5;5;45;45;prohibitory;
"""


def test_txt_layout_header_whitespace_blank_lines_and_fallback(tmp_path):
    root = txt_root(tmp_path, TXT, ["00001.png", "00002.png"])
    res = convert("cctsdb", root)
    objs = {o["source_id"]: o for o in rows(res.objects)}
    # TXT coordinates are taken verbatim (module docstring): no 1-based shift
    assert objs["00001:0"]["bbox"] == [10.0, 20.0, 50.0, 60.0]
    assert (
        objs["00001:1"]["bbox"] == [100.5, 20.0, 140.0, 60.0] and objs["00001:1"]["category"] == "mandatory"
    )
    assert objs["00002:0"]["category"] == "prohibitory"
    imgs = {i["source_id"]: i for i in rows(res.images)}
    assert imgs["00002"]["file_name"] == "00002.png"  # .jpg named, .png shipped
    assert (imgs["00001"]["width"], imgs["00001"]["height"]) == (W, H)  # read from the image header
    assert res.rejects.num_rows == 0 and res.notes == {"cctsdb_txt_header_lines": 1}
    assert_balanced(res)


def test_malformed_txt_lines_are_rejected_by_line(tmp_path):
    text = "\n".join(
        [
            "00001.png;10;20;50;60;warning",
            "00001.png;10;20;50;warning",  # line 2: five fields
            "00001.png;a;20;50;60;warning",  # line 3: not a number
            "",
            "garbage",  # line 5
            "00001.png;110;20;150;60;stop",  # line 6: well formed, unknown class (core)
            "00001.png;210;20;250;60;warning",
        ]
    )
    root = txt_root(tmp_path, text, ["00001.png"])
    res = convert("cctsdb", root)
    assert reasons(res) == {
        "line 2": "malformed_line",
        "line 3": "malformed_line",
        "line 5": "malformed_line",
        "00001:1": "unknown_category",
    }
    raw = {r["record_key"]: r["detail"] for r in rows(res.rejects)}
    assert raw["line 3"] == "00001.png;a;20;50;60;warning"
    assert res.counts["object"] == {"in": 6, "out": 2, "rejected": 4}
    assert_balanced(res)


def test_txt_via_ann_and_labels_folder(tmp_path):
    root = tmp_path / "r"
    write_image(root / "images" / "a.png")
    (root / "labels").mkdir(parents=True)
    (root / "README.txt").write_text("CCTSDB, see the paper.\nLicense: research only.\n")
    (root / "labels" / "train.txt").write_text("a.png;10;10;40;40;warning\n")
    res = convert("cctsdb", root)
    assert [o["bbox"] for o in rows(res.objects)] == [[10.0, 10.0, 40.0, 40.0]]
    assert res.rejects.num_rows == 0  # the README is not read as labels

    ann = tmp_path / "elsewhere.txt"
    ann.write_text("a.png;20;20;60;60;warning\n")
    res = convert("cctsdb", ann=ann, images=root / "images")
    assert [o["bbox"] for o in rows(res.objects)] == [[20.0, 20.0, 60.0, 60.0]]


# ----------------------------------------------------------------------------------------------
# whole-input problems


def test_missing_labels_or_folders_are_one_line_errors(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConvertError, match="no XML/ folder") as e:
        convert("cctsdb", empty)
    assert "\n" not in str(e.value)

    readme_only = tmp_path / "readme"
    readme_only.mkdir()
    (readme_only / "README.txt").write_text("nothing to see\n")
    (readme_only / "XML").mkdir()  # present but empty
    with pytest.raises(ConvertError, match="hold no label lines"):
        convert("cctsdb", readme_only)

    with pytest.raises(ConvertError, match="file not found"):
        convert("cctsdb", ann=tmp_path / "nope.txt")

    root = xml_root(tmp_path, {"a.xml": voc("a.png", [])}, ["a.png"])
    with pytest.raises(ConvertError, match="image folder is not a directory"):
        convert("cctsdb", root, images=tmp_path / "no_such_images")


def test_undecodable_txt_is_one_line_error(tmp_path):
    ann = tmp_path / "bin.txt"
    ann.write_bytes(b"\xff\xfe\x00\x81\x30" * 10)
    with pytest.raises(ConvertError, match="bin.txt"):
        convert("cctsdb", ann=ann)


def test_txt_without_a_label_line_is_refused(tmp_path):
    for text in ("We will upload it later!!", "filename;x1;y1;x2;y2;class\n", "a.png 1 2\nnot labels\n"):
        ann = tmp_path / "groundtruth.txt"
        ann.write_text(text)
        with pytest.raises(ConvertError, match="groundtruth.txt: no label line") as e:
            convert("cctsdb", ann=ann, options=ConvertOptions(check_images=False))
        assert "\n" not in str(e.value)


def test_image_size_option_for_txt_and_xml_without_sizes(tmp_path):
    ann = tmp_path / "gt.txt"
    ann.write_text("a.png;10;10;40;40;warning\nb.png;5;5;30;30;mandatory\n")
    no_check = ConvertOptions(check_images=False)
    res = convert("cctsdb", ann=ann, options=no_check, extra={"image_size": (1280, 768)})
    assert {(i["width"], i["height"]) for i in rows(res.images)} == {(1280, 768)}
    assert res.counts["object"]["out"] == 2
    root = xml_root(tmp_path, {"a.xml": voc("a.png", [("warning", 1, 1, 9, 9)], size=None)}, [])
    res = convert("cctsdb", root, options=no_check, extra={"image_size": (64, 48)})
    assert [(i["width"], i["height"]) for i in rows(res.images)] == [(64, 48)]


def test_pascal_voc_layout_jpegimages_and_filename_fallback(tmp_path):
    root = tmp_path / "VOC2012"
    (root / "Annotations").mkdir(parents=True)
    (root / "Annotations" / "000001.xml").write_text(voc("000002.jpg", [("warning", 11, 21, 50, 60)]))
    (root / "Annotations" / "000003.xml").write_text(voc("000003.jpg", [("dog", 11, 21, 50, 60)]))
    write_image(root / "JPEGImages" / "000001.jpg")
    write_image(root / "JPEGImages" / "000003.jpg")
    for res in (convert("cctsdb", root), convert("cctsdb", ann=root / "Annotations")):
        assert_balanced(res)
        assert sorted(i["file_name"] for i in rows(res.images)) == ["000001.jpg", "000003.jpg"]
        assert {i["image_root"] for i in rows(res.images)} == {str((root / "JPEGImages").resolve())}
        assert res.notes == {"voc_filename_from_stem": 1}
        assert any("000002.jpg" in m for m in res.messages)
        (rej,) = rows(res.rejects)
        assert rej["reason"] == "unknown_category" and '"source_category":"dog"' in rej["detail"]
    # no image folder to ask: the XML's stem, with <filename>'s extension
    (tmp_path / "no_images").mkdir()
    no_check = ConvertOptions(check_images=False)
    res = convert("cctsdb", ann=root / "Annotations", images=tmp_path / "no_images", options=no_check)
    assert sorted(i["file_name"] for i in rows(res.images)) == ["000001.jpg", "000003.jpg"]
    # a <filename> that exists is kept even when it disagrees with the XML's name
    write_image(root / "JPEGImages" / "000002.jpg")
    res = convert("cctsdb", root)
    assert sorted(i["file_name"] for i in rows(res.images)) == ["000002.jpg", "000003.jpg"]
    assert res.notes == {}
