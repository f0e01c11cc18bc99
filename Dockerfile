# hordewatch service image. Not built on the development machines (no Docker engine
# there); kept right by care: see README "Running in production".
FROM python:3.11-slim
WORKDIR /srv/hordewatch
COPY pyproject.toml README.md alembic.ini ./
COPY engine ./engine
COPY app ./app
COPY migrations ./migrations
COPY static ./static
# Editable, on purpose: app/migrations.py (and the dashboard) find migrations/ and static/
# beside app/; a plain install would put app/ in site-packages, away from them.
RUN pip install --no-cache-dir -e . \
    && useradd --system --home-dir /var/lib/hordewatch --create-home hordewatch
# Same BLAS threading as app/cli.py sets when unset.
ENV HORDEWATCH_HOST=0.0.0.0 \
    HORDEWATCH_PORT=8000 \
    HORDEWATCH_DATA_DIR=/var/lib/hordewatch \
    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
USER hordewatch
VOLUME /var/lib/hordewatch
EXPOSE 8000
# /ready: the database answers and its schema is at head (no credential needed).
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/ready', timeout=4).status != 200)"]
# SIGTERM: stop accepting, acknowledge what is being stored, final checkpoints, exit.
STOPSIGNAL SIGTERM
CMD ["hordewatch", "serve"]
