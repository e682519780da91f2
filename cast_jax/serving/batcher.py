"""Dynamic batching: requests from concurrent connections become one call of a batch function.

The first waiting request opens a batch; it closes after `max_wait_s` or at `max_batch` items, and the batch
function runs in one worker thread, so the event loop keeps reading, answering health checks and queueing the
next batch meanwhile (requests that arrive during a call form the next one). The batch function returns one
result or one exception per item, so a bad item fails alone.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from typing import Any, Generic, TypeVar

Item = TypeVar("Item")
Result = TypeVar("Result")
BatchFn = Callable[[Sequence[Item]], Sequence["Result | BaseException"]]

log = logging.getLogger("cast_jax.serve.batcher")


@dataclasses.dataclass
class Timing:
    """Per item: seconds queued before its batch started, seconds of the batch call, and the batch size."""

    queue_s: float
    infer_s: float
    batch_size: int


@dataclasses.dataclass
class _Pending(Generic[Item]):
    item: Item
    future: asyncio.Future
    queued_at: float


class Batcher(Generic[Item, Result]):
    """`await submit(item)` -> (result, Timing); raises the item's exception. Start with `start()`, drain
    with `stop()` (every submitted item is still answered)."""

    def __init__(self, batch_fn: BatchFn, max_batch: int = 16, max_wait_s: float = 0.002):
        if max_batch < 1 or max_wait_s < 0:
            raise ValueError(f"max_batch must be >= 1 and max_wait_s >= 0, got {max_batch} and {max_wait_s}")
        self.batch_fn, self.max_batch, self.max_wait_s = batch_fn, max_batch, max_wait_s
        self._queue: asyncio.Queue[_Pending | None] = asyncio.Queue()
        # One thread: jitted calls run one at a time, in order.
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="policy")
        self._task: asyncio.Task | None = None
        self.batches = 0  # calls made (for tests and metrics)

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def submit(self, item: Item) -> tuple[Result, Timing]:
        if self._task is None or self._task.done():
            raise RuntimeError("the batcher is not running")
        future = asyncio.get_running_loop().create_future()
        await self._queue.put(_Pending(item, future, time.perf_counter()))
        return await future

    async def stop(self) -> None:
        """Answers everything queued, then ends the worker."""
        if self._task is not None:
            await self._queue.put(None)
            await self._task
        self._executor.shutdown(wait=True)

    async def _collect(self, first: _Pending) -> tuple[list[_Pending], bool]:
        batch, deadline, stop = [first], time.perf_counter() + self.max_wait_s, False
        while len(batch) < self.max_batch:
            try:  # take what is already queued without waiting, then wait up to the deadline
                nxt = self._queue.get_nowait()
            except asyncio.QueueEmpty:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                try:
                    nxt = await asyncio.wait_for(self._queue.get(), remaining)
                except TimeoutError:
                    break
            if nxt is None:
                stop = True
                break
            batch.append(nxt)
        return batch, stop

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        stop = False
        while not stop:
            first = await self._queue.get()
            if first is None:
                break
            batch, stop = await self._collect(first)
            live = [p for p in batch if not p.future.done()]  # a cancelled waiter (client gone) needs no work
            if not live:
                continue
            start = time.perf_counter()
            try:
                results: Sequence[Any] = await loop.run_in_executor(self._executor, self.batch_fn,
                                                                    [p.item for p in live])
                if len(results) != len(live):
                    raise RuntimeError(f"the batch function returned {len(results)} results for {len(live)} items")
            except Exception as err:  # the whole call failed: every item gets the error
                log.exception("batch of %d failed", len(live))
                results = [err] * len(live)
            self.batches += 1
            infer_s = time.perf_counter() - start
            for pending, result in zip(live, results, strict=True):
                if pending.future.done():
                    continue
                if isinstance(result, BaseException):
                    pending.future.set_exception(result)
                else:
                    pending.future.set_result((result, Timing(start - pending.queued_at, infer_s, len(live))))
