# isptrackd in a container. Every step is a script that the tests also run (tests/test_deploy.py).
#   docker build -t isptrack .
#   docker run --rm isptrack                        # simulated ISPs; zenoh on the container's loopback only
# For consumers on other machines, mutual TLS with access control (docs/deployment.md, deploy/zenoh/):
#   docker run --rm -p 7447:7447 -v $PWD/certs:/etc/isptrack/zenoh/certs:ro isptrack \
#     --config /etc/isptrack/config-tls.toml
# Real ISPs: add --device /dev/isp/ABC123 --group-add dialout -v $PWD/config.toml:/etc/isptrack/config.toml:ro
FROM python:3.11-slim AS build
# a C compiler for the kernels' ahead-of-time build (install.sh; only the built module reaches the image)
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends gcc libc6-dev >/dev/null \
 && rm -rf /var/lib/apt/lists/*
COPY . /src
RUN NO_SYSTEMD=1 /src/deploy/install.sh

# the image: the installed service and its configuration, without the sources, pip's cache or build files
FROM python:3.11-slim
RUN useradd --system --home-dir /var/lib/isptrack --no-create-home --shell /usr/sbin/nologin --user-group \
      --groups dialout isptrack \
 && install -d -o isptrack -g isptrack -m 0750 /var/lib/isptrack
COPY --from=build /opt/isptrack /opt/isptrack
COPY --from=build /etc/isptrack /etc/isptrack
USER isptrack
WORKDIR /var/lib/isptrack
ENV STATE_DIRECTORY=/var/lib/isptrack ISPTRACK_HEALTH_FILE=/tmp/isptrackd-health.json
EXPOSE 7447
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s CMD ["/opt/isptrack/deploy/healthcheck.sh"]
ENTRYPOINT ["/opt/isptrack/venv/bin/isptrackd"]
CMD ["--config", "/etc/isptrack/config.toml"]
