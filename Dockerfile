# The calibration service image: the API (`handeye serve`) and the workers (`python -m worker`).
# Settings come at run time (compose's env_file: .env); none is baked in, and .dockerignore keeps
# .env out of the build context.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HANDEYE_DATA_DIR=/data

WORKDIR /app

# The CPU build of torch first, from its own index: the default wheel drags in CUDA (GBs).
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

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
