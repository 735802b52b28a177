"""labctl on any laptop: shipped protocols by name, one version, the checkout's commit,
lab-file schema, shell completion, the camera binding optional."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import labctl
from labctl import catalog, version
from labctl.cli import main
from labctl.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = {
    "silica-1.55um",
    "silica-2.06um",
    "silica-2.36um",
    "silica-2.36um-nacl",
    "silica-2.68um",
    "silica-4.40um",
}


def run_cli(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    code = main(list(argv), out=out)
    return code, out.getvalue()


def test_shipped_protocols_are_package_data_and_the_checkout_folder_links_to_them() -> None:
    folder = catalog.shipped_dir()
    assert folder.resolve() == (Path(labctl.__file__).parent / "protocols").resolve()
    assert set(catalog.shipped_names()) == SHIPPED
    # The README's `labctl run protocols/silica-2.68um.toml` reads the same file.
    assert (ROOT / "protocols").resolve() == folder.resolve()
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "protocols/*.toml" in pyproject["tool"]["setuptools"]["package-data"]["labctl"]


def test_protocols_command_lists_every_shipped_batch_with_its_peclet() -> None:
    code, text = run_cli("protocols", "--json")
    assert code == 0
    rows = {r["name"]: r for r in json.loads(text)}
    assert set(rows) == SHIPPED
    assert round(rows["silica-4.40um"]["peclet"]) == 397
    assert rows["silica-2.36um-nacl"]["salt_mol_l"] == pytest.approx(0.01)
    code, text = run_cli("protocols")
    assert code == 0 and len(text.splitlines()) == 1 + len(SHIPPED)


def test_a_protocol_is_found_by_name_and_a_wrong_name_is_one_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = Path(catalog.resolve_protocol("silica-2.68um"))
    assert path.is_file() and path.parent.resolve() == catalog.shipped_dir().resolve()
    # An existing file always wins over a shipped name.
    assert catalog.resolve_protocol(str(ROOT / "protocols/silica-2.06um.toml")).endswith(
        "silica-2.06um.toml"
    )
    with pytest.raises(UserError, match="silica-9um: no such file or shipped protocol"):
        catalog.resolve_protocol("silica-9um")
    code, text = run_cli("plan", "silica-2.68um")
    assert code == 0 and "record" in text
    code, _ = run_cli("plan", "silica-9um")
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1 and "labctl protocols" in err


def test_version_has_one_source_the_pyproject(capsys: pytest.CaptureFixture[str]) -> None:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert labctl.__version__ == pyproject["project"]["version"]
    # No second hard-coded copy anywhere in the package.
    literal = f'"{labctl.__version__}"'
    for py in (ROOT / "labctl").rglob("*.py"):
        assert literal not in py.read_text(encoding="utf-8"), py
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out.strip() == f"labctl {labctl.__version__}"


def test_version_of_an_installed_copy_comes_from_its_metadata(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import importlib.metadata

    monkeypatch.setattr(version, "checkout_root", lambda: None)
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "7.8.9")
    assert version.package_version() == "7.8.9"

    def missing(name: str) -> str:
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", missing)
    assert version.package_version() == version.UNKNOWN_VERSION


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_source_revision_names_the_commit_and_whether_it_is_dirty(tmp_path: Path) -> None:
    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(tmp_path), *args], check=True, capture_output=True, text=True
        ).stdout.strip()

    git("init", "-q")
    (tmp_path / "pyproject.toml").write_text('[project]\nversion = "1.2.3"\n')
    git("add", "pyproject.toml")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "init")
    rev = version.source_revision(tmp_path)
    assert rev is not None and rev.commit == git("rev-parse", "HEAD") and not rev.dirty
    (tmp_path / "pyproject.toml").write_text('[project]\nversion = "1.2.4"\n')
    rev = version.source_revision(tmp_path)
    assert rev is not None and rev.dirty
    assert version.source_revision(tmp_path / "not-a-checkout") is None


def test_lab_schema_describes_lab_files_strictly(tmp_path: Path) -> None:
    code, text = run_cli("schema", "--lab")
    assert code == 0
    schema = json.loads(text)
    assert schema["title"] == "labctl lab file"
    assert set(schema["required"]) == {"lab", "stage", "camera"}
    assert schema["additionalProperties"] is False
    stage = schema["$defs"]["StageSection"]["properties"]
    assert stage["backend"]["enum"] == ["c867", "c867-tcp", "c867-emulator", "sim"]
    code, text = run_cli("schema")
    assert json.loads(text)["title"] == "labctl protocol"
    # The editors' hint line is a TOML comment: a lab file carrying it still loads.
    lab = tmp_path / "mylab.toml"
    shipped = (ROOT / "labctl/labs/sim.toml").read_text()
    lab.write_text("#:schema ./lab.schema.json\n" + shipped)
    code, text = run_cli("validate", str(lab))
    assert code == 0 and "valid lab file" in text


def _bash_complete(script: Path, words: list[str]) -> list[str]:
    line = " ".join(words)
    program = f"""
source {script}
COMP_WORDS=({line})
COMP_CWORD={len(words) - 1}
COMP_LINE="{line}"
COMP_POINT=${{#COMP_LINE}}
_shtab_labctl
printf '%s\\n' "${{COMPREPLY[@]}}"
"""
    done = subprocess.run(
        ["bash", "-c", program], capture_output=True, text=True, timeout=30, check=True
    )
    return done.stdout.split()


@pytest.mark.skipif(shutil.which("bash") is None, reason="bash is not installed")
def test_bash_completion_knows_commands_options_and_shipped_protocols(tmp_path: Path) -> None:
    code, text = run_cli("completion", "bash")
    assert code == 0
    script = tmp_path / "labctl.bash"
    script.write_text(text)
    assert "protocols" in _bash_complete(script, ["labctl", "proto"])
    assert "--through-drivers" in _bash_complete(script, ["labctl", "run", "x", "--thr"])
    assert _bash_complete(script, ["labctl", "run", "silica-2.6"]) == ["silica-2.68um"]
    assert "sim-c867" in _bash_complete(script, ["labctl", "run", "x", "--lab", "sim-"])
    code, text = run_cli("completion", "zsh")
    assert code == 0 and text.startswith("#compdef labctl")


def test_camera_backend_without_python_gphoto2_is_one_clear_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "gphoto2", None)  # as on a laptop without the binding
    code, _ = run_cli("camera", "info", "--lab", "rig")
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1
    assert "python-gphoto2" in err and "labctl[camera]" in err


def test_the_camera_binding_is_an_extra_not_a_requirement() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not any(d.startswith("gphoto2") for d in project["dependencies"])
    assert project["optional-dependencies"]["camera"] == ["gphoto2>=2.5"]
    assert not any(d.startswith("gphoto2") for d in project["optional-dependencies"]["analysis"])


@pytest.mark.skipif(
    shutil.which("git") is None or version.checkout_root() is None,
    reason="needs git and a checkout",
)
def test_a_run_from_a_checkout_records_its_commit(tmp_path: Path) -> None:
    from labctl.store import RunWriter, open_run, software_versions

    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    versions = software_versions()
    assert versions["labctl_git_commit"] == head
    assert versions["labctl_git_dirty"] in ("true", "false")
    with RunWriter("r1", tmp_path, "[batch]\n", {}, 2) as writer:
        writer.close("completed", "")
    with open_run(tmp_path / "r1.h5") as run:
        assert run.versions["labctl_git_commit"] == head
