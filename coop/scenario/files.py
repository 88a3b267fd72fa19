"""Reading the project's YAML files (topologies, experiments): one reader, one-line errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from coop.core.config import _one_line
from coop.core.errors import ConfigError


def read_yaml_file(path: str | Path, what: str, error: type[ConfigError] = ConfigError) -> Any:
    """The parsed content of the YAML file `path` (a `what` file), or `error` with one line
    naming the file and the problem (not found, unreadable, malformed at line L)."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{source}: {what} file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{source}: cannot read {what} file: {_one_line(exc)}") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise error(f"{source}: malformed YAML{where}: {_one_line(problem)}") from None
