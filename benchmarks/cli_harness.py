"""The CLI harness's figures: subcommands covered, cases generated, tracebacks, outputs left
behind, inputs changed, time (tests/test_cli_harness.py, run in one process).

Prints one JSON document (the problems found are listed in it; none when the harness passes).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    with tempfile.TemporaryDirectory() as d:
        figures = Path(d) / "figures.json"
        env = {**os.environ, "ULSCAL_CLI_HARNESS_FIGURES": str(figures)}
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider",
                            "tests/test_cli_harness.py"], cwd=ROOT, env=env, capture_output=True, text=True)
        doc = json.loads(figures.read_text()) if figures.is_file() else {}
    tail = r.stdout.strip().splitlines()[-1:] if r.stdout.strip() else []
    keys = ("subcommands", "cases", "sweep_cases", "hypothesis_cases", "signal_cases", "tracebacks", "outputs_left",
            "inputs_changed", "over_budget", "wrong_exit", "not_one_line", "max_case_s", "seconds", "problems",
            "per_command", "problem_list")
    print(json.dumps({"benchmark": "cli_harness", "pytest_exit_code": r.returncode, "pytest": tail[0] if tail else "",
                      **{k: doc.get(k) for k in keys}}, indent=1))
    return 0 if r.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
