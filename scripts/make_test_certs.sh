#!/usr/bin/env bash
# Test certificates for a Lunar Fleet over Zenoh TLS (docs/security.md): a private CA and one
# key + certificate per role, CN = the role (coordinator, world, recorder, router, viewer, rover-<i>),
# each usable as a TLS server and client (mTLS), with subjectAltName DNS:localhost, IP:127.0.0.1
# and every name in $LUNAR_CERT_SANS (e.g. LUNAR_CERT_SANS="DNS:router.lan,IP:10.0.0.5").
#
#   scripts/make_test_certs.sh DIR [N_ROVERS]      # N_ROVERS: rover-0 .. rover-(N-1), default 2
#
# Writes DIR/ca.pem, DIR/ca.key and DIR/<role>.pem + DIR/<role>.key. Idempotent: a file that
# exists is kept (so is the CA, and certs already signed by it); delete DIR to start over.
# Test material only: the keys are unencrypted and the CA key sits next to the certs.
set -euo pipefail

if [ $# -lt 1 ] || [ $# -gt 2 ]; then
  echo "usage: $0 DIR [N_ROVERS]" >&2
  exit 2
fi
dir=$1
n_rovers=${2:-2}
case $n_rovers in ''|*[!0-9]*) echo "$0: N_ROVERS must be a non-negative integer, got '$n_rovers'" >&2; exit 2;; esac
command -v openssl >/dev/null || { echo "$0: openssl not found" >&2; exit 1; }
days=${LUNAR_CERT_DAYS:-825}
sans="DNS:localhost,IP:127.0.0.1${LUNAR_CERT_SANS:+,$LUNAR_CERT_SANS}"

mkdir -p "$dir"
umask 077

newkey() {  # an EC P-256 key in PKCS#8 PEM, the form rustls reads
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

if [ ! -s "$dir/ca.pem" ] || [ ! -s "$dir/ca.key" ]; then
  newkey "$dir/ca.key"
  openssl req -x509 -new -key "$dir/ca.key" -sha256 -days "$days" -subj "/O=Lunar Fleet test/CN=lunarfleet-test-ca" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$dir/ca.pem"
  echo "made $dir/ca.pem"
fi

ext=$(mktemp)
trap 'rm -f "$ext" "$dir"/*.csr' EXIT
cat >"$ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
EXT

roles="coordinator world recorder router viewer"
for ((i = 0; i < n_rovers; i++)); do roles="$roles rover-$i"; done
for role in $roles; do
  if [ -s "$dir/$role.pem" ] && [ -s "$dir/$role.key" ]; then
    continue
  fi
  newkey "$dir/$role.key"
  openssl req -new -key "$dir/$role.key" -subj "/O=Lunar Fleet test/CN=$role" -out "$dir/$role.csr"
  openssl x509 -req -in "$dir/$role.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
    -days "$days" -sha256 -extfile "$ext" -out "$dir/$role.pem" 2>/dev/null
  rm -f "$dir/$role.csr"
  echo "made $dir/$role.pem (CN=$role)"
done
rm -f "$dir/ca.srl"
chmod 644 "$dir"/*.pem
