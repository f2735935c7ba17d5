# hydra-db: one image for the explorer, the workers and the HTTP service.
#   docker build -f docker/Dockerfile -t hydra-db .        (from the repository root)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    # numba's compiled-kernel cache must be writable; keep it in the container (warm after the first task)
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /app
COPY pyproject.toml README.md ./
COPY hydra_db ./hydra_db
# the folder service/ installs as the import package hydra_db_service (pyproject package-dir)
COPY service ./service
RUN pip install --no-cache-dir ".[postgres]" \
    && useradd --create-home --uid 1000 hydra
USER hydra
WORKDIR /home/hydra

ENTRYPOINT ["hydra-db"]
CMD ["--help"]
