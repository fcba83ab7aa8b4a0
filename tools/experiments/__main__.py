"""`python -m tools.experiments collect|run|report`: see tools/experiments/__init__.py."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from core.cli_support import setup_logging
from tools.experiments.collect import collect, drives_dir
from tools.experiments.plan import ORDER, PROFILES, ROW_BY_NAME
from tools.experiments.rows import RowRun, train_row

log = logging.getLogger("experiments")

RUNS = Path("runs/experiments")


def collect_towns(profile_name: str, only: set[str] | None) -> tuple[list[Path], list[Path]]:
    """(training town run dirs, evaluation town run dirs) of a profile, driving the missing ones."""
    profile = PROFILES[profile_name]

    def get(towns) -> list[Path]:
        return [collect(t, profile, RUNS)[0] for t in towns if only is None or t.name in only]

    return get(profile.train), get(profile.evaluate)


def run(profile_name: str, device: str, only: list[str] | None, seeds: int | None) -> None:
    """Every row of `only` (default: the profile's rows, else all in ORDER) for the profile's seeds."""
    profile = PROFILES[profile_name]
    only = only or list(profile.rows or ORDER)
    rows = [ROW_BY_NAME[n] for n in only]
    need = max(r.towns for r in rows)  # drive only the towns these rows use
    towns, eval_towns = collect_towns(profile_name, {t.name for t in profile.train[:need] + profile.evaluate})
    for name in only:
        for seed in profile.seeds[:seeds]:
            record = train_row(RowRun(ROW_BY_NAME[name], seed, profile, RUNS / profile.name, device), towns,
                               eval_towns)
            print(f"{name} seed {seed}: {record['wall_s']:.0f} s wall, {record['cpu_s']:.0f} s CPU")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.experiments", description=__doc__.split(":")[0])
    sub = parser.add_subparsers(dest="verb", required=True)
    for verb in ("collect", "run", "report"):
        p = sub.add_parser(verb)
        p.add_argument("--profile", choices=sorted(PROFILES), default="cpu")
        p.add_argument("-v", "--verbose", action="store_true")
        if verb == "collect":
            p.add_argument("--only", help="comma-separated town names, e.g. grid1,helsinki1")
        if verb == "run":
            p.add_argument("--device", default="cpu", help="cpu | cuda (the learner's --device)")
            p.add_argument("--only", help=f"comma-separated rows of: {', '.join(ORDER)}")
            p.add_argument("--seeds", type=int, help="only the first N seeds of the profile")
        if verb == "report":
            p.add_argument("--out", type=Path, default=Path("docs"), help="where RESULTS.md and results/ go")
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    if args.verb == "collect":
        collect_towns(args.profile, set(args.only.split(",")) if args.only else None)
    elif args.verb == "run":
        only = args.only.split(",") if args.only else None
        unknown = [r for r in only or () if r not in ROW_BY_NAME]
        if unknown:
            parser.error(f"unknown rows {unknown}; rows are {', '.join(ORDER)}")
        run(args.profile, args.device, only, args.seeds)
    else:
        from tools.experiments.report import write_report

        profile = PROFILES[args.profile]
        print(f"wrote {write_report(RUNS / args.profile, profile, args.out, drives_dir(profile, RUNS))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
