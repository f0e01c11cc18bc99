"""The reproduction report: ``report.html``, ``report.md`` and ``results.json``.

``report.html`` is self-contained: plotly.js is embedded from the installed plotly
package (no CDN; plotly is imported only when the page is written). Its figures are
:mod:`engine.paper.figures`'. ``report.md`` has the tables,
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

from engine.mpl import MPL_SENSORS
from engine.paper.figures import build_figures
from engine.paper.findings import (final_step_sizes, findings, findings_markdown, findings_summary, format_value,
                                   statistic_text, variant_findings)
from engine.paper.streams import RELATIVE_STUCK_LEVEL

__all__ = ["write_report"]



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
        "readings) differ. With fixed ranges they are different inputs: the table shows, per elbow sensor, how "
        "much of each replacement falls inside the healthy range; what falls outside is clipped to 0 or to just "
        "below 1, so a replacement far outside a range (on the simulated MPL, N(1, 0.5) for the elbow's load and "
        "temperature) becomes a constant input, and N(0, 10), several times wider than most elbow ranges, a nearly "
        "binary one.",
        f"The stuck variant relative to the range reads the middle of each sensor's healthy range (level "
        f"{RELATIVE_STUCK_LEVEL:g}) with noise 0.5 % of it: nearly constant, inside the range, never clipped.",
        "",
        f"| {_group_label(results)} sensor | unit | healthy range (trial 0) | declared range | N(1, 0.5) inside the healthy range | "
        f"N(0, 10) inside | clipped of {n:,} readings (trial 0): stuck {main} / {other} | broken {main} / {other} | "
        f"stuck relative, {main} |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    clipped = summary["clipped"]
    for i, name in enumerate(summary["elbow_names"]):
        low, high = summary["healthy_low"][i], summary["healthy_high"][i]
        spec = specs.get(name) if results.get("recording", {}).get("kind", "mpl") == "mpl" else None
        declared = f"[{spec.low:g}, {spec.high:g}]" if spec else "none (a recording)"
        unit = spec.unit if spec else (summary.get("units") or [""] * len(summary["elbow_names"]))[i]
        lines.append(f"| {name} | {unit} | [{low:.3g}, {high:.3g}] | {declared} | "
                     f"{_inside(1.0, 0.5, low, high):.1%} | {_inside(0.0, 10.0, low, high):.1%} | "
                     f"{clipped['stuck'][main][i]:,} / {clipped['stuck'][other][i]:,} | "
                     f"{clipped['broken'][main][i]:,} / {clipped['broken'][other][i]:,} | "
                     f"{clipped['stuck-relative'][main][i]:,} |")
    lines.append("")
    lines.append("(Per stream, a sensor's own maximum maps to 1, which the coder's [0, 1) clips to the float below: "
                 "one clipped reading per sensor.)")
    return "\n".join(lines)


def _group_label(results: dict) -> str:
    return (results.get("recording") or {}).get("fault_group", {}).get("label", "elbow")


def _data_title(results: dict) -> str:
    recording = results.get("recording") or {}
    return "the MPL session" if recording.get("kind", "mpl") == "mpl" else f"a recording ({Path(results['config']['data']).name})"


def _hours(seconds: float) -> str:
    minutes = int(round(seconds / 60.0))
    return f"{minutes // 60} h {minutes % 60:02d} min"


def _recording_markdown(results: dict) -> str:
    """What the recording is in device time, where the faults went, how its gaps and missing values were handled."""
    r = results["recording"]
    group = r["fault_group"]
    n_other = r["n_sensors"] - len(group["names"])
    lines = [
        f"{r['n_steps']:,} readings of {r['n_sensors']} sensors learned"
        + (f" (of {r['raw_readings']:,} in the file: {r['readings_with_none']} with no sensor reported are skipped"
           + (f"; thinned to at least {r['min_step_s']:g} s apart, the --tiny step" if r.get("min_step_s") else "")
           + ")" if "raw_readings" in r else "")
        + f", sample period {r['sample_period_s']:.4g} s (median step), {_hours(r['learned_seconds'])} of device time "
        f"learned over {_hours(r['device_seconds'])} from first to last reading.",
        f"**Faults injected into the {group['label']}**: {', '.join(group['names'])} ({group['how']}). The paper's "
        f"stuck N(1, 0.5) and broken N(0, 10) replace these sensors' readings from the first reading on, in their "
        f"raw units, as the paper does into the MPL's elbow; the other {n_other} sensors stay healthy.",
        f"**Gaps**: {len(r['gaps'])} time step(s) over 10 sample periods ({r['gap_limit_s']:.3g} s): "
        + (", ".join(f"{g['seconds']:,.0f} s before reading {g['index']:,} (at {_hours(g['t_before'])})" for g in r["gaps"])
           if r["gaps"] else "none")
        + ". Every run starts a new episode at each (no transition or trace crosses it: the pipeline's `max_gap_s`, "
        "invariant 6 of engine.pipeline), the true returns are cut there (the last reading before a gap has return "
        "0, as the stream's last does), and nothing is filled in: the gap's hours are not learned as a robot holding "
        "still. Missing values are held at the sensor's last value within a stretch (engine.datasets.MissingValueHold)"
        + (f": {r['missing_values']:,} in the file, " + ", ".join(f"{k} {v}" for k, v in r["missing_by_sensor"].items())
           if r.get("missing_values") else "") + ".",
        f"**Time**: gamma = {r['gamma']:g} per reading (the paper's), so a GVF's horizon is "
        f"{r['horizon_readings']:.0f} readings = {r['horizon_seconds']:.3g} s of device time here (2.65 s on the "
        "MPL). The periods are the recording's stretches between gaps, not the MPL's 5-minute rest/movement "
        "schedule, so the paper's per-period claims are inconclusive here (not testable); the step-size snapshots "
        f"are at {', '.join(r['snapshot_labels'])}.",
        "**Trials** learn the same readings: trial k changes the coder's prototypes and the faults' noise (seed k), "
        "not the robot's session, so an interval over trials is over coders and fault draws only.",
    ]
    return "\n\n".join(lines)


def _markdown(results: dict, rows: list[dict], variants: list[dict]) -> str:
    config = results["config"]
    smoke = config["name"] == "tiny"
    sweep = results["sweep"]
    e1, e3, e4 = results["experiment1"], results["experiment3"], results["experiment4"]
    recorded = (results.get("recording") or {}).get("kind") == "csv"
    group = _group_label(results)
    n_other = len(results["sensor_names"]) - len(results["elbow"])
    parts = [
        f"# hordewatch reproduce: TIDBD on {_data_title(results)}",
        *(["**SMOKE TEST (`--tiny`)**: a two-setting grid, 1-2 trials and a coarse stream, to exercise the code. "
           "Its verdicts are not counted and say nothing about the paper."] if smoke else []),
        f"Mode `--{config['name']}` on {config['data']}: {config['n_steps']} steps of {config['step_s']:.4g} s; grid "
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
        *(["## The recording", _recording_markdown(results)] if recorded else []),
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
        parts += [f"## Experiment 3: RMSE on the {n_other} working sensors, broken {group} (mean ± std over trials)",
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
    group = _group_label(results)
    for label, experiment in (("normal", "experiment1"), (f"stuck {group}", "experiment2"), (f"broken {group}", "experiment3")):
        learner = results[experiment]["tidbd"]
        if learner["snapshots"]:
            for group in ("elbow", "other", "all"):
                stats = final_step_sizes(learner, group)
                rows.append([label, group, format_value(stats["min"]), format_value(stats["mean"]), format_value(stats["max"]),
                             format_value(stats["mean_updated"])])
    return ["## TIDBD step sizes at the end (mean over trials; faulty streams normalised "
            f"{results.get('normalisation', {}).get('name', 'per-stream')})",
            _table(["experiment", "GVFs", "min", "mean", "max", "mean over updated features"], rows)]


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
    from plotly.offline import get_plotlyjs

    figures = "\n".join(f.to_html(full_html=False, include_plotlyjs=False) for f in build_figures(results, stream))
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
<h1>TIDBD on {_data_title(results)}: the paper's four experiments (--{config['name']})</h1>
{banner}
{_markdown_to_html(_recording_markdown(results)) if (results.get("recording") or {}).get("kind") == "csv" else ""}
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
