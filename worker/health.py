"""``python -m worker.health``: exit 0 if a worker on this host is registered and alive in Redis
(RQ drops a worker's registration when its heartbeat lapses). The compose health check."""

from __future__ import annotations

import socket
import sys

from redis.exceptions import RedisError
from rq import Worker

from services.settings import get_settings
from worker.queue import job_queue, redis_connection


def main() -> int:
    settings = get_settings()
    try:
        connection = redis_connection(settings)
        workers = Worker.all(queue=job_queue(settings, connection))
    except RedisError as exc:
        print(f"redis unreachable: {exc}", file=sys.stderr)
        return 1
    mine = [w.name for w in workers if w.hostname == socket.gethostname()]
    print(", ".join(mine) or f"no worker of host {socket.gethostname()} on queue {settings.queue_name}")
    return 0 if mine else 1


if __name__ == "__main__":
    raise SystemExit(main())
