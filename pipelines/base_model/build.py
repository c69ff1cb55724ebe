"""Build the embedded base model (``core/models/base/``): an InternVL that sees unseen scenes.

    make base-model                      # the four segments below (each resumes where it stopped)
    python -m pipelines.base_model.build --steps 4000 --seed 0 --from-seed
    python -m pipelines.base_model.build --steps 9000 --seed 0 --stop 8400 --work build/base-from-4000
    python -m pipelines.base_model.build --steps 15000 --seed 0 --stop 14000 --work build/base-from-8400
    python -m pipelines.base_model.build --steps 20000 --seed 0 --cooldown 0.25 --work build/base-from-14000

(``--stop``: a segment runs its ``--steps`` schedule only up to the step the next one starts from.)

The embedded ``tiny`` model (1.5M parameters, one 112 px tile, 16 image tokens) memorises its
corpus; this one is trained to generalise, on a stream of freshly generated worlds that the
reproduction benchmark, the sample data and every ``curate sample --seed S`` with S < 10,000 never
use. What it is, and why (measured probes in docs/base-model.md):

- InternVL architecture (``InternVLForConditionalGeneration``, a qwen2 text model), loaded like any
  checkpoint by ``AutoProcessor`` + ``AutoModelForImageTextToText``;
- one token per coordinate: every integer 0-1000 is one token, so ``[[x1, y1, x2, y2]]`` costs 4
  coordinate tokens and the text stays byte for byte InternVL's answer;
- structure in the initialisation, not in the architecture: 2-D sine-cosine patch position
  embeddings, and sine-cosine coordinate embeddings (input and output rows), so that neighbouring
  positions and neighbouring coordinates start out similar;
- bf16 autocast on a CPU with native bf16 matrix units (AVX-512 BF16 / AMX), fp32 master weights;
  elsewhere fp32 (``cpu_bf16``: emulated bf16 on an AVX2-only CPU made a step 6x slower);
- AdamW, linear warm-up, constant learning rate, linear cool-down over the last ``cooldown``
  share of the steps (the loss keeps falling at a constant rate; a cosine would decay too early);
- data: world ``w`` (generator seed ``WORLD_SEED0 + w``, benchmark layout: RefCOCO/+/g, CODA,
  BDD100K, every split, clean labels) is generated and converted when step ``w * world_steps``
  is reached; batches are drawn uniformly from the last ``pool`` worlds;
- a held-out curve: every ``eval_every`` steps greedy answers on a fixed draw of samples of a
  held-out world (``HELDOUT_SEED``) and of the current training world; the best held-out
  checkpoint is the one kept (stopping on the curve).

The objective (docs/base-model.md, where each part was measured as a probe):
soft coordinate targets (``--coord-sigma 15``: a Gaussian over the coordinate tokens), the dense
"what is where" objective on the image tokens (``--aux-weight 1``, ``SceneMaps``, its head dropped
at save time) and attention supervision (``--route-weight 1``, ``route_loss``: one head per text
layer taught to look at the target's cells). ``--coord-sigma 0 --aux-weight 0 --route-weight 0``
is the previous one-hot recipe, which learned to answer from the text alone; ``--sorted-boxes`` and
``--aux-boxes`` stay probes, off. ``pipelines.base_model.probe`` tells whether a checkpoint reads the
image.

Resumable: ``<work>/ckpt`` holds the model, optimizer and build state (atomic folder swap); a
killed build restarts from it. Across sessions the committed ``core/models/base/`` folder
(weights + ``build.json`` with the step and the curve) is a resume point too: the optimizer's
moments restart from zero with a short warm-up (``resume_warmup``), and ``build.json`` records
the continuation as a new segment (the committed base: 4,000 steps, then on to 9,000 from the
kept step 4,000, then on to 15,000 from the kept step 8,400). A segment whose ``--steps`` the
committed build has already run past is a no-op; ``--from-seed`` ignores the committed folder
(only its own ``<work>/ckpt`` is resumed), so the first line rebuilds from the seed.
"""

from __future__ import annotations

import inspect
import json
import math
import random
import re
import shutil
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import typer

from core.cli_options import job_main
from core.models.backend import TransformersBackend
from core.models.sampling import completion_logits
from core.models.tinymodel import COORD_TOKENS, build_tiny
from core.samples import requests_for
from core.workspace import Workspace, write_file_atomic
from curate.convert import ConvertOptions
from pipelines.curation import convert_entries
from pipelines.reproduce import data as repro_data
from train.data import samples_of
from train.evaluate import evaluate
from train.losses import coordinate_values, soft_coordinate_nll
from train.sft import answer_tokens, pad_right

REPO = Path(__file__).resolve().parents[2]
WORLD_SEED0 = 10_000  # training worlds: 10_000, 10_001, ...
HELDOUT_SEED = 9_000  # the held-out world of the curve (never trained on)
DATASETS = ("refcoco", "refcoco+", "refcocog", "coda", "bdd100k")
SPLITS = ("train", "val", "test", "testA", "testB")
# what each world of a corpus holds: ``benchmark`` (the base: every dataset of the benchmark's
# layout) or ``refer`` (base-refer: the RefCOCO family and COCO detection on the same frames, no
# road-camera frames, no corner-case classes, no fog; repro_data.write_refer_corpus)
CORPORA = ("benchmark", "refer")
REFER_SETS = [(d, s) for d in DATASETS[:3] for s in SPLITS] + [("coda", "all")]


def cpu_bf16(cpuinfo: str | None = None) -> bool:
    """Whether this CPU computes bf16 natively (AVX-512 BF16 or AMX): there bf16 autocast is faster
    than fp32 (docs/base-model.md: 0.80 against 0.87 s a step); without them (AVX2 only) torch emulates it and a
    step is several times slower, so the build and the probes run fp32."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    lines = [line for line in cpuinfo.splitlines() if line.startswith("flags")]
    flags = set(re.findall(r"[a-z0-9_]+", " ".join(lines)))
    return bool(flags & {"avx512_bf16", "amx_bf16"})


@dataclass(frozen=True)
class BaseBuildConfig:
    out: str = str(REPO / "core" / "models" / "base")
    work: str = str(REPO / "build" / "base")
    seed: int = 0
    corpus: str = "benchmark"  # what the worlds hold (CORPORA): "refer" builds base-refer
    refer_images: int = 200  # corpus "refer": frames per world (~6,000 samples, like a benchmark world)
    from_seed: bool = False  # start from the seed even where the committed folder could be resumed
    steps: int = 4000  # ~90 min on an idle 2-core CPU (fp32, two threads)
    stop: int = 0  # > 0: stop after this step, on the schedule of ``steps`` (a rebuild's segment)
    batch_size: int = 16
    lr: float = 1e-3
    warmup: int = 300
    resume_warmup: int = 100
    cooldown: float = 0.15
    weight_decay: float = 0.05
    max_grad_norm: float = 1.0
    world_steps: int = 375  # a world of ~6,000 samples per 375 x 16 draws: each sample about once
    pool: int = 3
    quick_worlds: bool = False  # repro_data.QUICK-sized worlds (tests)
    eval_every: int = 400
    eval_n: int = 48  # per family (rec / ground) and per world
    tf_n: int = 256  # per family: held-out samples of the teacher-forced coordinate error
    ckpt_every: int = 200
    autocast: bool = field(default_factory=cpu_bf16)  # bf16 autocast where the CPU is fast at it
    coord_sigma: float = 15.0  # > 0: a Gaussian target over the coordinate tokens (soft_coordinate_nll)
    sorted_boxes: bool = False  # several targets answered left to right (x1, then y1), not in file order
    aux_weight: float = 1.0  # > 0: the dense "what is where" objective on the image tokens (SceneMaps)
    aux_boxes: bool = False  # ... and each token regresses the box of the object on it
    route_weight: float = 1.0  # > 0: one head per text layer (from the 2nd) is taught to look at the target
    # architecture
    image_size: int = 224
    max_tiles: int = 1
    text_hidden: int = 256
    text_layers: int = 4
    text_heads: int = 4
    text_kv_heads: int = 2
    text_ffn: int = 768
    vision_hidden: int = 192
    vision_layers: int = 4
    vision_heads: int = 3
    vision_ffn: int = 768

    def dims(self) -> dict[str, int]:
        keys = ("text_hidden", "text_layers", "text_heads", "text_kv_heads", "text_ffn")
        keys += ("vision_hidden", "vision_layers", "vision_heads", "vision_ffn")
        return {k: getattr(self, k) for k in keys}


# ----------------------------------------------------------------------------------------------
# initialisation
def sincos(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """[N] positions -> [N, dim] sine-cosine features (the transformer's own encoding)."""
    half = dim // 2
    freq = torch.exp(-math.log(10_000.0) * torch.arange(half, dtype=torch.float64) / half)
    ang = positions.double()[:, None] * freq[None, :]
    out = torch.zeros(len(positions), dim, dtype=torch.float64)
    out[:, 0 : 2 * half : 2], out[:, 1 : 2 * half : 2] = ang.sin(), ang.cos()
    return out.float()


@torch.no_grad()
def structured_init(model, tokenizer, std: float = 0.02) -> None:
    """2-D sine-cosine patch positions; sine-cosine rows for the coordinate tokens (in and out)."""
    emb = model.model.vision_tower.embeddings
    pos = emb.position_embeddings  # [1, 1 + n*n, d]
    d = pos.shape[-1]
    n = int(round((pos.shape[1] - 1) ** 0.5))
    ys, xs = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    grid = torch.cat([sincos(ys.flatten() * 4.0, d // 2), sincos(xs.flatten() * 4.0, d - d // 2)], dim=1)
    pos[0, 1:] = grid * 0.5
    pos[0, :1] = 0.0
    ids = torch.tensor(tokenizer.convert_tokens_to_ids(COORD_TOKENS))
    values = torch.arange(len(COORD_TOKENS), dtype=torch.float64) / 4.0  # a period of ~25 units at most
    for table in (model.get_input_embeddings().weight, model.get_output_embeddings().weight):
        feats = sincos(values, table.shape[1])
        table[ids] = feats / feats.norm(dim=1, keepdim=True) * (std * math.sqrt(table.shape[1]))


# ----------------------------------------------------------------------------------------------
# data
def world(
    work: Path, seed: int, quick: bool = False, corpus: str = "benchmark", refer_images: int = 200
) -> list:
    """Every converted sample of the clean world ``seed`` of ``corpus`` (generated once): the
    benchmark's layout, or (``refer``) the grounding-only corpus of base-refer, whose COCO
    detection file is read without templated expressions (only human ones, as RefCOCO has)."""
    if corpus not in CORPORA:
        raise ValueError(f"unknown corpus {corpus!r} (choose from {', '.join(CORPORA)})")
    root = work / "worlds" / str(seed)
    ws = Workspace(root / "ws")
    if corpus == "refer":
        if not ws.db_path.exists():
            n = repro_data.QUICK["refer"] if quick else refer_images
            entries = repro_data.write_refer_corpus(root / "data", seed, n)
            for _ in convert_entries(ws, entries, ConvertOptions(templated=False)):
                pass
        return samples_of(ws, REFER_SETS)
    if not ws.db_path.exists():
        entries = repro_data.write_benchmark(
            root / "data", seed, noise=0.0, sizes=dict(repro_data.QUICK) if quick else None
        )
        for _ in convert_entries(ws, entries):
            pass
    return samples_of(ws, [(d, s) for d in DATASETS for s in SPLITS])


def eval_draw(examples: list, n: int, seed: int) -> list:
    """A fixed draw of ``n`` rec and ``n`` ground samples (the curve's points)."""
    rng = random.Random(seed)
    rec = [e for e in examples if e.task == "rec"]
    ground = [e for e in examples if e.task == "ground"]
    return rng.sample(rec, min(n, len(rec))) + rng.sample(ground, min(n, len(ground)))


class SceneMaps:
    """Dense targets for the image tokens: which categories cover each cell, and where it is.
    ``grid``: the tokens of one tile per side (8 for 224 px: 16 x 16 patches pixel-shuffled).

    Every annotated box of an image (the union over all its samples in a world: a RefCOCO image
    carries several referred objects, a CODA/BDD ``ground`` sample every instance of a category)
    marks the cells of the 8 x 8 token grid it covers by a quarter of a cell or whose centre it
    holds. A linear head on the projector's output predicts the multi-hot categories of its cell
    (binary cross-entropy) and the cell's centre (squared error); with ``boxes``, also the box of
    the smallest object on the cell (L1, 0-1 units), so that a token carries the answer itself
    and the text model has only to find the token and copy it. The head is trained beside the
    answers and dropped: the saved model is the plain InternVL. It exists because, trained on the
    answers alone, the model learned the answers' priors and ignored the image (coordinates under
    teacher forcing were as good with every image swapped for another); the dense targets give
    the vision tower a gradient that only the image can satisfy.
    """

    def __init__(self, categories: list[str], grid: int = 8, boxes: bool = False):
        self.categories = {c: i for i, c in enumerate(categories)}
        self.grid = grid
        self.with_boxes = boxes
        self.outputs = len(categories) + 2 + (4 if boxes else 0)  # the head's width
        self.boxes: dict[str, list[tuple[int, float, float, float, float]]] = {}

    def add_world(self, examples: list) -> None:
        for e in examples:
            cat = self.categories.get(e.category or "")
            if cat is None:
                continue
            have = self.boxes.setdefault(e.image_path, [])
            for x1, y1, x2, y2 in e.boxes:
                b = (cat, x1 / e.width, y1 / e.height, x2 / e.width, y2 / e.height)
                if not any(max(abs(u - v) for u, v in zip(o, b, strict=True)) < 1e-3 for o in have):
                    have.append(b)  # a box already marked by another sample of the image counts once

    def targets(self, batch: list) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, grid * grid, n_categories] multi-hot and [B, grid * grid, 4] the box of the smallest
        object marking each cell (NaN where none does), cells in raster order (the tokens')."""
        g = self.grid
        out = torch.zeros(len(batch), g, g, len(self.categories))
        where = torch.full((len(batch), g, g, 4), float("nan"))
        for i, e in enumerate(batch):
            by_area = sorted(self.boxes.get(e.image_path, []), key=lambda b: -(b[3] - b[1]) * (b[4] - b[2]))
            for cat, x1, y1, x2, y2 in by_area:  # largest first: a smaller object overwrites its cells
                for r in range(max(0, int(y1 * g)), min(g, int(y2 * g) + 1)):
                    for c in range(max(0, int(x1 * g)), min(g, int(x2 * g) + 1)):
                        cover = (min(x2, (c + 1) / g) - max(x1, c / g)) * (
                            min(y2, (r + 1) / g) - max(y1, r / g)
                        )
                        if cover * g * g >= 0.25:
                            out[i, r, c, cat] = 1.0
                            where[i, r, c] = torch.tensor([x1, y1, x2, y2])
                cr, cc = (
                    max(0, min(g - 1, int((y1 + y2) / 2 * g))),
                    max(0, min(g - 1, int((x1 + x2) / 2 * g))),
                )
                out[i, cr, cc, cat] = 1.0
                where[i, cr, cc] = torch.tensor([x1, y1, x2, y2])
        return out.flatten(1, 2), where.flatten(1, 2)

    def loss(self, head: torch.nn.Linear, features: torch.Tensor, batch: list) -> torch.Tensor:
        """The head's loss on projector outputs [B, grid * grid, d]."""
        g, k = self.grid, len(self.categories)
        pred = head(features.float())
        cat_t, box_t = self.targets(batch)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(pred[..., :k], cat_t)
        rows, cols = torch.meshgrid(torch.arange(g), torch.arange(g), indexing="ij")
        centre = (torch.stack([rows.flatten(), cols.flatten()], -1).float() + 0.5) / g  # [g*g, 2]
        loss = loss + torch.nn.functional.mse_loss(
            pred[..., k : k + 2], centre.expand_as(pred[..., k : k + 2])
        )
        marked = ~box_t[..., 0].isnan()
        if self.with_boxes and bool(marked.any()):
            loss = loss + torch.nn.functional.l1_loss(pred[..., k + 2 :][marked], box_t[marked])
        return loss


def target_cells(e, grid: int) -> torch.Tensor:
    """[grid * grid] bool: the image-token cells whose centre lies in one of the sample's boxes
    (or, for a box smaller than a cell, the cell holding its centre)."""
    out = torch.zeros(grid, grid, dtype=torch.bool)
    centres = (torch.arange(grid) + 0.5) / grid
    for x1, y1, x2, y2 in e.boxes:
        xs = (centres >= x1 / e.width) & (centres <= x2 / e.width)
        ys = (centres >= y1 / e.height) & (centres <= y2 / e.height)
        out |= ys[:, None] & xs[None, :]
        r = min(grid - 1, max(0, int((y1 + y2) / 2 / e.height * grid)))
        c = min(grid - 1, max(0, int((x1 + x2) / 2 / e.width * grid)))
        out[r, c] = True
    return out.flatten()


def token_grid(model) -> int:
    """Image tokens per side of one tile (8 for 224 px: 16 x 16 patches pixel-shuffled)."""
    return round(model.config.image_seq_length**0.5)


def coordinate_positions(
    prompt_ids: torch.Tensor, ids: torch.Tensor, mask: torch.Tensor, coord_ids, vocab: int
):
    """[B, L + T] bool over prompt + answer: the positions whose next token is a coordinate."""
    full = torch.zeros(ids.shape[0], prompt_ids.shape[1] + ids.shape[1], dtype=torch.bool)
    full[:, prompt_ids.shape[1] - 1 : -1] = (coordinate_values(ids, coord_ids, vocab) >= 0) & mask
    return full


def target_share(
    a: torch.Tensor, full_ids: torch.Tensor, cells: torch.Tensor, image_token_id: int
) -> torch.Tensor:
    """[B, T]: the share of one head's attention ``a`` [B, T, T] over the image tokens that falls on
    the ``cells`` [B, n_image_tokens] (one tile a row)."""
    b, t = full_ids.shape
    idx = (full_ids == image_token_id).nonzero()[:, 1].view(b, -1)  # [B, n]: the image positions
    on_img = a.float().gather(-1, idx[:, None, :].expand(b, t, idx.shape[1]))  # [B, T, n]
    return (on_img * cells[:, None, :]).sum(-1) / on_img.sum(-1).clamp(min=1e-9)


def route_loss(
    weights: list[torch.Tensor], full_ids: torch.Tensor, is_coord: torch.Tensor, cells, image_token_id
):
    """Attention supervision: at every position that predicts a coordinate, the supervised heads'
    attention over the image tokens should fall on the target's cells: -log of that share.
    ``weights``: [B, T, T] per supervised head; ``cells``: [B, n_image_tokens] bool (one tile a row)."""
    total = torch.zeros((), dtype=torch.float32)
    for a in weights:
        share = target_share(a, full_ids, cells.float(), image_token_id)
        total = total - (share[is_coord] + 1e-6).log().mean()
    return total / max(1, len(weights))


def build_loss(
    backend,
    batch: list,
    sigma: float,
    coord_ids: torch.Tensor,
    sorted_boxes: bool = False,
    aux: tuple[SceneMaps, torch.nn.Linear, float] | None = None,
    route: float = 0.0,
):
    """(loss, its parts as floats) for one batch: ``train.sft.sft_loss`` with the coordinate
    tokens' targets softened to a Gaussian of width ``sigma`` (0: the same loss), plus the probes.

    ``sorted_boxes``: a ``ground`` answer lists its boxes left to right rather than in the
    annotation file's order, so that one target sequence stands for one scene (scoring matches
    boxes by Hungarian assignment, so the order is free). ``aux`` = (maps, head, weight): the
    dense objective on the projector's output (``SceneMaps``). ``route``: the weight of the
    attention supervision (``route_loss``) on head 0 of every text layer after the first.
    Parts: ``coord_nll`` (one-hot NLL of the coordinate tokens), ``aux``, ``route``."""
    if sorted_boxes:
        batch = [replace(e, boxes=sorted(e.boxes, key=lambda b: (b[0], b[1]))) for e in batch]
    inputs, sizes = backend.prepare(requests_for(batch))
    ids, mask = pad_right(answer_tokens(backend, batch, sizes), backend.pad_id)
    seen: list[torch.Tensor] = []
    attn: list[torch.Tensor] = []
    hooks = []
    if aux is not None:
        projector = backend.model.model.multi_modal_projector
        hooks.append(projector.register_forward_hook(lambda mod, args, out: seen.append(out)))
    text_cfg = backend.model.config.text_config
    impl = text_cfg._attn_implementation
    if route > 0:  # eager attention returns its weights; head 0 of every layer from the second
        text_cfg._attn_implementation = "eager"
        for layer in backend.model.model.language_model.layers[1:]:
            hooks.append(
                layer.self_attn.register_forward_hook(lambda mod, args, out: attn.append(out[1][:, 0]))
            )
    try:
        logits = completion_logits(backend.model, inputs, ids, mask, 1)
    finally:
        text_cfg._attn_implementation = impl
        for h in hooks:
            h.remove()
    loss, coord_nll = soft_coordinate_nll(logits, ids, mask, coord_ids, sigma)
    parts = {"coord_nll": coord_nll}
    if route > 0:
        cells = torch.stack([target_cells(e, token_grid(backend.model)) for e in batch])
        full = torch.cat([inputs["input_ids"], ids], 1)
        is_coord = coordinate_positions(inputs["input_ids"], ids, mask, coord_ids, text_cfg.vocab_size)
        parts["route"] = route_loss(attn, full, is_coord, cells, backend.model.config.image_token_id)
        loss = loss + route * parts["route"]
    if aux is not None:
        maps, head, weight = aux
        features = seen[0]
        if features.shape[:2] != (len(batch), maps.grid**2):
            raise ValueError(
                f"the dense objective needs one {maps.grid}x{maps.grid} tile per image, got {tuple(features.shape)}"
            )
        parts["aux"] = maps.loss(head, features, batch)
        loss = loss + weight * parts["aux"]
    return loss, {k: float(v.detach()) for k, v in parts.items()}


@torch.no_grad()
def teacher_forced(backend, examples: list, coord_ids: torch.Tensor, batch_size: int = 32) -> dict:
    """Coordinate tokens under teacher forcing: their one-hot NLL and the mean distance (0-1000
    units) between the most likely coordinate and the true one. One forward per batch and no
    decoding, so a draw of hundreds of samples costs seconds: the low-noise point of the curve,
    beside greedy IoU on a few dozen."""
    vocab = backend.model.config.text_config.vocab_size
    nll, err, n = 0.0, 0.0, 0
    for i in range(0, len(examples), batch_size):
        batch = examples[i : i + batch_size]
        inputs, sizes = backend.prepare(requests_for(batch))
        ids, mask = pad_right(answer_tokens(backend, batch, sizes), backend.pad_id)
        logits = completion_logits(backend.model, inputs, ids, mask, 1)
        value = coordinate_values(ids, coord_ids, vocab)
        at = (value >= 0) & mask
        lp = logits[at].log_softmax(-1)  # [M, V]
        nll += float(-lp.gather(-1, ids[at][:, None]).sum())
        err += float((lp[:, coord_ids].argmax(-1) - value[at]).abs().sum())
        n += int(at.sum())
    return {"coord_nll": nll / max(1, n), "coord_err": err / max(1, n), "coord_tokens": n}


def shuffled_images(examples: list, seed: int = 0) -> list:
    """The examples with their images dealt out again at random (the blind control)."""
    paths = [e.image_path for e in examples]
    random.Random(seed).shuffle(paths)
    return [replace(e, image_path=p) for e, p in zip(examples, paths, strict=True)]


# ----------------------------------------------------------------------------------------------
# checkpoints
def _save(backend, path: Path, state: dict, opt=None, dtype=None, head=None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model = backend.model
    if dtype is not None:
        sd = {k: v.to(dtype) if v.is_floating_point() else v for k, v in model.state_dict().items()}
        model.save_pretrained(tmp, state_dict=sd, safe_serialization=True)
    else:
        model.save_pretrained(tmp, safe_serialization=True)
    backend.processor.save_pretrained(tmp)
    model.generation_config.save_pretrained(tmp)
    if opt is not None:
        extra = {"opt": opt.state_dict(), "torch_rng": torch.get_rng_state()}
        if head is not None:
            extra["aux_head"] = head.state_dict()
        torch.save(extra, tmp / "optimizer.pt")
    write_file_atomic(tmp / "build.json", json.dumps(state, indent=1) + "\n")
    old = path.with_name(path.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if path.exists():
        path.rename(old)
    tmp.rename(path)
    shutil.rmtree(old, ignore_errors=True)


# what ``build`` writes into build.json; any other key of a record it resumes from is carried over
RECORD_KEYS = frozenset(
    {"command", "segments", "config", "world_seeds", "heldout_seed", "parameters", "step", "best"}
    | {"curve", "seconds", "latest_step"}
)


def _in_repo(path: str | Path) -> str | None:
    """``path`` relative to the repository, None outside it (a machine path never goes into build.json)."""
    try:
        return Path(path).resolve().relative_to(REPO).as_posix()
    except ValueError:
        return None


def work_label(work: str | Path, start: int) -> str:
    """How the record names a segment's work folder: as given when it lies in the repository,
    else the default's name."""
    return _in_repo(work) or ("build/base" if start == 0 else f"build/base-from-{start}")


def continued(
    record: dict, start: int, steps: int, fresh_optimizer: bool, work: str, cooldown: float
) -> list[dict]:
    """The build's segments once it resumes ``record`` at ``start`` towards ``steps``.

    An exact resume (the checkpoint's optimizer, the same target) continues the last segment; a
    fresh optimizer (resuming the committed folder: a work folder without a checkpoint) or a new
    step target starts a new one, so the record says how the weights came to be, e.g. 4,000 steps,
    then on to 9,000 from them with a fresh optimizer re-warmed over ``resume_warmup`` steps.
    ``work``: the new segment's work folder as the record names it (``work_label``); ``cooldown``:
    the running segment's cool-down share (a segment without one ran at the default).
    """
    segments = [dict(sg) for sg in record.get("segments") or []] or [
        {"from_step": 0, "steps": record["config"]["steps"], "optimizer": "fresh", "work": "build/base"}
    ]
    if fresh_optimizer:
        segments.append(
            {
                "from_step": start,
                "steps": steps,
                "optimizer": "fresh, re-warmed",
                "work": work,
            }
        )
    elif segments[-1]["steps"] != steps:
        segments.append(
            {"from_step": start, "steps": steps, "optimizer": "restored", "work": segments[-1]["work"]}
        )
    return _with_cooldown(segments, cooldown)


def _with_cooldown(segments: list[dict], cooldown: float) -> list[dict]:
    """The running (last) segment records a cool-down share other than the default."""
    if cooldown != BaseBuildConfig.cooldown:
        segments[-1]["cooldown"] = cooldown
    else:
        segments[-1].pop("cooldown", None)
    return segments


def segment_command(segment: dict, seed: int, until: int | None = None, model: str = "") -> str:
    """The command that runs one segment (the first from the seed, a continuation in its own work).
    ``until``: the step the next segment starts from; a rebuild stops there (``--stop``), since the
    steps after it never reach the kept weights. ``model``: the flags that name another model than
    base (``model_flags``)."""
    cmd = f"python -m pipelines.base_model.build{model} --steps {segment['steps']} --seed {seed}"
    if segment["from_step"] == 0:
        cmd += " --from-seed"
    if until is not None and until < segment["steps"]:
        cmd += f" --stop {until}"
    if "cooldown" in segment:
        cmd += f" --cooldown {segment['cooldown']}"
    return cmd if segment["work"] == "build/base" else f"{cmd} --work {segment['work']}"


def rebuild_command(segments: list[dict], seed: int, model: str = "") -> str:
    """The commands that rebuild the kept weights from the seed, one per segment, joined by ``&&``."""
    untils = [sg["from_step"] for sg in segments[1:]] + [None]
    return " && ".join(segment_command(sg, seed, u, model) for sg, u in zip(segments, untils, strict=True))


def out_label(out: str | Path) -> str:
    """The model folder as the record names it: relative to the repository, else its name."""
    return _in_repo(out) or Path(out).name


def model_flags(cfg: BaseBuildConfig) -> str:
    """The flags a rebuild command needs beyond the segment's own: none for base; the corpus and the
    model folder for another model (base-refer: ``--corpus refer --out core/models/base-refer``)."""
    if cfg.corpus == "benchmark":
        return ""
    flags = f" --corpus {cfg.corpus} --out {out_label(cfg.out)}"
    if cfg.refer_images != BaseBuildConfig.refer_images:
        flags += f" --refer-images {cfg.refer_images}"
    return flags


def lr_at(step: int, cfg: BaseBuildConfig, warm_from: int) -> float:
    warm = cfg.warmup if warm_from == 0 else cfg.resume_warmup
    if step - warm_from < warm:
        return cfg.lr * (step - warm_from + 1) / warm
    start = int(cfg.steps * (1 - cfg.cooldown))
    if step >= start:
        return cfg.lr * max(0.0, (cfg.steps - step) / max(1, cfg.steps - start))
    return cfg.lr


def _curve_point(
    backend, step: int, held: list, train: list, max_new_tokens: int, held_tf: list, coord_ids
) -> dict:
    point = {"step": step}
    parts = {
        f: teacher_forced(backend, [e for e in held_tf if e.task == f], coord_ids) for f in ("rec", "ground")
    }
    for fam, tf in parts.items():
        point[f"heldout_{fam}_coord_nll"] = tf["coord_nll"]
        point[f"heldout_{fam}_coord_err"] = tf["coord_err"]
    n = max(1, sum(tf["coord_tokens"] for tf in parts.values()))
    point["heldout_coord_err"] = sum(tf["coord_err"] * tf["coord_tokens"] for tf in parts.values()) / n
    # the same answers, each under another sample's image: how much of the error the image removes
    blind = teacher_forced(backend, shuffled_images(held_tf), coord_ids)
    point["heldout_coord_err_shuffled"] = blind["coord_err"]
    for name, ex in (("heldout", held), ("train", train)):
        r = evaluate(backend, ex, batch_size=32, max_new_tokens=max_new_tokens)  # fixed: one curve
        for fam, task in (("rec", "rec"), ("ground", "ground")):
            rows = [s for s in r.samples if s.task == task]
            point[f"{name}_{fam}_miou"] = float(np.mean([s.iou for s in rows])) if rows else None
            point[f"{name}_{fam}_acc50"] = float(np.mean([s.iou >= 0.5 for s in rows])) if rows else None
        point[f"{name}_format"] = r.overall.format_rate
    return point


def build(cfg: BaseBuildConfig, log=print) -> Path:
    work, out = Path(cfg.work), Path(cfg.out)
    work.mkdir(parents=True, exist_ok=True)
    ckpt = work / "ckpt"
    torch.manual_seed(cfg.seed)
    start, curve, warm_from, best, seconds = 0, [], 0, None, 0.0
    carried: dict = {}  # the source record's notes that the build does not write (levers, previous)
    end = min(cfg.stop, cfg.steps) if cfg.stop > 0 else cfg.steps
    segments = _with_cooldown(
        [{"from_step": 0, "steps": cfg.steps, "optimizer": "fresh", "work": work_label(work, 0)}],
        cfg.cooldown,
    )
    src = None
    if (ckpt / "build.json").is_file():
        src = ckpt
    elif not cfg.from_seed and (out / "build.json").is_file():
        committed = json.loads((out / "build.json").read_text())
        if committed.get("step"):
            reached = max(committed["step"], committed.get("latest_step") or 0)
            if reached >= end:  # this segment is behind the committed build: nothing to do
                flag = f"--stop {end}" if cfg.stop else f"--steps {end}"
                log(f"{out}: built to step {reached} (kept {committed['step']}), not below {flag}")
                return out
            src = out
    if src is None:
        init = work / "init"
        build_tiny(
            "internvl",
            init,
            seed=cfg.seed,
            image_size=cfg.image_size,
            init_std=0.02,
            coord_tokens=True,
            max_tiles=cfg.max_tiles,
            **cfg.dims(),
        )
        backend = TransformersBackend.from_pretrained(init, name="base", device="cpu", dtype="float32")
        structured_init(backend.model, backend.tokenizer)
        backend.model.generation_config.max_new_tokens = 96
    else:
        backend = TransformersBackend.from_pretrained(src, name="base", device="cpu", dtype="float32")
        state = json.loads((src / "build.json").read_text())
        start, best, seconds = state["step"], state.get("best"), state.get("seconds", 0.0)
        # the committed folder's curve runs past its (best) weights: keep the points those weights saw
        curve = [pt for pt in state["curve"] if pt["step"] <= start]
        warm_from = 0 if src == ckpt else start
        carried = {k: v for k, v in state.items() if k not in RECORD_KEYS}
        segments = continued(state, start, cfg.steps, src != ckpt, work_label(work, start), cfg.cooldown)
        log(f"resuming from {src} at step {start}")
    model = backend.model
    held_all = world(work, HELDOUT_SEED, cfg.quick_worlds, cfg.corpus, cfg.refer_images)
    maps = head = None
    if cfg.aux_weight > 0:  # the category list is the held-out world's (every generator category)
        maps = SceneMaps(
            sorted({e.category for e in held_all if e.category}), token_grid(model), cfg.aux_boxes
        )
        torch.manual_seed(cfg.seed + 1)
        head = torch.nn.Linear(model.config.text_config.hidden_size, maps.outputs)
    params = list(model.parameters()) + (list(head.parameters()) if head is not None else [])
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.98))
    if src == ckpt and (ckpt / "optimizer.pt").is_file():
        extra = torch.load(ckpt / "optimizer.pt", weights_only=True)
        opt.load_state_dict(extra["opt"])
        if head is not None and "aux_head" in extra:
            head.load_state_dict(extra["aux_head"])
        torch.set_rng_state(extra["torch_rng"])
    held = eval_draw([e for e in held_all if e.split != "train"], cfg.eval_n, cfg.seed)
    held_tf = eval_draw([e for e in held_all if e.split != "train"], cfg.tf_n, cfg.seed + 1)
    pools: dict[int, list] = {}
    pool: list = []
    coord_ids = torch.tensor(backend.tokenizer.convert_tokens_to_ids(COORD_TOKENS))

    def state(step: int) -> dict:
        return carried | {
            "command": rebuild_command(segments, cfg.seed, model_flags(cfg)),
            "segments": segments,
            "config": asdict(cfg) | {"out": out_label(cfg.out), "work": segments[-1]["work"]},
            "world_seeds": [WORLD_SEED0, WORLD_SEED0 + step // cfg.world_steps],
            "heldout_seed": HELDOUT_SEED,
            "parameters": sum(p.numel() for p in model.parameters()),
            "step": step,
            "best": best,
            "curve": curve,
            "seconds": seconds,
        }

    t_last = time.perf_counter()
    ema: dict[str, float] = {}  # loss and its parts, 0.98 exponential moving averages
    for step in range(start, end):
        w = step // cfg.world_steps
        for old in [k for k in pools if k <= w - cfg.pool]:
            del pools[old]
            shutil.rmtree(work / "worlds" / str(WORLD_SEED0 + old), ignore_errors=True)
        wanted = range(max(0, w - cfg.pool + 1), w + 1)
        if any(k not in pools for k in wanted):  # the pool changes once per world_steps, not per step
            for k in wanted:
                if k not in pools:
                    pools[k] = world(work, WORLD_SEED0 + k, cfg.quick_worlds, cfg.corpus, cfg.refer_images)
                    if maps is not None:
                        maps.add_world(pools[k])
            pool = [e for k in sorted(pools) for e in pools[k]]
        rng = np.random.default_rng([cfg.seed, step])
        batch = [pool[i] for i in rng.integers(0, len(pool), cfg.batch_size)]
        lr = lr_at(step, cfg, warm_from)
        for g in opt.param_groups:
            g["lr"] = lr
        model.train()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.autocast):
            aux = (maps, head, cfg.aux_weight) if maps is not None else None
            loss, parts = build_loss(
                backend, batch, cfg.coord_sigma, coord_ids, cfg.sorted_boxes, aux, cfg.route_weight
            )
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        opt.step()
        for k, v in {"loss": loss.item(), **parts}.items():
            ema[k] = v if k not in ema else 0.98 * ema[k] + 0.02 * v
        done = step + 1
        now = time.perf_counter()
        seconds += now - t_last
        t_last = now
        if done % 50 == 0:
            log(
                f"step {done}/{cfg.steps} "
                + " ".join(f"{k} {v:.4f}" for k, v in ema.items())
                + f" lr {lr:.2e} world {WORLD_SEED0 + w} {seconds / 60:.1f} min"
            )
        if done % cfg.eval_every == 0 or done == end:
            model.eval()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.autocast):
                train_draw = eval_draw(pools[w], cfg.eval_n, cfg.seed + done)
                point = _curve_point(backend, done, held, train_draw, 96, held_tf, coord_ids)
            point.update({f"{k}_ema": v for k, v in ema.items()})  # loss_ema, coord_nll_ema, aux_ema
            point["lr"] = lr
            curve.append(point)
            log(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in point.items()}))
            score = (point["heldout_rec_miou"] or 0.0) + (point["heldout_ground_miou"] or 0.0)
            if best is None or score > best["score"]:
                best = {"step": done, "score": score}
                _save(backend, out, state(done), dtype=torch.bfloat16)
                log(f"best held-out so far: step {done} -> {out}")
            else:
                # keep the committed folder's curve current, weights stay the best
                rec = json.loads((out / "build.json").read_text())
                rec["curve"], rec["latest_step"] = curve, done
                write_file_atomic(out / "build.json", json.dumps(rec, indent=1) + "\n")
            t_last = time.perf_counter()
        if done % cfg.ckpt_every == 0 or done == end:
            _save(backend, ckpt, state(done), opt, head=head)
            t_last = time.perf_counter()
    return out


def build_command(**options) -> int:
    print(build(replace(BaseBuildConfig(), **options)))
    return 0


# one option per BaseBuildConfig field, its default the field's (``--from-seed`` / ``--no-from-seed``
# for a flag): the signature is the dataclass's, so a new field is an option without a second list
build_command.__signature__ = inspect.Signature(
    [
        inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=v, annotation=type(v))
        for f, v in ((f, getattr(BaseBuildConfig(), f.name)) for f in fields(BaseBuildConfig))
    ]
)
app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])
app.command()(build_command)


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    raise SystemExit(main())
