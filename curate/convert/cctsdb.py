"""CCTSDB (Chinese traffic signs): Pascal VOC XML files or the semicolon TXT label file.

Layout: ``--root R`` with ``R/XML/*.xml`` (one VOC file per image; ``R/Annotations/`` as in
Pascal VOC), or a TXT label file (``--ann file.txt``, else ``R/*.txt`` / ``R/labels/*.txt`` when
there is no XML folder). Images live in ``--images`` (default ``R/images``, else VOC's
``R/JPEGImages``; searched recursively). ``--ann`` wins over ``R``'s own labels and XML wins over
TXT files, so the same boxes are never read twice. A TXT file with no label line at all (the
publisher's placeholder ``groundtruth.txt``: "We will upload it later!!") is refused with one line.

Conventions, decided here once:

- VOC boxes are 1-based with inclusive edges (the VOC devkit: "top left pixel co-ordinates (1, 1)").
  The project is 0-based with an exclusive right/bottom edge, so a VOC box becomes
  ``(xmin - 1, ymin - 1, xmax, ymax)``: the pixel span, and so the width, stays the same. A file
  that was in fact written 0-based loses nothing worse than a box at ``x = 0`` clipped by the core.
- TXT lines (2017 layout ``file;x1;y1;x2;y2;class``) are taken as they are, already 0-based
  pixel edges. No primary source states their origin (formats.md: unverified); shifting them would
  be a guess, and reading them verbatim leaves any error at one pixel, documented.
- ``difficult = 1`` becomes ``ignored = True``: VOC evaluation neither rewards nor penalises
  difficult boxes, so they are kept for audit but never become sample targets.
- Class names are stripped and lower-cased; the third-party misspelling ``mandatoty`` reads as
  ``mandatory``. Anything outside mandatory / prohibitory / warning gets category None, which the
  core rejects as ``unknown_category``.
- The image extension differs between releases (.png / .jpg): a named file that is absent but whose
  stem exists with another image extension is taken instead.
- Weather and lighting are not labelled; CCTSDB only groups test images in folders. When an image
  sits under a folder whose name says a condition (``night``, ``fog``/``foggy``/``haze``, ``rain``,
  ``snow``, ``sunny``/``clear``, ``cloudy``, ``day``; also the Chinese 夜 雾 雨 雪 晴 阴), it gets that
  ``weather`` / ``timeofday`` (BDD100K's words: foggy, rainy, snowy, clear, overcast / night,
  daytime). Folder names are matched as whole words, so ``train`` is not ``rain``.
- XML is untrusted: a file declaring a DOCTYPE or an entity is refused (``xml_doctype_refused``)
  before any entity is expanded (no billion-laughs), external entities are never fetched, and a
  broken file is one ``malformed_xml`` reject, not the end of a 17,856-file conversion.
- A bare VOC ``<filename>`` (no folder part) that names no image while the XML's own stem does (mmyolo's VOC2012 fixture:
  ``000001.xml`` says ``000002.jpg``) takes the stem, as the VOC devkit and mmdet do (they never read
  ``<filename>``); without an image folder to ask, a ``<filename>`` whose stem disagrees with the
  XML's is replaced the same way. Each such file is counted in ``notes``
  (``voc_filename_from_stem``, stored with the run in ``convert_runs.options``) and named in
  ``messages``.
- Image ``source_id`` is the file stem; object ids are ``<stem>:<index in its image>``. Class names
  outside the three keep their source spelling in the reject's ``source_category``.
"""

from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path
from xml.parsers import expat

from curate.convert.coco import as_bool, normalise_category, read_file_bytes
from curate.convert.core import Collector, ConvertError

DATASET = "cctsdb"
CLASSES = frozenset({"mandatory", "prohibitory", "warning"})
IMAGE_EXTS = (".jpg", ".png", ".jpeg", ".bmp")  # fallback order when the named extension is absent
XML_DIRS = ("XML", "xml", "Annotations")

# folder word -> (column, value); whole lower-case words of a folder name
_CONDITION_WORDS: dict[str, tuple[str, str]] = {}
for _words, _col, _val in (
    ("night nights nighttime dark", "timeofday", "night"),
    ("day daytime daylight", "timeofday", "daytime"),
    ("fog foggy haze hazy mist misty", "weather", "foggy"),
    ("rain rainy raining rainfall", "weather", "rainy"),
    ("snow snowy snowing", "weather", "snowy"),
    ("sun sunny clear", "weather", "clear"),
    ("cloud cloudy overcast", "weather", "overcast"),
):
    _CONDITION_WORDS.update(dict.fromkeys(_words.split(), (_col, _val)))
# Chinese folder names have no word breaks: one telling character is enough
_CONDITION_CHARS = {
    "夜": ("timeofday", "night"),
    "雾": ("weather", "foggy"),
    "雨": ("weather", "rainy"),
    "雪": ("weather", "snowy"),
    "晴": ("weather", "clear"),
    "阴": ("weather", "overcast"),
}


def normalise_class(name: object) -> str | None:
    n = normalise_category(name)
    return n if n in CLASSES else None


def folder_conditions(rel_path: str) -> dict[str, str]:
    """weather / timeofday implied by the folders (not the file name) of an image path."""
    found: dict[str, str] = {}
    for part in rel_path.split("/")[:-1]:
        for word in re.findall(r"[a-z]+", part.lower()):
            col, val = _CONDITION_WORDS.get(word, (None, None))
            if col and col not in found:
                found[col] = val
        for ch, (col, val) in _CONDITION_CHARS.items():
            if ch in part and col not in found:
                found[col] = val
    return found


# ----------------------------------------------------------------------------------------------
# finding image files


class ImageIndex:
    """Every image file under the image root, by file name and by stem (one walk, 17k files)."""

    def __init__(self, root: Path):
        self.by_name: dict[str, list[str]] = {}
        self.by_stem: dict[str, list[str]] = {}
        self.paths: set[str] = set()
        if not root.is_dir():
            return
        for folder, dirs, files in os.walk(root):
            dirs.sort()
            rel_dir = os.path.relpath(folder, root).replace(os.sep, "/")
            for f in sorted(files):
                stem, ext = os.path.splitext(f)
                if ext.lower() not in IMAGE_EXTS:
                    continue
                rel = f if rel_dir == "." else f"{rel_dir}/{f}"
                self.paths.add(rel)
                self.by_name.setdefault(f, []).append(rel)
                self.by_stem.setdefault(stem, []).append(rel)

    def resolve(self, name: str) -> tuple[str, dict[str, str]]:
        """(file name relative to the image root, folder conditions). A name that matches nothing
        comes back as given, for the core to reject (missing_image, path_escape)."""
        norm = name.strip().replace("\\", "/")
        if norm in self.paths:
            return norm, folder_conditions(norm)
        base = norm.rsplit("/", 1)[-1]
        hits = self.by_name.get(base)
        if not hits:
            stem, ext = os.path.splitext(base)
            if ext.lower() not in IMAGE_EXTS:  # no extension, or a dotted stem
                stem = base
            cands = self.by_stem.get(stem, [])
            rank = {e: i for i, e in enumerate(IMAGE_EXTS)}
            hits = sorted(cands, key=lambda p: (rank[os.path.splitext(p)[1].lower()], p))
        if not hits:
            return norm, folder_conditions(norm)
        # the same image may sit in several test groupings (weather, size ...): merge their folders
        cond: dict[str, str] = {}
        for h in hits:
            for k, v in folder_conditions(h).items():
                cond.setdefault(k, v)
        return hits[0], cond


def _stem(file_name: str) -> str:
    return os.path.splitext(file_name.rsplit("/", 1)[-1])[0]


# ----------------------------------------------------------------------------------------------
# VOC XML


class XmlRefused(ValueError):
    """The file declares a DOCTYPE or an entity: refused before anything is expanded."""


def parse_xml(data: bytes) -> ET.Element:
    """Parse untrusted XML into an ElementTree, refusing any DTD or entity declaration.

    Driven through expat directly (the C ElementTree parser hides its handlers), so the refusal
    happens at the declaration, whatever the file's encoding, before a single entity expands.
    """
    builder = ET.TreeBuilder()
    p = expat.ParserCreate()

    def refuse(*_):
        raise XmlRefused("DOCTYPE/ENTITY declarations are not accepted in annotation files")

    p.StartDoctypeDeclHandler = refuse
    p.EntityDeclHandler = refuse
    p.UnparsedEntityDeclHandler = refuse
    p.ExternalEntityRefHandler = refuse
    p.StartElementHandler = builder.start
    p.EndElementHandler = builder.end
    p.CharacterDataHandler = builder.data
    p.Parse(data, True)
    return builder.close()


def _text(el: ET.Element | None, tag: str) -> str | None:
    child = el.find(tag) if el is not None else None
    if child is None or child.text is None:
        return None
    return child.text.strip() or None


def _num(s: str | None) -> float | None:
    if s is None:
        return None
    try:
        v = float(s)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _positive(s: str | None) -> float | None:
    v = _num(s)
    return v if v is not None and v > 0 else None


def _xml_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() == ".xml" and p.is_file())


def _voc_image(
    col: Collector, named: str | None, path: Path, source: str, index: ImageIndex
) -> tuple[str, dict[str, str]]:
    """(image file, folder conditions) of one VOC file: ``<filename>``, else the XML's own stem."""
    if named is None:
        return index.resolve(path.stem)
    file_name, cond = index.resolve(named)
    if _stem(file_name) == path.stem or re.search(r"[\\/]|^\.\.?$|^[A-Za-z]:", named):
        return file_name, cond  # agrees, or a path rather than a name: the core judges paths
    found = file_name in index.paths
    if found or (index.paths and path.stem not in index.by_stem):
        return file_name, cond  # <filename> exists, or the stem names no image either
    # the devkit's and mmdet's reading: the image is the annotation's stem
    by_stem = index.resolve(path.stem) if index.paths else None
    if by_stem is not None:
        file_name, cond = by_stem
    else:  # no image folder to ask: the stem, with <filename>'s extension
        file_name, cond = path.stem + os.path.splitext(named)[1], {}
    col.notes["voc_filename_from_stem"] += 1
    if col.notes["voc_filename_from_stem"] <= 3:
        col.messages.append(
            f"{source}: <filename> {named} disagrees with the file's own name; read {file_name} as the "
            "VOC devkit and mmdet do"
        )
    return file_name, cond


def read_voc_file(col: Collector, path: Path, source: str, split: str, index: ImageIndex) -> None:
    """One VOC file: one image row and its object rows, or one image reject."""
    try:
        data = path.read_bytes()
    except OSError as e:
        col.reject("image", source, source, "unreadable_xml", e.strerror or str(e), split)
        return
    try:
        root = parse_xml(data)
    except XmlRefused as e:
        col.reject("image", source, source, "xml_doctype_refused", str(e), split)
        return
    except expat.ExpatError as e:
        col.reject("image", source, source, "malformed_xml", str(e), split)
        return
    if root.tag != "annotation":
        detail = f"root element <{root.tag}>, expected <annotation>"
        col.reject("image", source, source, "malformed_xml", detail, split)
        return

    file_name, cond = _voc_image(col, _text(root, "filename"), path, source, index)
    stem = _stem(file_name)
    size = root.find("size")
    col.add_image(
        source=source,
        source_id=stem,
        split=split,
        file_name=file_name,
        width=_positive(_text(size, "width")),
        height=_positive(_text(size, "height")),
        weather=cond.get("weather"),
        timeofday=cond.get("timeofday"),
    )
    for k, obj in enumerate(root.findall("object")):
        key = f"{stem}:{k}"
        box = obj.find("bndbox")
        coords = [_num(_text(box, t)) for t in ("xmin", "ymin", "xmax", "ymax")]
        if any(c is None for c in coords):
            detail = ET.tostring(obj, encoding="unicode")
            col.reject("object", source, key, "bad_box", detail, split)
            continue
        xmin, ymin, xmax, ymax = coords  # type: ignore[misc]
        col.add_object(
            source=source,
            source_id=key,
            image_source_id=stem,
            category=normalise_class(_text(obj, "name")),
            source_category=_text(obj, "name"),
            x1=xmin - 1.0,  # 1-based inclusive -> 0-based exclusive (module docstring)
            y1=ymin - 1.0,
            x2=xmax,
            y2=ymax,
            iscrowd=False,
            occluded=as_bool(_text(obj, "occluded")),
            truncated=as_bool(_text(obj, "truncated")),
            ignored=bool(as_bool(_text(obj, "difficult"))),
        )


# ----------------------------------------------------------------------------------------------
# TXT labels


def _fields(line: str) -> list[str]:
    sep = ";" if ";" in line else "," if "," in line else None
    parts = [f.strip() for f in (line.split(sep) if sep else line.split())]
    while parts and parts[-1] == "":  # a trailing separator is harmless
        parts.pop()
    return parts


def _parse_line(line: str) -> tuple[str, tuple[float, float, float, float], str] | None:
    f = _fields(line)
    if len(f) != 6 or not f[0]:
        return None
    coords = [_num(v) for v in f[1:5]]
    if any(c is None for c in coords):
        return None
    return f[0], tuple(coords), f[5]  # type: ignore[return-value]


def _is_header(line: str) -> bool:
    # "filename;x1;y1;x2;y2;class": words where the numbers go (a broken record still has numbers)
    f = _fields(line)
    return any(c.isalpha() for c in line) and not any(_num(v) is not None for v in f[1:5])


def _read_text(path: Path) -> str:
    data = read_file_bytes(path, "a TXT label file", allow_empty=True)  # an empty TXT has no labels
    for enc in ("utf-8-sig", "gb18030"):  # a Chinese dataset: GBK-family files exist in the wild
        try:
            return data.decode(enc)
        except UnicodeDecodeError:
            continue
    raise ConvertError(f"{path}: not a text file (neither UTF-8 nor GB18030)")


def _content_lines(text: str) -> Iterator[tuple[int, str]]:
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            yield n, line


def looks_like_labels(path: Path) -> bool:
    """A discovered .txt is a label file if one of its first lines parses (a README is not)."""
    try:
        text = _read_text(path)
    except ConvertError:
        return False
    for i, (_, line) in enumerate(_content_lines(text)):
        if _parse_line(line) is not None:
            return True
        if i >= 20:
            break
    return False


def read_txt_file(
    col: Collector,
    path: Path,
    source: str,
    split: str,
    index: ImageIndex,
    seen: dict[str, tuple[str, int]] | None = None,
) -> None:
    """``file;x1;y1;x2;y2;class`` lines; one image row per distinct image file.

    ``seen`` (resolved file -> (stem, objects so far)) is shared across the label files of one
    conversion, so an image listed in two files is one image and its object ids stay unique.
    """
    text = _read_text(path)
    seen = {} if seen is None else seen
    first = True
    parsed_any = False
    for n, line in _content_lines(text):
        parsed = _parse_line(line)
        if parsed is None:
            if first and _is_header(line):
                col.notes["cctsdb_txt_header_lines"] += 1
            else:
                col.reject("object", source, f"line {n}", "malformed_line", line, split)
            first = False
            continue
        first = False
        parsed_any = True
        name, (x1, y1, x2, y2), cls = parsed
        file_name, cond = index.resolve(name)
        if file_name not in seen:
            stem = _stem(file_name)
            seen[file_name] = (stem, 0)
            col.add_image(
                source=source,
                source_id=stem,
                split=split,
                file_name=file_name,
                weather=cond.get("weather"),
                timeofday=cond.get("timeofday"),
            )
        stem, k = seen[file_name]
        seen[file_name] = (stem, k + 1)
        col.add_object(
            source=source,
            source_id=f"{stem}:{k}",
            image_source_id=stem,
            category=normalise_class(cls),
            source_category=cls,
            x1=x1,  # verbatim: see the module docstring for the TXT convention
            y1=y1,
            x2=x2,
            y2=y2,
            iscrowd=False,
            ignored=False,
        )
    lines = list(_content_lines(text))
    if lines and not parsed_any:  # a placeholder or some other text: not a label file
        shown = lines[0][1][:80]
        raise ConvertError(
            f"{path}: no label line (expected file;x1;y1;x2;y2;class), {len(lines)} other line(s): {shown!r}"
        )


# ----------------------------------------------------------------------------------------------
# the reader


def _label_source(root: Path | None, ann: Path | None) -> tuple[str, list[Path], Path]:
    """("xml" | "txt", files, folder the sources are named relative to)."""
    if ann is not None:
        if ann.is_dir():
            files = _xml_files(ann)
            if not files:
                raise ConvertError(f"{ann}: folder holds no .xml files")
            return "xml", files, ann
        if not ann.exists():
            raise ConvertError(f"{ann}: file not found")
        return ("xml" if ann.suffix.lower() == ".xml" else "txt"), [ann], ann.parent
    if root is None:
        raise ConvertError("cctsdb: give --root DIR or --ann FILE")
    for d in XML_DIRS:
        files = _xml_files(root / d) if (root / d).is_dir() else []
        if files:
            return "xml", files, root / d
    txts = sorted(
        p
        for folder in (root, root / "labels")
        if folder.is_dir()
        for p in folder.glob("*.txt")
        if p.is_file()
    )
    labels = [p for p in txts if looks_like_labels(p)]
    if labels:
        return "txt", labels, root
    skipped = f" ({len(txts)} .txt file(s) hold no label lines)" if txts else ""
    raise ConvertError(
        f"{root}: no XML/ folder with .xml files and no TXT label file (R/*.txt, R/labels/*.txt){skipped}"
    )


def _default_images(root: Path | None, base: Path) -> Path:
    """``images/`` of the root (or beside the labels), else Pascal VOC's ``JPEGImages/`` beside
    ``Annotations/``; the first candidate when none exists (the core then says what is missing)."""
    up = root if root is not None else (base.parent if base.name in XML_DIRS else base)
    cands = [up / "images", up / "JPEGImages"]
    if root is None and up != base:
        cands.insert(1, base / "images")
    return next((c for c in cands if c.is_dir()), cands[0])


def read_cctsdb(
    root: Path | None,
    images: Path | None,
    split: str | None,
    ann: Path | None = None,
    split_by: str | None = None,
    options=None,
    **_,
) -> Collector:
    """``--root R`` (``XML/`` or a TXT label file, ``images/``), or ``--ann`` a TXT file / XML folder."""
    kind, files, base = _label_source(root, ann)
    if images is not None and not images.is_dir():
        raise ConvertError(f"{images}: image folder is not a directory")
    image_root = images or _default_images(root, base)
    col = Collector(DATASET, image_root)
    index = ImageIndex(image_root)
    split = split or "all"
    seen: dict[str, tuple[str, int]] = {}
    for path in files:
        source = path.relative_to(base).as_posix() if path.is_relative_to(base) else path.name
        if kind == "xml":
            read_voc_file(col, path, source, split, index)
        else:
            read_txt_file(col, path, source, split, index, seen)
    return col
