"""The server's batching queue: requests from any endpoint wait here and are answered a batch per forward pass.

One worker task takes everything queued (up to ``max_batch``), runs ``policy.act_with_details`` on a single
thread off the event loop, and answers each waiting request; a failing batch fails its requests, not the worker.
A request whose client has gone (its ``submit`` cancelled) is dropped before its batch runs: it costs no forward.
"""

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

log = logging.getLogger(__name__)


@dataclass
class _Job:
    observation: object
    stream: str | None
    future: asyncio.Future
    queued: float = field(default_factory=time.perf_counter)


class BatchingQueue:
    """Batches policy queries from the HTTP and websocket endpoints.

    Args:
        policy: the loaded ``Policy`` (``act_with_details``, ``last_stats``).
        max_batch: most queued requests one forward batch answers.
    """

    def __init__(self, policy, max_batch: int) -> None:
        if max_batch < 1:
            raise ValueError(f"serve --max_batch must be at least 1, got {max_batch}")
        self.policy, self.max_batch = policy, max_batch
        self.served = 0
        self._queue: asyncio.Queue | None = None
        self._worker: asyncio.Task | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")

    @property
    def queued(self) -> int:
        return self._queue.qsize() if self._queue is not None else 0

    def start(self) -> None:
        """Start the worker (in the server's event loop)."""
        self._queue = asyncio.Queue()
        self._worker = asyncio.create_task(self._work())

    def stop(self) -> None:
        if self._worker is not None:
            self._worker.cancel()
        self._executor.shutdown(wait=False, cancel_futures=True)

    async def submit(self, observation, stream) -> dict:
        """Queue one observation and wait for its answer (actions, text, status, problems, timing, decoding)."""
        future = asyncio.get_running_loop().create_future()
        await self._queue.put(_Job(observation, stream, future))
        return await future

    async def _work(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            jobs = [await self._queue.get()]
            while len(jobs) < self.max_batch and not self._queue.empty():
                jobs.append(self._queue.get_nowait())
            jobs = [job for job in jobs if not job.future.done()]  # cancelled: the client hung up
            if not jobs:
                continue
            started = time.perf_counter()
            try:
                observations, streams = [j.observation for j in jobs], [j.stream for j in jobs]
                result = await loop.run_in_executor(
                    self._executor, self.policy.act_with_details, observations, streams
                )
            except Exception as error:  # noqa: BLE001 - every waiting client gets the failure, the worker lives on
                log.exception("policy failed on a batch of %d", len(jobs))
                for job in jobs:
                    if not job.future.done():
                        job.future.set_exception(error)
                continue
            self._answer(jobs, result, started)

    def _answer(self, jobs: list[_Job], result, started: float) -> None:
        inference = time.perf_counter() - started
        chunks, parsed, texts = result
        stats = self.policy.last_stats
        decoding = None
        if stats is not None:
            decoding = {"forward_passes": stats.forward_passes, "generated_tokens": stats.generated_tokens}
        for i, job in enumerate(jobs):
            if job.future.done():  # the client went away
                continue
            job.future.set_result(
                {
                    "actions": chunks[i].tolist(),
                    "text": texts[i],
                    "status": parsed[i].status,
                    "problems": parsed[i].problems,
                    "timing": {
                        "queue_s": started - job.queued,
                        "inference_s": inference,
                        "batch_size": len(jobs),
                    },
                    "decoding": decoding,
                }
            )
        self.served += len(jobs)
