"""The reproduction report: ``report.html``, ``report.md``, ``results.json`` and the findings.

``report.html`` is self-contained: plotly.js is embedded from the installed plotly
package (no CDN). Its figures: the data stream by sensor group; RMSE per period for TD
and TIDBD with the spread over trials (the paper's RMSE and the normalised one); TIDBD's
step-size distributions at four snapshots with never-updated features apart; the stuck
and broken distributions for the elbow GVFs against the other 104; the sensitivity
curves. ``report.md`` has the tables, ``results.json`` every number, and both have the
findings table: each claim of the paper, our figure, and whether it holds here.

Examples
--------
>>> row = _finding("a claim", "paper says 1", "we see 2", False)
>>> findings_markdown([row]).splitlines()[2]
'| a claim | paper says 1 | we see 2 | **no** |'
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from engine.mpl import SENSOR_GROUPS, SENSOR_NAMES

__all__ = ["findings", "findings_markdown", "findings_summary", "write_report"]

STREAM_GROUPS = ("position", "velocity", "load", "temperature", "accelerometers", "pressure")


# --------------------------------------------------------------------------- numbers
def _mean(values) -> float:
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return float(np.mean(values)) if values else float("nan")


def _period_means(learner: dict, kind: str, subset: str = "all") -> dict[str, float]:
    return {name: _mean(values) for name, values in learner[subset][f"{kind}_per_period"].items()}


def _final(learner: dict, group: str) -> dict:
    """Step-size statistics at the end, averaged over trials."""
    finals = [snapshots[-1][group] for snapshots in learner["snapshots"]]
    return {key: _mean([f[key] for f in finals]) for key in ("min", "max", "mean", "mean_updated", "max_updated",
                                                              "min_updated")}


def _finding(claim: str, paper: str, ours: str, holds) -> dict:
    return {"claim": claim, "paper": paper, "ours": ours, "holds": holds}


def _fmt(value: float) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "nan"
    return f"{value:.3g}" if abs(value) < 1e4 else f"{value:,.0f}"


def _period_findings(results: dict) -> list[dict]:
    rows = []
    e1 = results["experiment1"]
    for kind in ("paper", "normalised"):
        td, tidbd = _period_means(e1["td"], kind), _period_means(e1["tidbd"], kind)
        label = "paper's RMSE" if kind == "paper" else "normalised RMSE"
        ratio = _mean(e1["tidbd"]["all"][f"{kind}_mean"]) / _mean(e1["td"]["all"][f"{kind}_mean"])
        rows.append(_finding(f"TIDBD performs comparably to hand-tuned TD ({label}; within 25 %)",
                             "Table 2: TIDBD slightly higher (mean 1,143 vs 1,122)",
                             f"TIDBD / TD = {ratio:.2f}", 0.8 <= ratio <= 1.25))
        if {"rest 1", "rest 2", "rest 3"} <= set(td):
            highest = [max(m, key=m.get) for m in (td, tidbd)]
            rows.append(_finding(f"The highest error is in rest 1, for both learners ({label})",
                                 "rest 1: TD 1,532, TIDBD 1,223", f"highest: TD {highest[0]}, TIDBD {highest[1]}",
                                 highest == ["rest 1", "rest 1"]))
            rows.append(_finding(f"The error rises again in rest 3 over rest 2 (the drifting load sensor) ({label})",
                                 "TD 984 -> 1,023; TIDBD 1,009 -> 1,047",
                                 f"TD {_fmt(td['rest 2'])} -> {_fmt(td['rest 3'])}; "
                                 f"TIDBD {_fmt(tidbd['rest 2'])} -> {_fmt(tidbd['rest 3'])}",
                                 td["rest 3"] > td["rest 2"] and tidbd["rest 3"] > tidbd["rest 2"]))
            moves = [[m[f"movement {k}"] for k in (1, 2, 3)] for m in (td, tidbd)]
            rows.append(_finding(f"The error falls steadily over movements 1, 2, 3 ({label})",
                                 "TD 1,105 > 1,086 > 1,003; TIDBD 1,324 > 1,184 > 1,072",
                                 "TD " + " > ".join(map(_fmt, moves[0])) + "; TIDBD " + " > ".join(map(_fmt, moves[1])),
                                 all(a > b > c for a, b, c in moves)))
    return rows


def _sweep_findings(results: dict) -> list[dict]:
    sweep = results["sweep"]
    best_td, best_tidbd = sweep["best_td"], sweep["best_tidbd"]
    sigma = sweep["sigma"]
    in_grid = any(s["n"] == 30000 and abs(s["eta"] - 0.032) < 1e-12 for s in sweep["settings"])
    same = (best_td["n"], best_td["eta"]) == (best_tidbd["n"], best_tidbd["eta"])
    rows = [
        _finding("The best Kanerva setting for TD is also the best for TIDBD", "both n = 30000, eta = 0.032",
                 f"TD n = {best_td['n']}, eta = {best_td['eta']}; TIDBD n = {best_tidbd['n']}, eta = {best_tidbd['eta']}",
                 same),
        _finding("The best setting is n = 30000, eta = 0.032 (960 active)", "n = 30000, eta = 0.032",
                 f"TD n = {best_td['n']}, eta = {best_td['eta']} ({best_td['n_active']} active)"
                 + ("" if in_grid else "; that setting is not in this grid"),
                 (best_td["n"] == 30000 and abs(best_td["eta"] - 0.032) < 1e-12) if in_grid else "not tested"),
    ]
    factors = np.asarray(sweep["td_alpha_factor_per_gvf"])
    grid = sweep["alpha_factors"]
    rows.append(_finding("The best TD step size per GVF ranges from 0.001/(n eta) to 0.256/(n eta)",
                         "0.001 to 0.256 (of 0.001 ... 1.024)",
                         f"{factors.min():g} to {factors.max():g}; {np.mean(factors == grid[0]):.0%} of GVFs at the "
                         f"grid's smallest, {np.mean(factors == grid[-1]):.0%} at its largest",
                         bool(np.isclose(factors.min(), 0.001) and np.isclose(factors.max(), 0.256))
                         if 0.001 in grid and 0.256 in grid else "not tested"))
    ratio = sigma["td_all"] / sigma["td_best_alpha"] if sigma["td_best_alpha"] else float("inf")
    rows.append(_finding("TD depends strongly on its step size: the RMSE's spread over all TD settings is far "
                         "(>= 10x) above its spread once the best step size is chosen",
                         "sigma 43,734 vs 313 (>100x)",
                         f"sigma {_fmt(sigma['td_all'])} vs {_fmt(sigma['td_best_alpha'])} ({ratio:.1f}x)", ratio >= 10))
    rows.append(_finding("TIDBD's RMSE spreads less over the Kanerva settings than TD's over all its settings",
                         "sigma 1,507 vs 43,734 (~30x smaller)",
                         f"sigma {_fmt(sigma['tidbd'])} vs {_fmt(sigma['td_all'])}", sigma["tidbd"] < sigma["td_all"]))
    return rows


def _step_size_findings(results: dict) -> list[dict]:
    normal = results["experiment1"]["tidbd"]
    if not normal["snapshots"]:
        return []
    rows = []
    init = normal["snapshots"][0][0]["all"]["max"]
    end = _final(normal, "all")
    rows.append(_finding("After the normal run the step sizes have spread both ways around their initial 1/(n eta)",
                         "8.0e-05 to 0.00255 from 0.00104 (x0.077 to x2.45)",
                         f"{_fmt(end['min'])} to {_fmt(end['max'])} from {_fmt(init)} "
                         f"(x{end['min'] / init:.3g} to x{end['max'] / init:.3g})",
                         end["min"] < init < end["max"]))
    spreads = [_mean([s[k]["all"]["log_std_updated"] for s in normal["snapshots"]]) for k in (1, 2, 3)]
    rows.append(_finding("The longer the run, the more the step sizes spread (snapshots B < C < D)",
                         "subplots B, C, D of Fig. 5 spread out", "std of log step size " +
                         " < ".join(_fmt(v) for v in spreads), spreads[0] < spreads[1] < spreads[2]))
    stuck, broken = results["experiment2"]["tidbd"], results["experiment3"]["tidbd"]
    if stuck["snapshots"]:
        s_all, s_elbow, s_other = (_final(stuck, g) for g in ("all", "elbow", "other"))
        n_elbow, n_other = _final(normal, "elbow"), _final(normal, "other")
        rows.append(_finding("Stuck elbow: the maximal step size is about twice the normal maximum (>= 1.5x)",
                             "0.005 vs 0.00255", f"{_fmt(s_all['max'])} vs {_fmt(end['max'])} "
                             f"({s_all['max'] / end['max']:.2f}x)", s_all["max"] >= 1.5 * end["max"]))
        rows.append(_finding("Stuck elbow: step sizes rise both for the stuck sensors' GVFs and for the other 104",
                             "both rise", f"mean elbow {_fmt(n_elbow['mean'])} -> {_fmt(s_elbow['mean'])}; "
                             f"other {_fmt(n_other['mean'])} -> {_fmt(s_other['mean'])}",
                             s_elbow["mean"] > n_elbow["mean"] and s_other["mean"] > n_other["mean"]))
    if broken["snapshots"]:
        b_elbow, b_other = _final(broken, "elbow"), _final(broken, "other")
        n_elbow, n_other = _final(normal, "elbow"), _final(normal, "other")
        rows += [
            _finding("Broken elbow: the broken sensors' mean step size falls", "0.00037 vs 0.00065 normally",
                     f"{_fmt(b_elbow['mean'])} vs {_fmt(n_elbow['mean'])}", b_elbow["mean"] < n_elbow["mean"]),
            _finding("Broken elbow: the broken sensors' maximal step size stays below the normal maximum",
                     "0.0017 vs 0.00255", f"{_fmt(b_elbow['max'])} vs {_fmt(end['max'])}", b_elbow["max"] < end["max"]),
            _finding("Broken elbow: the other 104 GVFs' mean step size falls", "0.0006 vs 0.00077",
                     f"{_fmt(b_other['mean'])} vs {_fmt(n_other['mean'])}", b_other["mean"] < n_other["mean"]),
            _finding("Broken elbow: the other 104 GVFs' maximum is almost unchanged (within 25 %)", "0.0028 vs 0.0025",
                     f"{_fmt(b_other['max'])} vs {_fmt(n_other['max'])}",
                     0.8 <= b_other["max"] / n_other["max"] <= 1.25),
        ]
    return rows


def _broken_rmse_findings(results: dict) -> list[dict]:
    e3 = results["experiment3"]
    if "working" not in e3["td"] or "working" not in e3["tidbd"]:
        return []
    rows = []
    for kind, paper in (("paper", "TD 1,315,850 vs TIDBD 509,221 (2.6x lower)"), ("normalised", "(not in the paper)")):
        td, tidbd = _mean(e3["td"]["working"][f"{kind}_mean"]), _mean(e3["tidbd"]["working"][f"{kind}_mean"])
        rows.append(_finding(f"Broken elbow: on the 104 working sensors TIDBD's error is lower than TD's "
                             f"({'paper' if kind == 'paper' else 'normalised'} RMSE)", paper,
                             f"TD {_fmt(td)} vs TIDBD {_fmt(tidbd)} ({td / tidbd:.2f}x)", tidbd < td))
    return rows


def _sensitivity_findings(results: dict) -> list[dict]:
    e4 = results["experiment4"]
    rows = []
    for kind in ("paper", "normalised"):
        label = "paper's RMSE" if kind == "paper" else "normalised RMSE"
        td = np.asarray(e4["curves"]["td"][kind], dtype=float)
        tidbd = {k: np.asarray(v[kind], dtype=float) for k, v in e4["curves"].items() if k != "td"}
        best = int(np.nanargmin(td))
        bowl = 0 < best < len(td) - 1 and td[0] > 1.5 * td[best] and td[-1] > 1.5 * td[best]
        rows.append(_finding(f"TD's accumulated error is bowl-shaped in the step size, poor at both ends ({label})",
                             "a bowl", f"TD ends {_fmt(td[0])}, {_fmt(td[-1])}; minimum {_fmt(td[best])} "
                             f"at k = {e4['alpha_factors'][best]}", bowl))
        td_range = np.nanmax(td) / np.nanmin(td)
        ranges = {k: float(np.nanmax(v) / np.nanmin(v)) for k, v in tidbd.items()}
        rows.append(_finding(f"TIDBD, with any theta, is more robust to the initial step size than TD ({label})",
                             "TIDBD's curves are much flatter", f"max/min over step sizes: TD {td_range:.3g}; TIDBD "
                             + ", ".join(f"{k.split('=')[1]}: {v:.3g}" for k, v in ranges.items()),
                             all(v < td_range for v in ranges.values())))
        wins = np.mean([np.mean(v < td) for v in tidbd.values()])
        rows.append(_finding(f"TIDBD (any theta) beats TD at the same initial step size for most step sizes ({label})",
                             "a big gap between TIDBD and TD", f"TIDBD lower in {wins:.0%} of (theta, step size) pairs",
                             wins > 0.5))
        best_tidbd = min(float(np.nanmin(v)) for v in tidbd.values())
        rows.append(_finding(f"Carefully tuned TD is slightly better than TIDBD's best ({label})",
                             "TD slightly smaller when tuned", f"TD {_fmt(float(np.nanmin(td)))} vs TIDBD {_fmt(best_tidbd)}",
                             float(np.nanmin(td)) < best_tidbd))
        if "tidbd theta=0.16" in ranges:
            flattest = min(ranges, key=ranges.get)
            rows.append(_finding(f"theta = 0.16 gives the steadiest curve ({label})", "theta = 0.16 steadiest",
                                 f"steadiest: {flattest}", flattest == "tidbd theta=0.16"))
    return rows


def _cost_findings(results: dict) -> list[dict]:
    e1 = results["experiment1"]
    td, tidbd = _mean(e1["td"]["seconds_per_step"]), _mean(e1["tidbd"]["seconds_per_step"])
    return [_finding("TIDBD costs more per step than TD (paper: about 11x in the authors' Python)",
                     "0.025 s vs 0.28 s per step for 108 GVFs",
                     f"{td * 1e3:.2f} ms vs {tidbd * 1e3:.2f} ms per step ({tidbd / td:.1f}x)", tidbd > td)]


def _magnitude_findings(results: dict) -> list[dict]:
    td = _mean(results["experiment1"]["td"]["all"]["paper_mean"])
    normalised = _mean(results["experiment1"]["td"]["all"]["normalised_mean"])
    return [_finding("The paper's RMSE (errors divided by |G_t|) reaches values of about 1,000: near-zero returns "
                     "dominate it (order of magnitude 100-15,000)", "Table 2: 984 to 1,532",
                     f"TD {_fmt(td)} (normalised RMSE {_fmt(normalised)})", 100 <= td <= 15000)]


def findings(results: dict) -> list[dict]:
    """Each claim of the paper, the paper's figure, ours, and whether it holds (True/False/"not tested")."""
    return (_sweep_findings(results) + _period_findings(results) + _step_size_findings(results)
            + _broken_rmse_findings(results) + _sensitivity_findings(results) + _cost_findings(results)
            + _magnitude_findings(results))


def _holds_text(holds) -> str:
    if holds is True or holds is np.True_:
        return "yes"
    if holds is False or holds is np.False_:
        return "**no**"
    return str(holds)


def findings_summary(rows: list[dict]) -> str:
    """One plain sentence: how many claims hold, and which do not.

    Examples
    --------
    >>> findings_summary([_finding("a", "", "", True), _finding("b", "", "", False)])
    '1 of 2 claims tested hold on this data; these do not: b.'
    """
    tested = [r for r in rows if r["holds"] in (True, False)]
    failed = [r["claim"] for r in tested if not r["holds"]]
    text = f"{len(tested) - len(failed)} of {len(tested)} claims tested hold on this data"
    return text + (f"; these do not: {'; '.join(failed)}." if failed else ".")


def findings_markdown(rows: list[dict]) -> str:
    """The findings as a markdown table."""
    lines = ["| claim of the paper | paper | ours | holds |", "| --- | --- | --- | --- |"]
    lines += [f"| {r['claim']} | {r['paper']} | {r['ours']} | {_holds_text(r['holds'])} |" for r in rows]
    return "\n".join(lines)


# --------------------------------------------------------------------------- markdown
def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _spread(values) -> str:
    values = np.asarray([v for v in values if v is not None], dtype=float)
    if values.size == 0:
        return "nan"
    return f"{_fmt(float(np.nanmean(values)))} ± {_fmt(float(np.nanstd(values)))}"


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
                     [[label] + [f"{_fmt(p)} / {_fmt(q)}" for p, q in zip(curve["paper"], curve["normalised"])]
                      for label, curve in e4["curves"].items()])]
    return "\n\n".join(parts) + "\n"


def _sweep_row(sweep: dict, setting: dict) -> list:
    best = int(np.nanargmin(setting[f"td_{sweep['criterion']}"]))
    return [setting["n"], setting["eta"], setting["n_active"], sweep["alpha_factors"][best],
            _fmt(setting["td_paper"][best]), _fmt(setting["td_normalised"][best]),
            _fmt(setting["tidbd_paper"]), _fmt(setting["tidbd_normalised"])]


def _step_size_tables(results: dict) -> list[str]:
    normal = results["experiment1"]["tidbd"]
    if not normal["snapshots"]:
        return []
    rows = []
    for label, experiment in (("normal", "experiment1"), ("stuck elbow", "experiment2"), ("broken elbow", "experiment3")):
        learner = results[experiment]["tidbd"]
        if learner["snapshots"]:
            for group in ("elbow", "other", "all"):
                stats = _final(learner, group)
                rows.append([label, group, _fmt(stats["min"]), _fmt(stats["mean"]), _fmt(stats["max"]),
                             _fmt(stats["mean_updated"])])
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
    labels = [f"{label} (step {step})" for label, step in zip(("initialisation", "after movement 1",
                                                               "after movement 2", "end"), normal["snapshot_steps"])]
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
                    f"<td class='{_holds_text(r['holds']).strip('*')}'>{_holds_text(r['holds']).strip('*')}</td></tr>"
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
