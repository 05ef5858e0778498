"""Test helpers beside the tests (synthetic_frames) are importable as plain modules."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))
