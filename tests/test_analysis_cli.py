"""labctl analyze on small simulated runs: numbers, JSON, figures, unreadable files."""

from __future__ import annotations

import io
import json
import math
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from labctl.analysis import cli
from labctl.analysis.runs import Analysis, analyze
from labctl.cli import main
from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["--set", "record.frames=40", "--set", "record.duration_s=20000"]
BATCHES = ("silica-2.68um", "silica-4.40um")
BURST_BATCH = "silica-2.68um"
BURST = ["--set", "record.bursts=[{at_s = 40.0, frames = 8, interval_s = 1.5}]"]
"""The 2.68 µm run also takes a burst of 8 frames 1.5 s apart (the simulated D7100's cycle)
at 40 s (creep), for its heat map."""


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """Two short simulated runs of batches of different Pe (seed 0, 40 frames, 5.6 h)."""
    out = tmp_path_factory.mktemp("runs")
    paths = []
    for batch in BATCHES:
        folder = out / batch
        extra = BURST if batch == BURST_BATCH else []
        code = main(
            [
                "run",
                str(ROOT / "protocols" / f"{batch}.toml"),
                "--out",
                str(folder),
                *SHORT,
                *extra,
            ],
            out=io.StringIO(),
        )
        assert code == 0
        (path,) = folder.glob("*.h5")
        paths.append(str(path))
    return paths


@pytest.fixture(scope="module")
def analysis(runs: list[str]) -> Analysis:
    return analyze(runs)


def test_results_agree_with_the_simulated_world(runs: list[str], analysis: Analysis) -> None:
    """The analysis never reads the truth; here the truth checks it."""
    assert [r.batch for r in analysis.runs] == list(BATCHES)
    for run, path in zip(analysis.runs, runs, strict=True):
        (av,) = run.avalanches
        assert av.theta_c.n >= 10 and not av.theta_c_lower_bound
        # The world's θ_c is 8° with 3 % drum-to-drum scatter.
        assert av.theta_c.mean == pytest.approx(8.0, abs=0.35)
        assert 0.05 < av.theta_c.sd < 0.6
        assert av.theta_c.ci95[0] < av.theta_c.mean < av.theta_c.ci95[1]
        # The slope matches the model's over the same window, at the joint α.
        assert av.model_slope_deg_per_decade is not None
        assert av.slope.mean == pytest.approx(av.model_slope_deg_per_decade, rel=0.15)
        assert av.alpha is not None and av.alpha.ci95[0] < 2.64 < av.alpha.ci95[1]
        assert not av.alpha_problem
        with open_run(path) as rf:
            truth = rf.avalanches[0].theta_true_deg
            assert truth is not None
            assert np.nanmax(np.abs(av.theta_deg - truth)) < 0.6
        # The moving layer is at the surface: the top band is above the deep pile (the
        # 4.40 µm pile barely creeps, 0.14°/decade; 1 s lags see less motion than 20 s).
        hm = av.heatmap
        assert hm is not None and hm.registration_score > 5
        assert hm.top_dn > 1.05 * hm.deep_dn
        if run.batch == BURST_BATCH:  # the map of the burst: its 7 pairs, 1.5 s apart
            assert hm.n_pairs == 7 and 40.0 <= hm.t_from_s < hm.t_to_s < 52.0
            assert hm.lag_max_s < 2.0 and hm.top_dn > 1.15 * hm.deep_dn
        assert hm.band_beads < 4
    fit = analysis.alpha
    assert fit is not None and fit.n_batches == 2
    lo, hi = fit.ci95
    assert lo < fit.value < hi
    assert fit.value == pytest.approx(2.64, rel=0.06)


def test_json_shape(runs: list[str], analysis: Analysis) -> None:
    out = io.StringIO()
    assert cli.report(analysis, True, None, out) == 0
    doc = json.loads(out.getvalue())
    assert set(doc["alpha"]) >= {"value", "ci95"} and len(doc["alpha"]["ci95"]) == 2
    assert [r["file"] for r in doc["runs"]] == runs
    for r in doc["runs"]:
        assert r["batch"] in BATCHES and r["peclet"] > 1
        (av,) = r["avalanches"]
        assert av["theta_start_deg"] == 15.0
        assert math.isfinite(av["theta_c_deg"]["mean"])
        assert av["slope_deg_per_decade"]["mean"] < 0
        assert av["alpha"]["ci95"][0] < av["alpha"]["value"] < av["alpha"]["ci95"][1]
        assert len(av["drums"]) == 12
        drum = av["drums"][0]
        assert {"drum", "theta_c_deg", "theta_c_sigma_deg", "slope_deg_per_decade", "flags"} <= set(
            drum
        )
        assert drum["drum"] == 1
        assert av["heatmap"]["n_pairs"] >= 3


def test_one_batch_cannot_determine_alpha(
    runs: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    out = io.StringIO()
    assert cli.run(runs[:1], True, None, out) == 0
    doc = json.loads(out.getvalue())
    assert doc["alpha"] is None and len(doc["runs"]) == 1
    assert capsys.readouterr().err == ""


def test_table_and_figures(analysis: Analysis, tmp_path: Path) -> None:
    out = io.StringIO()
    assert cli.report(analysis, False, str(tmp_path / "figs"), out) == 0
    text = out.getvalue()
    assert text.splitlines()[0].split()[:2] == ["batch", "Pe"]
    assert "α = " in text and "heat map" in text
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert names == sorted(
        [
            "analysis-theta.png",
            "analysis-regimes.png",
            "analysis-batches.png",
            "analysis-model.png",
            "analysis-slopes.png",
        ]
        + [f"analysis-heatmap-{b}.png" for b in BATCHES]
    )
    for name in names:
        with Image.open(tmp_path / "figs" / name) as im:
            assert im.format == "PNG" and im.width >= 500 and im.height >= 300


def test_figures_without_matplotlib_is_one_line(
    runs: list[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails
    out = io.StringIO()
    assert cli.run(runs, False, str(tmp_path / "figs"), out) == 1
    err = capsys.readouterr().err
    assert err == cli.MATPLOTLIB_MISSING + "\n"
    assert out.getvalue() == "" and not (tmp_path / "figs").exists()


def test_unreadable_files_are_one_line_each(
    runs: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = tmp_path / "notes.h5"
    text.write_text("not a run file\n")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    missing = tmp_path / "missing.h5"
    out = io.StringIO()
    code = cli.run([runs[0], str(text), str(other), str(missing)], False, None, out)
    assert code == 1 and out.getvalue() == ""
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 3
    for line, path in zip(lines, (text, other, missing), strict=True):
        assert line.startswith(f"{path}: ") and "Traceback" not in line
