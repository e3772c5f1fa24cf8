# The car's stack on the DCU: a Zenoh router, one container per service, the recorder.
#
#   cd deploy && cp env/car.env .env && zenoh/make_credentials.sh secrets && docker-compose up -d --build
#
# The switch is the env file: env/car.env (the hardware: CAN, VN-300, Ouster) or env/sim.env (profile "sim":
# the simulator replaces the hardware, the services are the same). See deploy/README.md.
#
# Every container uses the host network: the Ouster streams UDP to the DCU, socketcan interfaces (can0, can1)
# live in the host's network namespace, and the laptop reaches the router on the DCU's address, port 7447.
# Each container gets only its own Zenoh user and password (secrets/NAME.env); the router's ACL
# (zenoh/router.json5) decides what each user may publish.

x-fsd: &fsd
  image: ${FSD_IMAGE:-fsd-fusion:latest}
  build:                     # one image for every service (built once, then from the cache)
    context: ..
    dockerfile: deploy/Dockerfile
  network_mode: host
  init: true
  restart: unless-stopped
  read_only: true
  tmpfs: [/tmp]
  depends_on: [router]
  environment: &fsd-env
    FSD_ZENOH_CONNECT: tcp/127.0.0.1:7447
    FSD_CAR_CONFIG: /etc/fsd/car.toml
    FSD_CONFIG_OVERRIDES: ${FSD_CONFIG_OVERRIDES:-}
  volumes:
    - ${FSD_CAR_CONFIG_FILE:?set FSD_CAR_CONFIG_FILE (see env/car.env)}:/etc/fsd/car.toml:ro
    - ${FSD_DBC_DIR:-./dbc}:/etc/fsd/dbc:ro
  healthcheck: &fsd-health
    interval: 10s
    timeout: 8s
    retries: 3
    start_period: 30s

services:
  router:
    image: ${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    network_mode: host       # listens on tcp/0.0.0.0:7447 (zenoh/router.json5)
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    environment:
      RUST_LOG: ${ZENOH_LOG:-info}
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
      - ${FSD_SECRETS_DIR:-./secrets}:/etc/zenoh/secrets:ro

  gateway:                   # CAN: socketcan can0/can1 (set up on the host) via the host network
    <<: *fsd
    command: ["service", "gateway"]
    env_file: ${FSD_SECRETS_DIR:-./secrets}/gateway.env
    healthcheck:
      <<: *fsd-health
      test: ["CMD", "python", "-m", "services.runtime.healthcheck", "gateway"]

  ins:                       # VN-300 on a serial port (sim: the simulator's UDP stream, no device)
    <<: *fsd
    command: ["service", "ins"]
    env_file: ${FSD_SECRETS_DIR:-./secrets}/ins.env
    devices:
      - ${FSD_VN300_DEVICE:?set FSD_VN300_DEVICE (see env/car.env)}:/dev/vn300
    group_add: [dialout]
    healthcheck:
      <<: *fsd-health
      test: ["CMD", "python", "-m", "services.runtime.healthcheck", "ins"]

  lidar:                     # Ouster OS1-64 UDP lidar and imu ports on the host network
    <<: *fsd
    command: ["service", "lidar"]
    env_file: ${FSD_SECRETS_DIR:-./secrets}/lidar.env
    healthcheck:
      <<: *fsd-health
      test: ["CMD", "python", "-m", "services.runtime.healthcheck", "lidar"]

  estimator:
    <<: *fsd
    command: ["service", "estimator"]
    env_file: ${FSD_SECRETS_DIR:-./secrets}/estimator.env
    healthcheck:
      <<: *fsd-health
      test: ["CMD", "python", "-m", "services.runtime.healthcheck", "estimator"]

  slam:
    <<: *fsd
    command: ["service", "slam"]
    env_file: ${FSD_SECRETS_DIR:-./secrets}/slam.env
    healthcheck:
      <<: *fsd-health
      test: ["CMD", "python", "-m", "services.runtime.healthcheck", "slam"]

  planner:                   # the path and speed profile from the SLAM map (fsd/planner/path)
    <<: *fsd
    command: ["service", "planner"]
    env_file: ${FSD_SECRETS_DIR:-./secrets}/planner.env
    healthcheck:
      <<: *fsd-health
      test: ["CMD", "python", "-m", "services.runtime.healthcheck", "planner"]

  control:                   # DV_* commands every 10 ms to the gateway (sent only if its allow-list names them)
    <<: *fsd
    command: ["service", "control"]
    env_file: ${FSD_SECRETS_DIR:-./secrets}/control.env
    healthcheck:
      <<: *fsd-health
      test: ["CMD", "python", "-m", "services.runtime.healthcheck", "control"]

  recorder:                  # every key into /data/run-<UTC time>.mcap; a restart starts a new file
    <<: *fsd
    entrypoint: ["sh", "-c", "exec fsd record -o /data/run-$${FSD_SOURCE}-$$(date -u +%Y%m%dT%H%M%SZ).mcap"]
    environment:
      <<: *fsd-env
      FSD_SOURCE: ${FSD_SOURCE:-car}
    env_file: ${FSD_SECRETS_DIR:-./secrets}/recorder.env
    volumes:
      - ${FSD_CAR_CONFIG_FILE:?set FSD_CAR_CONFIG_FILE (see env/car.env)}:/etc/fsd/car.toml:ro
      - recordings:/data
    stop_grace_period: 10s   # time to finish the MCAP file
    healthcheck:
      <<: *fsd-health
      test: ["CMD", "python", "-m", "services.runtime.healthcheck", "recorder"]

  sim:                       # profile "sim": the simulated car drives the same services' inputs
    <<: *fsd
    profiles: [sim]
    restart: on-failure      # a finished run (sim.laps) ends the simulation; a crash restarts it
    command: ["service", "sim"]
    env_file: ${FSD_SECRETS_DIR:-./secrets}/sim.env
    healthcheck:
      <<: *fsd-health
      test: ["CMD", "python", "-m", "services.runtime.healthcheck", "sim"]

volumes:
  recordings:                # docker volume inspect deploy_recordings -> Mountpoint, or docker cp
