"""`train run`'s record (train_rollouts) and `--curriculum online`: the state rules on synthetic
groups, today's offline order pinned, short real runs with the embedded tiny model, kill -9."""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

import data_schemas as ds
from core.workspace import Workspace
from train.config import GRPOConfig
from train.curriculum import Block, Curriculum, CurriculumSampler, Stage
from train.data import Example, from_workspace
from train.online import AgreementRule, Group, OnlineSampler, OnlineState, read_parts

REPO = Path(__file__).resolve().parents[1]
BIN = REPO / ".venv" / "bin"
runner = CliRunner()


# ----------------------------------------------------------------------------------------------
# a synthetic curriculum: 12 samples tiered by S_diff, two stages
def ex(i: int, tier: str, s: float) -> Example:
    return Example(
        f"s{i:02d}", "coda" if i % 3 else "bdd100k", "train", "rec", f"/none/{i}.jpg", 100, 80,
        f"car {i}", "car", [[1.0, 2.0, 30.0, 40.0]], tier, s, 1, 1.0,
    )  # fmt: skip


def synthetic() -> Curriculum:
    rows = [ex(i, ("easy", "medium", "hard")[i * 3 // 12], i / 12) for i in range(12)]
    w1 = np.array([1.0 if r.tier == "easy" else 0.0 for r in rows])
    w2 = np.array([1.0 + i for i in range(12)])
    return Curriculum(
        [
            Stage(1, "a", "a", rows, 0, 5, [Block(0, 5, w1 / w1.sum())]),
            Stage(2, "b", "b", rows, 5, 10, [Block(5, 8, w2 / w2.sum()), Block(8, 10, np.full(12, 1 / 12))]),
        ],
        10,
    )


def cfg(**kw) -> GRPOConfig:
    base = dict(manifests=("m",), max_steps=10, batch_size=16, micro_batch_size=8, group_size=4, seed=7)
    return GRPOConfig(**{**base, **kw})


def group(sid, slot=0, iou=(0.0, 0.2, 0.4, 0.6), zero=False, consensus=None, parsed=1.0, p_sem=1.0) -> Group:
    iou = np.asarray(iou, dtype=np.float64)
    mean, var = float(iou.mean()), float(iou.var())
    s_diff = 0.75 * (1 - mean + 0.5 * var) + 0.25 * (1 - p_sem)  # the paper's D, default weights
    return Group(
        slot, sid, mean, var, float(iou.max()), float(iou.min()), p_sem, s_diff, parsed, zero, consensus
    )


TODAY = "9da19c5bf625a21cc3d26e45ab8b66d2891438823e3abf7da1e7497ca4d72f24"  # sha256 of today's draws


def test_offline_mode_draws_todays_order_exactly():
    base = CurriculumSampler(synthetic(), 7)
    ids = [e.sample_id for t in range(10) for e in base.draw(t, 4)]
    assert hashlib.sha256(",".join(ids).encode()).hexdigest() == TODAY
    sampler = OnlineSampler(synthetic(), cfg())
    got = []
    for t in range(10):
        got += [e.sample_id for e in sampler.draw(t, 4)]
        sampler.online.update(t + 1, [group(got[-4], zero=True)])  # updates never change offline draws
    assert got == ids
    assert sampler.online.states[sampler.online.index[got[-4]]].status == "active"  # no deferral offline


def test_a_learned_sample_moves_from_hard_to_easy_at_the_next_boundary():
    st = OnlineState(synthetic(), cfg(curriculum="online", hysteresis=0.05))
    hard = st.states[st.index["s11"]]
    assert hard.tier == "hard"
    for t in range(1, 6):  # the policy gets it right, five times
        st.update(t, [group("s11", iou=(0.95, 1.0, 0.97, 1.0))])
    assert hard.tier == "hard" and hard.online_s_diff < 0.05 and hard.n_updates == 5
    st.prepare(5)  # step 5: still stage 1, no boundary
    assert hard.tier == "hard"
    st.prepare(6)  # step 6 = 0-based 5, stage 2's start
    assert hard.tier == "easy"
    assert [(e["event"], e["from_tier"], e["to_tier"]) for e in st.events if e["sample_id"] == "s11"] == [
        ("demote", "hard", "easy")
    ]
    # hysteresis: a sample just past a cut stays where it is
    st2 = OnlineState(synthetic(), cfg(curriculum="online", hysteresis=0.5))
    for t in range(1, 6):
        st2.update(t, [group("s11", iou=(0.95, 1.0, 0.97, 1.0))])
    st2.prepare(6)
    assert st2.states[st2.index["s11"]].tier == "hard" and not st2.events


def test_a_deferred_sample_is_retried_within_the_cap():
    c = cfg(curriculum="online", defer_after=1, defer_steps=2, defer_cap=2)
    sampler = OnlineSampler(synthetic(), c)
    st = sampler.online
    i = st.index["s00"]
    s = st.states[i]
    st.update(1, [group("s00", iou=(1.0,) * 4, zero=True)])
    assert s.status == "deferred" and s.deferred_until == 4 and s.reason.startswith("no_signal_right")
    for step0 in (1, 2):  # steps 2 and 3: sits out, its expected answers counted as saved
        drawn = sampler.draw(step0, 4)
        assert "s00" not in {e.sample_id for e in drawn}
    assert s.rollouts_saved > 0
    sampler.draw(3, 4)  # step 4: retried
    assert s.status == "active" and st.events[-1]["event"] == "retry"
    w, _ = st.weights(3)
    assert w[i] > 0
    st.update(4, [group("s00", iou=(1.0,) * 4, zero=True)])
    assert s.status == "deferred" and s.n_deferrals == 2
    st.prepare(7)
    st.update(7, [group("s00", iou=(1.0,) * 4, zero=True)])  # the cap: drawn as usual from now on
    assert s.status == "active" and any(e["event"] == "defer_cap" for e in st.events)
    st.update(8, [group("s00", iou=(0.0, 1.0, 0.5, 1.0))])  # a group with signal resets the count
    assert s.n_deferrals == 0 and s.zero_streak == 0
    # the state survives a checkpoint round trip exactly
    other = OnlineSampler(synthetic(), c)
    other.load_state(sampler.state())
    assert (
        other.online.states == st.states and other.rng.bit_generator.state == sampler.rng.bit_generator.state
    )


def test_a_label_suspect_is_quarantined_instead_of_promoted_to_hard():
    st = OnlineState(synthetic(), cfg(curriculum="online", hysteresis=0.0))
    g = group("s01", iou=(0.0, 0.05, 0.0, 0.1), consensus=0.9, p_sem=0.0)
    assert AgreementRule()(g).startswith("answers_agree_off_label")
    for t in range(1, 5):  # both now miss every time; s01's answers agree with each other
        st.update(t, [g, group("s02", 1, iou=(0.0, 0.0, 0.1, 0.0), consensus=0.1, p_sem=0.0)])
    st.prepare(6)
    a, b = st.states[st.index["s01"]], st.states[st.index["s02"]]
    assert a.status == "quarantined" and a.reason.startswith("answers_agree_off_label")
    assert b.status == "active" and b.tier == "hard"  # disagreeing misses: hard, not mislabelled
    w, _ = st.weights(5)
    assert w[st.index["s01"]] == 0


def synthetic_training_run(ws: Workspace, run_id: str = "online-demo", steps: int = 12) -> None:
    """A training run's record without a model: 24 CODA samples with made-up S_diff, groups whose
    IoUs are a fixed function of the sample and the step, folded as `train run` folds its parts
    (what the cookbook's training question answers on)."""
    from train.curriculum import from_examples
    from train.online import OnlineSampler

    rows = from_workspace(ws, "coda", None, check_images=False)[:24]
    rows = [
        replace(r, tier=("easy", "medium", "hard")[i * 3 // 24], s_diff=i / 24) for i, r in enumerate(rows)
    ]
    c = cfg(curriculum="online", run_id=run_id, max_steps=steps, retier_every=4, defer_steps=3)
    sampler = OnlineSampler(from_examples(rows, steps), c)
    st = sampler.online
    hist, events = [st.rows(0, run_id, range(len(st.states)))], []
    for t in range(1, steps + 1):
        drawn = sampler.draw(t - 1, 4)
        groups = []
        for slot, e in enumerate(drawn):
            h = int(hashlib.sha256(e.sample_id.encode()).hexdigest()[:4], 16) % 5
            iou = (1.0,) * 4 if h == 0 else tuple(min(1.0, (h + j) * t / 40) for j in range(4))
            groups.append(group(e.sample_id, slot, iou=iou, zero=h == 0, p_sem=0.5))
        st.update(t, groups)
        hist.append(st.rows(t, run_id, sorted(st.changed)))
        events += [{"run_id": run_id, **ev} for ev in st.events]
        st.events.clear()
        st.changed.clear()
    from core.workspace import now, replace_rows

    run = dict(run_id=run_id, curriculum="online", model="synthetic", max_steps=steps, group_size=4,
               steps_recorded=steps, folded_at=now(), config="")  # fmt: skip
    with ws.connect() as con:
        replace_rows(
            con,
            {"run_id": run_id},
            {
                "train_rollouts": ds.TRAIN_ROLLOUTS.empty_table(),
                "train_difficulty": pa.concat_tables(hist),
                "train_events": pa.Table.from_pylist(events, schema=ds.TRAIN_EVENTS),
                "train_runs": pa.Table.from_pylist([run], schema=ds.TRAIN_RUNS),
            },
        )


# ----------------------------------------------------------------------------------------------
# real runs with the embedded tiny model
def write_manifest(rows, path: Path) -> Path:
    pq.write_table(pa.Table.from_pylist([r.__dict__ for r in rows], schema=ds.MANIFEST), path)
    return path


@pytest.fixture(scope="module")
def manifests(sample_workspace, tmp_path_factory) -> list[Path]:
    """Two stages of 6 refcoco rows each, tiered easy / hard by a made-up S_diff."""
    rows = from_workspace(sample_workspace, "refcoco", "train")[:12]
    rows = [replace(r, tier="easy" if i < 6 else "hard", s_diff=i / 12) for i, r in enumerate(rows)]
    d = tmp_path_factory.mktemp("online-manifests")
    return [write_manifest(rows[:6], d / "stage1.parquet"), write_manifest(rows, d / "stage2.parquet")]


def train_cmd(ws: Path, manifests: list[Path], run_id: str, *extra: str) -> list[str]:
    cmd = [str(BIN / "train"), "run", "--model", "tiny", "-w", str(ws), "--run-id", run_id]
    for m in manifests:
        cmd += ["--manifest", str(m)]
    return cmd + [
        "--max-steps", "6", "--batch-size", "16", "--micro-batch-size", "8", "--group-size", "4",
        "--max-new-tokens", "16", "--lr", "1e-4", "--checkpoint-every", "1", "--no-progress", *extra,
    ]  # fmt: skip


def env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def q(ws: Path, sql: str, params=None):
    con = duckdb.connect(str(ws / "curate.duckdb"), read_only=True)
    try:
        return con.execute(sql, params or []).fetchall()
    finally:
        con.close()


def record_of(ws: Path, run_id: str) -> dict[str, list]:
    out = {}
    for t in ("train_rollouts", "train_difficulty", "train_events"):
        rows = q(ws, f"SELECT * EXCLUDE (run_id) FROM {t} WHERE run_id = ? ORDER BY ALL", [run_id])
        out[t] = rows
    return out


@pytest.mark.slow
def test_kill_9_then_resume_keeps_the_record_and_the_online_state_exact(manifests, tmp_path):
    ws = tmp_path / "ws"
    online = ("--curriculum", "online", "--retier-every", "2")
    whole = subprocess.run(
        train_cmd(ws, manifests, "whole", *online),
        capture_output=True,
        text=True,
        env=env(),
        cwd=REPO,
        timeout=300,
    )
    assert whole.returncode == 0, whole.stderr[-2000:]
    proc = subprocess.Popen(
        train_cmd(ws, manifests, "cut", *online),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, env=env(), cwd=REPO,
    )  # fmt: skip
    ckpt = ws / "runs" / "cut" / "checkpoints"
    deadline = time.time() + 240
    while not (ckpt / "step-000002" / "trainer_state.json").is_file() and time.time() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        time.sleep(0.01)
    time.sleep(random.Random(31).uniform(0.0, 0.4))  # mid-step 3 (rollout, record, loss or save)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    res = subprocess.run(
        train_cmd(ws, manifests, "cut", *online, "--resume"),
        capture_output=True, text=True, env=env(), cwd=REPO, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    a, b = record_of(ws, "whole"), record_of(ws, "cut")
    assert a == b
    assert len(a["train_rollouts"]) == 6 * 16  # every answer of every step, once
    (dup,) = q(
        ws,
        "SELECT count(*) FROM (SELECT run_id, step, sample_id, k FROM train_rollouts GROUP BY ALL HAVING count(*) > 1)",
    )[0]
    assert dup == 0

    def state(run):
        return json.loads(
            (ws / "runs" / run / "checkpoints" / "step-000006" / "trainer_state.json").read_text()
        )

    assert state("whole")["sampler"] == state("cut")["sampler"]
    # the parts on disk are the rows in the database
    parts = read_parts(ws / "runs" / "cut")
    assert parts["rollouts"].num_rows == len(b["train_rollouts"])


@pytest.mark.slow
def test_a_short_real_run_records_every_group_and_fills_the_online_view(manifests, tmp_path):
    from train.grpo import train_grpo

    torch.set_num_threads(1)
    ws = tmp_path / "ws"
    base = dict(
        model="tiny",
        manifests=tuple(str(m) for m in manifests),
        runs_dir=str(ws / "runs"),
        max_steps=6,
        batch_size=16,
        micro_batch_size=8,
        group_size=4,
        max_new_tokens=16,
        lr=1e-4,
        checkpoint_every=3,
    )
    off = train_grpo(GRPOConfig(**base, run_id="off"), progress=False, log=lambda *_: None)
    on = train_grpo(
        GRPOConfig(**base, run_id="on", curriculum="online", retier_every=2, defer_steps=2),
        progress=False,
        log=lambda *_: None,
    )
    # offline: the trainer drew today's order (the sampler alone, replayed)
    from train.curriculum import load_curriculum

    cur = load_curriculum(None, base["manifests"], 6)
    sampler = CurriculumSampler(cur, 0)
    expect = [e.sample_id for t in range(6) for e in sampler.draw(t, 4)]
    got = q(ws, "SELECT sample_id FROM train_rollouts WHERE run_id = 'off' AND k % 4 = 0 ORDER BY step, slot")
    assert [r[0] for r in got] == expect
    for run in ("off", "on"):
        (n, steps, samples) = q(
            ws,
            "SELECT count(*), count(DISTINCT step), count(DISTINCT sample_id) FROM train_rollouts WHERE run_id = ?",
            [run],
        )[0]
        assert (n, steps) == (6 * 16, 6) and samples >= 2
        view = q(
            ws,
            "SELECT sample_id, n_updates, offline_s_diff, online_s_diff, tier FROM online_difficulty WHERE run_id = ?",
            [run],
        )
        assert len(view) == 12 and len({r[0] for r in view}) == 12
        assert sum(r[1] for r in view) == 6 * 4  # one update per group trained on
    assert (on.run_dir / "record").is_dir() and off.steps_done == 6
    # `curate sql` reads it; the cookbook's recipe answers on it
    from core.views import run_cookbook
    from curate.cli import app as curate_app

    res = runner.invoke(
        curate_app, ["sql", "SELECT count(*) AS n FROM train_rollouts", "-w", str(ws), "--format", "csv"]
    )
    assert res.exit_code == 0 and "192" in res.output, res.output
    con = duckdb.connect(str(ws / "curate.duckdb"), read_only=True)
    try:
        ((_, cols, rows),) = run_cookbook(con, ["train_difficulty_moved"])
    finally:
        con.close()
    assert rows and "moved" in cols
    # the report of a training run: numbers, a PNG and the gallery page
    res = runner.invoke(curate_app, ["report", "--train-run", "on", "-w", str(ws)])
    assert res.exit_code == 0, res.output
    out = Workspace(ws).root / "reports" / "train" / "on"
    assert (out / "correlation.png").stat().st_size > 1000
    assert "moved most" in (out / "index.html").read_text()
    res = runner.invoke(curate_app, ["report", "--train-run", "nope", "-w", str(ws)])
    assert res.exit_code != 0 and "nope" in res.output and "Traceback" not in res.output


def test_bad_online_settings_fail_with_one_line(tmp_path):
    from train.cli import app

    m = tmp_path / "m.parquet"
    for args, needle in (
        (["--curriculum", "sometimes"], "curriculum 'sometimes': choose offline or online"),
        (["--curriculum", "online", "--retier-every", "-1"], "retier_every must be >= 0"),
    ):
        res = runner.invoke(app, ["run", "--manifest", str(m), "-w", str(tmp_path), *args])
        assert res.exit_code != 0 and needle in res.output, res.output
        assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1, res.output
