#!/bin/sh
# The container's HEALTHCHECK: healthy while the daemon answers and reports "running".
here=$(cd "$(dirname "$0")" && pwd)
exec "$here/../venv/bin/isptrack" health --timeout 3 -e "${ISPTRACK_HEALTH_ENDPOINT:-tcp/127.0.0.1:7447}" \
  --subject "${ISPTRACK_SUBJECT:-s1}" >/dev/null
