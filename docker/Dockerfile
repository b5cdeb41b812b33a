# scourwatch: one image for the monitoring service and the simulator (the external party).
FROM python:3.11-slim AS base
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
COPY pyproject.toml constraints.txt README.md LICENSE ./
COPY scourwatch ./scourwatch
COPY service ./service
COPY simulator ./simulator
COPY storage ./storage
RUN pip install -c constraints.txt . \
 && useradd --create-home --uid 10001 scourwatch \
 && mkdir -p /data && chown scourwatch /data
USER scourwatch
ENV SCOURWATCH_DATA_DIR=/data
EXPOSE 8000
ENTRYPOINT ["scourwatch"]
# creates or migrates the database under /data; it refuses to listen beyond loopback until a
# token exists: on a new volume first `docker run -v scourwatch:/data IMAGE db upgrade`, then
# `docker run -v scourwatch:/data IMAGE token create --role admin` (docs/operations.md, "Docker")
CMD ["serve", "--upgrade", "--host", "0.0.0.0", "--port", "8000"]
