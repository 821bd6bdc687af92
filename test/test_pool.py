"""The evaluator's pool scheduler without DDS: shards, order, retries, fast failure."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from diffdesign_ros.nodes.pool import Pool, ShardFailed, WorkerDown

FAILED = 4


def energy_of(designs: np.ndarray) -> np.ndarray:
    """Return a stand-in energy that identifies each row: its first value times 10."""
    return designs[:, 0] * 10.0


def worker(log: list, name: str, delay: float = 0.0, fail=None, barrier=None):
    """Make a worker call that records what it ran and optionally fails.

    With ``barrier`` a call returns only once every party holds a shard: no worker can take a
    second shard before the others took theirs, however the threads are scheduled.
    """
    def call(_payload, designs):
        log.append((name, len(designs)))
        if fail is not None:
            fail(designs)
        if barrier is not None:
            barrier.wait(timeout=30)
        time.sleep(delay)
        return {'energies': energy_of(designs), 'rows': designs.copy()}
    return call


class Waiter:
    """Collect finished batches; wait for them with a generous timeout."""

    def __init__(self) -> None:
        """Start empty."""
        self.batches: list = []
        self.event = threading.Event()
        self.lock = threading.Lock()

    def __call__(self, batch) -> None:
        """Record one finished batch."""
        with self.lock:
            self.batches.append(batch)
        self.event.set()

    def wait(self, n: int = 1, timeout: float = 30.0) -> list:
        """Return the first n finished batches."""
        deadline = time.monotonic() + timeout
        while True:
            with self.lock:
                if len(self.batches) >= n:
                    return list(self.batches)
            assert time.monotonic() < deadline, f'only {len(self.batches)} of {n} finished'
            self.event.wait(0.05)
            self.event.clear()


def designs(n: int, d: int = 3) -> np.ndarray:
    """Designs whose first column is their index."""
    x = np.random.default_rng(n).uniform(size=(n, d))
    x[:, 0] = np.arange(n)
    return x


def test_a_batch_is_spread_over_the_workers_and_comes_back_in_design_order():
    log: list = []
    pool = Pool(failed_code=FAILED, shard_size=64)
    barrier = threading.Barrier(3)  # a pool that left a worker idle breaks it (time out)
    for name, delay in (('a', 0.05), ('b', 0.0), ('c', 0.02)):
        pool.add_worker(name, worker(log, name, delay, barrier=barrier))
    done = Waiter()
    x = designs(32)
    pool.submit('task', x, done)
    (batch,) = done.wait()
    assert batch.error is None
    np.testing.assert_array_equal(batch.results['energies'], energy_of(x))
    np.testing.assert_array_equal(batch.results['rows'], x)
    assert sorted(n for _, n in log) == [10, 11, 11]  # ceil(32 / 3) per shard
    assert sorted(batch.workers) == ['a', 'b', 'c']
    pool.close()


def test_shard_size_caps_the_shards():
    log: list = []
    pool = Pool(failed_code=FAILED, shard_size=4)
    pool.add_worker('a', worker(log, 'a'))
    done = Waiter()
    pool.submit(None, designs(10), done)
    (batch,) = done.wait()
    assert [n for _, n in log] == [4, 4, 2] and batch.error is None
    pool.close()


def test_a_shard_whose_worker_goes_down_is_rerun_on_another():
    log: list = []
    pool = Pool(failed_code=FAILED, shard_size=64, retry_pause=30.0)

    def gone(_designs):
        raise WorkerDown('simulator disappeared')

    pool.add_worker('dead', worker(log, 'dead', fail=gone))
    pool.add_worker('alive', worker(log, 'alive', delay=0.05))
    done = Waiter()
    x = designs(16)
    pool.submit(None, x, done)
    (batch,) = done.wait()
    assert batch.error is None and batch.retries == 1
    assert batch.workers == ['alive', 'alive']
    np.testing.assert_array_equal(batch.results['energies'], energy_of(x))
    pool.close()


class FakeClock:
    """A clock the test sets; it counts its reads so a test can wait for the watchdog's."""

    def __init__(self) -> None:
        """Start at 0 s with no read."""
        self.now, self.reads = 0.0, 0
        self.cond = threading.Condition()

    def __call__(self) -> float:
        """Return the time set, counting the watchdog's reads."""
        with self.cond:
            if threading.current_thread().name == 'pool-watchdog':
                self.reads += 1
                self.cond.notify_all()
            return self.now

    def wait_reads(self, n: int) -> None:
        """Block until the watchdog has read the clock ``n`` more times (a 30 s hang guard)."""
        with self.cond:
            want = self.reads + n
            assert self.cond.wait_for(lambda: self.reads >= want, timeout=30), 'clock unread'


def test_no_worker_up_fails_the_batch_after_unavailable_timeout_not_before():
    up = {'a': False}
    clock = FakeClock()
    pool = Pool(failed_code=FAILED, unavailable_timeout=0.5, clock=clock)
    pool.add_worker('a', worker([], 'a'), ready=lambda: up['a'])
    done = Waiter()
    pool.submit(None, designs(4), done)
    clock.wait_reads(5)  # the watchdog has looked several times at t = 0: starved since 0
    clock.now = 0.5
    clock.wait_reads(5)  # at the timeout, not past it
    assert not done.batches and pool.queued() == 1  # still waiting for a worker
    clock.now = 0.51
    (batch,) = done.wait(timeout=30)
    assert batch.error[0] == FAILED and 'no simulator reachable for 0.5 s' in batch.error[1]
    assert pool.queued() == 0
    pool.close()


def test_a_worker_that_comes_back_takes_the_queued_shards():
    up = {'a': False}
    log: list = []
    pool = Pool(failed_code=FAILED, unavailable_timeout=30.0)
    pool.add_worker('a', worker(log, 'a'), ready=lambda: up['a'])
    done = Waiter()
    pool.submit(None, designs(4), done)
    time.sleep(0.5)
    assert not done.batches and pool.queued() == 1
    up['a'] = True  # the simulator restarted
    (batch,) = done.wait()
    assert batch.error is None and log == [('a', 4)]
    pool.close()


def test_a_failed_request_fails_its_batch_with_its_code_and_drops_its_other_shards():
    log: list = []

    def bad(_designs):
        raise ShardFailed(2, 'design outside the bounds')

    pool = Pool(failed_code=FAILED, shard_size=2)
    pool.add_worker('a', worker(log, 'a', fail=bad))
    done = Waiter()
    pool.submit(None, designs(8), done)
    (batch,) = done.wait()
    assert batch.error == (2, 'design outside the bounds')
    time.sleep(0.3)
    assert len(log) == 1 and pool.queued() == 0 and len(done.batches) == 1
    pool.close()


def test_a_shard_fails_after_max_attempts():
    def gone(_designs):
        raise WorkerDown('timed out')

    pool = Pool(failed_code=FAILED, max_attempts=2, retry_pause=0.0)
    pool.add_worker('a', worker([], 'a', fail=gone))
    done = Waiter()
    pool.submit(None, designs(3), done)
    (batch,) = done.wait()
    assert batch.error[0] == FAILED and '2 attempts failed' in batch.error[1]
    pool.close()


def test_many_concurrent_batches_each_finish_exactly_once_with_their_own_rows():
    pool = Pool(failed_code=FAILED, shard_size=3)
    for name in 'abc':
        pool.add_worker(name, worker([], name))
    done = Waiter()
    inputs = [designs(n) + 100 * n for n in range(1, 41)]
    threads = [threading.Thread(target=pool.submit, args=(i, x, done))
               for i, x in enumerate(inputs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    batches = done.wait(len(inputs))
    time.sleep(0.2)
    assert len(done.batches) == len(inputs)
    by_payload = {b.payload: b for b in batches}
    for i, x in enumerate(inputs):
        np.testing.assert_array_equal(by_payload[i].results['rows'], x)
    pool.close()


def test_close_fails_what_is_queued_and_bad_input_is_refused():
    pool = Pool(failed_code=FAILED)
    pool.add_worker('a', worker([], 'a'), ready=lambda: False)
    done = Waiter()
    pool.submit(None, designs(2), done)
    pool.close()
    (batch,) = done.wait()
    assert batch.error == (FAILED, 'the evaluator is shutting down')
    with pytest.raises(RuntimeError, match='closed'):
        pool.submit(None, designs(2), done)
    with pytest.raises(ValueError, match='non-empty'):
        Pool(failed_code=FAILED).submit(None, np.zeros((0, 3)), done)
    with pytest.raises(ValueError):
        Pool(failed_code=FAILED, shard_size=0)


def _goals_in_turn(n_goals: int, iterations: int, priority) -> list[int]:
    """Run goals that submit their next batch when the last one is done, on one worker.

    As a design server's goals do. Returns, per goal, how many batches had finished (all
    goals' together) when its last one did.
    """
    pool = Pool(failed_code=FAILED)
    count, finished, lock, all_done = [0], {}, threading.Lock(), threading.Event()

    def start(goal: int, left: int) -> None:
        def done(_batch) -> None:
            with lock:
                count[0] += 1
                if left == 1:
                    finished[goal] = count[0]
                    if len(finished) == n_goals:
                        all_done.set()
            if left > 1:
                start(goal, left - 1)
        pool.submit(None, designs(2), done, priority=priority(goal))

    gate = threading.Event()  # every goal's first batch is queued before any runs
    pool.add_worker('w', lambda _p, x: (gate.wait(30), {'energies': energy_of(x)})[1])
    for g in range(n_goals):
        start(g, iterations)
    gate.set()
    assert all_done.wait(30), finished
    pool.close()
    return [finished[g] for g in range(n_goals)]


def test_goals_are_served_first_come_first_served_with_arrival_priorities():
    """One worker, 4 goals of 5 batches: served by arrival number or in lockstep (FIFO).

    By arrival number goal k is done after 5 (k + 1) batches, the first after 5 of 20.
    """
    assert _goals_in_turn(4, 5, priority=lambda g: g) == [5, 10, 15, 20]
    assert _goals_in_turn(4, 5, priority=lambda g: 0) == [17, 18, 19, 20]


def test_arrival_order_numbers_runs_once_and_keeps_bounded_memory():
    from diffdesign_ros.nodes.pool import ArrivalOrder

    order = ArrivalOrder(keep=3)
    assert [order('a'), order('b'), order('a'), order(''), order(''), order('b')] == \
        [0, 1, 0, 2, 3, 1]
    for i in range(10):
        order(f'run{i}')
    assert len(order._seen) == 3 and order('run9') == 13
