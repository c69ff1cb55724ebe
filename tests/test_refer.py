"""RefCOCO-family reader: refs pickle + instances.json -> one rec sample per (ref, sentence)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
from conftest import write_images
from reliability.test_safe_pickle import py2_dumps

from curate.convert import ConvertError, convert


def coco_name(i: int) -> str:
    return f"COCO_train2014_{i:012d}.jpg"


IMAGES = [{"id": i, "file_name": coco_name(i), "width": 320, "height": 180} for i in (1, 2, 3, 4)]
ANNS = [
    # an unreferenced exact duplicate of ann 101, listed first: must not knock 101 out
    {"id": 100, "image_id": 1, "category_id": 1, "bbox": [10, 10, 40, 30], "area": 1200, "iscrowd": 0},
    {"id": 101, "image_id": 1, "category_id": 1, "bbox": [10, 10, 40, 30], "area": 1200, "iscrowd": 0},
    {"id": 102, "image_id": 1, "category_id": 3, "bbox": [100.5, 20, 60, 60], "area": 3600, "iscrowd": 0},
    {"id": 201, "image_id": 2, "category_id": 3, "bbox": [5, 5, 50, 50], "area": 2500, "iscrowd": 0},
    {"id": 301, "image_id": 3, "category_id": 1, "bbox": [30, 30, 20, 20], "area": 400, "iscrowd": 0},
    {"id": 401, "image_id": 4, "category_id": 1, "bbox": [30, 30, 20, 20], "area": 400, "iscrowd": 0},
]
CATS = [
    {"id": 1, "name": "person", "supercategory": "person"},
    {"id": 3, "name": "car", "supercategory": "x"},
]


def sent(sent_id: int, text: str, **kw) -> dict:
    return {"raw": text, "sent": text, "tokens": text.split(), "sent_id": sent_id, **kw}


def ref(ref_id, ann_id, image_id, split, sentences, category_id=1) -> dict:
    return {
        "ref_id": ref_id,
        "ann_id": ann_id,
        "image_id": image_id,
        "category_id": category_id,
        "split": split,
        "sent_ids": [s["sent_id"] for s in sentences if isinstance(s, dict) and "sent_id" in s],
        # not a real file: the reader must resolve images through instances.json
        "file_name": f"COCO_train2014_{image_id:012d}_{ann_id}.jpg",
        "sentences": sentences,
    }


REFS = [
    ref(1, 101, 1, "train", [sent(1, "man on the left"), sent(2, "person in red")]),
    ref(2, 102, 1, "train", [sent(3, "the café car — ünïcode 车")], category_id=3),
    ref(3, 201, 2, "testA", [sent(4, "dog"), {"raw": "Brown Dog!", "sent_id": 7}, "oops"], category_id=3),
    ref(4, 301, 3, "testAB", [sent(5, "cat")]),  # the toolkit's substring filter would pick this for testA
    ref(5, 999, 2, "testA", [sent(6, "ghost")]),  # ann 999 is not in instances.json
    {"ref_id": 6, "image_id": 2, "split": "testA", "sentences": [sent(8, "no ann id")]},
    ref(7, 201, 3, "testA", [sent(9, "wrong image")]),  # ann 201 lives in image 2
]


def make_root(
    folder: Path, refs=REFS, pickles=("refs(unc).p",), images_dir="images", raw: bytes | None = None
):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "instances.json").write_text(
        json.dumps({"images": IMAGES, "annotations": ANNS, "categories": CATS})
    )
    for name in pickles:
        (folder / name).write_bytes(raw if raw is not None else pickle.dumps(refs, protocol=2))
    if images_dir is not None:
        write_images(folder / images_dir, [im["file_name"] for im in IMAGES])
    return folder


def reasons(res, kind="expression"):
    return {r["record_key"]: r["reason"] for r in res.rejects.to_pylist() if r["kind"] == kind}


def balanced(res):
    for kind, c in res.counts.items():
        assert c["in"] == c["out"] + c["rejected"], kind
    assert sum(c["rejected"] for c in res.counts.values()) == res.rejects.num_rows


def rec_texts(res):
    return {s["prompt_text"]: s for s in res.samples.to_pylist()}


def test_every_sentence_is_one_rec_sample_with_its_ref_box(tmp_path):
    res = convert("refcoco", make_root(tmp_path / "refcoco"))
    balanced(res)
    samples = rec_texts(res)
    # 4 readable sentences of well-formed refs (the substring-trap ref is its own split, testAB)
    assert set(samples) == {
        "man on the left",
        "person in red",
        "the café car — ünïcode 车",
        "dog",
        "Brown Dog!",
        "cat",
    }
    assert {s["task"] for s in samples.values()} == {"rec"}
    assert samples["man on the left"]["boxes"] == [[10.0, 10.0, 50.0, 40.0]]
    assert samples["man on the left"]["object_ids"] == samples["person in red"]["object_ids"]
    assert samples["the café car — ünïcode 车"]["boxes"] == [[100.5, 20.0, 160.5, 80.0]]
    assert samples["the café car — ünïcode 车"]["category"] == "car"
    assert samples["Brown Dog!"]["split"] == "testA"  # `raw` used where `sent` is missing
    assert res.counts["expression"] == {"in": 10, "out": 6, "rejected": 4}
    assert reasons(res) == {
        "ref 3 sentences[2]": "malformed_sentence",
        "6": "dangling_object",  # ann_id 999 is not in instances.json
        "ref 6": "malformed_ref",
        "9": "image_mismatch",
    }


def test_images_resolve_through_instances_and_only_referenced_records_enter(tmp_path):
    res = convert("refcoco", make_root(tmp_path / "refcoco"))
    images = {im["source_id"]: im for im in res.images.to_pylist()}
    assert set(images) == {"1", "2", "3"}  # image 4 has no ref: not part of REC
    assert images["1"]["file_name"] == coco_name(1)  # never the ref's fake "<name>_<ann_id>.jpg"
    assert images["1"]["image_root"] == str(tmp_path / "refcoco" / "images")
    assert {im["source_id"]: im["split"] for im in images.values()} == {
        "1": "train",
        "2": "testA",
        "3": "testAB",
    }
    assert images["1"]["image_id"] == "refcoco/train/1"
    # only the referred annotations: 100 (an identical unreferenced box) would have rejected 101
    assert sorted(o["source_id"] for o in res.objects.to_pylist()) == ["101", "102", "201", "301"]
    assert res.counts["object"] == {"in": 4, "out": 4, "rejected": 0}


def test_split_is_matched_exactly(tmp_path):
    root = make_root(tmp_path / "refcoco")
    res = convert("refcoco", root, split="testA")
    balanced(res)
    assert set(rec_texts(res)) == {"dog", "Brown Dog!"}  # not "cat" from testAB
    assert {s["split"] for s in res.samples.to_pylist()} == {"testA"}
    assert [im["source_id"] for im in res.images.to_pylist()] == ["2"]
    # refs of other splits are not records of this conversion; testA ones that failed are
    assert res.counts["expression"] == {"in": 6, "out": 2, "rejected": 4}

    trap = convert("refcoco", root, split="testAB")
    assert set(rec_texts(trap)) == {"cat"}
    assert convert("refcoco", root, split="test").counts["expression"]["in"] == 0


def test_image_whose_refs_disagree_on_split_is_mixed(tmp_path):
    refs = [ref(1, 101, 1, "train", [sent(1, "a")]), ref(2, 102, 1, "val", [sent(2, "b")], category_id=3)]
    res = convert("refcoco+", make_root(tmp_path / "r", refs=refs))
    assert [im["split"] for im in res.images.to_pylist()] == ["mixed"]
    assert {s["prompt_text"]: s["split"] for s in res.samples.to_pylist()} == {"a": "train", "b": "val"}


def test_python2_pickle_with_utf8_bytes_keeps_the_text(tmp_path):
    py2_ref = {
        b"ref_id": 1,
        b"ann_id": 101,
        b"image_id": 1,
        b"split": b"val",
        b"sentences": [{b"sent": "the caf\u00e9 sign".encode(), b"sent_id": 11}],
    }
    res = convert("refcoco", make_root(tmp_path / "r", raw=py2_dumps([py2_ref])))
    assert set(rec_texts(res)) == {"the café sign"}


def test_malicious_pickle_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    raw = b"cbuiltins\nopen\n(V" + str(marker).encode() + b"\nVw\ntR."
    root = make_root(tmp_path / "r", raw=raw)
    with pytest.raises(ConvertError, match=r"refs\(unc\)\.p: .*'builtins\.open'"):
        convert("refcoco", root)
    assert not marker.exists()


@pytest.mark.parametrize("raw", [b"\x80\x02]q\x00(K\x01", b"garbage", pickle.dumps({"refs": []}, protocol=2)])
def test_broken_pickle_is_one_line_error(tmp_path, raw):
    with pytest.raises(ConvertError) as e:
        convert("refcoco", make_root(tmp_path / "r", raw=raw))
    assert "refs(unc).p" in str(e.value) and "\n" not in str(e.value)


def test_missing_pickle_lists_the_ones_present(tmp_path):
    root = make_root(tmp_path / "refcoco", pickles=("refs(google).p",))
    with pytest.raises(ConvertError, match=r"refs\(unc\)\.p.*present in .*refs\(google\)\.p"):
        convert("refcoco", root)
    res = convert("refcoco", root, split_by="google")
    assert res.counts["expression"]["out"] == 6


def test_refcocog_defaults_to_umd_and_split_by_is_checked(tmp_path):
    root = make_root(tmp_path / "refcocog", pickles=("refs(umd).p", "refs(google).p"))
    assert convert("refcocog", root).counts["expression"]["out"] == 6
    with pytest.raises(ConvertError, match="--split-by"):
        convert("refcocog", root, split_by="../x")


def test_parent_root_and_image_folder_defaults(tmp_path):
    make_root(tmp_path / "refer" / "refcoco", images_dir=None)
    write_images(tmp_path / "train2014", [im["file_name"] for im in IMAGES])
    res = convert("refcoco", tmp_path / "refer", images=tmp_path / "train2014")  # <root>/<dataset>/ layout
    assert res.counts["image"] == {"in": 3, "out": 3, "rejected": 0}
    # no --images and no <root>/images: the root itself holds the images
    flat = make_root(tmp_path / "flat", images_dir=".")
    assert convert("refcoco", flat).images.column("image_root").to_pylist()[0] == str(flat)


def test_missing_image_files_are_rejected_and_take_their_expressions(tmp_path):
    root = make_root(tmp_path / "r", images_dir=None)
    res = convert("refcoco", root, images=tmp_path / "nowhere")
    balanced(res)
    assert res.by_reason["image"] == {"missing_image": 3}
    assert res.samples.num_rows == 0
    assert res.by_reason["expression"]["object_rejected"] == 6


def test_ann_names_the_pickle_directly(tmp_path):
    root = make_root(tmp_path / "r", pickles=("my_refs.p",))
    res = convert("refcoco", ann=root / "my_refs.p")
    assert res.counts["expression"]["out"] == 6
    assert set(res.rejects.column("source").to_pylist()) >= {"my_refs.p"}


def test_skipped_refs_are_reported_as_notes(tmp_path):
    refs = REFS + [ref(8, 301, 3, "testAB", [])]
    res = convert("refcoco", make_root(tmp_path / "r", refs=refs), split="testA")
    assert res.notes["refs of other splits than testA (not converted)"] == 4
    assert convert("refcoco", make_root(tmp_path / "s", refs=refs)).notes["refs without sentences"] == 1
