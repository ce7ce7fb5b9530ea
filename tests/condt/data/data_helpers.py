"""Helpers shared by the data tests."""

from __future__ import annotations

import argparse
from pathlib import Path


def run_cli(*argv: str) -> int:
    """Drive the real `condt data ...` parser (as condt/cli wires it) and return the exit code."""
    from condt.cli.data import add_data_commands

    parser = argparse.ArgumentParser(prog="condt")
    add_data_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(list(argv))
    return int(args.func(args))


def stored_ids(home: Path) -> list[str]:
    """Every Minari dataset folder under the store (ignoring the hidden staging area)."""
    root = home / "datasets"
    if not root.exists():
        return []
    return sorted(str(p.parent.relative_to(root)) for p in root.rglob("data")
                  if ".staging" not in p.parts and (p / "metadata.json").exists())


def staging_empty(home: Path) -> bool:
    staging = home / "datasets" / ".staging"
    return not staging.exists() or not any(staging.iterdir())
