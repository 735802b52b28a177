"""Which labctl this is: the package version and, from a git checkout, the commit.

The version has one source, ``[project] version`` in ``pyproject.toml``; an installed
labctl (wheel or editable) reads it back from its package metadata. A checkout that was
never installed (``PYTHONPATH=.``) reads the same line of the checkout's
``pyproject.toml``. :func:`source_revision` tells which commit a checkout is at, so that a
run from a checkout records exactly the code that ran.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

DISTRIBUTION = "labctl"
UNKNOWN_VERSION = "0+unknown"
GIT_TIMEOUT_S = 5.0
"""How long a git query may take before the revision is reported as unknown, s."""


def checkout_root() -> Path | None:
    """The checkout this package was imported from (a folder holding ``.git`` and
    ``pyproject.toml`` beside ``labctl/``), or ``None`` for an installed wheel."""
    root = Path(__file__).resolve().parent.parent
    if (root / "pyproject.toml").is_file() and (root / ".git").exists():
        return root
    return None


def package_version() -> str:
    """labctl's version: package metadata, else the checkout's ``pyproject.toml``."""
    root = checkout_root()
    if root is not None:
        # A checkout may be imported while another copy is installed: trust the checkout.
        try:
            data = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))
            return str(data["project"]["version"])
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            pass
    import importlib.metadata  # only for installed copies (about 40 ms to import)

    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return UNKNOWN_VERSION


@dataclass(frozen=True)
class SourceRevision:
    """The git commit of a checkout and whether tracked files differ from it."""

    commit: str
    dirty: bool

    def as_dict(self) -> dict[str, str | bool]:
        return {"commit": self.commit, "dirty": self.dirty}


def _git(root: Path, *args: str) -> str | None:
    import subprocess

    try:
        done = subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT_S,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def source_revision(root: Path | None = None) -> SourceRevision | None:
    """The commit of the checkout labctl runs from (``None`` for an installed wheel, or
    when git is missing or fails); ``dirty`` when tracked files have uncommitted changes."""
    root = root if root is not None else checkout_root()
    if root is None:
        return None
    head = _git(root, "rev-parse", "HEAD")
    status = _git(root, "status", "--porcelain", "--untracked-files=no")
    if head is None or status is None:
        return None
    return SourceRevision(head.strip(), bool(status.strip()))
