# hordewatch service image. Not built on the development machines (no Docker engine
# there); kept right by care: see README "Docker".
FROM python:3.11-slim
WORKDIR /srv/hordewatch
COPY pyproject.toml README.md alembic.ini ./
COPY engine ./engine
COPY app ./app
COPY migrations ./migrations
COPY static ./static
RUN pip install --no-cache-dir .
ENV HORDEWATCH_HOST=0.0.0.0 \
    HORDEWATCH_PORT=8000 \
    HORDEWATCH_DATA_DIR=/var/lib/hordewatch
VOLUME /var/lib/hordewatch
EXPOSE 8000
CMD ["hordewatch", "serve"]
