#!/bin/sh
# Makes a private CA and the certificates a POET run needs for TLS and mutual TLS.
#
#   sh deploy/tls/make-certificates.sh DIR COORDINATOR-NAME-OR-IP [MORE NAMES OR IPS...] [-- WORKER-NAME...]
#
# DIR gets: ca.pem and ca.key (the CA; keep ca.key offline), coordinator.pem and
# coordinator.key (the coordinator's certificate, valid for every name and IP given),
# and for each worker name W (default: one named "worker") W.pem and W.key, a client
# certificate for mutual TLS.  Keys are EC P-256, certificates valid for 825 days.
# Copy ca.pem to every machine; coordinator.* to the coordinator; W.* to worker W.
set -eu
[ $# -ge 2 ] || { echo "usage: $0 DIR COORDINATOR-NAME-OR-IP [NAME-OR-IP...] [-- WORKER-NAME...]" >&2; exit 2; }
dir=$1; shift
mkdir -p "$dir"; chmod 700 "$dir"
san=""; workers=""
while [ $# -gt 0 ]; do
  case $1 in
    --) shift; workers="$*"; break ;;
    *[!0-9.]*) san="$san,DNS:$1" ;;  # a name
    *) san="$san,IP:$1" ;;           # an IPv4 address
  esac
  shift
done
san=${san#,}
key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; chmod 600 "$1"; }

key "$dir/ca.key"
openssl req -x509 -new -key "$dir/ca.key" -out "$dir/ca.pem" -days 825 -subj "/CN=POET run CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"

sign() {  # sign NAME SUBJECT-CN EXTENSIONS
  key "$dir/$1.key"
  openssl req -new -key "$dir/$1.key" -subj "/CN=$2" -out "$dir/$1.csr"
  printf '%s\n' "$3" > "$dir/$1.ext"
  openssl x509 -req -in "$dir/$1.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
    -out "$dir/$1.pem" -days 825 -extfile "$dir/$1.ext" 2>/dev/null
  rm -f "$dir/$1.csr" "$dir/$1.ext"
}
sign coordinator poet-coordinator "basicConstraints=CA:FALSE
extendedKeyUsage=serverAuth
subjectAltName=$san"
for worker in ${workers:-worker}; do
  sign "$worker" "$worker" "basicConstraints=CA:FALSE
extendedKeyUsage=clientAuth"
done
echo "made in $dir: ca.pem, coordinator.pem/.key, ${workers:-worker} .pem/.key"
