"""``python -m coordinator`` is ``poet-coordinator``."""

import sys

from coordinator.cli import main

sys.exit(main())
