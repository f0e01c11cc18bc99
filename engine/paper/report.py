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

from engine.mpl import SENSOR_GROUPS, SENSOR_NAMES
from engine.paper.findings import final_step_sizes, format_value, holds_text, findings, findings_markdown, findings_summary
from engine.paper.streams import SNAPSHOT_LABELS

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


def _markdown(results: dict, rows: list[dict]) -> str:
    config = results["config"]
    sweep = results["sweep"]
    e1, e3, e4 = results["experiment1"], results["experiment3"], results["experiment4"]
    parts = [
        "# hordewatch reproduce: TIDBD on the MPL session",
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
        "## Findings", findings_summary(rows), findings_markdown(rows),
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
    return ["## TIDBD step sizes at the end (mean over trials)",
            _table(["experiment", "GVFs", "min", "mean", "max", "mean over updated features"], rows)]


# --------------------------------------------------------------------------- figures
def _stream_figure(stream, go, make_subplots):
    groups = list(STREAM_GROUPS) if tuple(stream.sensor_names) == SENSOR_NAMES else []
    figure = make_subplots(rows=len(groups) or 1, cols=1, shared_xaxes=True, subplot_titles=groups or ["sensors"],
                           vertical_spacing=0.03)
    stride = max(1, stream.n_steps // 1200)
    minutes = stream.times[::stride] / 60
    layout = [(g, SENSOR_GROUPS[g]) for g in groups] or [("sensors", tuple(range(stream.n_sensors)))]
    for row, (group, indices) in enumerate(layout, 1):
        for i in indices:
            figure.add_trace(go.Scattergl(x=minutes, y=stream.values[::stride, i], name=stream.sensor_names[i],
                                          mode="lines", line={"width": 1}, showlegend=False), row=row, col=1)
    for period in stream.periods:
        if period.name.startswith("movement"):
            figure.add_vrect(x0=stream.times[period.start] / 60, x1=stream.times[period.stop - 1] / 60,
                             fillcolor="grey", opacity=0.12, line_width=0)
    figure.update_layout(height=200 * len(layout) + 100, title="The data stream by sensor group (movement shaded)")
    figure.update_xaxes(title_text="minutes", row=len(layout), col=1)
    return figure


def _rmse_figure(results, go, make_subplots):
    e1 = results["experiment1"]
    figure = make_subplots(rows=1, cols=2, subplot_titles=["paper's RMSE (errors / |G|)", "normalised RMSE (errors / std G)"])
    for col, kind in enumerate(("paper", "normalised"), 1):
        for learner, colour in (("td", "#1f77b4"), ("tidbd", "#ff7f0e")):
            per_period = e1[learner]["all"][f"{kind}_per_period"]
            names = list(per_period)
            means = [float(np.nanmean(per_period[n])) for n in names]
            stds = [float(np.nanstd(per_period[n])) for n in names]
            figure.add_trace(go.Bar(x=names, y=means, error_y={"type": "data", "array": stds}, name=learner.upper(),
                                    marker_color=colour, showlegend=col == 1, offsetgroup=learner), row=1, col=col)
            for name in names:
                figure.add_trace(go.Box(x=[name] * len(per_period[name]), y=per_period[name], marker_color=colour,
                                        boxpoints="all", showlegend=False, offsetgroup=learner, opacity=0.5),
                                 row=1, col=col)
    figure.update_layout(barmode="group", boxmode="group", height=450,
                         title="Experiment 1: RMSE per period, mean and spread over trials")
    return figure


def _histogram_traces(go, summary, bins, label, colour, never_colour=None):
    centres = np.sqrt(np.asarray(bins[:-1]) * np.asarray(bins[1:]))
    traces = [go.Bar(x=centres, y=summary["hist_updated"], name=f"{label}: updated", marker_color=colour,
                     opacity=0.75)]
    if never_colour:
        traces.append(go.Bar(x=centres, y=summary["hist_never"], name=f"{label}: never updated",
                             marker_color=never_colour, opacity=0.75))
    return traces


def _snapshot_figure(results, go, make_subplots):
    normal = results["experiment1"]["tidbd"]
    if not normal["snapshots"]:
        return None
    labels = [f"{label} (step {step})" for label, step in zip(SNAPSHOT_LABELS, normal["snapshot_steps"])]
    figure = make_subplots(rows=1, cols=len(normal["snapshots"][0]), subplot_titles=labels, shared_yaxes=True)
    for col, snapshot in enumerate(normal["snapshots"][0], 1):
        for trace in _histogram_traces(go, snapshot["all"], normal["bins"], "all GVFs", "#1f77b4", "#ff7f0e"):
            trace.showlegend = col == 1
            figure.add_trace(trace, row=1, col=col)
    figure.update_xaxes(type="log", title_text="step size")
    figure.update_yaxes(type="log", title_text="count (GVF x feature)", col=1)
    figure.update_layout(barmode="overlay", height=420, title="TIDBD step sizes at four snapshots (trial 0); "
                         "orange: features never active, so never updated")
    return figure


def _fault_figure(results, go, make_subplots):
    normal = results["experiment1"]["tidbd"]
    faults = [(name, results[e]["tidbd"]) for name, e in (("stuck", "experiment2"), ("broken", "experiment3"))]
    faults = [(name, learner) for name, learner in faults if learner["snapshots"]]
    if not normal["snapshots"] or not faults:
        return None
    titles = [f"{name}: {group}" for name, _ in faults for group in ("elbow GVFs (4)", "other GVFs (104)")]
    figure = make_subplots(rows=len(faults), cols=2, subplot_titles=titles)
    for row, (name, learner) in enumerate(faults, 1):
        for col, group in enumerate(("elbow", "other"), 1):
            first = row == 1 and col == 1
            traces = _histogram_traces(go, normal["snapshots"][0][-1][group], normal["bins"], "normal", "#7f7f7f")
            traces += _histogram_traces(go, learner["snapshots"][0][-1][group], learner["bins"], "faulty", "#d62728")
            for trace in traces:
                trace.showlegend = first
                figure.add_trace(trace, row=row, col=col)
    figure.update_xaxes(type="log", title_text="step size")
    figure.update_yaxes(type="log")
    figure.update_layout(barmode="overlay", height=380 * len(faults),
                         title="Experiments 2 and 3: final step sizes (updated features), faulty vs normal run (trial 0)")
    return figure


def _sensitivity_figure(results, go, make_subplots):
    e4 = results["experiment4"]
    figure = make_subplots(rows=1, cols=2, subplot_titles=["paper's RMSE", "normalised RMSE"])
    for col, kind in enumerate(("paper", "normalised"), 1):
        for label, curve in e4["curves"].items():
            figure.add_trace(go.Scatter(x=e4["alpha_factors"], y=curve[kind], mode="lines+markers", name=label,
                                        line={"width": 3 if label == "td" else 1.5}, showlegend=col == 1),
                             row=1, col=col)
    figure.update_xaxes(type="log", title_text="initial step size x n eta")
    figure.update_yaxes(type="log", title_text="mean RMSE over the session")
    figure.update_layout(height=450, title="Experiment 4: sensitivity to the initial step size and theta")
    return figure


def _html(results: dict, stream, rows: list[dict]) -> str:
    import plotly.graph_objects as go
    from plotly.offline import get_plotlyjs
    from plotly.subplots import make_subplots

    builders = (_stream_figure(stream, go, make_subplots), _rmse_figure(results, go, make_subplots),
                _snapshot_figure(results, go, make_subplots), _fault_figure(results, go, make_subplots),
                _sensitivity_figure(results, go, make_subplots))
    figures = "\n".join(f.to_html(full_html=False, include_plotlyjs=False) for f in builders if f is not None)
    table = "".join(f"<tr><td>{r['claim']}</td><td>{r['paper']}</td><td>{r['ours']}</td>"
                    f"<td class='{holds_text(r['holds']).strip('*')}'>{holds_text(r['holds']).strip('*')}</td></tr>"
                    for r in rows)
    config = results["config"]
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>hordewatch reproduce ({config['name']})</title>
<script type="text/javascript">{get_plotlyjs()}</script>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px}} td.no{{background:#fdd}} td.yes{{background:#dfd}}</style>
</head><body>
<h1>TIDBD on the MPL session: the paper's four experiments (--{config['name']})</h1>
<p>{config['data']}, {config['n_steps']} steps; grid n in {list(config['prototypes'])}, eta in
{list(config['etas'])}; {config['n_trials']} trials; {results['wall_seconds']:.0f} s. See report.md for every table.</p>
<h2>Findings</h2>
<p>{findings_summary(rows)}</p>
<table><tr><th>claim of the paper</th><th>paper</th><th>ours</th><th>holds</th></tr>{table}</table>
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
    rows = findings(results)
    (out_dir / "results.json").write_text(json.dumps(_jsonable(dict(results, findings=rows)), indent=1))
    (out_dir / "report.md").write_text(_markdown(results, rows))
    (out_dir / "report.html").write_text(_html(results, stream, rows))
    return rows
