"""Helpers shared by the stage modules: reading params.yaml, reporting errors as one line."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import yaml

from pipeline.errors import FlightfuseError


def load_params(section: str, path: str | Path = "params.yaml") -> dict:
    params = yaml.safe_load(Path(path).read_text()) or {}
    if section not in params:
        raise FlightfuseError(f"{path} has no '{section}' section")
    return params[section]


def run_stage(main: Callable[[], None]) -> None:
    """Run a stage's main; a user error is one line on stderr and exit code 2, anything else one line
    and exit code 1 (``FLIGHTFUSE_DEBUG=1`` shows the traceback)."""
    import os

    try:
        main()
    except FlightfuseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except Exception as exc:
        if os.environ.get("FLIGHTFUSE_DEBUG"):
            raise
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        sys.exit(1)
