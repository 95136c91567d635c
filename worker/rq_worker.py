"""The RQ worker of a handeye worker process, made to outlive Redis: stopped, restarted empty or
unreachable for a while, Redis coming back finds the same process registered and taking jobs, with
nothing restarted by hand (docs/operations.md, "Redis back").

RQ alone does neither: its work loop quits on the first Redis error outside its blocking dequeue
(a job ending while Redis is down), and a worker's registration is written once at start-up, so a
Redis that restarts empty forgets the worker (its heartbeat then re-creates the worker's hash with
only ``last_heartbeat``, but neither of the sets RQ lists workers by).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from redis import Redis
from redis.exceptions import RedisError
from rq import SimpleWorker
from rq.exceptions import StopRequested
from rq.worker_registration import WORKERS_BY_QUEUE_KEY

log = logging.getLogger("handeye.worker")

REDIS_WAIT_MAX_S = 10.0  # the longest pause between two pings of a Redis that is down


class Worker(SimpleWorker):
    """RQ's SimpleWorker (each job runs in this process: torch is never used across a fork) that
    keeps its registration in Redis, and whose command listener wakes every second (RQ's waits 60 s,
    and its SIGTERM handling joins that thread, so an idle worker took up to a minute to exit)."""

    def __init__(self, *args: Any, registration_check_s: float = 5.0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.registration_check_s = registration_check_s
        self.stop_asked = False  # SIGTERM or SIGINT seen: RQ's own flag misses an idle worker's stop
        self._keeper: _RegistrationKeeper | None = None

    def subscribe(self) -> None:
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        # RQ annotates the attribute as None, though it assigns this same thread to it.
        self.pubsub_thread = self.pubsub.run_in_thread(  # type: ignore[assignment]
            sleep_time=1, daemon=True, exception_handler=self._pubsub_exception_handler
        )

    def request_stop(self, signum: Any, frame: Any) -> None:
        self.stop_asked = True
        super().request_stop(signum, frame)

    def register_birth(self) -> None:
        # The name is this process's own (host, pid, random suffix): a live key under it is one a
        # teardown left when it could not reach Redis to record the death, not another worker's.
        self.connection.delete(self.key)
        super().register_birth()

    def bootstrap(self, *args: Any, **kwargs: Any) -> None:
        super().bootstrap(*args, **kwargs)
        self._keeper = _RegistrationKeeper(self, self.registration_check_s)
        self._keeper.start()

    def teardown(self) -> None:
        if self._keeper is not None:
            self._keeper.stop()  # before the death is recorded, so it cannot register us again
            self._keeper = None
        try:
            super().teardown()
        except RedisError:
            # Redis is down: the death goes unrecorded (the key expires by itself), but the
            # listener thread must end here, or every outage would leave one more behind.
            if self.pubsub_thread is not None:
                self.pubsub_thread.stop()
                self.pubsub_thread.join(timeout=2)
            raise

    def registered(self) -> bool:
        """Whether Redis lists this worker as RQ's own registration does: its hash with a birth, and
        its key in ``rq:workers`` and in each of its queues' worker sets (``Worker.all`` and
        ``/healthz`` read those sets). The hash alone says nothing: RQ's heartbeat re-creates it,
        with only ``last_heartbeat``, on a Redis that restarted empty."""
        with self.connection.pipeline() as pipeline:
            pipeline.hexists(self.key, "birth")
            pipeline.sismember(self.redis_workers_keys, self.key)
            for name in self.queue_names():
                pipeline.sismember(WORKERS_BY_QUEUE_KEY % name, self.key)
            return all(pipeline.execute())

    def register_again(self) -> None:
        """Write this worker's registration anew (Redis restarted empty, or was flushed)."""
        self.register_birth()
        self.set_state(self.get_state())


class _RegistrationKeeper(threading.Thread):
    """Every ``interval_s``, registers the worker again if Redis has lost it: the health check
    (``python -m worker.health``) and ``/healthz`` count it within one check of Redis coming back,
    even while it runs a job."""

    def __init__(self, worker: Worker, interval_s: float) -> None:
        super().__init__(name="handeye-registration", daemon=True)
        self.worker, self.interval_s = worker, interval_s
        self._stopping = threading.Event()

    def run(self) -> None:
        while not self._stopping.wait(self.interval_s):
            try:
                if not self.worker.registered():
                    self.worker.register_again()
                    log.warning(
                        "Redis had lost this worker's registration (restarted or flushed); registered again",
                        extra={"worker": self.worker.name},
                    )
            except RedisError:
                pass  # Redis still down: the next check tries again

    def stop(self) -> None:
        self._stopping.set()
        self.join(timeout=5)


def work(worker: Worker, *, burst: bool, logging_level: str) -> None:
    """RQ's work loop, started again each time it ends on a Redis error, once Redis answers: until
    the worker is asked to stop (or, with ``burst``, finds the queue empty)."""
    while True:
        try:
            worker.work(burst=burst, logging_level=logging_level, with_scheduler=False)
        except RedisError as exc:  # RQ's teardown could not record the worker's death
            log.warning("Redis unreachable as the work loop ended: %s", exc, extra={"worker": worker.name})
        except StopRequested:
            return
        if burst or worker.stop_asked:
            return
        log.warning(
            "RQ's work loop ended on a Redis error; taking jobs again once Redis answers",
            extra={"worker": worker.name},
        )
        try:
            _wait_for_redis(worker.connection)
        except StopRequested:  # SIGTERM while waiting: RQ's handler raises it in this thread
            return
        if worker.stop_asked:
            return


def _wait_for_redis(connection: Redis) -> None:
    pause_s = 0.5
    while True:
        try:
            connection.ping()
            return
        except RedisError:
            time.sleep(pause_s)
            pause_s = min(2 * pause_s, REDIS_WAIT_MAX_S)
