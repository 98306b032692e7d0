"""``civil-data``: look into a dataset.

civil-data info FILE     a summary
civil-data check FILE    every problem, one line each; exit 1 if there is any
civil-data upgrade FILE  add what robomimic's loaders read (env_args, rewards, dones, the
                         train/valid masks) to a file written before them, atomically and
                         under the file's writer lock; everything else stays as it was
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from civil.dataset.format import DatasetError, check, info
from civil.dataset.upgrade import upgrade


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="civil-data", description="Summarise, check or upgrade a civil dataset."
    )
    p.add_argument("command", choices=("info", "check", "upgrade"))
    p.add_argument("file", type=Path)
    args = p.parse_args(argv)
    if args.command == "info":
        try:
            print(info(args.file))
        except DatasetError as exc:
            print(f"civil-data: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.command == "upgrade":
        try:
            report = upgrade(args.file)
        except (DatasetError, OSError) as exc:
            print(f"civil-data: {exc}", file=sys.stderr)
            return 2
        print(f"{args.file}: {report.describe()}")
        return 0
    problems = check(args.file)
    for line in problems:
        print(line)
    if problems:
        print(f"civil-data: {len(problems)} problem(s) in {args.file}", file=sys.stderr)
        return 1
    print(f"{args.file}: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
