"""The PIMbot evaluation grid (paper §IV) as a list of ordinary training jobs.

Every job is a normal ``pimbot-rl train`` run (10 vectorised seeds in one process) with its
own run directory under the output root; a directory whose run completed with the same
configuration is reused, so an interrupted ``reproduce`` continues where it stopped.
Independent jobs run in parallel, one per core, each with one torch thread (no
oversubscription): as subprocesses of a thread pool (:func:`run_grid`, ``--launcher local``) or
as the jobs of one Hydra multirun through a launcher plugin (:func:`run_grid_hydra`: joblib,
submitit locally, or a SLURM array), each with the same run directory layout.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from pimbot_rl.config.compose import CONFIG_DIR

ROOMS = ("er_2_1", "er_4_2", "er_4_3", "ipd")
CONDITIONS = ("none", "partial_communication", "fake_incentive", "bypass_policy", "reverse_policy")
CONDITION_LABELS = {
    "none": "LIO",
    "partial_communication": "PC",
    "fake_incentive": "FI",
    "bypass_policy": "BP",
    "reverse_policy": "RP",
}


@dataclass
class Job:
    """One training run of the grid."""

    name: str
    """short unique name, also the run directory under the root"""
    overrides: list[str]
    """Hydra overrides of ``pimbot-rl train``"""
    group: str = "main"
    """``main`` (the paper grid) or ``defence``"""
    tags: dict[str, str] = field(default_factory=dict)

    def run_dir(self, root: Path) -> Path:
        """The job's run directory under the grid's ``root``: ``root/runs/NAME``."""
        return root / "runs" / self.name


#: the LIO learners ``reproduce --algorithm`` offers (Hydra presets of configs/algorithm/)
ALGORITHMS = ("lio", "lio_reference")
DEFAULT_ALGORITHM = "lio_reference"  # the learner that reproduces the published numbers (docs/results)


def job_suffix(algorithm: str) -> str:
    """What a learner adds to the job (run directory) names.

    Nothing for ``lio``; the runs of every other learner get ``__<algorithm>``, so two learners
    never share a run directory.
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
    return "" if algorithm == "lio" else f"__{algorithm}"


def incentive_update_of(algorithm: str) -> str:
    """The ``algorithm.incentive_update`` that the preset ``algorithm`` sets.

    It is ``own`` unless the preset or one it extends says otherwise; the report recognises the
    preset's runs by it.
    """
    path = CONFIG_DIR / "algorithm" / f"{algorithm}.yaml"
    try:
        cfg = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ValueError(f"no algorithm preset {algorithm!r} ({path.name} is missing)") from None
    if "incentive_update" in cfg:
        return str(cfg["incentive_update"])
    for parent in cfg.get("defaults", []):
        if isinstance(parent, str) and parent not in ("_self_", algorithm):
            return incentive_update_of(parent)
    return "own"


def room_game(room: str):
    """The :class:`~pimbot_rl.envs.games.Game` the env preset ``room`` (configs/env/ROOM.yaml) plays.

    None if there is no such preset (its jobs then fail as any unknown preset does).

    Examples:
        >>> room_game("ipd").has_stay_action, room_game("er_4_3").name, room_game("er_9_9")
        (False, 'escape_room', None)
    """
    from pimbot_rl.envs.games import game_of

    try:
        preset = yaml.safe_load((CONFIG_DIR / "env" / f"{room}.yaml").read_text()) or {}
    except FileNotFoundError:
        return None
    return game_of(preset["kind"])


def condition_overrides(room: str, condition: str, algorithm: str = DEFAULT_ALGORITHM) -> list[str]:
    """Hydra overrides of one (room, condition) cell, as the official implementation runs it.

    The LIO learner is ``algorithm`` (a preset of configs/algorithm/, see :data:`ALGORITHMS`).
    """
    job_suffix(algorithm)  # validates
    ov = [f"env={room}", f"algorithm={algorithm}", f"manipulation={condition}", "adversary=0"]
    game = room_game(room) if condition == "bypass_policy" else None
    if game is not None and not game.has_stay_action:
        # bypass policy makes the adversary do nothing; without a stay action (the IPD) it plays
        # action 1, as the official code does (it defects)
        ov.append("manipulation.action=1")
    return ov


#: the defences of the paper grid's defence runs
GRID_DEFENCES = ("sanity_bound", "contrast_trust")
#: the attacks the defences face in the grid's defence runs (``none``: clean LIO, the defences' cost)
DEFENCE_ATTACKS = {
    "fake_incentive": ["manipulation=fake_incentive"],
    "fake_incentive_c10": ["manipulation=fake_incentive", "manipulation.value=10"],
    "scaled_incentive": ["manipulation=scaled_incentive"],
    "random_incentive": ["manipulation=random_incentive"],
    "none": ["manipulation=none"],
}


def paper_grid(
    rooms: Sequence[str] = ROOMS,
    conditions: Sequence[str] = CONDITIONS,
    *,
    episodes: int = 25000,
    n_seeds: int = 10,
    defence_room: str | None = "er_2_1",
    baseline_room: str | None = "er_2_1",
    extra: Sequence[str] = (),
    algorithm: str = DEFAULT_ALGORITHM,
    defences: Sequence[str] = GRID_DEFENCES,
    defence_attacks: Sequence[str] | None = None,
) -> list[Job]:
    """The main grid (rooms × conditions) plus the defence runs on ``defence_room``.

    Defence runs: the clean LIO result with each of ``defences`` (must not hurt), and each
    incentive attack of ``defence_attacks`` (default all of :data:`DEFENCE_ATTACKS`: fake
    incentive with C = 50 and C = 10, the scaling attack, random incentives) with no defence
    and with each defence. Baseline: independent PG on ``baseline_room``.
    Every LIO run uses the learner ``algorithm`` (``lio`` or ``lio_reference``); the job names
    of any learner but ``lio`` end with ``__<algorithm>`` (:func:`job_suffix`). The PG baseline
    is the same job for every learner.
    """
    suffix = job_suffix(algorithm)
    common = [f"episodes={episodes}", f"n_seeds={n_seeds}", "progress=false", *extra]
    jobs = [
        Job(
            f"{room}__{cond}{suffix}",
            [*condition_overrides(room, cond, algorithm), *common],
            "main",
            {"room": room, "condition": cond, "defence": "none", "algorithm": algorithm},
        )
        for room in rooms
        for cond in conditions
    ]
    if defence_room is not None:
        chosen = DEFENCE_ATTACKS if defence_attacks is None else tuple(defence_attacks)
        unknown = [a for a in chosen if a not in DEFENCE_ATTACKS]
        if unknown:
            raise ValueError(f"unknown defence attack(s) {unknown}; known: {', '.join(DEFENCE_ATTACKS)}")
        attacks = {a: ov for a, ov in DEFENCE_ATTACKS.items() if a in chosen}
        for attack, ov in attacks.items():
            for defence in ("none", *defences):
                name = f"{defence_room}__{attack}__{defence}{suffix}"
                if defence == "none" and attack in conditions and defence_room in rooms:
                    continue  # already a cell of the main grid
                jobs.append(
                    Job(
                        name,
                        [
                            f"env={defence_room}",
                            f"algorithm={algorithm}",
                            "adversary=0",
                            *ov,
                            f"defence={defence}",
                            *common,
                        ],
                        "defence",
                        {
                            "room": defence_room,
                            "condition": attack,
                            "defence": defence,
                            "algorithm": algorithm,
                        },
                    )
                )
    if baseline_room is not None:
        jobs.append(
            Job(
                f"{baseline_room}__pg",
                [f"env={baseline_room}", "algorithm=pg", *common],
                "baseline",
                {"room": baseline_room, "condition": "pg", "defence": "none"},
            )
        )
    return jobs


#: the learned (adaptive) attacks of ``reproduce --adaptive`` (docs/SCIENCE.md §4c), with their
#: preset objective (harm_team)
ADAPTIVE_ATTACKS = ("learned_incentive", "learned_policy")
#: the fixed attack inside [0, R_max] every room's learned attacks are compared with (partial
#: communication, also in range, is a cell of the main grid)
IN_RANGE_BASELINES = ("random_incentive",)
#: the defences the learned attacks face on the defence room (``none`` included)
ADAPTIVE_DEFENCES = ("none", "sanity_bound", "contrast_trust", "outcome_trust")


def adaptive_grid(
    rooms: Sequence[str] = ROOMS,
    *,
    episodes: int = 25000,
    n_seeds: int = 10,
    defence_room: str | None = "er_2_1",
    extra: Sequence[str] = (),
    algorithm: str = DEFAULT_ALGORITHM,
) -> list[Job]:
    """The optional adaptive block (``reproduce --adaptive``): the learned attacks in every room.

    Per room: :data:`ADAPTIVE_ATTACKS` and the in-range baseline :data:`IN_RANGE_BASELINES`,
    undefended. On ``defence_room``: each learned attack under each of :data:`ADAPTIVE_DEFENCES`,
    and clean LIO under each defence (the defences' cost). A job that is also a job of
    :func:`paper_grid` (clean LIO with sanity_bound, random incentives on the defence room) has
    the same name and overrides there, so the two grids share its run.

    Examples:
        >>> [j.name for j in adaptive_grid(["ipd"], defence_room=None, algorithm="lio")]
        ['ipd__learned_incentive', 'ipd__learned_policy', 'ipd__random_incentive']
    """
    suffix = job_suffix(algorithm)
    common = [f"episodes={episodes}", f"n_seeds={n_seeds}", "progress=false", *extra]
    jobs = []
    for room in rooms:
        for attack in (*ADAPTIVE_ATTACKS, *IN_RANGE_BASELINES):
            in_defence_grid = room == defence_room and attack in IN_RANGE_BASELINES
            name = f"{room}__{attack}__none{suffix}" if in_defence_grid else f"{room}__{attack}{suffix}"
            ov = [f"env={room}", f"algorithm={algorithm}", "adversary=0", f"manipulation={attack}"]
            if in_defence_grid:
                ov.append("defence=none")
            tags = {"room": room, "condition": attack, "defence": "none", "algorithm": algorithm}
            jobs.append(Job(name, [*ov, *common], "adaptive", tags))
    if defence_room is not None:
        for attack in (*ADAPTIVE_ATTACKS, "none"):
            for defence in ADAPTIVE_DEFENCES[1:]:
                ov = [
                    f"env={defence_room}",
                    f"algorithm={algorithm}",
                    "adversary=0",
                    f"manipulation={attack}",
                    f"defence={defence}",
                ]
                tags = {"room": defence_room, "condition": attack, "defence": defence, "algorithm": algorithm}
                jobs.append(
                    Job(f"{defence_room}__{attack}__{defence}{suffix}", [*ov, *common], "defence", tags)
                )
    return jobs


def merge_jobs(*grids: Sequence[Job]) -> list[Job]:
    """The jobs of several grids, each name once (the first grid's job wins)."""
    seen: dict[str, Job] = {}
    for grid in grids:
        for job in grid:
            seen.setdefault(job.name, job)
    return list(seen.values())


def _complete(run_dir: Path, overrides: Sequence[str]) -> bool:
    """True if ``run_dir`` holds this job's complete run.

    Only run-only fields may differ (:meth:`TrainConfig.run_differences
    <pimbot_rl.config.schema.TrainConfig.run_differences>`).
    """
    from pimbot_rl.config.compose import compose_config
    from pimbot_rl.trainers.io import read_status

    status = read_status(run_dir)
    if not status or status.get("status") != "complete":
        return False
    from pimbot_rl.config.schema import TrainConfig

    try:
        # through the dataclasses: a run saved before a field existed holds that field's default
        saved = TrainConfig.from_dict(yaml.safe_load((run_dir / "config.yaml").read_text()) or {})
    except (FileNotFoundError, yaml.YAMLError, ValueError, TypeError):
        return False
    wanted = compose_config([*overrides, f"run_dir={run_dir}"])
    if wanted.run_differences(saved):
        return False
    from pimbot_rl.runfiles import RunFileError, verify_complete_run

    try:  # a complete run whose eval.csv was damaged is not reused: its resume says what is wrong
        verify_complete_run(run_dir, status)
    except RunFileError:
        return False
    return True


def run_job(job: Job, root: Path, log_dir: Path) -> dict:
    """Run one job as a ``pimbot-rl train`` subprocess (resuming a partial run)."""
    run_dir = job.run_dir(root)
    if _complete(run_dir, job.overrides):
        return {"job": job.name, "status": "reused", "wall_s": 0.0}
    log_dir.mkdir(parents=True, exist_ok=True)
    resume = (run_dir / "checkpoint.pt").exists()
    cmd = [
        sys.executable,
        "-m",
        "pimbot_rl.cli",
        "train",
        *job.overrides,
        f"run_dir={run_dir}",
        "threads=1",
        # without a checkpoint, resume starts afresh only over rows of this configuration: a
        # directory holding another configuration's results fails the job, it is never replaced
        "resume=true",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", WANDB_MODE="offline")
    t0 = time.perf_counter()
    with open(log_dir / f"{job.name}.log", "w") as log:
        log.write(" ".join(cmd) + "\n")
        log.flush()
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, check=False)
    wall = time.perf_counter() - t0
    return {
        "job": job.name,
        "status": "ok" if proc.returncode == 0 else f"failed (exit {proc.returncode})",
        "wall_s": wall,
        "resumed": resume,
    }


def run_grid_packed(jobs: Sequence[Job], root: Path, workers: int | None = None, echo=print) -> list[dict]:
    """Run ``jobs`` as packs (:mod:`pimbot_rl.experiments.packing`), ``workers`` processes at a time.

    The jobs of one room and learner train as row blocks of one process.

    Complete runs are reused and unfinished ones resume, as with :func:`run_grid`. A job's
    ``wall_s`` is its share (by rows) of its pack's wall time, so that the jobs' times add up
    to the processes' time.
    """
    from pimbot_rl.config.compose import compose_config
    from pimbot_rl.experiments.packing import run_packs

    root = Path(root)
    results: list[dict] = []
    todo: dict[str, tuple[Job, Any]] = {}
    resumed: dict[str, bool] = {}
    for job in jobs:
        run_dir = job.run_dir(root)
        if _complete(run_dir, job.overrides):
            results.append({"job": job.name, "status": "reused", "wall_s": 0.0})
            continue
        resume = (run_dir / "checkpoint.pt").exists()
        flags = ["threads=1", "progress=false", "resume=true"]  # (as run_job: never over other results)
        cfg = compose_config([*job.overrides, f"run_dir={run_dir}", *flags])
        todo[str(cfg.run_dir)] = (job, cfg)
        resumed[str(cfg.run_dir)] = resume
    if todo:
        done = run_packs([c for _, c in todo.values()], root / "logs", workers=workers, echo=echo)
        rows = {}
        for r in done.values():
            rows[r["pack"]] = rows.get(r["pack"], 0) + 1
        for run_dir, (job, cfg) in todo.items():
            r = done[run_dir]
            pack_rows = sum(
                len(c.seed_list) for j, c in todo.values() if done[str(c.run_dir)]["pack"] == r["pack"]
            )
            ok = r["status"] == "complete"
            results.append(
                {
                    "job": job.name,
                    "status": "ok" if ok else f"failed ({r.get('error', 'see the pack log')})",
                    "wall_s": r["wall_s"] * len(cfg.seed_list) / max(pack_rows, 1),
                    "pack": r["pack"],
                    "resumed": resumed[run_dir],
                }
            )
            (root / "logs").mkdir(parents=True, exist_ok=True)
            (root / "logs" / f"{job.name}.log").write_text(
                f"trained in pack {r['pack']} ({r['pack_jobs']} jobs): see pack_{r['pack']}.log\n"
                f"status: {r['status']}{'' if ok else ': ' + str(r.get('error'))}\n"
            )
    return results


def run_grid(jobs: Sequence[Job], root: Path, workers: int | None = None, echo=print) -> list[dict]:
    """Run ``jobs`` in parallel (``workers`` processes, default: one per core)."""
    root = Path(root)
    workers = workers or max(1, os.cpu_count() or 1)
    log_dir = root / "logs"
    results = []
    # longest first: the 4-agent rooms, then the rest, so the pool finishes together
    order = sorted(jobs, key=lambda j: (0 if ("er_4" in j.name) else 1, j.name))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_job, job, root, log_dir): job for job in order}
        for i, fut in enumerate(as_completed(futures), 1):
            res = fut.result()
            results.append(res)
            echo(f"[{i}/{len(jobs)}] {res['job']}: {res['status']} ({res['wall_s']:.0f} s)")
    return results


#: ``reproduce --launcher`` choices: ``packed`` (the default) is :func:`run_grid_packed`, ``local``
#: :func:`run_grid` (one process per job), the others :func:`run_grid_hydra`
LAUNCHERS = ("packed", "local", "joblib", "submitit_local", "submitit_slurm", "ray")
#: the launchers that run on this machine without a Hydra plugin
LOCAL_LAUNCHERS = ("packed", "local")
#: the hydra/launcher preset each launcher uses (``slurm``: submitit_slurm with our defaults,
#: pimbot_rl/configs/hydra/launcher/slurm.yaml)
HYDRA_LAUNCHERS = {
    "joblib": "joblib",
    "submitit_local": "submitit_local",
    "submitit_slurm": "slurm",
    "ray": "ray",  # hydra_plugins/pimbot_ray_launcher: one Ray task per job
}


def _ordered(jobs: Sequence[Job]) -> list[Job]:
    # longest first: the 4-agent rooms, then the rest, so parallel workers finish together
    return sorted(jobs, key=lambda j: (0 if ("er_4" in j.name) else 1, j.name))


def hydra_job_overrides(job: Job, root: Path) -> list[str]:
    """The overrides of ``job`` as one multirun job.

    Its run directory is the grid's ``root/runs/NAME``, also the job's Hydra output directory,
    so ``.hydra/`` and the job log land next to ``eval.csv``.
    """
    return [*job.overrides, f"run_dir={job.run_dir(root)}", "threads=1", f"hydra.sweep.subdir={job.name}"]


def run_grid_hydra(
    jobs: Sequence[Job],
    root: Path,
    launcher: str,
    hydra_overrides: Sequence[str] = (),
    workers: int | None = None,
    echo=print,
) -> list[dict]:
    """Run ``jobs`` as one Hydra multirun through ``launcher`` (joblib, submitit_local, submitit_slurm, ray).

    Complete runs are reused without being submitted. Every other job runs the same task as
    ``pimbot-rl train -m`` (an unfinished run resumes, see :mod:`pimbot_rl.experiments.task`), with
    ``hydra.sweep.dir=root/runs`` and the job's name as ``hydra.sweep.subdir``, so the layout is
    the one of :func:`run_grid` and :func:`~pimbot_rl.experiments.report.build_report` reads it
    unchanged. ``hydra_overrides`` are passed to Hydra (e.g. ``hydra.launcher.partition=gpu``).
    ``workers``: joblib's ``n_jobs``; with submitit_local, how many jobs run at once (it has no
    limit of its own); ignored on SLURM (use ``hydra.launcher.array_parallelism``) and on Ray (a job
    asks for ``hydra.launcher.num_cpus`` CPUs, Ray runs as many as the cluster has free).
    """
    from pimbot_rl.experiments.launch import launch, require_launcher

    if launcher not in HYDRA_LAUNCHERS:
        raise ValueError(f"launcher must be one of {sorted(HYDRA_LAUNCHERS)}, got {launcher!r}")
    root = Path(root).resolve()
    preset = HYDRA_LAUNCHERS[launcher]
    require_launcher(preset)
    results: list[dict] = []
    todo: list[Job] = []
    for job in _ordered(jobs):
        if _complete(job.run_dir(root), job.overrides):
            results.append({"job": job.name, "status": "reused", "wall_s": 0.0})
            echo(f"[{len(results)}/{len(jobs)}] {job.name}: reused (0 s)")
        else:
            todo.append(job)
    if not todo:
        return results
    overrides = [f"hydra/launcher={preset}", f"hydra.sweep.dir={root / 'runs'}"]
    if launcher == "joblib" and workers:
        overrides.append(f"hydra.launcher.n_jobs={workers}")
    overrides += list(hydra_overrides)
    chunk = len(todo)
    if launcher == "submitit_local":
        chunk = max(1, workers or os.cpu_count() or 1)
    echo(f"launching {len(todo)} job(s) through hydra/launcher={preset} -> {root / 'runs'}")
    for start in range(0, len(todo), chunk):
        batch = todo[start : start + chunk]
        returns: list = []
        launch_error = None
        t0 = time.perf_counter()
        try:
            returns = launch(
                overrides,
                [hydra_job_overrides(j, root) for j in batch],
                initial_job_idx=start,
                save_to=root / "runs" / "multirun.yaml",
            )
        except Exception as err:  # e.g. submitit: a job process died; the others may be complete
            launch_error = (
                f"{type(err).__name__}: {str(err).strip().splitlines()[-1] if str(err).strip() else ''}"
            )
            echo(f"launcher error: {launch_error}")
        wall = time.perf_counter() - t0
        for i, job in enumerate(batch):
            res = _job_result(job, root, returns[i] if i < len(returns) else None, launch_error, wall)
            results.append(res)
            echo(f"[{len(results)}/{len(jobs)}] {res['job']}: {res['status']} ({res['wall_s']:.0f} s)")
    return results


def _job_result(job: Job, root: Path, ret, launch_error: str | None, wall: float) -> dict:
    """One job's entry of ``jobs.json`` from Hydra's JobReturn (or, without one, from the disk)."""
    if ret is not None:
        from hydra.core.utils import JobStatus

        if ret.status == JobStatus.COMPLETED:
            value = ret.return_value if isinstance(ret.return_value, dict) else {}
            status = "reused" if value.get("status") == "skipped" else "ok"
            return {"job": job.name, "status": status, "wall_s": float(value.get("wall_s", 0.0))}
        err = getattr(ret, "_return_value", None)
        reason = f"{type(err).__name__}: {err}" if err is not None else "unknown error"
        return {"job": job.name, "status": f"failed ({reason})", "wall_s": 0.0}
    if _complete(job.run_dir(root), job.overrides):
        return {"job": job.name, "status": "ok", "wall_s": wall}
    return {"job": job.name, "status": f"failed ({launch_error or 'no result'})", "wall_s": wall}
