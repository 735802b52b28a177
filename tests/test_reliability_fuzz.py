"""Bad input never shows a traceback: fuzzed protocols, lab files, ``--set`` and run files.

Property-based (hypothesis): any TOML text (random documents, and the shipped protocol and
lab files with random keys deleted, replaced or added), any bytes, any list of overrides
given to ``labctl validate`` ends with exit 0 and a "valid" line, or exit 1 and one line per
problem, each ``FILE: field: reason`` (a syntax error names no field: ``FILE: reason``).
The loaders themselves raise nothing but :class:`~labctl.errors.UserError`.

Run files: a real run file is damaged (truncated, overwritten, bit-flipped, attributes and
groups rewritten with h5py) and given to ``labctl show`` and ``labctl show --json``: the
result is either the normal summary (the damage was where ``show`` does not look) or exit
1 and one line naming the file. HDF5 is a C library, so the damaged files are opened in a
worker process (this file, run as a script) that hypothesis drives; a crash of the worker
would be seen, not suffered.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import json
import math
import os
import random
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from labctl.cli import main
from labctl.lab import Lab, shipped_path
from labctl.protocol import Protocol

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "protocols" / "silica-2.68um.toml"
FUZZ = settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


# -- TOML documents ------------------------------------------------------------------------


def _toml_string(text: str) -> str:
    out = ['"']
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, dt.datetime | dt.date):
        return value.isoformat()
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return (
            "{" + ", ".join(f"{_toml_string(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
        )
    raise TypeError(type(value))


def to_toml(data: dict[str, Any]) -> str:
    """TOML text for ``data``: top-level values, then one table per dict (nested: inline)."""
    lines = [
        f"{_toml_string(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)
    ]
    for key, table in data.items():
        if isinstance(table, dict):
            lines.append(f"[{_toml_string(key)}]")
            lines += [f"{_toml_string(k)} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def _field_names(model: type[Any]) -> list[str]:
    names: list[str] = []
    for name, info in model.model_fields.items():
        names.append(name)
        sub = info.annotation
        if isinstance(sub, type) and hasattr(sub, "model_fields"):
            names += _field_names(sub)
    return names


KNOWN_KEYS = sorted(set(_field_names(Protocol) + _field_names(Lab)))
keys = st.one_of(st.sampled_from(KNOWN_KEYS), st.text(min_size=1, max_size=12))
scalars = st.one_of(
    st.integers(min_value=-(10**15), max_value=10**15),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=16),
    st.sampled_from(["sim", "c867", "c867-emulator", "log", "linear", "POS?", "JPEG Fine"]),
    st.dates(),
    st.datetimes(),
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=3),
    max_leaves=8,
)
documents = st.dictionaries(
    keys, st.one_of(values, st.dictionaries(keys, values, max_size=6)), max_size=8
)


@st.composite
def mutated(draw: st.DrawFn, base: dict[str, Any]) -> dict[str, Any]:
    """``base`` with a few keys deleted, replaced by random values, or added."""
    data: dict[str, Any] = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(min_value=1, max_value=4))):
        section = draw(st.sampled_from(sorted(data)))
        table = data[section]
        action = draw(st.sampled_from(["delete", "replace", "add", "section"]))
        if action == "section":
            data[section] = draw(values)
        elif not isinstance(table, dict) or not table:
            data[section] = draw(st.dictionaries(keys, values, max_size=3))
        elif action == "delete":
            del table[draw(st.sampled_from(sorted(table)))]
        elif action == "replace":
            table[draw(st.sampled_from(sorted(table)))] = draw(values)
        else:
            table[draw(keys)] = draw(values)
    return data


def _load(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = tomllib.loads(path.read_text())
    return data


BASE_DATA = _load(BASE)
LAB_DATA = _load(shipped_path("sim-c867"))
LAB_DATA["faults"] = {
    "camera": {"busy": [3, 4], "error": {"every": 5}, "hang_s": 10.0},
    "c867": {"silence": [{"command": "POS?", "at": [7]}], "late": [{"command": "ONT?"}]},
}


# -- checking what the CLI says ------------------------------------------------------------


@contextlib.contextmanager
def captured_stderr() -> Iterator[io.StringIO]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        yield err


def cli(*argv: str) -> tuple[int, list[str]]:
    """``labctl ARGV`` in this process: the exit code and every line written."""
    out = io.StringIO()
    with captured_stderr() as err:
        code = main(list(argv), out=out)
    # Lines as a terminal shows them: split at LF only (str.splitlines also splits at
    # \x1c-\x1e, \x85, \u2028, which a key may contain and a terminal does not break at).
    text = out.getvalue() + err.getvalue()
    return code, text.removesuffix("\n").split("\n") if text else []


def assert_validated(path: Path, code: int, lines: list[str]) -> None:
    """Exit 0 with one "valid" line (then only the design's ``FILE: warning: field: …``
    lines, e.g. a θ_start at or below θ_c), or exit 1 with ``FILE: [field: ]reason``
    lines."""
    assert code in (0, 1), (code, lines)
    assert lines, "nothing was said"
    assert not any("Traceback" in line for line in lines)
    prefix = f"{path}: "
    for line in lines:
        assert line.startswith(prefix), (line, lines)
        assert line[len(prefix) :].strip(), line
    if code == 0:
        assert lines[0].startswith(f"{prefix}valid"), lines
        assert all(line.startswith(f"{prefix}warning: ") for line in lines[1:]), lines


def check_text(tmp_path: Path, name: str, data: bytes) -> None:
    """``labctl validate`` (which picks the protocol or the lab loader) says it right."""
    path = tmp_path / name
    path.write_bytes(data)
    code, lines = cli("validate", str(path))
    assert_validated(path, code, lines)


# -- protocols, lab files, overrides ---------------------------------------------------------


@FUZZ
@given(doc=st.one_of(documents, mutated(BASE_DATA)))
def test_any_protocol_document_is_valid_or_one_line_per_problem(
    tmp_path: Path, doc: dict[str, Any]
) -> None:
    check_text(tmp_path, "p.toml", to_toml(doc).encode())


@FUZZ
@given(doc=st.one_of(documents.map(lambda d: {"lab": {"name": "x"}, **d}), mutated(LAB_DATA)))
def test_any_lab_document_is_valid_or_one_line_per_problem(
    tmp_path: Path, doc: dict[str, Any]
) -> None:
    check_text(tmp_path, "lab.toml", to_toml(doc).encode())


@FUZZ
@given(
    data=st.one_of(
        st.binary(max_size=300),
        st.text(max_size=300).map(lambda t: t.encode("utf-8", "surrogatepass")),
        st.builds(lambda t, cut: t[:cut], st.just(BASE.read_bytes()), st.integers(0, 4000)),
    )
)
def test_any_bytes_give_one_line_per_problem(tmp_path: Path, data: bytes) -> None:
    check_text(tmp_path, "bytes.toml", data)


override_keys = st.one_of(
    st.sampled_from(
        [f"{s}.{k}" for s, t in BASE_DATA.items() if isinstance(t, dict) for k in t]
        + ["record", "tilt.theta_start_deg.x", "new.key", "a..b", ".x", "x."]
    ),
    st.text(max_size=15),
)
override_values = st.one_of(
    st.text(max_size=15),
    values.map(_toml_value),
    st.sampled_from(["[10, 15]", "[]", "inf", "nan", '"2.68"', "1e400", "{a = 1}", "[1,", "="]),
)
overrides = st.one_of(
    st.builds(lambda k, v: f"{k}={v}", override_keys, override_values),
    st.text(max_size=20),
)


@FUZZ
@given(items=st.lists(overrides, min_size=1, max_size=4))
def test_any_overrides_give_one_line_per_problem(items: list[str]) -> None:
    code, lines = cli("validate", str(BASE), *[f"--set={item}" for item in items])
    assert_validated(BASE, code, lines)


# -- damaged run files -----------------------------------------------------------------------


def _damage(src: Path, dst: Path, how: str, rng: random.Random) -> None:
    """Write a damaged copy of run file ``src`` to ``dst``."""
    data = bytearray(src.read_bytes())
    if how == "truncate":
        del data[rng.randrange(len(data)) :]
    elif how == "overwrite":
        start = rng.randrange(len(data))
        data[start : start + rng.randint(1, 4096)] = rng.randbytes(rng.randint(1, 4096))
    elif how == "flip":
        for _ in range(rng.randint(1, 64)):
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
    elif how == "zero":
        start = rng.randrange(len(data))
        data[start : start + 4096] = bytes(len(data[start : start + 4096]))
    elif how == "garbage":
        data = bytearray(rng.randbytes(rng.randint(0, 5000)))
    dst.write_bytes(bytes(data))
    if how == "h5edit":
        _edit_with_h5py(dst, rng)


def _edit_with_h5py(path: Path, rng: random.Random) -> None:
    import h5py
    import numpy as np

    with h5py.File(path, "r+") as f:
        choice = rng.randrange(9)
        if choice == 0:
            f.attrs["status"] = rng.choice(["done", "", "running\n", "x" * 300])
        elif choice == 1:
            f.attrs["n_avalanches"] = np.int64(rng.choice([-1, 2, 10**9]))
        elif choice == 2:
            del f["avalanche_01"]
        elif choice == 3:
            f["avalanche_01"].attrs["n_committed"] = np.int64(rng.choice([-5, 10**6]))
        elif choice == 4:
            del f["avalanche_01/theta/theta_deg"]
        elif choice == 5:
            f.attrs["labctl_run_format"] = rng.choice([np.int64(99), "one"])
        elif choice == 6:
            del f["provenance"]
        elif choice == 7:
            del f.attrs[rng.choice(["status", "run_id", "n_drums", "start_time"])]
        else:
            f["events"].attrs["n_committed"] = np.int64(10**6)


def show_worker(source: str, work_dir: str, examples: int, run_seed: str) -> None:
    """Hypothesis-driven from ``run_seed``: damage ``source`` and give it to ``labctl show``;
    one JSON line per case on stdout (written before the case runs, so a crash names it)."""
    src, work = Path(source), Path(work_dir)

    @seed(run_seed)
    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        derandomize=False,
        suppress_health_check=list(HealthCheck),
    )
    @given(
        how=st.sampled_from(["truncate", "overwrite", "flip", "zero", "garbage", "h5edit"]),
        seed=st.integers(0, 2**32 - 1),
        as_json=st.booleans(),
    )
    def case(how: str, seed: int, as_json: bool) -> None:
        dst = work / f"damaged-{how}.h5"
        print(json.dumps({"case": how, "seed": seed, "json": as_json}), flush=True)
        _damage(src, dst, how, random.Random(seed))
        out = io.StringIO()
        with captured_stderr() as err:
            code = main(["show", str(dst), *(["--json"] if as_json else [])], out=out)
        print(json.dumps({"code": code, "out": out.getvalue(), "err": err.getvalue()}), flush=True)

    case()


@pytest.fixture(scope="module")
def run_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out_dir = tmp_path_factory.mktemp("runs")
    argv = ["run", str(BASE), "--sim", "--out", str(out_dir)]
    argv += ["--set", "record.frames=6", "--set", "record.duration_s=600"]
    assert main(argv, out=io.StringIO()) == 0
    (path,) = out_dir.glob("*.h5")
    return path


def test_damaged_run_files_give_one_clear_line(
    run_file: Path, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    # The worker's examples follow the session's hypothesis seed (fresh and printed under CI),
    # else a fresh one that a failure names.
    run_seed = str(request.config.getoption("hypothesis_seed", None) or random.randrange(2**32))
    work = tmp_path / "work"
    work.mkdir()
    proc = subprocess.run(
        [sys.executable, __file__, "show-worker", str(run_file), str(work), "300", run_seed],
        capture_output=True,
        text=True,
        timeout=110,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    records = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert proc.returncode == 0, (run_seed, proc.stderr[-3000:], records[-2:])
    cases = [(records[i], records[i + 1]) for i in range(0, len(records) - 1, 2)]
    assert len(cases) >= 200, run_seed
    failures = 0
    for case, result in cases:
        err_lines = result["err"].strip().splitlines()
        if result["code"] == 0:
            assert not err_lines, (case, result)
            assert result["out"].strip(), (case, result)
            continue
        failures += 1
        assert result["code"] == 1, (case, result)
        assert len(err_lines) == 1 and "Traceback" not in result["err"], (case, result)
        assert err_lines[0].startswith("labctl show: ") and "damaged-" in err_lines[0], case
    assert failures >= len(cases) // 4, run_seed  # most damage is seen


def test_missing_empty_and_non_run_files_give_one_clear_line(tmp_path: Path) -> None:
    import h5py

    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = [1, 2, 3]
    for path in (tmp_path / "nowhere.h5", empty, other, tmp_path, BASE):
        code, lines = cli("show", str(path))
        assert code == 1 and len(lines) == 1, lines
        assert lines[0].startswith(f"labctl show: {path}: "), lines


# -- loader bugs found by this campaign (in labctl/protocol.py, reported) -------------------


def test_a_list_for_a_number_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text(BASE.read_text().replace("density_kg_m3 = 1850.0", "density_kg_m3 = []"))
    assert "density_kg_m3 = []" in path.read_text()
    code, lines = cli("validate", str(path))
    assert code == 1 and len(lines) == 1
    assert lines[0].startswith(f"{path}: batch.density_kg_m3: ")


def test_a_key_with_a_line_break_stays_on_one_line(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text(BASE.read_text().replace("[drum]", '[drum]\n"a\\nb" = 1'))
    code, lines = cli("validate", str(path))
    assert code == 1
    assert_validated(path, code, lines)


if __name__ == "__main__" and sys.argv[1:2] == ["show-worker"]:
    show_worker(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])
