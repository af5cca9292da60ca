"""Parallel episodes: spawned worker processes each own one env; the parent batches their policy queries.

Each worker runs `rollout.episode_loop` for the episodes it is given. A chunk policy (the model) lives in
the parent: the queries of all workers are answered by ONE ``policy.act_with_details`` call. An `EpisodeRunner`
runs whole episodes inside each worker instead: a privileged step policy's (the scripted expert, a replay) or
``record``'s.
A worker that dies or stops making progress is replaced and its episode retried once, then counted as failed;
every wait has a timeout. Evaluation, the rollout callback and recording all run on this one pool.

A pool made with ``keep_workers=True`` keeps its processes, and each one's env, alive between ``run`` calls
until ``close()`` (or the ``with`` block's end); `EpisodeWorkers` keeps one while its settings stay the same. The
rollout callback's second and later rollouts then start no process and build no env (what a worker's imports
and first scene cost). A worker that died while idle is replaced at the next ``run``.

Each worker's BLAS / OpenMP thread pools are sized to its share of the cores (``threads_per_worker``), and so is
Mesa's software rasteriser where the workers render only the frames a policy reads: on a 2-core machine two
workers then ran 1.82× the steps of one, against 1.51× with the libraries' defaults
(``benchmarks/bench_rollout.py``). Workers that render every step (videos, recording) keep Mesa's default of a
thread per core: there two workers ran 6.8 steps/s with it and 4.8 with one thread each. Variables the user set
are left alone.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait

from clap_lightning.policy.interface import ChunkPolicy, check_chunk_policy
from clap_lightning.sim.protocol import RolloutProtocol
from clap_lightning.sim.rollout import (
    EnvFactory,
    EpisodeResult,
    EpisodeRunner,
    Query,
    StepPolicyFactory,
    StepPolicyRunner,
    act_on_batch,
    drive,
    episode_loop,
    libero_env,
    run_episode,
)

log = logging.getLogger(__name__)

Key = tuple[str, int, int]
HEARTBEAT_S = 5.0
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS")
"""Native thread-pool sizes a worker is started with (read by the libraries when they load)."""
RENDER_THREADS = "LP_NUM_THREADS"  # Mesa's llvmpipe: sized only for workers that render at queries alone


def available_cores() -> int:
    """Cores this process may run on (its affinity mask, e.g. a container's share), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


class _PolicyError(RuntimeError):
    pass


def _worker_main(
    conn: Connection,
    protocol: RolloutProtocol,
    env_factory: EnvFactory,
    runner: EpisodeRunner | None,
    parent_pid: int,
) -> None:
    """Worker process: run the episodes the parent sends, one env at a time (≈ 1.8 GB each)."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    env, env_key = None, None
    conn.send(("alive", None))  # started: from now on the (shorter) progress timeout applies

    def receive():
        while not conn.poll(1.0):
            if os.getppid() != parent_pid:  # orphaned: the parent died, do not linger
                raise SystemExit(0)
        return conn.recv()

    try:
        while True:
            message = receive()
            if message[0] == "stop":
                break
            _, job, key, record_video = message
            suite, task_id, episode = key
            last_beat = [time.monotonic()]

            def on_step(t: int, job=job, last_beat=last_beat) -> None:
                if time.monotonic() - last_beat[0] > HEARTBEAT_S:
                    conn.send(("alive", job))
                    last_beat[0] = time.monotonic()

            if env_key != (suite, task_id):
                if env is not None:
                    env.close()
                env, env_key = None, None
                try:
                    env = env_factory(suite, task_id, protocol)
                    env_key = (suite, task_id)
                except Exception as error:
                    log.exception("building the env for %s task %d failed", suite, task_id)
                    result = EpisodeResult(
                        suite, task_id, episode, False, 0, error=f"env: {type(error).__name__}: {error}"
                    )
                    conn.send(("result", job, result))
                    continue
            conn.send(("ready", job))  # env built (or reused): this episode's queries come soon
            if runner is not None:
                result = runner(env, key, protocol, record_video, on_step)
            else:

                def act(query: Query, job=job) -> tuple:
                    conn.send(("query", job, query.observation))
                    reply = receive()
                    if reply[0] == "stop":
                        raise SystemExit(0)
                    if reply[0] == "error":
                        raise _PolicyError(reply[2])
                    return reply[2], reply[3]  # the chunk and its note (text, latency)

                result = drive(episode_loop(env, episode, protocol, True, record_video, on_step), act)
            if result.error is not None:  # a failed episode may leave the sim in a bad state: rebuild
                env.close()
                env, env_key = None, None
            conn.send(("result", job, result))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass
    finally:
        if env is not None:
            env.close()


@dataclass
class _Pending:
    """An episode to run (or running), with the tries it has had."""

    key: Key
    attempts: int = 0


@dataclass
class _Worker:
    process: mp.process.BaseProcess
    conn: Connection
    job: _Pending | None = None
    job_id: int = -1
    env_key: tuple[str, int] | None = None
    last_heard: float = field(default_factory=time.monotonic)
    env_ready: bool = False  # this job's env is built: its queries are worth waiting for
    query: object = None
    heard: bool = False


class WorkerPool:
    """Run episodes in ``num_workers`` spawned processes.

    Args:
        num_workers: worker processes (each holds one rendering env, ≈ 1.8 GB RAM).
        protocol: the rollout protocol.
        env_factory: picklable ``(suite, task_id, protocol) -> env``; the real LIBERO env by default.
        runner: picklable `EpisodeRunner` that runs whole episodes inside the workers (a step policy's, see
            `StepPolicyRunner`, or ``record``'s); if given, no chunk policy is used.
        record_video: render every step and return agentview frames with each result.
        video_keys: if given, only these episodes record a video (when ``record_video``).
        worker_timeout_s: a worker that reports no progress (step heartbeat, query, result) for this long
            while working is killed and treated like a crash.
        batch_wait_s: how long the first pending query waits for the other workers' queries.
        max_attempts: tries per episode when its worker dies (1 retry by default).
        start_timeout_s: progress timeout for a worker that has not reported since it was spawned (imports).
        keep_workers: keep the processes (and their envs) alive after ``run`` for the next one; ``close()``
            stops them. Without it every ``run`` starts its workers and stops them at its end.
        threads_per_worker: native threads each worker's libraries may use (``THREAD_VARIABLES`` a user has
            not set; Mesa's only when the workers render at queries alone: no video, no runner); None: the
            available cores divided among the workers, at least 1.
    """

    def __init__(
        self,
        num_workers: int,
        protocol: RolloutProtocol,
        env_factory: EnvFactory = libero_env,
        runner: EpisodeRunner | None = None,
        record_video: bool = False,
        video_keys: set[Key] | None = None,
        worker_timeout_s: float = 600.0,
        batch_wait_s: float = 5.0,
        max_attempts: int = 2,
        start_timeout_s: float = 180.0,
        keep_workers: bool = False,
        threads_per_worker: int | None = None,
    ):
        if num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
        if threads_per_worker is not None and threads_per_worker < 1:
            raise ValueError(f"threads_per_worker must be >= 1, got {threads_per_worker}")
        self.threads_per_worker = threads_per_worker or max(1, available_cores() // num_workers)
        self.num_workers, self.protocol = num_workers, protocol
        self.env_factory, self.runner = env_factory, runner
        self.record_video, self.video_keys = record_video, None if video_keys is None else set(video_keys)
        self.worker_timeout_s, self.batch_wait_s, self.max_attempts = (
            worker_timeout_s,
            batch_wait_s,
            max_attempts,
        )
        self.start_timeout_s = start_timeout_s
        self._context = mp.get_context("spawn")
        self._next_job_id = 0
        self.restarts = 0
        self.batch_sizes: list[int] = []
        self.keep_workers = keep_workers
        self._kept: list[_Worker] = []  # idle live workers between runs (keep_workers)
        self.started = 0  # processes spawned over the pool's life

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the kept workers (a pool can still ``run`` afterwards: it starts new ones)."""
        kept, self._kept = self._kept, []
        for worker in kept:
            _stop(worker)

    @property
    def live_workers(self) -> int:
        """Kept worker processes alive now."""
        return sum(w.process.is_alive() for w in self._kept)

    def _take_kept(self) -> list[_Worker]:
        """The kept workers still alive (those that died while idle are reaped)."""
        kept, self._kept = self._kept, []
        alive = []
        for worker in kept:
            if worker.process.is_alive():
                worker.job, worker.query, worker.env_ready = None, None, False
                alive.append(worker)
            else:
                log.warning("a kept rollout worker died while idle (exit code %s)", _exitcode(worker))
                _kill(worker)
        return alive

    def _start_worker(self) -> _Worker:
        parent_conn, child_conn = self._context.Pipe()
        process = self._context.Process(
            target=_worker_main,
            args=(
                child_conn,
                self.protocol,
                self.env_factory,
                self.runner,
                os.getpid(),
            ),
            daemon=True,
            name="libero-rollout-worker",
        )
        # a spawned process inherits this environment when it starts: size its thread pools, then restore
        renders_every_step = self.record_video or self.runner is not None  # videos; runners such as record's
        unset = [
            name
            for name in THREAD_VARIABLES
            if name not in os.environ and not (name == RENDER_THREADS and renders_every_step)
        ]
        os.environ.update({name: str(self.threads_per_worker) for name in unset})
        try:
            process.start()
        finally:
            for name in unset:
                os.environ.pop(name, None)
        child_conn.close()
        self.started += 1
        return _Worker(process, parent_conn)

    def run(
        self,
        keys: list[Key],
        policy: ChunkPolicy | None = None,
        on_result: Callable[[EpisodeResult], None] | None = None,
    ) -> list[EpisodeResult]:
        """Run all episodes ``keys`` and return their results (in completion order)."""
        if (policy is None) == (self.runner is None):
            raise ValueError("WorkerPool.run needs a chunk policy, or a runner, not both or none")
        if policy is not None:
            check_chunk_policy(policy, "WorkerPool.run")
        session = _Session(self, keys, on_result, self._take_kept())
        finished = False
        try:
            session.start()
            first_query_at: float | None = None
            while session.pending or any(w.job is not None for w in session.workers):
                workers = session.workers
                ready = wait([w.conn for w in workers] + [w.process.sentinel for w in workers], timeout=0.5)
                now = time.monotonic()
                for worker in list(workers):
                    if session.receive(worker, ready, now):
                        first_query_at = first_query_at or now
                    session.check(worker, ready, now)
                querying = [w for w in session.workers if w.query is not None]
                if querying and policy is not None:
                    # wait (up to batch_wait_s) for the workers whose env is ready, not those building one
                    stepping = [
                        w for w in session.workers if w.job is not None and w.query is None and w.env_ready
                    ]
                    if not stepping or now - (first_query_at or now) >= self.batch_wait_s:
                        self._answer(policy, querying)
                        first_query_at = None
            finished = True
        finally:
            if finished and self.keep_workers:
                self._kept = session.workers
            else:
                for worker in session.workers:
                    _stop(worker)
        return session.results

    def _answer(self, policy: ChunkPolicy, querying: list[_Worker]) -> None:
        observations = [w.query for w in querying]
        self.batch_sizes.append(len(observations))
        try:
            chunks, notes = act_on_batch(policy, observations, [w.job_id for w in querying])
            replies = [
                ("chunk", w.job_id, chunk, note)
                for w, chunk, note in zip(querying, chunks, notes, strict=True)
            ]
        except Exception as batch_error:  # find which observation fails; the others still get actions
            log.warning("batched policy.act_with_details failed (%s); retrying one by one", batch_error)
            replies = []
            for worker, observation in zip(querying, observations, strict=True):
                try:
                    chunks, notes = act_on_batch(policy, [observation], [worker.job_id])
                    replies.append(("chunk", worker.job_id, chunks[0], notes[0]))
                except Exception as error:
                    replies.append(("error", worker.job_id, f"policy: {type(error).__name__}: {error}"))
        for worker, reply in zip(querying, replies, strict=True):
            worker.query = None
            worker.last_heard = time.monotonic()
            try:
                worker.conn.send(reply)
            except (BrokenPipeError, OSError):
                pass  # its death is noticed through the sentinel


def _exitcode(worker: _Worker):
    worker.process.join(timeout=1.0)
    return worker.process.exitcode


def _kill(worker: _Worker) -> None:
    if worker.process.is_alive():
        worker.process.kill()
    worker.process.join(timeout=5.0)
    worker.conn.close()


def _stop(worker: _Worker) -> None:
    try:
        worker.conn.send(("stop",))
    except (BrokenPipeError, OSError):
        pass
    worker.process.join(timeout=10.0)
    _kill(worker)


def run_episodes(
    keys: list[Key],
    protocol: RolloutProtocol,
    policy: ChunkPolicy | None = None,
    step_policy_factory: StepPolicyFactory | None = None,
    num_workers: int = 1,
    env_factory: EnvFactory = libero_env,
    record_video: bool = False,
    video_keys: set[Key] | None = None,
    on_result: Callable[[EpisodeResult], None] | None = None,
    runner: EpisodeRunner | None = None,
    **pool_kwargs,
) -> list[EpisodeResult]:
    """Run episodes ``keys`` with a chunk policy (queried in this process), a step policy (in the workers) or
    an `EpisodeRunner` (in the workers). ``num_workers=0`` runs everything in this process (no crash isolation;
    for debugging). ``record_video`` records every episode, or only ``video_keys`` when given."""
    if step_policy_factory is not None:
        if runner is not None:
            raise ValueError("run_episodes takes a step_policy_factory or a runner, not both")
        runner = StepPolicyRunner(step_policy_factory)
    if (policy is None) == (runner is None):
        raise ValueError("run_episodes needs a chunk policy, a step_policy_factory or a runner (exactly one)")
    if num_workers > 0:
        pool = WorkerPool(num_workers, protocol, env_factory, runner, record_video, video_keys, **pool_kwargs)
        return pool.run(keys, policy, on_result)
    results, env, env_key = [], None, None
    try:
        for key in keys:
            suite, task_id, episode = key
            if env_key != (suite, task_id):
                if env is not None:
                    env.close()
                env, env_key = None, None
                try:
                    env, env_key = env_factory(suite, task_id, protocol), (suite, task_id)
                except Exception as error:
                    log.exception("building the env for %s task %d failed", suite, task_id)
                    result = EpisodeResult(
                        suite, task_id, episode, False, 0, error=f"env: {type(error).__name__}: {error}"
                    )
                    results.append(result)
                    if on_result is not None:
                        on_result(result)
                    continue
            video = record_video and (video_keys is None or key in video_keys)
            if runner is not None:
                result = runner(env, key, protocol, video)
            else:
                result = run_episode(env, episode, protocol, policy, record_video=video)
            results.append(result)
            if on_result is not None:
                on_result(result)
    finally:
        if env is not None:
            env.close()
    return results


class EpisodeWorkers:
    """Where a selection's episodes run: ``num_workers`` simulator processes per rank (a `WorkerPool`), or this
    process (0). With ``keep`` one pool is kept from run to run, its processes and envs alive, while its
    protocol, env factory, step policy and videos stay the same (the rollout callback's, between epochs), until
    ``close()``; without it each run starts its processes and stops them at its end.

    Args:
        num_workers: simulator processes (each holds one rendering env); 0 runs in this process.
        keep: keep the processes between runs.
        worker_timeout_s: a worker silent this long while working is killed and its episode retried once.
    """

    def __init__(self, num_workers: int = 1, keep: bool = False, worker_timeout_s: float = 600.0):
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.num_workers, self.keep, self.worker_timeout_s = num_workers, keep, worker_timeout_s
        self.pool: WorkerPool | None = None  # the kept pool
        self._settings = None

    def run(
        self,
        keys: list[Key],
        protocol: RolloutProtocol,
        policy: ChunkPolicy | None = None,
        step_policy_factory: StepPolicyFactory | None = None,
        env_factory: EnvFactory = libero_env,
        record_video: bool = False,
        video_keys: set[Key] | None = None,
        on_result: Callable[[EpisodeResult], None] | None = None,
    ) -> list[EpisodeResult]:
        """``run_episodes`` on these workers: ``record_video`` records every episode, or only ``video_keys``."""
        if not (self.keep and self.num_workers):
            return run_episodes(
                keys,
                protocol,
                policy=policy,
                step_policy_factory=step_policy_factory,
                num_workers=self.num_workers,
                env_factory=env_factory,
                record_video=record_video,
                video_keys=video_keys,
                on_result=on_result,
                worker_timeout_s=self.worker_timeout_s,
            )
        videos = None if video_keys is None else frozenset(video_keys)
        settings = (protocol, env_factory, step_policy_factory, record_video, videos)
        if self.pool is None or self._settings != settings:
            self.close()
            runner = None if step_policy_factory is None else StepPolicyRunner(step_policy_factory)
            self.pool = WorkerPool(
                self.num_workers, protocol, env_factory, runner, record_video, video_keys,
                worker_timeout_s=self.worker_timeout_s, keep_workers=True,
            )  # fmt: skip
            self._settings = settings
        return self.pool.run(keys, policy, on_result)

    def close(self) -> None:
        """Stop the kept processes (the next run starts new ones)."""
        if self.pool is not None:
            self.pool.close()
        self.pool, self._settings = None, None


class _Session:
    """One ``WorkerPool.run``: the episodes still to run, the live workers, the results so far."""

    def __init__(self, pool: WorkerPool, keys: list[Key], on_result, kept: list[_Worker]) -> None:
        self.pool, self.on_result = pool, on_result
        self.pending = [_Pending(key) for key in keys]
        self.results: list[EpisodeResult] = []
        self.workers: list[_Worker] = list(kept)
        self.startup_deaths = 0

    def start(self) -> None:
        """Give the kept workers their episodes (each its own env's task first), then spawn what is missing: all
        processes start at once (their imports and env builds overlap)."""
        for worker in self.workers:
            self.assign(worker)
        while len(self.workers) < min(self.pool.num_workers, len(self.workers) + len(self.pending)):
            self.workers.append(self.pool._start_worker())
        for worker in self.workers:
            if worker.job is None:
                self.assign(worker)

    def finish(self, result: EpisodeResult) -> None:
        self.results.append(result)
        if self.on_result is not None:
            self.on_result(result)

    def assign(self, worker: _Worker) -> None:
        """Give an idle worker the next episode: one of its own env's task if any, else a task nobody is on."""
        pending, pool = self.pending, self.pool
        if not pending:
            return
        busy = {w.env_key for w in self.workers if w is not worker and w.job is not None}
        index = next((i for i, j in enumerate(pending) if j.key[:2] == worker.env_key), None)
        if index is None:  # prefer a task nobody is on, so each env is built once
            index = next((i for i, j in enumerate(pending) if j.key[:2] not in busy), 0)
        job = pending.pop(index)
        job.attempts += 1
        pool._next_job_id += 1
        worker.job, worker.job_id, worker.env_key = job, pool._next_job_id, job.key[:2]
        worker.env_ready, worker.query = False, None
        worker.last_heard = time.monotonic()
        video = pool.record_video and (pool.video_keys is None or job.key in pool.video_keys)
        worker.conn.send(("run", worker.job_id, job.key, video))

    def receive(self, worker: _Worker, ready: list, now: float) -> bool:
        """Read a worker's messages; True when it sent a query."""
        if worker.conn not in ready:
            return False
        queried = False
        try:
            while worker.conn.poll():
                message = worker.conn.recv()
                worker.last_heard, worker.heard = now, True
                if message[1] != worker.job_id:
                    continue
                if message[0] == "query":
                    worker.query, worker.env_ready = message[2], True
                    queried = True
                elif message[0] == "ready":
                    worker.env_ready = True
                elif message[0] == "result":
                    result = message[2]
                    result.attempts = worker.job.attempts
                    worker.job = None
                    self.finish(result)
                    self.assign(worker)
        except (EOFError, OSError):
            self.lost(worker, f"died (exit code {_exitcode(worker)})")
        return queried

    def check(self, worker: _Worker, ready: list, now: float) -> None:
        """Replace a worker that died or made no progress for too long."""
        if worker not in self.workers:
            return
        if worker.process.sentinel in ready and not worker.process.is_alive():
            self.lost(worker, f"died (exit code {_exitcode(worker)})")
        elif worker.job is not None and worker.query is None:
            pool = self.pool
            limit = (
                pool.worker_timeout_s if worker.heard else max(pool.worker_timeout_s, pool.start_timeout_s)
            )
            if now - worker.last_heard > limit:
                self.lost(worker, f"made no progress for {limit:.0f} s and was killed")

    def lost(self, worker: _Worker, reason: str) -> None:
        """A worker is gone: retry its episode (or record the failure) and start a replacement."""
        pool = self.pool
        self.workers.remove(worker)
        _kill(worker)
        job = worker.job
        self.startup_deaths += not worker.heard
        if job is not None:
            log.warning(
                "worker lost (%s) on %s, attempt %d of %d", reason, job.key, job.attempts, pool.max_attempts
            )
            if job.attempts < pool.max_attempts:
                self.pending.insert(0, job)
            else:
                suite, task_id, episode = job.key
                self.finish(
                    EpisodeResult(
                        suite, task_id, episode, False, 0, error=f"worker {reason}", attempts=job.attempts
                    )
                )
        if self.startup_deaths > 2 + 2 * pool.num_workers:  # a broken setup, not a bad episode
            raise RuntimeError(
                f"{self.startup_deaths} rollout workers died before reporting anything (last: {reason}); "
                "run with num_workers=0 to see the error in this process"
            )
        if self.pending:
            pool.restarts += 1
            self.workers.append(pool._start_worker())
            self.assign(self.workers[-1])
