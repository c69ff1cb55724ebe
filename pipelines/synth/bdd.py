"""BDD100K: the 2018 labels (val) and det_20 Scalabel frames (train / test)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipelines.synth.common import (
    BENCH_CODES,
    CODES,
    corrupt,
    jitter_box,
    jpeg_bytes,
    json_bytes,
    latent_row,
    pick_noisy,
    render,
    rng_for,
    write_bytes,
)
from pipelines.synth.scene import Conditions, scene

BDD_MIX = {
    "car": 5.0,
    "pedestrian": 2.0,
    "truck": 1.0,
    "bus": 0.6,
    "cyclist": 0.6,
    "bicycle": 0.4,
    "motorcycle": 0.4,
    "traffic_light": 1.2,
    "sign_mandatory": 0.4,
    "sign_prohibitory": 0.4,
    "sign_warning": 0.4,
}
BDD_2018 = {"pedestrian": "person", "cyclist": "rider", "bicycle": "bike", "motorcycle": "motor"}
BDD_2020 = {"pedestrian": "pedestrian", "cyclist": "rider", "bicycle": "bicycle", "motorcycle": "motorcycle"}
BDD_VOCAB_2020 = (
    "pedestrian",
    "rider",
    "car",
    "truck",
    "bus",
    "motorcycle",
    "bicycle",
    "traffic light",
    "traffic sign",
)
BDD_SCENES = ("city street", "city street", "highway", "residential", "parking lot", "gas stations", "tunnel")
BDD_CLEAR = ("clear", "clear", "overcast", "partly cloudy")
LIGHT_2020 = {"red": "R", "yellow": "Y", "green": "G"}


def _bdd_category(kind: str, legacy: bool) -> str:
    if kind.startswith("sign_"):
        return "traffic sign"
    if kind == "traffic_light":
        return "traffic light"
    return (BDD_2018 if legacy else BDD_2020).get(kind, kind)


def _bdd_attrs(rng: np.random.Generator, c: Conditions, i: int) -> dict[str, str]:
    weather = "rainy" if c.rain else ("foggy" if c.fog > 0 else BDD_CLEAR[int(rng.integers(len(BDD_CLEAR)))])
    tod = {"day": "daytime", "dusk": "dawn/dusk", "night": "night"}[c.timeofday]
    sc = BDD_SCENES[int(rng.integers(len(BDD_SCENES)))]
    if i == 7:  # the value sets include "undefined"
        weather = weather if c.rain or c.fog > 0 else "undefined"
        sc = "undefined"
    return {"weather": weather, "scene": sc, "timeofday": tod}


def _bdd_names(rng: np.random.Generator, n: int) -> list[str]:
    names: list[str] = []
    while len(names) < n:
        a, b = (int(v) for v in rng.integers(0, 2**32, size=2, dtype=np.uint64))
        nm = f"{a:08x}-{b:08x}.jpg"
        if nm not in names:
            names.append(nm)
    return names


def build_bdd(
    out: Path, seed: int, n_train: int, n_val: int, noise: float, n_test: int = 0
) -> list[dict[str, Any]]:
    """det_20 train (with ``noise``), 2018-format val and, for the reproduction benchmark, a
    det_20 ``test`` file (``det_test.json``: the public test set has no labels; ours does)."""
    rows: list[dict[str, Any]] = []
    splits = [("train", n_train, CODES["bdd_train"]), ("val", n_val, CODES["bdd_val"])]
    if n_test:
        splits.append(("test", n_test, BENCH_CODES["bdd_test"]))
    for split, n, code in splits:
        legacy = split == "val"

        def make(rng, i, legacy=legacy):
            if not legacy and i == 4:  # an empty frame: no objects, and (det_20) no "labels" key
                return scene(rng, mix=BDD_MIX, n_objects=(0, 0), conditions=Conditions())
            return scene(rng, mix=BDD_MIX, n_objects=(3, 10))

        scenes = render(seed, code, n, make)
        names = _bdd_names(rng_for(seed, code, 1_000_000), n)
        arng = rng_for(seed, code, 1_000_001)
        brng = rng_for(seed, code, 1_000_002)
        keys = [(i, j) for i, sc in enumerate(scenes) for j in range(len(sc.objects))]
        # traps on det_20 (train): other vehicle (ignored), capitalised "Occluded", zero-width box
        traps = {} if legacy else _traps(scenes, keys)
        plain = [k for k in keys if k not in traps]
        noisy = (
            {plain[q] for q in pick_noisy(rng_for(seed, code, 1_000_003), len(plain), noise)}
            if split == "train"
            else set()
        )
        nrng = rng_for(seed, code, 1_000_004)
        frames = []
        label_id = 0
        for i, sc in enumerate(scenes):
            img_dir = out / "bdd100k" / "images" / "100k" / split
            write_bytes(img_dir / names[i], jpeg_bytes(sc.image))
            frame: dict[str, Any] = {
                "name": names[i],
                "attributes": _bdd_attrs(arng, sc.conditions, i),
                "timestamp": 10000,
            }
            labels = []
            for j, o in enumerate(sc.objects):
                key = (i, j)
                cat = _bdd_category(o.kind, legacy)
                orig_cat = cat
                box = jitter_box(brng, o.bbox, sc.width, sc.height, 0.3, 3)
                kind = None
                if key in noisy:
                    box, cat, kind = corrupt(nrng, box, cat, BDD_VOCAB_2020, sc.width, sc.height)
                    box = tuple(round(v, 3) for v in box)  # type: ignore[assignment]
                trap = traps.get(key)
                if trap == "other_vehicle":
                    cat = orig_cat = "other vehicle"
                if trap == "zero_width":
                    box = (box[0], box[1], box[0], box[3])
                attrs = _attributes(o, legacy, trap)
                lid: Any = label_id if legacy else str(label_id)
                label_id += 1
                labels.append(
                    {
                        "id": lid,
                        "category": cat,
                        "attributes": attrs,
                        "manualShape": True,
                        "manualAttributes": True,
                        "box2d": {"x1": box[0], "y1": box[1], "x2": box[2], "y2": box[3]},
                    }
                )
                rows.append(
                    latent_row(
                        "bdd100k",
                        split,
                        f"bdd100k/images/100k/{split}/{names[i]}",
                        names[i],
                        sc,
                        o,
                        str(lid),
                        cat,
                        box,
                        orig_category=orig_cat,
                        noise=kind,
                        trap=trap,
                    )
                )
            if legacy:  # lanes: poly2d labels without box2d (skipped by a box reader)
                lanes = _lanes(sc, label_id)
                labels += lanes
                label_id += len(lanes)
            if labels or legacy:
                frame["labels"] = labels
            frames.append(frame)
        if legacy:
            path = out / "bdd100k" / "labels" / "bdd100k_labels_images_val.json"
        else:
            path = out / "bdd100k" / "labels" / "det_20" / f"det_{split}.json"
        write_bytes(path, json_bytes(frames, indent=None))
    return rows


def _traps(scenes, keys: list[tuple[int, int]]) -> dict[tuple[int, int], str]:
    """det_20's traps: an "other vehicle" (ignored), a capitalised "Occluded", a zero-width box."""
    traps: dict[tuple[int, int], str] = {}
    cars = [k for k in keys if scenes[k[0]].objects[k[1]].kind == "car"]
    signs = [k for k in keys if scenes[k[0]].objects[k[1]].kind.startswith("sign_")]
    if cars:
        traps[cars[0]] = "other_vehicle"
    if len(cars) > 1:
        traps[cars[1]] = "capitalised_key"
    if signs:
        traps[signs[0]] = "zero_width"
    return traps


def _attributes(o, legacy: bool, trap: str | None) -> dict[str, Any]:
    """A label's attributes in the 2018 (``legacy``) or det_20 spelling."""
    occ, trunc = o.occlusion >= 0.2, o.truncated
    if legacy:
        return {"occluded": occ, "truncated": trunc, "trafficLightColor": o.light or "none"}
    light = LIGHT_2020.get(o.light or "", "NA")
    if trap == "capitalised_key":
        return {"Occluded": occ, "truncated": trunc, "trafficLightColor": light}
    return {"occluded": occ, "truncated": trunc, "trafficLightColor": light}


def _lanes(sc, first_id: int) -> list[dict[str, Any]]:
    """The 2018 format's lane labels: poly2d, no box2d (skipped by a box reader)."""
    return [
        {
            "id": first_id + n,
            "category": "lane",
            "attributes": {"laneDirection": "parallel", "laneStyle": "dashed", "laneType": "road curb"},
            "manualShape": True,
            "manualAttributes": True,
            "poly2d": [
                {
                    "vertices": [[round(x0, 3), round(y0, 3)], [round(x1, 3), round(y1, 3)]],
                    "types": "LL",
                    "closed": False,
                }
            ],
        }
        for n, ((x0, y0), (x1, y1)) in enumerate(sc.lanes)
    ]
