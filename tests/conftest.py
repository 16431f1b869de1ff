"""Shared pytest configuration."""

import sys
from pathlib import Path

# Let test modules import helpers from sibling test files (e.g. ``from test_filter import heightfield_solid``).
for sub in ("core", "hardware", "app"):
    p = str(Path(__file__).parent / sub)
    if p not in sys.path:
        sys.path.insert(0, p)
