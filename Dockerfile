# The calibration service image: the API (`handeye serve`) and the workers (`python -m worker`).
# Settings come at run time (compose's env_file: .env); none is baked in, and .dockerignore keeps
# .env out of the build context.
#
# Build arguments; their defaults are what `docker compose up --build` uses:
#   BASE_IMAGE        an image with python3 (3.11+) and its venv module. CI on a machine that can
#                     pull no image builds FROM a Debian bookworm made by debootstrap
#                     (scripts/make_base_image.sh).
#   TORCH_INDEX_URL   the index torch's CPU build comes from.
#   TORCH_FIND_LINKS  optional: a URL (or directory) of wheels pip looks in as well; CI serves its
#                     machine's torch 2.13.0+cpu wheel this way (scripts/ci_docker.sh).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=

# /opt/venv first on PATH: `python`, `pip` and `handeye` are the venv's whatever python3 the base
# has (python:3.11-slim's in /usr/local/bin, Debian's in /usr/bin, which has no `python`).
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    HANDEYE_DATA_DIR=/data

WORKDIR /app
RUN python3 -m venv /opt/venv

# The CPU build of torch first, from its own index: the default wheel drags in CUDA (GBs).
RUN pip install torch==2.13.0 --index-url "$TORCH_INDEX_URL" ${TORCH_FIND_LINKS:+--find-links "$TORCH_FIND_LINKS"}

# Then the dependencies, read from pyproject.toml alone (and the build backend, for the last step):
# this layer is built again only when pyproject.toml changes, not on every change to the code.
COPY pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb')); print(*p['build-system']['requires'], *p['project']['dependencies'], sep=chr(10))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

# The code last (editable: the image's code is the tree it was built from; the migrations are
# package data, services/registry/migrations); --no-deps and --no-build-isolation: all it needs
# is installed above, so this step downloads nothing and takes seconds.
COPY . .
RUN pip install --no-deps --no-build-isolation -e . \
    && useradd --create-home --uid 1000 handeye \
    && mkdir -p /data \
    && chown handeye /data

USER handeye
VOLUME /data
EXPOSE 8000

CMD ["handeye", "serve", "--host", "0.0.0.0", "--port", "8000"]
