"""Regenerate the embedded tiny model (``core/models/tiny/``) from a seed, on CPU, offline.

    .venv/bin/python -m pipelines.base_model.tiny [--seed 0] [--steps 2500] [--out core/models/tiny]

1. generates and converts the embedded sample data into a scratch workspace;
2. builds a random-init tiny InternVL (byte-level BPE tokenizer, 112 px tiles, 16 image tokens);
3. runs ``train sft`` on the grounding (refer family) and driving *train* splits, so the model
   writes well-formed InternVL answers and localises easy objects but not hard ones;
4. saves model, processor and a ``build.json`` (seed, steps, data, final loss) into ``--out``.

CODA (val only) and BDD100K val are held out: the base model meets them first at scoring time,
as the paper's RefCOCO-trained base model meets CODA.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from core.cli_options import job_main
from core.models.backend import EMBEDDED_TINY
from core.models.tinymodel import build_tiny
from core.workspace import Workspace
from pipelines import curation
from train.data import from_workspace
from train.sft import SFTConfig, train_sft

TRAIN_SPLITS = [
    ("refcoco", "train"),
    ("refcoco+", "train"),
    ("refcocog", "train"),
    ("bdd100k", "train"),
    ("cctsdb", "train"),
]


def build(out: Path, seed: int = 0, steps: int = 2500, batch_size: int = 16, lr: float = 2e-3) -> Path:
    console = Console()
    with tempfile.TemporaryDirectory(prefix="tiny-build-") as tmp:
        ws = Workspace(Path(tmp) / "ws")
        curation.convert_all(ws, ws.root / "sample_data", console)
        examples = [e for d, s in TRAIN_SPLITS for e in from_workspace(ws, d, s)]
        console.print(f"SFT on {len(examples)} samples from {', '.join(f'{d}/{s}' for d, s in TRAIN_SPLITS)}")
        init = Path(tmp) / "init"
        build_tiny("internvl", init, seed=seed, init_std=0.02)
        stage = Path(tmp) / "sft"
        cfg = SFTConfig(model=str(init), out=str(stage), steps=steps, batch_size=batch_size, lr=lr, seed=seed)
        model_dir = train_sft(examples, cfg, log=console.print)
        last = [json.loads(x) for x in (stage / "metrics.jsonl").read_text().splitlines()][-1]
        (model_dir / "build.json").write_text(
            json.dumps(
                {
                    "command": f"python -m pipelines.base_model.tiny --seed {seed} --steps {steps}",
                    "family": "internvl",
                    "seed": seed,
                    "steps": steps,
                    "batch_size": batch_size,
                    "lr": lr,
                    "train_data": [f"{d}/{s}" for d, s in TRAIN_SPLITS],
                    "n_examples": len(examples),
                    "final_loss_ema": round(last["loss_ema"], 4),
                },
                indent=2,
            )
        )
        if out.exists():
            shutil.rmtree(out)
        shutil.copytree(model_dir, out)
    return out


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


@app.command()
def command(
    out: Annotated[Path, typer.Option(help="model folder")] = EMBEDDED_TINY,
    seed: int = 0,
    steps: int = 2500,
    batch_size: int = 16,
    lr: float = 2e-3,
) -> None:
    print(build(out, seed, steps, batch_size, lr))


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    raise SystemExit(main())
