"""`curate convert` as a user meets it (issue 28): conversions have names and never replace each
other's rows unsaid, ``convert_runs`` is a history, a file's declared categories are known, a
``--category-map`` renames or drops classes for every reader, and a conversion that keeps nothing
useful says why and what to do.

Inputs are the published files of ``../shared/data/real`` (PROVENANCE.md); what each must give is
read from the file itself (json, ElementTree), never from the converter.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import duckdb
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from core.samples import select_samples
from curate.cli import app
from curate.convert import default_name

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
pytestmark = pytest.mark.skipif(
    not REAL.is_dir(),
    reason=f"{REAL} is absent (the real annotation files sit beside the checkout in CI; .ci/run requires them)",
)
BDD_COCO = REAL / "coco/bdd100k_cocoformat_track_sample_annotations.json"
MMYOLO = REAL / "coco/mmyolo_coco_sample.json"
KITTI = REAL / "scalabel/kitti_detection_frames_wrapper.json"
VOC2007 = REAL / "voc/mmyolo_VOC2007"
CCTSDB_TXT = REAL / "cctsdb/groundtruth0000-9999_first74lines.txt"
runner = CliRunner()


def cli(*args, ws: Path):
    res = runner.invoke(app, ["convert", *map(str, args), "-w", str(ws)])
    assert "Traceback" not in res.output, res.output
    return res


def ok(*args, ws: Path):
    res = cli(*args, ws=ws)
    assert res.exit_code == 0, res.output + res.stderr
    return res.output


def one_line_error(res, *needles: str) -> str:
    assert res.exit_code != 0, res.output
    err = res.stderr.strip()
    assert err.startswith("error:") and "\n" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


def db(ws: Path, sql: str, params=None) -> list[tuple]:
    con = duckdb.connect(str(ws / "curate.duckdb"), read_only=True)
    try:
        return con.execute(sql, params or []).fetchall()
    finally:
        con.close()


def n_rows(ws: Path, dataset: str) -> dict[str, int]:
    return {
        t: db(ws, f"SELECT count(*) FROM {t} WHERE dataset = ?", [dataset])[0][0]
        for t in ("images", "objects", "samples", "rejects")
    }


def coco(path: Path) -> dict:
    return json.loads(path.read_text())


def voc_classes(root: Path) -> Counter:
    return Counter(
        o.findtext("name")
        for x in sorted((root / "Annotations").glob("*.xml"))
        for o in ET.parse(x).iter("object")
    )


# ----------------------------------------------------------------------------------------------
# 2. names: two COCO files never replace each other's rows; re-runs replace their own, saying so


def test_two_coco_files_land_under_their_own_names_and_both_stay(tmp_path):
    ws = tmp_path / "ws"
    ok("coda", "--ann", BDD_COCO, "--no-check-images", ws=ws)
    first = n_rows(ws, "bdd100k_cocoformat_track_sample_annotations")
    assert first["images"] == len(coco(BDD_COCO)["images"]) and first["samples"] > 0
    out = ok("coda", "--ann", MMYOLO, "--no-check-images", ws=ws)
    assert "mmyolo_coco_sample" in out and "replaced" not in out
    # the earlier conversion is untouched, the new one sits beside it
    assert n_rows(ws, "bdd100k_cocoformat_track_sample_annotations") == first
    assert n_rows(ws, "mmyolo_coco_sample")["images"] == len(coco(MMYOLO)["images"])
    runs = db(ws, "SELECT DISTINCT dataset, format, source FROM convert_runs ORDER BY 1")
    assert runs == [
        ("bdd100k_cocoformat_track_sample_annotations", "coda", BDD_COCO.name),
        ("mmyolo_coco_sample", "coda", MMYOLO.name),
    ]


def test_a_named_conversion_is_selected_like_any_dataset(tmp_path):
    """score, eval and the benchmarks read samples by dataset/split (``select_samples``)."""
    ws = tmp_path / "ws"
    color = REAL / "coco/mmyolo_color"
    ok("coda", "--root", color, "--split", "val", ws=ws)  # the CODA layout: the dataset's name
    ok("coda", "--ann", color / "annotations.json", "--split", "val", "--name", "color", ws=ws)
    con = duckdb.connect(str(ws / "curate.duckdb"), read_only=True)
    try:
        named = select_samples(con, dataset="color", split="val").to_pylist()
        plain = select_samples(con, dataset="coda", split="val").to_pylist()
    finally:
        con.close()
    assert named and len(named) == len(plain)  # the same file twice, under two names
    assert {Path(s["image_path"]).resolve() for s in named} == {(color / "images/color.jpg").resolve()}
    assert all(s["sample_id"].startswith("color:") for s in named)
    assert not {s["sample_id"] for s in named} & {s["sample_id"] for s in plain}


def test_a_rerun_replaces_its_own_rows_says_so_and_keeps_the_history(tmp_path):
    ws = tmp_path / "ws"
    ok("coda", "--ann", MMYOLO, "--no-check-images", ws=ws)
    before = n_rows(ws, "mmyolo_coco_sample")
    out = ok("coda", "--ann", MMYOLO, "--no-check-images", ws=ws)
    assert n_rows(ws, "mmyolo_coco_sample") == before  # idempotent: not doubled
    line = next(line for line in out.splitlines() if line.startswith("re-run: replaced"))
    assert f"{before['samples']} samples" in line and f"{before['images']} images" in line
    assert MMYOLO.name in line
    runs = db(
        ws,
        "SELECT started_at, replaced FROM convert_runs WHERE kind = 'image' AND dataset = ? ORDER BY started_at",
        ["mmyolo_coco_sample"],
    )
    assert len(runs) == 2 and runs[0][1] is None  # both runs kept; the latest is current
    replaced = json.loads(runs[1][1])
    assert {k: replaced[k] for k in ("samples", "images")} == {k: before[k] for k in ("samples", "images")}
    assert len(replaced["runs"]) == 1


def test_the_same_name_for_another_file_says_what_it_replaces(tmp_path):
    ws = tmp_path / "ws"
    ok("coda", "--ann", BDD_COCO, "--no-check-images", "--name", "mine", ws=ws)
    first = n_rows(ws, "mine")
    out = ok("coda", "--ann", MMYOLO, "--no-check-images", "--name", "mine", ws=ws)
    line = next(line for line in out.splitlines() if line.startswith("replaced rows of mine/all"))
    assert f"{first['samples']:,} samples" in line and f"{first['images']:,} images" in line
    assert BDD_COCO.name in line and "--name" in line
    assert n_rows(ws, "mine")["images"] == len(coco(MMYOLO)["images"])
    sources = db(ws, "SELECT source, count(*) FROM convert_runs WHERE dataset = 'mine' GROUP BY 1 ORDER BY 1")
    assert sources == [(BDD_COCO.name, 3), (MMYOLO.name, 3)]  # the replaced run's rows stay in the history


def test_a_workspace_from_before_names_converts_on(tmp_path):
    """convert_runs written without ``format`` / ``replaced`` (Parquet and DuckDB) read as null."""
    ws = tmp_path / "ws"
    ok("coda", "--ann", MMYOLO, "--no-check-images", ws=ws)
    path = ws / "parquet/mmyolo_coco_sample/convert_runs.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["format", "replaced"]), path)
    con = duckdb.connect(str(ws / "curate.duckdb"))
    con.execute("ALTER TABLE convert_runs DROP COLUMN replaced")
    con.execute("ALTER TABLE convert_runs DROP COLUMN format")
    con.close()
    out = ok("coda", "--ann", MMYOLO, "--no-check-images", ws=ws)
    assert "re-run: replaced its own earlier rows" in out
    runs = db(ws, "SELECT format FROM convert_runs WHERE kind = 'image' ORDER BY started_at")
    assert runs == [(None,), ("coda",)]


def test_splits_of_one_name_still_accumulate(tmp_path):
    ws = tmp_path / "ws"
    color = REAL / "coco/mmyolo_color"
    ok("coda", "--root", color, "--split", "val", ws=ws)
    out = ok("coda", "--root", color, "--split", "test", ws=ws)
    assert "replaced" not in out
    assert db(ws, "SELECT split, count(*) FROM images GROUP BY 1 ORDER BY 1") == [("test", 4), ("val", 4)]


@pytest.mark.parametrize(
    "dataset, ann, name",
    [
        ("coda", None, "coda"),  # --root: the dataset's own layout
        ("coda", "CODA/val/annotations.json", "coda"),  # CODA's own file name
        ("coda", "mmdet/mmyolo_coco_sample.json", "mmyolo_coco_sample"),  # any other COCO json
        ("coda", "exports/bdd100k.json", "coda-bdd100k"),  # never another format's dataset
        ("coda", "My Export (v2).json", "my_export_v2"),
        ("bdd100k", "labels/det_20/det_val.json", "bdd100k"),
        ("bdd100k", "labels/bdd100k_labels_images_train.json", "bdd100k"),
        ("bdd100k", "scalabel/kitti_detection_frames_wrapper.json", "kitti_detection_frames_wrapper"),
        ("cctsdb", "groundtruth.txt", "cctsdb"),  # CCTSDB's own formats
        ("vlmr1-jsonl", "rec_jsons_processed/refcoco_val.json", "vlmr1-jsonl"),
        ("refcoco", "refs(unc).p", "refcoco"),
    ],
)
def test_default_names(dataset, ann, name):
    assert default_name(dataset, Path(ann) if ann else None) == name


def test_a_bad_name_is_one_line(tmp_path):
    one_line_error(cli("coda", "--ann", MMYOLO, "--name", "../x", ws=tmp_path / "ws"), "--name", "../x")
    assert not (tmp_path / "ws" / "curate.duckdb").exists()


# ----------------------------------------------------------------------------------------------
# 5. categories the file declares, and --category-map for every reader


def test_scalabel_declared_categories_are_known(tmp_path):
    data = json.loads(KITTI.read_text())
    declared = {c["name"] for c in data["config"]["categories"]}
    labels = Counter(lab["category"] for f in data["frames"] for lab in f["labels"] or [])
    assert "cyclist" in declared and labels["cyclist"]
    ws = tmp_path / "ws"
    out = ok("bdd100k", "--ann", KITTI, "--no-check-images", ws=ws)
    assert "unknown_category" not in out
    got = dict(db(ws, "SELECT category, count(*) FROM objects GROUP BY 1"))
    assert got == dict(labels)  # every box kept under the file's own class names
    assert db(ws, "SELECT count(*) FROM samples WHERE category = 'cyclist'")[0][0] > 0


def test_category_map_json_renames_and_ignores_over_voc(tmp_path):
    classes = voc_classes(VOC2007)
    assert set(classes) == {"dog", "person"}
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"dog": "animal", "person": "ignore"}))
    ws = tmp_path / "ws"
    ok("cctsdb", "--root", VOC2007, "--category-map", cmap, ws=ws)
    assert db(ws, "SELECT category, count(*) FROM objects GROUP BY 1") == [("animal", classes["dog"])]
    assert db(ws, "SELECT reason, count(*) FROM rejects GROUP BY 1") == [
        ("ignored_category", classes["person"])
    ]
    assert db(ws, "SELECT DISTINCT category FROM samples") == [("animal",)]
    # in = out + rejected, and the map is recorded with the run
    for n_in, n_out, n_rej in db(ws, "SELECT n_in, n_out, n_rejected FROM convert_runs"):
        assert n_in == n_out + n_rej
    (options,) = db(ws, "SELECT DISTINCT options FROM convert_runs")[0]
    assert json.loads(options)["category_map"] == {"dog": "animal", "person": "ignore"}


def cctsdb_classes() -> Counter:
    return Counter(line.split(";")[5].strip() for line in CCTSDB_TXT.read_text().splitlines() if line.strip())


@pytest.mark.parametrize(
    "args, source, want",
    [
        # COCO: by the file's category name
        (("coda", "--ann", MMYOLO, "--no-check-images"), "car", "vehicle"),
        # Scalabel: a declared class dropped
        (("bdd100k", "--ann", KITTI, "--no-check-images"), "cyclist", "ignore"),
        # CCTSDB TXT: one of its three classes renamed
        (
            ("cctsdb", "--ann", CCTSDB_TXT, "--no-check-images", "--image-size", "1280x768"),
            "warning",
            "caution",
        ),
    ],
)
def test_category_map_csv_for_each_reader(args, source, want, tmp_path):
    cmap = tmp_path / "map.csv"
    cmap.write_text(f"source,category\n{source.upper()},{want}\n")  # names match as readers normalise them
    ws = tmp_path / "ws"
    ok(*args, "--category-map", cmap, ws=ws)
    cats = dict(db(ws, "SELECT category, count(*) FROM objects GROUP BY 1"))
    assert source not in cats
    if args[0] == "bdd100k":
        data = json.loads(KITTI.read_text())
        n = sum(lab["category"] == source for f in data["frames"] for lab in f["labels"] or [])
        assert db(ws, "SELECT count(*) FROM rejects WHERE reason = 'ignored_category'")[0][0] == n
    elif args[0] == "cctsdb":
        assert cats[want] == cctsdb_classes()[source]
    else:
        assert cats[want] > 0


@pytest.mark.parametrize(
    "name, text, needle",
    [
        ("m.json", '{"dog": ', "not valid json"),
        ("m.json", '["dog", "animal"]', "expected a json object"),
        ("m.json", '{"dog": 3}', "key 'dog': expected a category name"),
        ("m.csv", "dog,animal\nperson\n", "line 2: expected 'source,category'"),
        ("m.csv", "dog,animal,extra\n", "line 1"),
        ("m.csv", "", "empty file"),
        ("m.csv", "dog,animal\ndog,cat\n", "mapped twice"),
    ],
)
def test_a_bad_category_map_is_one_line_naming_file_and_record(name, text, needle, tmp_path):
    cmap = tmp_path / name
    cmap.write_text(text)
    ws = tmp_path / "ws"
    one_line_error(cli("cctsdb", "--root", VOC2007, "--category-map", cmap, ws=ws), str(cmap), needle)
    one_line_error(
        cli("cctsdb", "--root", VOC2007, "--category-map", tmp_path / "nope.json", ws=ws), "not found"
    )
    assert not (ws / "curate.duckdb").exists()


def test_a_map_key_that_matches_nothing_is_said(tmp_path):
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"dog": "animal", "dgo": "animal"}))
    out = ok("cctsdb", "--root", VOC2007, "--category-map", cmap, ws=tmp_path / "ws")
    assert "--category-map: no box has the category dgo" in out


# ----------------------------------------------------------------------------------------------
# 6. a conversion that keeps nothing useful says so


def test_voc_with_only_unknown_classes_names_them_and_says_there_are_no_samples(tmp_path):
    classes = voc_classes(VOC2007)
    out = ok("cctsdb", "--root", VOC2007, ws=tmp_path / "ws")
    line = next(line for line in out.splitlines() if line.startswith("unknown categories"))
    for name, n in classes.items():
        assert f"{name} ({n})" in line
    (hint,) = [line for line in out.splitlines() if line.startswith("no samples")]
    assert "--category-map" in hint and all(name in hint for name in classes)


@pytest.mark.parametrize("reader", ["coda", "bdd100k"])
def test_every_reader_names_its_unknown_categories(reader, tmp_path):
    if reader == "coda":  # an annotation whose category id the file does not declare
        d = coco(MMYOLO)
        ids = {c["id"] for c in d["categories"]}
        want = Counter(str(a["category_id"]) for a in d["annotations"] if a["category_id"] not in ids)
        args = ("coda", "--ann", MMYOLO, "--no-check-images")
    else:  # the KITTI file without its config.categories: cyclist is no det_20 class
        data = json.loads(KITTI.read_text())
        data["config"]["categories"] = None
        ann = tmp_path / "kitti.json"
        ann.write_text(json.dumps(data))
        want = Counter(
            lab["category"]
            for f in data["frames"]
            for lab in f["labels"] or []
            if lab["category"] == "cyclist"
        )
        args = ("bdd100k", "--ann", ann, "--no-check-images")
    out = ok(*args, ws=tmp_path / "ws")
    (line,) = [line for line in out.splitlines() if line.startswith("unknown categories")]
    assert line == "unknown categories (rejected): " + ", ".join(f"{c} ({n})" for c, n in want.items())
    assert not [line for line in out.splitlines() if line.startswith("no samples")]  # others were kept


def test_no_templated_keeps_the_ground_samples(tmp_path):
    # --no-templated drops the templated rec samples only: the ground samples are those of a run
    # without it (it used to drop every sample of a detection file)
    query = "SELECT task, expr_source, count(*) FROM samples GROUP BY ALL ORDER BY ALL"
    ok("coda", "--ann", MMYOLO, "--no-check-images", ws=tmp_path / "a")
    ok("coda", "--ann", MMYOLO, "--no-check-images", "--no-templated", ws=tmp_path / "b")
    full, plain = db(tmp_path / "a", query), db(tmp_path / "b", query)
    assert ("rec", "template") in {(t, e) for t, e, _ in full}
    assert plain == [r for r in full if r[0] == "ground"] and plain[0][2] > 0
