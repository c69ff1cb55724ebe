from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from PIL import Image
from rich.console import Console

from core.workspace import Workspace
from pipelines import curation


def write_images(folder: Path, names: list[str], size=(320, 180)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        Image.new("RGB", size, (40, 40, 40)).save(folder / n)


def coda_dict(images: list[dict], annotations: list[dict], categories: list[dict] | None = None) -> dict:
    return {
        "images": images,
        "annotations": annotations,
        "categories": categories
        or [{"id": 1, "name": "pedestrian"}, {"id": 3, "name": "car"}, {"id": 29, "name": "suitcace"}],
    }


def coda_image(i: int, **kw) -> dict:
    return {
        "id": i,
        "file_name": f"{i:04d}.jpg",
        "width": 320,
        "height": 180,
        "period": "day",
        "weather": "sunny",
        **kw,
    }


def coda_ann(i: int, image_id: int, bbox, category_id: int = 3, **kw) -> dict:
    return {"id": i, "image_id": image_id, "category_id": category_id, "bbox": bbox, "iscrowd": 0, **kw}


@pytest.fixture
def coda_root(tmp_path: Path):
    """A CODA val folder factory: make(images, annotations) -> root with images/ written."""

    def make(images: list[dict], annotations: list[dict], categories=None, name="val") -> Path:
        root = tmp_path / "CODA" / name
        write_images(
            root / "images",
            [
                im["file_name"]
                for im in images
                if "/" not in str(im["file_name"]) and not str(im["file_name"]).startswith("missing")
            ],
        )
        (root / "annotations.json").write_text(json.dumps(coda_dict(images, annotations, categories)))
        return root

    return make


@pytest.fixture(scope="session")
def sample_workspace(tmp_path_factory):
    """A workspace holding every embedded sample dataset, converted (once per test worker)."""
    ws = Workspace(tmp_path_factory.mktemp("sample_ws"))
    curation.run(ws, None, Console(file=open(os.devnull, "w")), through="convert")
    return ws


@pytest.fixture
def fresh_workspace(sample_workspace, tmp_path):
    """A private copy of the sample workspace (database and parquet; images are shared)."""
    dst = tmp_path / "ws"
    dst.mkdir()
    shutil.copy2(sample_workspace.db_path, dst / "curate.duckdb")
    return Workspace(dst)
