"""Options from a YAML file: every command-line option of a command can be a key.

Values from the file become Click defaults, so flags given on the command line win. An
unknown key is an error that names the nearest valid one.
"""

from __future__ import annotations

import difflib
from pathlib import Path

import click
import yaml

from scopecli.core.errors import ScopeError


def load(path: Path, command: click.Command) -> dict[str, object]:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScopeError(f"{path}: cannot read config ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ScopeError(f"{path}: not UTF-8 text (byte {exc.start} cannot be read); save the config as UTF-8") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ScopeError(f"{path}: not valid YAML{where} ({getattr(exc, 'problem', None) or exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ScopeError(f"{path}: a config must be a mapping of option: value, got {type(data).__name__}")
    params = {}  # key (long option name or parameter name, with underscores) -> parameter
    for p in command.params:
        if p.name != "config":
            for key in [p.name, *(o.lstrip("-") for o in p.opts if o.startswith("--"))]:
                params[key.replace("-", "_")] = p
    out: dict[str, object] = {}
    for key, value in data.items():
        if str(key).replace("-", "_") not in params:
            close = difflib.get_close_matches(str(key).replace("-", "_"), sorted(params), n=1)
            hint = f"; did you mean {close[0].replace('_', '-')!r}?" if close else ""
            raise ScopeError(f"{path}: unknown key {key!r}{hint}")
        param = params[str(key).replace("-", "_")]
        name = param.name
        many = getattr(param, "multiple", False) or param.nargs == -1
        if isinstance(value, list) and not many:
            value = ",".join(map(str, value))  # classes: [car, truck] -> "car,truck"
        elif many and not isinstance(value, list):
            value = [value]
        out[name] = value
    return out
