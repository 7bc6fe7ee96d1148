"""Options from a YAML file: every command-line option of a command can be a key.

Values from the file become Click defaults, so flags given on the command line win. An
unknown key is an error that names the nearest valid one. A value is a plain scalar or, for
options that take several, a list of them; anchors and aliases (`&a`, `*a`) are refused
before anything is built from them, so a file of nested aliases ("billion laughs") cannot
grow without bound. A number for a whole-number option must be whole (the command line
refuses 2.7 too).
"""

from __future__ import annotations

import difflib
from pathlib import Path

import click
import yaml

from scopecli.core.errors import ScopeError

SCALARS = (str, int, float, bool)


def _no_aliases(text: str) -> None:
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.AliasEvent):
            mark = event.start_mark
            raise yaml.YAMLError(f"an alias (*{event.anchor}) at line {mark.line + 1}: a config takes no anchors or aliases")


def _check(path: Path, key: object, param: click.Parameter, value: object) -> None:
    """A value the option can take as it is: scalars (a list of them where the option takes several)."""
    values = value if isinstance(value, list) else [value]
    if not all(isinstance(v, SCALARS) for v in values):
        raise ScopeError(f"{path}: {key}: a value or a list of values, not {type(value).__name__} of nested entries")
    whole = isinstance(param.type, click.types.IntParamType)
    choices = [str(c) for c in param.type.choices] if isinstance(param.type, click.Choice) else None
    for v in values:
        if whole and (isinstance(v, bool) or (isinstance(v, float) and not v.is_integer())):
            raise ScopeError(f"{path}: {key}: {v!r} is not a whole number")
        if choices is not None and str(v) not in choices:
            raise ScopeError(f"{path}: {key}: {v!r} is not one of {', '.join(choices)}")


def load(path: Path, command: click.Command) -> dict[str, object]:
    try:
        text = path.read_text(encoding="utf-8")
        _no_aliases(text)
        data = yaml.safe_load(text)
    except OSError as exc:
        raise ScopeError(f"{path}: cannot read config ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ScopeError(f"{path}: not UTF-8 text (byte {exc.start} cannot be read); save the config as UTF-8") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ScopeError(f"{path}: not valid YAML{where} ({getattr(exc, 'problem', None) or exc})") from None
    except RecursionError:
        raise ScopeError(f"{path}: nested too deeply to be a config") from None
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
        _check(path, key, param, value)
        name = param.name
        many = getattr(param, "multiple", False) or param.nargs == -1
        if isinstance(value, list) and not many:
            value = ",".join(map(str, value))  # classes: [car, truck] -> "car,truck"
        elif many and not isinstance(value, list):
            value = [value]
        out[name] = value
    return out
