"""The figures of ``report.html``, as the paper has them (plotly, imported by the caller).

1. the data stream by sensor group (the paper's Figure 2), each panel in its sensors' unit;
2. Table 2 / Figure 3: RMSE per period for TD and TIDBD (mean ± std over trials), and the
   distribution over the steps of each period of the per-step RMSE (box plots);
3. Figure 5: TIDBD's step-size histograms at four snapshots, never-updated features apart;
4. Figures 4 and 6 (stuck, broken): the final step sizes of the elbow GVFs and of the other
   104, faulty against normal, under both normalisations and with the stuck elbow relative to
   the range, as fractions on one shared scale;
5. the sensitivity figure: accumulated RMSE against the initial step size, with a zoom panel.

Histograms are bars spanning their bin edges exactly (``x`` = left edge, ``offset`` 0, ``width``
= the edge difference), so that they keep their width on a log axis;
``tests/test_report_browser.py`` checks in chromium that every panel draws visible marks.
"""

from __future__ import annotations

import numpy as np

from engine.mpl import SENSOR_GROUPS, SENSOR_NAMES
from engine.paper.streams import SNAPSHOT_LABELS

__all__ = ["build_figures"]

STREAM_GROUPS = ("position", "velocity", "load", "temperature", "accelerometers", "pressure")


def build_figures(results: dict, stream) -> list:
    """The report's figures, in order (those without data left out)."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    built = (_stream_figure(stream, go, make_subplots), _rmse_figure(results, go, make_subplots),
             _snapshot_figure(results, go, make_subplots), _fault_figure(results, go, make_subplots),
             _sensitivity_figure(results, go, make_subplots))
    return [figure for figure in built if figure is not None]


#: The unit of each sensor group of the data-stream figure (the MPL's; :data:`engine.mpl.MPL_SENSORS`).
_DIMENSIONLESS = "dimensionless"
_PAPER_RMSE = "paper's RMSE (dimensionless)"
_NORMALISED_RMSE = "normalised RMSE (dimensionless)"
#: One colour per learner setting of experiment 4, the same in every panel.
_CURVE_COLOURS = ("#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")
_TD, _TIDBD = "#1f77b4", "#ff7f0e"


def _group_unit(stream, indices) -> str:
    units = {stream.units[i] for i in indices} if stream.units else set()
    return units.pop() if len(units) == 1 else "raw units"


def _recording_groups(stream) -> list[tuple[str, tuple[int, ...]]]:
    """A recording's sensors by unit (a UR arm: currents, speeds, temperatures), or all in one panel."""
    if not stream.units:
        return [("sensors", tuple(range(stream.n_sensors)))]
    names = {"A": "currents", "rad/s": "speeds", "°C": "temperatures"}
    order = list(dict.fromkeys(stream.units))
    return [(names.get(unit, unit), tuple(i for i, u in enumerate(stream.units) if u == unit)) for unit in order]


def _stream_figure(stream, go, make_subplots):
    groups = list(STREAM_GROUPS) if tuple(stream.sensor_names) == SENSOR_NAMES else []
    layout = [(g, SENSOR_GROUPS[g]) for g in groups] or _recording_groups(stream)
    figure = make_subplots(rows=len(layout), cols=1, shared_xaxes=True, vertical_spacing=0.03,
                           subplot_titles=[f"{g} ({_group_unit(stream, i)})" for g, i in layout])
    stride = max(1, stream.n_steps // 1200)
    minutes = stream.times[::stride] / 60
    values = stream.values[::stride]
    if minutes.size > 2:  # a gap in the recording is drawn as a break in the lines, not joined across
        steps = np.diff(minutes)
        cuts = np.flatnonzero(steps > 10 * np.median(steps)) + 1
        minutes = np.insert(minutes, cuts, np.nan)
        values = np.insert(values, cuts, np.nan, axis=0)
    for row, (group, indices) in enumerate(layout, 1):
        for i in indices:
            figure.add_trace(go.Scatter(x=minutes, y=values[:, i], name=stream.sensor_names[i],
                                        mode="lines", line={"width": 1}, showlegend=False, connectgaps=False),
                             row=row, col=1)
        figure.update_yaxes(title_text=_group_unit(stream, indices), row=row, col=1)
    for period in stream.periods:
        if period.name.startswith("movement"):
            figure.add_vrect(x0=stream.times[period.start] / 60, x1=stream.times[period.stop - 1] / 60,
                             fillcolor="grey", opacity=0.12, line_width=0)
    figure.update_layout(height=200 * len(layout) + 100, title="The data stream by sensor group (movement shaded; "
                         "the paper's Figure 2)")
    figure.update_xaxes(title_text="time (minutes)", row=len(layout), col=1)
    return figure


def _rmse_figure(results, go, make_subplots):
    """Table 2 / Figure 3: RMSE per period (mean and std over trials), and the distribution over steps
    of the per-step RMSE (averaged over trials) per period, TIDBD and TD."""
    e1 = results["experiment1"]
    periods = results["periods"]
    n_trials = len(e1["td"]["all"]["paper_mean"])
    figure = make_subplots(rows=3, cols=2, vertical_spacing=0.08, subplot_titles=[
        f"paper's RMSE (errors / |G_t|) per period, mean ± std over {n_trials} trials",
        "normalised RMSE (errors / std of G) per period",
        "TIDBD: per-step paper's RMSE, distribution over steps", "TIDBD: per-step normalised RMSE",
        "TD: per-step paper's RMSE, distribution over steps", "TD: per-step normalised RMSE"])
    for col, kind in enumerate(("paper", "normalised"), 1):
        for learner, colour in (("td", _TD), ("tidbd", _TIDBD)):
            per_period = e1[learner]["all"][f"{kind}_per_period"]
            names = list(per_period)
            means = [float(np.nanmean(per_period[n])) for n in names]
            stds = [float(np.nanstd(per_period[n])) for n in names]
            figure.add_trace(go.Bar(x=names, y=means, error_y={"type": "data", "array": stds}, name=learner.upper(),
                                    marker_color=colour, showlegend=col == 1, legendgroup=learner), row=1, col=col)
            per_step = np.asarray(e1[learner].get("per_step_mean", {}).get(kind, []), dtype=float)
            if per_step.size:
                row = 2 if learner == "tidbd" else 3
                for period in periods:
                    values = per_step[period["start"]:period["stop"]]
                    values = values[np.isfinite(values) & (values > 0)]
                    figure.add_trace(go.Box(y=values, name=period["name"], marker_color=colour, boxpoints=False,
                                            showlegend=False, legendgroup=learner), row=row, col=col)
        for row in (1, 2, 3):
            figure.update_yaxes(type="log" if kind == "paper" else "linear",
                                title_text=_PAPER_RMSE if kind == "paper" else _NORMALISED_RMSE, row=row, col=col)
            figure.update_xaxes(title_text="period of the session", row=row, col=col)
    figure.update_layout(barmode="group", height=1100,
                         title="Experiment 1 (Table 2, Figure 3): RMSE per period; below, its distribution over the "
                               "steps of each period, averaged over trials (box: quartiles and median; whiskers: min to max)")
    return figure


def _histogram_bars(go, counts, bins, name, colour, total=None, opacity=0.6, showlegend=True):
    """One histogram as bars spanning its bin edges exactly (x = left edge, offset 0, width = edge difference),
    so that they keep their width on a log axis; ``total``: counts as fractions of it."""
    edges = np.asarray(bins, dtype=float)
    counts = np.asarray(counts, dtype=float)
    heights = counts / total if total else counts
    centres = np.sqrt(edges[:-1] * edges[1:])
    shown = heights > 0
    return go.Bar(x=edges[:-1][shown], y=heights[shown], width=np.diff(edges)[shown], offset=0, name=name,
                  marker={"color": colour, "line": {"width": 0}}, opacity=opacity, showlegend=showlegend,
                  customdata=centres[shown], hovertemplate="step size %{customdata:.3g}: %{y:.3g}<extra>" + name
                  + "</extra>")


def _snapshot_figure(results, go, make_subplots):
    normal = results["experiment1"]["tidbd"]
    if not normal["snapshots"]:
        return None
    names = (results.get("recording") or {}).get("snapshot_labels") or SNAPSHOT_LABELS
    labels = [f"{label} (step {step})" for label, step in zip(names, normal["snapshot_steps"])]
    figure = make_subplots(rows=1, cols=len(normal["snapshots"][0]), subplot_titles=labels, shared_yaxes=True)
    for col, snapshot in enumerate(normal["snapshots"][0], 1):
        figure.add_trace(_histogram_bars(go, snapshot["all"]["hist_updated"], normal["bins"], "updated features", _TD,
                                         showlegend=col == 1), row=1, col=col)
        figure.add_trace(_histogram_bars(go, snapshot["all"]["hist_never"], normal["bins"], "never-updated features",
                                         _TIDBD, showlegend=col == 1), row=1, col=col)
    figure.update_xaxes(type="log", title_text="step size α (per GVF and feature)", exponentformat="power")
    figure.update_yaxes(type="log", title_text="count of (GVF, feature) pairs")
    figure.update_layout(barmode="overlay", height=420, title="Experiment 1 (Figure 5): TIDBD step sizes at four "
                         "snapshots (trial 0); orange: features never active, so never updated")
    return figure


def _fault_sets(results) -> list[tuple[str, dict]]:
    """(label, TIDBD learner) of every fault set with snapshots: both normalisations, and the relative stuck."""
    main = results.get("normalisation", {}).get("name", "per-stream")
    sets = [(f"stuck N(1, 0.5), {main}", results["experiment2"]["tidbd"]),
            (f"broken N(0, 10), {main}", results["experiment3"]["tidbd"])]
    comparison = results.get("comparison")
    if comparison:
        other = comparison["normalisation"]
        sets += [(f"stuck N(1, 0.5), {other}", comparison["experiment2"]["tidbd"]),
                 (f"broken N(0, 10), {other}", comparison["experiment3"]["tidbd"])]
    if "experiment2_relative" in results:
        sets.append((f"stuck relative to the range, {main}", results["experiment2_relative"]["tidbd"]))
    return [(label, learner) for label, learner in sets if learner["snapshots"]]


def _fault_figure(results, go, make_subplots):
    """Figures 4 and 6 of the paper (stuck, broken): final step sizes of the updated features, faulty against
    normal, as fractions of the group's (GVF, feature) pairs so that every panel shares one y-scale."""
    normal = results["experiment1"]["tidbd"]
    faults = _fault_sets(results)
    if not normal["snapshots"] or not faults:
        return None
    n_elbow = len(results["elbow"])
    label = (results.get("recording") or {}).get("fault_group", {}).get("label", "elbow")
    groups = (("elbow", f"{label} GVFs ({n_elbow})"), ("other", f"other GVFs ({len(results['sensor_names']) - n_elbow})"))
    titles = [f"{label}: {title}" for label, _ in faults for _, title in groups]
    figure = make_subplots(rows=len(faults), cols=2, subplot_titles=titles, shared_xaxes="all", shared_yaxes="all",
                           vertical_spacing=0.3 / len(faults))
    for row, (label, learner) in enumerate(faults, 1):
        for col, (group, _) in enumerate(groups, 1):
            first = row == 1 and col == 1
            for name, run, colour in (("normal", normal, "#7f7f7f"), ("faulty", learner, "#d62728")):
                final = run["snapshots"][0][-1][group]
                total = sum(final["hist_updated"]) + sum(final["hist_never"])
                figure.add_trace(_histogram_bars(go, final["hist_updated"], run["bins"], name, colour, total=total,
                                                 showlegend=first), row=row, col=col)
    figure.update_xaxes(type="log", exponentformat="power")
    figure.update_xaxes(title_text="step size α (per GVF and feature)", row=len(faults))
    figure.update_yaxes(type="log", title_text="fraction of (GVF, feature) pairs", col=1)
    figure.update_yaxes(type="log")
    figure.update_layout(barmode="overlay", height=300 * len(faults) + 120,
                         title="Experiments 2 and 3 (Figures 4, 6): final step sizes of the updated features, faulty "
                               "(red) vs normal (grey), trial 0")
    return figure


def _sensitivity_figure(results, go, make_subplots):
    """Figure 6 of the paper (its sensitivity figure): accumulated RMSE against the initial step size, and a zoom
    panel on the larger step sizes where TD's bowl is."""
    e4 = results["experiment4"]
    factors = np.asarray(e4["alpha_factors"], dtype=float)
    n_steps = results["config"]["n_steps"]
    figure = make_subplots(rows=2, cols=2, vertical_spacing=0.14, subplot_titles=[
        "(a) paper's RMSE accumulated over the session", "(b) zoom: the larger initial step sizes",
        "(a) normalised RMSE accumulated over the session", "(b) zoom: the larger initial step sizes"])
    for row, kind in enumerate(("paper", "normalised"), 1):
        td = np.asarray(e4["curves"]["td"].get(f"{kind}_accumulated", e4["curves"]["td"][kind]), dtype=float)
        best = int(np.nanargmin(td)) if np.isfinite(td).any() else 0
        zoom = slice(max(0, min(best - 1, len(factors) - 3)), len(factors))
        for index, (label, curve) in enumerate(e4["curves"].items()):
            values = np.asarray(curve.get(f"{kind}_accumulated", curve[kind]), dtype=float)
            style = {"width": 3 if label == "td" else 1.5,
                     "color": "black" if label == "td" else _CURVE_COLOURS[index % len(_CURVE_COLOURS)]}
            for col, part in ((1, slice(None)), (2, zoom)):
                figure.add_trace(go.Scatter(x=factors[part], y=values[part], mode="lines+markers", name=label,
                                            line=style, legendgroup=label, showlegend=row == 1 and col == 1),
                                 row=row, col=col)
        unit = "paper's RMSE" if kind == "paper" else "normalised RMSE"
        figure.update_yaxes(type="log", title_text=f"accumulated {unit}", row=row, col=1)
        figure.update_yaxes(type="linear", title_text=f"accumulated {unit}", row=row, col=2)
    figure.update_xaxes(type="log", title_text="initial step size α₀ × n η (dimensionless)", exponentformat="power")
    figure.update_layout(height=900, title="Experiment 4 (the paper's sensitivity figure): accumulated RMSE (the per-step "
                         f"RMSE summed over {n_steps:,} steps, dimensionless) against the initial step size, TD and "
                         "TIDBD for each theta (trial 0)")
    return figure
