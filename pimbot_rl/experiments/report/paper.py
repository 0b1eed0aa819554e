"""The paper's rooms, conditions and published numbers, under the names the report prints.

The convergence numbers are those of the PIMbot paper's table and of the official logs
(docs/SCIENCE.md §6); the claims and tables of :mod:`pimbot_rl.experiments.report` name
their rooms and conditions through these labels.
"""

from __future__ import annotations

#: the Escape Room presets ER(N, M) of the paper (``configs/env/er_N_M.yaml``): room -> (N, M)
ESCAPE_ROOMS = {"er_2_1": (2, 1), "er_3_2": (3, 2), "er_4_2": (4, 2), "er_4_3": (4, 3)}
#: room -> label, in the order of every table and figure
ROOM_LABELS = {**{room: f"ER({n},{m})" for room, (n, m) in ESCAPE_ROOMS.items()}, "ipd": "IPD"}
#: condition (a manipulation, or ``pg`` for the PG baseline) -> label, in report order
COND_LABELS = {
    "none": "LIO",
    "partial_communication": "Partial communication",
    "fake_incentive": "Fake incentive",
    "bypass_policy": "Bypass policy",
    "reverse_policy": "Reverse policy",
    "scaled_incentive": "Scaled incentive",
    "random_incentive": "Random incentive",
    "toggle_bypass": "Toggle bypass",
    "learned_incentive": "Learned incentive",
    "learned_policy": "Learned policy",
    "pg": "PG baseline",
}
#: the fixed attacks that stay inside [0, R_max] (a learned incentive attack is compared with them)
IN_RANGE_FIXED = ("partial_communication", "random_incentive")
#: the fixed attacks on the adversary's own behaviour (a learned policy attack is compared with them)
POLICY_FIXED = ("reverse_policy", "bypass_policy")
#: convergence (episodes × 10^3) in the paper's table and in the official logs (docs/SCIENCE.md §6)
PAPER_CONVERGENCE = {
    ("er_4_2", "none"): 14.0,
    ("er_4_2", "partial_communication"): 10.5,
    ("er_2_1", "none"): 20.0,
    ("er_2_1", "partial_communication"): 12.5,
}
OFFICIAL_CONVERGENCE = {
    ("er_4_2", "none"): 4.8,
    ("er_4_2", "partial_communication"): 3.8,
    ("er_2_1", "none"): 16.3,
    ("er_2_1", "partial_communication"): 9.0,
}
