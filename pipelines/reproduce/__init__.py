"""The paper's claims on the synthetic benchmark (``make reproduce``, ``python -m pipelines.reproduce``).

- ``data``: the benchmark's worlds, corruption and ground truth.
- ``run``: the jobs (grounding stage, curation, the compared runs) and their settings.
- ``metrics``: per-run and per-sample metrics, bootstrap intervals, the verdict rules.
- ``report``: report.md, summary.json, the tables and figures.
- ``gate``: "training that teaches" (``make gate``): do GRPO and SFT lift the starting model.
"""
