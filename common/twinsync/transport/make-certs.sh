#!/usr/bin/env bash
# A CA and one certificate per role for the secure deployment (mutual TLS; the common name is the role, which
# the router's access control matches), and the run secret beside them (run.secret: 64 hex digits, mode 0600; every
# service takes it as --secret, twinsync.wire.auth): deploy/make-certs.sh OUT_DIR [HOST ...]
# HOST: names or addresses the router is reached by (default localhost 127.0.0.1). Needs openssl.
set -euo pipefail
out="${1:?usage: make-certs.sh OUT_DIR [HOST ...]}"; shift || true
hosts=("${@:-localhost}"); [ $# -gt 0 ] || hosts=(localhost 127.0.0.1)
command -v openssl >/dev/null || { echo "make-certs.sh: openssl is not installed" >&2; exit 2; }
mkdir -p "$out"; cd "$out"
san=""; for h in "${hosts[@]}"; do
  if [[ "$h" =~ ^[0-9.]+$ ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done; san="${san%,}"
openssl req -x509 -newkey rsa:2048 -nodes -keyout ca.key -out ca.pem -days 3650 -subj "/CN=twinsync-ca" 2>/dev/null
for role in router plant proxy twin evaluator replay operator; do
  openssl req -newkey rsa:2048 -nodes -keyout "$role.key" -out "$role.csr" -subj "/CN=$role" 2>/dev/null
  printf "subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n" "$san" > "$role.ext"
  openssl x509 -req -in "$role.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$role.pem" -days 3650 \
    -extfile "$role.ext" 2>/dev/null
  rm -f "$role.csr" "$role.ext"
  chmod 600 "$role.key"
done
chmod 600 ca.key
rm -f run.secret; (umask 077; openssl rand -hex 32 > run.secret)  # a new one with new certificates: a new run id
echo "certificates for router plant proxy twin evaluator replay operator and run.secret in $out (hosts: ${hosts[*]})"
