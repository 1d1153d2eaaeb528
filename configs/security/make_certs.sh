#!/usr/bin/env bash
# Make the keys, certificates and Zenoh configs of phtrack's TLS + access-control setup.
#
#   configs/security/make_certs.sh OUT_DIR [VEHICLE [CTL_PORT PLANT_PORT BRIDGE_PORT]]
#
# OUT_DIR/ca.pem, ca.key          the certificate authority (kept if already there)
# OUT_DIR/<id>.pem, <id>.key      one key and certificate per identity, CN = <id>, SAN $SAN
#                                 (default DNS:localhost,IP:127.0.0.1; re-issued on every run)
# OUT_DIR/<id>.json5              that identity's Zenoh config (service/security.py writes it)
# Identities: controller plant bridge cli observer. See docs/security.md.
set -euo pipefail

[ $# -ge 1 ] || { echo "usage: $0 OUT_DIR [VEHICLE [CTL_PORT PLANT_PORT BRIDGE_PORT]]" >&2; exit 2; }
mkdir -p "$1"
out=$(cd "$1" && pwd)
vehicle=${2:-paper_rov}
ports=("${3:-7447}" "${4:-7448}" "${5:-7449}")
days=${DAYS:-365}
san=${SAN:-DNS:localhost,IP:127.0.0.1}  # the names the nodes are reached by
repo=$(cd "$(dirname "$0")/../.." && pwd)
umask 077  # private keys readable by their owner only

if [ ! -f "$out/ca.key" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days $((days * 5)) \
    -subj "/CN=phtrack-ca" -keyout "$out/ca.key" -out "$out/ca.pem" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi

for id in controller plant bridge cli observer; do
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/$id.key"
  openssl req -new -key "$out/$id.key" -subj "/CN=$id" -out "$out/$id.csr"
  openssl x509 -req -in "$out/$id.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -days "$days" -out "$out/$id.pem" -extfile <(printf '%s\n' \
      "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
      "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=$san") 2>/dev/null
  rm "$out/$id.csr"
done
chmod 644 "$out"/*.pem

cd "$repo" && "${PYTHON:-python3}" -m service.security "$out" --vehicle "$vehicle" --ports "${ports[@]}"
