# mrr-hil: the HIL service (API + control loop + emulated robot) for a Linux host with SocketCAN.
# Build from the repository root:  docker build -f docker/Dockerfile -t mrr-hil:0.1.0 .
# Run with docker/compose.yaml (host networking: the container sees the host's vcan0/can0).
FROM python:3.11.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MRR_HIL_DATA_DIR=/data

# No system packages: the wheels (mujoco, numpy, scipy, python-can) bring their own libraries and the
# service never renders (libmujoco links only libc/libm/libdl/libpthread).
WORKDIR /app
COPY pyproject.toml README.md docker/constraints.txt ./
COPY firmware_interface ./firmware_interface
COPY mrr_hil ./mrr_hil
COPY sim ./sim
COPY api ./api
RUN pip install --no-compile -c constraints.txt . && rm constraints.txt

RUN useradd --system --uid 10001 --home-dir /data mrr \
 && mkdir -p /data && chown mrr /data
USER mrr
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/health' % os.environ.get('MRR_HIL_PORT', '8000'), timeout=2)" || exit 1

# Binds 127.0.0.1 by default: with network_mode host that is the host's loopback.
# Without host networking, set MRR_HIL_HOST=0.0.0.0 and publish the port (and set a token you trust).
ENTRYPOINT ["mrr-hil"]
CMD ["serve"]
