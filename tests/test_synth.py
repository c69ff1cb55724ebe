"""The embedded sample data: reproducible bytes, truthful latent factors, parseable source formats."""

from __future__ import annotations

import io
import json
import pickle
import pickletools
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from PIL import Image

from curate.convert import coco, convert, core
from pipelines import synth
from pipelines.synth import common
from pipelines.synth.__main__ import main
from pipelines.synth.refexp import LOCATION, describe
from pipelines.synth.scene import Conditions, SceneObject, scene

SMALL = {"refer": 6, "coda": 4, "bdd_train": 6, "bdd_val": 3, "cctsdb": 3}
LOCATION_WORDS = {"left", "right", "middle", "center", "closest", "farthest", "distant", "second", "side"}


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "sample"
    synth.write_all(out)
    return out


@pytest.fixture(scope="module")
def latent(sample) -> pl.DataFrame:
    return pl.read_parquet(sample / "latent.parquet")


class NoGlobals(pickle.Unpickler):
    """Admits builtin containers and scalars only: any class lookup fails."""

    def find_class(self, module, name):
        raise pickle.UnpicklingError(f"global {module}.{name} refused")


def load_refs(path: Path) -> list[dict]:
    data = path.read_bytes()
    ops = {op.name for op, _, _ in pickletools.genops(data)}
    assert not ops & {"GLOBAL", "STACK_GLOBAL", "REDUCE", "BUILD", "INST", "OBJ", "NEWOBJ"}, ops
    assert data[:2] == b"\x80\x02"  # protocol 2
    return NoGlobals(io.BytesIO(data)).load()


# ----------------------------------------------------------------------------------------------
# reproducibility and the write protocol


def test_seed_0_reproduces_the_recorded_bytes(sample):
    rec = synth.recorded_hashes()
    assert {k: rec[k] for k in synth.params()} == synth.params()
    got = synth.file_hashes(sample)
    diff = sorted(k for k in set(got) | set(rec["files"]) if got.get(k) != rec["files"].get(k))
    assert not diff, f"{len(diff)} files differ from pipelines/synth_hashes.json, e.g. {diff[:5]}"
    assert any(k.endswith(".jpg") for k in got) and any(k.endswith(".png") for k in got)  # images too


def test_two_runs_give_identical_bytes_and_a_rerun_is_a_no_op(sample, tmp_path):
    again = tmp_path / "again"
    synth.write_all(again)
    assert synth.file_hashes(again) == synth.file_hashes(sample)
    marker = again / synth.MARKER
    before = marker.stat().st_mtime_ns
    (again / "coda" / "val" / "annotations.json").write_text("{}")  # not rechecked: the marker decides
    synth.write_all(again)
    assert marker.stat().st_mtime_ns == before
    assert (again / "coda" / "val" / "annotations.json").read_text() == "{}"


def test_changed_parameters_replace_the_folder_atomically(tmp_path):
    out = tmp_path / "s"
    synth.write_all(out, **SMALL)
    first = synth.file_hashes(out)
    synth.write_all(out, seed=1, **SMALL)
    second = synth.file_hashes(out)
    assert json.loads((out / synth.MARKER).read_text())["seed"] == 1
    assert len(first) == len(second) and first != second  # file names (ids) depend on the seed too
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]  # no temp or old folders left


def test_each_image_has_its_own_stream_so_sizes_do_not_shift_earlier_images(sample, tmp_path):
    synth.write_all(tmp_path / "s", **SMALL)
    small = synth.file_hashes(tmp_path / "s")
    full = synth.file_hashes(sample)
    for rel in ("coda/val/images/0001.jpg", "cctsdb/images/00000.png", "cctsdb/XML/00002.xml"):
        assert small[rel] == full[rel]


def test_refuses_a_folder_it_did_not_write(tmp_path):
    (tmp_path / "mine.txt").write_text("keep me")
    with pytest.raises(synth.SynthError, match="refusing"):
        synth.write_all(tmp_path, **SMALL)
    assert (tmp_path / "mine.txt").read_text() == "keep me"
    with pytest.raises(synth.SynthError, match="unknown size"):
        synth.write_all(tmp_path / "x", bdd=3)


def test_returned_entries_name_every_dataset_and_existing_paths(sample):
    ents = synth.write_all(sample)
    names = {"refcoco", "refcoco+", "refcocog", "coda", "bdd100k", "cctsdb", "vlmr1-jsonl", "lmms-parquet"}
    assert {e["dataset"] for e in ents.values()} == names
    for e in ents.values():
        for key in ("root", "ann", "images"):
            if key in e:
                assert Path(e[key]).exists(), e
    assert synth.command(ents["refcoco"]).startswith("curate convert refcoco --root ")
    assert "--split-by unc" in synth.command(ents["refcoco"])


def test_cli_entry_writes_and_prints_commands(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(synth, "DEFAULT_SIZES", {**SMALL})
    assert main([str(tmp_path / "o")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 9 and all(line.startswith("curate convert ") for line in lines)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "f").write_text("x")
    assert main([str(tmp_path / "junk")]) == 1
    assert "refusing" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# latent factors agree with what was drawn and written


def test_latent_schema_and_factor_ranges(latent):
    assert latent.to_arrow().schema.names == synth.LATENT.names
    assert latent["occlusion"].is_between(0.0, 1.0).all()
    assert latent["size"].is_between(0.0, 1.0, closed="right").all()
    assert latent["clutter"].is_between(0, 10).all()
    assert set(latent["timeofday"].unique()) == {"day", "dusk", "night"}
    assert (latent["night"] == (latent["timeofday"] == "night")).all()
    assert latent["occlusion"].max() > 0.3 and latent["truncated"].any() and (latent["fog"] > 0).any()
    assert latent["rain"].any() and latent["night"].any()


def test_truncated_iff_the_true_box_touches_the_border_and_size_is_its_area_share(latent):
    for r in latent.iter_rows(named=True):
        x1, y1, x2, y2 = r["orig_bbox"]
        w, h = r["width"], r["height"]
        assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h
        touches = x1 <= 0 or y1 <= 0 or x2 >= w or y2 >= h
        assert r["truncated"] == touches, r
        assert (r["truncation"] > 0) == r["truncated"]
        assert r["size"] == pytest.approx((x2 - x1) * (y2 - y1) / (w * h), abs=1e-6)


def test_written_boxes_match_the_truth_except_noise_and_traps(latent):
    clean = latent.filter(~pl.col("corrupted") & pl.col("trap").is_null())
    err = np.abs(np.array(clean["bbox"].to_list()) - np.array(clean["orig_bbox"].to_list())).max(axis=1)
    # annotator jitter: 0.3 px (BDD), 0.45 px (refer, 2 decimals), + 0.5 rounding to VLM-R1's integers
    tol = {"bdd100k": 0.301, "vlmr1-jsonl": 0.951, "coda": 0.0, "cctsdb": 0.0}
    limit = np.array([tol.get(d, 0.456) for d in clean["dataset"]])
    assert (err <= limit).all()
    noisy = latent.filter(pl.col("corrupted"))
    assert set(noisy["split"].unique()) == {"train"}
    for r in noisy.iter_rows(named=True):
        assert (
            (r["category"] != r["orig_category"]) if r["noise"] == "swap" else (r["bbox"] != r["orig_bbox"])
        )


def test_noise_share_is_exact_per_train_dataset(latent):
    train = latent.filter((pl.col("split") == "train") & pl.col("trap").is_null())
    for ds, g in train.group_by("dataset"):
        n = g.height
        k = g["corrupted"].sum()
        assert k == pytest.approx(0.05 * n, abs=1.0), (ds, k, n)
    assert latent.filter(pl.col("split") != "train")["corrupted"].sum() == 0


def test_occlusion_comes_from_nearer_objects_in_drawing_order():
    rng = common.rng_for(7, 99)
    seen_occluded = 0
    for _ in range(30):
        sc = scene(rng, conditions=Conditions(clutter=0), n_objects=(4, 9))
        for o in sc.objects:
            assert 0.0 <= o.occlusion < 1.0
            if o.occlusion > 0:
                seen_occluded += 1
                nearer = [
                    q for q in sc.objects if q is not o and q.depth >= o.depth and _overlap(q.bbox, o.bbox)
                ]
                assert nearer, o
    assert seen_occluded > 5
    lone = scene(common.rng_for(3, 1), conditions=Conditions(), n_objects=(1, 1), p_truncate=0.0)
    assert [o.occlusion for o in lone.objects] == [0.0] and not lone.objects[0].truncated


def _overlap(a, b) -> bool:
    return min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1])


def test_object_pixels_are_drawn_where_the_box_says(sample, latent):
    # the box edges are tight: every true box has drawn pixels differing from the empty road/sky around it
    r = latent.filter((pl.col("dataset") == "cctsdb") & ~pl.col("corrupted")).row(0, named=True)
    img = np.asarray(Image.open(sample / r["image"]).convert("RGB")).astype(int)
    x1, y1, x2, y2 = (int(v) for v in r["orig_bbox"])
    assert img[y1:y2, x1:x2].std() > 10  # a sign: several colours


# ----------------------------------------------------------------------------------------------
# expressions


def _obj(kind, x1, x2, colour, depth=150.0, y1=100.0, y2=150.0, size=None):
    box = (x1, y1, x2, y2)
    area = (x2 - x1) * (y2 - y1) / (320 * 180)
    return SceneObject(kind, box, box, depth, colour, 0.0, False, 0.0, size or area, 100)


def test_expressions_single_out_their_target():
    objs = [_obj("car", 20, 80, "red"), _obj("car", 200, 260, "blue"), _obj("truck", 120, 180, "white")]
    rng = common.rng_for(0, 5)
    for style in ("refcoco", "refcoco+", "refcocog"):
        for e in describe(rng, objs, 0, 320, 180, style=style, k=4):
            # "car" alone is ambiguous; every sentence must carry a distinguishing word
            assert "red" in e.tokens or "left" in e.tokens or e.complexity >= 2, e
            assert e.complexity >= 1
        truck = describe(rng, objs, 2, 320, 180, style=style, k=1)[0]
        assert truck.complexity >= 0 and any(t in truck.tokens for t in ("truck", "lorry"))
    twins = [_obj("car", 20, 80, "red"), _obj("car", 100, 160, "red")]
    assert describe(rng, twins, 0, 320, 180, style="refcoco+", k=3) == []  # no location words allowed
    assert describe(rng, twins, 0, 320, 180, style="refcoco", k=3)  # "the car on the left"


def test_refcoco_plus_has_no_location_words(sample):
    for r in load_refs(sample / "refer" / "refcoco+" / "refs(unc).p"):
        for s in r["sentences"]:
            assert not set(s["tokens"]) & LOCATION_WORDS, s
    assert "hpos" in LOCATION


# ----------------------------------------------------------------------------------------------
# each source format parses with the stdlib / pyarrow and shows its documented traps


def test_refer_layout(sample, latent):
    root = sample / "refer"
    for name, split_bys, splits in (
        (
            "refcoco",
            ("unc", "google"),
            {"unc": {"train", "val", "testA", "testB"}, "google": {"train", "val", "test"}},
        ),
        ("refcoco+", ("unc",), {"unc": {"train", "val", "testA", "testB"}}),
        ("refcocog", ("umd", "google"), {"umd": {"train", "val", "test"}, "google": {"train", "val"}}),
    ):
        inst = json.loads((root / name / "instances.json").read_text())
        anns = {a["id"]: a for a in inst["annotations"]}
        images = {im["id"]: im for im in inst["images"]}
        cats = {c["id"]: c["name"] for c in inst["categories"]}
        for im in images.values():
            assert (sample / "coco" / "train2014" / im["file_name"]).is_file()
            assert im["file_name"].startswith("COCO_train2014_") and len(im["file_name"]) == 31
        for sb in split_bys:
            refs = load_refs(root / name / f"refs({sb}).p")
            assert {r["split"] for r in refs} == splits[sb]
            for r in refs:
                assert set(r) == {
                    "ref_id",
                    "ann_id",
                    "image_id",
                    "category_id",
                    "split",
                    "sent_ids",
                    "file_name",
                    "sentences",
                }
                a = anns[r["ann_id"]]
                assert a["image_id"] == r["image_id"] and a["category_id"] == r["category_id"]
                real = images[r["image_id"]]["file_name"]
                assert r["file_name"] == f"{real[:-4]}_{r['ann_id']}.jpg"
                assert not (sample / "coco" / "train2014" / r["file_name"]).exists()
                assert r["sent_ids"] == [s["sent_id"] for s in r["sentences"]]
                for s in r["sentences"]:
                    assert s["tokens"] == s["sent"].split() and s["sent"] == s["sent"].lower()
                if r["split"] == "testA":
                    assert cats[r["category_id"]] == "person"
                if r["split"] == "testB":
                    assert cats[r["category_id"]] != "person"
        rows = latent.filter(pl.col("dataset") == name)
        assert rows.height == len(anns)
        assert rows.filter(pl.col("ref_id").is_not_null()).height == len(refs)
    refs = load_refs(root / "refcoco" / "refs(unc).p")
    non_ascii = [s["raw"] for r in refs for s in r["sentences"] if not s["raw"].isascii()]
    assert len(non_ascii) >= 2
    assert any(s["raw"] != s["sent"] for r in refs for s in r["sentences"])  # raw vs normalised
    comp = latent.filter(pl.col("dataset") == "refcoco")["expr_complexity"].explode().drop_nulls()
    assert comp.min() == 0 and comp.max() >= 3


def test_coda_layout_and_traps(sample):
    root = sample / "coda" / "val"
    coco = json.loads((root / "annotations.json").read_text())
    cats = {c["id"]: c for c in coco["categories"]}
    assert cats[29]["name"] == "suitcace" and {1, 7, 24, 27, 28, 43} <= set(cats)
    size = {}
    for im in coco["images"]:
        assert im["period"] in ("day", "night") and im["weather"] in ("sunny", "cloudy", "rainy")
        with Image.open(root / "images" / im["file_name"]) as f:
            assert f.size == (im["width"], im["height"])
        assert len(im["file_name"]) == 8
        size[im["id"]] = (im["width"], im["height"])
    crowd = [a["iscrowd"] for a in coco["annotations"]]
    assert False in crowd and any(c is False for c in crowd) and any(c == 0 and c is not False for c in crowd)
    assert all(isinstance(a["corner_case"], bool) for a in coco["annotations"])
    assert all(all(isinstance(v, int) for v in a["bbox"]) for a in coco["annotations"])
    past = [a for a in coco["annotations"] if a["bbox"][1] + a["bbox"][3] > size[a["image_id"]][1]]
    assert any(a["bbox"][1] + a["bbox"][3] == size[a["image_id"]][0] for a in past)  # y + h = image width
    assert any(a["bbox"][0] + a["bbox"][2] > size[a["image_id"]][0] for a in coco["annotations"])
    assert any(min(a["bbox"][2:]) < 4 for a in coco["annotations"])


def test_coda_converts_with_the_project_reader(sample, latent):
    col = coco.read_coda(sample / "coda" / "val", None, None)
    res = core.build(col, core.ConvertOptions(), detection=True)
    kept = {r["source_id"]: r for r in res.objects.to_pylist()}
    rejected = {r["record_key"]: r["reason"] for r in res.rejects.to_pylist()}
    rows = latent.filter(pl.col("dataset") == "coda")
    assert res.counts["object"]["in"] == rows.height
    for r in rows.iter_rows(named=True):
        if r["trap"] == "height_past_image":
            assert rejected[r["source_id"]] == "out_of_image"
        elif r["trap"] == "past_border":
            x1, y1, x2, y2 = r["bbox"]
            assert kept[r["source_id"]]["clipped"] and kept[r["source_id"]]["bbox"] == [
                x1,
                y1,
                r["width"],
                y2,
            ]
        else:
            assert kept[r["source_id"]]["bbox"] == r["bbox"]
            assert kept[r["source_id"]]["category"] == r["category"].replace("suitcace", "suitcase")


def test_bdd100k_layouts_and_traps(sample):
    labels = sample / "bdd100k" / "labels"
    old = json.loads((labels / "bdd100k_labels_images_val.json").read_text())
    new = json.loads((labels / "det_20" / "det_train.json").read_text())
    values = {
        "weather": {"rainy", "snowy", "clear", "overcast", "undefined", "partly cloudy", "foggy"},
        "scene": {
            "tunnel",
            "residential",
            "parking lot",
            "undefined",
            "city street",
            "gas stations",
            "highway",
        },
        "timeofday": {"daytime", "night", "dawn/dusk", "undefined"},
    }
    for frames, split in ((old, "val"), (new, "train")):
        for f in frames:
            assert set(f) <= {"name", "attributes", "timestamp", "labels"}  # no width/height
            assert all(f["attributes"][k] in v for k, v in values.items())
            assert (sample / "bdd100k" / "images" / "100k" / split / f["name"]).is_file()
    old_labels = [lb for f in old for lb in f["labels"]]
    assert all(isinstance(lb["id"], int) for lb in old_labels)
    assert {"person", "bike", "motor", "rider", "car", "traffic light"} <= {
        lb["category"] for lb in old_labels
    }
    lanes = [lb for lb in old_labels if lb["category"] == "lane"]
    assert lanes and all("poly2d" in lb and "box2d" not in lb for lb in lanes)
    new_labels = [lb for f in new for lb in f.get("labels", [])]
    assert all(isinstance(lb["id"], str) for lb in new_labels)
    names = {lb["category"] for lb in new_labels}
    assert "other vehicle" in names and not names & {"person", "bike", "motor"}
    assert sum("labels" not in f for f in new) == 1
    assert sum("Occluded" in lb["attributes"] for lb in new_labels) == 1
    assert sum(lb["box2d"]["x1"] == lb["box2d"]["x2"] for lb in new_labels) == 1


def test_cctsdb_voc(sample, latent):
    root = sample / "cctsdb"
    names = []
    for xml in sorted((root / "XML").glob("*.xml")):
        ann = ET.parse(xml).getroot()
        w, h = int(ann.findtext("size/width")), int(ann.findtext("size/height"))
        with Image.open(root / "images" / ann.findtext("filename")) as f:
            assert f.size == (w, h)
        for ob in ann.iter("object"):
            names.append(ob.findtext("name"))
            b = [int(ob.findtext(f"bndbox/{k}")) for k in ("xmin", "ymin", "xmax", "ymax")]
            assert 1 <= b[0] <= b[2] <= w and 1 <= b[1] <= b[3] <= h  # 1-based, inclusive
    assert "mandatoty" in names and "Warning " in names
    assert {n.strip().lower() for n in names} == {"mandatory", "prohibitory", "warning", "mandatoty"}
    assert len(names) == latent.filter(pl.col("dataset") == "cctsdb").height


def test_png_is_decodable_and_matches_the_rendered_pixels():
    sc = scene(common.rng_for(0, 42))
    img = Image.open(io.BytesIO(common.png_bytes(sc.image)))
    assert img.size == sc.image.size and np.array_equal(np.asarray(img), np.asarray(sc.image))


def test_exchange_formats(sample, latent):
    inst = json.loads((sample / "refer" / "refcoco" / "instances.json").read_text())
    anns = {a["id"]: a for a in inst["annotations"]}
    refs = {r["ref_id"]: r for r in load_refs(sample / "refer" / "refcoco" / "refs(unc).p")}
    val_sents = {s["sent_id"]: (r, s) for r in refs.values() if r["split"] == "val" for s in r["sentences"]}
    lines = (sample / "vlmr1" / "rec_val.jsonl").read_text(encoding="utf-8").splitlines()
    assert len(lines) == len(val_sents)
    for line in lines:
        d = json.loads(line)
        assert set(d) == {"id", "image", "conversations"}
        assert (sample / "coco" / "train2014" / d["image"]).is_file()  # relative to --images
        human, gpt = d["conversations"]
        assert human["from"] == "human" and human["value"].startswith("<image>")
        r, s = val_sents[d["id"]]
        assert s["sent"] in human["value"]
        box = json.loads(gpt["value"])
        x, y, bw, bh = anns[r["ann_id"]]["bbox"]
        assert all(isinstance(v, int) for v in box) and np.allclose(
            box, [x, y, x + bw, y + bh], atol=0.5 + 1e-9
        )
    t = pq.read_table(sample / "lmms" / "val-00000-of-00001.parquet")
    assert t.schema.names == [
        "question_id",
        "image",
        "question",
        "answer",
        "segmentation",
        "bbox",
        "iscrowd",
        "file_name",
    ]
    assert str(t.schema.field("iscrowd").type) == "int8"
    val_refs = [r for r in refs.values() if r["split"] == "val"]
    assert t.num_rows == len(val_refs)
    for row, r in zip(t.to_pylist(), val_refs, strict=True):
        assert row["answer"] == [s["sent"] for s in r["sentences"]]
        assert row["bbox"] == anns[r["ann_id"]]["bbox"] and len(row["segmentation"]) == 8
        with Image.open(io.BytesIO(row["image"]["bytes"])) as im:
            assert im.size == (256, 192)
        assert row["file_name"] == inst_name(inst, r["image_id"])
    assert latent.filter(pl.col("dataset") == "vlmr1-jsonl").height == len(lines)


def inst_name(inst, image_id) -> str:
    return next(im["file_name"] for im in inst["images"] if im["id"] == image_id)


# ----------------------------------------------------------------------------------------------
# the project's readers: every clean latent box comes out of `convert`


@pytest.mark.parametrize("name", list(synth.entries(Path("."))))
def test_convert_recovers_every_clean_box(sample, latent, name, tmp_path):
    entry = synth.entries(sample)[name]
    res = convert(**entry, extra={"workspace_images": tmp_path / "img"})
    split = entry.get("split")
    rows = latent.filter(
        (pl.col("dataset") == entry["dataset"]) & pl.col("trap").is_null() & ~pl.col("corrupted")
    )
    if split:
        rows = rows.filter(pl.col("split") == split)
    if entry["dataset"].startswith("refcoco"):
        rows = rows.filter(pl.col("ref_id").is_not_null())
    boxes = np.array(res.objects.column("bbox").to_pylist()).reshape(-1, 4)
    for r in rows.iter_rows(named=True):
        # 1 px covers each reader's choice of inclusive/exclusive edge convention
        assert (np.abs(boxes - np.array(r["bbox"])).max(axis=1) <= 1.01).any(), (
            name,
            r["source_id"],
            r["bbox"],
        )
