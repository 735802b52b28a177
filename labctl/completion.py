"""``labctl completion bash|zsh``: shell completion generated from the argparse parser.

The script is produced by `shtab <https://github.com/iterative/shtab>`_ from the same
parser that parses the command line, so it cannot drift from the commands and options.
Arguments that name files complete as files (run files, images, output folders as
folders); a protocol argument also completes the names of the shipped protocols
(``labctl run silica-<TAB>``); ``--lab`` completes the shipped lab names and files.
"""

from __future__ import annotations

import argparse
from typing import Any

SHELLS = ("bash", "zsh")

_FILE_METAVARS = {"FILE", "RUN.h5", "IMAGE", "PROTOCOL", "LAB"}
_DIR_METAVARS = {"DIR"}
PROG = "labctl"


def _words(names: list[str]) -> str:
    return " ".join(names)


def _preamble(protocols: list[str], labs: list[str]) -> dict[str, str]:
    bash = (
        f'_labctl_protocol() {{ compgen -W "{_words(protocols)}" -- "$1"; '
        'compgen -f -- "$1"; }\n'
        f'_labctl_lab() {{ compgen -W "{_words(labs)}" -- "$1"; compgen -f -- "$1"; }}\n'
    )
    zsh = (
        "_labctl_protocol() { _alternative "
        f"'protocols:shipped protocol:({_words(protocols)})' 'files:file:_files'; }}\n"
        "_labctl_lab() { _alternative "
        f"'labs:shipped lab:({_words(labs)})' 'files:file:_files'; }}\n"
    )
    return {"bash": bash, "zsh": zsh}


def _annotate(parser: argparse.ArgumentParser) -> None:
    """Tell shtab which arguments are files, folders, protocols or labs (by metavar)."""
    import shtab

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _annotate(sub)
            continue
        metavar = action.metavar if isinstance(action.metavar, str) else None
        spec: Any = None
        if metavar == "PROTOCOL":
            spec = {"bash": "_labctl_protocol", "zsh": "_labctl_protocol"}
        elif metavar == "LAB":
            spec = {"bash": "_labctl_lab", "zsh": "_labctl_lab"}
        elif metavar in _DIR_METAVARS:
            spec = shtab.DIRECTORY
        elif metavar in _FILE_METAVARS:
            spec = shtab.FILE
        if spec is not None:
            action.complete = spec  # type: ignore[attr-defined]


def completion_script(parser: argparse.ArgumentParser, shell: str) -> str:
    """The completion script of ``parser`` for ``shell`` (``bash`` or ``zsh``)."""
    import shtab

    from labctl.catalog import shipped_names
    from labctl.lab import SHIPPED

    _annotate(parser)
    return shtab.complete(
        parser, shell=shell, preamble=_preamble(shipped_names(), list(SHIPPED))[shell]
    )
