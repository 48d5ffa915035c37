"""The socketcan tests share tests/pumhil's process helpers (procs.py)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pumhil"))
