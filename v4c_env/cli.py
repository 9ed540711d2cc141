"""The `v4c` command: one subcommand per job, each a small function over the library.

Errors a user can fix (a bad path, a corrupt file, a bad option) print one line and exit with code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys


def _dump_json(obj) -> str:
    """JSON with NaN written as null, as the issue's JSON formats ask."""

    def clean(value):
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, dict):
            return {str(k): clean(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        return value

    return json.dumps(clean(obj), indent=1)


def _world_stats(args) -> None:
    from v4c_env.worlds import synthetic
    from v4c_env.worlds.stats import format_table, world_stats

    out = {"synthetic": world_stats(synthetic.generate_split("val", args.scenes))}
    if args.av2:
        from v4c_env.worlds.av2 import load_scenes

        out["av2"] = world_stats(load_scenes(args.av2))
    print(_dump_json(out) if args.json else format_table(out))


def _add_world_stats(sub) -> None:
    p = sub.add_parser("world-stats", help="statistics of scenes under the forecasting protocol")
    p.add_argument("--av2", metavar="DIR", help="also read every AV2 log under DIR")
    p.add_argument("--scenes", type=int, default=20, help="synthetic val scenes (default 20)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_world_stats)


PERF_BENCHMARKS = ("metrics", "tracker")


def _perf(args) -> None:
    import importlib

    bench = importlib.import_module(f"v4c_env.perf.{args.benchmark}")
    result = bench.run()
    print(_dump_json(result) if args.json else bench.format_table(result))


def _add_perf(sub) -> None:
    p = sub.add_parser("perf", help="speed benchmarks against the reference implementations")
    p.add_argument("benchmark", choices=PERF_BENCHMARKS)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_perf)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="v4c", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_world_stats(sub)
    _add_perf(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except (ValueError, FileNotFoundError, ImportError) as error:
        print(f"v4c {args.command}: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
