"""The protocols shipped inside the package, found by name.

The batch protocols live in ``labctl/protocols/*.toml`` (package data, so an installed
labctl has them; the checkout's top-level ``protocols/`` is a link to that folder). A
protocol argument that is an existing file is that file; otherwise a bare name such as
``silica-2.68um`` (no folder, no ``.toml``) is looked up among the shipped protocols.
"""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from labctl.errors import UserError


def shipped_dir() -> Path:
    """The folder of the shipped protocol files (inside the installed package)."""
    return Path(str(importlib.resources.files("labctl") / "protocols"))


def shipped_names() -> list[str]:
    """Names (file stems) of the shipped protocols, sorted."""
    return sorted(p.stem for p in shipped_dir().glob("*.toml"))


def resolve_protocol(arg: str) -> str:
    """The path of the protocol ``arg`` names: an existing file as given, else a shipped
    protocol by name; a :class:`UserError` naming the shipped ones otherwise."""
    if Path(arg).exists():
        return arg
    bare = "/" not in arg and "\\" not in arg and not arg.endswith(".toml")
    if bare:
        candidate = shipped_dir() / f"{arg}.toml"
        if candidate.is_file():
            return str(candidate)
    names = ", ".join(shipped_names())
    what = "no such file" if not bare else "no such file or shipped protocol"
    raise UserError(f"{arg}: {what} (shipped protocols: {names}; see labctl protocols)")


@dataclass(frozen=True)
class ShippedProtocol:
    """One shipped protocol and the numbers ``labctl protocols`` shows."""

    name: str
    path: Path
    material: str
    fluid: str
    diameter_um: float
    salt_mol_l: float
    theta_start_deg: tuple[float, ...]
    record_duration_s: float
    frames: int
    peclet: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "path": str(self.path),
            "material": self.material,
            "fluid": self.fluid,
            "diameter_um": self.diameter_um,
            "salt_mol_l": self.salt_mol_l,
            "theta_start_deg": list(self.theta_start_deg),
            "record_duration_s": self.record_duration_s,
            "frames": self.frames,
            "peclet": self.peclet,
        }


def shipped_protocols() -> list[ShippedProtocol]:
    """Every shipped protocol, validated (a broken shipped file raises its problems)."""
    from labctl.protocol import derived, load_protocol

    out: list[ShippedProtocol] = []
    for name in shipped_names():
        path = shipped_dir() / f"{name}.toml"
        p = load_protocol(path).protocol
        out.append(
            ShippedProtocol(
                name=name,
                path=path,
                material=p.batch.material,
                fluid=p.batch.fluid,
                diameter_um=p.batch.diameter_um,
                salt_mol_l=p.batch.salt_mol_l,
                theta_start_deg=tuple(p.tilt.angles_deg),
                record_duration_s=p.record.duration_s,
                frames=p.record.frames,
                peclet=derived(p)["peclet"],
            )
        )
    return out
