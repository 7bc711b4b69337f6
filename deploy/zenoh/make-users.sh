#!/usr/bin/env bash
# Credentials for deploy/zenoh/local.json5 (one machine, several users): random passwords for the
# "consumer" and "operator" zenoh users, and a client configuration for each.
#   sudo deploy/zenoh/make-users.sh /etc/isptrack/zenoh [ENDPOINT]
# DIR/users.txt: the daemon's dictionary (0640, group isptrack when it exists);
# DIR/consumer-local.json5: for every local user (0644): watch, health;
# DIR/operator-local.json5: for the operators only (0600: give it to them, e.g. with a group):
#   isptrack calibrate -c /etc/isptrack/zenoh/operator-local.json5
set -euo pipefail
dir=${1:?usage: make-users.sh DIR [ENDPOINT]}
ep=${2:-tcp/127.0.0.1:7447}
mkdir -p "$dir"
pw() { head -c 18 /dev/urandom | base64 | tr -d '/+=' ; }
cpw=$(pw)
opw=$(pw)
umask 077
printf 'consumer:%s\noperator:%s\n' "$cpw" "$opw" > "$dir/users.txt"
client() {   # client NAME PASSWORD
  cat <<JSON
// zenoh client configuration for isptrackd's local profile (deploy/zenoh/local.json5), user $1
{
  mode: "client",
  connect: { endpoints: ["$ep"] },
  scouting: { multicast: { enabled: false } },
  transport: { auth: { usrpwd: { user: "$1", password: "$2" } } },
}
JSON
}
client consumer "$cpw" > "$dir/consumer-local.json5"
client operator "$opw" > "$dir/operator-local.json5"
chmod 0644 "$dir/consumer-local.json5"
chmod 0600 "$dir/operator-local.json5"
if getent group isptrack >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  chgrp isptrack "$dir/users.txt"
  chmod 0640 "$dir/users.txt"
fi
echo "wrote $dir/users.txt, $dir/consumer-local.json5 (everyone), $dir/operator-local.json5 (operators)"
