"""``python -m worker`` (or ``handeye worker``): one RQ worker on the ``HANDEYE_QUEUE_NAME`` queue.

It is RQ's SimpleWorker (``worker/rq_worker.py``): each job runs in this process, never in a forked
work-horse, so torch is never initialised in a parent and then used in a fork (which can hang),
and it outlives Redis outages. Torch runs on one thread; scale by running more workers
(``docker compose up --scale worker=4``), on as many hosts as share the Redis and the database.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import uuid

# Before numpy or torch start their thread pools: one worker process, one compute thread.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# torch's compiler, which the first Adam optimiser imports: 1.7 s of the first job's clock otherwise
import torch._dynamo  # noqa: E402,F401

from services.registry.db import make_engine, make_sessionmaker  # noqa: E402
from services.registry.migrate import upgrade  # noqa: E402
from services.registry.pending import register_pending  # noqa: E402
from services.runtime import freeze_start_up_heap  # noqa: E402
from services.settings import configure_logging, get_settings  # noqa: E402
from worker.queue import job_queue, redis_connection  # noqa: E402
from worker.reaper import Reaper  # noqa: E402
from worker.rq_worker import Worker, work  # noqa: E402
from worker.tasks import run_job  # noqa: E402,F401  (torch and MuJoCo load now, not at the first job)

log = logging.getLogger("handeye.worker")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m worker", description=__doc__.split("\n")[0])
    parser.add_argument("--burst", action="store_true", help="exit once the queue is empty")
    args = parser.parse_args(argv)

    settings = get_settings()
    configure_logging(settings)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.database_url, settings.sqlite_busy_timeout_s)
    upgrade(engine)
    connection = redis_connection(settings)
    queue = job_queue(settings, connection)
    sessions = make_sessionmaker(engine)
    register_pending(sessions, settings.data_dir)  # models a past run of this worker kept on disk
    reaper = Reaper(sessions, queue, settings, kept_models=settings.data_dir)
    reaper.start()
    name = f"handeye.{socket.gethostname()}.{os.getpid()}.{uuid.uuid4().hex[:6]}"
    log.info("worker starting", extra={"worker": name, "queue": settings.queue_name})
    worker = Worker([queue], connection=connection, name=name, registration_check_s=settings.heartbeat_s)
    freeze_start_up_heap()  # jobs run in this process: their collections skip its start-up
    try:
        work(worker, burst=args.burst, logging_level=settings.log_level.upper())
    finally:
        reaper.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
