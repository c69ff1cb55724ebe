"""Count the reliability suite's cases per guarantee (what tests/reliability/README.md quotes).

    .venv/bin/python -m tests.reliability.count          # markdown table of counts
    .venv/bin/python -m tests.reliability.count --run    # also run the suite and fill in results

A case is one collected test (a parametrised test counts once per parameter); hypothesis tests
count once each, with their example budget shown separately.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]

GUARANTEES = {
    "test_bad_annotations.py": "Bad annotations (all 8 formats) end in one line of error or in rejects with a reason; in = out + rejected",
    "test_hostile_files.py": "Hostile files: code-running pickles refused unrun, paths out of the root rejected, XML entities refused, remote code only with the flag",
    "test_safe_pickle.py": "The restricted unpickler: plain data loads, anything that names a global is refused unrun",
    "test_fuzz.py": "Model output fuzzing: parser, sanitize, IoU, rewards (scoring and GRPO), difficulty and untrusted readers never raise; rewards finite and in range",
    "test_crashes.py": "Crashes: kill -9 scorer and trainer, resume equals an uninterrupted run; a second scorer on a run is refused",
    "test_storage.py": "Storage faults: read-only workspace, full disk, corrupted files give one line; nothing half-written is left",
}


def collect() -> list[str]:
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", str(HERE)],
        capture_output=True,
        text=True,
        cwd=REPO,
        check=True,
    ).stdout
    return [line for line in out.splitlines() if "::" in line]


def hypothesis_budget() -> int:
    total = 0
    for f in HERE.glob("test_*.py"):
        total += sum(int(n) for n in re.findall(r"max_examples=(\d+)", f.read_text()))
    return total


def run_results() -> dict[str, Counter]:
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rA", "-n", "2", "-p", "no:cacheprovider", str(HERE)],
        capture_output=True,
        text=True,
        cwd=REPO,
    ).stdout
    res: dict[str, Counter] = {}
    for m in re.finditer(r"^(PASSED|FAILED|ERROR|SKIPPED)\S* (?:\[\d+\] )?(\S+?\.py)", out, re.M):
        res.setdefault(Path(m.group(2)).name, Counter())[m.group(1).lower()] += 1
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="store_true", help="run the suite and report pass/fail per file")
    args = ap.parse_args()
    ids = collect()
    per_file = Counter(Path(i.split("::")[0]).name for i in ids)
    results = run_results() if args.run else {}
    print("| guarantee | how it is tested | cases | result |")
    print("| --- | --- | ---: | --- |")
    for name, what in GUARANTEES.items():
        r = results.get(name)
        shown = ", ".join(f"{n} {k}" for k, n in sorted(r.items())) if r else "(run with --run)"
        print(f"| {what} | `tests/reliability/{name}` | {per_file.get(name, 0)} | {shown} |")
    extra = sorted(set(per_file) - set(GUARANTEES))
    for name in extra:
        print(f"| (unlisted) | `tests/reliability/{name}` | {per_file[name]} | |")
    print(
        f"\n{len(ids)} cases in all; hypothesis example budget {hypothesis_budget()} over the property tests."
    )


if __name__ == "__main__":
    main()
