"""The end of a benchmark script: its table written to ``--out`` (folders made) and printed."""
from __future__ import annotations

import pathlib
import sys


def command_line(script: str, argv) -> str:
    """``python bench/<script> <arguments>``: the command to cite above a table."""
    return f"python bench/{script} " + " ".join(argv if argv is not None else sys.argv[1:])


def write_table(text: str, out: str) -> int:
    """Write ``text`` to ``out`` and print it; 0, the script's exit status."""
    pathlib.Path(out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(out).write_text(text)
    print(text)
    return 0
