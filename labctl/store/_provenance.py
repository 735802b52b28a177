"""Provenance for run files: software versions, host, lab file, hardware identities, seed.

Versions come from installed package metadata (``importlib.metadata``), so nothing heavy is
imported to learn them. Two exceptions, both cheap: the HDF5 library version is asked of
h5py, which the run-file code has loaded anyway, and the libgphoto2 version is asked of
python-gphoto2 (a thin binding, about 10 ms to load) because no metadata carries it; if
python-gphoto2 is absent or fails to load, the entry says so instead.

The provenance dictionary (JSON-compatible) has these keys; any other keys the caller adds
are kept as they are:

* ``versions``: ``{"labctl", "python", "numpy", "h5py", "hdf5", "pipython", "gphoto2",
  "libgphoto2", "pydantic", "pillow"}`` → version strings (``"not installed"`` if absent);
  when labctl runs from a git checkout also ``"labctl_git_commit"`` (the commit hash) and
  ``"labctl_git_dirty"`` (``"true"`` when tracked files differ from it, else ``"false"``);
* ``host``, ``platform``: host name and ``platform.platform()``;
* ``command_line``: the argument vector as a list of strings;
* ``lab_file_path``, ``lab_file_text``: which lab file described the hardware, verbatim;
* ``stage``, ``camera``: identity mappings (``StageIdentity.as_dict()`` and
  ``CameraIdentity.as_dict()``);
* ``seed``: the simulation seed (an int), or ``None`` for a run on real hardware.
"""

from __future__ import annotations

import functools
import importlib.metadata
import json
import platform
import socket
import sys
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

from labctl import __version__
from labctl.version import SourceRevision, source_revision

NOT_INSTALLED = "not installed"

_DISTRIBUTIONS = {
    "numpy": "numpy",
    "h5py": "h5py",
    "pipython": "pipython",
    "gphoto2": "gphoto2",
    "pydantic": "pydantic",
    "pillow": "pillow",
}


class _HasAsDict(Protocol):
    def as_dict(self) -> Mapping[str, str]: ...


def _dist_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return NOT_INSTALLED


def _hdf5_version() -> str:
    try:
        import h5py
    except ImportError:
        return NOT_INSTALLED
    return str(h5py.version.hdf5_version)


def _libgphoto2_version() -> str:
    if _dist_version("gphoto2") == NOT_INSTALLED:
        return NOT_INSTALLED
    try:
        import gphoto2

        info = gphoto2.gp_library_version(gphoto2.GP_VERSION_SHORT)
        return str(info[0])
    except Exception as exc:  # any failure to load the binding is reported, not raised
        return f"unknown ({type(exc).__name__})"


def software_versions() -> dict[str, str]:
    """Versions of labctl, Python and the libraries a run depends on (see module doc)."""
    versions = {"labctl": __version__, "python": platform.python_version()}
    for key, dist in _DISTRIBUTIONS.items():
        versions[key] = _dist_version(dist)
    versions["hdf5"] = _hdf5_version()
    versions["libgphoto2"] = _libgphoto2_version()
    revision = _checkout_revision()
    if revision is not None:
        versions["labctl_git_commit"] = revision.commit
        versions["labctl_git_dirty"] = "true" if revision.dirty else "false"
    return versions


@functools.cache
def _checkout_revision() -> SourceRevision | None:
    """The checkout's commit, asked of git once per process (two short git calls)."""
    return source_revision()


def _identity(value: _HasAsDict | Mapping[str, Any] | None) -> dict[str, str] | None:
    if value is None:
        return None
    mapping = value if isinstance(value, Mapping) else value.as_dict()
    return {str(k): str(v) for k, v in mapping.items()}


def collect_provenance(
    *,
    lab_file_text: str = "",
    lab_file_path: str = "",
    stage_identity: _HasAsDict | Mapping[str, Any] | None = None,
    camera_identity: _HasAsDict | Mapping[str, Any] | None = None,
    seed: int | None = None,
    command_line: Sequence[str] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The provenance dictionary for a run (keys in the module docstring).

    ``command_line`` defaults to ``sys.argv``; ``extra`` entries are added last (they may
    override nothing above — a clash raises ``ValueError``).
    """
    prov: dict[str, Any] = {
        "versions": software_versions(),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "command_line": list(sys.argv if command_line is None else command_line),
        "lab_file_path": lab_file_path,
        "lab_file_text": lab_file_text,
        "stage": _identity(stage_identity),
        "camera": _identity(camera_identity),
        "seed": None if seed is None else int(seed),
    }
    if extra:
        clash = sorted(set(extra) & set(prov))
        if clash:
            raise ValueError(f"extra provenance keys clash with standard ones: {clash}")
        prov.update(extra)
    return prov


def complete_provenance(provenance: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``provenance`` with the standard keys the caller left out filled in
    (versions, host, platform, command line; empty lab file; no identities; no seed),
    checked to be JSON-serialisable (``ValueError`` otherwise)."""
    full = collect_provenance()
    full.update(dict(provenance))
    versions = dict(software_versions())
    versions.update(full.get("versions") or {})
    full["versions"] = versions
    try:
        json.dumps(full, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"provenance must be JSON-serialisable: {exc}") from exc
    return full
