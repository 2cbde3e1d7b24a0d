# docker compose -f docker/compose.yaml up lsp            (model in ./models/lsp.onnx)
# docker compose -f docker/compose.yaml run --rm train lsp-train --help
services:
  lsp:
    build:
      context: ..
      dockerfile: docker/Dockerfile.service
    image: lsp-serve:latest
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - ../models:/models:ro
    environment:
      LSP_MODEL_PATH: /models/lsp.onnx
      LSP_THREADS: "${LSP_THREADS:-2}"
      LSP_MAX_BATCH: "${LSP_MAX_BATCH:-32}"
      LSP_MAX_WAIT_MS: "${LSP_MAX_WAIT_MS:-5}"
      # Passed through only when set in the shell: an empty LSP_TOKEN is refused at startup.
      LSP_TOKEN:
    read_only: true
    tmpfs:
      - /tmp
    stop_grace_period: 35s
    restart: unless-stopped

  train:
    build:
      context: ..
      dockerfile: docker/Dockerfile.train
    image: lsp-fumet-train:latest
    profiles: ["train"]
    shm_size: 8g
    volumes:
      - ../data:/data:ro
      - ../runs:/runs
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
