# Redis for CI's Docker stack (scripts/ci_docker.sh), where redis:7-alpine cannot be pulled:
# Debian bookworm's redis-server (7.0) on the local base image (scripts/make_base_image.sh).
ARG BASE_IMAGE=handeye-ci/debian-bookworm
FROM ${BASE_IMAGE}

RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends redis-server \
    && rm -rf /var/lib/apt/lists/* \
    && mkdir -p /data \
    && chown redis:redis /data

COPY redis-entrypoint.sh /usr/local/bin/
# As in the official image: the working directory (where --appendonly writes) is the volume.
WORKDIR /data
USER redis
EXPOSE 6379
ENTRYPOINT ["redis-entrypoint.sh"]
CMD ["redis-server"]
