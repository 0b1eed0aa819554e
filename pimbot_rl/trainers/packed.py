"""Condition groups as a batch dimension: several jobs of one room in one trainer.

Seeds are already a batch dimension: the cost of an iteration is per torch call, not per
row. A :class:`PackedTrainer` adds *condition groups* to the same dimension. It trains the
jobs of a grid or a sweep that share one room, one learner and one set of network shapes
(everything but their condition, their seeds, their numeric hyperparameters and, in a game
with a lever, the room's M: :func:`pack_key`) as consecutive row blocks of one batch:

* every row plays its own job's room: jobs of ER(N, M) with different M (ER(4,2) and ER(4,3))
  share the batch, each room with its job's M
  (:meth:`~pimbot_rl.envs.EscapeRoomCore.set_room_min_at_lever`);
* every job keeps its own seeds, manipulation, defence and adversary. Its transforms are
  built exactly as for the job alone and wrapped in a
  :class:`~pimbot_rl.transforms.groups.RowGroup` that applies them to the job's rows only;
* every job keeps its own learning rates, cost and entropy coefficients, ``r_max`` and ε
  schedule (:data:`PACKED_ALGORITHM_FIELDS`): where the jobs of a pack agree on one, the
  learner uses it as a float, exactly as alone; where they differ, as a per-row tensor
  (:mod:`pimbot_rl.modules.rows`), and the Adams become
  :class:`~pimbot_rl.objectives.optim.RowAdam` (torch Adam's state layout);
* every row draws from its own seed's stream and initialises from its own seed, and the
  losses, Adam and the lookahead are row-wise, so a job trains the same run packed as alone
  (to the float rounding by which rows of different batch sizes differ, tested);
* every job keeps its own run directory (``config.yaml``, ``meta.json``, ``status.json``,
  ``eval.csv``, ``checkpoint.pt``), in the layout of a run alone: a packed job's checkpoint
  resumes alone and an alone job's checkpoint resumes packed, and kill -9, resume and
  aggregation work per job as they do for a run alone.

Jobs that cannot pack (random start positions share one generator; a video is per run) have
a key of their own. A job whose rows turn NaN fails alone: :func:`train_packed` records it
as failed and retrains the others from their last checkpoints (bit-identical resumes).

Examples:
    >>> import tempfile
    >>> from pimbot_rl.trainers import TrainConfig
    >>> root = tempfile.mkdtemp()
    >>> cfgs = [TrainConfig(n_seeds=2, episodes=20, eval_every=10, n_eval=2, progress=False,
    ...                     logger=[], manipulation={"name": m}, run_dir=f"{root}/{m}")
    ...         for m in ("none", "fake_incentive")]
    >>> results = PackedTrainer(cfgs).train()
    >>> [r["episode"] for r in results], [len(r["final"]["success_rate"]) for r in results]
    ([20, 20], [2, 2])
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import torch

from pimbot_rl.config.schema import RUN_ONLY_FIELDS, ConfigError, TrainConfig, config_differences
from pimbot_rl.trainers import checkpoint as checkpoint_api
from pimbot_rl.trainers import faults, nonfinite
from pimbot_rl.trainers import io as rio
from pimbot_rl.trainers.build import (
    ROW_ALGORITHM_FIELDS,
    build_callbacks,
    build_core,
    build_run_transforms,
)
from pimbot_rl.trainers.callbacks import Callback
from pimbot_rl.trainers.errors import NonFiniteError, RunDirExistsError
from pimbot_rl.trainers.run_dir import PENDING_CHECKPOINT, locked, open_run, settle_pending_checkpoints
from pimbot_rl.trainers.trainer import EVAL_SALT, Trainer
from pimbot_rl.transforms.groups import RowGroup

log = logging.getLogger("pimbot_rl")

#: the fields in which the jobs of one pack may differ (besides the run-only fields and
#: :data:`PACKED_ALGORITHM_FIELDS`)
PACKED_FIELDS = ("manipulation", "defence", "adversary", "seed", "n_seeds", "seeds")

#: the ``env`` fields in which the jobs of one pack may differ when the game has a lever: the
#: rooms of one batch may each have their own M (ER(4,2) and ER(4,3) jobs pack:
#: :meth:`~pimbot_rl.envs.EscapeRoomCore.set_room_min_at_lever`), and ``name`` is only the
#: preset's label. Every other env field (N, T, the options, ...) splits packs
PACKED_ROOM_FIELDS = ("name", "min_at_lever")

#: the ``algorithm`` fields in which the jobs of one pack may differ: numeric hyperparameters
#: the learner takes per row. Every other algorithm field splits packs, the incentive update
#: rule (``incentive_update``, ``lio`` vs ``lio_reference``) included: it is another code path,
#: not another number; so do ``name``, ``gamma``, the hidden sizes, ``lookahead_mode`` and the rest
PACKED_ALGORITHM_FIELDS = ROW_ALGORITHM_FIELDS


def unpackable_reason(cfg: TrainConfig) -> str | None:
    """Why ``cfg`` must train alone (None if it can join a pack)."""
    if cfg.env.randomize:
        return "env.randomize=true draws every room's start from one shared generator"
    if cfg.eval_video:
        return "eval_video films one run's seed"
    if cfg.init_from is not None:
        return "init_from loads the weights of one run"
    return None


def pack_key(cfg: TrainConfig) -> str:
    """Jobs with equal keys can train in one process (a string; equal = same pack).

    Everything but :data:`PACKED_FIELDS`, ``algorithm.`` :data:`PACKED_ALGORITHM_FIELDS`,
    ``env.`` :data:`PACKED_ROOM_FIELDS` (in a game with a lever) and the run-only fields must
    agree (the rest of the room, the episodes, ``gamma``, the algorithm and its
    incentive update rule, the network sizes, ...); a job that :func:`unpackable_reason`
    refuses gets a key of its own (its run directory).

    Examples:
        >>> from pimbot_rl.config.schema import AlgorithmConfig
        >>> a = TrainConfig(manipulation={"name": "fake_incentive"}, run_dir="a")
        >>> b = TrainConfig(manipulation={"name": "none"}, seed=5, run_dir="b")
        >>> pack_key(a) == pack_key(b), pack_key(a) == pack_key(TrainConfig(episodes=10, run_dir="c"))
        (True, False)
        >>> lr = TrainConfig(algorithm=AlgorithmConfig(lr_actor=1e-3, r_max=3.0), run_dir="d")
        >>> gamma = TrainConfig(algorithm=AlgorithmConfig(gamma=0.9), run_dir="e")
        >>> pack_key(a) == pack_key(lr), pack_key(a) == pack_key(gamma)
        (True, False)
    """
    cfg = cfg.validate()
    d = _packed_view(cfg)
    if unpackable_reason(cfg):
        d["_alone"] = str(Path(cfg.run_dir).absolute())
    return json.dumps(d, sort_keys=True, default=str)


def pack_differences(a: TrainConfig, b: TrainConfig) -> list[str]:
    """The flattened fields that keep ``a`` and ``b`` out of one pack."""
    da, db = _packed_view(a), _packed_view(b)
    return config_differences(da, db, ignore=())


def _packed_view(cfg: TrainConfig) -> dict[str, Any]:
    """``cfg`` without the fields in which the jobs of one pack may differ."""
    d = cfg.to_dict()
    for k in (*RUN_ONLY_FIELDS, *PACKED_FIELDS):
        d.pop(k, None)
    env = d.get("env")
    if isinstance(env, dict) and cfg.env.game_info.has_lever:
        for k in PACKED_ROOM_FIELDS:
            env.pop(k, None)
    algorithm = d.get("algorithm")
    if isinstance(algorithm, dict):
        for k in PACKED_ALGORITHM_FIELDS:
            algorithm.pop(k, None)
    return d


def group_jobs(cfgs: Sequence[TrainConfig]) -> list[list[int]]:
    """Indices of ``cfgs`` grouped into packs (first-seen order, stable within a pack)."""
    packs: dict[str, list[int]] = {}
    for i, c in enumerate(cfgs):
        packs.setdefault(pack_key(c), []).append(i)
    return list(packs.values())


class PackedJob:
    """One job of a pack: its config, its rows, its own transforms, outputs and callbacks.

    It stands in for the trainer towards the job's callbacks (loggers read ``cfg``,
    ``run_dir``, ``episode`` and ``last_eval``).
    """

    def __init__(self, pack: PackedTrainer, cfg: TrainConfig, start: int, transforms: tuple[list, list]):
        self.pack = pack
        self.cfg = cfg
        self.seeds = cfg.seed_list
        self.n_seeds = len(self.seeds)
        self.start, self.stop = start, start + self.n_seeds
        self.act_transforms, self.learn_transforms = transforms
        #: act-time then learn-time, the order of a checkpoint's transform states
        self.transforms = [*self.act_transforms, *self.learn_transforms]
        self.run_dir = Path(cfg.run_dir)
        # the job's own start-state generator (never drawn from: packed rooms never randomise),
        # so that its checkpoint is the one it would write alone
        self.generator = torch.Generator(device=pack.device).manual_seed(self.seeds[0] & 0x7FFFFFFF)
        self.callbacks: list[Callback] = build_callbacks(
            dataclasses.replace(cfg, progress=False, eval_video=False)
        )
        self.last_eval: dict[str, float] = {}
        self.final_metrics: dict[str, list[float]] = {}
        self.last_checkpoint_episode: int | None = None
        self.csv: rio.EvalCSV | None = None
        self.resume_state: dict[str, Any] | None = None

    @property
    def rows(self) -> slice:
        """The job's rows of the pack's batch."""
        return slice(self.start, self.stop)

    @property
    def episode(self) -> int:
        """The pack's episode (every job of a pack is at the same one)."""
        return self.pack.episode

    def __repr__(self) -> str:
        return f"PackedJob({self.run_dir}, rows {self.start}:{self.stop})"


class PackedJobsFailed(RuntimeError):
    """Some jobs of a pack failed (``failed``: their run dirs); ``others`` can resume without them.

    ``reasons`` maps a failed job's run dir (a string) to its own one-line reason, where it has one.
    """

    def __init__(
        self, message: str, failed: list[Path], others: list[Path], reasons: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.failed, self.others = failed, others
        self.reasons = dict(reasons or {})


class PackedJobsApart(ValueError):
    """The jobs of a pack would resume from different episodes (``episodes``: run dir -> episode).

    Two-phase pack checkpoints never leave jobs so; jobs resumed apart by hand, or packed anew,
    can. :func:`train_packed` then trains the jobs of each episode as a pack of their own.
    """

    def __init__(self, message: str, episodes: dict[str, int]) -> None:
        super().__init__(message)
        self.episodes = dict(episodes)


class PackedTrainer(Trainer):
    """Train the jobs ``cfgs`` (one pack, see :func:`pack_key`) as row blocks of one batch.

    Args:
        cfgs: the jobs' configs, each with its own ``run_dir``; they may differ only in
            :data:`PACKED_FIELDS`, ``algorithm.`` :data:`PACKED_ALGORITHM_FIELDS` and the
            run-only fields.
        callbacks: extra callbacks of the pack (they see the whole batch).

    ``train()`` returns one summary per job, in order (the summary of :meth:`Trainer.train`).
    """

    def __init__(self, cfgs: Sequence[TrainConfig], callbacks: Sequence[Callback] = ()) -> None:
        cfgs = [c.validate() for c in cfgs]
        if not cfgs:
            raise ValueError("PackedTrainer needs at least one job")
        for c in cfgs:
            why = unpackable_reason(c)
            if why and len(cfgs) > 1:
                raise ValueError(f"{c.run_dir} cannot train in a pack: {why}")
            diff = pack_differences(cfgs[0], c)
            if diff:
                raise ValueError(
                    f"{c.run_dir} cannot join the pack of {cfgs[0].run_dir}: they differ in "
                    f"{', '.join(diff)} (a pack shares everything but {', '.join(PACKED_FIELDS)}, "
                    f"algorithm.{{{','.join(PACKED_ALGORITHM_FIELDS)}}}, "
                    f"env.{{{','.join(PACKED_ROOM_FIELDS)}}} in a game with a lever, and the "
                    "run-only fields)"
                )
        dirs = [str(Path(c.run_dir).absolute()) for c in cfgs]
        dup = sorted({d for d in dirs if dirs.count(d) > 1})
        if dup:
            raise ValueError(f"two jobs of a pack share the run_dir {dup[0]}")
        first = cfgs[0]
        engine = dataclasses.replace(
            first,
            manipulation={"name": "none"},
            defence={"name": "none"},
            adversary=0,
            logger=[],
            eval_video=False,
            seeds=None,
        )
        core = build_core(engine)
        n_rows = sum(len(c.seed_list) for c in cfgs)
        self.device = torch.device(first.device)
        self.episode = 0
        self.jobs: list[PackedJob] = []
        act: list = []
        learn: list = []
        start = 0
        for c in cfgs:
            own = build_run_transforms(c, core)
            job = PackedJob(self, c, start, own)
            self.jobs.append(job)
            stop = start + job.n_seeds
            act += [RowGroup(t, start=start, stop=stop, n_rows=n_rows) for t in own[0]]
            learn += [RowGroup(t, start=start, stop=stop, n_rows=n_rows) for t in own[1]]
            start = stop
        seeds = [s for j in self.jobs for s in j.seeds]
        algorithms = [j.cfg.algorithm for j in self.jobs for _ in j.seeds]
        self._build(engine, seeds, (act, learn), callbacks, algorithms)
        room_ms = [j.cfg.env.min_at_lever for j in self.jobs for _ in j.seeds]
        if len(set(room_ms)) > 1:  # ER(N, M) jobs of several M: each row's room has its job's M
            self.core.set_room_min_at_lever(room_ms)
        self.run_dir = self.jobs[0].run_dir  # (the pack's own messages name its first job)

    # -------------------------------------------------------------- state
    def job_state(self, job: PackedJob) -> dict[str, Any]:
        """``job``'s checkpoint: the rows of every tensor, in the layout of the job run alone."""
        rows = job.rows
        return {
            "config": job.cfg.to_dict(),
            "episode": self.episode,
            # (a job with cost_coeff 0 has no cost optimiser alone: its rows of the pack's never move)
            **self.learner.row_state(rows, cost=job.cfg.algorithm.cost_coeff > 0),
            "streams": {"seeds": list(job.seeds), "counter": self.streams.counter},
            "eval_streams": {
                "seeds": [s ^ EVAL_SALT for s in job.seeds],
                "counter": self.eval_streams.counter,
            },
            "generator": job.generator.get_state(),
            "transforms": [t.state_dict() for t in job.transforms],
            "last_eval": dict(job.last_eval),
            "eval_csv": None if job.csv is None else job.csv.record.to_dict(),
        }

    def _restore_jobs(self) -> None:
        """Resume every job from the checkpoint it was opened with (all at one episode)."""
        states = [j.resume_state for j in self.jobs]
        if all(s is None for s in states):
            return
        episodes = {
            str(j.run_dir): None if s is None else int(s["episode"]) for j, s in zip(self.jobs, states)
        }
        if len(set(episodes.values())) != 1:
            raise PackedJobsApart(
                "the jobs of a pack must resume from one episode, got "
                + ", ".join(f"{d}: {'fresh' if e is None else e}" for d, e in episodes.items()),
                {d: (e or 0) for d, e in episodes.items()},
            )
        states = self.learner.fill_row_states(states, [j.n_seeds for j in self.jobs])
        merged = {k: _concat_rows([s[k] for s in states]) for k in self.learner.row_entries}
        merged["episode"] = states[0]["episode"]
        merged["config"] = self.cfg.to_dict()
        merged["streams"] = {"seeds": list(self.seeds), "counter": int(states[0]["streams"]["counter"])}
        merged["eval_streams"] = {
            "seeds": [s ^ EVAL_SALT for s in self.seeds],
            "counter": int(states[0]["eval_streams"]["counter"]),
        }
        merged["transforms"] = []  # the jobs' own transforms load below
        merged["generator"] = self.generator.get_state()
        merged["last_eval"] = {}
        keep = self.transforms
        self.transforms = []
        try:
            checkpoint_api.restore(self, merged, "the packed jobs' checkpoints")
        finally:
            self.transforms = keep
        for job, state in zip(self.jobs, states):
            src = str(job.run_dir / "checkpoint.pt")
            if len(state["transforms"]) != len(job.transforms):
                raise rio.CheckpointError(f"{src}: transform states do not match this run")
            for t, s in zip(job.transforms, state["transforms"]):
                t.load_state_dict(s)
            job.generator.set_state(state["generator"])
            job.last_eval = dict(state.get("last_eval", {}))
            job.last_checkpoint_episode = self.episode
            job.resume_state = None
        self.last_checkpoint_episode = self.episode

    def save_checkpoint(self) -> Path:
        """Write every job's ``checkpoint.pt`` (its rows) as one unit; a non-finite state is never written.

        Two phases: every job's :data:`~pimbot_rl.trainers.run_dir.PENDING_CHECKPOINT` (each
        written atomically), then each renamed over the job's ``checkpoint.pt``. A kill in the
        middle leaves files from which the next start
        (:func:`~pimbot_rl.trainers.run_dir.settle_pending_checkpoints`) brings every job to one
        episode, never jobs at two episodes that could not share a pack again.
        """
        nonfinite.check_state(self, then="not saving it: ")
        states = [self.job_state(job) for job in self.jobs]
        if len(self.jobs) == 1:
            rio.save_checkpoint(self.jobs[0].run_dir / "checkpoint.pt", states[0])
        else:
            for job, state in zip(self.jobs, states):
                rio.save_checkpoint(job.run_dir / PENDING_CHECKPOINT, state)
                faults.point("pack_staged")
            for job in self.jobs:
                os.replace(job.run_dir / PENDING_CHECKPOINT, job.run_dir / "checkpoint.pt")
                rio.fsync_dir(job.run_dir)
                faults.point("pack_committed")
        for job in self.jobs:
            job.last_checkpoint_episode = self.episode
        self.last_checkpoint_episode = self.episode
        faults.point("checkpoint_saved")
        return self.jobs[0].run_dir / "checkpoint.pt"

    # ---------------------------------------------------------------- loop
    def train(self) -> list[dict[str, Any]]:  # type: ignore[override]
        """Train (or resume) every job to its ``episodes``; one summary per job."""
        from pimbot_rl.trainers.signals import StopSignals

        self._stop = StopSignals()
        with ExitStack() as stack:
            for job in self.jobs:
                stack.enter_context(locked(job.run_dir))
            try:
                summary = self._train_locked()
            except NonFiniteError as err:
                raise self._attribute(err) from None
        return [{**summary, "run_dir": str(job.run_dir), "final": job.final_metrics} for job in self.jobs]

    def _attribute(self, err: NonFiniteError) -> Exception:
        """Name the jobs whose rows went non-finite (the others can resume without them)."""
        bad_seeds = set(nonfinite.nonfinite_seeds(self))
        rows_bad = self._nonfinite_rows()
        failed = [j for j in self.jobs if rows_bad[j.start : j.stop].any()]
        if not failed or len(failed) == len(self.jobs) or not bad_seeds:
            return err
        for job in failed:
            rio.write_status(
                job.run_dir,
                status="failed",
                episode=self.episode,
                episodes=job.cfg.episodes,
                seeds=job.seeds,
                reason=f"{err} (packed job: rows {job.start}:{job.stop} of {self.n_seeds})",
                last_checkpoint_episode=job.last_checkpoint_episode,
            )
        others = [j for j in self.jobs if j not in failed]
        return PackedJobsFailed(
            f"{', '.join(str(j.run_dir) for j in failed)}: {err}",
            [j.run_dir for j in failed],
            [j.run_dir for j in others],
        )

    def _nonfinite_rows(self) -> torch.Tensor:
        bad = torch.zeros(self.n_seeds, dtype=torch.bool)
        for t in nonfinite._tensors_by_seed(self):
            bad |= ~torch.isfinite(t).reshape(self.n_seeds, -1).all(-1).cpu()
        for _, v in nonfinite._rollout_values(self):
            bad |= ~torch.isfinite(v).reshape(self.n_seeds, -1).all(-1).cpu()
        return bad

    def _open(self) -> None:
        settled = settle_pending_checkpoints([job.run_dir for job in self.jobs])
        if settled:
            log.info("%s: %s", ", ".join(str(j.run_dir) for j in self.jobs), settled)
        refused: dict[str, str] = {}
        for job in self.jobs:

            def stash(state: dict[str, Any], source: str, job: PackedJob = job) -> int:
                saved = TrainConfig.from_dict(state["config"])
                if job.cfg.learning_differences(saved):
                    raise rio.CheckpointError(
                        f"{source} was written by a different configuration; refusing to resume "
                        "(only episodes, eval/checkpoint periods, loggers and progress may change)"
                    )
                job.resume_state = state
                return int(state["episode"])

            try:
                job.csv = open_run(job.run_dir, job.cfg, self.columns, stash)
            except (rio.RunFileError, RunDirExistsError) as err:
                if len(self.jobs) == 1:
                    raise
                refused[str(job.run_dir)] = str(err)  # this job fails alone (its directory is untouched)
        if refused:
            failed = [j.run_dir for j in self.jobs if str(j.run_dir) in refused]
            raise PackedJobsFailed(
                "; ".join(refused.values()),
                failed,
                [j.run_dir for j in self.jobs if str(j.run_dir) not in refused],
                refused,
            )
        self._restore_jobs()

    def _fire(self, hook: str, *args: Any) -> None:
        super()._fire(hook, *args)
        for job in self.jobs:
            for cb in job.callbacks:
                method = getattr(cb, hook, None)
                if method is not None:
                    method(job, *args)

    def _write_status(self, status: str, **fields: Any) -> None:
        fields.pop("last_checkpoint_episode", None)
        fields.pop("eval_csv", None)
        rate = fields.pop("seed_episodes_per_s", None)
        for job in self.jobs:
            extra: dict[str, Any] = {}
            if rate is not None:  # the job's share of the pack's throughput, and the pack's
                extra = {
                    "seed_episodes_per_s": round(rate * job.n_seeds / self.n_seeds, 1),
                    "pack_seed_episodes_per_s": rate,
                    "pack_rows": self.n_seeds,
                    "pack_jobs": len(self.jobs),
                }
            if job.csv is not None:
                extra["eval_csv"] = job.csv.record.to_dict()
            rio.write_status(
                job.run_dir,
                status=status,
                episode=self.episode,
                episodes=job.cfg.episodes,
                seeds=job.seeds,
                **fields,
                **extra,
                last_checkpoint_episode=job.last_checkpoint_episode,
            )

    def _evaluate_and_log(self) -> None:
        nonfinite.check_state(self, then="training stopped, ")
        drawn = self.eval_streams.counter
        metrics = self.evaluate()
        self._check_eval_budget(drawn)
        rows = self._rows(metrics)
        for job in self.jobs:
            mine = {k: v[job.rows] for k, v in metrics.items()}
            job_rows = rows[job.start : job.stop]
            job.csv.append(job_rows)
            faults.point("eval_appended")
            job.final_metrics = {k: v.tolist() for k, v in mine.items()}
            job.last_eval = {k: float(v.float().mean()) for k, v in mine.items()}
        self._write_status("running")
        self._final_metrics = {k: v.tolist() for k, v in metrics.items()}
        self.last_eval = {k: float(v.float().mean()) for k, v in metrics.items()}
        self._fire("on_evaluation_end", metrics, rows)


def _concat_rows(states: Sequence[Any]) -> Any:
    """Tensors of dim >= 1 concatenated by rows over the jobs' states (the inverse of cutting them).

    A scalar tensor (an optimiser's ``step``) must be the same in every job; anything else is
    the first job's (a per-row learning rate stays the pack's own on loading).
    """
    first = states[0]
    if isinstance(first, torch.Tensor):
        if first.dim() == 0:
            if any(not torch.equal(s, first) for s in states):
                raise rio.CheckpointError("the packed jobs' optimiser steps differ")
            return first.clone()
        return torch.cat(list(states), 0)
    if isinstance(first, dict):
        if any(set(s) != set(first) for s in states):
            raise rio.CheckpointError("the packed jobs' checkpoints hold different entries")
        return {k: _concat_rows([s[k] for s in states]) for k in first}
    if isinstance(first, (list, tuple)):
        if any(len(s) != len(first) for s in states):
            raise rio.CheckpointError("the packed jobs' checkpoints hold different states")
        return type(first)(_concat_rows(list(vals)) for vals in zip(*states))
    return first


def train_packed(
    cfgs: Sequence[TrainConfig], callbacks: Sequence[Callback] = ()
) -> dict[str, dict[str, Any]]:
    """Train ``cfgs`` in as few processes' worth of packs as they allow, here, one pack after another.

    Returns ``{run_dir: summary or {"status": "failed", "error": message}}``. A job that cannot
    be built, whose run directory refuses it (a damaged ``eval.csv``, another configuration's
    checkpoint) or whose rows went non-finite is recorded as failed and the rest of its pack
    trains (or resumes from their last checkpoints) without it. Jobs that would resume from
    different episodes (resumed apart by hand) train as one pack per episode.
    """
    results: dict[str, dict[str, Any]] = {}
    usable = []
    for c in cfgs:  # a job whose condition cannot be built fails alone, not its whole pack
        try:
            build_run_transforms(c, build_core(c))
        except ConfigError as err:
            results[str(c.run_dir)] = {"status": "failed", "error": str(err)}
            Path(c.run_dir).mkdir(parents=True, exist_ok=True)
            if not any((Path(c.run_dir) / f).exists() for f in ("status.json", "eval.csv", "checkpoint.pt")):
                rio.write_status(c.run_dir, status="failed", reason=str(err))
            continue
        usable.append(c)
    cfgs = usable
    queue = [[cfgs[i] for i in pack] for pack in group_jobs(cfgs)]
    while queue:
        todo = queue.pop(0)
        try:
            for summary in PackedTrainer(todo, callbacks).train():
                results[summary["run_dir"]] = {"status": "complete", **summary}
        except PackedJobsFailed as err:
            failed = {str(p) for p in err.failed}
            for c in todo:
                if str(Path(c.run_dir)) in failed:
                    reason = err.reasons.get(str(Path(c.run_dir)), str(err))
                    results[str(c.run_dir)] = {"status": "failed", "error": reason}
            log.warning("packed jobs failed and leave their pack: %s", err)
            rest = [dataclasses.replace(c, resume=True) for c in todo if str(Path(c.run_dir)) not in failed]
            if rest:
                queue.insert(0, rest)
        except PackedJobsApart as err:
            by_episode: dict[int, list[TrainConfig]] = {}
            for c in todo:
                by_episode.setdefault(err.episodes[str(Path(c.run_dir))], []).append(c)
            log.warning(
                "%s: training the jobs of each episode as a pack of their own (%s)",
                err,
                ", ".join(f"episode {e}: {len(cs)} job(s)" for e, cs in sorted(by_episode.items())),
            )
            queue[:0] = list(by_episode.values())
    return results
