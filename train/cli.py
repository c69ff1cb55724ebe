"""`train`: the command line around the training recipes.

The recipes (torch, transformers) are imported in their command, so that `train --help` is quick.
"""

from __future__ import annotations

import os
from datetime import datetime
from pathlib import Path
from typing import Annotated

import typer

from core.cli_options import EngineOpt, TensorParallelOpt, WorkspaceOpt, console, fail, os_error
from core.errors import CurateError
from core.workspace import Workspace, WorkspaceError, write_file_atomic
from train.curriculum import from_examples, load_curriculum
from train.data import from_workspace, load_manifest

app = typer.Typer(
    help="Train grounding models on curated manifests: GRPO (run), the SFT baseline (sft), evaluation (eval).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


RunIdOpt = Annotated[
    str | None,
    typer.Option(help="Run folder name (default: a new <kind>-YYYYmmdd-HHMMSS, as train run names runs)."),
]
OverwriteOpt = Annotated[bool, typer.Option(help="Replace the finished output of this --run-id / --out.")]


def run_folder(root: Path, kind: str, run_id: str | None, out: Path | None = None) -> Path:
    """``out``, ``root/run_id``, or a new ``root/<kind>-<timestamp>`` (``-2``, ``-3`` ... when that
    second is taken), created here so that no other invocation takes it."""
    if out is not None and run_id is not None:
        fail("give --run-id or --out (not both)")
    if out is not None:
        return out
    if run_id is not None:
        if Path(run_id).name != run_id or run_id in ("", ".", ".."):
            fail(f"--run-id {run_id!r}: give a plain folder name")
        return root / run_id
    stamp = datetime.now().strftime(f"{kind}-%Y%m%d-%H%M%S")
    root.mkdir(parents=True, exist_ok=True)
    n = 1
    while True:
        path = root / (stamp if n == 1 else f"{stamp}-{n}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            n += 1


def load_examples(manifest: list[Path] | None, dataset: str | None, split: str | None, ws: Workspace):
    if manifest:
        return [e for m in manifest for e in load_manifest(m)]
    if dataset is None:
        fail("give --manifest FILE (repeatable) or --dataset D [--split S]")
    return from_workspace(ws, dataset, split)


@app.command()
def sft(
    manifest: Annotated[
        list[Path] | None,
        typer.Option(help="Stage manifest parquet (repeatable: stages in order, as train run)."),
    ] = None,
    plan: Annotated[
        Path | None,
        typer.Option(help="plan.json from `curate manifest`: GRPO's stages, mix and m(t), step by step."),
    ] = None,
    dataset: Annotated[
        str | None, typer.Option(help="Or: every sample of this dataset in the workspace.")
    ] = None,
    split: Annotated[str | None, typer.Option(help="With --dataset: only this split.")] = None,
    model: Annotated[
        str, typer.Option(help="'base' (default), 'tiny', a local folder or a hub id.")
    ] = "base",
    run_id: RunIdOpt = None,
    out: Annotated[
        Path | None, typer.Option(help="Run folder (default <workspace>/runs/sft/<run-id>).")
    ] = None,
    overwrite: OverwriteOpt = False,
    steps: Annotated[
        int, typer.Option(help="Optimizer steps (a plan is scaled to them, as by train run).")
    ] = 500,
    batch_size: Annotated[
        int,
        typer.Option(
            help="Examples per step (GRPO's prompts per step, batch-size / group-size, to match it)."
        ),
    ] = 16,
    lr: Annotated[float, typer.Option(help="Peak learning rate (10% warm-up, then cosine).")] = 1e-5,
    seed: Annotated[int, typer.Option(help="Seed of the sampler (GRPO's: the same rows) and torch.")] = 0,
    coord_sigma: Annotated[
        float,
        typer.Option(
            help="0: one-hot cross-entropy; > 0: each coordinate token's target is a Gaussian this "
            "many units wide (models that write a coordinate 0-1000 as one token, like the embedded ones)."
        ),
    ] = 0.0,
    snapshot_every: Annotated[
        int,
        typer.Option(
            help="Keep the model every N steps in snapshots/step-<N>/model/ (0: none), for a val curve."
        ),
    ] = 0,
    trust_remote_code: Annotated[bool, typer.Option(help="Allow the model repo's own code to run.")] = False,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Supervised fine-tuning on GRPO's schedule (the paper's SFT baseline): with the same --plan or
    --manifest, steps, seed and prompts per step it draws the prompts `train run` draws. Writes
    <workspace>/runs/sft/<run-id>/ (config.toml, curriculum.json, metrics.jsonl, snapshots/, model/)."""
    from train.sft import SFTConfig, train_sft

    ws = Workspace(workspace)
    if sum(x is not None and x != [] for x in (manifest, plan, dataset)) != 1:
        fail("give --plan plan.json, --manifest FILE (repeatable) or --dataset D [--split S] (one of them)")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and run_id is None and out is None:
        fail("under several processes name the run with --run-id (each would pick its own timestamp)")
    folder = None
    try:
        if dataset is not None:
            data = from_examples(from_workspace(ws, dataset, split), steps, f"dataset {dataset}")
        else:
            data = load_curriculum(plan, manifest or (), steps)
        folder = run_folder(ws.root / "runs" / "sft", "sft", run_id, out)
        cfg = SFTConfig(
            model=model,
            out=str(folder),
            steps=steps,
            batch_size=batch_size,
            lr=lr,
            seed=seed,
            trust_remote_code=trust_remote_code,
            coord_sigma=coord_sigma,
            snapshot_every=snapshot_every,
        )
        path = train_sft(data, cfg, log=console.print, overwrite=overwrite)
    except (CurateError, ValueError, FloatingPointError, OSError) as e:
        if out is None and run_id is None and folder is not None and not any(folder.iterdir()):
            folder.rmdir()  # the new run failed before writing anything: leave no empty folder
        fail(os_error(e) if isinstance(e, OSError) else str(e))
    if int(os.environ.get("RANK", "0")) == 0:  # under a launcher, process 0 reports
        console.print(f"run {folder.name}: saved {path}")


# `train run`'s options (one alias each: the command's signature stays one line per option)
ManifestOpt = Annotated[
    list[Path] | None, typer.Option(help="Stage manifest parquet (repeatable: stages in order).")
]
PlanOpt = Annotated[Path | None, typer.Option(help="plan.json from `curate manifest`: stages, mix, m(t).")]
ModelOpt = Annotated[
    str | None, typer.Option(help="'base', 'tiny', a local folder or a hub id (default base).")
]
ConfigOpt = Annotated[
    Path | None, typer.Option(help="TOML file of GRPO settings (keys as in the run's config.toml).")
]
MaxStepsOpt = Annotated[int | None, typer.Option(help="Optimizer steps in all (default 5000).")]
ResumeOpt = Annotated[
    bool, typer.Option(help="Continue --run-id (default: the latest run) from its last checkpoint.")
]
RunIdOpt = Annotated[str | None, typer.Option(help="Run folder name under <workspace>/runs.")]
LrOpt = Annotated[
    float | None, typer.Option(help="Peak learning rate, 10% warm-up then cosine (default 5e-7).")
]
BatchSizeOpt = Annotated[int | None, typer.Option(help="Completions per step, all processes (default 32).")]
MicroBatchSizeOpt = Annotated[
    int | None, typer.Option(help="Completions per forward; below batch-size accumulates (default 8).")
]
RolloutBatchSizeOpt = Annotated[
    int | None,
    typer.Option(
        help="Completions per generation call, a multiple of micro-batch-size (default: one micro-batch)."
    ),
]
GroupSizeOpt = Annotated[
    int | None, typer.Option("--group-size", "-G", help="Answers per prompt (default 8).")
]
MaxNewTokensOpt = Annotated[
    int | None,
    typer.Option(help="Longest answer in tokens (default: a budget from each prompt's targets)."),
]
TemperatureOpt = Annotated[
    float | None,
    typer.Option(help="Sampling temperature; the ratio and KL use log-probs at it too (default 1.0)."),
]
BetaOpt = Annotated[float | None, typer.Option(help="KL coefficient; 0 loads no reference (default 0.04).")]
EpsilonOpt = Annotated[float | None, typer.Option(help="Ratio clip (default 0.2).")]
EpsilonHighOpt = Annotated[float | None, typer.Option(help="Upper ratio clip (default: epsilon).")]
NumIterationsOpt = Annotated[int | None, typer.Option(help="Steps per rollout batch (default 1).")]
LossLevelOpt = Annotated[
    str | None, typer.Option(help="Loss averaging: sequence or token (default sequence).")
]
LossTypeOpt = Annotated[
    str | None,
    typer.Option(
        help="grpo, bnpo, dapo, dr_grpo, gspo or cispo (docs/training.md; default: --loss-level's)."
    ),
]
IouWeightOpt = Annotated[float | None, typer.Option(help="Reward weight alpha of IoU (default 1.0).")]
FormatWeightOpt = Annotated[float | None, typer.Option(help="Reward weight beta of format (default 1.0).")]
CheckpointEveryOpt = Annotated[int | None, typer.Option(help="Steps between checkpoints (default 500).")]
GradVarEveryOpt = Annotated[
    int | None,
    typer.Option(help="Steps between policy-gradient variance estimates; 0: never (default 10)."),
]
SeedOpt = Annotated[int | None, typer.Option(help="Seed of sampling and data order (default 0).")]
CurriculumOpt = Annotated[
    str | None,
    typer.Option(
        help="offline: the manifests' tiers (default); online: re-tier from the run's own groups, "
        "defer groups without signal, quarantine label suspects (docs/training.md)."
    ),
]
RetierEveryOpt = Annotated[
    int | None,
    typer.Option(help="--curriculum online: also re-tier every N steps (default 0: stage starts)."),
]
RolloutEngineOpt = Annotated[
    str | None,
    typer.Option(
        help="Who samples: transformers (the trainer, default) or vllm (a vLLM worker per process, "
        "given the weights after each step; make vllm-env; docs/scale-out.md)."
    ),
]
IsCapOpt = Annotated[
    float | None,
    typer.Option(help="--engine vllm: cap of the sampler-mismatch importance weights (default 3.0)."),
]
IsLevelOpt = Annotated[
    str | None, typer.Option(help="--engine vllm: those weights per token or sequence (default token).")
]
StopAtOpt = Annotated[
    int | None, typer.Option(help="End this invocation after step N (checkpointed); --resume continues.")
]
ProgressOpt = Annotated[bool, typer.Option(help="Show the progress bar.")]
TrustRemoteCodeOpt = Annotated[bool | None, typer.Option(help="Allow the model repo's own code to run.")]


@app.command()
def run(
    manifest: ManifestOpt = None,
    plan: PlanOpt = None,
    model: ModelOpt = None,
    config: ConfigOpt = None,
    max_steps: MaxStepsOpt = None,
    resume: ResumeOpt = False,
    run_id: RunIdOpt = None,
    lr: LrOpt = None,
    batch_size: BatchSizeOpt = None,
    micro_batch_size: MicroBatchSizeOpt = None,
    rollout_batch_size: RolloutBatchSizeOpt = None,
    group_size: GroupSizeOpt = None,
    max_new_tokens: MaxNewTokensOpt = None,
    temperature: TemperatureOpt = None,
    beta: BetaOpt = None,
    epsilon: EpsilonOpt = None,
    epsilon_high: EpsilonHighOpt = None,
    num_iterations: NumIterationsOpt = None,
    loss_level: LossLevelOpt = None,
    loss_type: LossTypeOpt = None,
    iou_weight: IouWeightOpt = None,
    format_weight: FormatWeightOpt = None,
    checkpoint_every: CheckpointEveryOpt = None,
    grad_var_every: GradVarEveryOpt = None,
    seed: SeedOpt = None,
    curriculum: CurriculumOpt = None,
    retier_every: RetierEveryOpt = None,
    engine: RolloutEngineOpt = None,
    is_cap: IsCapOpt = None,
    is_level: IsLevelOpt = None,
    stop_at: StopAtOpt = None,
    progress: ProgressOpt = True,
    trust_remote_code: TrustRemoteCodeOpt = None,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """GRPO on curated manifests (rollout -> IoU + format reward -> group advantage -> clipped loss)."""
    from train.checkpoint import find_resumable
    from train.config import load_config
    from train.grpo import train_grpo

    ws = Workspace(workspace)
    flags = dict(
        manifests=tuple(str(m) for m in manifest) if manifest else None,
        plan=str(plan) if plan else None,
        model=model,
        run_id=run_id,
        max_steps=max_steps,
        lr=lr,
        batch_size=batch_size,
        micro_batch_size=micro_batch_size,
        rollout_batch_size=rollout_batch_size,
        group_size=group_size,
        max_new_tokens=max_new_tokens,
        temperature=temperature,
        beta=beta,
        epsilon=epsilon,
        epsilon_high=epsilon_high,
        num_iterations=num_iterations,
        loss_level=loss_level,
        loss_type=loss_type,
        iou_weight=iou_weight,
        format_weight=format_weight,
        checkpoint_every=checkpoint_every,
        seed=seed,
        grad_var_every=grad_var_every,
        curriculum=curriculum,
        retier_every=retier_every,
        engine=engine,
        is_cap=is_cap,
        is_level=is_level,
        trust_remote_code=trust_remote_code,
        runs_dir=str(ws.root / "runs"),
    )
    if manifest and not plan:
        flags["plan"] = ""  # --manifest given: a saved or configured plan no longer applies
    if plan and not manifest:
        flags["manifests"] = ()
    try:
        base = None
        if resume:
            run_dir = find_resumable(ws.root / "runs", run_id)
            base = load_config(run_dir / "config.toml")
            flags["run_id"] = run_dir.name
        cfg = load_config(config, base=base, **flags)
        result = train_grpo(
            cfg, resume=resume, stop_at=stop_at, log=console.print, progress=progress, console=console
        )
    except (CurateError, ValueError) as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    last = result.last
    if last and result.main:
        console.print(
            f"run {result.run_dir.name}: {result.steps_done} steps, last reward {last['reward']:.3f} "
            f"iou {last['iou']:.3f}; {result.run_dir}"
        )


@app.command("eval")
def eval_(
    model: Annotated[
        str, typer.Option(help="'base' (default), 'tiny', 'fake', a trained run's model folder or a hub id.")
    ] = "base",
    manifest: Annotated[list[Path] | None, typer.Option(help="Manifest parquet (repeatable).")] = None,
    dataset: Annotated[
        str | None, typer.Option(help="Or: every sample of this dataset in the workspace.")
    ] = None,
    split: Annotated[str | None, typer.Option(help="With --dataset: only this split.")] = None,
    run_id: RunIdOpt = None,
    out: Annotated[
        Path | None, typer.Option(help="Output folder (default <workspace>/runs/eval/<run-id>).")
    ] = None,
    overwrite: OverwriteOpt = False,
    batch_size: Annotated[int, typer.Option(help="Prompts per model call.")] = 8,
    max_new_tokens: Annotated[
        int | None, typer.Option(help="Longest answer in tokens (default: a budget from the targets).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed (decoding is greedy).")] = 0,
    trust_remote_code: Annotated[bool, typer.Option(help="Allow the model repo's own code to run.")] = False,
    engine: EngineOpt = "transformers",
    tensor_parallel_size: TensorParallelOpt = 1,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Acc@0.5 and mean IoU (rec), COCO AP and mean IoU (ground), per dataset/category/condition/size.
    Writes <workspace>/runs/eval/<run-id>/ (config.toml, eval.md, eval.json last)."""
    from core.config import config_toml
    from core.models.vllm_engine import load_engine
    from train.evaluate import EvalConfig, conditions_from_workspace, evaluate

    ws = Workspace(workspace)
    root = ws.root / "runs" / "eval"
    folder = run_folder(root, "eval", run_id, out) if out or run_id is not None else None
    if folder is not None and (folder / "eval.json").exists() and not overwrite:
        fail(
            f"eval run {folder.name} is finished ({folder / 'eval.json'}): "
            "pass another --run-id, or --overwrite to evaluate again"
        )
    cfg = EvalConfig(
        model=model,
        manifests=tuple(str(m) for m in manifest or ()),
        dataset=dataset,
        split=split,
        batch_size=batch_size,
        max_new_tokens=max_new_tokens,
        seed=seed,
        engine=engine,
        tensor_parallel_size=tensor_parallel_size,
        trust_remote_code=trust_remote_code,
    )
    try:
        examples = load_examples(manifest, dataset, split, ws)
        backend = load_engine(
            engine,
            model,
            trust_remote_code=trust_remote_code,
            batch_size=batch_size,
            tensor_parallel_size=tensor_parallel_size,
        )
        try:
            conditions = conditions_from_workspace(ws, [e.sample_id for e in examples])
        except WorkspaceError:  # a manifest evaluated without its workspace: conditions unknown
            conditions = None
        with console.status(f"evaluating {len(examples)} samples ..."):
            res = evaluate(
                backend,
                examples,
                batch_size=batch_size,
                max_new_tokens=max_new_tokens,
                seed=seed,
                conditions=conditions,
            )
    except (CurateError, ValueError) as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    try:
        folder = folder or run_folder(root, "eval", None)  # named once there is something to write
        folder.mkdir(parents=True, exist_ok=True)
        write_file_atomic(folder / "config.toml", config_toml(cfg, "resolved `train eval` config"))
        write_file_atomic(folder / "eval.md", res.to_markdown() + "\n")
        res.to_json(folder / "eval.json")  # last: a folder with eval.json is a finished evaluation
    except OSError as e:
        fail(os_error(e))
    console.print(res.to_markdown())
    console.print(f"run {folder.name}: wrote {folder / 'eval.json'} and eval.md")


@app.callback()
def main():
    """Train grounding models on curated manifests."""


if __name__ == "__main__":
    app()
