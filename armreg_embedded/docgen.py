"""Generated documentation files: print them, write them, or check they are up to date."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def shown(path: Path, repo: Path) -> str:
    """Return a path relative to the repository when it lies inside it."""
    return str(path.relative_to(repo)) if path.is_relative_to(repo) else str(path)


def add_doc_arguments(parser: argparse.ArgumentParser, doc: Path, repo: Path,
                      source: str) -> None:
    """Add ``--write``, ``--check`` and ``--doc PATH`` to a generator's parser."""
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--write", action="store_true", help="write the doc")
    action.add_argument("--check", action="store_true",
                        help=f"exit 1 if the doc differs from what {source} generates")
    parser.add_argument("--doc", type=Path, default=doc,
                        help=f"doc path (default {shown(doc, repo)})")


def write_or_check(args: argparse.Namespace, text: str, default_doc: Path, tool: str,
                   stale: str) -> int | None:
    """Write the doc (``--write``) or compare it (``--check``); None when neither was asked.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed ``add_doc_arguments`` options.
    text : str
        The generated document.
    default_doc : Path
        Where the doc lives by default (the fix hint names ``--doc`` otherwise).
    tool : str
        The generator, as the user runs it (``tools/x.py``).
    stale : str
        What the error says of an out-of-date doc, e.g. ``docs/x.md is out of date``.
    """
    doc: Path = args.doc.resolve()
    if args.write:
        doc.parent.mkdir(parents=True, exist_ok=True)
        doc.write_text(text, encoding="utf-8")
        return 0
    if args.check:
        if not doc.is_file() or doc.read_text(encoding="utf-8") != text:
            fix = "" if doc == default_doc else f" --doc {args.doc}"
            print(f"error: {stale}; run python {tool} --write{fix}", file=sys.stderr)
            return 1
        return 0
    return None
