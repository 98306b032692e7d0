"""``civil-run``: run an exported policy on a robot (not available in this version yet)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("civil-run: not available in this version yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
