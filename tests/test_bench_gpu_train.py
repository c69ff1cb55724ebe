"""bench/bench_gpu_train.py: the GPU training benchmark of issue 30 item 5, proved on the CPU.

The ``1b`` model is counted on the meta device and by arithmetic (no weights are allocated); the
whole script runs at ``--size tiny`` with the transformers engine into a temporary results folder.
"""

from __future__ import annotations

import io
import json
import tarfile

import pytest

from bench import bench_gpu_train as bench
from bench import device_wheels


@pytest.mark.parametrize("size", sorted(bench.SIZES))
def test_the_stated_parameter_counts_are_what_the_configs_build(size):
    config = bench.model_config(size)
    parts = bench.count_parameters(config)  # meta device: no memory
    assert parts["total"] == bench.PARAMETERS[size]
    assert parts["total"] == parts["language_model"] + parts["vision_tower"] + parts["projector"]
    t = config.text_config
    dims = bench.SIZES[size]
    assert {k: getattr(t, k) for k in dims} == dims
    assert len(t.layer_types) == dims["num_hidden_layers"]
    assert parts["language_model"] == bench.language_model_parameters(
        t.hidden_size,
        t.num_hidden_layers,
        t.num_attention_heads,
        t.num_key_value_heads,
        t.intermediate_size,
        t.vocab_size,
    )
    assert f"{bench.PARAMETERS[size]:,}" in bench.__doc__


def test_1b_is_internvl3_1b_language_model_with_the_base_vocabulary():
    t = bench.model_config("1b").text_config
    shape = (t.hidden_size, t.num_hidden_layers, t.num_attention_heads, t.num_key_value_heads)
    assert shape == (896, 24, 14, 2) and t.intermediate_size == 4864
    assert t.vocab_size == bench.model_config("tiny").text_config.vocab_size  # the base tokenizer's
    assert 0.3e9 < bench.PARAMETERS["1b"] < 0.4e9


def test_the_wheels_travel_in_parts_that_fit_a_device_call_and_join_back(tmp_path):
    wheels = tmp_path / "w"
    wheels.mkdir()
    for i, size in enumerate((5000, 12000, 700)):
        (wheels / f"pkg{i}-1.0-py3-none-any.whl").write_bytes(bytes(range(256)) * (size // 256) + b"x" * i)
    out = tmp_path / "stage"
    out.mkdir()
    parts = device_wheels.split_parts(sorted(wheels.glob("*.whl")), out, chunk=4096)
    assert len(parts) > 1 and all(p.stat().st_size <= 4096 for d in parts for p in d.iterdir())
    joined = b"".join(p.read_bytes() for d in parts for p in sorted(d.iterdir()))
    with tarfile.open(fileobj=io.BytesIO(joined)) as tar:
        assert sorted(tar.getnames()) == sorted(w.name for w in wheels.iterdir())
        assert (
            tar.extractfile("pkg1-1.0-py3-none-any.whl").read()
            == (wheels / "pkg1-1.0-py3-none-any.whl").read_bytes()
        )
    calls = device_wheels.device_calls([f".w/{i}" for i in range(1, len(parts) + 1)], "--size 1b --steps 5")
    assert [c["carry"] for c in calls] == [[f".w/{i}"] for i in range(1, len(parts) + 1)]
    assert all(len(c["command"]) <= 2000 for c in calls)  # the device tool's limit
    assert "bench.bench_gpu_train --size 1b --steps 5 --out $OUT" in calls[-1]["command"]
    assert all("bench_gpu_train" not in c["command"] for c in calls[:-1])


@pytest.mark.slow
def test_the_tiny_run_writes_steps_per_s_and_peak_memory(tmp_path):
    out = tmp_path / "results"
    argv = ["--size", "tiny", "--steps", "2", "--engines", "transformers", "--device", "cpu"]
    argv += ["--prompts", "2", "--group-size", "4", "--micro-batch-size", "8", "--max-new-tokens", "16"]
    argv += ["--rows", "8", "--threads", "1", "--out", str(out), "--work", str(tmp_path / "work")]
    assert bench.main(argv) == 0
    path = out / "cpu-train-tiny.json"
    result = json.loads(path.read_text())
    assert not list(out.glob(".*.tmp"))  # written through a temporary file and a rename
    for key in ("size", "parameters", "device", "torch", "transformers", "vllm", "settings", "engines"):
        assert key in result
    assert result["parameters"]["total"] == bench.PARAMETERS["tiny"]
    assert result["settings"]["completions_per_step"] == 8
    (run,) = result["engines"]
    assert run["engine"] == "transformers" and run["status"] == "ok", run
    assert run["steps"] == 2 and len(run["step_s"]) == 2
    assert run["steps_per_s"] > 0 and run["rollout_s_median"] > 0 and run["update_s_median"] > 0
    assert run["peak_memory"]["kind"] == "cpu" and run["peak_memory"]["trainer_max_rss_bytes"] > 2**20
    assert run["device"].startswith("cpu") and run["torch"]
    # the model folder is built once: a second build into the same --work reuses it
    folder = tmp_path / "work" / "model-tiny-seed0"
    assert json.loads((folder / bench.MARKER).read_text())["parameters"] == bench.PARAMETERS["tiny"]
    stamp = (folder / "model.safetensors").stat().st_mtime_ns
    assert bench.build_model("tiny", folder, 0) == folder
    assert (folder / "model.safetensors").stat().st_mtime_ns == stamp
