"""RefCOCO / RefCOCO+ / RefCOCOg in the refer layout (instances.json + refs(<splitBy>).p)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.synth.common import (
    CODES,
    Box,
    Shot,
    corrupt,
    from_xywh,
    instances_box,
    jitter_box,
    jpeg_bytes,
    json_bytes,
    latent_row,
    pick_noisy,
    pickle_bytes,
    render,
    rng_for,
    write_bytes,
)
from pipelines.synth.exchange import write_exchange
from pipelines.synth.refexp import Expression, accent, describe
from pipelines.synth.scene import sample_conditions, scene

COCO_CATS = [  # (id, name, supercategory): the COCO ids of the classes drawn, plus two never used
    (1, "person", "person"),
    (2, "bicycle", "vehicle"),
    (3, "car", "vehicle"),
    (4, "motorcycle", "vehicle"),
    (6, "bus", "vehicle"),
    (8, "truck", "vehicle"),
    (10, "traffic light", "outdoor"),
    (11, "fire hydrant", "outdoor"),
    (13, "stop sign", "outdoor"),
    (18, "dog", "animal"),
    (33, "suitcase", "accessory"),
]
CAT_NAME = {c: n for c, n, _ in COCO_CATS}
COCO_OF_KIND = {
    "pedestrian": 1,
    "cyclist": 1,
    "bicycle": 2,
    "car": 3,
    "motorcycle": 4,
    "bus": 6,
    "truck": 8,
    "traffic_light": 10,
    "dog": 18,
    "suitcase": 33,
}
REFER_MIX = {
    "car": 4.0,
    "pedestrian": 3.5,
    "cyclist": 1.0,
    "truck": 1.5,
    "bus": 0.9,
    "dog": 0.8,
    "traffic_light": 0.6,
    "bicycle": 0.4,
    "motorcycle": 0.5,
    "suitcase": 0.3,
    "sign_prohibitory": 0.3,  # drawn, not a COCO class: unannotated, as in COCO
    "traffic_cone": 0.3,
}


@dataclass
class Ref:
    ref_id: int
    image_index: int
    obj: int  # index into scene.objects
    ann_id: int
    category_id: int
    sents: list[tuple[int, Expression]]


def _split_images(rng: np.random.Generator, n: int, person_score: list[int]) -> dict[str, list[str | None]]:
    """Image-level splits. Train images are shared by every dataset (so label noise on them is train
    noise everywhere); the rest are partitioned per dataset/splitBy. RefCOCO(+) testA holds images
    with people, testB images without (refs there are restricted accordingly)."""
    order = [int(i) for i in rng.permutation(n)]
    n_train = n // 2
    train = set(order[:n_train])
    rest = order[n_train:]
    out: dict[str, list[str | None]] = {}
    unc: list[str | None] = ["train" if i in train else None for i in range(n)]
    n_val = max(1, len(rest) * 2 // 5)
    tests = rest[n_val:]
    # the most person-heavy half of the test images is testA (as in RefCOCO: people vs other objects)
    by_people = sorted(tests, key=lambda i: (-person_score[i], tests.index(i)))
    n_a = (len(tests) + 1) // 2
    for i in rest[:n_val]:
        unc[i] = "val"
    for k, i in enumerate(by_people):
        unc[i] = "testA" if k < n_a else "testB"
    out["unc"] = unc
    g = [int(i) for i in rng.permutation(len(rest))]
    google: list[str | None] = ["train" if i in train else None for i in range(n)]
    for k, j in enumerate(g):
        google[rest[j]] = "val" if k < len(rest) // 2 else "test"
    out["google"] = google
    u = [int(i) for i in rng.permutation(len(rest))]
    umd: list[str | None] = ["train" if i in train else None for i in range(n)]
    for k, j in enumerate(u):
        umd[rest[j]] = "val" if k < len(rest) * 2 // 5 else "test"
    out["umd"] = umd
    out["g_google"] = ["train" if i in train else "val" for i in range(n)]  # refcocog google: no test
    return out


def build_refer(
    out: Path, seed: int, n_images: int, noise: float, conditions: dict[str, float] | None = None
) -> list[dict[str, Any]]:
    """The refer layout under ``out``. ``conditions``: keyword arguments of ``sample_conditions``
    (e.g. ``{"p_fog": 0.0}``: no fog), for a corpus that holds a condition out; None draws them as
    every other layout does (the same bytes as before the option existed)."""
    w, h = 256, 192

    def make(rng, i):
        cond = sample_conditions(rng, **conditions) if conditions is not None else None
        need = ("pedestrian",) if i % 3 == 0 else ()
        return scene(rng, w, h, mix=REFER_MIX, n_objects=(3, 8), require=need, conditions=cond)

    scenes = render(seed, CODES["refer"], n_images, make)
    ids_rng = rng_for(seed, CODES["refer"], 1_000_000)
    image_ids = [int(v) + 1 for v in ids_rng.choice(581_929, size=n_images, replace=False)]
    ann_id = int(ids_rng.integers(100_000, 2_000_000))
    shots: list[Shot] = []
    ann_ids: dict[tuple[int, int], int] = {}
    for i, sc in enumerate(scenes):
        fn = f"COCO_train2014_{image_ids[i]:012d}.jpg"
        annotated = [j for j, o in enumerate(sc.objects) if o.kind in COCO_OF_KIND]
        for j in annotated:
            ann_id += int(ids_rng.integers(1, 40))
            ann_ids[(i, j)] = ann_id
        shots.append(Shot(i, sc, fn, annotated))
        write_bytes(out / "coco" / "train2014" / fn, jpeg_bytes(sc.image))

    # people minus other objects per image: how person-heavy it is
    person_score = [
        sum(1 if COCO_OF_KIND[s.scene.objects[j].kind] == 1 else -1 for j in s.annotated) for s in shots
    ]
    splits = _split_images(rng_for(seed, CODES["refer"], 1_000_001), n_images, person_score)

    # COCO boxes (float xywh) with annotator jitter; label noise on train images only
    box_rng = rng_for(seed, CODES["refer"], 1_000_002)
    boxes: dict[tuple[int, int], Box] = {}
    cats: dict[tuple[int, int], int] = {}
    train_keys = []
    for s in shots:
        for j in s.annotated:
            key = (s.index, j)
            boxes[key] = jitter_box(box_rng, s.scene.objects[j].bbox, w, h, 0.45, 2)
            cats[key] = COCO_OF_KIND[s.scene.objects[j].kind]
            if splits["unc"][s.index] == "train":
                train_keys.append(key)
    noisy = pick_noisy(rng_for(seed, CODES["refer"], 1_000_003), len(train_keys), noise)
    noise_of: dict[tuple[int, int], str] = {}
    cat_id = {n: c for c, n, _ in COCO_CATS}
    used = sorted({CAT_NAME[c] for c in COCO_OF_KIND.values()})
    nrng = rng_for(seed, CODES["refer"], 1_000_004)
    for k, key in enumerate(train_keys):
        if k in noisy:
            b, cname, kind = corrupt(nrng, boxes[key], CAT_NAME[cats[key]], used, w, h)
            boxes[key] = tuple(round(v, 2) for v in b)  # type: ignore[assignment]
            cats[key] = cat_id[cname]
            noise_of[key] = kind

    instances = _instances(shots, image_ids, boxes, cats, ann_ids, w, h)
    inst_bytes = json_bytes(instances)

    rows: list[dict[str, Any]] = []
    refcoco_val: list[tuple[Ref, Shot]] = []
    styles = (("refcoco", ("unc", "google")), ("refcoco+", ("unc",)), ("refcocog", ("umd", "google")))
    for d, (name, split_bys) in enumerate(styles):
        primary = split_bys[0]
        alt_key = None if len(split_bys) == 1 else ("google" if name == "refcoco" else "g_google")
        refs = _style_refs(
            rng_for(seed, CODES["refer"], 2_000_000 + d), name, shots, splits[primary], ann_ids, cats, w, h
        )
        _accent_some(refs, splits[primary], 2 if name == "refcoco" else 1)
        folder = out / "refer" / name
        write_bytes(folder / "instances.json", inst_bytes)
        for sb in split_bys:
            key = sb if not (name == "refcocog" and sb == "google") else "g_google"
            write_bytes(
                folder / f"refs({sb}).p",
                pickle_bytes([_ref_record(r, shots, image_ids, key, splits) for r in refs]),
            )
        rows += _latent_rows(
            name,
            refs,
            shots,
            splits[primary],
            splits[alt_key] if alt_key else None,
            ann_ids,
            cats,
            boxes,
            noise_of,
        )
        if name == "refcoco":
            refcoco_val = [(r, shots[r.image_index]) for r in refs if splits["unc"][r.image_index] == "val"]
    rows += write_exchange(out, refcoco_val, boxes, cats, CAT_NAME)
    return rows


def _instances(shots, image_ids, boxes, cats, ann_ids, w: int, h: int) -> dict[str, Any]:
    """The refer data's ``instances.json``: COCO detection of every annotated object."""
    instances = {
        "info": {
            "description": "synthetic driving scenes in the refer toolkit's COCO layout",
            "version": "1.0",
        },
        "images": [
            {"id": image_ids[s.index], "file_name": s.file_name, "height": h, "width": w, "license": 1}
            for s in shots
        ],
        "licenses": [{"id": 1, "name": "CC0", "url": ""}],
        "type": "instances",
        "annotations": [],
        "categories": [{"supercategory": sup, "id": cid, "name": name} for cid, name, sup in COCO_CATS],
    }
    for s in shots:
        for j in s.annotated:
            x1, y1, x2, y2 = boxes[(s.index, j)]
            instances["annotations"].append(
                {
                    "segmentation": [[x1, y1, x2, y1, x2, y2, x1, y2]],
                    "area": float(s.scene.objects[j].pixels),
                    "iscrowd": 0,
                    "image_id": image_ids[s.index],
                    "bbox": [x1, y1, round(x2 - x1, 2), round(y2 - y1, 2)],
                    "category_id": cats[(s.index, j)],
                    "id": ann_ids[(s.index, j)],
                }
            )
    return instances


def _style_refs(erng, name: str, shots, split_of, ann_ids, cats, w: int, h: int) -> list[Ref]:
    """One dataset's referring expressions (``name``: refcoco, refcoco+ or refcocog): testA keeps
    people, testB everything else; tiny or mostly hidden objects get none."""
    refs: list[Ref] = []
    sent_id = 0
    for s in shots:
        split = split_of[s.index]
        objs = [s.scene.objects[j] for j in s.annotated]
        for t, j in enumerate(s.annotated):
            o = s.scene.objects[j]
            person = COCO_OF_KIND[o.kind] == 1
            if (split == "testA" and not person) or (split == "testB" and person):
                continue
            if o.size < 0.004 or o.occlusion > 0.7:
                continue
            k = int(erng.integers(1, 4)) if name != "refcocog" else int(erng.integers(1, 3))
            exprs = describe(erng, objs, t, w, h, style=name, k=k)
            if not exprs:
                continue
            sents = []
            for e in exprs:
                sents.append((sent_id, e))
                sent_id += 1
            refs.append(Ref(len(refs), s.index, j, ann_ids[(s.index, j)], cats[(s.index, j)], sents))
    return refs


def _latent_rows(
    name: str, refs: list[Ref], shots, split_of, alt_of, ann_ids, cats, boxes, noise_of
) -> list[dict[str, Any]]:
    """The benchmark's truth for one dataset: a latent row per annotated object, its expressions."""
    rows: list[dict[str, Any]] = []
    by_obj = {(r.image_index, r.obj): r for r in refs}
    for s in shots:
        for j in s.annotated:
            key = (s.index, j)
            r = by_obj.get(key)
            rows.append(
                latent_row(
                    name,
                    split_of[s.index] or "",
                    f"coco/train2014/{s.file_name}",
                    s.file_name,
                    s.scene,
                    s.scene.objects[j],
                    str(ann_ids[key]),
                    CAT_NAME[cats[key]],
                    from_xywh(instances_box(boxes[key])),
                    orig_category=CAT_NAME[COCO_OF_KIND[s.scene.objects[j].kind]],
                    noise=noise_of.get(key),
                    split_alt=alt_of[s.index] if alt_of else None,
                    ref_id=r.ref_id if r else None,
                    exprs=[(sid, e.sent, e.complexity) for sid, e in r.sents] if r else (),
                )
            )
    return rows


def _accent_some(refs: list[Ref], split_of, n: int) -> None:
    """A few typed non-ASCII sentences (the refer data has them): the first ref of ``n`` splits."""
    seen: list[str] = []
    for r in refs:
        sp = split_of[r.image_index]
        if sp not in seen and len(seen) < n:
            seen.append(sp)
            r.sents[0] = (r.sents[0][0], accent(r.sents[0][1]))


def _ref_record(r: Ref, shots, image_ids, key: str, splits) -> dict[str, Any]:
    s = shots[r.image_index]
    return {
        "ref_id": r.ref_id,
        "ann_id": r.ann_id,
        "image_id": image_ids[r.image_index],
        "category_id": r.category_id,
        "split": splits[key][r.image_index],
        "sent_ids": [sid for sid, _ in r.sents],
        "file_name": f"{s.file_name[:-4]}_{r.ann_id}.jpg",  # not a real file: resolve via image_id
        "sentences": [
            {"raw": e.raw, "sent": e.sent, "tokens": list(e.tokens), "sent_id": sid} for sid, e in r.sents
        ],
    }
