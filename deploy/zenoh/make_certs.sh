#!/usr/bin/env bash
# Make a private CA and the certificates for Zenoh mutual TLS (deploy/zenoh/*-tls*.json5).
#
#   deploy/zenoh/make_certs.sh [--out DIR] [--clients NAMES] [--users NAMES] [--days N] [--force]
#                              [SAN ...]
#
# SAN: extra names or IP addresses the router is reached at, e.g. the router host's address
# (10.0.0.5) or DNS name (learner.lab.example). localhost and 127.0.0.1 are always included.
# Clients connect with name verification on, so every address they dial must be listed here.
#
# Writes into DIR (default: deploy/zenoh/certs beside this script):
#   ca.pem, ca.key                 the CA (keep ca.key off the cluster hosts)
#   router.pem, router.key         the router's certificate (serverAuth + clientAuth), SANs above
#   <name>.pem, <name>.key         one client certificate per name (default: client), clientAuth
#   credentials.txt                "user:password" lines for router-*auth.json5: a random password
#                                  for each --users name (default: mvd) not in the file yet
# Keys are P-256 ECDSA in PKCS#8 PEM (what rustls reads). Existing files are kept unless --force,
# except router.pem, made again (same CA) whenever SANs are given.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
out="$here/certs"
clients="client"
users="mvd"
days=825
force=0
sans=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --out) out="$2"; shift 2 ;;
    --clients) clients="$2"; shift 2 ;;
    --users) users="$2"; shift 2 ;;
    --days) days="$2"; shift 2 ;;
    --force) force=1; shift ;;
    -h|--help) awk 'NR > 1 && !/^#/ { exit } NR > 1 { sub(/^# ?/, ""); print }' "$0"; exit 0 ;;
    -*) echo "make_certs.sh: unknown option $1 (try --help)" >&2; exit 2 ;;
    *) sans+=("$1"); shift ;;
  esac
done
command -v openssl >/dev/null || { echo "make_certs.sh: openssl not found" >&2; exit 1; }
[[ "$days" =~ ^[0-9]+$ ]] || { echo "make_certs.sh: --days wants a number, got $days" >&2; exit 2; }
mkdir -p "$out"
umask 077

if [[ -e "$out/ca.pem" && $force -eq 0 ]]; then
  echo "make_certs.sh: keeping the CA in $out (--force makes a new one and new certificates)" >&2
fi

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [[ ! -e "$out/ca.pem" || $force -eq 1 ]]; then
  key "$out/ca.key"
  openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/CN=mvd-cluster CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"
  force=1  # a new CA invalidates every certificate signed by the old one
fi

# sign NAME EKU SAN_LINE [REDO]
sign() {
  local name="$1" eku="$2" san="$3" redo="${4:-0}" ext
  if [[ -e "$out/$name.pem" && $force -eq 0 && $redo -eq 0 ]]; then return; fi
  key "$out/$name.key"
  ext="$(mktemp)"
  {
    echo "basicConstraints=critical,CA:FALSE"
    echo "keyUsage=critical,digitalSignature,keyEncipherment"
    echo "extendedKeyUsage=$eku"
    echo "subjectAltName=$san"
  } >"$ext"
  openssl req -new -key "$out/$name.key" -subj "/CN=$name" -out "$out/$name.csr"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -days "$days" -sha256 -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$ext" "$out/$name.csr"
}

san="DNS:localhost,IP:127.0.0.1"
for s in "${sans[@]+"${sans[@]}"}"; do
  if [[ "$s" =~ ^[0-9.]+$ || "$s" == *:* ]]; then san+=",IP:$s"; else san+=",DNS:$s"; fi
done
sign router "serverAuth,clientAuth" "$san" "$(( ${#sans[@]} > 0 ))"
IFS=',' read -r -a names <<<"$clients"
for n in "${names[@]}"; do
  [[ "$n" =~ ^[A-Za-z0-9_-]+$ ]] || { echo "make_certs.sh: bad client name '$n'" >&2; exit 2; }
  [[ "$n" == router || "$n" == ca ]] && { echo "make_certs.sh: '$n' is reserved" >&2; exit 2; }
  sign "$n" "clientAuth" "DNS:$n"
done
rm -f "$out/ca.srl"
chmod 644 "$out"/*.pem

touch "$out/credentials.txt"
chmod 600 "$out/credentials.txt"
IFS=',' read -r -a unames <<<"$users"
for u in "${unames[@]}"; do
  [[ "$u" =~ ^[A-Za-z0-9_-]+$ ]] || { echo "make_certs.sh: bad user name '$u'" >&2; exit 2; }
  grep -q "^$u:" "$out/credentials.txt" && continue
  pw="$(openssl rand -base64 48 | tr -dc 'A-Za-z0-9' | head -c 24)"
  echo "$u:$pw" >>"$out/credentials.txt"
done
have="$(openssl x509 -in "$out/router.pem" -noout -ext subjectAltName | tail -n +2 | tr -d ' ')"
echo "certificates in $out: ca.pem, router.pem ($have), ${clients//,/.pem, }.pem"
echo "passwords in $out/credentials.txt (users: $users): copy one into your client-*auth.json5"
