"""Mutation testing of the core stages: plants small bugs (mutants) one at a time in the
writers, the detector decoders, the policies, the tracker and the atomic file writer, runs
their unit tests on each, and prints the mutants no test caught.

    pip install '.[mutation]' && python tools/mutants.py [--max-children N]

The modules and tests are `[tool.mutmut]` in pyproject.toml. Tests that need the real models
and data find them in ../shared (SCOPE_SHARED overrides); mutmut works in a copy under
mutants/, so the checkout itself is never changed. Prints one line per surviving mutant
(module.function and the changed line), then the score.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-children", type=int, default=os.cpu_count() or 1, help="mutants tested at once")
    parser.add_argument("--keep", action="store_true", help="keep the mutants/ folder (and mutmut's cache) after")
    args = parser.parse_args()
    if shutil.which("mutmut") is None:
        sys.exit("needs mutmut: pip install '.[mutation]'")
    env = {**os.environ, "SCOPE_SHARED": os.environ.get("SCOPE_SHARED", str(REPO.parent / "shared"))}
    shutil.rmtree(REPO / "mutants", ignore_errors=True)  # a fresh run: the cache would hide changed tests
    subprocess.run(["mutmut", "run", "--max-children", str(args.max_children)], cwd=REPO, env=env,
                   stdout=subprocess.DEVNULL, check=False)
    results = subprocess.run(["mutmut", "results", "--all", "true"], cwd=REPO, env=env, capture_output=True,
                             text=True).stdout
    status = dict(re.findall(r"^\s*(\S+): (.+)$", results, re.M))
    survivors = sorted(name for name, s in status.items() if s == "survived")
    for name in survivors:
        diff = subprocess.run(["mutmut", "show", name], cwd=REPO, env=env, capture_output=True, text=True).stdout
        changed = [line[1:].strip() for line in diff.splitlines() if line.startswith("+") and not line.startswith("+++")]
        print(f"{name.replace('__mutmut_', ' #')}: {changed[0] if changed else '?'}")
    counts = Counter(status.values())
    caught = counts["killed"] + counts["timeout"]
    tested = sum(counts.values()) - counts["no tests"]
    print(f"\n{len(status)} mutants: {counts['killed']} killed, {counts['timeout']} timed out, "
          f"{counts['survived']} survived, {counts['no tests']} not reached by any test")
    print(f"score: {caught}/{tested} = {caught / max(tested, 1):.1%} of the mutants the tests reach")
    if not args.keep:
        shutil.rmtree(REPO / "mutants", ignore_errors=True)


if __name__ == "__main__":
    main()
