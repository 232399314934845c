# The simulated LAUV, its autopilot and a Zenoh router (docker/README.md).
#
#   docker compose -f docker/compose.yaml up --build
#   lauv-monitor --zenoh-connect tcp/127.0.0.1:7447          # on the host, through the router
#   QGroundControl: UDP link to 127.0.0.1:14551 (docker/README.md)
#
# This is the one place where non-loopback addresses are intended: containers reach each other
# over the bridge network below, so every command that uses one says --allow-remote. Host ports
# are published on the host's loopback only; remove "127.0.0.1:" to expose them to a network.
# The LAUV services use fixed addresses because lauv-autopilot --sim takes an IP literal.
#
# MAVLink signing: the autopilot's ground-station port is reachable beyond its container, so it
# requires signing (--require-signing) with the key of the compose secret below, a file on the
# host (docker/README.md): LAUV_SIGNING_KEY_FILE, default docker/signing.key, e.g.
#   printf 'passphrase:%s\n' "$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')" > docker/signing.key
# (then `signing key <that passphrase>` in MAVProxy, or lauv-mission --signing-key docker/signing.key).
name: lauv

x-lauv: &lauv
  image: lauv-terrain-nav:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true
  restart: unless-stopped
  stop_grace_period: 10s

services:
  zenoh:
    # The router of the Zenoh release the Python package is built on (eclipse-zenoh 1.10).
    image: ${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    init: true
    restart: unless-stopped
    # The image's entry point runs zenohd with these arguments.
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    environment:
      RUST_LOG: "info"
    ports:
      - "127.0.0.1:7447:7447/tcp"
    networks:
      lauv:
        ipv4_address: 172.30.57.2

  sim:
    <<: *lauv
    command:
      - lauv-sim
      - --listen
      - udp://172.30.57.10:14560
      - --allow-remote
      - --map
      - toy
      - --sysid
      - "1"
      - --speedup
      - "1"  # lockstep, paced at real time (a ground station is watching)
      - --zenoh-mode
      - peer  # a peer keeps retrying in the background while the router starts
      - --zenoh-connect
      - tcp/172.30.57.2:7447
      - --zenoh-listen
      - tcp/127.0.0.1:7447  # the container's own loopback: for the healthcheck
    healthcheck:
      test: ["CMD", "python", "-m", "telemetry.healthcheck", "--role", "sim", "--sysid", "1", "--max-age", "0",
             "--zenoh-connect", "tcp/127.0.0.1:7447"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 30s
      start_interval: 1s
    depends_on:
      zenoh:
        condition: service_started
    networks:
      lauv:
        ipv4_address: 172.30.57.10

  autopilot:
    <<: *lauv
    command:
      - lauv-autopilot
      - --sim
      - udp://172.30.57.10:14560
      - --gcs
      - udpin://0.0.0.0:14551
      - --allow-remote
      - --map
      - toy
      - --sysid
      - "1"
      - --state-dir
      - /var/lib/lauv/lauv-autopilot
      - --signing-key
      - /run/secrets/mavlink_signing_key  # the compose secret (a file, mounted read-only)
      - --require-signing  # no key, no start: the port is published
      - --zenoh-mode
      - peer
      - --zenoh-connect
      - tcp/172.30.57.2:7447
      - --zenoh-listen
      - tcp/127.0.0.1:7447
    healthcheck:
      test: ["CMD", "python", "-m", "telemetry.healthcheck", "--role", "autopilot", "--sysid", "1",
             "--max-age", "30", "--zenoh-connect", "tcp/127.0.0.1:7447"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s
      start_interval: 2s
    ports:
      - "127.0.0.1:14551:14551/udp"  # ground station (QGroundControl, MAVProxy), signed with the secret's key
    secrets:
      - mavlink_signing_key
    volumes:
      - lauv-state:/var/lib/lauv  # params.json and the tlogs survive the container
    depends_on:
      sim:
        condition: service_healthy
      zenoh:
        condition: service_started
    networks:
      lauv:
        ipv4_address: 172.30.57.11

  monitor:
    # Optional: docker compose -f docker/compose.yaml --profile monitor up
    <<: *lauv
    profiles: ["monitor"]
    command:
      - lauv-monitor
      - --zenoh-connect
      - tcp/172.30.57.2:7447
      - --allow-remote
      - --plot
      - /var/lib/lauv/monitor.png
      - --map  # the autopilot's: the snapshot's depth shading
      - toy
    volumes:
      - lauv-state:/var/lib/lauv
    healthcheck:
      disable: true
    depends_on:
      zenoh:
        condition: service_started
    networks:
      lauv:
        ipv4_address: 172.30.57.20

  # Evaluation campaigns (profile "campaign", docker/README.md): a Dask scheduler and a worker
  # container with one worker process per CPU, one thread each, that lauv-campaign --scheduler
  # sends its runs to. A Dask scheduler runs whatever its clients send: it is published on the
  # host's loopback only.
  scheduler:
    <<: *lauv
    profiles: ["campaign"]
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    environment:
      # A run may see this many workers die under it before it counts as failed (campaign/runner.py).
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "3"
    ports:
      - "127.0.0.1:8786:8786/tcp"
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 8786), 5).close()"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 20s
      start_interval: 1s
    networks:
      lauv:
        ipv4_address: 172.30.57.30

  workers:
    <<: *lauv
    profiles: ["campaign"]
    # --nworkers -1: as many worker processes as the container has CPUs; --nthreads 1: the
    # particle filter's numba kernels and numpy are single-threaded, processes use the cores.
    command: ["dask", "worker", "tcp://172.30.57.30:8786", "--nworkers", "-1", "--nthreads", "1", "--no-dashboard"]
    environment:
      OMP_NUM_THREADS: "1"
      NUMBA_NUM_THREADS: "1"
      LAUV_PF_THREADS: "1"  # the fast particle filter's own threads (autopilot/pf_kernels.py)
    volumes:
      # Map files a spec names, at the same path on the client (docker compose run ... workers
      # lauv-campaign) and on every worker: LAUV_MAPS_DIR on the host, /maps in the containers.
      - ${LAUV_MAPS_DIR:-./maps}:/maps:ro
      - lauv-state:/var/lib/lauv  # the campaign's store and tables, when the client runs here
    healthcheck:
      disable: true
    depends_on:
      scheduler:
        condition: service_healthy
    networks:
      lauv: {}  # any address: `--scale workers=N` adds containers

networks:
  lauv:
    driver: bridge
    ipam:
      config:
        - subnet: 172.30.57.0/24

volumes:
  lauv-state:

secrets:
  mavlink_signing_key:
    file: ${LAUV_SIGNING_KEY_FILE:-./signing.key}  # relative to this file: docker/signing.key
