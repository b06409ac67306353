# Two dsmloc replicas over PostgreSQL and an S3 store (SeaweedFS), behind HAProxy on port 8000.
#   docker compose -f docker-compose.cluster.yml up -d
# Each replica has its own volume (its frame cache); the scenes live in PostgreSQL + the bucket.
# Change the passwords (and deploy/seaweedfs-s3.json) before using this beyond a laptop.
x-dsmloc: &dsmloc
  build: .
  image: dsmloc:1.0.0
  environment: &dsmloc-env
    DSMLOC_DATABASE_URL: postgresql://dsmloc:change-me-db-password@postgres:5432/dsmloc
    DSMLOC_OBJECT_STORE: s3://dsmloc/scenes
    AWS_ENDPOINT_URL: http://seaweedfs:8333
    AWS_ACCESS_KEY_ID: dsmloc
    AWS_SECRET_ACCESS_KEY: change-me-s3-secret
    AWS_REGION: us-east-1
    DSMLOC_DATA_DIR: /data
    DSMLOC_CACHE_BYTES: "2147483648"
    DSMLOC_ONNX_THREADS: "2"
    DSMLOC_DEMO_SCENE: "false"
  restart: unless-stopped
  depends_on:
    postgres:
      condition: service_healthy
    seaweedfs:
      condition: service_started
  healthcheck:
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
    interval: 30s
    timeout: 5s
    start_period: 60s
    retries: 3

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: dsmloc
      POSTGRES_PASSWORD: change-me-db-password
      POSTGRES_DB: dsmloc
    volumes:
      - pg-data:/var/lib/postgresql/data
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "dsmloc"]
      interval: 5s
      timeout: 5s
      retries: 10

  seaweedfs:
    image: chrislusf/seaweedfs:latest
    command: ["server", "-dir=/data", "-s3", "-s3.port=8333", "-s3.config=/etc/seaweedfs/s3.json"]
    volumes:
      - s3-data:/data
      - ./deploy/seaweedfs-s3.json:/etc/seaweedfs/s3.json:ro
    restart: unless-stopped

  dsmloc-a:
    <<: *dsmloc
    environment:
      <<: *dsmloc-env
      DSMLOC_DEMO_SCENE: "true"     # one replica registers the demo scene once (the others share it)
    volumes:
      - cache-a:/data

  dsmloc-b:
    <<: *dsmloc
    volumes:
      - cache-b:/data

  lb:
    image: haproxy:2.8
    ports:
      - "8000:8000"
    volumes:
      - ./deploy/haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    depends_on:
      - dsmloc-a
      - dsmloc-b
    restart: unless-stopped

volumes:
  pg-data:
  s3-data:
  cache-a:
  cache-b:
