#!/bin/sh
# The official image runs Redis with protected mode off, since its clients are other containers.
# Debian's redis-server without a config file has it on, and would refuse the API and the workers
# (they connect from other addresses, with no password).
if [ "$1" = redis-server ]; then
    shift
    exec redis-server --protected-mode no "$@"
fi
exec "$@"
