"""``labctl estimate``: any drum photo in, a table or JSON out, one clear line on bad input."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from PIL import Image
from test_estimate_synth import grid_frame, scaled_look, tile

from labctl.estimate.cli import run

R = 60.0


def _save(img: np.ndarray, path: Path, **kw: object) -> str:
    Image.fromarray(img).save(path, **kw)  # type: ignore[arg-type]
    return str(path)


def test_json_for_png_jpeg_and_colour_tiff(tmp_path: Path) -> None:
    a = tile(15.0, look=scaled_look(R), seed=1, radius=R, size=144).image
    b = tile(-22.0, look=scaled_look(R), seed=2, radius=R, size=144).image
    pa = _save(a, tmp_path / "a.png")
    pb = _save(b, tmp_path / "b.jpg", quality=90)
    pc = _save(np.repeat(a[:, :, None], 3, axis=2), tmp_path / "c.tif")
    out = io.StringIO()
    assert run([pa, pb, pc], as_json=True, zero=None, out=out) == 0
    data = json.loads(out.getvalue())
    assert [d["image"] for d in data] == [pa, pb, pc]
    for entry, theta in zip(data, (15.0, -22.0, 15.0), strict=True):
        assert len(entry["drums"]) == 1
        drum = entry["drums"][0]
        assert set(drum) == {"index", "center_px", "radius_px", "theta_deg", "sigma_deg", "quality"}
        assert drum["quality"] == "ok"
        assert abs(drum["theta_deg"] - theta) < 0.35
        assert abs(drum["radius_px"] - R) < 0.5
        assert len(drum["center_px"]) == 2


def test_suspension_is_null_in_json(tmp_path: Path) -> None:
    img = tile(0.0, look=scaled_look(R), seed=3, radius=R, size=144, phase="suspension").image
    out = io.StringIO()
    assert run([_save(img, tmp_path / "s.png")], as_json=True, zero=None, out=out) == 0
    drum = json.loads(out.getvalue())[0]["drums"][0]
    assert drum["quality"] == "suspension"
    assert drum["theta_deg"] is None and drum["sigma_deg"] is None


def test_table_and_zero(tmp_path: Path) -> None:
    flat = _save(grid_frame(thetas=[0.5] * 12, seed=1).image, tmp_path / "flat.png")
    tilted = _save(grid_frame(thetas=[5.5] * 12, seed=2).image, tmp_path / "tilted.png")
    out = io.StringIO()
    assert run([tilted], as_json=False, zero=flat, out=out) == 0
    text = out.getvalue()
    assert "roll from" in text and "theta_deg" in text
    rows = [line.split() for line in text.splitlines() if line.endswith("  ok")]
    thetas = [float(r[-3]) for r in rows]
    assert len(thetas) == 12
    assert abs(float(np.mean(thetas)) - 5.0) < 0.1
    out = io.StringIO()
    assert run([tilted], as_json=True, zero=flat, out=out) == 0
    vals = [d["theta_deg"] for d in json.loads(out.getvalue())[0]["drums"]]
    assert abs(float(np.mean(vals)) - 5.0) < 0.1


def test_unreadable_image_is_one_clear_line(tmp_path: Path) -> None:
    good = _save(
        tile(5.0, look=scaled_look(R), seed=4, radius=R, size=144).image, tmp_path / "g.png"
    )
    junk = tmp_path / "junk.jpg"
    junk.write_text("not an image")
    missing = str(tmp_path / "nope.png")
    for bad, reason in ((str(junk), "cannot identify"), (missing, "no such file")):
        out = io.StringIO()
        assert run([good, bad], as_json=True, zero=None, out=out) == 1
        lines = out.getvalue().splitlines()
        assert len(lines) == 1
        assert lines[0].startswith(f"{bad}: cannot read image: ")
        assert reason in lines[0]
        assert "Traceback" not in out.getvalue()
    out = io.StringIO()
    assert run([good], as_json=False, zero=missing, out=out) == 1
    assert out.getvalue() == f"{missing}: cannot read image: no such file\n"


def test_tiny_image_is_refused_not_crashed(tmp_path: Path) -> None:
    tiny = _save(np.zeros((5, 5), np.uint8), tmp_path / "tiny.png")
    out = io.StringIO()
    assert run([tiny], as_json=False, zero=None, out=out) == 1
    assert out.getvalue().startswith(f"{tiny}: cannot read image: image too small")


def test_overlay_shows_circles_surfaces_and_labels(tmp_path: Path) -> None:
    """Each image gets DIR/<name>.overlay.png: quality-coloured circles, red surfaces."""
    img = grid_frame(thetas=[-20.0 + 4.0 * k for k in range(12)], seed=3).image
    path = _save(img, tmp_path / "grid.png")
    out = io.StringIO()
    assert run([path], True, None, out, overlay_dir=str(tmp_path / "ov")) == 0
    drums = json.loads(out.getvalue())[0]["drums"]
    with Image.open(tmp_path / "ov" / "grid.png.overlay.png") as im:
        assert im.format == "PNG" and im.size == (img.shape[1], img.shape[0])
        rgb = np.asarray(im.convert("RGB")).astype(int)
    red = (rgb[..., 0] > 200) & (rgb[..., 1] < 80) & (rgb[..., 2] < 80)
    assert {d["quality"] for d in drums} <= {"ok", "poor_fit"}
    for d in drums:
        # The circle in its quality's colour: green pixels for ok, orange for poor_fit.
        if d["quality"] == "ok":
            green = (rgb[..., 1] > 150) & (rgb[..., 0] < 100) & (rgb[..., 2] < 120)
        else:
            green = (rgb[..., 0] > 200) & (abs(rgb[..., 1] - 150) < 30) & (rgb[..., 2] < 60)
        x, y, r = d["center_px"][0], d["center_px"][1], d["radius_px"]
        ang = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
        rows = [round(y + r * np.sin(a)) for a in ang]
        cols = [round(x + r * np.cos(a)) for a in ang]
        assert all(
            green[i - 1 : i + 2, j - 1 : j + 2].any() for i, j in zip(rows, cols, strict=True)
        )
        # Nothing of that colour at the centre: the circle is an outline.
        assert not green[round(y) - 2 : round(y) + 3, round(x) - 2 : round(x) + 3].any()
        # The surface: red pixels along the fitted chord (near the centre), at its angle.
        th = np.radians(d["theta_deg"])
        for u in (-0.4 * r, 0.0, 0.4 * r):
            px, py = round(x + u * np.cos(th)), round(y - u * np.sin(th))
            assert red[py - 6 : py + 7, px - 1 : px + 2].any()  # the chord is 0.1 r off


def test_drum_map_fixes_the_drums_and_their_numbers(tmp_path: Path) -> None:
    thetas = [-10.0 + 2.0 * k for k in range(12)]
    first = _save(grid_frame(thetas=thetas, seed=5).image, tmp_path / "a.png")
    later = _save(grid_frame(thetas=thetas, seed=6).image, tmp_path / "b.png")
    drum_map = tmp_path / "drums.json"
    out = io.StringIO()
    assert run([first], True, None, out, write_drums=str(drum_map)) == 0
    found = json.loads(out.getvalue())[0]["drums"]
    data = json.loads(drum_map.read_text())
    assert [d["index"] for d in data["drums"]] == list(range(12))
    # Renumber the drums in the map (as a user fixing a sample's numbering would): the
    # output follows the map, without any drum search.
    for d in data["drums"]:
        d["index"] = 11 - d["index"]
    drum_map.write_text(json.dumps(data))
    out = io.StringIO()
    assert run([later], True, None, out, drums_map=str(drum_map)) == 0
    mapped = json.loads(out.getvalue())[0]["drums"]
    by_index = {d["index"]: d for d in mapped}
    for k, d in enumerate(found):
        m = by_index[11 - k]
        assert np.allclose(m["center_px"], d["center_px"], atol=1e-9)
        assert abs(m["theta_deg"] - thetas[k]) < 0.35


def test_bad_drum_map_is_one_clear_line(tmp_path: Path) -> None:
    img = _save(grid_frame(seed=7).image, tmp_path / "g.png")
    bad = tmp_path / "bad.json"
    for text, says in (
        ("{", "not a drum map: JSON error at line 1"),
        ('{"version": 1}', "not a drum map: calibration lacks field 'drums'"),
        ('{"version": 1, "drums": []}', "the drum map holds no drums"),
        ("[1, 2]", "not a drum map: expected a JSON object"),
    ):
        bad.write_text(text)
        out = io.StringIO()
        assert run([img], False, None, out, drums_map=str(bad)) == 1
        assert out.getvalue() == f"{bad}: {says}\n"
    out = io.StringIO()
    assert run([img], False, None, out, drums_map=str(tmp_path / "none.json")) == 1
    assert out.getvalue() == f"{tmp_path / 'none.json'}: no such drum map\n"
