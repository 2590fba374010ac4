"""Option values from a TOML file (``--config run.toml``) and the resolved options of a run.

The file's keys are option names, spelled as on the command line or as the settings' fields
(``lr-final``, ``lr_final`` and ``--lr-final`` are the same key).  Top-level keys apply to every
command that has them (those it has not are named in one warning line); a table named after a command
(``[pretrain]``, ``[generate]``) applies to that command only and overrides the top level; the
tables of other commands are ignored, so one file can hold a whole pipeline::

    problem = "quad"           # top level: options of every command that reads the file
    [generate]
    n = 1000
    jobs = 2
    [pretrain]
    epochs = 400
    lr = 1e-3

A value given on the command line overrides the file's.  After a command that writes an output
``OUT`` has finished, the options it ran with (from the command line and the file) are written
beside it, as TOML, in ``OUT``'s stem + ``.config.toml`` (a file output) or ``OUT/config.toml``
(a folder), where a rerun can read them back with ``--config``.
"""
from __future__ import annotations

import json
import math
import os
import sys
from typing import Any, Iterable

try:  # Python >= 3.11
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from factory.common.files import atomic_write


def _key(name: str) -> str:
    return name.lstrip("-").replace("-", "_")


def read_config(path: str, command: str, known: Iterable[str]) -> dict[str, Any]:
    """The values of ``path`` for ``command``: {option parameter name (``lr_final``): value}.

    ``known``: the command's option parameter names.  ValueError (one line) for a file that is
    missing or not TOML, or a key of the command's table that is not one of its options."""
    known = set(known)  # ValueError also for a key of the command's table that it does not have
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"config file {path} does not exist") from None
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"config file {path} is not TOML: {e}") from None
    table = doc.get(command, {})
    if not isinstance(table, dict):
        raise ValueError(f"config file {path}: '{command}' must be a table of options")
    top = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    unused = sorted(k for k in top if _key(k) not in known)
    if unused:
        print(f"warning: config file {path}: {', '.join(unused)} not used by {command}", file=sys.stderr)
    values = {_key(k): v for k, v in top.items() if _key(k) in known}
    for k, v in table.items():
        if _key(k) not in known:
            raise ValueError(f"config file {path}: [{command}] '{k}' is not an option of {command}")
        values[_key(k)] = v
    return values


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")) if not math.isfinite(v) else repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))  # a TOML basic string (JSON's escapes are TOML's)


def config_path(out: str) -> str:
    """Where the resolved options of a run that wrote ``out`` go."""
    out = os.fspath(out)
    if os.path.isdir(out):
        return os.path.join(out, "config.toml")
    return os.path.splitext(out)[0] + ".config.toml"


def write_config(out: str, app: str, command: str, values: dict[str, Any]) -> str:
    """Write ``values`` ({option parameter name: value}; None values left out) as the ``[command]``
    table of the TOML file beside ``out`` (:func:`config_path`), atomically; returns its path."""
    path = config_path(out)
    lines = [f"# {app} {command}: the options this run used (the command line and --config);",
             "# every other option took its default (docs/options.md). Rerun with --config this file.",
             f"[{command}]"]
    lines += [f"{k.replace('_', '-')} = {_toml_value(v)}" for k, v in sorted(values.items()) if v is not None]
    with atomic_write(path, "resolved options") as tmp, open(tmp, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return path
