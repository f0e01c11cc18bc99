"""The findings: each claim of the paper, the paper's figure, ours with its interval, and a verdict.

:func:`findings` reads the results of :func:`engine.paper.experiments.run_all` and gives one
row per claim of the paper, under the run's normalisation of the faulty streams;
:func:`variant_findings` the fault claims again under the other normalisation and with the
stuck elbow relative to the range. A row is ``claim``, ``paper``, ``ours`` (our estimate),
``statistic`` (what the verdict is decided on), ``estimate``, ``interval`` (its 95 %
bootstrap interval, :mod:`engine.paper.verdicts`), ``region`` (where the statistic must lie
for the claim to hold: the tolerance), ``basis`` (the units resampled: trials, or the time
blocks of the one run the protocol has) and ``verdict``: ``holds`` (the whole interval in the
region), ``does not hold`` (none of it), ``inconclusive``, or ``not tested`` (the grid lacks
the paper's setting).

Tolerances: an ordering ("rises", "falls", "is lower") must be material, a ratio beyond
``1 +/- TOLERANCE`` (2 %); "comparable" and "almost unchanged" are ratios within
[0.8, 1.25]; the paper's own factors (2x, >100x) are relaxed to 1.5x and 10x. A claim about
a discrete outcome (which setting is best) is decided on the fraction of resamples in which
it is true: holds at >= 95 %, does not hold at <= 5 %.

(One file over 400 lines: every claim of the paper in one place, to be read top to bottom
beside the paper.)

Examples
--------
>>> row = _finding("a claim", "paper says 1", "we see 2", "x", 2.0, (1.5, 2.5), "x <= 1", "3 trials", "does not hold")
>>> findings_markdown([row]).splitlines()[2]
'| a claim | paper says 1 | we see 2 | x = 2 [1.5, 2.5] | x <= 1 | 3 trials | **does not hold** |'
"""

from __future__ import annotations

import math

import numpy as np

from engine.paper.verdicts import LEVEL, N_BLOCKS, bootstrap, resample_indices, verdict

__all__ = ["findings", "variant_findings", "findings_markdown", "findings_summary", "format_value", "final_step_sizes",
           "statistic_text", "verdict_text", "TOLERANCE"]

#: Relative margin an ordering claim must clear ("a > b" holds where a / b >= 1 + TOLERANCE).
TOLERANCE = 0.02
_UP, _DOWN = 1.0 + TOLERANCE, 1.0 - TOLERANCE
_BLOCKS = f"{N_BLOCKS} time blocks of trial 0"


# --------------------------------------------------------------------------- numbers
def _mean(values) -> float:
    values = np.asarray([np.nan if v is None else v for v in values], dtype=np.float64)
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else float("nan")


def final_step_sizes(learner: dict, group: str) -> dict:
    """Step-size statistics at the end, averaged over trials."""
    finals = [snapshots[-1][group] for snapshots in learner["snapshots"]]
    return {key: _mean([f[key] for f in finals]) for key in ("min", "max", "mean", "mean_updated", "max_updated",
                                                              "min_updated")}


def _final(learner: dict, group: str, key: str) -> np.ndarray:
    """One value per trial: ``key`` of ``group`` in the last snapshot."""
    return np.array([snapshots[-1][group][key] for snapshots in learner["snapshots"]], dtype=np.float64)


def format_value(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "nan"
    if abs(value) >= 1e9:  # e.g. the paper's RMSE where returns are nearly 0 (a real arm at rest): 4.86e+29
        return f"{value:.3g}"
    return f"{value:.3g}" if abs(value) < 1e4 else f"{value:,.0f}"


def _interval_text(interval) -> str:
    return f"[{format_value(interval[0])}, {format_value(interval[1])}]"


def _finding(claim, paper, ours, statistic, estimate, interval, region, basis, outcome) -> dict:
    return {"claim": claim, "paper": paper, "ours": ours, "statistic": statistic,
            "estimate": None if estimate is None else float(estimate),
            "interval": None if interval is None else [float(interval[0]), float(interval[1])],
            "region": region, "basis": basis, "verdict": outcome}


def _region_text(lower=-math.inf, upper=math.inf) -> str:
    if math.isinf(upper):
        strict = lower != round(lower, 6)  # a bound nudged up by 1e-9: a strict inequality
        return f"> {round(lower, 6):g}" if strict else f">= {lower:g}"
    if math.isinf(lower):
        return f"<= {upper:g}"
    return f"in [{lower:g}, {upper:g}]"


def _paired(*arrays) -> list[np.ndarray]:
    """Per-trial arrays cut to their common trials (trial k of each shares the session seed k)."""
    n = min(len(a) for a in arrays)
    return [np.asarray(a, dtype=np.float64)[:n] for a in arrays]


#: Appended to a trial basis on a recording: its trials share the readings (see :func:`_trial_claim`).
_ONE_RECORDING = " of one recording (coder and fault seeds vary, the readings do not)"
#: Set by :func:`findings` for the claims it builds: whether the data is a recording.
_CONTEXT = {"recording": False}


def _trial_claim(claim, paper, ours, statistic_name, samples, statistic, lower=-math.inf, upper=math.inf) -> dict:
    """A claim decided on ``statistic(*samples)`` (per-trial arrays, resampled together).

    On a recording every trial learns the same readings (only the coder's prototypes and the
    faults' noise are seeded by the trial), so the interval is over coders and fault draws, not
    over sessions of the robot: the basis says so.
    """
    samples = _paired(*samples)
    estimate = statistic(*samples)
    n = len(samples[0])
    note = _ONE_RECORDING if _CONTEXT["recording"] else ""
    if n < 2:  # one trial has no interval over trials
        return _finding(claim, paper, ours, statistic_name, estimate, None, _region_text(lower, upper),
                        f"{n} trial{note}: no interval", "inconclusive")
    interval = bootstrap(samples, statistic)
    return _finding(claim, paper, ours, statistic_name, estimate, interval, _region_text(lower, upper),
                    f"{n} trials{note}", verdict(interval, lower, upper))


def _untestable(claim, paper, ours, why) -> dict:
    """A claim this data cannot test: inconclusive, and why (in its basis)."""
    return _finding(claim, paper, ours, "", None, None, "", f"not testable on this recording: {why}", "inconclusive")


def _fraction_claim(claim, paper, ours, statistic_name, blocks: np.ndarray, is_true) -> dict:
    """A discrete claim: the fraction of block resamples for which ``is_true(resampled blocks)``."""
    rows = resample_indices(blocks.shape[0])
    fraction = float(np.mean([bool(is_true(blocks[r])) for r in rows]))
    outcome = "holds" if fraction >= LEVEL else "does not hold" if fraction <= 1 - LEVEL else "inconclusive"
    return _finding(claim, paper, ours, statistic_name, float(bool(is_true(blocks))), (fraction, fraction),
                    f"true in >= {LEVEL:.0%} of resamples", _BLOCKS, outcome)


def _block_claim(claim, paper, ours, statistic_name, blocks: np.ndarray, statistic, lower=-math.inf,
                 upper=math.inf) -> dict:
    """A claim about a single run, its interval over the run's time blocks (rows of ``blocks``)."""
    estimate = statistic(blocks)
    interval = bootstrap([blocks], statistic)
    return _finding(claim, paper, ours, statistic_name, estimate, interval, _region_text(lower, upper), _BLOCKS,
                    verdict(interval, lower, upper))


def _nanmean0(blocks: np.ndarray) -> np.ndarray:
    """Column means of a block matrix, NaN blocks ignored."""
    with np.errstate(invalid="ignore"):
        return np.nanmean(np.where(np.isfinite(blocks), blocks, np.nan), axis=0)


# --------------------------------------------------------------------------- the sweep
def _sweep_findings(results: dict) -> list[dict]:
    sweep = results["sweep"]
    settings, criterion = sweep["settings"], sweep["criterion"]
    best_td, best_tidbd = sweep["best_td"], sweep["best_tidbd"]
    n_k = len(sweep["alpha_factors"])
    # Block matrix: columns [TD criterion (setting, k)..., TIDBD criterion (setting)..., TD paper (setting, k)..., TIDBD paper]
    td_crit = np.hstack([np.array(s[f"td_{criterion}_blocks"]).T for s in settings])
    tidbd_crit = np.array([s[f"tidbd_{criterion}_blocks"] for s in settings]).T
    td_paper = np.hstack([np.array(s["td_paper_blocks"]).T for s in settings])
    tidbd_paper = np.array([s["tidbd_paper_blocks"] for s in settings]).T
    n_s = len(settings)
    blocks = np.hstack([td_crit, tidbd_crit, td_paper, tidbd_paper])

    def split(b):
        means = _nanmean0(b)
        a, c = n_s * n_k, n_s * n_k + n_s
        return (means[:a].reshape(n_s, n_k), means[a:c], means[c : c + n_s * n_k].reshape(n_s, n_k), means[c + n_s * n_k :])

    def best_settings(b):
        td, tidbd, _, _ = split(b)
        return int(np.nanargmin(np.nanmin(td, axis=1))), int(np.nanargmin(tidbd))

    in_grid = [i for i, s in enumerate(settings) if s["n"] == 30000 and abs(s["eta"] - 0.032) < 1e-12]
    rows = [_fraction_claim("The best Kanerva setting for TD is also the best for TIDBD", "both n = 30000, eta = 0.032",
                            f"TD n = {best_td['n']}, eta = {best_td['eta']}; TIDBD n = {best_tidbd['n']}, "
                            f"eta = {best_tidbd['eta']}", "same best setting (1 = yes)", blocks,
                            lambda b: len(set(best_settings(b))) == 1)]
    claim = "The best setting is n = 30000, eta = 0.032 (960 active)"
    ours = f"TD n = {best_td['n']}, eta = {best_td['eta']} ({best_td['n_active']} active)"
    if in_grid:
        rows.append(_fraction_claim(claim, "n = 30000, eta = 0.032", ours, "TD's best is that setting (1 = yes)",
                                    blocks, lambda b: best_settings(b)[0] == in_grid[0]))
    else:
        rows.append(_finding(claim, "n = 30000, eta = 0.032", ours + "; that setting is not in this grid", "", None,
                             None, "", "", "not tested"))
    factors = np.asarray(sweep["td_alpha_factor_per_gvf"])
    grid = sweep["alpha_factors"]
    tested = 0.001 in grid and 0.256 in grid
    exact = bool(np.isclose(factors.min(), 0.001) and np.isclose(factors.max(), 0.256))
    rows.append(_finding("The best TD step size per GVF ranges from 0.001/(n eta) to 0.256/(n eta)",
                         "0.001 to 0.256 (of 0.001 ... 1.024)",
                         f"{factors.min():g} to {factors.max():g}; {np.mean(factors == grid[0]):.0%} of GVFs at the "
                         f"grid's smallest, {np.mean(factors == grid[-1]):.0%} at its largest",
                         "smallest and largest per-GVF k", None, None, "exactly 0.001 and 0.256",
                         "one sweep, no interval (per-GVF errors are not kept per time block)",
                         ("holds" if exact else "does not hold") if tested else "not tested"))

    def sigma_ratio(b):
        _, _, td, _ = split(b)
        best = np.nanmin(td, axis=1)
        return float(np.nanstd(td) / np.nanstd(best)) if np.nanstd(best) > 0 else float("inf")

    def tidbd_ratio(b):
        _, _, td, tidbd = split(b)
        return float(np.nanstd(td) / np.nanstd(tidbd)) if np.nanstd(tidbd) > 0 else float("inf")

    sigma = sweep["sigma"]
    rows.append(_block_claim("TD depends strongly on its step size: the RMSE's spread over all TD settings is far "
                             "(>= 10x) above its spread once the best step size is chosen", "sigma 43,734 vs 313 (>100x)",
                             f"sigma {format_value(sigma['td_all'])} vs {format_value(sigma['td_best_alpha'])}",
                             "sigma(all TD) / sigma(TD at best k)", blocks, sigma_ratio, lower=10.0))
    rows.append(_block_claim("TIDBD's RMSE spreads less over the Kanerva settings than TD's over all its settings",
                             "sigma 1,507 vs 43,734 (~30x smaller)",
                             f"sigma {format_value(sigma['tidbd'])} vs {format_value(sigma['td_all'])}",
                             "sigma(all TD) / sigma(TIDBD)", blocks, tidbd_ratio, lower=_UP))
    return rows


# --------------------------------------------------------------------------- experiment 1
def _period_findings(results: dict) -> list[dict]:
    rows = []
    e1 = results["experiment1"]
    for kind in ("paper", "normalised"):
        label = "paper's RMSE" if kind == "paper" else "normalised RMSE"
        td_mean, tidbd_mean = e1["td"]["all"][f"{kind}_mean"], e1["tidbd"]["all"][f"{kind}_mean"]
        rows.append(_trial_claim(f"TIDBD performs comparably to hand-tuned TD ({label}; within 25 %)",
                                 "Table 2: TIDBD slightly higher (mean 1,143 vs 1,122)",
                                 f"TIDBD {format_value(_mean(tidbd_mean))} vs TD {format_value(_mean(td_mean))}",
                                 "TIDBD / TD", [tidbd_mean, td_mean], lambda a, b: _mean(a) / _mean(b), 0.8, 1.25))
        td, tidbd = e1["td"]["all"][f"{kind}_per_period"], e1["tidbd"]["all"][f"{kind}_per_period"]
        if not {"rest 1", "rest 2", "rest 3", "movement 1", "movement 2", "movement 3"} <= set(td):
            why = ("it has no rest/movement schedule of the paper's (its periods: " + ", ".join(td) + "); the "
                   "paper's periods are 5-minute rests and the same movement pattern played three times")
            periods = "; ".join(f"{n}: TD {format_value(_mean(td[n]))}, TIDBD {format_value(_mean(tidbd[n]))}" for n in td)
            rows += [_untestable(f"The highest error is in rest 1, for both learners ({label})",
                                 "rest 1: TD 1,532, TIDBD 1,223", periods, why),
                     _untestable(f"The error rises again in rest 3 over rest 2 (the drifting load sensor) ({label})",
                                 "TD 984 -> 1,023; TIDBD 1,009 -> 1,047", "no rest 3, no drifting load sensor",
                                 why + "; the rise is the MPL session's drifting load sensor"),
                     _untestable(f"The error falls steadily over movements 1, 2, 3 ({label})",
                                 "TD 1,105 > 1,086 > 1,003; TIDBD 1,324 > 1,184 > 1,072", "no repeated movement",
                                 why)]
            continue
        names = list(td)
        both = [td[n] for n in names] + [tidbd[n] for n in names]
        k = len(names)

        def period_means(arrays):
            return ({n: _mean(a) for n, a in zip(names, arrays[:k])}, {n: _mean(a) for n, a in zip(names, arrays[k:])})

        def rest1_margin(*arrays):
            return min(m["rest 1"] / max(v for n, v in m.items() if n != "rest 1") for m in period_means(arrays))

        def rest3_rise(*arrays):
            return min(m["rest 3"] / m["rest 2"] for m in period_means(arrays))

        def movement_fall(*arrays):
            return min(min(m["movement 1"] / m["movement 2"], m["movement 2"] / m["movement 3"])
                       for m in period_means(arrays))

        td_m, tidbd_m = period_means(both)
        highest = [max(m, key=m.get) for m in (td_m, tidbd_m)]
        rows.append(_trial_claim(f"The highest error is in rest 1, for both learners ({label})",
                                 "rest 1: TD 1,532, TIDBD 1,223", f"highest: TD {highest[0]}, TIDBD {highest[1]}",
                                 "min over learners of rest 1 / the next highest period", both, rest1_margin, lower=_UP))
        rows.append(_trial_claim(f"The error rises again in rest 3 over rest 2 (the drifting load sensor) ({label})",
                                 "TD 984 -> 1,023; TIDBD 1,009 -> 1,047",
                                 f"TD {format_value(td_m['rest 2'])} -> {format_value(td_m['rest 3'])}; "
                                 f"TIDBD {format_value(tidbd_m['rest 2'])} -> {format_value(tidbd_m['rest 3'])}",
                                 "min over learners of rest 3 / rest 2", both, rest3_rise, lower=_UP))
        moves = [[m[f"movement {i}"] for i in (1, 2, 3)] for m in (td_m, tidbd_m)]
        rows.append(_trial_claim(f"The error falls steadily over movements 1, 2, 3 ({label})",
                                 "TD 1,105 > 1,086 > 1,003; TIDBD 1,324 > 1,184 > 1,072",
                                 "TD " + " > ".join(map(format_value, moves[0])) + "; TIDBD "
                                 + " > ".join(map(format_value, moves[1])),
                                 "min over learners of m1 / m2 and m2 / m3", both, movement_fall, lower=_UP))
    return rows


def _normal_step_size_findings(results: dict) -> list[dict]:
    normal = results["experiment1"]["tidbd"]
    if not normal["snapshots"]:
        return []
    init = np.array([s[0]["all"]["max"] for s in normal["snapshots"]])
    low, high = _final(normal, "all", "min"), _final(normal, "all", "max")
    end = final_step_sizes(normal, "all")
    rows = [_trial_claim("After the normal run the step sizes have spread both ways around their initial 1/(n eta)",
                         "8.0e-05 to 0.00255 from 0.00104 (x0.077 to x2.45)",
                         f"{format_value(end['min'])} to {format_value(end['max'])} from {format_value(_mean(init))}",
                         "min(initial / smallest, largest / initial)", [init, low, high],
                         lambda i, lo, hi: min(_mean(i) / _mean(lo), _mean(hi) / _mean(i)), lower=_UP)]
    spreads = [np.array([s[k]["all"]["log_std_updated"] for s in normal["snapshots"]]) for k in (1, 2, 3)]
    rows.append(_trial_claim("The longer the run, the more the step sizes spread (snapshots B < C < D)",
                             "subplots B, C, D of Fig. 5 spread out",
                             "std of log step size " + " < ".join(format_value(_mean(v)) for v in spreads),
                             "min(C / B, D / C) of the std of log step sizes", spreads,
                             lambda b, c, d: min(_mean(c) / _mean(b), _mean(d) / _mean(c)), lower=_UP))
    return rows


# --------------------------------------------------------------------------- experiments 2 and 3
def _fault_findings(normal: dict, stuck: dict | None, broken: dict | None, tag: str = "", n_other: int = 104,
                    group: str = "elbow") -> list[dict]:
    """The stuck and broken claims of one fault set against the normal run (``tag`` names the set;
    ``n_other``: the GVFs outside the fault group, 104 on the MPL; ``group``: the fault group's name)."""
    rows = []
    if not normal["snapshots"]:
        return rows
    suffix = f" [{tag}]" if tag else ""
    other = f"the other {n_other}"
    n_max = _final(normal, "all", "max")
    if stuck and stuck["snapshots"]:
        s_max = _final(stuck, "all", "max")
        rows.append(_trial_claim(f"Stuck {group}: the maximal step size is about twice the normal maximum (>= 1.5x){suffix}",
                                 "0.005 vs 0.00255", f"{format_value(_mean(s_max))} vs {format_value(_mean(n_max))}",
                                 "stuck max / normal max", [s_max, n_max], lambda a, b: _mean(a) / _mean(b), lower=1.5))
        samples = [_final(stuck, "elbow", "mean"), _final(normal, "elbow", "mean"), _final(stuck, "other", "mean"),
                   _final(normal, "other", "mean")]
        means = [_mean(v) for v in _paired(*samples)]
        rows.append(_trial_claim(f"Stuck {group}: step sizes rise both for the stuck sensors' GVFs and for {other}{suffix}",
                                 "both rise", f"mean elbow {format_value(means[1])} -> {format_value(means[0])}; "
                                 f"other {format_value(means[3])} -> {format_value(means[2])}",
                                 "min(elbow, other) of stuck mean / normal mean", samples,
                                 lambda se, ne, so, no: min(_mean(se) / _mean(ne), _mean(so) / _mean(no)), lower=_UP))
    if broken and broken["snapshots"]:
        ratio = lambda a, b: _mean(a) / _mean(b)  # noqa: E731
        broken_group = f"Broken {group}"
        for claim, paper, part, key, against, region in (
                (f"{broken_group}: the broken sensors' mean step size falls", "0.00037 vs 0.00065 normally",
                 "elbow", "mean", ("elbow", "mean"), {"upper": _DOWN}),
                (f"{broken_group}: the broken sensors' maximal step size stays below the normal maximum",
                 "0.0017 vs 0.00255", "elbow", "max", ("all", "max"), {"upper": _DOWN}),
                (f"{broken_group}: {other} GVFs' mean step size falls", "0.0006 vs 0.00077",
                 "other", "mean", ("other", "mean"), {"upper": _DOWN}),
                (f"{broken_group}: {other} GVFs' maximum is almost unchanged (within 25 %)", "0.0028 vs 0.0025",
                 "other", "max", ("other", "max"), {"lower": 0.8, "upper": 1.25})):
            a, b = _paired(_final(broken, part, key), _final(normal, *against))
            rows.append(_trial_claim(claim + suffix, paper, f"{format_value(_mean(a))} vs {format_value(_mean(b))}",
                                     f"broken {part} {key} / normal {against[0]} {key}", [a, b], ratio, **region))
        for kind, paper in (("paper", "TD 1,315,850 vs TIDBD 509,221 (2.6x lower)"), ("normalised", "(not in the paper)")):
            td_learner = broken.get("_td")
            if td_learner is None or "working" not in td_learner or "working" not in broken:
                continue
            td, tidbd = td_learner["working"][f"{kind}_mean"], broken["working"][f"{kind}_mean"]
            rows.append(_trial_claim(f"Broken {group}: on the {n_other} working sensors TIDBD's error is lower than TD's "
                                     f"({'paper' if kind == 'paper' else 'normalised'} RMSE){suffix}", paper,
                                     f"TD {format_value(_mean(td))} vs TIDBD {format_value(_mean(tidbd))}",
                                     "TD / TIDBD", [td, tidbd], lambda a, b: _mean(a) / _mean(b), lower=_UP))
    return rows


def _with_td(experiment: dict) -> dict:
    """The TIDBD learner of a fault experiment, with its TD beside it (for the RMSE claims)."""
    return dict(experiment["tidbd"], _td=experiment["td"])


# --------------------------------------------------------------------------- experiment 4
def _sensitivity_findings(results: dict) -> list[dict]:
    e4 = results["experiment4"]
    curves, factors = e4["curves"], e4["alpha_factors"]
    labels = list(curves)
    rows = []
    for kind in ("paper", "normalised"):
        label = "paper's RMSE" if kind == "paper" else "normalised RMSE"
        n_f = len(factors)
        blocks = np.hstack([np.array(curves[c][f"{kind}_blocks"]).T for c in labels])  # blocks x (curve, factor)
        accumulated = {c: np.asarray(curves[c].get(f"{kind}_accumulated", curves[c][kind]), dtype=float) for c in labels}

        def split(b):
            means = _nanmean0(b).reshape(len(labels), n_f)
            return means[labels.index("td")], {c: means[i] for i, c in enumerate(labels) if c != "td"}

        def bowl(b):
            td, _ = split(b)
            best = int(np.nanargmin(td))
            return 1.0 if best in (0, n_f - 1) else float(min(td[0], td[-1]) / td[best])

        def robustness(b):
            td, tidbd = split(b)
            return float((np.nanmax(td) / np.nanmin(td)) / max(np.nanmax(v) / np.nanmin(v) for v in tidbd.values()))

        def wins(b):
            td, tidbd = split(b)
            return float(np.mean([np.mean(v < td) for v in tidbd.values()]))

        def tuned(b):
            td, tidbd = split(b)
            return float(min(np.nanmin(v) for v in tidbd.values()) / np.nanmin(td))

        td_acc = accumulated["td"]
        best = int(np.nanargmin(td_acc))
        rows.append(_block_claim(f"TD's accumulated error is bowl-shaped in the step size, poor at both ends ({label})",
                                 "a bowl", f"TD ends {format_value(td_acc[0])}, {format_value(td_acc[-1])}; minimum "
                                 f"{format_value(td_acc[best])} at k = {factors[best]}",
                                 "lower end / minimum (1 if the minimum is at an end)", blocks, bowl, lower=1.5))
        ranges = {c.split("=")[1]: float(np.nanmax(v) / np.nanmin(v)) for c, v in accumulated.items() if c != "td"}
        rows.append(_block_claim(f"TIDBD, with any theta, is more robust to the initial step size than TD ({label})",
                                 "TIDBD's curves are much flatter",
                                 f"max/min over step sizes: TD {float(np.nanmax(td_acc) / np.nanmin(td_acc)):.3g}; TIDBD "
                                 + ", ".join(f"{k}: {v:.3g}" for k, v in ranges.items()),
                                 "TD's max/min / the largest TIDBD max/min", blocks, robustness, lower=_UP))
        rows.append(_block_claim(f"TIDBD (any theta) beats TD at the same initial step size for most step sizes ({label})",
                                 "a big gap between TIDBD and TD", f"TIDBD lower in {wins(blocks):.0%} of (theta, k) pairs",
                                 "fraction of (theta, k) where TIDBD < TD", blocks, wins, lower=0.5 + 1e-9))
        rows.append(_block_claim(f"Carefully tuned TD is slightly better than TIDBD's best ({label})",
                                 "TD slightly smaller when tuned",
                                 f"TD {format_value(float(np.nanmin(td_acc)))} vs TIDBD "
                                 f"{format_value(min(float(np.nanmin(v)) for c, v in accumulated.items() if c != 'td'))}",
                                 "TIDBD's best / TD's best", blocks, tuned, lower=1.0 + 1e-9))
        if "tidbd theta=0.16" in labels:
            def steadiest(b):
                _, tidbd = split(b)
                spans = {c: np.nanmax(v) / np.nanmin(v) for c, v in tidbd.items()}
                return min(spans, key=spans.get) == "tidbd theta=0.16"
            flattest = min(ranges, key=ranges.get)
            rows.append(_fraction_claim(f"theta = 0.16 gives the steadiest curve ({label})", "theta = 0.16 steadiest",
                                        f"steadiest: theta = {flattest}", "theta = 0.16 steadiest (1 = yes)", blocks,
                                        steadiest))
    return rows


# --------------------------------------------------------------------------- cost and magnitude
def _cost_findings(results: dict) -> list[dict]:
    e1 = results["experiment1"]
    td, tidbd = e1["td"]["seconds_per_step"], e1["tidbd"]["seconds_per_step"]
    return [_trial_claim("TIDBD costs more per step than TD (paper: about 11x in the authors' Python)",
                         "0.025 s vs 0.28 s per step for 108 GVFs",
                         f"{_mean(td) * 1e3:.2f} ms vs {_mean(tidbd) * 1e3:.2f} ms per reading",
                         "TIDBD / TD seconds per reading", [tidbd, td], lambda a, b: _mean(a) / _mean(b), lower=_UP)]


def _magnitude_findings(results: dict) -> list[dict]:
    td = results["experiment1"]["td"]["all"]
    return [_trial_claim("The paper's RMSE (errors divided by |G_t|) reaches values of about 1,000: near-zero returns "
                         "dominate it (order of magnitude 100-15,000)", "Table 2: 984 to 1,532",
                         f"TD {format_value(_mean(td['paper_mean']))} (normalised RMSE "
                         f"{format_value(_mean(td['normalised_mean']))})", "TD's mean paper RMSE",
                         [td["paper_mean"]], _mean, 100.0, 15000.0)]


# --------------------------------------------------------------------------- the tables
def _group(results: dict) -> dict:
    """The fault group's name and the number of GVFs outside it (the MPL's: elbow, 104)."""
    recording = results.get("recording") or {}
    label = (recording.get("fault_group") or {}).get("label", "elbow")
    return {"group": label, "n_other": len(results["sensor_names"]) - len(results["elbow"])}


class _Context:
    """Within: the claims' bases say whether the trials are of one recording (:func:`_trial_claim`)."""

    def __init__(self, results: dict):
        self.recording = (results.get("recording") or {}).get("kind") == "csv"

    def __enter__(self):
        self.saved = dict(_CONTEXT)
        _CONTEXT["recording"] = self.recording

    def __exit__(self, *exc):
        _CONTEXT.update(self.saved)


def findings(results: dict) -> list[dict]:
    """Each claim of the paper under the run's normalisation, with its interval and verdict."""
    with _Context(results):
        normal = results["experiment1"]["tidbd"]
        faults = _fault_findings(normal, results["experiment2"]["tidbd"], _with_td(results["experiment3"]),
                                 **_group(results))
        rows = (_sweep_findings(results) + _period_findings(results) + _normal_step_size_findings(results) + faults
                + _sensitivity_findings(results) + _cost_findings(results) + _magnitude_findings(results))
    return rows


def variant_findings(results: dict) -> list[dict]:
    """The fault claims under the other normalisation, and with the stuck elbow relative to the range."""
    with _Context(results):
        normal = results["experiment1"]["tidbd"]
        rows = []
        comparison = results.get("comparison")
        if comparison:
            tag = f"{comparison['normalisation']} normalisation"
            rows += _fault_findings(normal, comparison["experiment2"]["tidbd"], _with_td(comparison["experiment3"]),
                                    tag, **_group(results))
        if "experiment2_relative" in results:
            rows += _fault_findings(normal, results["experiment2_relative"]["tidbd"], None,
                                    f"stuck relative to the range, {results['normalisation']['name']} normalisation",
                                    **_group(results))
    return rows


def verdict_text(outcome: str) -> str:
    return f"**{outcome}**" if outcome in ("does not hold", "inconclusive") else outcome


def findings_summary(rows: list[dict], smoke: bool = False) -> str:
    """One plain sentence: how many claims hold, do not, are inconclusive (none counted for a smoke test).

    Examples
    --------
    >>> rows = [_finding(c, "", "", "", 1, (1, 1), "", "", v) for c, v in (("a", "holds"), ("b", "does not hold"))]
    >>> findings_summary(rows)
    '1 of 2 claims tested hold, 1 does not, 0 inconclusive (95 % bootstrap intervals; tolerances per claim); does not hold: b.'
    >>> findings_summary(rows, smoke=True).startswith("Smoke test")
    True
    """
    tested = [r for r in rows if r["verdict"] != "not tested"]
    if smoke:
        return (f"Smoke test (--tiny): {len(tested)} claims evaluated on 1-2 trials, a two-setting grid and a coarse "
                "stream, to exercise the code; their verdicts are not counted and say nothing about the paper.")
    by = {v: [r["claim"] for r in tested if r["verdict"] == v] for v in ("holds", "does not hold", "inconclusive")}
    text = (f"{len(by['holds'])} of {len(tested)} claims tested hold, {len(by['does not hold'])} "
            f"{'does' if len(by['does not hold']) == 1 else 'do'} not, {len(by['inconclusive'])} inconclusive "
            f"({LEVEL:.0%} bootstrap intervals; tolerances per claim)").replace("95%", "95 %")
    for outcome in ("does not hold", "inconclusive"):
        if by[outcome]:
            text += f"; {outcome}: {'; '.join(by[outcome])}"
    return text + "."


def findings_markdown(rows: list[dict]) -> str:
    """The findings as a markdown table."""
    lines = ["| claim of the paper | paper | ours | statistic [95 % interval] | holds if | basis | verdict |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['claim']} | {r['paper']} | {r['ours']} | {statistic_text(r)} | {r['region']} | {r['basis']} | "
                     f"{verdict_text(r['verdict'])} |")
    return "\n".join(lines)


def statistic_text(row: dict) -> str:
    """The statistic, its estimate and interval (or, for a yes/no statistic, how often it is true)."""
    if row["estimate"] is None:
        return ""
    if "(1 = yes)" in row["statistic"]:
        name = row["statistic"].replace(" (1 = yes)", "")
        return f"{name}: {'yes' if row['estimate'] else 'no'}; true in {row['interval'][0]:.0%} of resamples"
    text = f"{row['statistic']} = {format_value(row['estimate'])}"
    return text + (f" {_interval_text(row['interval'])}" if row["interval"] is not None else "")
