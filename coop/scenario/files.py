"""Reading the project's YAML files (topologies, experiments): one reader, one-line errors.

Size. A file over MAX_FILE_BYTES (1 MiB) is refused before it is read: PyYAML takes 8-45 s
to parse a 200 000-line file on the 2-core machines here, ~0.2 s for 1 MiB. The largest
shipped file is under 2 kB; a topology of MAX_AGENTS (coop.scenario.topology) robots in the
flow style of topologies/ is ~50 kB.

Numbers are read as YAML 1.2 reads them: PyYAML follows YAML 1.1, where `1e-3` (an exponent
without a dot) is the string '1e-3'; here it is the float 0.001, as is `1.0e-3`. A number in
quotes stays a string, and the configuration refuses a string where a number is expected
(coop.core.config), so `dt: "1e-3"` is an error that names the field, never a silent
conversion.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from coop.core.config import _one_line
from coop.core.errors import ConfigError

MAX_FILE_BYTES = 2**20  # [B] the largest topology or experiment file read


class _Loader(yaml.SafeLoader):
    """yaml.SafeLoader with YAML 1.2's floats (an exponent needs no dot)."""


# PyYAML's own float pattern with the mantissa's dot made optional when an exponent follows.
_FLOAT = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)[eE][-+]?[0-9]+
    |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+\.[0-9_]*
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.VERBOSE,
)
# Replace (not add to) the float resolver: resolvers are tried in order, the first match wins.
_Loader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:float"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT, list("-+0123456789."))


def parse_yaml(text: str) -> Any:
    """`text` parsed as YAML (safe: plain data only; YAML 1.2 floats). Raises yaml.YAMLError."""
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader


def read_yaml_file(path: str | Path, what: str, error: type[ConfigError] = ConfigError) -> Any:
    """The parsed content of the YAML file `path` (a `what` file), or `error` with one line
    naming the file and the problem (not found, unreadable, over MAX_FILE_BYTES, malformed at
    line L)."""
    source = str(path)
    try:
        size = Path(path).stat().st_size
        if size > MAX_FILE_BYTES:
            raise error(
                f"{source}: {what} file of {size / 2**20:.1f} MiB, over the limit of "
                f"{MAX_FILE_BYTES // 2**20} MiB (not read)"
            )
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{source}: {what} file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{source}: cannot read {what} file: {_one_line(exc)}") from None
    try:
        return parse_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise error(f"{source}: malformed YAML{where}: {_one_line(problem)}") from None
