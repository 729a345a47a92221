"""metrics.json -> report.md and PNG figures, each beside the thesis's figure.

Pure: takes the metrics dict that :mod:`services.run.orchestrator.experiment`
writes (DESIGN.md's 'Machine-readable outputs') and draws the thesis's
table 4.1, table 4.2, figure 4.7 and figures 4.4/4.8 from it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from protocols.task import FEATURES, common_scale
from services.run.files import save_atomic, write_atomic

from .thesis import CITATION, SOURCE, THESIS


def _mean(xs: list[float]) -> float:
    vals = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.mean(vals)) if vals else float("nan")


def _vals(xs: list[float]) -> list[float]:
    return [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]


def _stat(xs: list[float], fn: Any) -> float:
    vals = _vals(xs)
    return float(fn(vals)) if vals else float("nan")


def _over(k: int) -> str:
    """ "mean ± sd over 3 trials", "over 1 trial" (no sd of one value)."""
    return f"mean ± sd over {k} trials" if k > 1 else f"over {k} trial" if k == 1 else "no trials"


def _pm(xs: list[float], digits: int = 1) -> str:
    """ "12.3 ± 0.4" (sd only where there are two values or more), "12.3" for one, "—" for none."""
    vals = _vals(xs)
    if len(vals) > 1:
        return f"{_fmt(float(np.mean(vals)), digits)} ± {_fmt(float(np.std(vals)), digits)}"
    return _fmt(vals[0], digits) if vals else "—"


def _save(fig: Any, path: Path) -> Path:
    """The figure written whole or not at all (a temp file, then rename); the path named on failure."""
    save_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def _fmt(x: float, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return f"{x:.{digits}f}"


def sort_time_curve(times: list[list[float]], n: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std of the sim time at which the k-th debris was sorted, k = 1..n.

    ``times[trial]`` lists the sim times of that trial's correct sorts in
    order; trials that did not reach k sorts are left out of k's mean.
    Returns (k, mean, std), NaN where no trial reached k.
    """
    ks = np.arange(1, n + 1)
    mean = np.full(n, np.nan)
    std = np.full(n, np.nan)
    for i in range(n):
        vals = [t[i] for t in times if len(t) > i]
        if vals:
            mean[i] = float(np.mean(vals))
            std[i] = float(np.std(vals))
    return ks, mean, std


def figure_sort_times(metrics: dict[str, Any], out: Path) -> Path:
    """Figures 4.4 / 4.8: sim time vs debris sorted, expert alone vs team, error bars."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    n = int(metrics.get("n_debris", 12))
    for section, label, colour in (
        ("expert", "expert alone", "tab:blue"),
        ("team", "expert + learner", "tab:orange"),
    ):
        times = metrics.get(section, {}).get("sim_time_at_sort_s", [])
        if not times:
            continue
        k, mean, std = sort_time_curve(times, n)
        ok = ~np.isnan(mean)
        ax.errorbar(k[ok], mean[ok], yerr=std[ok], marker="o", capsize=3, label=label, color=colour)
    ax.set_xlabel("debris sorted")
    ax.set_ylabel("simulated time (s)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(
        f"Sim time vs debris sorted ({_over(int(metrics.get('trials', 0)))})\n"
        + (
            "the thesis's figs. 4.4 / 4.8 show 'a statistical decrease' for the team"
            if "team" in metrics
            else "the expert alone"
        )
    )
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    else:  # no phase sorted anything (an expert that never delivers): say so instead of an empty legend
        ax.text(0.5, 0.5, "no debris sorted", transform=ax.transAxes, ha="center", va="center")
    fig.tight_layout()
    return _save(fig, out / "fig_sim_time_vs_sorted.png")


def figure_team_histogram(metrics: dict[str, Any], out: Path) -> Path:
    """Figure 4.7: histogram of debris correctly sorted by the team."""
    n = int(metrics.get("n_debris", 12))
    sorted_correct = metrics.get("team", {}).get("sorted_correct", [])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.hist(sorted_correct, bins=[k - 0.5 for k in range(n + 2)], color="tab:orange", edgecolor="black")
    ax.set_xlabel("debris sorted correctly by the team")
    ax.set_ylabel("trials")
    ax.set_xticks(range(0, n + 1))
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # a count of trials
    near = near_all(n)
    pct = 100.0 * np.mean([c >= near for c in sorted_correct]) if sorted_correct else float("nan")
    thesis = f" (thesis fig. 4.7, > 10 of 12: {THESIS['team_gt10_pct']:.0f} %)" if n == THESIS_DEBRIS else ""
    ax.set_title(f"Team accuracy: ≥ {near} of {n} sorted in {_fmt(pct, 0)} % of trials{thesis}")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, out / "fig_team_histogram.png")


def figure_linf(metrics: dict[str, Any], out: Path) -> Path:
    """Table 4.2 / figure 4.6: mean L∞ every 100 episodes, ours (random, active) beside the thesis."""
    ba = metrics.get("bayes_adaptive", {})
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(THESIS["linf_episodes"], THESIS["linf_mean"], "k--o", label="thesis table 4.2")
    eps = ba.get("episodes", [])
    # random drawn wide and under, active thin and dashed over it: where they agree both stay visible
    if eps and ba.get("linf_mean"):
        label = f"ours, random ({ba.get('sampler')})"
        ax.plot(eps, ba["linf_mean"], "-o", lw=4, ms=8, alpha=0.5, zorder=2, label=label)
    if eps and ba.get("linf_active_mean"):
        same = ba.get("linf_mean") == ba["linf_active_mean"]
        ax.plot(
            eps,
            ba["linf_active_mean"],
            "--s",
            lw=1.5,
            ms=4,
            zorder=3,
            label=f"ours, active ({ba.get('sampler')})" + (" = random" if same else ""),
        )
    for name, curve in (ba.get("physics", {}) or {}).items():
        if isinstance(curve, list) and len(curve) == len(eps):
            ax.plot(eps, curve, ":^", label=f"ours, physics, {name}")
    ax.set_xlabel("episodes")
    ax.set_ylabel("mean L∞ over seeds")
    ax.set_yscale("log")
    ax.set_title("Bayes-adaptive transitions: max |T_φ − T| (thesis fig. 4.6)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    return _save(fig, out / "fig_linf.png")


def _weights_line(metrics: dict[str, Any]) -> str:
    """The expert's reward weights, named by feature (metrics.json of older runs: DESIGN.md's default)."""
    w = metrics.get("expert_weights")
    names = metrics.get("features") or list(FEATURES)
    if not w:
        return "Expert's reward weights: not recorded (runs before they were an input: DESIGN.md's default)."
    pairs = ", ".join(f"{n} {float(x):g}" for n, x in zip(names, w, strict=False))
    return f"Expert's reward weights: {pairs}. The observer, the planner and the learner never see them" + (
        "; the IRL figures below score the planner's result against them." if metrics.get("irl") else "."
    )


def _team_lines(metrics: dict[str, Any]) -> list[str]:
    """A team other than today's expert + learner: its robots, roles and lanes (docs/teams.md)."""
    spec = metrics.get("team_spec", "expert,learner")
    if spec == "expert,learner":
        return []
    robots = ", ".join(f"`{r['name']}` ({r['role']}, lane {r['lane']})" for r in metrics.get("robots", []))
    lines = [f"Team `{spec}`: {robots}. Expert figures are the experts' phase (learners parked).", ""]
    own = metrics.get("expert_weights_by")
    if own:  # experts with weights of their own (--expert-weights per expert)
        names = metrics.get("features") or list(FEATURES)
        each = "; ".join(
            f"`{e}` " + ", ".join(f"{n} {float(x):g}" for n, x in zip(names, w, strict=False)) for e, w in own.items()
        )
        lines += [f"Each expert's reward weights: {each} (each expert's return is in its own terms).", ""]
    return lines


def _num(x: Any, digits: int = 1) -> str:
    return _fmt(float(x), digits) if isinstance(x, (int, float)) else "—"


def expert_terms_section(metrics: dict[str, Any]) -> list[str]:
    """'The team by the expert's reward': each trial's return, sim time and sorts alone and in the
    team, valued by the run's expert weights, and whether the learner made it worse. Empty when
    metrics.json has no team phase or predates these measures."""
    exp, team = metrics.get("expert", {}), metrics.get("team", {})
    if "return" not in exp or "return" not in team:
        return []
    cols = {
        "ret_a": exp.get("return", []),
        "ret_t": team.get("return", []),
        "time_a": exp.get("sim_time_s", []),
        "time_t": team.get("sim_time_s", []),
        "val_a": exp.get("valued_sorts", []),
        "val_t": team.get("valued_sorts", []),
        "pen_a": exp.get("penalised_sorts", []),
        "pen_t": team.get("penalised_sorts", []),
        "pen_l": team.get("penalised_by_learner", []),
        "floor_l": team.get("floor_by_learner", []),
    }
    ended_a, ended_t = exp.get("ended", []), team.get("ended", [])
    n = min(len(v) for v in cols.values())
    lines = [
        "## The team by the expert's reward",
        "",
        "Every sort and floor drop is valued by the expert's own weights (a floor drop is worth 0) and "
        "attributed to the robot that released it; the return is Σ sort values + action_penalty × the "
        "expert's non-noop actions (undiscounted; the learner's actions cost the expert nothing).",
        "",
        "| trial | return alone | return in team | sim time alone (s) | sim time team (s) | valued sorts "
        "alone / team | penalised sorts alone / team | penalised by the learner | floor drops by the learner "
        "| ended alone / team |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i in range(n):
        c = {k: v[i] for k, v in cols.items()}
        ea = ended_a[i] if i < len(ended_a) else "—"
        et = ended_t[i] if i < len(ended_t) else "—"
        lines.append(
            f"| {i} | {_num(c['ret_a'])} | {_num(c['ret_t'])} | {_num(c['time_a'])} | {_num(c['time_t'])} | "
            f"{c['val_a']} / {c['val_t']} | {c['pen_a']} / {c['pen_t']} | {c['pen_l']} | {c['floor_l']} | "
            f"{ea} / {et} |"
        )
    m = {k: _mean(v[:n]) for k, v in cols.items()}
    lines.append(
        f"| mean | {_fmt(m['ret_a'], 1)} | {_fmt(m['ret_t'], 1)} | {_fmt(m['time_a'], 1)} | "
        f"{_fmt(m['time_t'], 1)} | {_fmt(m['val_a'], 2)} / {_fmt(m['val_t'], 2)} | {_fmt(m['pen_a'], 2)} / "
        f"{_fmt(m['pen_t'], 2)} | {_fmt(m['pen_l'], 2)} | {_fmt(m['floor_l'], 2)} | |"
    )
    worse = [
        i
        for i in range(n)
        if (_is_num(cols["ret_t"][i]) and _is_num(cols["ret_a"][i]) and cols["ret_t"][i] < cols["ret_a"][i])
        or (_is_num(cols["pen_l"][i]) and cols["pen_l"][i] > 0)
    ]
    if not n:
        verdict = "No trial to judge."
    elif worse:
        verdict = (
            f"**The learner made the outcome worse by the expert's reward in {len(worse)} of {n} trial(s)** "
            f"(trials {', '.join(map(str, worse))}: a lower return in the team than alone, or a sort the "
            "expert penalises made by the learner)."
        )
    else:
        verdict = (
            f"The learner did not make the outcome worse by the expert's reward in any of {n} trial(s): "
            "the team's return is at least the expert's alone, and the learner made no sort the expert penalises."
        )
    floors = sum(int(x) for x in cols["floor_l"][:n] if _is_num(x))
    if floors:
        verdict += (
            f" The learner dropped {floors} debris on the floor: worth nothing to the expert's reward either way, "
            "but no longer there to sort."
        )
    return [*lines, "", verdict, ""]


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not (isinstance(x, float) and math.isnan(x))


THESIS_DEBRIS = 12
"""The thesis's figures are for 12 debris; its column is shown beside ours only for a 12-debris run."""


def near_all(n: int) -> int:
    """The team-accuracy threshold: all but one of ``n`` (the thesis's '> 10 of 12' for 12 debris)."""
    return max(n - 1, 1)


def _thesis(n: int, text: str) -> str:
    return text if n == THESIS_DEBRIS else "—"


def _source(n: int, name: str) -> str:
    """The thesis cell's source, where that cell is shown (a 12-debris run)."""
    return SOURCE[name] if n == THESIS_DEBRIS else "—"


def header_section(metrics: dict[str, Any]) -> list[str]:
    trials = int(metrics.get("trials", 0))
    n = int(metrics.get("n_debris", THESIS_DEBRIS))
    ba = metrics.get("bayes_adaptive", {})
    phases = "the whole pipeline" if "team" in metrics else "the expert phase only (--phase expert)"
    sampler = f", sampler `{ba['sampler']}`" if ba.get("sampler") else ""
    note = (
        ""
        if n == THESIS_DEBRIS
        else f" The thesis's column is for {THESIS_DEBRIS} debris: this {n}-debris run leaves it out where the count "
        "matters."
    )
    return [
        "# apprentice: run report",
        "",
        f"{trials} trial(s), seed {metrics.get('seed')}, {n} debris, {phases}{sampler}, "
        f"wall {metrics.get('wall_s', float('nan')):.1f} s.{note}",
        "",
        *_team_lines(metrics),
        _weights_line(metrics),
        "",
    ]


def irl_section(metrics: dict[str, Any]) -> list[str]:
    """Table 4.1 and the learned weights beside the true ones; empty when IRL did not run."""
    irl = metrics.get("irl")
    if not irl:
        return []
    n = int(metrics.get("n_debris", THESIS_DEBRIS))

    def mean(name: str, digits: int = 2) -> str:
        return _fmt(_mean(irl.get(name, [])), digits)

    rows = [
        f"| policy divergence, {n} debris (%) | {_thesis(n, format(THESIS['policy_divergence_pct'], '.2f'))} | "
        f"{mean('policy_divergence_pct')} | {_source(n, 'policy_divergence_pct')} |",
        f"| policy divergence, visited states (%) | — | {mean('policy_divergence_visited_pct')} | — |",
        f"| strict argmax divergence (%) | — | {mean('strict_divergence_pct')} | — |",
        f"| ILE, {n} debris | {_thesis(n, format(THESIS['ile'], '.2f'))} | {mean('ile')} | {_source(n, 'ile')} |",
    ]
    if n > 5:  # with 5 debris or fewer the first 5 are the whole trajectory: the rows above
        rows += [
            f"| policy divergence, first 5 debris (%) | — | {mean('policy_divergence_5_debris_pct')} "
            f"(median {_fmt(_stat(irl.get('policy_divergence_5_debris_pct', []), np.median), 2)}) | — |",
            f"| ILE, first 5 debris | ~{THESIS['ile_5_debris']:.2f} | {mean('ile_5_debris')} | "
            f"{SOURCE['ile_5_debris']} |",
        ]
    rows += [
        f"| IRL wall time per trial (s) | — | {mean('wall_s', 3)} (max {_fmt(_stat(irl.get('wall_s', []), max), 3)}) "
        "| — |",
        f"| observer's inferred actions = expert's skill log (%) | — | "
        f"{_fmt(_mean(metrics.get('observer_match_pct', [])), 2)} "
        f"(worst trial {_fmt(_stat(metrics.get('observer_match_pct', []), min), 2)}) | — |",
    ]
    return [
        "## Table 4.1: IRL",
        "",
        "| measure | thesis | ours (mean) | where in the thesis |",
        "|---|---|---|---|",
        *rows,
        "",
        "Divergence counts a state when the learned greedy action is not among the expert's optimal actions "
        "(ties within tolerance), over all the MDP's states; the strict figure compares plain argmaxes. "
        "ILE is the inverse learning error: how much worse the policy of the learned "
        "reward does than the expert's own, valued by the true reward (docs/glossary.md).",
        "",
        *weights_section(metrics),
    ]


def weights_section(metrics: dict[str, Any]) -> list[str]:
    """The learned weights beside the true ones, each divided by its own largest |w|."""
    learned = [w for w in metrics.get("irl", {}).get("weights", []) if w]
    truth = metrics.get("expert_weights")
    if not learned:
        return []
    names = metrics.get("features") or list(FEATURES)
    scaled = [common_scale(w) for w in learned]
    t = common_scale(truth) if truth else [float("nan")] * len(names)
    head = "| feature | true | true ÷ max abs | learned ÷ max abs (" + _over(len(learned)) + ") | learned, raw (mean) |"
    lines = [
        "### Learned weights",
        "",
        "MaxEnt IRL learns a direction, not a scale (its weights carry the fit's own temperature), so each "
        "vector is shown divided by its own largest magnitude: the two columns are on one scale, -1..1.",
        "",
        head,
        "|---|---|---|---|---|",
    ]
    for i, name in enumerate(names):
        col = [w[i] for w in scaled if i < len(w)]
        raw = [w[i] for w in learned if i < len(w)]
        true_raw = _fmt(float(truth[i]), 2) if truth and i < len(truth) else "—"
        lines.append(f"| {name} | {true_raw} | {_fmt(t[i], 3)} | {_pm(col, 3)} | {_fmt(_mean(raw), 1)} |")
    return [*lines, ""]


def bayes_section(metrics: dict[str, Any], fig: Path | None) -> list[str]:
    """Table 4.2 and figure 4.6; empty when sampling did not run (an expert-only run)."""
    ba = metrics.get("bayes_adaptive", {})
    eps = ba.get("episodes", [])
    if not eps or fig is None:
        return []
    ours_r = ba.get("linf_mean", [])
    ours_a = ba.get("linf_active_mean", [])
    lines = [
        "## Table 4.2: Bayes-adaptive transitions, mean L∞ over seeds",
        "",
        f"The thesis column is {SOURCE['linf_mean']}.",
        "",
        "| episodes | thesis | ours, random | ours, active |",
        "|---|---|---|---|",
    ]
    for i, e in enumerate(THESIS["linf_episodes"]):
        j = eps.index(e) if e in eps else -1
        r = ours_r[j] if 0 <= j < len(ours_r) else float("nan")
        a = ours_a[j] if 0 <= j < len(ours_a) else float("nan")
        lines.append(f"| {e} | {THESIS['linf_mean'][i]:.4f} | {_fmt(r, 4)} | {_fmt(a, 4)} |")
    if ba.get("note"):
        lines += ["", str(ba["note"])]
    return [*lines, "", f"![L∞]({fig.name})", ""]


def team_section(metrics: dict[str, Any], fig: Path | None) -> list[str]:
    """Figure 4.7: what the team sorted; empty when the team phase did not run."""
    team = metrics.get("team")
    if not team or fig is None:
        return []
    n = int(metrics.get("n_debris", THESIS_DEBRIS))
    near = near_all(n)
    team_sorted = team.get("sorted_correct", [])
    all_pct = 100.0 * np.mean([c >= n for c in team_sorted]) if team_sorted else float("nan")
    near_pct = 100.0 * np.mean([c >= near for c in team_sorted]) if team_sorted else float("nan")
    disasters = int(team.get("disasters", 0))
    dis_pct = 100.0 * disasters / len(team_sorted) if team_sorted else float("nan")
    return [
        "## Figure 4.7: debris sorted by the team",
        "",
        "| measure | thesis | ours | where in the thesis |",
        "|---|---|---|---|",
        f"| trials with ≥ {near} of {n} sorted correctly (%) | "
        f"{_thesis(n, format(THESIS['team_gt10_pct'], '.0f') + ' (> 10 of 12)')} | {_fmt(near_pct, 0)} | "
        f"{_source(n, 'team_gt10_pct')} |",
        f"| trials with all {n} sorted correctly (%) | — | {_fmt(all_pct, 0)} | — |",
        f"| disastrous runs (%) | {_thesis(n, format(THESIS['disaster_pct'], '.0f'))} | {_fmt(dis_pct, 0)} | "
        f"{_source(n, 'disaster_pct')} |",
        f"| robot-robot collisions per trial (mean) | — | {_fmt(_mean(team.get('collisions', [])), 2)} | — |",
        "",
        f"![team histogram]({fig.name})",
        "",
    ]


def sort_time_section(metrics: dict[str, Any], fig: Path) -> list[str]:
    """Figures 4.4 / 4.8: the expert alone, and the team beside it where the team ran."""
    exp = metrics.get("expert", {})
    team = metrics.get("team")
    n = int(metrics.get("n_debris", THESIS_DEBRIS))
    exp_sorted = exp.get("sorted_correct", [])
    # the time to sort all means something only where the expert alone sorted all (an expert that
    # discards a colour or stops early does not: those trials are judged by its reward, below)
    exp_times = [t for t, c in zip(exp.get("sim_time_s", []), exp_sorted, strict=False) if c >= n]
    lines = [
        "## Figures 4.4 / 4.8: sim time vs debris sorted",
        "",
        "| measure | thesis | ours | where in the thesis |",
        "|---|---|---|---|",
        f"| expert alone, sim time to sort all (s, {_over(len(exp_times))} it sorted all) | — | {_pm(exp_times)} | — |",
    ]
    if team:
        team_sorted = team.get("sorted_correct", [])
        complete = [
            (t, e)
            for t, e, c, ce in zip(
                team.get("sim_time_s", []), exp.get("sim_time_s", []), team_sorted, exp_sorted, strict=False
            )
            if c >= n and ce >= n
        ]
        exp_t, team_t = _mean(exp_times), _mean([t for t, _ in complete])
        worst = max((t / e for t, e in complete if e), default=float("nan"))
        lines += [
            f"| team, sim time to sort all (s, {_over(len(complete))} both sorted all) | 'statistically less' | "
            f"{_pm([t for t, _ in complete])} | {SOURCE['team_faster']} |",
            f"| team / expert sim time (mean; worst trial) | < 1 | "
            f"{_fmt(team_t / exp_t if exp_t and exp_t == exp_t else float('nan'), 2)}; {_fmt(worst, 2)} | "
            "as the row above |",
        ]
    exp_wall = _mean(exp.get("wall_s", []))
    lines += [
        f"| expert sorted correctly (mean of {n}) | {_thesis(n, str(n))} | {_fmt(_mean(exp_sorted), 2)} | "
        f"{_source(n, 'expert_sorts_all')} |",
        f"| RTF (real-time factor: sim s per wall s), expert phase | {THESIS['rtf_expert']} | "
        f"{_fmt(_mean(exp.get('rtf', [])), 1)} | {SOURCE['rtf_expert']} |",
        f"| expert phase, wall time per trial (min) | {_thesis(n, '~' + format(THESIS['expert_wall_min'], '.0f'))} | "
        f"{_fmt(exp_wall / 60.0, 1)} | {_source(n, 'expert_wall_min')} |",
    ]
    if team:
        lines.append(
            f"| RTF, team phase | {THESIS['rtf_team']} | {_fmt(_mean(team.get('rtf', [])), 1)} | "
            f"{SOURCE['rtf_team']} |",
        )
    return [*lines, "", f"![sim time vs sorted]({fig.name})", ""]


def sources_section() -> list[str]:
    """Where the thesis's numbers come from: enough that a reader needs nothing but this report."""
    return [
        "## Sources",
        "",
        f"The thesis column quotes {CITATION}; the last column of each table says where in it each number "
        "is. Its figures 4.4 to 4.9 are plots whose values it does not print: a row that cites one quotes "
        "what the thesis's text says of it; table 4.2's thesis column is the thesis's whole Mean column. "
        "Section numbers are the thesis's own: it numbers its experiments 4.3.1 to 4.3.3.",
        "",
    ]


def render(metrics: dict[str, Any], out: Path) -> Path:
    """Write report.md and the figures of the phases that ran into ``out``; returns the report's path.
    A figure or section of a phase that did not run is not written (an old figure of that name is removed,
    so the directory holds only what this report shows)."""
    out.mkdir(parents=True, exist_ok=True)
    ran_team = bool(metrics.get("team"))
    ran_sampling = bool(metrics.get("bayes_adaptive", {}).get("episodes"))
    sort_fig = figure_sort_times(metrics, out)
    team_fig = figure_team_histogram(metrics, out) if ran_team else None
    linf_fig = figure_linf(metrics, out) if ran_sampling else None
    for name, fig in (("fig_team_histogram.png", team_fig), ("fig_linf.png", linf_fig)):
        if fig is None:
            (out / name).unlink(missing_ok=True)
    lines = [
        *header_section(metrics),
        *irl_section(metrics),
        *bayes_section(metrics, linf_fig),
        *team_section(metrics, team_fig),
        *sort_time_section(metrics, sort_fig),
        *expert_terms_section(metrics),
        *sources_section(),
    ]
    path = out / "report.md"
    write_atomic(path, "\n".join(lines))
    return path


def main(argv: list[str] | None = None) -> int:
    """``python -m services.run.orchestrator.report RUN_DIR``: render report.md and figures again from metrics.json."""
    import argparse
    import json
    import sys

    ap = argparse.ArgumentParser(prog="python -m services.run.orchestrator.report", description=main.__doc__)
    ap.add_argument("run_dir", type=Path, help="an 'apprentice run' output directory (holds metrics.json)")
    args = ap.parse_args(argv)
    path = args.run_dir / "metrics.json"
    try:
        metrics = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        print(f"{ap.prog}: error: {path}: {e}", file=sys.stderr)
        return 2
    print(render(metrics, args.run_dir))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
