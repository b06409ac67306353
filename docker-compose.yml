services:
  dsmloc:
    build: .
    image: dsmloc:1.0.0
    ports:
      - "8000:8000"
    environment:
      DSMLOC_DATA_DIR: /data
      DSMLOC_ONNX_THREADS: "2"
      DSMLOC_LOG_LEVEL: info
    volumes:
      - dsmloc-data:/data
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 30s
      timeout: 5s
      start_period: 60s
      retries: 3

volumes:
  dsmloc-data:
