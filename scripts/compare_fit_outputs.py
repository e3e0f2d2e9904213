"""Compare two `fit` output folders: every number of poses.json and metrics.json, timings left out.

    .venv/bin/python scripts/compare_fit_outputs.py OUT_BEFORE OUT_AFTER [--tolerance 1e-6]

Prints how many values were compared, the largest numeric difference and the values that differ
by more than the tolerance (or are unequal, or missing on one side); exit status 1 if any do.
Fits on a fixed seed are reproducible only single-threaded (docs/experiments/2026-12-17-fit-package.md).
"""

import argparse
import json
import sys
from pathlib import Path


def flatten(value, prefix=""):
    """(path, leaf) of every leaf of a JSON value; keys that are or end in "seconds" are left out."""
    if isinstance(value, dict):
        for key, item in value.items():
            if not key.endswith("seconds"):
                yield from flatten(item, f"{prefix}.{key}")
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from flatten(item, f"{prefix}[{i}]")
    else:
        yield prefix, value


def compare(before: Path, after: Path, tolerance: float) -> tuple[int, float, list[str]]:
    count, largest, differ = 0, 0.0, []
    for name in ("poses.json", "metrics.json"):
        a = dict(flatten(json.loads((before / name).read_text())))
        b = dict(flatten(json.loads((after / name).read_text())))
        differ += [f"{name}{key}: only on one side" for key in sorted(a.keys() ^ b.keys())]
        for key in sorted(a.keys() & b.keys()):
            x, y = a[key], b[key]
            count += 1
            if isinstance(x, int | float) and isinstance(y, int | float) and not isinstance(x, bool):
                largest = max(largest, abs(float(x) - float(y)))
                if abs(float(x) - float(y)) > tolerance:
                    differ.append(f"{name}{key}: {x} vs {y}")
            elif x != y:
                differ.append(f"{name}{key}: {x!r} vs {y!r}")
    return count, largest, differ


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--tolerance", type=float, default=1e-6)
    args = parser.parse_args()
    count, largest, differ = compare(args.before, args.after, args.tolerance)
    print(f"{args.before} vs {args.after}: {count} values, largest numeric difference {largest:.3g}, {len(differ)} differ")
    for line in differ[:20]:
        print("  ", line)
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
