# Production-like stack on one machine: PostgreSQL, Redis, the API (migrations on
# start), the dispatcher, two simulated-robot workers and Flower.
# Secrets come from the environment or an .env file next to this one:
#   TRIFINGER_TOKEN_PEPPER, POSTGRES_PASSWORD, ROBOT_TOKEN_SIM_1, ROBOT_TOKEN_SIM_2
# Robot tokens: `docker compose run --rm api trifinger-cluster robots add sim-1`.
name: trifinger-cluster

x-server-env: &server-env
  TRIFINGER_ENVIRONMENT: production
  TRIFINGER_DATABASE_URL: postgresql+psycopg://trifinger:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/trifinger
  TRIFINGER_BROKER_URL: redis://redis:6379/0
  TRIFINGER_ARTIFACT_DIR: /var/lib/trifinger/artifacts
  TRIFINGER_TOKEN_PEPPER: ${TRIFINGER_TOKEN_PEPPER:?set TRIFINGER_TOKEN_PEPPER}

x-worker: &worker
  build:
    context: ..
    dockerfile: docker/Dockerfile.worker
  image: trifinger-cluster-worker:latest
  restart: unless-stopped
  depends_on:
    api:
      condition: service_healthy
    redis:
      condition: service_healthy
  security_opt:
    - seccomp=unconfined
    - apparmor=unconfined
  cap_add:
    - SYS_ADMIN
  # Per-job limits need the worker to create cgroups (memory, pids, cpu) for each job's
  # sandbox and to mount its capped workspace: the cgroup tree must be writable here.
  # Untested in this repository's CI (no Docker engine there); see docker/README.md.
  cgroup: host
  healthcheck:
    test: ["CMD-SHELL", "celery -A trifinger_cluster.worker.celery_app inspect ping -d robot.$$ROBOT_NAME@$$HOSTNAME || exit 1"]
    interval: 30s
    timeout: 10s
    retries: 3

services:
  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_DB: trifinger
      POSTGRES_USER: trifinger
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U trifinger -d trifinger"]
      interval: 5s
      timeout: 3s
      retries: 10

  redis:
    image: redis:7
    restart: unless-stopped
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile.api
    image: trifinger-cluster-api:latest
    restart: unless-stopped
    environment: *server-env
    ports:
      - "8000:8000"
    volumes:
      - artifacts:/var/lib/trifinger/artifacts
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      timeout: 3s
      retries: 5

  dispatcher:
    image: trifinger-cluster-api:latest
    restart: unless-stopped
    command: ["trifinger-cluster", "dispatcher"]
    environment: *server-env
    depends_on:
      api:
        condition: service_healthy

  worker-sim-1:
    <<: *worker
    environment:
      ROBOT_NAME: sim-1
      TRIFINGER_BROKER_URL: redis://redis:6379/0
      TRIFINGER_WORKER_SERVER_URL: http://api:8000
      TRIFINGER_WORKER_ROBOT_TOKEN: ${ROBOT_TOKEN_SIM_1:?set ROBOT_TOKEN_SIM_1}
      TRIFINGER_WORKER_QUEUE: robot.sim-1
      # containers do not share the uid lock folder: give each worker its own uid range
      TRIFINGER_WORKER_SANDBOX_UID_FIRST: "70000"
    volumes:
      - jobs-sim-1:/var/lib/trifinger-worker/jobs
      - /sys/fs/cgroup:/sys/fs/cgroup:rw

  worker-sim-2:
    <<: *worker
    environment:
      ROBOT_NAME: sim-2
      TRIFINGER_BROKER_URL: redis://redis:6379/0
      TRIFINGER_WORKER_SERVER_URL: http://api:8000
      TRIFINGER_WORKER_ROBOT_TOKEN: ${ROBOT_TOKEN_SIM_2:?set ROBOT_TOKEN_SIM_2}
      TRIFINGER_WORKER_QUEUE: robot.sim-2
      TRIFINGER_WORKER_SANDBOX_UID_FIRST: "70064"
    volumes:
      - jobs-sim-2:/var/lib/trifinger-worker/jobs
      - /sys/fs/cgroup:/sys/fs/cgroup:rw

  flower:
    image: mher/flower:2.0
    restart: unless-stopped
    command: ["celery", "--broker=redis://redis:6379/0", "flower", "--port=5555"]
    ports:
      - "5555:5555"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "wget -qO- http://127.0.0.1:5555/healthcheck || exit 1"]
      interval: 30s
      timeout: 5s
      retries: 3

volumes:
  postgres-data:
  redis-data:
  artifacts:
  jobs-sim-1:
  jobs-sim-2:
