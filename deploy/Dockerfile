# One image for every service of the car: `docker build -f deploy/Dockerfile -t fsd-fusion .` (repo root).
# The entrypoint is the `fsd` program: `docker run fsd-fusion service estimator`, `... record -o /data/x.mcap`.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/fsd-src
# The package, installed with the versions pinned in constraints.txt (as dev.py does); the sources go after.
COPY pyproject.toml constraints.txt README.md ./
COPY schemas ./schemas
COPY services ./services
RUN pip install -c constraints.txt . \
 && cd / && rm -rf /opt/fsd-src

# The built-in car config (simulated defaults) and DBCs; compose mounts the car's own over /etc/fsd.
COPY deploy/car.toml /etc/fsd/car.toml
COPY deploy/dbc /etc/fsd/dbc
COPY deploy/ouster /etc/fsd/ouster
ENV FSD_CAR_CONFIG=/etc/fsd/car.toml

# Non-root; dialout for the VN-300 serial port. /data is where the recorder writes (a volume).
RUN useradd --system --uid 10001 --user-group --groups dialout --home-dir /home/fsd --create-home fsd \
 && mkdir -p /data && chown fsd:fsd /data
USER fsd
WORKDIR /home/fsd
VOLUME ["/data"]

ENTRYPOINT ["fsd"]
CMD ["--help"]
