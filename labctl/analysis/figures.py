"""PNG figures of an analysis (matplotlib, drawn off-screen with the Agg renderer).

The experiment's figures, from the run files alone (nothing of the protocol's ``[model]``):

* ``analysis-theta.png`` — θ vs log t of every drum, one panel per avalanche, with the
  two-law fit of the drum whose θ_c is the median; drums left out drawn dashed;
* ``analysis-regimes.png`` (Fig. 2b) — one drum per avalanche on a semilog axis with the two
  regimes of the onset fit, the creep-window line, θ_c marked, and the straight-line hinge
  break for comparison;
* ``analysis-theta-start.png`` (Fig. 2a) — a θ_start series of one batch: the mean curve of
  each avalanche (written when some batch has avalanches at several θ_start);
* ``analysis-batches.png`` (Fig. 3a) — the mean curve of every batch on one semilog axis;
* ``analysis-model.png`` (Fig. 4b) — the creep law from θ_c at the joint α against
  log(t/τ) for each batch's Pe, with the measured curves, time counted from each batch's
  onset and scaled by its fitted τ;
* ``analysis-slopes.png`` (Fig. 4c) — |creep slope| vs Pe, the slope's 95 % interval and the
  Pe range from the diameter's spread as error bars, the model at the joint α with the band
  of its 95 % interval; batches left out of α drawn hollow;
* ``analysis-salt.png`` — water against NaCl: the mean curves of the batches with salt and of
  the water batches of the same bead size (written when both are present);
* ``analysis-heatmap-BATCH.png`` — the displacement maps of one avalanche's drums with the
  free surface drawn, and the activity against depth below the surface.

matplotlib is imported only here, and only when a figure is drawn: :func:`matplotlib_missing`
tells the command line whether it can draw at all.
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from labctl import physics
from labctl.analysis.runs import Analysis, AvalancheResult, RunResult

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

DPI = 100
MEAN_THETA = "θ (deg), mean over the accepted drums"


def matplotlib_missing() -> bool:
    """True when matplotlib cannot be imported (the ``analysis`` extra is not installed)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return True
    return False


def _figure(width_in: float, height_in: float) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")


def _panels(n: int) -> tuple[int, int]:
    cols = min(n, 3)
    return math.ceil(n / cols), cols


def _entries(analysis: Analysis) -> list[tuple[RunResult, AvalancheResult]]:
    return [(r, av) for r in analysis.runs for av in r.avalanches]


def _label(run: RunResult, av: AvalancheResult) -> str:
    several = len(run.avalanches) > 1
    extra = f", avalanche {av.index}" if several else ""
    return f"{run.batch} (Pe {run.peclet:.3g}){extra}"


def _mean_curve(av: AvalancheResult) -> tuple[np.ndarray, np.ndarray]:
    """(t, mean θ over the accepted drums) at the frames where any is finite."""
    cols = [d.drum - 1 for d in av.accepted] or list(range(av.theta_deg.shape[1]))
    with np.errstate(all="ignore"):
        theta = np.nanmean(av.theta_deg[:, cols], axis=1) if av.theta_deg.size else av.time_s
    good = np.isfinite(theta) & (av.time_s > 0)
    return av.time_s[good], theta[good]


def theta_figure(analysis: Analysis) -> Figure:
    """θ vs log t per drum, one panel per avalanche, with one drum's two-law fit."""
    entries = _entries(analysis)
    rows, cols = _panels(len(entries))
    fig = _figure(4.0 * cols, 3.0 * rows)
    axes = fig.subplots(rows, cols, squeeze=False)
    for k, ax in enumerate(axes.flat):
        if k >= len(entries):
            ax.set_axis_off()
            continue
        run, av = entries[k]
        t = av.time_s
        good_t = t > 0
        for d in av.drums:
            style = "-" if d.accepted else "--"
            ax.plot(t[good_t], av.theta_deg[good_t, d.drum - 1], style, lw=0.7, alpha=0.6)
        rep = _representative(av)
        if rep is not None:
            onset = av.drums[rep].onset
            assert onset is not None
            tf = np.geomspace(max(float(t[good_t][0]), onset.fit_from_s), float(t[-1]), 300)
            ax.plot(tf, onset.curve_deg(tf), "k--", lw=1.3, label=f"fit, drum {rep + 1}")
            ax.legend(loc="lower left", fontsize=8)
        ax.set_xscale("log")
        ax.set_title(_label(run, av), fontsize=9)
        ax.set_xlabel("time since the tilt (s)")
        ax.set_ylabel("θ (deg)")
        ax.grid(True, which="major", alpha=0.3)
    fig.suptitle("Pile angle of every drum (dashed: left out)", fontsize=11)
    return fig


def _representative(av: AvalancheResult) -> int | None:
    """Index (0-based) of the drum whose θ_c is the median of the avalanche's."""
    fitted = [(d.onset.theta_c_deg, d.drum - 1) for d in av.accepted if d.onset is not None]
    if not fitted:
        return None
    fitted.sort()
    return fitted[len(fitted) // 2][1]


def regimes_figure(analysis: Analysis) -> Figure:
    """The two regimes of one drum per avalanche, θ_c marked, on a semilog axis."""
    entries = _entries(analysis)
    rows, cols = _panels(len(entries))
    fig = _figure(4.0 * cols, 3.1 * rows)
    axes = fig.subplots(rows, cols, squeeze=False)
    for k, ax in enumerate(axes.flat):
        if k >= len(entries):
            ax.set_axis_off()
            continue
        run, av = entries[k]
        _regimes_panel(ax, run, av)
    fig.suptitle("Fast avalanche and creep: θ_c where the laws meet", fontsize=11)
    return fig


def _regimes_panel(ax: Axes, run: RunResult, av: AvalancheResult) -> None:
    ax.set_title(_label(run, av), fontsize=9)
    ax.set_xscale("log")
    ax.set_xlabel("time since the tilt (s)")
    ax.set_ylabel("θ (deg)")
    ax.grid(True, which="major", alpha=0.3)
    d = _representative(av)
    if d is None:
        ax.text(0.5, 0.5, "no drum could be fitted", ha="center", transform=ax.transAxes)
        return
    drum = av.drums[d]
    onset = drum.onset
    assert onset is not None
    t, th = av.time_s, av.theta_deg[:, d]
    good = np.isfinite(th) & (t > 0)
    ax.plot(t[good], th[good], ".", ms=2.5, color="0.45", label=f"drum {drum.drum}")
    t_lo, t_hi = float(t[good][0]), float(t[good][-1])
    if onset.fast_regime_seen and onset.t_c_s > max(t_lo, onset.fit_from_s):
        tf = np.geomspace(max(t_lo, onset.fit_from_s), onset.t_c_s, 100)
        ax.plot(tf, onset.curve_deg(tf), "-", color="tab:red", lw=1.6, label="fast avalanche")
    tc = np.geomspace(max(onset.t_c_s, t_lo), t_hi, 300)
    ax.plot(tc, onset.curve_deg(tc), "-", color="tab:blue", lw=1.6, label="creep law")
    theta_c = onset.sign * onset.theta_c_deg
    mark = "θ_c" if onset.fast_regime_seen else "θ_c ≥"
    ax.axhline(theta_c, color="tab:blue", ls=":", lw=1.0)
    ax.plot(
        [max(onset.t_c_s, t_lo)],
        [theta_c],
        "o",
        color="tab:blue",
        ms=6,
        label=f"{mark} {onset.theta_c_deg:.2f}° (mean {av.theta_c.mean:.2f}°)",
    )
    if drum.slope is not None:
        s = drum.slope
        xs = np.array([s.t_from_s, s.t_to_s])
        sel = (t >= s.t_from_s) & (t <= s.t_to_s) & good
        x0 = float(np.mean(np.log10(t[sel])))
        y0 = float(np.mean(th[sel]))
        ax.plot(
            xs,
            y0 + s.slope_deg_per_decade * (np.log10(xs) - x0),
            "--",
            color="tab:green",
            lw=1.2,
            label=f"creep slope {s.slope_deg_per_decade:.3g}°/decade",
        )
    if drum.hinge is not None:
        h = drum.hinge
        ax.plot(
            [h.t_break_s],
            [h.theta_c_deg],
            "x",
            color="0.2",
            ms=7,
            label=f"straight-line break {abs(h.theta_c_deg):.2f}°",
        )
    ax.legend(loc="best", fontsize=7)


def slopes_figure(analysis: Analysis) -> Figure:
    """|Creep slope| vs Pe with Pe error bars and the model at the joint α (Fig. 4c)."""
    fig = _figure(6.4, 4.6)
    ax = fig.subplots()
    entries = [(r, av) for r, av in _entries(analysis) if av.slope.n]
    used = set(analysis.alpha.used) if analysis.alpha is not None else set()
    placed: list[float] = []
    for r, av in entries:
        label = r.batch if len(r.avalanches) == 1 else f"{r.batch} #{av.index}"
        inside = label in used
        lo, hi = av.slope.ci95
        y = abs(av.slope.mean)
        yerr = [[y - min(abs(lo), abs(hi))], [max(abs(lo), abs(hi)) - y]]
        if not all(math.isfinite(v[0]) for v in yerr):
            yerr = [[0.0], [0.0]]
        xerr = [[r.peclet - r.peclet_range[0]], [r.peclet_range[1] - r.peclet]]
        ax.errorbar(
            [r.peclet],
            [y],
            xerr=xerr,
            yerr=yerr,
            fmt="o",
            color="tab:blue" if inside else "tab:gray",
            mfc="tab:blue" if inside else "none",
            capsize=3,
        )
        stack = sum(1 for p in placed if abs(math.log(p / r.peclet)) < 0.05)
        placed.append(r.peclet)
        ax.annotate(
            label, (r.peclet, y), textcoords="offset points", xytext=(6, 4 - 10 * stack), fontsize=7
        )
    ax.errorbar([], [], fmt="o", color="tab:blue", label="measured (95 % intervals; Pe ∓ σ_d)")
    ax.errorbar([], [], fmt="o", color="tab:gray", mfc="none", label="left out of α")
    fit = analysis.alpha
    if fit is not None and entries:
        pe = np.array([r.peclet for r, _ in entries])
        theta_c = np.nanmean([av.theta_c.mean for _, av in entries])
        grid = np.geomspace(pe.min() / 1.6, pe.max() * 1.6, 100)
        cos2 = math.cos(math.radians(theta_c)) ** 2

        def asymptote(alpha: float) -> np.ndarray:
            return np.asarray(np.degrees(math.log(10.0) * cos2 / (alpha * grid)))

        ax.plot(
            grid,
            asymptote(fit.value),
            "k-",
            lw=1.0,
            label=f"ln 10 cos²θ_c/(αPe), α = {fit.value:.3g}",
        )
        lo, hi = fit.ci95
        ax.fill_between(
            grid,
            asymptote(hi),
            asymptote(lo),
            color="0.8",
            alpha=0.6,
            label=f"95 % interval of α: {lo:.3g} – {hi:.3g}",
        )
        same = [abs(av.model_slope_deg_per_decade or math.nan) for _, av in entries]
        ax.plot(pe, same, "s", mfc="none", color="k", ms=8, label="model over each window")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("Péclet number Pe")
    ax.set_ylabel("|creep slope| (deg per decade of time)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Creep slope against Pe", fontsize=11)
    return fig


def _finish(ax: Axes, xlabel: str, ylabel: str, title: str, size: float = 10) -> None:
    """Log time axis, labels, grid, legend (when anything is labelled) and title."""
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="major", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    ax.set_title(title, fontsize=size)


def _by_pe(analysis: Analysis) -> list[tuple[RunResult, AvalancheResult]]:
    """One avalanche per run (its first), sorted by Pe."""
    return sorted(
        ((r, r.avalanches[0]) for r in analysis.runs if r.avalanches), key=lambda e: e[0].peclet
    )


def _colour(k: int, n: int) -> tuple[float, float, float, float]:
    from matplotlib import colormaps

    return tuple(colormaps["viridis"](0.9 * k / max(n - 1, 1)))  # type: ignore[return-value]


def batches_figure(analysis: Analysis) -> Figure:
    """The mean curve of every batch on one semilog axis (Fig. 3a)."""
    fig = _figure(6.4, 4.4)
    ax = fig.subplots()
    entries = _by_pe(analysis)
    for k, (r, av) in enumerate(entries):
        t, th = _mean_curve(av)
        ax.plot(t, th, "-", lw=1.4, color=_colour(k, len(entries)), label=_label(r, av))
    title = "All batches: fast avalanche, then creep slower at larger Pe"
    _finish(ax, "time since the tilt (s)", MEAN_THETA, title)
    return fig


def model_figure(analysis: Analysis) -> Figure:
    """The creep law from θ_c at the joint α against log(t/τ) per batch (Fig. 4b).

    The measured curves are drawn where the batch's τ is measured (the creep fit's, else
    the one from the time to flat), time counted from the onset."""
    fig = _figure(6.4, 4.4)
    ax = fig.subplots()
    alpha = analysis.alpha_model
    entries = [(r, av) for r, av in _by_pe(analysis) if av.theta_c.n]
    x = np.geomspace(1e-3, 1e6, 300)
    for k, (r, av) in enumerate(entries):
        colour = _colour(k, len(entries))
        if alpha is not None:
            m = physics.PileModel(
                alpha=alpha, peclet=r.peclet, theta_c_rad=math.radians(av.theta_c.mean), tau_s=1.0
            )
            curve = np.degrees(m.creep_rad(x, m.theta_c_rad))
            ax.plot(x, curve, "-", color=colour, lw=1.3, label=f"model, Pe {r.peclet:.3g}")
        tau = av.tau.mean if math.isfinite(av.tau.mean) else av.tau_flat.mean
        if not math.isfinite(tau):
            continue
        t, th = _mean_curve(av)
        t_c = av.fast_phase_s.mean if math.isfinite(av.fast_phase_s.mean) else 0.0
        after = t > t_c
        label = f"{_label(r, av)}: τ = {tau:.3g} s"
        ax.plot((t[after] - t_c) / tau, th[after], ".", ms=2.5, color=colour, label=label)
    what = f"α = {alpha:.3g}" if alpha is not None else "no joint α"
    title = f"Creep law from θ_c ({what}, lines) and the measured creep (dots)"
    _finish(ax, "(t − t_c) / τ", "θ (deg)", title)
    ax.set_xlim(float(x[0]), float(x[-1]))
    return fig


def theta_start_figure(analysis: Analysis) -> Figure | None:
    """A θ_start series of one batch (Fig. 2a), or None when no batch has one."""
    series: dict[str, list[AvalancheResult]] = {}
    for r in analysis.runs:
        series.setdefault(r.batch, []).extend(r.avalanches)
    batch, avs = max(series.items(), key=lambda kv: len({a.theta_start_deg for a in kv[1]}))
    if len({a.theta_start_deg for a in avs}) < 2:
        return None
    fig = _figure(6.4, 4.4)
    ax = fig.subplots()
    avs = sorted(avs, key=lambda a: abs(a.theta_start_deg))
    for k, av in enumerate(avs):
        t, th = _mean_curve(av)
        label = (
            f"θ_start {av.theta_start_deg:g}°: slope {_fmt(av.slope.mean)}°/dec, "
            f"θ_c {_fmt(av.theta_c.mean)}°"
        )
        ax.plot(t, np.abs(th), "-", lw=1.3, color=_colour(k, len(avs)), label=label)
    title = f"{batch}: the creep does not depend on θ_start"
    _finish(ax, "time since the tilt (s)", "|θ| (deg), mean over the accepted drums", title)
    return fig


def _fmt(v: float) -> str:
    return f"{v:.3g}" if math.isfinite(v) else "-"


def salt_figure(analysis: Analysis) -> Figure | None:
    """Water against NaCl (None unless both are present)."""
    salty = [r for r in analysis.runs if r.protocol.batch.salt_mol_l > 0 and r.avalanches]
    water = [r for r in analysis.runs if r.protocol.batch.salt_mol_l == 0 and r.avalanches]
    if not salty or not water:
        return None
    sizes = {r.protocol.batch.diameter_um for r in salty}
    same = [r for r in water if r.protocol.batch.diameter_um in sizes] or water
    fig = _figure(6.4, 4.4)
    ax = fig.subplots()
    for r, colour in [(r, "tab:blue") for r in same] + [(r, "tab:red") for r in salty]:
        av = r.avalanches[0]
        t, th = _mean_curve(av)
        salt = r.protocol.batch.salt_mol_l
        what = f"{salt:g} mol/L NaCl" if salt else "water"
        ax.plot(
            t,
            th,
            "-",
            lw=1.4,
            color=colour,
            label=f"{r.batch} ({what}): θ_c {_fmt(av.theta_c.mean)}°",
        )
        if math.isfinite(av.theta_c.mean):
            ax.axhline(av.theta_c.mean, color=colour, ls=":", lw=0.9)
    _finish(
        ax, "time since the tilt (s)", MEAN_THETA, "Water against NaCl: salt raises θ_c (dotted)"
    )
    return fig


def heatmap_figure(run: RunResult, av: AvalancheResult) -> Figure:
    """The displacement maps of one avalanche's drums and activity against depth."""
    hm = av.heatmap
    if hm is None:
        raise ValueError(f"{run.path}: avalanche {av.index} has no heat map")
    n = len(hm.drums)
    cols = 4
    rows = math.ceil(n / cols)
    fig = _figure(10.0, 2.1 * rows + 0.6)
    grid = fig.add_gridspec(rows, cols + 2)
    # Show the activity above each drum's deep-pile level (the textured pile's own noise),
    # so that still grains are dark and moving ones bright.
    excess = [
        np.sqrt(np.clip(d.rms_dn**2 - d.deep_dn**2, 0.0, None))
        if math.isfinite(d.deep_dn)
        else d.rms_dn
        for d in hm.drums
    ]
    vmax = max(float(np.nanmedian([np.nanpercentile(e, 99.5) for e in excess])), 1.0)
    image = None
    for k, (dm, ex) in enumerate(zip(hm.drums, excess, strict=True)):
        ax = fig.add_subplot(grid[k // cols, k % cols])
        image = ax.imshow(ex, cmap="inferno", vmin=0.0, vmax=vmax, origin="upper")
        ax.contour(
            np.where(np.isfinite(dm.rms_dn), dm.depth_px, np.nan),
            levels=[-4.0],
            colors="cyan",
            linewidths=0.7,
            linestyles="dashed",
            alpha=0.8,
        )
        ax.set_title(f"drum {dm.drum + 1}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    if image is not None:
        fig.colorbar(
            image,
            ax=fig.axes,
            location="left",
            shrink=0.8,
            label="RMS frame difference above the deep pile (DN)",
        )
    ax = fig.add_subplot(grid[:, cols:])
    for dm in hm.drums:
        ax.plot(dm.profile_dn, dm.profile_depth_px / hm.bead_px, lw=0.6, alpha=0.5, color="0.4")
    depth_all = np.concatenate([dm.profile_depth_px for dm in hm.drums]) / hm.bead_px
    level_all = np.concatenate([dm.profile_dn for dm in hm.drums])
    bins = np.arange(math.floor(depth_all.min()), math.ceil(depth_all.max()) + 0.5, 0.5)
    which = np.digitize(depth_all, bins)
    centres = [0.5 * (bins[b - 1] + bins[b]) for b in range(1, bins.size) if np.any(which == b)]
    means = [
        float(np.mean(level_all[which == b])) for b in range(1, bins.size) if np.any(which == b)
    ]
    ax.plot(means, centres, "k-", lw=1.8, label="mean over drums")
    ax.axhspan(
        -1.5 / hm.bead_px,
        hm.top_band_px / hm.bead_px,
        color="tab:cyan",
        alpha=0.2,
        label="top band",
    )
    ax.axhline(0.0, color="tab:cyan", lw=0.8)
    ax.plot([], [], color="cyan", ls="--", lw=0.7, label="maps: 4 px above the surface")
    ax.invert_yaxis()
    ax.set_xlabel("RMS frame difference (DN)")
    ax.set_ylabel("depth below the free surface (bead diameters)")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(True, alpha=0.3)
    band = f"{hm.band_beads:.1f} beads" if math.isfinite(hm.band_beads) else "none"
    lo, hi = hm.band_beads_ci95
    if math.isfinite(lo) and math.isfinite(hi):
        band += f" (95 % interval of the mean {lo:.1f}–{hi:.1f})"
    lag = f"{hm.lag_min_s:.3g}"
    if hm.lag_max_s > 1.001 * hm.lag_min_s:
        lag += f"–{hm.lag_max_s:.3g}"
    fig.suptitle(
        f"{_label(run, av)}: differences of frames {lag} s apart, "
        f"{hm.t_from_s:.3g}–{hm.t_to_s:.3g} s after the tilt ({hm.n_pairs} pairs)\n"
        f"mean levels: top band {hm.top_dn:.2f} DN, deep pile {hm.deep_dn:.2f} DN, "
        f"fluid {hm.fluid_dn:.2f} DN; active band {band} wide",
        fontsize=9,
    )
    return fig


def save_png(fig: Figure, path: str | Path) -> None:
    """Write ``fig`` as a compact PNG: drawn by Agg, reduced to a 256-colour palette."""
    from PIL import Image

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    buffer.seek(0)
    with Image.open(buffer) as drawn:
        rgb = drawn.convert("RGB")
    rgb.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, "PNG", optimize=True)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-") or "run"


def write_figures(analysis: Analysis, directory: str | Path) -> list[Path]:
    """Write every figure as PNG into ``directory`` (created if needed); the paths written.

    The θ_start series and water-against-NaCl figures are written only when the runs hold
    them. Heat maps are written for the first avalanche of each run that has one, as
    ``analysis-heatmap-BATCH.png`` (``-N`` added when several runs share a batch name).
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig: Figure, name: str) -> None:
        path = out / name
        save_png(fig, path)
        written.append(path)

    save(theta_figure(analysis), "analysis-theta.png")
    save(regimes_figure(analysis), "analysis-regimes.png")
    series = theta_start_figure(analysis)
    if series is not None:
        save(series, "analysis-theta-start.png")
    save(batches_figure(analysis), "analysis-batches.png")
    save(model_figure(analysis), "analysis-model.png")
    save(slopes_figure(analysis), "analysis-slopes.png")
    salt = salt_figure(analysis)
    if salt is not None:
        save(salt, "analysis-salt.png")
    seen: dict[str, int] = {}
    for run in analysis.runs:
        av = next((a for a in run.avalanches if a.heatmap is not None), None)
        if av is None:
            continue
        name = _slug(run.batch)
        seen[name] = seen.get(name, 0) + 1
        suffix = f"-{seen[name]}" if seen[name] > 1 else ""
        save(heatmap_figure(run, av), f"analysis-heatmap-{name}{suffix}.png")
    return written
