"""``python -m pipelines.reproduce``: the benchmark (pipelines/reproduce/run.py)."""

from pipelines.reproduce.run import main

if __name__ == "__main__":
    raise SystemExit(main())
