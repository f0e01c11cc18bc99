"""The findings: each claim of the paper, the paper's figure, ours, and whether it holds here.

:func:`findings` reads the results of :func:`engine.paper.experiments.run_all` and gives one
row per claim (``claim``, ``paper``, ``ours``, ``holds``: True, False or ``"not tested"``
where this grid does not contain the paper's setting); :func:`findings_markdown` and
:func:`findings_summary` render them for :mod:`engine.paper.report`.

Examples
--------
>>> row = _finding("a claim", "paper says 1", "we see 2", False)
>>> findings_markdown([row]).splitlines()[2]
'| a claim | paper says 1 | we see 2 | **no** |'
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["findings", "findings_markdown", "findings_summary", "format_value", "holds_text", "final_step_sizes"]


# --------------------------------------------------------------------------- numbers
def _mean(values) -> float:
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return float(np.mean(values)) if values else float("nan")


def _period_means(learner: dict, kind: str, subset: str = "all") -> dict[str, float]:
    return {name: _mean(values) for name, values in learner[subset][f"{kind}_per_period"].items()}


def final_step_sizes(learner: dict, group: str) -> dict:
    """Step-size statistics at the end, averaged over trials."""
    finals = [snapshots[-1][group] for snapshots in learner["snapshots"]]
    return {key: _mean([f[key] for f in finals]) for key in ("min", "max", "mean", "mean_updated", "max_updated",
                                                              "min_updated")}


def _finding(claim: str, paper: str, ours: str, holds) -> dict:
    return {"claim": claim, "paper": paper, "ours": ours, "holds": holds}


def format_value(value: float) -> str:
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
                                 f"TD {format_value(td['rest 2'])} -> {format_value(td['rest 3'])}; "
                                 f"TIDBD {format_value(tidbd['rest 2'])} -> {format_value(tidbd['rest 3'])}",
                                 td["rest 3"] > td["rest 2"] and tidbd["rest 3"] > tidbd["rest 2"]))
            moves = [[m[f"movement {k}"] for k in (1, 2, 3)] for m in (td, tidbd)]
            rows.append(_finding(f"The error falls steadily over movements 1, 2, 3 ({label})",
                                 "TD 1,105 > 1,086 > 1,003; TIDBD 1,324 > 1,184 > 1,072",
                                 "TD " + " > ".join(map(format_value, moves[0])) + "; TIDBD " + " > ".join(map(format_value, moves[1])),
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
                         f"sigma {format_value(sigma['td_all'])} vs {format_value(sigma['td_best_alpha'])} ({ratio:.1f}x)", ratio >= 10))
    rows.append(_finding("TIDBD's RMSE spreads less over the Kanerva settings than TD's over all its settings",
                         "sigma 1,507 vs 43,734 (~30x smaller)",
                         f"sigma {format_value(sigma['tidbd'])} vs {format_value(sigma['td_all'])}", sigma["tidbd"] < sigma["td_all"]))
    return rows


def _step_size_findings(results: dict) -> list[dict]:
    normal = results["experiment1"]["tidbd"]
    if not normal["snapshots"]:
        return []
    rows = []
    init = normal["snapshots"][0][0]["all"]["max"]
    end = final_step_sizes(normal, "all")
    rows.append(_finding("After the normal run the step sizes have spread both ways around their initial 1/(n eta)",
                         "8.0e-05 to 0.00255 from 0.00104 (x0.077 to x2.45)",
                         f"{format_value(end['min'])} to {format_value(end['max'])} from {format_value(init)} "
                         f"(x{end['min'] / init:.3g} to x{end['max'] / init:.3g})",
                         end["min"] < init < end["max"]))
    spreads = [_mean([s[k]["all"]["log_std_updated"] for s in normal["snapshots"]]) for k in (1, 2, 3)]
    rows.append(_finding("The longer the run, the more the step sizes spread (snapshots B < C < D)",
                         "subplots B, C, D of Fig. 5 spread out", "std of log step size " +
                         " < ".join(format_value(v) for v in spreads), spreads[0] < spreads[1] < spreads[2]))
    stuck, broken = results["experiment2"]["tidbd"], results["experiment3"]["tidbd"]
    if stuck["snapshots"]:
        s_all, s_elbow, s_other = (final_step_sizes(stuck, g) for g in ("all", "elbow", "other"))
        n_elbow, n_other = final_step_sizes(normal, "elbow"), final_step_sizes(normal, "other")
        rows.append(_finding("Stuck elbow: the maximal step size is about twice the normal maximum (>= 1.5x)",
                             "0.005 vs 0.00255", f"{format_value(s_all['max'])} vs {format_value(end['max'])} "
                             f"({s_all['max'] / end['max']:.2f}x)", s_all["max"] >= 1.5 * end["max"]))
        rows.append(_finding("Stuck elbow: step sizes rise both for the stuck sensors' GVFs and for the other 104",
                             "both rise", f"mean elbow {format_value(n_elbow['mean'])} -> {format_value(s_elbow['mean'])}; "
                             f"other {format_value(n_other['mean'])} -> {format_value(s_other['mean'])}",
                             s_elbow["mean"] > n_elbow["mean"] and s_other["mean"] > n_other["mean"]))
    if broken["snapshots"]:
        b_elbow, b_other = final_step_sizes(broken, "elbow"), final_step_sizes(broken, "other")
        n_elbow, n_other = final_step_sizes(normal, "elbow"), final_step_sizes(normal, "other")
        rows += [
            _finding("Broken elbow: the broken sensors' mean step size falls", "0.00037 vs 0.00065 normally",
                     f"{format_value(b_elbow['mean'])} vs {format_value(n_elbow['mean'])}", b_elbow["mean"] < n_elbow["mean"]),
            _finding("Broken elbow: the broken sensors' maximal step size stays below the normal maximum",
                     "0.0017 vs 0.00255", f"{format_value(b_elbow['max'])} vs {format_value(end['max'])}", b_elbow["max"] < end["max"]),
            _finding("Broken elbow: the other 104 GVFs' mean step size falls", "0.0006 vs 0.00077",
                     f"{format_value(b_other['mean'])} vs {format_value(n_other['mean'])}", b_other["mean"] < n_other["mean"]),
            _finding("Broken elbow: the other 104 GVFs' maximum is almost unchanged (within 25 %)", "0.0028 vs 0.0025",
                     f"{format_value(b_other['max'])} vs {format_value(n_other['max'])}",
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
                             f"TD {format_value(td)} vs TIDBD {format_value(tidbd)} ({td / tidbd:.2f}x)", tidbd < td))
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
                             "a bowl", f"TD ends {format_value(td[0])}, {format_value(td[-1])}; minimum {format_value(td[best])} "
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
                             "TD slightly smaller when tuned", f"TD {format_value(float(np.nanmin(td)))} vs TIDBD {format_value(best_tidbd)}",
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
                     f"TD {format_value(td)} (normalised RMSE {format_value(normalised)})", 100 <= td <= 15000)]


def findings(results: dict) -> list[dict]:
    """Each claim of the paper, the paper's figure, ours, and whether it holds (True/False/"not tested")."""
    return (_sweep_findings(results) + _period_findings(results) + _step_size_findings(results)
            + _broken_rmse_findings(results) + _sensitivity_findings(results) + _cost_findings(results)
            + _magnitude_findings(results))


def holds_text(holds) -> str:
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
    lines += [f"| {r['claim']} | {r['paper']} | {r['ours']} | {holds_text(r['holds'])} |" for r in rows]
    return "\n".join(lines)
