# syntax=docker/dockerfile:1
# The LAUV terrain-navigation processes (lauv-sim, lauv-autopilot, lauv-monitor, lauv-sitl) and the
# evaluation campaigns (lauv-campaign, lauv-reproduce; `dask scheduler` / `dask worker`) in one
# image. Build from the repository root (docker/compose.yaml does this):
#
#   docker build -f docker/Dockerfile -t lauv-terrain-nav .
#
# Slim Python base: numpy, scipy, pyproj, rasterio, netCDF4 and eclipse-zenoh all ship manylinux
# wheels, so no compiler is needed.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    XDG_STATE_HOME=/var/lib/lauv

# A fixed non-root user; the state directory (parameters, tlogs) belongs to it and is the volume.
RUN groupadd --system --gid 10001 lauv \
 && useradd --system --uid 10001 --gid lauv --home-dir /var/lib/lauv --shell /usr/sbin/nologin lauv \
 && mkdir -p /var/lib/lauv/lauv-autopilot \
 && chown -R lauv:lauv /var/lib/lauv

WORKDIR /opt/lauv
# Only what the package needs (docker/Dockerfile.dockerignore keeps .venv, .git and outputs out).
COPY pyproject.toml README.md ./
COPY autopilot/ autopilot/
COPY sim_vehicle/ sim_vehicle/
COPY mission/ mission/
COPY sitl/ sitl/
COPY telemetry/ telemetry/
COPY experiments/ experiments/
COPY campaign/ campaign/
RUN pip install . \
 && lauv-sim --help >/dev/null \
 && lauv-campaign --help >/dev/null \
 && dask scheduler --help >/dev/null \
 && lauv-autopilot --help >/dev/null \
 && lauv-monitor --help >/dev/null \
 && python -m telemetry.healthcheck --help >/dev/null

USER lauv:lauv
WORKDIR /var/lib/lauv
VOLUME ["/var/lib/lauv"]

# Ground station (the autopilot's udpin link), the simulator's HIL port, Zenoh, the Dask scheduler.
EXPOSE 14551/udp 14560/udp 7447/tcp 8786/tcp

# Healthy = the process's liveliness token is up and its status queryable answers, through the
# process's own loopback Zenoh listener (so it does not depend on the router). compose.yaml sets
# the role per service.
HEALTHCHECK --interval=30s --timeout=10s --start-period=30s --retries=3 \
    CMD ["python", "-m", "telemetry.healthcheck", "--zenoh-connect", "tcp/127.0.0.1:7447"]

CMD ["lauv-sim", "--help"]
