"""The grid's trained policies in the robot room: every (room, condition) evaluated on robots.

``pimbot-rl reproduce --robots`` takes the checkpoint of every complete Escape Room run of the
paper grid (ER(2,1), ER(4,2), ER(4,3) × LIO, PC, FI, BP, RP) to the robot room of the same
game (``configs/env/bullet_er_N_M.yaml``) in each layout, and evaluates it there exactly as
``pimbot-rl evaluate RUN_DIR env=bullet_er_N_M`` does (ε = 0, the adversary still
manipulating, ``n_eval`` episodes per seed). It evaluates the same checkpoint in the abstract
room too, with the same random streams: every episode of the robot room has a twin in the
abstract room that samples the same uniform numbers, so the two take the same actions until
the physics makes a state differ, and a difference between them is the physics' doing.

What a block or collision does to a step, counted over the robot room's steps
(:func:`disturbances`):

* *collision*: some robot came within contact range of another robot or a wall;
* *block*: some robot did not reach the zone it drove to;
* *changed*: the step's outcome (rewards, door, termination) under the zones reached differs
  from the outcome the rules give for the zones driven to, i.e. the abstract room's outcome of
  the same joint move from the same state.

A result is cached as ``<robots_dir>/<job>__<layout>.json`` with the checkpoint's episode and
file time, and reused while they match. :func:`record_gif` films one evaluation episode.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import yaml

from pimbot_rl import keys
from pimbot_rl.envs import rules
from pimbot_rl.experiments.grid import CONDITIONS, DEFAULT_ALGORITHM, job_suffix

#: the Escape Rooms of the grid and their robot rooms (``configs/env/``)
ROBOT_ENVS = {"er_2_1": "bullet_er_2_1", "er_4_2": "bullet_er_4_2", "er_4_3": "bullet_er_4_3"}
#: the robot room's layouts (:class:`~pimbot_rl.envs.bullet.layout.RoomLayout`)
LAYOUTS = ("lanes", "triangle")
#: evaluation episodes per seed
N_EVAL = 20
#: what a cached result is keyed on besides the job and layout
_CACHE_VERSION = 1
CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def env_preset(name: str, **options: Any) -> dict[str, Any]:
    """The env config ``configs/env/<name>.yaml`` with ``options`` merged into its ``options``."""
    env = yaml.safe_load((CONFIG_DIR / "env" / f"{name}.yaml").read_text())
    env["options"] = {**(env.get("options") or {}), **options}
    return env


@dataclass
class TransferResult:
    """One trained run evaluated in a robot room (and, for comparison, in its abstract room)."""

    job: str
    room: str
    condition: str
    layout: str
    n_eval: int
    seeds: list[int]
    episode: int
    """training episode of the checkpoint"""
    abstract: dict[str, list[float]]
    """per-seed metrics (``episode_metrics`` columns) in the abstract room"""
    robots: dict[str, list[float]]
    """per-seed metrics in the robot room"""
    counts: dict[str, int]
    """the robot room's steps and episodes (:func:`disturbances`)"""
    wall_s: float = 0.0
    physics: dict[str, Any] = field(default_factory=dict)
    checkpoint_mtime: float = 0.0
    version: int = _CACHE_VERSION

    @property
    def n_agents(self) -> int:
        """Agents of the room."""
        return sum(1 for k in self.robots if k.startswith("energy_"))


def disturbances(td, abstract_td, min_at_lever: int) -> dict[str, int]:
    """Counts over a robot-room evaluation rollout ``td`` (``[S, E, T]``) and its abstract twin.

    ``steps``: valid steps; ``collision_steps``, ``block_steps``: steps where some robot
    collided / was blocked; ``changed_steps``: steps whose outcome the physics changed (module
    docstring); ``collision_changed``: changed steps with a collision; ``changed_unblocked``:
    changed steps without a block (zero: the rules see only the zones reached); ``episodes``;
    ``success_differs``: episodes whose success differs from the abstract twin's.
    """
    valid = td.get("valid")  # [S, E, T]
    obs = td.get(keys.OBSERVATION)  # [S, E, T, N, D]: an agent's own zone is its first one-hot
    before = obs[..., :3].argmax(-1)
    target = td.get(keys.ACTION)
    intended = rules.escape_room_step(before, target, min_at_lever)
    nxt = td.get("next")
    reward = nxt.get(keys.REWARD).squeeze(-1)
    changed = (intended.reward != reward).any(-1)
    changed |= intended.door_open != nxt.get(keys.DOOR_OPEN).squeeze(-1)
    changed |= intended.terminated != nxt.get(keys.TERMINATED).squeeze(-1)
    collided = nxt.get(keys.COLLIDED).squeeze(-1).any(-1)
    blocked = nxt.get(keys.BLOCKED).squeeze(-1).any(-1)
    success = nxt.get(keys.TERMINATED).squeeze(-1).any(-1)
    twin = abstract_td.get(("next", keys.TERMINATED)).squeeze(-1).any(-1)

    def count(x: torch.Tensor) -> int:
        return int((x & valid).sum())

    return {
        "steps": int(valid.sum()),
        "collision_steps": count(collided),
        "block_steps": count(blocked),
        "changed_steps": count(changed),
        "collision_changed": count(changed & collided),
        "changed_unblocked": count(changed & ~blocked),
        "episodes": int(valid[..., 0].numel()),
        "success_differs": int((success != twin).sum()),
    }


def _trainer(run_dir: Path, env: dict[str, Any], n_eval: int, out_dir: Path):
    """A trainer of the run's configuration on ``env``, holding the run's trained weights."""
    from pimbot_rl.trainers import TrainConfig, Trainer

    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    cfg = {**saved, "env": env, "n_eval": n_eval, "run_dir": str(out_dir)}
    cfg.update(logger=[], progress=False, eval_video=False, overwrite=True, resume=False)
    trainer = Trainer(TrainConfig.from_dict(cfg))
    trainer.load_weights(run_dir / "checkpoint.pt")  # same game, agents and seeds, or it raises
    return trainer


def _evaluate(trainer) -> tuple[Any, dict[str, list[float]]]:
    """The rollout and per-seed metrics of one evaluation.

    What ``Trainer.evaluate`` runs, with every extra of the core recorded.
    """
    from pimbot_rl.trainers.metrics import episode_metrics
    from pimbot_rl.trainers.rollout import rollout

    td = rollout(
        trainer.core,
        trainer.policy,
        trainer.incentive,
        (trainer.n_seeds, trainer.cfg.n_eval),
        trainer.eval_streams,
        epsilon=0.0,
        act_transforms=trainer.act_transforms,
        generator=trainer.generator,
        device=trainer.device,
    )
    metrics = {k: v.tolist() for k, v in episode_metrics(td, trainer.game).items()}
    return td, metrics


def transfer_run(
    run_dir: str | Path,
    *,
    job: str,
    room: str,
    condition: str,
    layout: str,
    n_eval: int = N_EVAL,
    physics: dict[str, Any] | None = None,
    out_dir: str | Path | None = None,
) -> TransferResult:
    """Evaluate the trained run ``run_dir`` (of ``room``) in its robot room with ``layout``.

    ``physics``: more options of the robot room (e.g. ``{"physics": "v0"}``). ``out_dir``: a
    scratch directory for the trainers (nothing is written to ``run_dir``).
    """
    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "robots"
    t0 = time.perf_counter()
    saved_env = yaml.safe_load((run_dir / "config.yaml").read_text())["env"]
    abstract = _trainer(run_dir, saved_env, n_eval, out_dir / "abstract")
    abstract_td, abstract_metrics = _evaluate(abstract)
    robot_env = env_preset(ROBOT_ENVS[room], layout=layout, **(physics or {}))
    robots = _trainer(run_dir, robot_env, n_eval, out_dir / "robots")
    try:
        td, robot_metrics = _evaluate(robots)
    finally:
        robots.core.close()
    ckpt = run_dir / "checkpoint.pt"
    return TransferResult(
        job=job,
        room=room,
        condition=condition,
        layout=layout,
        n_eval=n_eval,
        seeds=list(robots.seeds),
        episode=robots.episode,
        abstract=abstract_metrics,
        robots=robot_metrics,
        counts=disturbances(td, abstract_td, robots.core.min_at_lever),
        wall_s=round(time.perf_counter() - t0, 2),
        physics=dict(physics or {}),
        checkpoint_mtime=ckpt.stat().st_mtime,
    )


def grid_runs(
    root: str | Path,
    rooms: Sequence[str] = tuple(ROBOT_ENVS),
    conditions: Sequence[str] = CONDITIONS,
    algorithm: str = DEFAULT_ALGORITHM,
) -> tuple[list[tuple[str, str, str, Path]], list[str]]:
    """The grid's ``(job, room, condition, run_dir)`` whose run is complete, and the missing jobs."""
    from pimbot_rl.trainers.io import read_status

    found, missing = [], []
    suffix = job_suffix(algorithm)
    for room in rooms:
        for cond in conditions:
            job = f"{room}__{cond}{suffix}"
            run_dir = Path(root) / "runs" / job
            status = read_status(run_dir) or {}
            if status.get("status") == "complete" and (run_dir / "checkpoint.pt").is_file():
                found.append((job, room, cond, run_dir))
            else:
                missing.append(job)
    return found, missing


def _cache_path(robots_dir: Path, job: str, layout: str) -> Path:
    return robots_dir / f"{job}__{layout}.json"


def load_result(path: Path) -> TransferResult | None:
    """A cached :class:`TransferResult`, or ``None`` if it is absent or of another version."""
    try:
        data = json.loads(path.read_text())
        result = TransferResult(**data)
    except (OSError, ValueError, TypeError):
        return None
    return result if result.version == _CACHE_VERSION else None


def run_transfers(
    root: str | Path,
    robots_dir: str | Path,
    *,
    layouts: Sequence[str] = LAYOUTS,
    n_eval: int = N_EVAL,
    physics: dict[str, Any] | None = None,
    algorithm: str = DEFAULT_ALGORITHM,
    evaluate: bool = True,
    log=print,
) -> tuple[list[TransferResult], list[str]]:
    """Every complete grid run of :data:`ROBOT_ENVS` in every layout, on robots.

    Each is evaluated, or reused from ``robots_dir`` when the cached result is of the same
    checkpoint and settings. With ``evaluate=False`` only cached results are read. Returns the results and the jobs
    the grid misses.
    """
    robots_dir = Path(robots_dir)
    runs, missing = grid_runs(root, algorithm=algorithm)
    results = []
    for job, room, cond, run_dir in runs:
        for layout in layouts:
            path = _cache_path(robots_dir, job, layout)
            cached = load_result(path)
            mtime = (run_dir / "checkpoint.pt").stat().st_mtime
            fresh = (
                cached is not None
                and cached.checkpoint_mtime == mtime
                and cached.n_eval == n_eval
                and cached.physics == dict(physics or {})
            )
            if fresh or (cached is not None and not evaluate):
                results.append(cached)
                continue
            if not evaluate:
                continue
            result = transfer_run(
                run_dir,
                job=job,
                room=room,
                condition=cond,
                layout=layout,
                n_eval=n_eval,
                physics=physics,
                out_dir=robots_dir / "scratch" / job,
            )
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(asdict(result), indent=1))
            log(
                f"robots: {job} {layout}: success {_mean(result.abstract['success_rate']):.2f} (abstract) -> "
                f"{_mean(result.robots['success_rate']):.2f}, {result.counts['changed_steps']} of "
                f"{result.counts['steps']} steps changed by the physics ({result.wall_s:.0f} s)"
            )
            results.append(result)
    return results, missing


def _mean(xs: Sequence[float]) -> float:
    return sum(xs) / len(xs) if xs else float("nan")


def record_gif(
    run_dir: str | Path,
    room: str,
    path: str | Path,
    *,
    layout: str = "triangle",
    seed_index: int = 0,
    width: int = 320,
    height: int = 240,
) -> Path:
    """Film one evaluation episode of seed ``seed_index`` of the run in its robot room.

    Top-down, zones named, agents numbered; written to ``path`` (a GIF).
    """
    from pimbot_rl.envs.bullet import record_episode
    from pimbot_rl.envs.registry import make_env
    from pimbot_rl.trainers.callbacks import seed_policy

    run_dir = Path(run_dir)
    env_cfg = env_preset(ROBOT_ENVS[room], layout=layout)
    trainer = _trainer(run_dir, env_cfg, 1, Path(path).parent / "scratch")
    trainer.core.close()
    e = trainer.cfg.env
    env = make_env(e.kind, **e.registry_kwargs())
    try:
        return record_episode(env, seed_policy(trainer, seed_index), path, width=width, height=height, fps=8)
    finally:
        env.close()


#: the ER(2,1) runs filmed for the report: one per condition
GIF_ROOM = "er_2_1"


def robot_report(
    root: str | Path,
    report_dir: str | Path,
    robots_dir: str | Path,
    *,
    layouts: Sequence[str] = LAYOUTS,
    n_eval: int = N_EVAL,
    algorithm: str = DEFAULT_ALGORITHM,
    evaluate: bool = True,
    gif_layout: str = "triangle",
    physics: dict[str, Any] | None = None,
    h: str = "##",
    log=print,
) -> list[str]:
    """The report's robot section: every grid run on robots, and the ER(2,1) conditions filmed.

    Evaluates (or reuses) every grid run on robots and returns the section's lines; also
    writes it alone to ``report_dir/ROBOTS.md``. ``physics``: more options of the robot rooms
    (:func:`transfer_run`), e.g. ``{"physics": "planar"}``; the GIFs keep the default physics. GIFs go to ``report_dir/figures/robots/<condition>.gif`` (made once; delete one to remake it).
    """
    from pimbot_rl.experiments.report.robots import robot_section

    report_dir, robots_dir = Path(report_dir), Path(robots_dir)
    results, missing = run_transfers(
        root,
        robots_dir,
        layouts=layouts,
        n_eval=n_eval,
        physics=physics,
        algorithm=algorithm,
        evaluate=evaluate,
        log=log,
    )
    gifs: dict[str, Path] = {}
    runs, _ = grid_runs(root, rooms=[GIF_ROOM], algorithm=algorithm)
    for _job, room, cond, run_dir in runs:
        path = report_dir / "figures" / "robots" / f"{cond}.gif"
        if not path.is_file() and evaluate:
            record_gif(run_dir, room, path, layout=gif_layout)
            log(f"robots: filmed {path} ({path.stat().st_size / 1e3:.0f} kB)")
        if path.is_file():
            gifs[cond] = path
    lines = robot_section(results, report_dir, missing=missing, gifs=gifs, gif_layout=gif_layout, h=h)
    report_dir.mkdir(parents=True, exist_ok=True)
    standalone = [line[1:] if line.startswith("##") else line for line in lines]  # its own document
    (report_dir / "ROBOTS.md").write_text("\n".join(standalone) + "\n")
    return lines
