# export SCOURWATCH_ADMIN_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')
# export SCOURWATCH_INGEST_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')
# docker compose -f docker/compose.yaml up
# PostgreSQL, the monitoring service (migrations, the two tokens stored, then serve) and the
# simulator playing the external party live against it: it registers the bridge with the admin
# token and posts the paper's blind test with the ingest token. The dashboard is then at
# http://127.0.0.1:8000/ (log in with the admin token: an ingest token only posts events;
# tests/test_docker_compose.py runs these same commands outside Docker).
name: scourwatch
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: scourwatch
      POSTGRES_PASSWORD: scourwatch
      POSTGRES_DB: scourwatch
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U scourwatch -d scourwatch"]
      interval: 5s
      timeout: 3s
      retries: 20

  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      SCOURWATCH_DATABASE_URL: postgresql+psycopg://scourwatch:scourwatch@postgres:5432/scourwatch
      SCOURWATCH_ADMIN_TOKEN: ${SCOURWATCH_ADMIN_TOKEN:?set SCOURWATCH_ADMIN_TOKEN to 32 or more random characters}
      SCOURWATCH_INGEST_TOKEN: ${SCOURWATCH_INGEST_TOKEN:?set SCOURWATCH_INGEST_TOKEN to 32 or more random characters}
    entrypoint: ["sh", "-c"]
    command:
      - >-
        scourwatch db upgrade
        && scourwatch token create --role admin --name compose-admin --from-env SCOURWATCH_ADMIN_TOKEN
        && scourwatch token create --role ingest --name compose-simulator --from-env SCOURWATCH_INGEST_TOKEN
        && exec scourwatch serve --host 0.0.0.0 --port 8000 --workers 2
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 5s
      timeout: 3s
      retries: 20

  simulator:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command:
      - play
      - --url
      - http://service:8000
      - --token
      - ${SCOURWATCH_INGEST_TOKEN:?set SCOURWATCH_INGEST_TOKEN to 32 or more random characters}
      - --admin-token
      - ${SCOURWATCH_ADMIN_TOKEN:?set SCOURWATCH_ADMIN_TOKEN to 32 or more random characters}
      - --scenario
      - paper-blind-test
      - --rate
      - "2"
    depends_on:
      service:
        condition: service_healthy

volumes:
  pgdata:
