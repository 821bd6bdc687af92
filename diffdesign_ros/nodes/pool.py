"""A pool of workers that evaluates design batches in shards: the evaluator's scheduler.

A batch ``[B, D]`` is cut into shards, one per worker that is up (at most ``shard_size``
designs each). Every worker is a thread that takes the oldest shard of the queue, runs its
``call`` (a simulate service call of one simulator node, or a rollout in this process) and
writes the rows it got back into the batch's result arrays in design order. A worker whose
call raises :class:`WorkerDown` (its simulator disappeared or did not answer) puts the shard
back at the head of the queue for another worker; a shard that failed ``max_attempts`` times,
or a queue with no worker up for ``unavailable_timeout`` seconds, fails its batch fast. A
call that raises :class:`ShardFailed` (the request itself is wrong) fails the batch at once.

No rclpy here: workers are plain callables, so the scheduling is tested without DDS.
Nothing waits in an executor thread: :meth:`Pool.submit` returns at once and calls ``done``
from the worker thread that finished the batch.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


class WorkerDown(Exception):
    """The worker cannot run shards now (simulator gone or timed out): retry elsewhere."""


class ShardFailed(Exception):
    """The request of a shard is wrong or its rollout failed: the whole batch fails."""

    def __init__(self, code: int, message: str) -> None:
        """Keep the error code (an Evaluate/Simulate code) and the message."""
        super().__init__(message)
        self.code = code


#: ``call(payload, designs [b, D]) -> {name: array [b, ...]}`` of one worker.
WorkerCall = Callable[[object, np.ndarray], dict]


@dataclass(eq=False)  # a batch is itself, not its values (kept in sets and dicts)
class Batch:
    """One submitted batch and its results, filled shard by shard.

    Attributes:
        payload: what every call of this batch gets (e.g. the task message).
        designs: float64 ``[B, D]``.
        done: called once, from a worker thread, when the batch succeeded or failed.
        results: name -> array ``[B, ...]``, allocated from the first shard's results.
        remaining: shards not finished yet.
        error: ``(code, message)`` once the batch failed, else None.
        workers: names of the workers that ran a shard of it (in finishing order).
        retries: shards re-run on another worker after their worker went down.

    """

    payload: object
    designs: np.ndarray
    done: Callable[[Batch], None]
    results: dict = field(default_factory=dict)
    remaining: int = 0
    error: tuple[int, str] | None = None
    workers: list = field(default_factory=list)
    retries: int = 0
    _finished: bool = False


@dataclass(order=True)
class _Shard:
    key: tuple  # (priority, submission number): the queue's order, all a shard compares by
    batch: Batch = field(compare=False)
    start: int = field(compare=False)
    stop: int = field(compare=False)
    attempts: int = field(default=0, compare=False)


class _Worker:
    def __init__(self, name: str, call: WorkerCall, ready: Callable[[], bool]) -> None:
        self.name, self.call, self.ready = name, call, ready
        self.removed = False
        self.busy = False
        self.down_until = 0.0
        self.thread: threading.Thread | None = None

    def up(self, now: float) -> bool:
        return not self.removed and now >= self.down_until and self.ready()


class ArrivalOrder:
    """First come, first served across runs: each run id's arrival number, bounded memory.

    A run id gets the next number the first time it is seen and keeps it; a request without
    a run id gets a number of its own. The newest ``keep`` run ids are remembered (far more
    than can run at once), so the table stays small over thousands of goals.
    """

    def __init__(self, keep: int = 4096) -> None:
        """Start at 0."""
        self.keep, self._next = int(keep), 0
        self._seen: collections.OrderedDict[str, int] = collections.OrderedDict()
        self._lock = threading.Lock()

    def __call__(self, run_id: str) -> int:
        """Return the arrival number of ``run_id`` (a new one for ``''``)."""
        with self._lock:
            if run_id and run_id in self._seen:
                return self._seen[run_id]
            n, self._next = self._next, self._next + 1
            if run_id:
                self._seen[run_id] = n
                if len(self._seen) > self.keep:
                    self._seen.popitem(last=False)
            return n


class Pool:
    """Workers by name, a priority queue of shards, results kept in design order.

    Shards are taken lowest ``priority`` first (:meth:`submit`), in submission order within
    one priority: with every batch at priority 0 the queue is FIFO; the evaluator gives each
    goal's batches the goal's arrival number, so the oldest goal is served first (a goal's
    next batch goes ahead of younger goals') and early goals finish early. A shard put back
    after its worker went down keeps its place.

    Args:
        failed_code: error code of a batch that failed for lack of a worker.
        shard_size: most designs per shard.
        max_attempts: tries of one shard (on different workers when there are several).
        unavailable_timeout: seconds a queue may wait with no worker up before its batches
            fail.
        retry_pause: seconds a worker that went down is not given shards (it is asked again
            for readiness after that).
        log: ``log(message)`` for retries and failures.
        clock: seconds of a monotonic clock (the timeouts' time; tests pass their own).

    """

    def __init__(self, *, failed_code: int, shard_size: int = 64, max_attempts: int = 3,
                 unavailable_timeout: float = 5.0, retry_pause: float = 1.0,
                 log: Callable[[str], None] = lambda _m: None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """Start the watchdog thread; add workers with :meth:`add_worker`."""
        if shard_size < 1 or max_attempts < 1 or unavailable_timeout <= 0:
            raise ValueError('shard_size and max_attempts must be >= 1, '
                             'unavailable_timeout > 0')
        self.failed_code, self.shard_size, self.max_attempts = \
            failed_code, shard_size, max_attempts
        self.unavailable_timeout, self.retry_pause, self.log = \
            unavailable_timeout, retry_pause, log
        self._queue: list[_Shard] = []  # a heap by _Shard.key
        self._seq = itertools.count()
        self._workers: dict[str, _Worker] = {}
        self._cond = threading.Condition()
        self._closed = False
        self._starved_since: float | None = None
        self._clock = clock
        self._watchdog = threading.Thread(target=self._watch, name='pool-watchdog', daemon=True)
        self._watchdog.start()

    # ------------------------------------------------------------------ membership
    def add_worker(self, name: str, call: WorkerCall,
                   ready: Callable[[], bool] = lambda: True) -> None:
        """Add a worker (no-op if ``name`` is already in the pool)."""
        with self._cond:
            if name in self._workers or self._closed:
                return
            worker = _Worker(name, call, ready)
            worker.thread = threading.Thread(target=self._work, args=(worker,),
                                             name=f'pool-{name}', daemon=True)
            self._workers[name] = worker
            worker.thread.start()
            self._cond.notify_all()

    def remove_worker(self, name: str) -> None:
        """Stop giving shards to ``name``; a shard it runs now still completes."""
        with self._cond:
            worker = self._workers.pop(name, None)
            if worker is not None:
                worker.removed = True
                self._cond.notify_all()

    def workers(self) -> list[str]:
        """Names of the workers in the pool."""
        with self._cond:
            return sorted(self._workers)

    def workers_up(self) -> list[str]:
        """Names of the workers that would take a shard now."""
        now = self._clock()
        with self._cond:
            workers = list(self._workers.values())
        return sorted(w.name for w in workers if w.up(now))

    def queued(self) -> int:
        """Shards waiting for a worker."""
        with self._cond:
            return len(self._queue)

    # ------------------------------------------------------------------ batches
    def submit(self, payload, designs: np.ndarray, done: Callable[[Batch], None],
               priority: float = 0.0) -> Batch:
        """Queue ``designs [B, D]`` in shards over the workers up now; return at once.

        Lower ``priority`` is served first; equal priorities in submission order.
        """
        designs = np.asarray(designs, np.float64)
        if designs.ndim != 2 or len(designs) == 0:
            raise ValueError(f'designs must be a non-empty [B, D] array, got {designs.shape}')
        batch = Batch(payload, designs, done)
        n_up = max(1, len(self.workers_up()))
        size = min(self.shard_size, math.ceil(len(designs) / n_up))
        starts = range(0, len(designs), size)
        batch.remaining = len(starts)
        with self._cond:
            if self._closed:
                raise RuntimeError('the pool is closed')
            for s in starts:
                heapq.heappush(self._queue, _Shard((float(priority), next(self._seq)), batch, s,
                                                   min(s + size, len(designs))))
            self._cond.notify_all()
        return batch

    def close(self) -> None:
        """Fail every queued batch and stop the workers (shards running now finish)."""
        with self._cond:
            self._closed = True
            pending = list(self._queue)
            self._queue.clear()
            self._cond.notify_all()
        for shard in pending:
            self._fail(shard.batch, self.failed_code, 'the evaluator is shutting down')

    # ------------------------------------------------------------------ internals
    def _take(self, worker: _Worker) -> _Shard | None:
        """Block until ``worker`` is up and a shard is queued; None once it must stop."""
        with self._cond:
            while True:
                if self._closed or worker.removed:
                    return None
                if self._queue and worker.up(self._clock()):
                    worker.busy = True
                    return heapq.heappop(self._queue)
                # Readiness is a DDS graph query: ask again every 0.2 s.
                self._cond.wait(0.2)

    def _work(self, worker: _Worker) -> None:
        while (shard := self._take(worker)) is not None:
            try:
                self._run(worker, shard)
            finally:
                with self._cond:
                    worker.busy = False

    def _run(self, worker: _Worker, shard: _Shard) -> None:
        batch = shard.batch
        if batch.error is not None:  # an earlier shard failed the batch
            return
        shard.attempts += 1
        try:
            out = worker.call(batch.payload, batch.designs[shard.start:shard.stop])
        except WorkerDown as exc:
            worker.down_until = self._clock() + self.retry_pause
            if shard.attempts >= self.max_attempts:
                self._fail(batch, self.failed_code, f'designs {shard.start}-{shard.stop - 1}: '
                           f'{shard.attempts} attempts failed, the last on {worker.name}: {exc}')
                return
            self.log(f'{worker.name} down ({exc}); designs {shard.start}-{shard.stop - 1} '
                     'go to another worker')
            with self._cond:
                batch.retries += 1
                heapq.heappush(self._queue, shard)  # its old place: the same key
                self._cond.notify_all()
            return
        except ShardFailed as exc:
            self._fail(batch, exc.code, str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - a worker bug fails its batch, not the pool
            self._fail(batch, self.failed_code, f'{type(exc).__name__}: {exc}')
            return
        self._store(worker, shard, out)

    def _store(self, worker: _Worker, shard: _Shard, out: dict) -> None:
        batch, n = shard.batch, shard.stop - shard.start
        with self._cond:
            if batch.error is not None:
                return
            for name, rows in out.items():
                rows = np.asarray(rows)
                if len(rows) != n:
                    error = f'{worker.name} returned {len(rows)} {name} for {n} designs'
                    break
                if name not in batch.results:
                    batch.results[name] = np.zeros((len(batch.designs), *rows.shape[1:]),
                                                   rows.dtype)
                batch.results[name][shard.start:shard.stop] = rows
            else:
                error = None
                batch.workers.append(worker.name)
                batch.remaining -= 1
                finished = batch.remaining == 0 and not batch._finished
                if finished:
                    batch._finished = True
        if error is not None:
            self._fail(batch, self.failed_code, error)
        elif finished:
            batch.done(batch)

    def _fail(self, batch: Batch, code: int, message: str) -> None:
        with self._cond:
            if batch._finished:
                return
            batch._finished = True
            batch.error = (code, message)
            # Drop the batch's other queued shards: nobody waits for them any more.
            self._queue = [s for s in self._queue if s.batch is not batch]
            heapq.heapify(self._queue)
        self.log(f'batch failed: {message}')
        batch.done(batch)

    def _watch(self) -> None:
        """Fail queued batches when no worker has been up for ``unavailable_timeout`` s."""
        while True:
            with self._cond:
                if self._closed:
                    return
                waiting = bool(self._queue)
                workers = list(self._workers.values())
            now = self._clock()
            if not waiting or any(w.busy or w.up(now) for w in workers):
                self._starved_since = None
            elif self._starved_since is None:
                self._starved_since = now
            elif now - self._starved_since > self.unavailable_timeout:
                with self._cond:
                    pending = list(self._queue)
                    self._queue.clear()
                for batch in dict.fromkeys(s.batch for s in pending):
                    self._fail(batch, self.failed_code, f'no simulator reachable for '
                               f'{self.unavailable_timeout:g} s ({len(workers)} known)')
                self._starved_since = None
            time.sleep(0.2)
