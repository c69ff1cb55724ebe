"""Tiny real vision-language models, built offline: tokenizer, config, processor, random weights.

No model hub is reachable here, so every model the tests, the benchmark and the embedded default
use is built by this module: the real transformers architectures (InternVL, Qwen2.5-VL) at a few
million parameters, saved so that ``AutoProcessor`` + ``AutoModelForImageTextToText`` load them back
like any checkpoint.

    python -m core.models.tinymodel OUT_DIR --family internvl [--seed 0] [--long-prompt]

``long_prompt=True`` builds a variant whose image alone takes >= 256 prompt tokens (InternVL:
224 px tiles, up to 6 tiles + thumbnail; Qwen2.5-VL: a larger pixel budget), for the sampling
benchmark where prefill cost matters.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Annotated, Any

import torch
import typer

from core.cli_options import job_main
from core.models.adapters import ADAPTERS, as_boxes, vision_token_ids
from core.vocabulary import ATTRIBUTE_WORDS, SPATIAL_WORDS

# Registered first so their ids are small and identical across families.
COMMON_SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
FAMILY_SPECIAL = {
    "internvl": ["<img>", "</img>", "<IMG_CONTEXT>", "<video>"],
    "qwen2_5_vl": ["<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"],
}
# InternVL writes answers with these: single tokens, but not special (decoding must keep them).
FAMILY_ADDED = {"internvl": ["<ref>", "</ref>", "<box>", "</box>"], "qwen2_5_vl": []}

# ChatML, as both families use; an image item renders as the family's placeholder, which the
# processor expands into the right number of image tokens.
CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{{- '<|im_start|>' + message['role'] + '\\n' -}}"
    "{%- if message['content'] is string -%}{{- message['content'] -}}"
    "{%- else -%}{%- for item in message['content'] -%}"
    "{%- if item['type'] == 'image' -%}{{- '@IMAGE@' -}}"
    "{%- elif item['type'] == 'text' -%}{{- item['text'] -}}{%- endif -%}"
    "{%- endfor -%}{%- endif -%}"
    "{{- '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{- '<|im_start|>assistant\\n' -}}{%- endif -%}"
)
IMAGE_PLACEHOLDER = {
    "internvl": "<IMG_CONTEXT>\\n",
    "qwen2_5_vl": "<|vision_start|><|image_pad|><|vision_end|>",
}

CATEGORIES = (
    "car truck bus pedestrian person rider bicycle motorcycle traffic light traffic sign train cyclist "
    "tricycle stroller wheelchair dog cat bird animal traffic cone barrier bollard warning sign debris "
    "dustbin concrete block machinery garbage construction vehicle misc speed limit prohibitory mandatory "
    "warning sign umbrella chair bench bag suitcase table phone"
).split()

DEFAULT_DIMS: dict[str, dict[str, Any]] = {
    "internvl": {
        "text_hidden": 192,
        "text_layers": 2,
        "text_heads": 4,
        "text_kv_heads": 2,
        "text_ffn": 512,
        "vision_hidden": 96,
        "vision_layers": 2,
        "vision_heads": 2,
        "vision_ffn": 192,
    },
    "qwen2_5_vl": {
        "text_hidden": 192,
        "text_layers": 2,
        "text_heads": 4,
        "text_kv_heads": 2,
        "text_ffn": 512,
        "vision_hidden": 96,
        "vision_layers": 2,
        "vision_heads": 2,
        "vision_ffn": 192,
    },
}


# ----------------------------------------------------------------------------------------------
# tokenizer
def _corpus(rng: random.Random, n: int = 3000) -> list[str]:
    """Strings shaped like this project's prompts and answers, in every family's convention."""
    words = list(CATEGORIES) + list(ATTRIBUTE_WORDS) + list(SPATIAL_WORDS)
    out = [" ".join(words), "0 1 2 3 4 5 6 7 8 9 , . : ; [ ] { } ( ) \" ' - _ / \\n"]
    out += [str(i) for i in range(0, 1001)]
    for i in range(n):
        cat = rng.choice(CATEGORIES)
        expr = " ".join(
            ["the"]
            + rng.sample(list(ATTRIBUTE_WORDS), rng.randint(0, 2))
            + [cat]
            + (["on", "the", rng.choice(list(SPATIAL_WORDS))] if rng.random() < 0.5 else [])
        )
        ad = rng.choice(list(ADAPTERS.values()))
        task = "rec" if i % 2 else "ground"
        text = expr if task == "rec" else cat
        out.append(ad.prompt(task, text, cat))
        w, h = rng.randint(64, 1920), rng.randint(64, 1080)
        boxes = []
        for _ in range(rng.randint(1, 3)):
            x1, y1 = rng.uniform(0, w - 2), rng.uniform(0, h - 2)
            boxes.append([x1, y1, rng.uniform(x1 + 1, w), rng.uniform(y1 + 1, h)])
        ins = (rng.randint(2, 40) * 28, rng.randint(2, 40) * 28)
        out.append(ad.answer_text(as_boxes(boxes), ad.default_label(task, text, cat), (w, h), ins))
    return out


# One token per integer of InternVL's 0-1000 grid (``coord_tokens=True``): a box becomes 4 tokens
# instead of a dozen digits, and the answer text stays byte for byte InternVL's.
COORD_TOKENS = [str(i) for i in range(1001)]


def build_tokenizer(family: str, seed: int = 0, vocab_size: int = 768, coord_tokens: bool = False):
    """A byte-level BPE trained on prompt/answer-shaped text, wrapped as PreTrainedTokenizerFast.

    ``coord_tokens``: add every integer 0-1000 as one (non-special) token, matched longest first,
    so ``[[12, 345, 678, 1000]]`` spends one token per coordinate."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    special = COMMON_SPECIAL + FAMILY_SPECIAL[family]
    tok = Tokenizer(models.BPE())
    # One token per digit, as Qwen's tokenizers do: numbers of any size stay learnable.
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Digits(individual_digits=True), pre_tokenizers.ByteLevel(add_prefix_space=False)]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=2,
        special_tokens=special,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_corpus(random.Random(seed)), trainer=trainer)
    named = (
        {
            "start_image_token": "<img>",
            "end_image_token": "</img>",
            "context_image_token": "<IMG_CONTEXT>",
            "video_token": "<video>",
        }
        if family == "internvl"
        else {
            "image_token": "<|image_pad|>",
            "video_token": "<|video_pad|>",
            "vision_start_token": "<|vision_start|>",
            "vision_end_token": "<|vision_end|>",
        }
    )
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        padding_side="left",
        chat_template=chat_template(family),
        model_max_length=4096,
        **named,
    )
    if FAMILY_ADDED[family]:
        fast.add_tokens(FAMILY_ADDED[family])
    if coord_tokens:
        fast.add_tokens(COORD_TOKENS)
    return fast


def chat_template(family: str) -> str:
    return CHAT_TEMPLATE.replace("@IMAGE@", IMAGE_PLACEHOLDER[family])


# ----------------------------------------------------------------------------------------------
# configs and processors
def _internvl(
    tokenizer, dims: dict[str, Any], image_size: int, long_prompt: bool, init_std: float, max_tiles: int = 1
):
    from transformers import (
        GotOcr2ImageProcessor,
        InternVLConfig,
        InternVLForConditionalGeneration,
        InternVLProcessor,
        InternVLVideoProcessor,
    )

    tile = 224 if long_prompt else image_size
    patch, ratio = 14, 0.5
    image_seq_length = int((tile // patch) ** 2 * ratio**2)
    vocab = len(tokenizer)
    config = InternVLConfig(
        vision_config={
            "hidden_size": dims["vision_hidden"],
            "num_hidden_layers": dims["vision_layers"],
            "num_attention_heads": dims["vision_heads"],
            "intermediate_size": dims["vision_ffn"],
            "image_size": [tile, tile],
            "patch_size": [patch, patch],
            "initializer_range": init_std,
        },
        text_config={
            "model_type": "qwen2",
            "vocab_size": vocab,
            "hidden_size": dims["text_hidden"],
            "num_hidden_layers": dims["text_layers"],
            "num_attention_heads": dims["text_heads"],
            "num_key_value_heads": dims["text_kv_heads"],
            "intermediate_size": dims["text_ffn"],
            "max_position_embeddings": 4096,
            "tie_word_embeddings": False,
            "initializer_range": init_std,
            "bos_token_id": None,
            "eos_token_id": tokenizer.eos_token_id,
            "pad_token_id": tokenizer.pad_token_id,
        },
        image_token_id=tokenizer.convert_tokens_to_ids("<IMG_CONTEXT>"),
        image_seq_length=image_seq_length,
        downsample_ratio=ratio,
        tie_word_embeddings=False,
        initializer_range=init_std,
    )
    image_processor = GotOcr2ImageProcessor(
        size={"height": tile, "width": tile},
        crop_to_patches=True,
        # The default variant sees one 112 px tile (16 tokens); the long one tiles any frame into 4-6
        # tiles of 224 px plus a thumbnail, 64 tokens each (>= 320 image tokens).
        # ``max_tiles`` > 1: InternVL's dynamic tiling keeps the aspect (a 16:9 frame -> 2x1 tiles
        # plus a thumbnail of the whole frame).
        min_patches=4 if long_prompt else 1,
        max_patches=6 if long_prompt else max_tiles,
        image_mean=[0.485, 0.456, 0.406],
        image_std=[0.229, 0.224, 0.225],
        do_normalize=True,
        do_rescale=True,
        do_resize=True,
        do_convert_rgb=True,
    )
    # Videos are never used here, but the processor class requires a video processor to be built.
    video_processor = InternVLVideoProcessor(size={"height": tile, "width": tile})
    processor = InternVLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        image_seq_length=image_seq_length,
        chat_template=tokenizer.chat_template,
    )
    return config, processor, InternVLForConditionalGeneration


def _qwen(
    tokenizer, dims: dict[str, Any], image_size: int, long_prompt: bool, init_std: float, max_tiles: int = 1
):
    from transformers import (
        Qwen2_5_VLConfig,
        Qwen2_5_VLForConditionalGeneration,
        Qwen2_5_VLProcessor,
        Qwen2VLImageProcessor,
        Qwen2VLVideoProcessor,
    )

    head_dim = dims["text_hidden"] // dims["text_heads"]
    half = head_dim // 2
    # mrope splits the rotary half-dimension into (temporal, height, width) sections.
    mrope = [half - 2 * (half * 3 // 8), half * 3 // 8, half * 3 // 8]
    vocab = len(tokenizer)
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in FAMILY_SPECIAL["qwen2_5_vl"]}
    config = Qwen2_5_VLConfig(
        text_config={
            "vocab_size": vocab,
            "hidden_size": dims["text_hidden"],
            "num_hidden_layers": dims["text_layers"],
            "num_attention_heads": dims["text_heads"],
            "num_key_value_heads": dims["text_kv_heads"],
            "intermediate_size": dims["text_ffn"],
            "max_position_embeddings": 4096,
            "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": mrope},
            "initializer_range": init_std,
            "bos_token_id": None,
            "eos_token_id": tokenizer.eos_token_id,
            "pad_token_id": tokenizer.pad_token_id,
        },
        vision_config={
            "depth": dims["vision_layers"],
            "hidden_size": dims["vision_hidden"],
            "intermediate_size": dims["vision_ffn"],
            "num_heads": dims["vision_heads"],
            "out_hidden_size": dims["text_hidden"],
            "patch_size": 14,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "window_size": 56,
            "fullatt_block_indexes": [dims["vision_layers"] - 1],
            "initializer_range": init_std,
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
        initializer_range=init_std,
    )
    # Token budget = pixels / 28^2: the default keeps a frame near 4x4 - 8x8 merged patches
    # (16-64 tokens); the long variant allows up to 400 (a 16:9 frame -> ~330 tokens).
    side = image_size
    min_pixels = 4 * 28 * 28
    max_pixels = (400 if long_prompt else max(16, (side // 28) ** 2 * 4)) * 28 * 28
    image_processor = Qwen2VLImageProcessor(
        min_pixels=min_pixels, max_pixels=max_pixels, patch_size=14, temporal_patch_size=2, merge_size=2
    )
    video_processor = Qwen2VLVideoProcessor(
        min_pixels=min_pixels, max_pixels=max_pixels, patch_size=14, temporal_patch_size=2, merge_size=2
    )
    processor = Qwen2_5_VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=tokenizer.chat_template,
    )
    return config, processor, Qwen2_5_VLForConditionalGeneration


BUILDERS = {"internvl": _internvl, "qwen2_5_vl": _qwen}


def build_tiny(
    family: str,
    out_dir: str | Path,
    seed: int = 0,
    image_size: int = 112,
    long_prompt: bool = False,
    vocab_size: int = 768,
    init_std: float = 0.1,
    coord_tokens: bool = False,
    max_tiles: int = 1,
    **dims: Any,
) -> Path:
    """Build, randomly initialise (seeded) and save a tiny model of ``family`` into ``out_dir``.

    ``image_size``: InternVL tile side (multiple of 28) / Qwen2.5-VL nominal side for its pixel
    budget. ``dims`` override DEFAULT_DIMS (text_hidden, text_layers, ..., vision_ffn).
    ``coord_tokens``: one token per 0-1000 integer (see ``build_tokenizer``). ``max_tiles``: InternVL
    tiles per image (1: the frame squashed into one square tile).
    ``init_std``: weight init scale. The 0.02 of large checkpoints leaves a tiny random model
    repeating one token whatever its input; 0.1 with untied embeddings makes its outputs depend on
    the image, the prompt and the positions, which is what the sampling tests need to be sharp.
    """
    from transformers import GenerationConfig

    if family not in BUILDERS:
        raise ValueError(f"no tiny builder for family {family!r} (known: {', '.join(BUILDERS)})")
    unknown = set(dims) - set(DEFAULT_DIMS[family])
    if unknown:
        raise ValueError(f"unknown dims {sorted(unknown)} (known: {sorted(DEFAULT_DIMS[family])})")
    if image_size % 28:
        raise ValueError(f"image_size must be a multiple of 28, got {image_size}")
    d = {**DEFAULT_DIMS[family], **dims}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    tokenizer = build_tokenizer(family, seed=seed, vocab_size=vocab_size, coord_tokens=coord_tokens)
    config, processor, model_cls = BUILDERS[family](
        tokenizer, d, image_size, long_prompt, init_std, max_tiles
    )
    torch.manual_seed(seed)
    model = model_cls(config).to(torch.float32).eval()
    model.generation_config = GenerationConfig(
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=None,
        do_sample=False,
        suppress_tokens=vision_token_ids(tokenizer, config),
        max_new_tokens=48,
    )
    model.save_pretrained(out, safe_serialization=True)
    processor.save_pretrained(out)
    (out / "tiny_build.json").write_text(
        json.dumps(
            {
                "family": family,
                "seed": seed,
                "image_size": image_size,
                "long_prompt": long_prompt,
                "coord_tokens": coord_tokens,
                "max_tiles": max_tiles,
                "vocab_size": len(tokenizer),
                "dims": d,
                "parameters": sum(p.numel() for p in model.parameters()),
            },
            indent=1,
        )
    )
    return out


app = typer.Typer(add_completion=False, help="Build a tiny random VLM of a real architecture, offline.")


@app.command()
def command(
    out_dir: Path,
    family: Annotated[str, typer.Option(help=f"one of {', '.join(sorted(BUILDERS))}")] = "internvl",
    seed: int = 0,
    image_size: int = 112,
    long_prompt: bool = False,
) -> int:
    if family not in BUILDERS:
        raise typer.BadParameter(
            f"{family!r}: not one of {', '.join(sorted(BUILDERS))}", param_hint="--family"
        )
    print(build_tiny(family, out_dir, seed=seed, image_size=image_size, long_prompt=long_prompt))
    return 0


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    raise SystemExit(main())
