#!/usr/bin/env bash
# Certificates for ccqd over mutually authenticated TLS (docs/deployment.md).
#
#   scripts/make-certs.sh DIR NAME ROLE [ADDRESS ...]
#
# Makes a certificate authority in DIR (ca.pem, ca.key) unless DIR already
# has one, and signs a certificate for the host NAME in the role ROLE. It
# writes ca.pem, ROLE.pem and ROLE.key into DIR/NAME/: copy that folder to
# the host as certs/ beside the configs, which name certs/ca.pem and their
# role's certs/ROLE.pem and certs/ROLE.key. A host with two roles (an
# optimizer that also serves policies) gets both, from two calls with the
# same NAME. ca.key stays where it was made.
#
# ROLE is the certificate's common name, which the configs' access control
# reads: ccqd-envserver, ccqd-optimizer, ccqd-policy-service,
# ccqd-policy-client or ccqd-router. ADDRESSes (IPs or DNS names) go into
# the certificate's subjectAltName: give every address other hosts use to
# reach a host that listens (env servers, routers, policy services), or the
# TLS handshake fails on the peer's name check. DAYS in the environment sets
# the validity (default 365).
set -euo pipefail

usage() {
  echo "usage: scripts/make-certs.sh DIR NAME ROLE [ADDRESS ...]" >&2
  echo "  ROLE: ccqd-envserver, ccqd-optimizer, ccqd-policy-service, ccqd-policy-client or ccqd-router" >&2
  exit 2
}
[ $# -ge 3 ] || usage
dir=$1 name=$2 role=$3
shift 3
case "$role" in
  ccqd-envserver|ccqd-optimizer|ccqd-policy-service|ccqd-policy-client|ccqd-router) ;;
  *) echo "make-certs: unknown role '$role'" >&2; usage ;;
esac
case "$name" in
  ''|*/*|.*) echo "make-certs: NAME must be a plain file name, got '$name'" >&2; exit 2 ;;
esac
command -v openssl >/dev/null || { echo "make-certs: openssl not found (apt-get install openssl)" >&2; exit 1; }
days=${DAYS:-365}

mkdir -p "$dir"
if [ ! -f "$dir/ca.pem" ] || [ ! -f "$dir/ca.key" ]; then
  openssl req -x509 -newkey rsa:2048 -nodes -sha256 -days "$days" \
    -keyout "$dir/ca.key" -out "$dir/ca.pem" -subj "/CN=ccqd-ca" 2>/dev/null
  chmod 600 "$dir/ca.key"
  echo "make-certs: new certificate authority $dir/ca.pem (keep $dir/ca.key private)"
fi

san=""
for a in "$@"; do
  if [[ "$a" =~ ^[0-9.]+$ || "$a" == *:* ]]; then
    san="$san${san:+,}IP:$a"
  else
    san="$san${san:+,}DNS:$a"
  fi
done
out="$dir/$name"
mkdir -p "$out"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
{
  echo "basicConstraints=CA:FALSE"
  echo "keyUsage=digitalSignature,keyEncipherment"
  echo "extendedKeyUsage=serverAuth,clientAuth"
  if [ -n "$san" ]; then echo "subjectAltName=$san"; fi
} >"$work/ext.cnf"
openssl req -newkey rsa:2048 -nodes -sha256 -keyout "$out/$role.key" \
  -out "$work/host.csr" -subj "/CN=$role" 2>/dev/null
openssl x509 -req -sha256 -days "$days" -in "$work/host.csr" -CA "$dir/ca.pem" \
  -CAkey "$dir/ca.key" -CAcreateserial -out "$out/$role.pem" -extfile "$work/ext.cnf" 2>/dev/null
chmod 600 "$out/$role.key"
cp "$dir/ca.pem" "$out/ca.pem"
echo "make-certs: $out/$role.pem${san:+ ($san)}: copy $out/ to the host as certs/"
