"""Hostile files: code-running pickles, paths out of the root, entity bombs, models with remote code.

Every check runs the real CLI on a copy of the synthetic sample data with one hostile piece in it.
A payload's side effect is a marker file; the marker must not exist afterwards (and, for each
payload kind, a guard test shows that the unsafe way really would create it).
"""

from __future__ import annotations

import builtins
import json
import os
import pickle
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import data_schemas as ds
from core.models.backend import load_backend
from core.models.protocol import BackendError
from curate.safe_pickle import safe_load

from .helpers import assert_one_line_error, convert_counts, curate, db, entries, entry_args, train

# ----------------------------------------------------------------------------------------------
# pickles: refs(unc).p replaced by a payload hidden inside ordinary refs


class _System:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _Eval:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (builtins.eval, (f"open({str(self.marker)!r}, 'w')",))


class _Exec(_Eval):
    def __reduce__(self):
        return (builtins.exec, (f"open({str(self.marker)!r}, 'w').close()",))


class _Popen(_System):
    def __reduce__(self):
        return (subprocess.Popen, (["touch", str(self.marker)],))


class _Open(_System):
    def __reduce__(self):
        return (builtins.open, (str(self.marker), "w"))


class _Object(_System):
    """A plain class instance: unpickling imports this module and builds the object."""

    def __reduce__(self):
        return (_Object, (self.marker,))


def nested_reduce(marker: Path) -> bytes:
    """getattr(__import__('os'), 'system')('touch M'): a REDUCE whose callable is another REDUCE."""
    return (
        b"cbuiltins\ngetattr\n(cbuiltins\n__import__\n(S'os'\ntRS'system'\ntR"
        + f"(S'touch {marker}'\ntR.".encode()
    )


def hidden(payload, protocol: int) -> bytes:
    return pickle.dumps([{"ref_id": 1, "sentences": [{"sent": payload, "sent_id": 1}]}], protocol=protocol)


PICKLES: dict[str, Callable[[Path], bytes]] = {
    "os.system p2": lambda m: hidden(_System(m), 2),
    "os.system p5": lambda m: hidden(_System(m), 5),
    "builtins.eval p0": lambda m: hidden(_Eval(m), 0),
    "builtins.eval p4": lambda m: hidden(_Eval(m), 4),
    "builtins.exec p2": lambda m: hidden(_Exec(m), 2),
    "subprocess.Popen p2": lambda m: hidden(_Popen(m), 2),
    "builtins.open p1": lambda m: hidden(_Open(m), 1),
    "class instance p2": lambda m: hidden(_Object(m), 2),
    "nested reduce p0": nested_reduce,
    "INST opcode": lambda m: f"(S'touch {m}'\nios\nsystem\n.".encode(),
    "STACK_GLOBAL opcode": lambda m: b"\x80\x04\x8c\x02os\x8c\x06system\x93.",
}


@pytest.mark.parametrize("name", PICKLES)
def test_code_running_pickle_is_refused_unrun_by_convert(name, data, tmp_path):
    marker = tmp_path / "pwned"
    e = entries(data)["refcoco"]
    (e["root"] / "refs(unc).p").write_bytes(PICKLES[name](marker))
    res = curate("convert", *entry_args(e), "-w", tmp_path / "ws")
    assert_one_line_error(res, "refs(unc).p", "refers to the global")
    assert not marker.exists()
    assert not (tmp_path / "ws" / "parquet").exists()


@pytest.mark.parametrize(
    "name", ["os.system p2", "builtins.eval p4", "nested reduce p0", "class instance p2"]
)
def test_guard_the_payload_runs_when_loaded_unsafely(name, tmp_path):
    marker = tmp_path / "pwned"
    pickle.loads(PICKLES[name](marker))  # what pickle.load would do with the refs file
    assert marker.exists() or name == "class instance p2"  # that one only builds the object


def test_the_safe_loader_reads_the_real_refs(synth_data):
    refs = safe_load(entries(synth_data)["refcoco"]["root"] / "refs(unc).p")
    assert isinstance(refs, list) and refs and {"ref_id", "ann_id", "sentences"} <= set(refs[0])


# ----------------------------------------------------------------------------------------------
# paths out of the root: every one is rejected as path_escape, nothing outside is read or written


@dataclass(frozen=True)
class Escape:
    entry: str
    what: str
    plant: Callable[[Path, dict, Path], None]  # (data root, entry, a real image outside the root)


def _coda_name(name_of: Callable[[Path, dict, Path], str]):
    def plant(root: Path, e: dict, outside: Path):
        p = e["root"] / "annotations.json"
        d = json.loads(p.read_text())
        d["images"][0]["file_name"] = name_of(root, e, outside)
        p.write_text(json.dumps(d))

    return plant


def _coda_symlink(root: Path, e: dict, outside: Path):
    d = json.loads((e["root"] / "annotations.json").read_text())
    img = e["root"] / "images" / d["images"][0]["file_name"]
    img.unlink()
    img.symlink_to(outside)


def _coda_symlinked_folder(root: Path, e: dict, outside: Path):
    (e["root"] / "images" / "sub").symlink_to(outside.parent, target_is_directory=True)
    _coda_name(lambda r, e, o: f"sub/{o.name}")(root, e, outside)


def _refer_name(root: Path, e: dict, outside: Path):
    ref = safe_load(e["root"] / "refs(unc).p")[0]
    p = e["root"] / "instances.json"
    d = json.loads(p.read_text())
    next(i for i in d["images"] if i["id"] == ref["image_id"])["file_name"] = os.path.relpath(
        outside, e["images"]
    )
    p.write_text(json.dumps(d))


def _bdd_name(root: Path, e: dict, outside: Path):
    d = json.loads(e["ann"].read_text())
    d[0]["name"] = os.path.relpath(outside, e["images"])
    e["ann"].write_text(json.dumps(d))


def _cct_name(root: Path, e: dict, outside: Path):
    p = sorted((e["root"] / "XML").glob("*.xml"))[0]
    text = p.read_text()
    start, end = text.index("<filename>") + 10, text.index("</filename>")
    p.write_text(text[:start] + os.path.relpath(outside, e["root"] / "images") + text[end:])


def _cct_symlink(root: Path, e: dict, outside: Path):
    img = sorted((e["root"] / "images").glob("*.png"))[0]
    img.unlink()
    img.symlink_to(outside)


def _vl_name(name_of: Callable[[Path, dict, Path], str]):
    def plant(root: Path, e: dict, outside: Path):
        lines = e["ann"].read_text().splitlines()
        rec = json.loads(lines[0])
        rec["image"] = name_of(root, e, outside)
        e["ann"].write_text("\n".join([json.dumps(rec), *lines[1:]]) + "\n")

    return plant


ESCAPES = [
    Escape("coda", "dot-dot name", _coda_name(lambda r, e, o: os.path.relpath(o, e["root"] / "images"))),
    Escape("coda", "absolute name", _coda_name(lambda r, e, o: str(o))),
    Escape("coda", "symlink out of the root", _coda_symlink),
    Escape("coda", "symlinked folder out of the root", _coda_symlinked_folder),
    Escape("coda", "Windows drive name", _coda_name(lambda r, e, o: "C:\\Windows\\x.jpg")),
    Escape("coda", "backslash dot-dot name", _coda_name(lambda r, e, o: "..\\..\\x.jpg")),
    Escape("coda", "NUL byte in the name", _coda_name(lambda r, e, o: "0001.jpg\x00../../x")),
    Escape("refcoco", "dot-dot name in instances.json", _refer_name),
    Escape("bdd100k-train", "dot-dot frame name", _bdd_name),
    Escape("cctsdb", "dot-dot XML filename", _cct_name),
    Escape("cctsdb", "symlink out of the image root", _cct_symlink),
    Escape("vlmr1-jsonl", "dot-dot image path", _vl_name(lambda r, e, o: os.path.relpath(o, e["images"]))),
    Escape("vlmr1-jsonl", "absolute image path", _vl_name(lambda r, e, o: str(o))),
]


@pytest.mark.parametrize("case", ESCAPES, ids=[f"{c.entry}: {c.what}" for c in ESCAPES])
def test_path_out_of_the_root_is_rejected(case, data, tmp_path):
    outside = tmp_path / "outside" / "secret.jpg"
    outside.parent.mkdir()
    shutil.copy(next((data / "coda" / "val" / "images").glob("*.jpg")), outside)  # a real, readable image
    e = entries(data)[case.entry]
    case.plant(data, e, outside)
    ws = tmp_path / "ws"
    res = curate("convert", *entry_args(e), "-w", ws)
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    convert_counts(ws, e["dataset"])  # in = out + rejected
    assert ("image", "path_escape") in set(db(ws, "SELECT kind, reason FROM rejects"))
    names = [n for (n,) in db(ws, "SELECT file_name FROM images")]
    assert not any("secret" in n or ".." in n or n.startswith("/") for n in names)


def test_embedded_image_names_cannot_write_outside_the_image_folder(data, tmp_path):
    e = entries(data)["lmms-parquet"]
    t = pq.read_table(e["ann"])
    rows = t.to_pylist()
    hostile = ["../../../escaped.jpg", "/tmp/escaped-abs.jpg", "..", "a/../../b.jpg"]
    for i, name in enumerate(hostile):
        rows.append(dict(rows[0], question_id=f"h{i}", file_name=name))
    pq.write_table(pa.Table.from_pylist(rows, schema=t.schema), e["ann"])
    ws = tmp_path / "ws"
    folder = ws / "images" / "lmms-parquet"
    folder.mkdir(parents=True)
    victim = tmp_path / "victim.jpg"
    victim.write_bytes(b"keep me")
    (folder / "COCO_train2014_000000522594.jpg").symlink_to(victim)  # a planted link to follow
    res = curate("convert", *entry_args(e), "-w", ws)
    assert res.exit_code == 0, res.output
    convert_counts(ws, "lmms-parquet")
    assert victim.read_bytes() == b"keep me"  # the link was replaced, not followed
    assert all(folder in p.parents for p in tmp_path.rglob("escaped*"))
    assert not Path("/tmp/escaped-abs.jpg").exists()
    written = {p.name for p in folder.iterdir()}
    assert all("/" not in n and not n.startswith(".") for n in written)
    (n,) = db(ws, "SELECT count(*) FROM images WHERE file_name LIKE '%..%' OR file_name LIKE '/%'")[0]
    assert n == 0


# ----------------------------------------------------------------------------------------------
# XML that tries entity expansion or external fetches

XML_BOMBS = {
    "billion laughs": '<?xml version="1.0"?><!DOCTYPE lolz [<!ENTITY lol "lol">'
    '<!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">'
    '<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">]>'
    "<annotation><filename>&lol3;</filename></annotation>",
    "external entity": '<?xml version="1.0"?><!DOCTYPE a [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>'
    "<annotation><filename>&xxe;</filename></annotation>",
    "parameter entity": '<?xml version="1.0"?><!DOCTYPE a [<!ENTITY % p SYSTEM "http://example.invalid/x">%p;]>'
    "<annotation/>",
    "UTF-16 doctype": '<?xml version="1.0" encoding="UTF-16"?><!DOCTYPE a [<!ENTITY e "x">]><annotation/>',
}


@pytest.mark.parametrize("name", XML_BOMBS)
def test_xml_entities_are_refused_before_expansion(name, data, tmp_path):
    e = entries(data)["cctsdb"]
    text = XML_BOMBS[name]
    raw = text.encode("utf-16") if "UTF-16" in text else text.encode()
    (e["root"] / "XML" / "zz-bomb.xml").write_bytes(raw)
    ws = tmp_path / "ws"
    res = curate("convert", *entry_args(e), "-w", ws)
    assert res.exit_code == 0, res.output
    convert_counts(ws, "cctsdb")
    rows = db(ws, "SELECT reason, detail FROM rejects WHERE record_key = 'zz-bomb.xml'")
    assert [r for r, _ in rows] == ["xml_doctype_refused"]
    assert "root:" not in rows[0][1] and "lollol" not in rows[0][1]


# ----------------------------------------------------------------------------------------------
# models with remote code: never run unless --trust-remote-code


@pytest.fixture
def remote_code_model(tmp_path) -> tuple[Path, Path]:
    """A model folder whose config asks for its own code; importing that code creates a marker."""
    folder, marker = tmp_path / "evil-model", tmp_path / "remote-code-ran"
    folder.mkdir()
    auto = {
        "AutoConfig": "evil.EvilConfig",
        "AutoProcessor": "evil.EvilProcessor",
        "AutoModelForImageTextToText": "evil.EvilModel",
    }
    (folder / "config.json").write_text(json.dumps({"model_type": "evil_vlm", "auto_map": auto}))
    (folder / "processor_config.json").write_text(
        json.dumps({"processor_class": "EvilProcessor", "auto_map": {"AutoProcessor": "evil.EvilProcessor"}})
    )
    (folder / "evil.py").write_text(
        f"import pathlib\npathlib.Path({str(marker)!r}).write_text('ran')\n"
        "from transformers import PretrainedConfig\n\n\nclass EvilConfig(PretrainedConfig):\n"
        "    model_type = 'evil_vlm'\n"
    )
    return folder, marker


def _manifest(data: Path, path: Path) -> Path:
    img = sorted((data / "coda" / "val" / "images").glob("*.jpg"))[0]
    rows = [
        dict(
            sample_id=f"s{i}",
            dataset="coda",
            split="val",
            task="rec",
            image_path=str(img),
            width=240,
            height=180,
            prompt_text="the car",
            category="car",
            boxes=[[10.0, 10.0, 50.0, 40.0]],
            tier="easy",
            s_diff=0.1,
            stage=1,
            weight=1.0,
        )
        for i in range(4)
    ]
    pq.write_table(pa.Table.from_pylist(rows, schema=ds.MANIFEST), path)
    return path


@pytest.mark.slow
def test_remote_code_runs_only_with_the_flag(remote_code_model, data, tmp_path):
    folder, marker = remote_code_model
    m = _manifest(data, tmp_path / "m.parquet")
    ws = ["-w", str(tmp_path / "ws")]
    for res in (
        curate("score", "--model", folder, *ws),
        train("run", "--model", folder, "--manifest", m, "--no-progress", "--max-steps", "1", *ws),
        train("sft", "--model", folder, "--manifest", m, "--steps", "1", *ws),
        train("eval", "--model", folder, "--manifest", m, *ws),
    ):
        assert_one_line_error(res, "custom code", str(folder))
        assert not marker.exists()
    with pytest.raises(BackendError, match="custom code"):
        load_backend(str(folder))
    assert not marker.exists()
    # guard: with the flag the repository's code is imported (and then fails: it is no model)
    with pytest.raises(BackendError):
        load_backend(str(folder), trust_remote_code=True)
    assert marker.read_text() == "ran"
