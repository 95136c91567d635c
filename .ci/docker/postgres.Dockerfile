# PostgreSQL for CI's Docker stack (scripts/ci_docker.sh), where postgres:17-alpine cannot be
# pulled: Debian bookworm's PostgreSQL 15 on the local base image (scripts/make_base_image.sh), with
# an entrypoint that sets up a new data directory from the official image's POSTGRES_* variables.
ARG BASE_IMAGE=handeye-ci/debian-bookworm
FROM ${BASE_IMAGE}

# No cluster from the package's postinst: the entrypoint makes one in the volume.
RUN mkdir -p /etc/postgresql-common \
    && echo 'create_main_cluster = false' > /etc/postgresql-common/createcluster.conf \
    && apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends postgresql-15 \
    && rm -rf /var/lib/apt/lists/* \
    && mkdir -p /var/lib/postgresql/data /run/postgresql \
    && chown postgres:postgres /var/lib/postgresql/data /run/postgresql \
    && chmod 0700 /var/lib/postgresql/data

ENV PATH=/usr/lib/postgresql/15/bin:$PATH \
    PGDATA=/var/lib/postgresql/data
COPY postgres-entrypoint.sh /usr/local/bin/
USER postgres
EXPOSE 5432
# PostgreSQL's fast shutdown (the official image's choice too): SIGTERM would wait for clients.
STOPSIGNAL SIGINT
ENTRYPOINT ["postgres-entrypoint.sh"]
