"""Print a pytest-benchmark JSON as per-group tables of medians and ratios to ttp.

Usage::

    .venv/bin/python benchmarks/compare.py results/bench_geometry.json

For every group (one operation and dtype) it prints each entry's median time and
``ttp / entry``, the ratio of medians measured in the same run: below 1 ttp is faster, above
1 the peer is. The ``extra_info`` the benchmarks recorded (finite gradients at 0 and pi, error
against scipy) is printed next to it.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

REFERENCE = "ttp"


def _impl(entry: dict) -> str:
    return entry.get("extra_info", {}).get("impl") or entry["name"]


def _flag(value: object) -> str:
    return "-" if value is None else ("yes" if value else "NO")


def _float(value: object) -> str:
    return "-" if value is None else f"{value:.1e}"


def format_report(report: dict) -> str:
    """The text tables for a loaded pytest-benchmark JSON ``report``.

    Example:
        >>> entry = {"name": "a", "group": "g", "stats": {"median": 0.02}, "extra_info": {}}
        >>> ttp = dict(entry, extra_info={"impl": "ttp"}, stats={"median": 0.01})
        >>> format_report({"benchmarks": [entry, ttp]}).splitlines()[-1].split()
        ['a', '20.00', 'ms', '0.50', '-', '-', '-']
    """
    machine, commit = report.get("machine_info", {}), report.get("commit_info", {})
    lines = [
        f"commit {machine.get('ttp_commit') or commit.get('id')}"
        f"{' (dirty)' if machine.get('ttp_dirty', commit.get('dirty')) else ''}, "
        f"torch {machine.get('torch_version')}, threads {machine.get('torch_num_threads')}, "
        f"{machine.get('cpu', {}).get('brand_raw', 'unknown cpu')}"
        f"{', SMOKE RUN (sizes / 100)' if machine.get('smoke') else ''}"
    ]
    groups: dict[str, list[dict]] = defaultdict(list)
    for entry in report["benchmarks"]:
        groups[entry.get("group") or "(no group)"].append(entry)

    header = (
        f"{'impl':<22}{'median':>11}{'ttp/impl':>10}{'grad@0':>8}{'grad@pi':>9}{'err/scipy':>11}"
    )
    for group, entries in groups.items():
        medians = {_impl(e): e["stats"]["median"] for e in entries}
        ttp = medians.get(REFERENCE)
        lines += ["", f"== {group} (batch {entries[0].get('extra_info', {}).get('batch')})"]
        lines.append(header)
        for entry in sorted(entries, key=lambda e: e["stats"]["median"]):
            impl, info = _impl(entry), entry.get("extra_info", {})
            ratio = "-" if ttp is None else f"{ttp / medians[impl]:.2f}"
            lines.append(
                f"{impl:<22}{medians[impl] * 1e3:>8.2f} ms{ratio:>10}"
                f"{_flag(info.get('grad_finite_at_0')):>8}{_flag(info.get('grad_finite_at_pi')):>9}"
                f"{_float(info.get('max_abs_err_vs_scipy')):>11}"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json", type=Path, help="a file written by --benchmark-json")
    args = parser.parse_args(argv)
    print(format_report(json.loads(args.json.read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
