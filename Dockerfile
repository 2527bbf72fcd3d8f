# ecoleaf application image: the API (`ecoleaf serve`) and the job worker (`ecoleaf worker`).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    ECOLEAF_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /srv/ecoleaf
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY migrations ./migrations
# Editable install keeps migrations/ beside the app package, where `ecoleaf migrate` finds them.
RUN pip install -e '.[postgres,celery]' \
 && useradd --system --uid 10001 --home-dir /srv/ecoleaf ecoleaf \
 && mkdir -p /data \
 && chown ecoleaf /data

USER ecoleaf
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"
CMD ["ecoleaf", "serve", "--host", "0.0.0.0", "--port", "8000"]
