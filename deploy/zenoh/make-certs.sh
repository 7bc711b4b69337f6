#!/usr/bin/env bash
# Make a private CA and certificates for isptrackd's TLS endpoint (mutual TLS).
#   deploy/zenoh/make-certs.sh DIR [HOSTNAME-OR-IP ...]
# Run it on an administrator's machine, not on the daemon's host (docs/deployment.md): the daemon needs
# only ca.pem, daemon.pem and daemon-key.pem; ca-key.pem never leaves DIR.
# DIR/ca.pem, ca-key.pem: the CA (keep ca-key.pem offline);
# DIR/daemon.pem, daemon-key.pem: the daemon (CN=isptrackd, SANs: localhost, 127.0.0.1 and the names given);
# DIR/consumer.pem, consumer-key.pem: a consumer (CN=consumer): may subscribe to body/** and query health;
# DIR/operator.pem, operator-key.pem: an operator (CN=operator): may also query calibrate.
# More consumers: run with CN=<name> ISSUE_ONLY=1 to issue one more certificate from the same CA.
set -euo pipefail
dir=${1:?usage: make-certs.sh DIR [HOSTNAME-OR-IP ...]}
shift || true
mkdir -p "$dir"
cd "$dir"
days=825
issue() {   # issue NAME CN [SAN...]
  local name=$1 cn=$2; shift 2
  local san="DNS:localhost,IP:127.0.0.1"
  for h in "$@"; do
    if [[ $h =~ ^[0-9.]+$|: ]]; then san="$san,IP:$h"; else san="$san,DNS:$h"; fi
  done
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout "$name-key.pem" \
    -subj "/CN=$cn" -out "$name.csr" 2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n' "$san" > "$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days "$days" \
    -extfile "$name.ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
  chmod 600 "$name-key.pem"
}
if [ -n "${ISSUE_ONLY:-}" ]; then
  issue "${CN:?CN=name needed}" "$CN"
  exit 0
fi
if [ ! -f ca.pem ]; then
  openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout ca-key.pem \
    -subj "/CN=isptrack CA" -days 3650 -out ca.pem 2>/dev/null
  chmod 600 ca-key.pem
fi
issue daemon isptrackd "$@"
issue consumer consumer
issue operator operator
echo "certificates in $dir: ca.pem, daemon.pem, consumer.pem, operator.pem (and their -key.pem)"
