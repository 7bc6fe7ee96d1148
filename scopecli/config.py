"""Options from a YAML file: every command-line option of a command can be a key.

Values from the file become Click defaults, so flags given on the command line win. An
unknown key is an error that names the nearest valid one.
"""

from __future__ import annotations

import difflib
from pathlib import Path

import click
import yaml

from scopecli.errors import ScopeError


def load(path: Path, command: click.Command) -> dict[str, object]:
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ScopeError(f"{path}: cannot read config ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ScopeError(f"{path}: not valid YAML{where} ({getattr(exc, 'problem', None) or exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ScopeError(f"{path}: a config must be a mapping of option: value, got {type(data).__name__}")
    valid = {p.name for p in command.params if p.name not in ("config",)}
    out: dict[str, object] = {}
    for key, value in data.items():
        name = str(key).replace("-", "_")
        if name not in valid:
            close = difflib.get_close_matches(name, sorted(valid), n=1)
            hint = f"; did you mean {close[0].replace('_', '-')!r}?" if close else ""
            raise ScopeError(f"{path}: unknown key {key!r}{hint}")
        out[name] = ",".join(map(str, value)) if isinstance(value, list) and name != "inputs" else value
    return out
