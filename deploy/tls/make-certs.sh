#!/usr/bin/env bash
# A private CA and a router certificate for deploy/tls/*.json5 (openssl CLI, EC P-256).
#
#   deploy/tls/make-certs.sh DIR SAN [SAN...]     e.g. /etc/trailerflock/tls IP:10.0.0.1 DNS:router
#
# Writes DIR/ca.pem, ca.key (keep offline), router.pem, router.key (mode 600). Copy ca.pem to
# every host that dials the router; router.pem and router.key stay on the router host. Re-run
# with an existing DIR/ca.key to issue a new router certificate from the same CA.
set -euo pipefail
[[ $# -ge 2 ]] || { sed -n '2,8s/^# \{0,1\}//p' "$0" >&2; exit 2; }
dir=$1; shift
sans=$(IFS=,; echo "$*")
days=${TRAILERFLOCK_CERT_DAYS:-825}
command -v openssl >/dev/null || { echo "make-certs: needs openssl" >&2; exit 3; }
mkdir -p "$dir"
umask 077
ec=(-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes)
if [[ ! -f $dir/ca.key ]]; then
  openssl req -x509 "${ec[@]}" -days "$days" -subj "/CN=trailerflock CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -keyout "$dir/ca.key" -out "$dir/ca.pem" 2>/dev/null
fi
ext=$(mktemp)
trap 'rm -f "$ext" "$dir/router.csr"' EXIT
printf 'subjectAltName=%s\nbasicConstraints=critical,CA:FALSE\nkeyUsage=critical,%s\n%s\n' \
  "$sans" "digitalSignature" "extendedKeyUsage=serverAuth,clientAuth" >"$ext"
openssl req "${ec[@]}" -subj "/CN=trailerflock router" -keyout "$dir/router.key" \
  -out "$dir/router.csr" 2>/dev/null
openssl x509 -req -in "$dir/router.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
  -CAcreateserial -days "$days" -extfile "$ext" -out "$dir/router.pem" 2>/dev/null
chmod 644 "$dir/ca.pem" "$dir/router.pem"
echo "make-certs: $dir/router.pem for $sans, signed by $dir/ca.pem" >&2
