#!/usr/bin/env bash
# Test TLS material for the car's Zenoh router: a throw-away CA, a router certificate and a client certificate.
#
#   deploy/certs/make_test_certs.sh OUT_DIR [ROUTER_NAME ...]
#
# OUT_DIR gets ca.pem, router.pem / router-key.pem (SANs: localhost, 127.0.0.1 and every ROUTER_NAME, e.g. the
# DCU's hostname or IP) and client.pem / client-key.pem (CN "laptop", for mutual TLS). Private keys are written
# with mode 600. Never commit OUT_DIR: keep it outside the repository or in an ignored folder (deploy/secrets/).
set -euo pipefail

if [[ $# -lt 1 ]]; then
  echo "usage: $0 OUT_DIR [ROUTER_NAME ...]" >&2
  exit 2
fi
out=$1
shift
mkdir -p "$out"
cd "$out"
umask 077

san="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
  if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then san+=",IP:$name"; else san+=",DNS:$name"; fi
done

days=${FSD_CERT_DAYS:-365}
openssl req -x509 -newkey rsa:2048 -nodes -days "$days" -subj "/CN=fsd test CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -keyout ca-key.pem -out ca.pem 2>/dev/null

issue() {  # issue NAME CN EXTENDED_KEY_USAGE [SAN]
  local name=$1 cn=$2 eku=$3 alt=${4:-}
  openssl req -newkey rsa:2048 -nodes -subj "/CN=$cn" -keyout "$name-key.pem" -out "$name.csr" 2>/dev/null
  {
    echo "basicConstraints=CA:FALSE"
    echo "keyUsage=critical,digitalSignature,keyEncipherment"
    echo "extendedKeyUsage=$eku"
    if [[ -n $alt ]]; then echo "subjectAltName=$alt"; fi
  } > "$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days "$days" \
    -extfile "$name.ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
}

issue router "${1:-localhost}" serverAuth "$san"
issue client laptop clientAuth
rm -f ca.srl
chmod 600 ./*-key.pem
chmod 644 ca.pem router.pem client.pem
echo "wrote $(pwd)/{ca,router,client}.pem and private keys (keep them out of git)"
