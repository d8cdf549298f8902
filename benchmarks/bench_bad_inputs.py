"""Count of the bad-input sweep (``tests/test_bad_inputs.py``): how many damaged inputs the CLI was given,
of how many file kinds, and how many ended as they must.

Runs the sweep's test module under pytest (one process, OMP_NUM_THREADS=1) with a JUnit report, and maps
each parametrized case of ``CASES`` to its outcome: an error case passes when the command gave exactly
one line on stderr naming the file and what is wrong, exit code 2, no traceback and no file written or
changed; a warning case (a damaged brain cache or ``checkpoints.json``) when the command succeeded with
one warning line after rebuilding or bypassing it.

Run: ``.venv/bin/python -m benchmarks.bench_bad_inputs`` -> benchmarks/results/bad_input_sweep.json
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
MODULE = "tests/test_bad_inputs.py"
OUT = REPO / "benchmarks" / "results" / "bad_input_sweep.json"
COMMAND = f".venv/bin/python -m pytest {MODULE} -q -p no:cacheprovider"


def load_cases() -> list:
    sys.path.insert(0, str(REPO / "tests"))
    import test_bad_inputs

    return test_bad_inputs.CASES


def run_sweep(report: Path) -> tuple[int, float, float]:
    """(pytest exit code, wall seconds, CPU seconds of pytest and its children)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "pytest", MODULE, "-q", "-p", "no:cacheprovider", f"--junitxml={report}"]
    t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    rc = subprocess.run(cmd, cwd=REPO, env=env).returncode
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return rc, time.perf_counter() - t0, cpu


def slowest(report: Path, n: int = 5) -> dict[str, float]:
    """The n slowest tests of the report (seconds; the first case also builds the module's world)."""
    times = [(tc.get("name", ""), float(tc.get("time", 0))) for tc in ET.parse(report).getroot().iter("testcase")]
    return {name: round(t, 1) for name, t in sorted(times, key=lambda x: -x[1])[:n]}


def outcomes(report: Path) -> dict[str, str]:
    """{case id: passed | failed | skipped} from the JUnit report."""
    out = {}
    for tc in ET.parse(report).getroot().iter("testcase"):
        name = tc.get("name", "")
        if not name.startswith("test_bad_input["):
            continue
        cid = name[len("test_bad_input[") : -1]
        bad = [c.tag for c in tc if c.tag in ("failure", "error", "skipped")]
        out[cid] = "passed" if not bad else ("skipped" if bad == ["skipped"] else "failed")
    return out


def main() -> int:
    cases = load_cases()
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "junit.xml"
        rc, wall, cpu = run_sweep(report)
        got, slow = outcomes(report), slowest(report)
    passed = {c.id for c in cases if got.get(c.id) == "passed"}
    errors = [c for c in cases if not c.warn]
    warns = [c for c in cases if c.warn]
    kinds = Counter(c.kind for c in cases)
    result = {
        "cases": len(cases),
        "file_kinds": len(kinds),
        "one_line_exit_2": sum(c.id in passed for c in errors),
        "error_cases": len(errors),
        "one_warning_rebuilt_or_bypassed": sum(c.id in passed for c in warns),
        "warning_cases": len(warns),
        "subprocess_cases": sum(c.proc for c in cases),
        "not_passed": sorted(c.id for c in cases if c.id not in passed),
        "per_kind": dict(kinds),
        "command": COMMAND,
        "pytest_exit": rc,
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "slowest_s": slow,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores (shared), OMP_NUM_THREADS=1",
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0 if rc == 0 and not result["not_passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
