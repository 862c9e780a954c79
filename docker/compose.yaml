# The service against the host's SocketCAN (vcan0 by default; see docker/README.md for the vcan set-up).
#   docker compose -f docker/compose.yaml up --build
#   MRR_HIL_SIM=none MRR_HIL_CHANNEL=can0 docker compose -f docker/compose.yaml up   # the real robot on can0
services:
  mrr-hil:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: mrr-hil:0.1.0
    network_mode: host            # SocketCAN interfaces live in the host's network namespace
    restart: unless-stopped
    environment:
      MRR_HIL_BUS: socketcan
      MRR_HIL_CHANNEL: ${MRR_HIL_CHANNEL:-vcan0}
      # realtime: the emulated robot runs in the container on the same vcan; none: a real robot (or
      # `mrr-hil sim` elsewhere) is on the bus
      MRR_HIL_SIM: ${MRR_HIL_SIM:-realtime}
      MRR_HIL_HOST: ${MRR_HIL_HOST:-127.0.0.1}
      MRR_HIL_PORT: ${MRR_HIL_PORT:-8000}
      MRR_HIL_DATA_DIR: /data
      # empty: a token is generated into /data/api_token at first start and printed once (docker compose logs)
      MRR_HIL_API_TOKEN: ${MRR_HIL_API_TOKEN:-}
    volumes:
      - mrr-hil-data:/data
    cap_add:
      - SYS_NICE                  # lets the control loop raise its own scheduling priority, if configured
    stop_signal: SIGTERM          # uvicorn shuts down: the running task is stopped safely and recorded
    stop_grace_period: 20s

volumes:
  mrr-hil-data:
