#!/usr/bin/env bash
# Install isptrackd as a system service. Idempotent; honours DESTDIR (a scratch root for packaging/tests).
#   sudo deploy/install.sh            # then: systemctl enable --now isptrackd
# Options (environment): DESTDIR, PREFIX (default /opt/isptrack), PYTHON (default python3),
#   NO_SYSTEMD=1 (containers: skip unit, udev and systemctl), LISTEN (endpoint written into a new config),
#   KERNELS=0 (do not build the compiled kernels; by default they are built where a C compiler is found)
set -euo pipefail
src=$(cd "$(dirname "$0")/.." && pwd)
DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/opt/isptrack}
PYTHON=${PYTHON:-python3}
root=${DESTDIR%/}
venv="$root$PREFIX/venv"
etc="$root/etc/isptrack"

say() { echo "install: $*"; }

# 1. the service user (not in a scratch root: there is no user database to edit)
if [ -z "$DESTDIR" ]; then
  if ! id isptrack >/dev/null 2>&1; then
    useradd --system --home-dir /var/lib/isptrack --no-create-home --shell /usr/sbin/nologin \
      --user-group --groups dialout isptrack
    say "created user isptrack"
  else
    usermod -a -G dialout isptrack
  fi
fi

# 2. the virtual environment with the package from this repository
if [ ! -x "$venv/bin/python" ]; then
  "$PYTHON" -m venv "$venv"
  say "created $venv"
fi
"$venv/bin/pip" install --quiet --upgrade "$src"
say "installed isptrack $("$venv/bin/python" -c 'import isptrack; print(isptrack.__version__)') into $venv"

# 2b. the compiled kernels, built ahead of time (docs/deployment.md): numba and a C compiler are needed to
# build them, not to run them, so numba is installed for the build and removed after it. Without them the
# daemon runs its numpy kernels.
if [ "${KERNELS:-auto}" != 0 ]; then
  if command -v cc >/dev/null 2>&1 || command -v gcc >/dev/null 2>&1; then
    "$venv/bin/pip" install --quiet 'numba>=0.59' &&
      "$venv/bin/isptrack" kernels --build --if-possible | sed 's/^/install: /'
    "$venv/bin/pip" uninstall --quiet --yes numba llvmlite >/dev/null 2>&1 || true
    say "kernels: $("$venv/bin/isptrack" kernels 2>&1 || true)"
  else
    say "kernels: no C compiler, not built (the daemon runs numpy kernels; docs/deployment.md)"
  fi
fi

# 3. configuration: never overwrite what the operator has
install -d -m 0755 "$etc"
if [ ! -e "$etc/config.toml" ]; then
  if [ -n "${LISTEN:-}" ]; then
    sed "s#^listen = \[\"tcp/127.0.0.1:7447\"\]#listen = [\"$LISTEN\"]#" "$src/config.toml" > "$etc/config.toml"
  else
    cp "$src/config.toml" "$etc/config.toml"
  fi
  chmod 0644 "$etc/config.toml"
  say "wrote $etc/config.toml (simulated ISPs: edit the ports)"
else
  say "kept existing $etc/config.toml"
fi
if [ ! -e "$etc/config-tls.toml" ]; then
  # the same, but reachable from other machines only over mutual TLS with access control (deploy/zenoh/)
  sed -e 's|^listen = \[.*|listen = []                       # the endpoint of zenoh/daemon.json5: TLS only|' \
      -e 's|^\[zenoh\]|[zenoh]\nconfig_file = "/etc/isptrack/zenoh/daemon.json5"|' "$src/config.toml" \
      > "$etc/config-tls.toml"
  chmod 0644 "$etc/config-tls.toml"
  say "wrote $etc/config-tls.toml (TLS and access control: certificates in $etc/zenoh/certs)"
fi
install -d -m 0755 "$etc/zenoh"
for f in daemon.json5 consumer.json5 local.json5 make-certs.sh make-users.sh; do
  [ -e "$etc/zenoh/$f" ] || install -m 0644 "$src/deploy/zenoh/$f" "$etc/zenoh/$f"
done
chmod 0755 "$etc/zenoh/make-certs.sh" "$etc/zenoh/make-users.sh"
install -d -m 0750 "$root/var/lib/isptrack"
install -D -m 0755 "$src/deploy/docker/healthcheck.sh" "$root$PREFIX/deploy/healthcheck.sh"

# 4. systemd unit and udev rule
if [ -z "${NO_SYSTEMD:-}" ]; then
  install -D -m 0644 "$src/deploy/isptrackd.service" "$root/etc/systemd/system/isptrackd.service"
  sed -i "s#/opt/isptrack/venv#$PREFIX/venv#" "$root/etc/systemd/system/isptrackd.service"
  install -D -m 0644 "$src/deploy/99-isptrack.rules" "$root/etc/udev/rules.d/99-isptrack.rules"
  say "installed the unit and the udev rule"
  if [ -z "$DESTDIR" ] && [ -d /run/systemd/system ]; then
    systemctl daemon-reload
    udevadm control --reload 2>/dev/null || true
    say "now: systemctl enable --now isptrackd"
  fi
fi
if [ -z "$DESTDIR" ]; then
  chown -R isptrack:isptrack "$root/var/lib/isptrack"
fi
say "done"
