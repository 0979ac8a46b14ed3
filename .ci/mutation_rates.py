"""Kill rate per file from `mutmut results --all true` on stdin, as a Markdown table, then the survivors.

A mutant counts as killed when a test failed or timed out on it; "no tests"
mutants (no selected test reaches them) count against the file like survivors;
mutants not run yet are left out.
"""

from __future__ import annotations

import sys
from collections import Counter, defaultdict

KILLED = {"killed", "timeout"}


def module_file(mutant: str) -> str:
    """ppdac_core.maths.server.xǁTrajectoryServerǁcollect__mutmut_3 -> ppdac_core/maths/server.py."""
    return mutant.split(".x", 1)[0].replace(".", "/") + ".py"


def main() -> None:
    statuses: dict[str, Counter[str]] = defaultdict(Counter)
    survivors: list[str] = []
    for line in sys.stdin:
        name, sep, status = line.strip().rpartition(": ")
        if not sep or "__mutmut_" not in name or status == "not checked":
            continue
        statuses[module_file(name)][status] += 1
        if status not in KILLED:
            survivors.append(f"{name}: {status}")
    print("| file | killed | not killed | kill rate |")
    print("|---|---:|---:|---:|")
    for path, counts in sorted(statuses.items()):
        total = sum(counts.values())
        killed = sum(counts[s] for s in KILLED)
        print(f"| {path} | {killed}/{total} | {total - killed} | {100 * killed / total:.1f}% |")
    print()
    print("\n".join(survivors))


if __name__ == "__main__":
    main()
