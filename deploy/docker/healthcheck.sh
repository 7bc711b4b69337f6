#!/bin/sh
# The container's HEALTHCHECK: healthy while the daemon runs, "running" or "degraded" (an ISP missing is
# the operator's to see in health, not a reason for Docker to restart the container).
# With ISPTRACK_HEALTH_FILE (the image sets it) it reads the state the daemon writes there every second,
# which works whatever the network configuration (TLS with access control, loopback only); otherwise it
# asks the daemon over zenoh (ISPTRACK_HEALTH_ENDPOINT, default tcp/127.0.0.1:7447).
here=$(cd "$(dirname "$0")" && pwd)
py="$here/../venv/bin/python"
[ -x "$py" ] || py=python3
if [ -n "${ISPTRACK_HEALTH_FILE:-}" ]; then
  exec "$py" - "$ISPTRACK_HEALTH_FILE" <<'PY'
import json, sys, time
try:
    h = json.load(open(sys.argv[1]))
except (OSError, ValueError):
    sys.exit(1)
fresh = time.time_ns() - int(h.get("t_wall_ns", 0)) < 15e9
sys.exit(0 if fresh and h.get("state") in ("running", "degraded") else 1)
PY
fi
isptrack="${ISPTRACK_BIN:-$here/../venv/bin/isptrack}"
out=$("$isptrack" health --json --timeout 3 -e "${ISPTRACK_HEALTH_ENDPOINT:-tcp/127.0.0.1:7447}" \
  --subject "${ISPTRACK_SUBJECT:-s1}" 2>/dev/null) || [ -n "$out" ] || exit 1
printf '%s' "$out" | "$py" -c 'import json, sys; sys.exit(json.load(sys.stdin)["state"] not in ("running", "degraded"))'
