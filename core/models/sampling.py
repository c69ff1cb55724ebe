"""Shared-prefix multi-sample generation and teacher-forced log-probs for vision-language models.

For B prompts and G samples each, ``sample`` runs the vision tower and the prompt prefill once per
prompt, repeats the KV cache to B*G rows and decodes the G continuations together. That is the work
``generate(num_return_sequences=G)`` repeats G times in its prefill (it copies the prompt before
prefilling) and G separate ``generate`` calls repeat entirely (vision tower included).

Log-probs. ``Rollout.logprobs`` holds, for every sampled token, the log-probability under the *raw*
policy: ``log_softmax`` of the model's logits at temperature 1, over the full vocabulary, before
suppression, temperature and top-p (what scoring records), and what ``completion_logprobs``
recomputes from a fresh forward (tests hold the two equal to 1e-4 in float32). Both teacher-forced
functions take ``temperature``: the log-probs of ``log_softmax(logits / temperature)``, the
distribution a sampler at that temperature draws from (as TRL computes them for its policy and
reference). ``prefix_logprobs`` gives the same numbers with the rollout's shared prefix (the GRPO
policy and reference forwards, at the run's sampling temperature). Top-p truncation is not
modelled: its renormalised log-probs are -inf for a token outside another model's nucleus, so the
GRPO trainer refuses ``top_p < 1``.

Positions. Prompts are left-padded. Text positions count real tokens only (``cumsum(mask) - 1``),
as ``generate`` does. Qwen2.5-VL uses 3-D mrope positions: the prompt's come from the model's own
``get_rope_index``; each later token sits at ``max(prompt position) + 1 + t``, i.e. its text index
plus the row's ``rope_delta``. Positions are computed per prompt row and repeated with the cache, so
the model's cached ``rope_deltas`` state is never relied on. Greedy decoding (temperature 0) equals
``model.generate(do_sample=False)`` token for token (tested for both tiny architectures).
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

# processor outputs that are not forward arguments of the text decoder
_TEXT_KEYS = ("input_ids", "attention_mask", "mm_token_type_ids")


@dataclass
class Rollout:
    """G sampled completions for each of B prompts, rows ordered prompt-major (b * G + g).

    tokens:   [B*G, T] int64, completion token ids; ``pad_id`` after a row's end
    logprobs: [B*G, T] float32, raw-policy log-prob of each token (0 where ``mask`` is False)
    mask:     [B*G, T] bool, True for real completion tokens (the EOS token included)
    finished: [B*G] bool, the row ended with an EOS token (False: cut at max_new_tokens)
    """

    tokens: torch.Tensor
    logprobs: torch.Tensor
    mask: torch.Tensor
    finished: torch.Tensor
    group_size: int
    eos_token_ids: tuple[int, ...] = ()

    @property
    def lengths(self) -> torch.Tensor:
        return self.mask.sum(-1)

    def mean_logprobs(self) -> torch.Tensor:
        """[B*G] mean token log-prob per completion (NaN for an empty one)."""
        n = self.lengths.to(torch.float32)
        return torch.where(n > 0, self.logprobs.sum(-1) / n.clamp(min=1), torch.full_like(n, float("nan")))

    def token_lists(self, strip_eos: bool = False) -> list[list[int]]:
        out = []
        for row, m, fin in zip(self.tokens.tolist(), self.mask.tolist(), self.finished.tolist(), strict=True):
            ids = [t for t, keep in zip(row, m, strict=True) if keep]
            if strip_eos and fin and ids:
                ids = ids[:-1]
            out.append(ids)
        return out


# ----------------------------------------------------------------------------------------------
# model plumbing
def _uses_mrope(model) -> bool:
    return hasattr(getattr(model, "model", None), "get_rope_index")


def _accepts(fn, name: str) -> bool:
    return name in inspect.signature(fn).parameters


def encode_images(model, inputs: dict[str, Any]) -> dict[str, Any] | None:
    """Run the vision tower once: ``{"image": encoder output}`` as the model's forward accepts it
    (``mm_encoder_outputs``), or None for a model without that interface."""
    base = model.base_model
    fn = getattr(base, "get_image_features", None)
    if fn is None or not _accepts(model.forward, "mm_encoder_outputs") or inputs.get("pixel_values") is None:
        return None
    params = inspect.signature(fn).parameters
    kwargs = {k: v for k, v in inputs.items() if k in params and k not in _TEXT_KEYS}
    return {"image": fn(**kwargs, return_dict=True)}


def expand_image_outputs(
    mm: dict[str, Any] | None, input_ids: torch.Tensor, image_token_id: int, group_size: int
):
    """Repeat each prompt's image features group_size times, to match ``input_ids.repeat_interleave(group_size)``.

    ``pooler_output`` is either a tensor [n_entries, seq, d] (InternVL: one entry per tile) or a list
    of [len_i, d] (Qwen2.5-VL: one per image); entries are grouped into prompts by matching their
    cumulative lengths to each row's placeholder count.
    """
    if mm is None or group_size == 1:
        return mm
    out = mm["image"]
    feats = out.pooler_output
    is_tensor = isinstance(feats, torch.Tensor)
    entries = list(feats.unbind(0)) if is_tensor else list(feats)
    per_row = (input_ids == image_token_id).sum(-1).tolist()
    groups, i = [], 0
    for n in per_row:
        group, got = [], 0
        while got < n:
            group.append(entries[i])
            got += entries[i].shape[0]
            i += 1
        if got != n:
            raise ValueError(f"image features ({got}) do not line up with placeholder tokens ({n})")
        groups.append(group)
    expanded = [e for g in groups for _ in range(group_size) for e in g]
    new = type(out)(**{key: out[key] for key in out.keys()})
    new.pooler_output = torch.stack(expanded, 0) if is_tensor else expanded
    return {**mm, "image": new}


def prompt_positions(model, inputs: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """(positions of the prompt tokens, position of the first new token per row).

    positions: [B, L] (1-D rope) or [3, B, L] (mrope); next: [B] int64.
    """
    mask = inputs["attention_mask"]
    text = (mask.long().cumsum(-1) - 1).clamp(min=0)
    if _uses_mrope(model) and inputs.get("image_grid_thw") is not None:
        kwargs = {
            "mm_token_type_ids": inputs.get("mm_token_type_ids"),
            "image_grid_thw": inputs.get("image_grid_thw"),
            "attention_mask": mask,
        }
        pos, deltas = model.model.get_rope_index(inputs["input_ids"], **kwargs)
        nxt = mask.long().sum(-1) + deltas.reshape(-1).to(mask.device)
        return pos, nxt
    if _uses_mrope(model):
        return text.unsqueeze(0).expand(3, -1, -1), mask.long().sum(-1)
    return text, mask.long().sum(-1)


def _step_positions(nxt: torch.Tensor, steps: torch.Tensor, mrope: bool) -> torch.Tensor:
    pos = nxt[:, None] + steps[None, :]  # [R, T]
    return pos.unsqueeze(0).expand(3, -1, -1) if mrope else pos


def _forward(model, mm, **kwargs):
    if mm is not None:
        kwargs["mm_encoder_outputs"] = mm
    return model(**kwargs)


def _pixel_kwargs(model, inputs: dict[str, Any], group_size: int) -> dict[str, Any]:
    """For models without ``mm_encoder_outputs``: pixel inputs repeated per row (one image each)."""
    extra = {key: v for key, v in inputs.items() if key not in _TEXT_KEYS}
    if group_size > 1:
        b = inputs["input_ids"].shape[0]
        for key, v in extra.items():
            if isinstance(v, torch.Tensor) and v.shape[0] == b:
                extra[key] = v.repeat_interleave(group_size, 0)
            elif isinstance(v, torch.Tensor):
                raise ValueError(f"cannot repeat input {key!r} of shape {tuple(v.shape)} per completion")
    return extra


# ----------------------------------------------------------------------------------------------
# sampling
def _top_p_filter(logits: torch.Tensor, top_p: float) -> torch.Tensor:
    """Keep the smallest set of tokens whose probability reaches top_p (at least one)."""
    sorted_logits, idx = logits.sort(-1, descending=True)
    probs = sorted_logits.softmax(-1)
    before = probs.cumsum(-1) - probs  # mass strictly above each token
    drop = before > top_p
    drop[:, 0] = False
    return logits.masked_fill(drop.scatter(-1, idx, drop), float("-inf"))


def _pick(
    logits: torch.Tensor,
    suppress: torch.Tensor,
    temperature: float,
    top_p: float,
    generator: torch.Generator | Sequence[torch.Generator] | None,
    group_size: int,
) -> torch.Tensor:
    """[B*G] the next token of every row: argmax at ``temperature <= 0``, else a draw from the
    suppressed, tempered, top-p filtered distribution (one generator per prompt, or one for all)."""
    proc = logits.index_fill(-1, suppress, float("-inf")) if suppress.numel() else logits
    if temperature is None or temperature <= 0:
        return proc.argmax(-1)
    proc = proc / temperature
    if top_p < 1.0:
        proc = _top_p_filter(proc, top_p)
    probs = proc.softmax(-1)
    if isinstance(generator, Sequence):
        # One generator per prompt: a prompt's samples do not depend on its batch-mates.
        return torch.cat(
            [
                torch.multinomial(probs[i * group_size : (i + 1) * group_size], 1, generator=gi)
                for i, gi in enumerate(generator)
            ]
        ).squeeze(-1)
    return torch.multinomial(probs, 1, generator=generator).squeeze(-1)


def _prefill(model, inputs: dict[str, Any], group_size: int):
    """The vision tower and the prompt once per prompt, the KV cache then repeated to B*G rows:
    (cache, last logits [B*G, V], attention mask [B*G, L], next position [B*G])."""
    ids, mask = inputs["input_ids"], inputs["attention_mask"]
    pos, nxt = prompt_positions(model, inputs)
    mm = encode_images(model, inputs)
    extra = {} if mm is not None else _pixel_kwargs(model, inputs, 1)
    out = _forward(
        model,
        mm,
        input_ids=ids,
        attention_mask=mask,
        position_ids=pos,
        use_cache=True,
        logits_to_keep=1,
        **extra,
    )
    cache = out.cache
    cache.batch_repeat_interleave(group_size)  # [B, ...] -> [B*G, ...]: the G samples share the prefix
    logits = out.logits[:, -1].float().repeat_interleave(group_size, 0)  # [B*G, V]
    return cache, logits, mask.repeat_interleave(group_size, 0), nxt.repeat_interleave(group_size, 0)


@torch.no_grad()
def sample(
    model,
    inputs: dict[str, Any],
    group_size: int,
    *,
    max_new_tokens: int = 48,
    temperature: float = 1.0,
    top_p: float = 1.0,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
    eos_token_ids: Sequence[int] = (),
    suppress_token_ids: Sequence[int] = (),
    pad_token_id: int = 0,
) -> Rollout:
    """Sample ``group_size`` completions for every prompt of a processor batch, sharing each prompt's prefill.

    ``inputs``: the processor's output for B prompts, left-padded, on the model's device.
    ``generator``: one for the batch, or one per prompt (B of them). ``temperature <= 0`` is greedy
    (argmax of the suppressed logits). Rows that emit an EOS id stop
    (their later tokens are ``pad_token_id`` with mask False); the loop ends when all rows have.
    """
    if group_size < 1:
        raise ValueError(f"group_size must be >= 1, got {group_size}")
    ids, mask = inputs["input_ids"], inputs["attention_mask"]
    if not bool(mask[:, -1].all()):
        raise ValueError("prompts must be left-padded (the last position of every row must be a real token)")
    if isinstance(generator, Sequence) and len(generator) != ids.shape[0]:
        raise ValueError(f"{len(generator)} generators for {ids.shape[0]} prompts")
    b, device = ids.shape[0], ids.device
    rows = b * group_size
    mrope = _uses_mrope(model)
    cache, logits, mask, nxt = _prefill(model, inputs, group_size)

    eos = torch.tensor(sorted(set(eos_token_ids)), dtype=torch.long, device=device)
    suppress = torch.tensor(sorted(set(suppress_token_ids)), dtype=torch.long, device=device)
    done = torch.zeros(rows, dtype=torch.bool, device=device)
    toks, lps, valid = [], [], []
    ones = torch.ones(rows, 1, dtype=mask.dtype, device=device)
    # The rows the model still runs: an ended row leaves the batch (and the cache), so a batch costs
    # the tokens its answers take, not its longest answer times its rows (about half of it in the
    # make curate runs). Sampling still sees every row (an ended row keeps its last logits), so each
    # generator draws as many numbers as before and the answers do not change.
    active = torch.arange(rows, device=device)
    for t in range(max_new_tokens):
        raw = logits.log_softmax(-1)  # [B*G, V] raw policy
        tok = _pick(logits, suppress, temperature, top_p, generator, group_size)
        live = ~done
        tok = torch.where(live, tok, torch.full_like(tok, pad_token_id))
        lp = torch.where(live, raw.gather(-1, tok[:, None]).squeeze(-1), torch.zeros_like(logits[:, 0]))
        toks.append(tok)
        lps.append(lp)
        valid.append(live)
        if eos.numel():
            done = done | (live & torch.isin(tok, eos))
        if t == max_new_tokens - 1 or bool(done.all()):
            break
        keep = (~done[active]).nonzero().squeeze(-1)
        if keep.numel() < active.numel():
            active, mask, nxt = active[keep], mask[keep], nxt[keep]
            cache.batch_select_indices(keep)
        mask = torch.cat([mask, ones[: active.numel()]], -1)
        step = torch.full((1,), t, dtype=torch.long, device=device)
        out = model(
            input_ids=tok[active, None],
            attention_mask=mask,
            position_ids=_step_positions(nxt, step, mrope),
            cache=cache,
            use_cache=True,
        )
        cache = out.cache
        logits = logits.index_copy(0, active, out.logits[:, -1].float())  # [B*G, V]

    if toks:
        tokens, logprobs, valid_m = torch.stack(toks, 1), torch.stack(lps, 1), torch.stack(valid, 1)
    else:
        tokens = torch.zeros(rows, 0, dtype=torch.long, device=device)
        logprobs = torch.zeros(rows, 0, dtype=torch.float32, device=device)
        valid_m = torch.zeros(rows, 0, dtype=torch.bool, device=device)
    return Rollout(tokens, logprobs, valid_m, done, group_size, tuple(int(e) for e in eos.tolist()))


# ----------------------------------------------------------------------------------------------
# teacher forcing
def _check_completions(ids: torch.Tensor, completions: torch.Tensor, group_size: int) -> int:
    """The completions' length T, once their rows are checked to be group_size per prompt."""
    if completions.shape[0] != ids.shape[0] * group_size:
        raise ValueError(f"{completions.shape[0]} completions for {ids.shape[0]} prompts x {group_size}")
    return completions.shape[1]


def completion_logprobs(
    model,
    inputs: dict[str, Any],
    completions: torch.Tensor,
    completion_mask: torch.Tensor,
    group_size: int,
    temperature: float = 1.0,
) -> torch.Tensor:
    """[B*G, T] log-prob of each completion token given its prompt at ``temperature`` (1: the raw
    policy), 0 where masked.

    ``completions`` [B*G, T] are right-padded, rows prompt-major like ``Rollout``; the vision tower
    runs once per prompt and its features are repeated. Gradients flow when enabled (the trainer's
    policy forward); wrap in ``torch.no_grad()`` for scoring.
    """
    if completions.shape[1] == 0:
        _check_completions(inputs["input_ids"], completions, group_size)
        return torch.zeros(completions.shape, dtype=torch.float32, device=completions.device)
    logits = completion_logits(model, inputs, completions, completion_mask, group_size)
    lp = (logits / temperature).log_softmax(-1).gather(-1, completions[..., None]).squeeze(-1)
    return lp * completion_mask.to(lp.dtype)


def completion_logits(
    model, inputs: dict[str, Any], completions: torch.Tensor, completion_mask: torch.Tensor, group_size: int
) -> torch.Tensor:
    """[B*G, T, V] fp32 next-token logits at each completion position (teacher forcing, T >= 1):
    what ``completion_logprobs`` gathers from, and what a loss over the whole vocabulary reads."""
    ids, pmask = inputs["input_ids"], inputs["attention_mask"]
    t = _check_completions(ids, completions, group_size)
    mrope = _uses_mrope(model)
    pos, nxt = prompt_positions(model, inputs)
    mm = encode_images(model, inputs)
    extra = {} if mm is not None else _pixel_kwargs(model, inputs, group_size)
    mm = expand_image_outputs(mm, ids, model.config.image_token_id, group_size) if mm is not None else None

    bdim = 1 if pos.ndim == 3 else 0
    steps = torch.arange(t, device=ids.device)
    full_pos = torch.cat(
        [
            pos.repeat_interleave(group_size, bdim),
            _step_positions(nxt.repeat_interleave(group_size, 0), steps, mrope),
        ],
        -1,
    )
    cmask = completion_mask.to(pmask.dtype)
    out = _forward(
        model,
        mm,
        input_ids=torch.cat([ids.repeat_interleave(group_size, 0), completions], -1),
        attention_mask=torch.cat([pmask.repeat_interleave(group_size, 0), cmask], -1),
        position_ids=full_pos,
        use_cache=False,
        logits_to_keep=t + 1,
        **extra,
    )
    return out.logits[:, :-1].float()  # position L-1+j predicts completion token j


def prefix_logprobs(
    model,
    inputs,
    completions: torch.Tensor,
    mask: torch.Tensor,
    group_size: int,
    call=None,
    temperature: float = 1.0,
) -> torch.Tensor:
    """[B*G, T] log-prob of each completion token at ``temperature``, the prompt run once per prompt.

    The same numbers as ``completion_logprobs`` (tests hold them equal), with the work of
    the rollout's shared prefix: the vision tower and the prompt's layers run on B rows with the
    KV cache kept, the cache is repeated to B*G rows, and only the completion tokens run on B*G
    rows. Gradients flow through the repeated cache back into the prompt and the image. ``call``:
    the module to run the completion forward through (the DDP wrapper, so that gradients are
    synchronised; a second forward through it before one backward would upset DDP's bookkeeping).
    """
    ids, pmask = inputs["input_ids"], inputs["attention_mask"]
    t = _check_completions(ids, completions, group_size)
    if t == 0:
        return torch.zeros(completions.shape, dtype=torch.float32, device=completions.device)
    # [B*G, V] first: predicts completion token 0; the cache repeated to B*G rows, differentiable
    cache, first, pmask_g, nxt_g = _prefill(model, inputs, group_size)
    steps = torch.arange(t, device=ids.device)
    rest = (call or model)(
        input_ids=completions,
        attention_mask=torch.cat([pmask_g, mask.to(pmask.dtype)], -1),
        position_ids=_step_positions(nxt_g, steps, _uses_mrope(model)),
        cache=cache,
        use_cache=True,
        logits_to_keep=t,
    )
    logits = torch.cat([first[:, None], rest.logits[:, :-1].float()], 1)  # [B*G, T, V]
    lp = (logits / temperature).log_softmax(-1).gather(-1, completions[..., None]).squeeze(-1)  # [B*G, T]
    return lp * mask.to(lp.dtype)
