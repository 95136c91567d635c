"""The HTTP API: thin routes over the registry, the queue and :mod:`services.serving.predict`."""
