"""Run every notebook in this folder and save it with its outputs, pictures included.

    python notebooks/execute.py                      # all of them
    python notebooks/execute.py quickstart.ipynb     # some of them

Each notebook runs top to bottom in a fresh kernel, in this folder, as ``pytest --nbmake
notebooks`` runs them, and is written back in place only if every cell ran; the time each
took is printed. Needs the ``notebooks`` extra (``pip install -e ".[notebooks]"``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

FOLDER = Path(__file__).resolve().parent


def execute(path: Path, timeout: float) -> float:
    """Run the notebook at ``path`` and save it with its outputs; returns the seconds it took."""
    notebook = nbformat.read(path, as_version=4)
    start = time.perf_counter()
    # No per-cell timestamps: a rerun that prints the same changes nothing but the pictures' bytes.
    client = NotebookClient(
        notebook,
        timeout=timeout,
        kernel_name="python3",
        record_timing=False,
        resources={"metadata": {"path": str(path.parent)}},  # the kernel's working directory
    )
    client.execute()
    seconds = time.perf_counter() - start
    nbformat.write(notebook, path)
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("notebooks", nargs="*", type=Path, help="notebooks to run (default: every one here)")
    parser.add_argument("--timeout", type=float, default=1200.0, help="seconds one cell may take")
    args = parser.parse_args(argv)
    paths = [p if p.exists() else FOLDER / p for p in args.notebooks] or sorted(FOLDER.glob("*.ipynb"))
    failed = []
    for path in paths:
        try:
            print(f"{path.name}: {execute(path, args.timeout):.0f} s", flush=True)
        except CellExecutionError as error:
            print(f"{path.name}: failed, not saved", flush=True)
            print(str(error).strip().splitlines()[-1], file=sys.stderr)
            failed.append(path.name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
