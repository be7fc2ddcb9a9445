"""What every ``uva-*`` command shares: an argument parser whose errors are one line (with "did you
mean" for a misspelled flag or ``--config.`` override), and :func:`run`, which turns the errors a
user can fix (a bad path, config field, dataset or checkpoint) into one ``prog: error: ...`` line
and exit status 1 instead of a traceback. ``UVA_TRACEBACK=1`` re-raises them (for bug reports).

Path flags use ``type=cli_path`` (:func:`uva_jax.utils.paths.cli_path`): absolute from the start.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import NoReturn

from uva_jax.utils.paths import cli_path

__all__ = ["ArgumentParser", "cli_path", "run", "split_overrides", "unknown_arguments"]

TRACEBACK_ENV = "UVA_TRACEBACK"


def _option_strings(parser: argparse.ArgumentParser) -> list[str]:
    """Every ``--flag`` of ``parser`` and its sub-commands."""
    out = [s for s in parser._option_string_actions if s.startswith("--")]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out += _option_strings(sub)
    return sorted(set(out))


def _did_you_mean(word: str, choices: Iterable[str]) -> str:
    near = difflib.get_close_matches(word.split("=", 1)[0], list(choices), n=2, cutoff=0.6)
    return f" (did you mean {' or '.join(near)}?)" if near else ""


def unknown_arguments(parser: argparse.ArgumentParser, args: Sequence[str]) -> str:
    """``"unrecognized arguments: --episode 2 (did you mean --episodes?)"`` (``""`` for none)."""
    if not args:
        return ""
    flag = next((a for a in args if a.startswith("-")), args[0])
    return f"unrecognized arguments: {' '.join(args)}{_did_you_mean(flag, _option_strings(parser))}"


def split_overrides(parser: argparse.ArgumentParser, rest: Sequence[str]) -> list[str]:
    """The ``--config.a.b=v`` overrides among the arguments ``parse_known_args`` left over; anything
    else is a usage error (:meth:`ArgumentParser.error`)."""
    bad = [r for r in rest if not r.startswith("--config.")]
    if bad:
        parser.error(unknown_arguments(parser, bad) + " (config overrides look like --config.train.batch_size=64)")
    return list(rest)


class ArgumentParser(argparse.ArgumentParser):
    """``argparse`` with one-line errors (``prog: error: ...``, exit 2) that suggest the closest flag."""

    def error(self, message: str) -> NoReturn:
        if message.startswith("unrecognized arguments: ") and "did you mean" not in message:
            flags = [a for a in message.removeprefix("unrecognized arguments: ").split() if a.startswith("-")]
            if flags:
                message += _did_you_mean(flags[0], _option_strings(self))
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _project_errors() -> tuple[type[BaseException], ...]:
    """The project's error types, imported only when something went wrong and only those whose
    modules load (uva-serve runs an export without jax, so without the checkpoint module)."""
    out: list[type[BaseException]] = []
    for module, name in (
        ("uva_jax.configs_io", "ConfigError"),
        ("uva_jax.data.episodes", "DataError"),
        ("uva_jax.utils.checkpoints", "CheckpointError"),
    ):
        try:
            out.append(getattr(importlib.import_module(module), name))
        except ImportError:
            continue
    return tuple(out)


def user_errors() -> tuple[type[BaseException], ...]:
    """The exceptions that describe a fixable input."""
    return (
        *_project_errors(),
        FileNotFoundError,
        FileExistsError,
        NotADirectoryError,
        IsADirectoryError,
        PermissionError,
        FloatingPointError,  # a non-finite loss: the message names the step and the windows
        NotImplementedError,  # a config asking for what is not implemented (the message says what)
        ValueError,  # bad values: config validation, input shapes, conversion reports
    )


def message(e: BaseException) -> str:
    """The text of an error (a ``KeyError``'s without the quotes ``str`` adds)."""
    if isinstance(e, KeyError) and len(e.args) == 1 and isinstance(e.args[0], str):
        return e.args[0]
    return str(e) or type(e).__name__


def run(prog: str, body: Callable[[], int]) -> int:
    """``body()``; a user error (:func:`user_errors`) becomes ``prog: error: MESSAGE`` on stderr and
    exit status 1 (``UVA_TRACEBACK=1``: raised as it is)."""
    try:
        return body()
    except Exception as e:
        if os.environ.get(TRACEBACK_ENV, "") not in ("", "0") or not isinstance(e, user_errors()):
            raise
        print(f"{prog}: error: {message(e)}", file=sys.stderr)
        return 1
