"""Lets tests import their helpers (``gym_reference``) by module name."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
