"""Option resolution for the `tlocr` commands (docs/model.md 5).

An option's value comes from the command line, then the environment (``TLOCR_<NAME>``), then
the ``--config`` file (a TOML table named after the command, ``[simulate]``, ``[case.show]``,
plus top-level keys shared by every command), then its default. The resolved values and where
each came from are kept, so that every run can log its configuration.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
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
    path = Path(path)
    try:
        with path.open("rb") as stream:
            return tomllib.load(stream)
    except FileNotFoundError:
        raise UsageError(f"config file {str(path)!r} does not exist") from None
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise UsageError(f"config file {str(path)!r} cannot be read: {error}") from None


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
) -> Resolved:
    """Resolve the options named in ``defaults`` for ``command`` (e.g. ``("case", "show")``).

    ``given`` holds the command-line values, None where the option was not given. Environment
    values are strings, converted to the type of the default. Keys of the command's config
    table that name no option are refused (they are typos).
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
        if given.get(name) is not None:
            values[name], sources[name] = given[name], "command line"
        elif env_name in environ:
            values[name], sources[name] = _from_text(env_name, environ[env_name], default), "environment"
        elif name in table:
            values[name], sources[name] = table[name], "config"
        elif name in shared:
            values[name], sources[name] = shared[name], "config"
        else:
            values[name], sources[name] = default, "default"
    return Resolved(values, sources)


def _subtables(table: Mapping[str, Any]) -> set[str]:
    return {k for k, v in table.items() if isinstance(v, Mapping)}


def _from_text(name: str, text: str, default: Any) -> Any:
    if isinstance(default, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off", ""):
            return False
        raise UsageError(f"{name} = {text!r}: expected true or false")
    if isinstance(default, (int, float)):
        try:
            return type(default)(text)
        except ValueError:
            kind = "an integer" if isinstance(default, int) else "a number"
            raise UsageError(f"{name} = {text!r}: expected {kind}") from None
    return text
