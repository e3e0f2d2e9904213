"""Benchmarks: ratios against a baseline measured in the same run, never timed tests."""


def print_report(report: dict, as_json: bool, table: str, written: list[str], out) -> None:
    """A benchmark's result on stdout: one JSON object (`as_json`), or its Markdown table and a
    line of its run time and the files written under `out`."""
    import json

    if as_json:
        print(json.dumps(report))
    else:
        print(table)
        print(f"{report['seconds']:.0f} s; wrote {', '.join(written)} under {out}")


def run_as_script(module: str, doc: str, add_arguments, main) -> None:
    """`python -m ponymitsuba.bench.<module>`: the benchmark's own argument parser, and exit with `main`'s status."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog=f"python -m ponymitsuba.bench.{module}", description=doc.split("\n\n")[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
