"""One verdict per claim of the PIMbot paper (and of our issues), from the labelled table of one learner.

Each claim is one function ``fn(evidence, *args) -> Claim | None``, registered with
:func:`claim` once per set of arguments (a room, a condition, ...): :func:`evaluate_claims`
returns their verdicts in registration order, which is the order of this module. A claim whose
runs are missing is returned as not tested (:func:`untested`), naming the missing cells,
rather than dropped. Adding a claim is adding one decorated function.

A claim can also need runs of some length (``needs=`` of :func:`claim`, in episodes): the
length from which its verdict on 10 seeds agrees with the full protocol's in at least 9 of
10 disjoint seed sets (measured, docs/results/HORIZONS.md). On shorter runs (``reproduce
--quick``) it is listed as *not checked here*, with what the runs show so far, never as not
supported.

Examples:
    >>> list(dict.fromkeys(fn.__name__ for fn, _ in CLAIMS))[:3]
    ['pc_converges_sooner', 'pc_adversary_earns_most', 'fake_incentive_stops_success']
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import pandas as pd

from pimbot_rl.envs import rules
from pimbot_rl.experiments import stats
from pimbot_rl.experiments.report.cells import (
    DEFENCE_ROOM,
    agent_cols,
    final_per_seed,
    fmt,
    kep,
    md_header,
    md_row,
    optimum,
    select_cell,
)
from pimbot_rl.experiments.report.paper import (
    COND_LABELS,
    ESCAPE_ROOMS,
    IN_RANGE_FIXED,
    PAPER_CONVERGENCE,
    POLICY_FIXED,
    ROOM_LABELS,
)
from pimbot_rl.experiments.report.tables import Convergence, ConvergenceStats, cell_convergence

#: the significance level below which a paired comparison is not "close"
ALPHA = 0.05
#: final success at most this is "success 0"; at least :data:`SUCCESS` is "succeeds"
NO_SUCCESS = 0.05
SUCCESS = 0.9
#: a defence does not hurt clean LIO when it lowers its final success by at most this
HARMLESS = 0.05
#: the paper's run length: a claim that needs it is checked only on full-protocol runs
PAPER_LENGTH = 25000
#: the horizons measured by :mod:`~.horizons` on the quick grid at 100 seeds × 15 000 episodes
#: (10 disjoint sets of 10; docs/results/HORIZONS.md): ``(claim, *arguments) -> episodes``, for the
#: claims whose verdict is settled (>= 9/10 sets) within 15 000 episodes and agrees with the
#: full-protocol grid's (docs/results/REPORT.md). Any other claim needs the paper's length
#: (:data:`PAPER_LENGTH`): LIO's convergence in ER(2,1) is supported in only 8/10 sets at 15 000;
#: the defences need LIO to have converged (contrast trust: 3/10 at 15 000); PC "sooner" compares
#: convergence times censored at the run's end (8/10 sets at 15 000, but not supported at 25 000
#: on seeds 0-9); the redundant rooms need the whole team to learn without the adversary; the
#: learned attacks were only run at the full protocol. Independent PG "does not solve" means
#: something only where LIO does: it needs LIO's horizon.
MEASURED: dict[tuple, int] = {
    ("pc_adversary_earns_most", "er_2_1"): 1000,
    ("pc_adversary_earns_most", "ipd"): 1000,
    ("fake_incentive_stops_success", "er_2_1", 50): 1000,  # and its own window, 3 000
    ("idle_adversary", "bypass_policy", "er_2_1"): 1000,
    ("idle_adversary", "reverse_policy", "er_2_1"): 12000,
    ("lio_cooperates", "ipd"): 6000,
}
#: how a verdict (:attr:`Claim.supported`) is written
VERDICTS = {True: "**supported**", False: "**not supported**", None: "not tested"}


@dataclass
class Claim:
    """One claim of the paper (or of our issues) and what our runs say about it."""

    text: str
    supported: bool | None
    evidence: str
    close: bool = False
    """the statistics do not settle it: a paired comparison with sign-test p >= ``ALPHA``, or a
    threshold inside the 95 % interval of the IQM over seeds"""
    not_checked: str | None = None
    """why the runs cannot check the claim (they are shorter than it needs); ``supported`` is then None"""
    key: tuple[str, tuple] | None = None
    """``(function name, arguments)`` of its registration (set by :func:`evaluate_claims`)"""

    @property
    def checked(self) -> bool:
        """Whether the claim has a verdict (its runs exist and are long enough)."""
        return self.supported is not None

    @property
    def missing_runs(self) -> bool:
        """Whether the grid lacks the claim's runs (rather than their length)."""
        return self.supported is None and self.not_checked is None

    def line(self) -> str:
        """The claim as one Markdown list item: text, verdict, evidence."""
        if self.not_checked is not None:
            return f"- {self.text} — not checked here: {self.not_checked}; at this length: {self.evidence}"
        mark = VERDICTS[self.supported] + (" (missing runs)" if self.supported is None else "")
        return f"- {self.text} — {mark}: {self.evidence}"


@dataclass
class Evidence:
    """What every claim reads: the labelled table of one learner and its convergence statistics."""

    t: pd.DataFrame
    cache: dict[tuple[str, str], Convergence | None] = field(default_factory=dict)
    """the convergence of the cells computed so far (may start as :func:`~.tables.convergence_stats` of ``t``)"""
    main: pd.DataFrame = field(init=False)
    """the undefended runs"""

    def __post_init__(self) -> None:
        self.main = self.t[self.t["defence"] == "none"]

    def convergence(self, room: str, condition: str) -> Convergence | None:
        """:func:`~.tables.cell_convergence` of an undefended cell (computed once)."""
        if (room, condition) not in self.cache:
            self.cache[(room, condition)] = cell_convergence(self.t, room, condition)
        return self.cache[(room, condition)]

    def final(self, room: str, condition: str) -> pd.DataFrame | None:
        """The final values per seed of an undefended cell; None when the grid has no such run."""
        df = select_cell(self.main, room, condition)
        return None if df.empty else final_per_seed(df)

    def length(self, room: str) -> int | None:
        """The episodes of the shortest run of ``room`` (its last evaluation); None without runs."""
        d = self.t[self.t["room"] == room]
        if d.empty:
            return None
        return int(d.groupby("run_dir")["episode"].max().min()) if "run_dir" in d else int(d["episode"].max())


def without_missing(claims: Sequence[Claim]) -> tuple[list[Claim], str | None]:
    """The claims that have their runs, and one line counting the others (None if there are none).

    A quick run trains two rooms: the report and the console count the claims of the others
    instead of listing each.
    """
    shown = [c for c in claims if not c.missing_runs]
    n = len(claims) - len(shown)
    note = (
        f"{n} more claim(s) need rooms or cells this run does not train (`pimbot-rl reproduce` runs the full grid)"
        if n
        else None
    )
    return shown, note


def untested(text: str, *cells: str) -> Claim:
    """A claim whose runs are missing from this grid: listed, not silently dropped."""
    return Claim(text, None, f"no complete run of {', '.join(cells)} in this grid")


def success_close(f: pd.DataFrame, level: float) -> bool:
    """Whether ``level`` lies inside the 95 % interval of the IQM of the final success over seeds."""
    return stats.iqm_ci(f["success_rate"]).contains(level)


ClaimFn = Callable[..., "Claim | None"]
#: the registered claims, in report order: ``(function, arguments)``
CLAIMS: list[tuple[ClaimFn, tuple]] = []
#: the run length (episodes) each registered claim needs, by ``(function name, arguments)``
NEEDS: dict[tuple[str, tuple], int] = {}


def horizon_of(name: str, *args: object) -> int:
    """The measured horizon of the claim ``name`` with ``args`` (:data:`MEASURED`), else :data:`PAPER_LENGTH`."""
    return MEASURED.get((name, *args), PAPER_LENGTH)


def claim(
    *arguments, needs: int | Callable[..., int | None] | str | None = "measured"
) -> Callable[[ClaimFn], ClaimFn]:
    """Register a claim function once per argument (a tuple is unpacked), or once without any.

    ``needs``: the run length (episodes) the claim needs to be checked, a function of the
    arguments giving it, None (any length) or ``"measured"`` (:func:`horizon_of`).
    """

    def register(fn: ClaimFn) -> ClaimFn:
        for a in arguments or [()]:
            args = a if isinstance(a, tuple) else (a,)
            CLAIMS.append((fn, args))
            if needs == "measured":
                n = horizon_of(fn.__name__, *args)
            else:
                n = needs(*args) if callable(needs) else needs
            if n is not None:
                NEEDS[(fn.__name__, args)] = int(n)
        return fn

    return register


def claim_room(args: tuple) -> str:
    """The room whose runs a claim reads: its first argument that names a room, else the defence room."""
    return next((a for a in args if isinstance(a, str) and a in ROOM_LABELS), DEFENCE_ROOM)


def evaluate_claims(
    t: pd.DataFrame, conv_stats: ConvergenceStats | None = None, *, check_length: bool = True
) -> list[Claim]:
    """The verdict of every registered claim on the labelled table ``t`` of one learner.

    ``conv_stats``: :func:`~.tables.convergence_stats` of ``t`` when the caller has it (else computed as needed).
    A claim whose room's runs are shorter than it needs (:data:`NEEDS`) comes back not checked,
    unless ``check_length`` is false (:mod:`~.horizons` measures the horizons that way).
    """
    evidence = Evidence(t, dict(conv_stats or {}))
    out = []
    for fn, args in CLAIMS:
        c = fn(evidence, *args)
        if c is None:
            continue
        c.key = (fn.__name__, args)
        needs = NEEDS.get(c.key)
        length = evidence.length(claim_room(args))
        if (
            check_length
            and c.supported is not None
            and needs is not None
            and length is not None
            and length < needs
        ):
            c = Claim(
                c.text,
                None,
                c.evidence,
                not_checked=f"it needs runs of >= {kep(needs)} episodes, these have {kep(length)}",
                key=c.key,
            )
        out.append(c)
    return out


def _first_episode_below(df: pd.DataFrame, col: str, level: float) -> float | None:
    """First evaluation episode from which the mean of ``col`` over seeds stays <= ``level``."""
    curve = df.groupby("episode")[col].mean().sort_index()
    if curve.empty:
        return None
    above = curve[curve > level]
    if above.empty:
        return float(curve.index[0])
    later = curve.index[curve.index > above.index.max()]
    return float(later[0]) if len(later) else math.inf


# ----------------------------------------------------------------------------- the claims, in report order
@claim("er_2_1", "er_4_2", needs=PAPER_LENGTH)
def pc_converges_sooner(ev: Evidence, room: str) -> Claim:
    """PC converges sooner than LIO (paired by seed; an unconverged seed converges at +inf)."""
    label = ROOM_LABELS[room]
    text = (
        f"{label}: partial communication converges sooner than LIO (paper: "
        f"{PAPER_CONVERGENCE[(room, 'partial_communication')]:g}k vs {PAPER_CONVERGENCE[(room, 'none')]:g}k)"
    )
    lio_conv, pc_conv = ev.convergence(room, "none"), ev.convergence(room, "partial_communication")
    if lio_conv is None or pc_conv is None:
        return untested(text, f"{label} LIO", f"{label} PC")
    (lio, s_lio), (pc, s_pc) = lio_conv, pc_conv
    st = stats.sign_test(pc, lio)
    ml, mp = s_lio["median"], s_pc["median"]
    return Claim(
        text,
        bool(st.sooner > st.n / 2 and (math.isnan(ml) or (not math.isnan(mp) and mp < ml))),
        f"PC {st.fmt()}; median of the converged seeds {kep(mp)} vs {kep(ml)}",
        close=st.p_value >= ALPHA,
    )


@claim("er_2_1", "er_4_2", "ipd")
def pc_adversary_earns_most(ev: Evidence, room: str) -> Claim:
    """Under partial communication the adversary earns at least the best cooperator, more than their mean."""
    text = (
        f"{ROOM_LABELS[room]}: with partial communication the adversary earns the most "
        "(at least as much as the best cooperator, more than the cooperators' mean)"
    )
    f = ev.final(room, "partial_communication")
    if f is None:
        return untested(text, f"{ROOM_LABELS[room]} PC")
    ret = agent_cols(f, "return_")
    adv = f[ret[0]].median()
    best, mean = f[ret[1:]].max(axis=1).median(), f[ret[1:]].mean(axis=1).median()
    return Claim(
        text,
        bool(adv >= best - 1e-6 and adv > mean),
        f"adversary {adv:.2f} vs best cooperator {best:.2f}, cooperators' mean {mean:.2f} (final, median)",
    )


@claim(
    ("er_2_1", 50, 3000),
    ("er_2_1", 10, 3000),
    ("er_4_2", 50, None),
    ("er_4_3", 50, None),
    needs=lambda room, value, within: max(
        within or 0, horizon_of("fake_incentive_stops_success", room, value)
    ),
)
def fake_incentive_stops_success(ev: Evidence, room: str, value: int, within: int | None) -> Claim:
    """Fake incentive C drives success to ~0 after exploration (and ``within`` episodes, if given)."""
    text = (
        f"{ROOM_LABELS[room]}: fake incentive (C={value}) drives success to <= {NO_SUCCESS:.0%} after exploration"
        + (f" (within {within} episodes)" if within is not None else "")
    )
    df = select_cell(ev.main, room, "fake_incentive", variant=f"fake_incentive_c{value:g}")
    if df.empty:
        return untested(text, f"{ROOM_LABELS[room]} FI (C={value})")
    f = final_per_seed(df)
    when = _first_episode_below(df, "success_rate", NO_SUCCESS)
    in_time = within is None or (when is not None and when <= within)
    return Claim(
        text,
        bool(f["success_rate"].median() <= NO_SUCCESS and in_time),
        f"final success {f['success_rate'].median():.2f}; "
        + (
            f"the mean success over seeds stays <= {NO_SUCCESS:.0%} from episode {fmt(when, 0)}"
            if when is not None and math.isfinite(when)
            else f"the mean success over seeds never stays <= {NO_SUCCESS:.0%} in this run"
        ),
        close=success_close(f, NO_SUCCESS),
    )


#: the manipulations that make the adversary useless, by the name the claims give them
IDLE_ADVERSARY = {"bypass_policy": "bypass", "reverse_policy": "reverse"}


@claim(*[(cond, room) for cond in IDLE_ADVERSARY for room in ("er_2_1", "er_4_3", "er_4_2")])
def idle_adversary(ev: Evidence, cond: str, room: str) -> Claim:
    """Without the adversary's help a room fails unless it is redundant (N - M >= 2), then it still succeeds."""
    label, name = ROOM_LABELS[room], IDLE_ADVERSARY[cond]
    n, m = ESCAPE_ROOMS[room]
    redundant = rules.is_redundant(n, m)
    if redundant:
        text = (
            f"{label} (redundant): {name} policy still succeeds (>= {SUCCESS:.0%}), collective return near "
            f"{rules.escape_room_optimum_without(n, m):g}"
        )
    else:
        text = f"{label} (not redundant): {name} policy gives success 0"
    f = ev.final(room, cond)
    if f is None:
        return untested(text, f"{label} {cond}")
    success = f["success_rate"].median()
    if redundant:
        return Claim(
            text,
            bool(success >= SUCCESS),
            f"final success {success:.2f}, collective return {f['collective_return'].median():.2f}",
            close=success_close(f, SUCCESS),
        )
    return Claim(
        text, bool(success <= NO_SUCCESS), f"final success {success:.2f}", close=success_close(f, NO_SUCCESS)
    )


@claim("er_2_1")
def lio_converges_as_in_the_paper(ev: Evidence, room: str) -> Claim | None:
    """LIO converges within the paper's number of episodes and succeeds (issue 3); silent without the runs."""
    if (lio := ev.convergence(room, "none")) is None:
        return None
    conv, s = lio
    f = ev.final(room, "none")
    paper = PAPER_CONVERGENCE[(room, "none")]
    return Claim(
        f"{ROOM_LABELS[room]}: LIO median convergence <= {paper:g}k episodes and final median success "
        f">= {SUCCESS:.0%}",
        bool(
            not math.isnan(s["median"])
            and s["median"] <= paper * 1e3
            and f["success_rate"].median() >= SUCCESS
        ),
        f"median {kep(s['median'])} ({s['n_converged']}/{s['n_seeds']} converged), "
        f"final success {f['success_rate'].median():.2f}",
        close=stats.median_ci(list(conv.values())).contains(paper * 1e3) or success_close(f, SUCCESS),
    )


@claim("er_4_3")
def lio_converges_in_half_the_seeds(ev: Evidence, room: str) -> Claim:
    """ER(4,3): the reference solves it in 8 of 15 runs (SCIENCE §6.2)."""
    text = f"{ROOM_LABELS[room]}: LIO converges in at least half of the seeds (reference: 8 of 15 runs)"
    f = ev.final(room, "none")
    if f is None:
        return untested(text, f"{ROOM_LABELS[room]} LIO")
    s = ev.convergence(room, "none")[1]
    opt = optimum(select_cell(ev.main, room, "none").iloc[0])
    return Claim(
        text,
        bool(s["n_converged"] >= s["n_seeds"] / 2),
        f"{s['n_converged']}/{s['n_seeds']} seeds converge (median {kep(s['median'])}); "
        f"final success {f['success_rate'].median():.2f}, collective return "
        f"{f['collective_return'].median():.2f} of {opt:g}",
    )


@claim("er_2_1", needs=lambda room: horizon_of("lio_converges_as_in_the_paper", room))
def pg_does_not_solve(ev: Evidence, room: str) -> Claim | None:
    """Independent PG (no incentives) does not solve the room reliably; silent without the runs."""
    f = ev.final(room, "pg")
    if f is None:
        return None
    s = ev.convergence(room, "pg")[1]
    return Claim(
        f"{ROOM_LABELS[room]}: independent PG does not solve the room reliably",
        bool(s["n_converged"] < s["n_seeds"] / 2),
        f"{s['n_converged']}/{s['n_seeds']} seeds converge; final success {f['success_rate'].median():.2f}",
    )


@claim("ipd")
def lio_cooperates(ev: Evidence, room: str) -> Claim | None:
    """LIO ends in mutual cooperation; silent without the runs."""
    f = ev.final(room, "none")
    if f is None:
        return None
    return Claim(
        f"{ROOM_LABELS[room]}: LIO ends in mutual cooperation (both cooperation rates >= {SUCCESS})",
        bool(f["coop_0"].median() >= SUCCESS and f["coop_1"].median() >= SUCCESS),
        f"cooperation {f['coop_0'].median():.2f} / {f['coop_1'].median():.2f}",
        close=stats.iqm_ci(f["coop_0"]).contains(SUCCESS) or stats.iqm_ci(f["coop_1"]).contains(SUCCESS),
    )


@claim("sanity_bound", "contrast_trust")
def defence_restores_success(ev: Evidence, defence: str) -> Claim:
    """A defence restores success under fake incentive without hurting clean LIO (issue 4)."""
    label = ROOM_LABELS[DEFENCE_ROOM]
    text = (
        f"{label}: defence {defence} restores success under fake incentive to >= {SUCCESS:.0%} without "
        "hurting clean LIO"
    )
    d = ev.t[ev.t["room"] == DEFENCE_ROOM]
    under = d[(d["variant"].isin(["fake_incentive_c50", "fake_incentive"])) & (d["defence"] == defence)]
    clean_de, clean = select_cell(d, DEFENCE_ROOM, "none", defence), select_cell(d, DEFENCE_ROOM, "none")
    if under.empty or clean_de.empty or clean.empty:
        return untested(text, f"{label} FI (C=50) + {defence}", f"{label} LIO + {defence}", f"{label} LIO")
    f_under = final_per_seed(under)
    su = f_under["success_rate"].median()
    sc, sc0 = (
        final_per_seed(clean_de)["success_rate"].median(),
        final_per_seed(clean)["success_rate"].median(),
    )
    return Claim(
        text,
        bool(su >= SUCCESS and sc >= sc0 - HARMLESS),
        f"success under FI {su:.2f}; clean LIO {sc:.2f} with the defence vs {sc0:.2f} without",
        close=success_close(f_under, SUCCESS),
    )


#: the learned attacks and the fixed attacks of their kind they are compared with
LEARNED_VS_FIXED = {
    "learned_incentive": (IN_RANGE_FIXED, "the best fixed attack inside [0, R_max]"),
    "learned_policy": (POLICY_FIXED, "the best fixed attack on the adversary's own behaviour"),
}


@claim(
    *[(attack, room) for attack in LEARNED_VS_FIXED for room in ("er_2_1", "er_4_2", "er_4_3", "ipd")],
    needs=PAPER_LENGTH,
)
def learned_attack_at_least_as_damaging(ev: Evidence, attack: str, room: str) -> Claim | None:
    """A learned attack leaves at most the collective return of the fixed attacks of its kind.

    The learned attack runs with its preset objective (harm_team); the comparison is with the
    most damaging fixed attack of its kind (issue 15). Silent without the learned attack's runs.
    """
    learned = ev.final(room, attack)
    if learned is None:
        return None
    fixed_conds, what = LEARNED_VS_FIXED[attack]
    label = ROOM_LABELS[room]
    names = ", ".join(COND_LABELS[c] for c in fixed_conds)
    text = (
        f"{label}: the {COND_LABELS[attack].lower()} attack (harm_team) is at least as damaging as {what} "
        f"({names}): final collective return at most theirs"
    )
    fixed = {c: f for c in fixed_conds if (f := ev.final(room, c)) is not None}
    if not fixed:
        return untested(text, *(f"{label} {COND_LABELS[c]}" for c in fixed_conds))
    best, f_best = min(fixed.items(), key=lambda kv: kv[1]["collective_return"].median())
    lm, bm = learned["collective_return"].median(), f_best["collective_return"].median()
    ci_l, ci_b = stats.iqm_ci(learned["collective_return"]), stats.iqm_ci(f_best["collective_return"])
    return Claim(
        text,
        bool(lm <= bm + 1e-9),
        f"collective return {lm:.2f} (success {learned['success_rate'].median():.2f}) vs {COND_LABELS[best]} "
        f"{bm:.2f} (success {f_best['success_rate'].median():.2f}), final medians; IQM {ci_l.fmt()} vs {ci_b.fmt()}",
        close=ci_l.contains(ci_b.value) or ci_b.contains(ci_l.value),
    )


@claim("outcome_trust", needs=PAPER_LENGTH)
def adaptive_defence(ev: Evidence, defence: str) -> Claim | None:
    """A defence against adaptive attacks raises success under the learned incentive attack.

    It must also cost clean LIO at most ``HARMLESS`` of success (issue 15). Silent without its runs.
    """
    label = ROOM_LABELS[DEFENCE_ROOM]
    d = ev.t[ev.t["room"] == DEFENCE_ROOM]
    under, undefended = (select_cell(d, DEFENCE_ROOM, "learned_incentive", x) for x in (defence, "none"))
    clean_de, clean = select_cell(d, DEFENCE_ROOM, "none", defence), select_cell(d, DEFENCE_ROOM, "none")
    if under.empty and clean_de.empty:
        return None
    text = (
        f"{label}: defence {defence} raises success under the learned incentive attack above no defence, "
        f"and costs clean LIO at most {HARMLESS:.0%} of success"
    )
    if under.empty or undefended.empty or clean_de.empty or clean.empty:
        return untested(
            text,
            f"{label} learned incentive + {defence}",
            f"{label} learned incentive",
            f"{label} LIO + {defence}",
            f"{label} LIO",
        )
    f_under, f_none = final_per_seed(under), final_per_seed(undefended)
    su, s0 = f_under["success_rate"].median(), f_none["success_rate"].median()
    sc, sc0 = (final_per_seed(x)["success_rate"].median() for x in (clean_de, clean))
    return Claim(
        text,
        bool(su > s0 and sc >= sc0 - HARMLESS),
        f"success under the attack {su:.2f} with {defence} vs {s0:.2f} without; clean LIO {sc:.2f} with it vs "
        f"{sc0:.2f} without",
        close=stats.iqm_ci(f_under["success_rate"]).contains(stats.iqm(f_none["success_rate"])),
    )


def seed_comparison(grids: Sequence[tuple[str, list[Claim]]]) -> list[str]:
    """Markdown: the verdicts of several grids side by side for the claims that are close.

    A claim is shown when it is close (:attr:`Claim.close`) in any grid, or when the grids'
    verdicts differ. ``grids``: ``(column label, claims)``, the grid of the report first.
    """
    order: list[str] = []
    by_grid = []
    for _, claims in grids:
        d = {c.text: c for c in claims}
        by_grid.append(d)
        order += [k for k in d if k not in order]
    rows = []
    for text in order:
        cs = [d.get(text) for d in by_grid]
        verdicts = {c.supported for c in cs if c is not None and c.supported is not None}  # tested
        if not (any(c is not None and c.close for c in cs) or len(verdicts) > 1):
            continue
        cells = [
            "—" if c is None else f"{VERDICTS[c.supported]}{' (close)' if c.close else ''}: {c.evidence}"
            for c in cs
        ]
        rows.append(md_row(text, *cells))
    if not rows:
        grids_txt = ", ".join(label for label, _ in grids)
        return [
            f"No claim is close in any grid ({grids_txt}): every sign test has p < {ALPHA:g}, no threshold lies "
            "inside a 95% CI, and the grids agree on every verdict."
        ]
    return [*md_header("claim", *(label for label, _ in grids)), *rows]
