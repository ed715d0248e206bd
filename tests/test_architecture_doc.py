"""docs/architecture.md's diagram and module table are the ones the code gives."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_architecture_doc_is_up_to_date():
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "architecture.py"), "--check"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
