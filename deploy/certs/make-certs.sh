#!/usr/bin/env bash
# A fleet's certificates for zenoh's mutual TLS (deploy/README.md), made with openssl:
#
#   deploy/certs/make-certs.sh DIR NAME...
#
# makes DIR/ca.pem and DIR/ca-key.pem (the fleet's CA, once: an existing CA is reused) and, per
# NAME, DIR/NAME.pem and DIR/NAME-key.pem: an EC P-256 key and a certificate whose common name
# is NAME, signed by the CA, valid for 825 days, with NAME, localhost and 127.0.0.1 as subject
# alternative names (so a router NAME can be reached by name, and on loopback in tests), plus
# those in $SANS (e.g. SANS="DNS:store-router.local,IP:10.0.12.2" for a router's address: a
# client checks that the name it connects to is in the router's certificate). $SANS goes into
# every certificate of the run: make each router's in a run of its own.
#
# The names say who holds the certificate; the routers' access control reads them
# (`piggyback router`, fleet/src/router.rs):
#   <robot>.<store>.robot.piggyback   a robot's daemon (publishes only under piggyback/<store>/<robot>/)
#   <name>.monitor.piggyback          an operator's monitor (reads everything, puts only cmd/**)
#   <store>.router.piggyback          a store's router
#   fleet.router.piggyback            the fleet's router
# Keep ca-key.pem off the robots: it signs new identities.
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 DIR NAME..." >&2
  exit 2
fi
dir=$1
shift
mkdir -p "$dir"
umask 077
if [ ! -f "$dir/ca.pem" ]; then
  openssl ecparam -name prime256v1 -genkey -noout -out "$dir/ca-key.ec.pem"
  openssl pkcs8 -topk8 -nocrypt -in "$dir/ca-key.ec.pem" -out "$dir/ca-key.pem"
  rm "$dir/ca-key.ec.pem"
  openssl req -x509 -new -key "$dir/ca-key.pem" -sha256 -days 3650 \
    -subj "/CN=piggyback fleet CA" -out "$dir/ca.pem" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"
fi
for name in "$@"; do
  case "$name" in
    *[!A-Za-z0-9._-]*) echo "$name: use letters, digits, '.', '_' or '-'" >&2; exit 2 ;;
    ca) echo "ca: that name is the CA's own files" >&2; exit 2 ;;
  esac
  openssl ecparam -name prime256v1 -genkey -noout -out "$dir/$name-key.ec.pem"
  openssl pkcs8 -topk8 -nocrypt -in "$dir/$name-key.ec.pem" -out "$dir/$name-key.pem"
  rm "$dir/$name-key.ec.pem"
  openssl req -new -key "$dir/$name-key.pem" -subj "/CN=$name" -out "$dir/$name.csr"
  ext="$dir/$name.ext"
  printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=DNS:%s,DNS:localhost,IP:127.0.0.1%s\n' "$name" "${SANS:+,$SANS}" > "$ext"
  openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca-key.pem" \
    -CAcreateserial -days 825 -sha256 -extfile "$ext" -out "$dir/$name.pem" 2>/dev/null
  rm "$dir/$name.csr" "$ext"
done
chmod 0644 "$dir"/*.pem
chmod 0600 "$dir"/*-key.pem
