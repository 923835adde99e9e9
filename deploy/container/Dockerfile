# One image for both roles of a POET run (README, Running on a cluster).  From the
# repository's root:
#
#   docker build -f deploy/container/Dockerfile -t poet-zenoh:0.1.0 .
#   podman build -f deploy/container/Dockerfile -t poet-zenoh:0.1.0 .
#
# Behind a proxy that re-signs TLS, give pip that proxy's CA bundle as a build secret:
#   --secret id=ca-bundle,src=/etc/ssl/certs/ca-certificates.crt
# The image holds no secret: the run's secret is mounted at run time (POET_SECRET_FILE).
ARG BASE_IMAGE=docker.io/library/debian:bookworm-slim

# ---------------------------------------------------------------- build: a virtual environment
FROM ${BASE_IMAGE} AS build
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv python3-dev build-essential swig \
        ca-certificates \
    && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/poet
COPY deploy/container/requirements.lock /tmp/requirements.lock
# Every dependency at its pinned version, and nothing the lock does not name (--no-deps).
RUN --mount=type=secret,id=ca-bundle \
    if [ -f /run/secrets/ca-bundle ]; then export PIP_CERT=/run/secrets/ca-bundle; fi \
    && /opt/poet/bin/pip install --no-cache-dir --no-deps -r /tmp/requirements.lock
COPY pyproject.toml README.md /src/
COPY protocol /src/protocol
COPY worker /src/worker
COPY coordinator /src/coordinator
COPY analysis /src/analysis
COPY benchmarks /src/benchmarks
# The package itself, built with a pinned setuptools (the build tool is not in the image).
RUN --mount=type=secret,id=ca-bundle \
    if [ -f /run/secrets/ca-bundle ]; then export PIP_CERT=/run/secrets/ca-bundle; fi \
    && /opt/poet/bin/pip install --no-cache-dir setuptools==80.9.0 \
    && /opt/poet/bin/pip install --no-cache-dir --no-deps --no-build-isolation /src \
    && /opt/poet/bin/pip uninstall --yes setuptools
RUN /opt/poet/bin/pip check

# ---------------------------------------------------------------- the image
FROM ${BASE_IMAGE}
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --gid 10001 poet \
    && useradd --uid 10001 --gid poet --home-dir /var/lib/poet --no-create-home --shell /usr/sbin/nologin poet \
    && install -d -o poet -g poet -m 0700 /var/lib/poet \
    && install -d -o poet -g poet -m 0755 /var/cache/poet
COPY --from=build /opt/poet /opt/poet
COPY deploy/container/poet-entrypoint /usr/local/bin/poet-entrypoint
RUN chmod 0755 /usr/local/bin/poet-entrypoint
ENV PATH=/opt/poet/bin:$PATH \
    POET_CACHE_DIR=/var/cache/poet \
    POET_SECRET_FILE=/run/secrets/poet-secret \
    PYTHONUNBUFFERED=1
# The run's database (coordinator) and the noise table's cache (both roles: built once per
# volume, 128 MiB at the default size).
VOLUME ["/var/lib/poet", "/var/cache/poet"]
USER 10001:10001
WORKDIR /var/lib/poet
EXPOSE 7447
HEALTHCHECK --interval=30s --timeout=10s --start-period=60s --retries=3 CMD ["poet-entrypoint", "health"]
ENTRYPOINT ["poet-entrypoint"]
CMD ["worker"]
