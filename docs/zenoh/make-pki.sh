#!/bin/sh
# make-pki.sh DIR [SAN]: a certificate authority and the two leaf certificates an mbvp pair needs for TLS and
# mutual TLS (README, "Security: TLS, mutual TLS and access control"); EC P-256 keys, valid for 365 days.
#   DIR/ca.pem, ca.key            the CA (basicConstraints CA:TRUE): what both sides trust; keep ca.key offline
#   DIR/decoder.pem, decoder.key  the listening side's certificate (serverAuth), SAN = the address encoders dial
#   DIR/encoder.pem, encoder.key  the connecting side's certificate (clientAuth, CN encoder) for mutual TLS
# SAN defaults to IP:127.0.0.1,DNS:localhost; give the decoder's address, e.g. IP:192.168.1.5,DNS:decoder.lan
set -eu
dir=$1
san=${2:-IP:127.0.0.1,DNS:localhost}
mkdir -p "$dir"
cd "$dir"
umask 077
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 365 -subj "/CN=mbvp CA" -keyout ca.key -out ca.pem -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"

leaf() {   # NAME EXTENDED_KEY_USAGE SUBJECT_ALT_NAME: a key, a request, and the CA's signature on it
    printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=%s\nsubjectAltName=%s\n' "$2" "$3" > "$1.ext"
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$1" -keyout "$1.key" -out "$1.csr"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 365 -extfile "$1.ext" -out "$1.pem"
    rm -f "$1.csr" "$1.ext"
}
leaf decoder serverAuth "$san"
leaf encoder clientAuth "DNS:encoder"
chmod 644 ca.pem decoder.pem encoder.pem
