"""The RQ side of the service: the queue, the training task, the reaper, ``python -m worker``.

Importing this package (or :mod:`worker.queue`, :mod:`worker.reaper`) does not import torch; only
:mod:`worker.tasks` does, inside the worker process that runs the job.
"""
