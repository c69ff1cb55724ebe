"""``load_backend(spec)``: what a user types as ``--model``, resolved into a backend.

| spec                  | backend                                                               |
| --------------------- | --------------------------------------------------------------------- |
| ``fake``, ``fake:internvl`` | ``FakeBackend`` (curate/models/fake.py): a noisy oracle for tests |
| ``base``              | the embedded base model ``curate/models/base/`` (the default: sees    |
|                       | unseen scenes; ``make base-model`` rebuilds it)                       |
| ``base-refer``        | the embedded RefCOCO-pretrained model ``curate/models/base-refer/``   |
|                       | (never saw driving frames: the reproduction's start; ``make``         |
|                       | ``base-refer``)                                                       |
| ``tiny``              | the embedded tiny model folder ``curate/models/tiny/`` (fast tests)   |
| a folder              | ``TransformersBackend`` (curate/models/hf.py) over a saved checkpoint |
| anything else         | a Hugging Face hub id (from the local cache: no network here)         |

``model_source`` is the folder-or-hub-id half of it, shared with the vLLM engine. The protocol
(``Request``, ``GenConfig``, ``Completion``, ``Backend``) is curate/models/protocol.py.
"""

from __future__ import annotations

import os
from pathlib import Path

from curate.models.fake import FakeBackend
from curate.models.hf import TransformersBackend
from curate.models.protocol import Backend, BackendError

EMBEDDED_TINY = Path(__file__).resolve().parent / "tiny"
EMBEDDED_BASE = Path(__file__).resolve().parent / "base"
EMBEDDED_BASE_REFER = Path(__file__).resolve().parent / "base-refer"
EMBEDDED_HOW = {
    "tiny": "`python -m pipelines.build_tiny`",
    "base": "`make base-model`",
    "base-refer": "`make base-refer`",
}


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
