# isptrackd in a container. Every step is a script that the tests also run (tests/test_deploy.py).
#   docker build -t isptrack .
#   docker run --rm -p 7447:7447 isptrack                                   # simulated ISPs
#   docker run --rm -p 7447:7447 --device /dev/isp/ABC123:/dev/isp/ABC123 \
#     --group-add dialout -v $PWD/config.toml:/etc/isptrack/config.toml:ro isptrack   # real ISPs
FROM python:3.11-slim
COPY . /src
RUN NO_SYSTEMD=1 LISTEN=tcp/0.0.0.0:7447 /src/deploy/install.sh && rm -rf /src /root/.cache
USER isptrack
WORKDIR /var/lib/isptrack
ENV STATE_DIRECTORY=/var/lib/isptrack
EXPOSE 7447
HEALTHCHECK --interval=10s --timeout=5s --start-period=10s CMD ["/opt/isptrack/deploy/healthcheck.sh"]
ENTRYPOINT ["/opt/isptrack/venv/bin/isptrackd"]
CMD ["--config", "/etc/isptrack/config.toml"]
