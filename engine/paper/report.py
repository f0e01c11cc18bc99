"""The reproduction report: ``report.html``, ``report.md`` and ``results.json``.

``report.html`` is self-contained: plotly.js is embedded from the installed plotly
package (no CDN; plotly is imported only when the page is written). Its figures: the data
stream by sensor group; RMSE per period for TD and TIDBD with the spread over trials (the
paper's RMSE and the normalised one); TIDBD's step-size distributions at four snapshots
with never-updated features apart; the stuck and broken distributions for the elbow GVFs
against the other 104; the sensitivity curves. ``report.md`` has the tables,
``results.json`` every number, and both have the findings table
(:mod:`engine.paper.findings`): each claim of the paper, our figure, and whether it holds here.

Examples
--------
>>> print(_table(["a", "b"], [[1, 2]]))
| a | b |
| --- | --- |
| 1 | 2 |
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from engine.mpl import MPL_SENSORS, SENSOR_GROUPS, SENSOR_NAMES
from engine.paper.findings import (final_step_sizes, findings, findings_markdown, findings_summary, format_value,
                                   statistic_text, variant_findings)
from engine.paper.streams import RELATIVE_STUCK_LEVEL, SNAPSHOT_LABELS

__all__ = ["write_report"]

STREAM_GROUPS = ("position", "velocity", "load", "temperature", "accelerometers", "pressure")


# --------------------------------------------------------------------------- markdown
def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _spread(values) -> str:
    values = np.asarray([v for v in values if v is not None], dtype=float)
    if values.size == 0:
        return "nan"
    return f"{format_value(float(np.nanmean(values)))} ± {format_value(float(np.nanstd(values)))}"


def _inside(mean: float, std: float, low: float, high: float) -> float:
    """The probability that N(mean, std) falls inside [low, high]."""
    cdf = lambda x: 0.5 * (1.0 + math.erf((x - mean) / (std * math.sqrt(2.0))))  # noqa: E731
    return cdf(high) - cdf(low)


def _normalisation_markdown(results: dict) -> str:
    """Which normalisation the faulty streams had, the paper's faults against each elbow sensor's range, and
    how many readings each clips."""
    summary = results["normalisation"]
    main, other, n = summary["name"], summary["comparison"], summary["n_steps"]
    specs = {spec.name: spec for spec in MPL_SENSORS}
    lines = [
        f"Faulty streams normalised **{main}**"
        + (" (fixed ranges: each sensor's minimum and maximum over the healthy session of the same seed; readings "
           "outside are clipped into [0, 1) and counted, as a deployed system normalises)" if main == "healthy-range"
           else " (each stream over its own minima and maxima, faulty values included)")
        + f"; the fault claims and fingerprints are also given under **{other}**. A healthy stream's ranges are its "
        "own, so experiments 1 and 4 are the same under both.",
        "Per stream, min-max normalisation removes a replacement's mean and scale: N(1, 0.5) and N(0, 10) of the "
        "same seed become the same coder input (to 1e-16; the same active features), and only the cumulants (raw "
        "readings) differ. With fixed ranges they do not: N(1, 0.5) lies mostly outside the healthy ranges of the "
        "elbow's velocity, load and temperature (clipped to a constant 0 or just below 1), and N(0, 10) spreads 4 to "
        "50 times wider than any elbow range, so it is clipped at both ends almost always (a near-binary input).",
        f"The stuck variant relative to the range reads the middle of each sensor's healthy range (level "
        f"{RELATIVE_STUCK_LEVEL:g}) with noise 0.5 % of it: nearly constant, inside the range, never clipped.",
        "",
        f"| elbow sensor | unit | healthy range (trial 0) | declared range | N(1, 0.5) inside the healthy range | "
        f"N(0, 10) inside | clipped of {n:,} readings (trial 0): stuck {main} / {other} | broken {main} / {other} | "
        f"stuck relative, {main} |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    clipped = summary["clipped"]
    for i, name in enumerate(summary["elbow_names"]):
        low, high = summary["healthy_low"][i], summary["healthy_high"][i]
        spec = specs.get(name)
        declared = f"[{spec.low:g}, {spec.high:g}]" if spec else "n/a"
        lines.append(f"| {name} | {spec.unit if spec else ''} | [{low:.3g}, {high:.3g}] | {declared} | "
                     f"{_inside(1.0, 0.5, low, high):.1%} | {_inside(0.0, 10.0, low, high):.1%} | "
                     f"{clipped['stuck'][main][i]:,} / {clipped['stuck'][other][i]:,} | "
                     f"{clipped['broken'][main][i]:,} / {clipped['broken'][other][i]:,} | "
                     f"{clipped['stuck-relative'][main][i]:,} |")
    lines.append("")
    lines.append("(Per stream, a sensor's own maximum maps to 1, which the coder's [0, 1) clips to the float below: "
                 "one clipped reading per sensor.)")
    return "\n".join(lines)


def _markdown(results: dict, rows: list[dict], variants: list[dict]) -> str:
    config = results["config"]
    smoke = config["name"] == "tiny"
    sweep = results["sweep"]
    e1, e3, e4 = results["experiment1"], results["experiment3"], results["experiment4"]
    parts = [
        "# hordewatch reproduce: TIDBD on the MPL session",
        *(["**SMOKE TEST (`--tiny`)**: a two-setting grid, 1-2 trials and a coarse stream, to exercise the code. "
           "Its verdicts are not counted and say nothing about the paper."] if smoke else []),
        f"Mode `--{config['name']}` on {config['data']}: {config['n_steps']} steps of {config['step_s']:g} s; grid "
        f"n in {list(config['prototypes'])}, eta in {list(config['etas'])}, {len(config['alpha_factors'])} TD step "
        f"sizes k/(n eta), k in {list(config['alpha_factors'])}; {config['n_trials']} trials (experiment 1), "
        f"{config['fault_trials']} (experiments 2, 3); sensitivity k in {list(config['sensitivity_factors'])}, "
        f"theta in {list(config['thetas'])}; {config['workers']} processes; {results['wall_seconds']:.0f} s "
        "(of this invocation: a resumed one reuses the finished runs in runs/).",
        "Where this is smaller than the paper's (Table 1: n in {10000..40000}, eta in {0.001..0.032}, 30 trials), "
        "the findings hold for this grid only.",
        f"Best settings and TD's per-GVF step sizes are chosen by the {results['sweep']['criterion']} RMSE"
        + (" (the paper used its own RMSE; on the simulated session that one makes TD pick the smallest step size, "
           "because a prediction near 0 scores a relative error near 1 everywhere, better than any learned "
           "prediction where |G_t| is small; `--select paper` ranks by it)." if results['sweep']['criterion'] != "paper" else "."),
        "## Findings", findings_summary(rows, smoke), findings_markdown(rows),
        "## The fault claims under the other normalisation, and with the stuck elbow relative to the range",
        findings_markdown(variants),
        *(["## Normalisation of the faulty streams", _normalisation_markdown(results)]
          if "normalisation" in results else []),
        "## Experiment 1: sweep (trial 0; mean over steps of the per-step RMSE)",
        _table(["n", "eta", "active", "TD best shared k", "TD paper RMSE (that k)", "TD normalised (that k)",
                "TIDBD paper RMSE", "TIDBD normalised"],
               [_sweep_row(sweep, s) for s in sweep["settings"]]),
        f"Best: TD n = {sweep['best_td']['n']}, eta = {sweep['best_td']['eta']}; TIDBD n = "
        f"{sweep['best_tidbd']['n']}, eta = {sweep['best_tidbd']['eta']}. Per-GVF TD step sizes k: "
        + ", ".join(f"{k:g}: {c}" for k, c in zip(*np.unique(sweep["td_alpha_factor_per_gvf"], return_counts=True)))
        + " (k: number of GVFs).",
        "## Experiment 1: RMSE per period (mean ± std over trials)",
        _table(["period", "TD paper", "TIDBD paper", "TD normalised", "TIDBD normalised"],
               [[name] + [_spread(e1[l]["all"][f"{k}_per_period"][name]) for k in ("paper", "normalised")
                          for l in ("td", "tidbd")] for name in e1["td"]["all"]["paper_per_period"]]),
    ]
    parts += _step_size_tables(results)
    if "working" in e3["td"]:
        parts += ["## Experiment 3: RMSE on the 104 working sensors, broken elbow (mean ± std over trials)",
                  _table(["learner", "paper RMSE", "normalised RMSE"],
                         [[l, _spread(e3[l]["working"]["paper_mean"]), _spread(e3[l]["working"]["normalised_mean"])]
                          for l in ("td", "tidbd")])]
    parts += ["## Experiment 4: accumulated error against the initial step size k/(n eta) (trial 0; paper RMSE / normalised)",
              _table(["learner"] + [f"k={k:g}" for k in e4["alpha_factors"]],
                     [[label] + [f"{format_value(p)} / {format_value(q)}" for p, q in zip(curve["paper"], curve["normalised"])]
                      for label, curve in e4["curves"].items()])]
    return "\n\n".join(parts) + "\n"


def _sweep_row(sweep: dict, setting: dict) -> list:
    best = int(np.nanargmin(setting[f"td_{sweep['criterion']}"]))
    return [setting["n"], setting["eta"], setting["n_active"], sweep["alpha_factors"][best],
            format_value(setting["td_paper"][best]), format_value(setting["td_normalised"][best]),
            format_value(setting["tidbd_paper"]), format_value(setting["tidbd_normalised"])]


def _step_size_tables(results: dict) -> list[str]:
    normal = results["experiment1"]["tidbd"]
    if not normal["snapshots"]:
        return []
    rows = []
    for label, experiment in (("normal", "experiment1"), ("stuck elbow", "experiment2"), ("broken elbow", "experiment3")):
        learner = results[experiment]["tidbd"]
        if learner["snapshots"]:
            for group in ("elbow", "other", "all"):
                stats = final_step_sizes(learner, group)
                rows.append([label, group, format_value(stats["min"]), format_value(stats["mean"]), format_value(stats["max"]),
                             format_value(stats["mean_updated"])])
    return ["## TIDBD step sizes at the end (mean over trials; faulty streams normalised "
            f"{results.get('normalisation', {}).get('name', 'per-stream')})",
            _table(["experiment", "GVFs", "min", "mean", "max", "mean over updated features"], rows)]


# --------------------------------------------------------------------------- figures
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


def _stream_figure(stream, go, make_subplots):
    groups = list(STREAM_GROUPS) if tuple(stream.sensor_names) == SENSOR_NAMES else []
    layout = [(g, SENSOR_GROUPS[g]) for g in groups] or [("sensors", tuple(range(stream.n_sensors)))]
    figure = make_subplots(rows=len(layout), cols=1, shared_xaxes=True, vertical_spacing=0.03,
                           subplot_titles=[f"{g} ({_group_unit(stream, i)})" for g, i in layout])
    stride = max(1, stream.n_steps // 1200)
    minutes = stream.times[::stride] / 60
    for row, (group, indices) in enumerate(layout, 1):
        for i in indices:
            figure.add_trace(go.Scatter(x=minutes, y=stream.values[::stride, i], name=stream.sensor_names[i],
                                        mode="lines", line={"width": 1}, showlegend=False), row=row, col=1)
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
    labels = [f"{label} (step {step})" for label, step in zip(SNAPSHOT_LABELS, normal["snapshot_steps"])]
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
    groups = (("elbow", f"elbow GVFs ({n_elbow})"), ("other", f"other GVFs ({len(results['sensor_names']) - n_elbow})"))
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
                         title="Experiments 2 and 3 (Figures 4 and 6): final step sizes of the updated features, "
                               "faulty (red) against the normal run (grey), trial 0, under both normalisations")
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


def _normalisation_html(results) -> str:
    summary = results.get("normalisation")
    if not summary:
        return ""
    return "<h2>Normalisation of the faulty streams</h2>" + _markdown_to_html(_normalisation_markdown(results))


def _markdown_to_html(text: str) -> str:
    """Enough markdown for the report's own paragraphs and tables."""
    out, table = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            if not set(line) <= set("|- "):
                table.append(line.strip("|").split(" | "))
            continue
        if table:
            head, *body = table
            out.append("<table><tr>" + "".join(f"<th>{c.strip()}</th>" for c in head) + "</tr>"
                       + "".join("<tr>" + "".join(f"<td>{c.strip()}</td>" for c in row) + "</tr>" for row in body)
                       + "</table>")
            table = []
        if line.strip():
            out.append(f"<p>{line}</p>")
    return "\n".join(out).replace("**", "")


def _findings_html(rows: list[dict]) -> str:
    cells = "".join(
        f"<tr><td>{r['claim']}</td><td>{r['paper']}</td><td>{r['ours']}</td><td>{statistic_text(r)}</td>"
        f"<td>{r['region']}</td><td>{r['basis']}</td><td class='{r['verdict'].replace(' ', '-')}'>{r['verdict']}</td></tr>"
        for r in rows)
    return ("<table><tr><th>claim of the paper</th><th>paper</th><th>ours</th><th>statistic [95 % interval]</th>"
            f"<th>holds if</th><th>basis</th><th>verdict</th></tr>{cells}</table>")


def _html(results: dict, stream, rows: list[dict], variants: list[dict]) -> str:
    import plotly.graph_objects as go
    from plotly.offline import get_plotlyjs
    from plotly.subplots import make_subplots

    builders = (_stream_figure(stream, go, make_subplots), _rmse_figure(results, go, make_subplots),
                _snapshot_figure(results, go, make_subplots), _fault_figure(results, go, make_subplots),
                _sensitivity_figure(results, go, make_subplots))
    figures = "\n".join(f.to_html(full_html=False, include_plotlyjs=False) for f in builders if f is not None)
    config = results["config"]
    smoke = config["name"] == "tiny"
    banner = ("<p class='smoke'>SMOKE TEST (--tiny): a two-setting grid, 1-2 trials, a coarse stream. The verdicts "
              "below exercise the code and are not counted.</p>" if smoke else "")
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>hordewatch reproduce ({config['name']})</title>
<script type="text/javascript">{get_plotlyjs()}</script>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px}} td.does-not-hold{{background:#fdd}} td.holds{{background:#dfd}}
td.inconclusive{{background:#ffd}} p.smoke{{background:#fe9;padding:8px;font-weight:bold}}</style>
</head><body>
<h1>TIDBD on the MPL session: the paper's four experiments (--{config['name']})</h1>
{banner}
<p>{config['data']}, {config['n_steps']} steps; grid n in {list(config['prototypes'])}, eta in
{list(config['etas'])}; {config['n_trials']} trials; faulty streams normalised
<b>{results.get('normalisation', {}).get('name', 'per-stream')}</b>; {results['wall_seconds']:.0f} s.
See report.md for every table.</p>
<h2>Findings</h2>
<p>{findings_summary(rows, smoke)}</p>
{_findings_html(rows)}
<h3>The fault claims under the other normalisation, and with the stuck elbow relative to the range</h3>
{_findings_html(variants)}
{_normalisation_html(results)}
{figures}
</body></html>
"""


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        return None if math.isnan(float(value)) else float(value)
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    return value


def write_report(results: dict, stream, out_dir: Path) -> list[dict]:
    """Write ``report.html``, ``report.md`` and ``results.json`` into ``out_dir``; return the findings."""
    out_dir = Path(out_dir)
    rows, variants = findings(results), variant_findings(results)
    smoke = results["config"]["name"] == "tiny"
    (out_dir / "results.json").write_text(json.dumps(_jsonable(dict(results, findings=rows, variant_findings=variants,
                                                                    smoke_test=smoke)), indent=1))
    (out_dir / "report.md").write_text(_markdown(results, rows, variants))
    (out_dir / "report.html").write_text(_html(results, stream, rows, variants))
    return rows
