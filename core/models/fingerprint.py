"""A model's identity for score runs: sha256 of a checkpoint folder, or of a model in memory."""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path

# Files that define a checkpoint's behaviour; the fingerprint hashes the ones present.
_FINGERPRINT_FILES = (
    "config.json",
    "generation_config.json",
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "chat_template.jinja",
    "chat_template.json",
    "processor_config.json",
    "preprocessor_config.json",
    "video_preprocessor_config.json",
)
_WEIGHT_SUFFIXES = (".safetensors", ".bin")
FULL_HASH_LIMIT = 4 << 30  # above this many bytes of weights, hash samples of each file
_SAMPLE_BYTES = 16 << 20


def _hash_file(h, path: Path, sample: bool) -> None:
    size = path.stat().st_size
    h.update(f"{path.name}\x00{size}\x00".encode())
    with path.open("rb") as f:
        if not sample or size <= 4 * _SAMPLE_BYTES:
            while chunk := f.read(1 << 20):
                h.update(chunk)
            return
        # Header, two interior windows and the tail: any retrain or re-save changes these.
        for off in (0, size // 3, 2 * size // 3, size - _SAMPLE_BYTES):
            f.seek(off)
            h.update(f.read(_SAMPLE_BYTES))


def fingerprint_dir(path: str | Path) -> str:
    """sha256 over a checkpoint folder's config, tokenizer, processor and weight files.

    Weights are hashed in full up to ``FULL_HASH_LIMIT`` bytes in all; above that, each weight file
    contributes its size and four 16 MiB windows (a 15 GB model would otherwise take a minute).
    """
    root = Path(path)
    h = hashlib.sha256(b"curate-fingerprint-v1\x00")
    weights = sorted(p for p in root.iterdir() if p.is_file() and p.name.endswith(_WEIGHT_SUFFIXES))
    sample = sum(p.stat().st_size for p in weights) > FULL_HASH_LIMIT
    h.update(b"sampled" if sample else b"full")
    for name in _FINGERPRINT_FILES:
        if (root / name).is_file():
            _hash_file(h, root / name, sample=False)
    for p in weights:
        _hash_file(h, p, sample=sample)
    return h.hexdigest()


def fingerprint_model(model) -> str:
    """sha256 of a model's config and parameters in memory (when no folder is at hand)."""
    import torch  # here: importing the fingerprints (for folders) stays free of torch

    h = hashlib.sha256(b"curate-fingerprint-model-v1\x00")
    h.update(model.config.to_json_string(use_diff=False).encode())
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode() + struct.pack("<q", t.numel()) + str(t.dtype).encode())
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()
