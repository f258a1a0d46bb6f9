#!/usr/bin/env bash
# Installs piggyback on a robot's edge box (or, with --router, a router) from a checkout with a
# built binary (cargo build --release):
#
#   sudo deploy/install.sh CERT_DIR ROBOT_CERT_NAME          # a robot: daemon + its config
#   sudo deploy/install.sh --router CERT_DIR ROUTER_TOML     # a store or fleet router
#
# CERT_DIR holds ca.pem and the certificates of deploy/certs/make-certs.sh. Existing configs in
# /etc/piggyback are kept (edit them there); the binary, models and units are replaced.
set -euo pipefail
router=0
if [ "${1:-}" = "--router" ]; then router=1; shift; fi
if [ $# -ne 2 ]; then
  echo "usage: $0 [--router] CERT_DIR NAME_OR_ROUTER_TOML" >&2
  exit 2
fi
# the arguments are the caller's paths
certs=$(realpath "$1")
arg2=$2
[ "$router" = 1 ] && arg2=$(realpath "$2")
cd "$(dirname "$0")/.."
bin=target/release/piggyback
[ -x "$bin" ] || { echo "$bin missing: cargo build --release first" >&2; exit 1; }

install -m 0644 deploy/systemd/piggyback.sysusers.conf /usr/lib/sysusers.d/piggyback.conf
systemd-sysusers /usr/lib/sysusers.d/piggyback.conf
install -m 0755 "$bin" /usr/local/bin/piggyback
install -m 0755 "$bin-stage" /usr/local/bin/piggyback-stage
install -d -o root -g piggyback -m 0750 /etc/piggyback /etc/piggyback/certs
install -o root -g piggyback -m 0644 "$certs/ca.pem" /etc/piggyback/certs/ca.pem

if [ "$router" = 1 ]; then
  [ -f /etc/piggyback/router.toml ] || install -o root -g piggyback -m 0640 "$arg2" /etc/piggyback/router.toml
  # only this router's own certificate and key (those router.toml names)
  for k in cert key; do
    f=$(sed -n "s/^$k *= *\"\(.*\)\".*/\1/p" /etc/piggyback/router.toml)
    install -o root -g piggyback -m 0640 "$certs/$(basename "$f")" "$f"
  done
  install -m 0644 deploy/systemd/piggyback-router.service /etc/systemd/system/
  systemctl daemon-reload
  systemctl enable piggyback-router
  systemctl restart piggyback-router
  exit 0
fi

name=$arg2
install -o root -g piggyback -m 0640 "$certs/$name.pem" "$certs/$name-key.pem" /etc/piggyback/certs/
install -d -m 0755 /usr/local/share/piggyback/models
install -m 0644 models/*.onnx models/*.md /usr/local/share/piggyback/models/
[ -f /etc/piggyback/piggyback.toml ] || install -o root -g piggyback -m 0640 deploy/piggyback.toml /etc/piggyback/piggyback.toml
if [ ! -f /etc/piggyback/robot.json5 ]; then
  sed "s#robot-1.store-12.robot.piggyback#$name#g" deploy/zenoh/robot.json5 > /etc/piggyback/robot.json5
  chown root:piggyback /etc/piggyback/robot.json5 && chmod 0640 /etc/piggyback/robot.json5
fi
if [ ! -f /etc/piggyback/robot.token ]; then
  (umask 027 && openssl rand -hex 24 > /etc/piggyback/robot.token)
  chgrp piggyback /etc/piggyback/robot.token
  echo "the phone's push URL: http://<this box>:8090/push?token=$(cat /etc/piggyback/robot.token)"
fi
install -m 0644 deploy/systemd/piggyback.service /etc/systemd/system/
systemctl daemon-reload
su -s /bin/sh piggyback -c "/usr/local/bin/piggyback config check /etc/piggyback/piggyback.toml" \
  || echo "fix /etc/piggyback/piggyback.toml before starting (the unit will not start with it)" >&2
systemctl enable piggyback
systemctl restart piggyback
