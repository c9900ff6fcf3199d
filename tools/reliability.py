"""Rerun the HAL fault tests and print the loss-rate rows of docs/reliability.md from what they measured.

    .venv/bin/python tools/reliability.py            # tests/test_hal_faults.py, then the table
    .venv/bin/python tools/reliability.py -k percent # only the loss-rate tests
    .venv/bin/python tools/reliability.py --intruders  # tests/test_intruders.py, then the intruder table

The loss-rate tests print one line each (`2% loss: {...}, retried {...}, frames dropped N`), the
embedded runs one line each (`embedded 20% loss: completed, ...`, `camera 10% drop (free): ...`); this
script runs them with `pytest -s`, reads those lines and writes the rows; `--intruders` does the same for the
intruder cases (`intruder <case>: frames received N, joint moved X deg, forged reads accepted K, <host>`).
It exits with pytest's status.
"""

from __future__ import annotations

import argparse
import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINE = re.compile(
    r"(?P<rate>\d+)% loss: (?P<got>\{.*?\}), retried (?P<retried>\{.*?\})(?:, frames dropped (?P<n>\d+))?"
)

INTRUDER = re.compile(
    r"^intruder (?P<case>.*?): frames received (?P<frames>\d+), joint moved (?P<moved>[\d.]+) deg, "
    r"forged reads accepted (?P<accepted>\d+), (?P<host>.*)$",
    re.M,
)
EMBEDDED = re.compile(r"(?P<run>embedded \d+% loss(?: \(\w+\))?|camera \d+% drop(?: \(\w+\))?): (?P<result>.*)$", re.M)


def rows(output: str) -> list[str]:
    out = []
    for m in LINE.finditer(output):
        got, retried = ast.literal_eval(m["got"]), ast.literal_eval(m["retried"])
        moves = got.get("confirmed", 0) + got.get("not_confirmed", 0)
        again = ", ".join(f"{k} {v}" for k, v in sorted(retried.items()))
        out.append(
            f"| {m['rate']} % | {moves} | {got.get('confirmed', 0)} | {got.get('not_confirmed', 0)} "
            f"| **{got.get('done_off_target', 0)}** | {m['n'] or '-'} | {again} |"
        )
    return out


def embedded_rows(output: str) -> list[str]:
    """One row per embedded run: what it printed after its name."""
    return [f"| {m['run']} | {m['result']} |" for m in EMBEDDED.finditer(output)]


def intruder_rows(output: str) -> list[str]:
    return [
        f"| {m['case']} | {m['frames']} | {m['moved']} | {m['accepted']} | {m['host']} |"
        for m in INTRUDER.finditer(output)
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-k", default="", help="pytest -k expression")
    ap.add_argument("--intruders", action="store_true", help="the intruder table (tests/test_intruders.py)")
    args = ap.parse_args()
    tests = "tests/test_intruders.py" if args.intruders else "tests/test_hal_faults.py"
    cmd = [sys.executable, "-m", "pytest", "-q", "-s", tests, "-p", "no:cacheprovider"]
    if args.k:
        cmd += ["-k", args.k]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    print(run.stdout.strip().splitlines()[-1] if run.stdout.strip() else run.stderr)
    if args.intruders:
        print("| intruder | frames received (0.5 s) | joint moved (deg, of 20) | forged reads accepted | the host |")
        print("|---|---|---|---|---|")
        for r in intruder_rows(run.stdout):
            print(r)
        return run.returncode
    print('| loss | moves | confirmed | not confirmed | "done" off target | frames dropped | sent again |')
    print("|---|---|---|---|---|---|---|")
    for r in rows(run.stdout):
        print(r)
    print("\n| embedded run | result |\n|---|---|")
    for r in embedded_rows(run.stdout):
        print(r)
    return run.returncode


if __name__ == "__main__":
    sys.exit(main())
