"""Options that default from ``QUADSWARM_*`` environment variables: the one place that
reads them (the deployed processes' configuration, e.g. compose's ``environment:``).

Every option ``--foo-bar`` of an environment-enabled subcommand takes its default from
$QUADSWARM_FOO_BAR when that is set and not empty (switches: 1/true/yes/on or
0/false/no/off; lists: comma-separated); the command line wins. The exceptions are the
documented names of :data:`ENV_NAMES` (``quadswarm ground --bind`` reads
$QUADSWARM_GROUND_BIND).
"""

from __future__ import annotations

import argparse
import os
import re

ENV_PREFIX = "QUADSWARM_"
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


#: documented variable names that differ from the rule, per subcommand: option -> variable
ENV_NAMES: dict[str, dict[str, str]] = {"ground": {"--bind": "QUADSWARM_GROUND_BIND"}}


def env_var(action: argparse.Action, names: dict[str, str] | None = None) -> str | None:
    """The environment variable of an option: ``--foo-bar`` -> ``QUADSWARM_FOO_BAR``, unless
    ``names`` (an :data:`ENV_NAMES` entry) names another."""
    longs = [o for o in action.option_strings if o.startswith("--")]
    if not longs or isinstance(action, argparse._HelpAction | argparse._VersionAction):
        return None
    if names and longs[0] in names:
        return names[longs[0]]
    return ENV_PREFIX + longs[0][2:].upper().replace("-", "_")


class _FromEnv:
    """Placeholder for a value still to be converted from the environment (only when the
    command line does not replace it, so a bad variable never hides a good flag)."""

    def __init__(self, name: str, raw: str) -> None:
        self.name, self.raw = name, raw


class QuadswarmParser(argparse.ArgumentParser):
    """An ArgumentParser whose options can default from ``QUADSWARM_*`` variables
    (``env_defaults = True``; read at parse time, only for the subcommand being run)."""

    env_defaults = False
    env_names: dict[str, str] = {}  # this subcommand's ENV_NAMES entry

    def parse_known_args(self, args=None, namespace=None):
        if not self.env_defaults:
            return super().parse_known_args(args, namespace)
        ns = argparse.Namespace() if namespace is None else namespace
        pending: list[tuple[argparse.Action, _FromEnv]] = []
        required: list[argparse.Action] = []
        for a in self._actions:
            name = env_var(a, self.env_names)
            raw = os.environ.get(name, "") if name else ""
            if not raw.strip():  # unset or empty (compose's ${NAME:-}) = not given
                continue
            if isinstance(a, argparse._AppendAction):
                # flags add to the environment's list, like a list default
                setattr(ns, a.dest, self._env_items(a, name, raw))
            elif isinstance(a, argparse._StoreAction | argparse._StoreConstAction):
                placeholder = _FromEnv(name, raw.strip())
                setattr(ns, a.dest, placeholder)
                pending.append((a, placeholder))
            else:
                continue
            if a.required:
                a.required = False
                required.append(a)
        try:
            ns, extras = super().parse_known_args(args, ns)
        finally:
            for a in required:
                a.required = True
        for a, placeholder in pending:
            if getattr(ns, a.dest, None) is placeholder:
                setattr(ns, a.dest, self._env_value(a, placeholder.name, placeholder.raw))
        return ns, extras

    def _env_error(self, a: argparse.Action, name: str, raw: str, why: str):
        self.error(f"argument {'/'.join(a.option_strings)}: invalid value {raw!r} "
                   f"from environment variable {name}: {why}")

    def _env_convert(self, a: argparse.Action, name: str, raw: str):
        try:
            value = self._get_value(a, raw)
            self._check_value(a, value)
        except (argparse.ArgumentError, TypeError, ValueError) as exc:
            self._env_error(a, name, raw, getattr(exc, "message", str(exc)))
        return value

    def _env_items(self, a: argparse.Action, name: str, raw: str) -> list:
        return [self._env_convert(a, name, x) for x in re.split(r"[,\s]+", raw) if x]

    def _env_value(self, a: argparse.Action, name: str, raw: str):
        if isinstance(a, argparse._StoreConstAction):  # store_true / store_false / const
            word = raw.lower()
            if word in _TRUE:
                return a.const
            if word in _FALSE:
                return a.default
            self._env_error(a, name, raw, f"expected one of {sorted(_TRUE | _FALSE)}")
        if a.nargs in (argparse.ONE_OR_MORE, argparse.ZERO_OR_MORE) or isinstance(a.nargs, int):
            return self._env_items(a, name, raw)
        return self._env_convert(a, name, raw)
