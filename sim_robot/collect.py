"""``civil-collect``: collect demonstrations (not available in this version yet)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("civil-collect: not available in this version yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
