"""``load_backend(spec)``: what a user types as ``--model``, resolved into a backend.

| spec                  | backend                                                               |
| --------------------- | --------------------------------------------------------------------- |
| ``fake``, ``fake:internvl`` | ``FakeBackend`` (core/models/fake.py): a noisy oracle for tests |
| ``base``              | the embedded base model ``core/models/base/`` (the default: sees    |
|                       | unseen scenes; ``make base-model`` rebuilds it)                       |
| ``base-refer``        | the embedded RefCOCO-pretrained model ``core/models/base-refer/``   |
|                       | (never saw driving frames: the reproduction's start; ``make``         |
|                       | ``base-refer``)                                                       |
| ``tiny``              | the embedded tiny model folder ``core/models/tiny/`` (fast tests)   |
| a folder              | ``TransformersBackend`` (core/models/hf.py) over a saved checkpoint |
| anything else         | a Hugging Face hub id (from the local cache: no network here)         |

``model_source`` is the folder-or-hub-id half of it, shared with the vLLM engine. The protocol
(``Request``, ``GenConfig``, ``Completion``, ``Backend``) is core/models/protocol.py.
"""

from __future__ import annotations

import difflib
import os
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

from core.models.fake import FakeBackend
from core.models.hf import TransformersBackend, cached_snapshot
from core.models.protocol import Backend, BackendError

EMBEDDED_TINY = Path(__file__).resolve().parent / "tiny"
EMBEDDED_BASE = Path(__file__).resolve().parent / "base"
EMBEDDED_BASE_REFER = Path(__file__).resolve().parent / "base-refer"
EMBEDDED_HOW = {
    "tiny": "`python -m pipelines.base_model.tiny`",
    "base": "`make base-model`",
    "base-refer": "`make base-refer`",
}


NAMES = (*EMBEDDED_HOW, "fake")  # what --model takes besides a folder or a hub id
# Every frame size the embedded models were trained on: the synthetic worlds of pipelines/synth
# draw 320x180 driving frames (CODA's 321, 339 and 240 x 180), and 256x192 for the refer family
# (tests/test_score_ux.py holds the sample data to these).
SYNTHETIC_SIZES = frozenset({(320, 180), (321, 180), (339, 180), (240, 180), (256, 192)})


def synthetic_world_note(spec: str, sizes: Iterable[tuple[int, int]]) -> str | None:
    """One line when an embedded model is to score images of sizes its synthetic worlds never
    drew (real photographs: 640x480 COCO, 1280x720 BDD100K, 1920x1080 CODA), else None."""
    if str(spec).strip() not in EMBEDDED_HOW:
        return None
    sizes = Counter((int(w), int(h)) for w, h in sizes)
    other = {s: n for s, n in sizes.items() if s not in SYNTHETIC_SIZES}
    if not other:
        return None
    (w, h), _ = max(other.items(), key=lambda kv: (kv[1], kv[0]))
    return (
        f"note: --model {spec} is a demonstration model, trained on small synthetic scenes (320x180 "
        f"frames); {sum(other.values())} of {sum(sizes.values())} images here are of other sizes (e.g. "
        f"{w}x{h}), so its S_diff says little about them: pass a real checkpoint, e.g. "
        "--model /path/to/InternVL3-1B-hf"
    )


def embedded_folder(spec: str) -> Path:
    """The folder of an embedded model (``base``, ``base-refer`` or ``tiny``); read at call time, so
    tests can move it."""
    return {"tiny": EMBEDDED_TINY, "base-refer": EMBEDDED_BASE_REFER}.get(spec, EMBEDDED_BASE)


def is_fake(spec: str) -> bool:
    spec = str(spec).strip()
    return spec == "fake" or spec.startswith("fake:")


def model_source(spec: str) -> Path | str:
    """A real model's ``--model`` value -> its checkpoint folder (embedded or given), or the hub id
    to look up; a path that names no checkpoint folder is a one-line ``BackendError``."""
    spec = str(spec).strip()
    if spec in EMBEDDED_HOW:
        folder = embedded_folder(spec)
        if not (folder / "config.json").is_file():
            raise BackendError(
                f"the embedded {spec} model is missing ({folder}): build it with {EMBEDDED_HOW[spec]}"
            )
        return folder
    path = Path(os.path.expanduser(spec))
    if path.is_dir():
        if not (path / "config.json").is_file():
            raise BackendError(f"model folder {spec} has no config.json")
        return path
    if (
        path.exists()
        or spec.startswith((".", "/", "~"))
        or spec.count("/") > 1
        or os.sep in spec.replace("/", "")
    ):
        raise BackendError(f"model folder not found: {spec}")
    close = difflib.get_close_matches(spec.lower(), NAMES, n=1, cutoff=0.7)
    if close and "/" not in spec and cached_snapshot(spec) is None:
        raise BackendError(
            f"unknown model {spec!r}: did you mean --model {close[0]}? (or a checkpoint folder, or a hub id)"
        )
    return spec


def load_backend(
    spec: str,
    *,
    trust_remote_code: bool = False,
    device: str = "auto",
    dtype: str = "auto",
    batch_size: int = 8,
) -> Backend:
    """Resolve a ``--model`` value (see the module docstring) into a backend."""
    spec = str(spec).strip()
    if is_fake(spec):
        family = spec.partition(":")[2] or "generic"
        try:
            return FakeBackend(family=family)
        except ValueError as e:
            raise BackendError(str(e)) from None
    kw = dict(trust_remote_code=trust_remote_code, device=device, dtype=dtype, batch_size=batch_size)
    return TransformersBackend.from_pretrained(model_source(spec), name=spec, **kw)
