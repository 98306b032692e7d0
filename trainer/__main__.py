"""``python -m civil.trainer`` (and ``torchrun ... -m civil.trainer``): the civil-train command."""

import sys

from civil.trainer.cli import main

sys.exit(main())
