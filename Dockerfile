# The calibration service image: the API (`handeye serve`) and the workers (`python -m worker`).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HANDEYE_DATA_DIR=/data

WORKDIR /app

# The CPU build of torch first, from its own index: the default wheel drags in CUDA (GBs).
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY . .
# Editable, so migrations/ stays beside the code that finds it (services/registry/migrate.py).
RUN pip install -e . \
    && useradd --create-home --uid 1000 handeye \
    && mkdir -p /data \
    && chown handeye /data

USER handeye
VOLUME /data
EXPOSE 8000

CMD ["handeye", "serve", "--host", "0.0.0.0", "--port", "8000"]
