"""Option resolution for the `tlocr` commands (docs/model.md 5).

An option's value comes from the command line, then the environment (``TLOCR_<NAME>``), then
the ``--config`` file (a TOML table named after the command, ``[simulate]``, ``[case.show]``,
plus top-level keys shared by every command), then its default. The resolved values and where
each came from are kept, so that every run can log its configuration.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["ENV_PREFIX", "Resolved", "UsageError", "check_sections", "load_config", "resolve"]

ENV_PREFIX = "TLOCR_"


class UsageError(Exception):
    """A user's mistake on the command line or in an input file: exit status 2, one line."""


@dataclass(frozen=True)
class Resolved:
    """Option values and the source of each ("command line", "environment", "config", "default")."""

    values: Mapping[str, Any]
    sources: Mapping[str, str]


def load_config(path: str | os.PathLike[str] | None) -> dict[str, Any]:
    """The parsed ``--config`` file, or an empty table when there is none."""
    if path is None:
        return {}
    from hifi_solver.files import read_toml

    try:
        return read_toml(path, "config file")
    except ValueError as error:
        raise UsageError(str(error)) from None


def check_sections(config: Mapping[str, Any], commands: Sequence[str]) -> None:
    """UsageError for a table of the config file that names no command (a typo would be ignored)."""
    unknown = sorted(name for name, value in config.items() if isinstance(value, Mapping) and name not in commands)
    if unknown:
        raise UsageError(f"config: unknown section [{unknown[0]}]; the sections are the commands: "
                         f"{', '.join(sorted(commands))}")  # fmt: skip


def resolve(
    command: tuple[str, ...],
    given: Mapping[str, Any],
    defaults: Mapping[str, Any],
    config: Mapping[str, Any],
    environ: Mapping[str, str] | None = None,
    types: Mapping[str, type] | None = None,
) -> Resolved:
    """Resolve the options named in ``defaults`` for ``command`` (e.g. ``("case", "show")``).

    ``given`` holds the command-line values, None where the option was not given. ``types``
    gives each option's type (its command-line type; by default the type of its default, str
    where that is None): environment values, which are strings, are converted to it, and a
    config value of another type is refused. Keys of the command's config table that name no
    option are refused (they are typos).
    """
    environ = os.environ if environ is None else environ
    table: Any = config
    for part in command:
        table = table.get(part, {}) if isinstance(table, Mapping) else {}
    table = table if isinstance(table, Mapping) else {}
    shared = {k: v for k, v in config.items() if not isinstance(v, Mapping)}
    unknown = sorted(set(table) - set(defaults) - _subtables(table))
    if unknown:
        raise UsageError(
            f"config [{'.'.join(command)}]: unknown option {unknown[0]!r}; options: {', '.join(sorted(defaults))}"
        )
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for name, default in defaults.items():
        env_name = ENV_PREFIX + name.upper()
        kind = (types or {}).get(name) or (str if default is None else type(default))
        if given.get(name) is not None:
            values[name], sources[name] = given[name], "command line"
        elif env_name in environ:
            values[name], sources[name] = _from_text(env_name, environ[env_name], kind), "environment"
        elif name in table or name in shared:
            value = table[name] if name in table else shared[name]
            where = f"[{'.'.join(command)}] " if name in table else ""
            values[name], sources[name] = _checked(f"config {where}{name}", value, kind), "config"
        else:
            values[name], sources[name] = default, "default"
    return Resolved(values, sources)


def _subtables(table: Mapping[str, Any]) -> set[str]:
    return {k for k, v in table.items() if isinstance(v, Mapping)}


_KIND_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _checked(name: str, value: Any, kind: type) -> Any:
    """A config file's value if it is of the option's type (an integer also does for a number)."""
    if kind is bool:
        fits = isinstance(value, bool)
    elif isinstance(value, bool):  # TOML's true is no number
        fits = False
    else:
        fits = isinstance(value, (int, float) if kind is float else kind)
    if not fits:
        raise UsageError(f"{name} = {value!r} is not allowed: expected {_KIND_WORDS.get(kind, kind.__name__)}")
    return float(value) if kind is float else value


def _from_text(name: str, text: str, kind: type) -> Any:
    if kind is bool:
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off", ""):
            return False
        raise UsageError(f"{name} = {text!r}: expected true or false")
    if kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            raise UsageError(f"{name} = {text!r}: expected {_KIND_WORDS[kind]}") from None
    return text
