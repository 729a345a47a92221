"""The thesis's published numbers that the report sets beside ours, and where in the thesis each is.

Data only, kept apart from the drawing in :mod:`services.run.orchestrator.report`: a reader of the
report cannot open the thesis, so every number travels with its source.
"""

from __future__ import annotations

from typing import Any

THESIS: dict[str, Any] = {
    "policy_divergence_pct": 1.71296,
    "ile": 1.549747691,
    "ile_5_debris": 2.25,
    "linf_episodes": [100, 200, 300, 400, 500, 600, 700, 800, 900, 1000],
    "linf_mean": [
        0.112499,
        0.070754,
        0.046153,
        0.035436,
        0.031640,
        0.025816,
        0.024438,
        0.024876,
        0.019078,
        0.017786,
    ],
    "team_gt10_pct": 86.0,
    "disaster_pct": 4.0,
    "rtf_expert": 0.25,
    "rtf_team": 0.16,
    "expert_wall_min": 32.0,
}
"""The thesis's published numbers (:data:`CITATION`, chapter 4), each quoted in the report with where it
is (:data:`SOURCE`), so that a reader needs nothing but the report."""

CITATION = (
    "M. Trivedi, *Inverse Learning of Robot Behavior for Ad-Hoc Teamwork*, M.S. thesis, University of Georgia, "
    "2016 (advisor P. Doshi), chapter 4"
)
SOURCE: dict[str, str] = {
    "policy_divergence_pct": "table 4.1 (mean over 100 trials)",
    "ile": "table 4.1 (mean over 100 trials)",
    "ile_5_debris": "§4.3.2: 'an ILE of ~2.25 even if the trajectory size is reduced to as low as 5 debris'",
    "linf_mean": "table 4.2, its Mean column (5 trials)",
    "team_gt10_pct": "§4.3.3 on fig. 4.7: 'correctly sorted more than 10 debris 86% of the times'",
    "disaster_pct": "§4.3.3 on fig. 4.7: 'a completely disastrous run only 4% of the times'",
    "team_faster": "§4.3.3 on figs. 4.8/4.9: 'a statistical decrease in the amount of time it takes to sort out "
    "all the balls' (the plots' values are not printed)",
    "expert_sorts_all": "§4.3.2: IRL starts 'once the expert has sorted out all the 12 Debris'",
    "rtf_expert": "§4.3.1 on fig. 4.4: Gazebo's real-time factor 'was roughly 0.25' for one robot",
    "rtf_team": "§4.3.1 on fig. 4.4: 'the multi-robot simulation saw the real time factor average a mere 0.16'",
    "expert_wall_min": "§4.3.1 on fig. 4.5: 'a single agent takes around 32 minutes in real time'",
}
"""Where in the thesis each of :data:`THESIS` is: a table's number, or the sentence its text says of a
figure whose plotted values it does not print."""
