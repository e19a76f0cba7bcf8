#!/usr/bin/env bash
# make-certs.sh — the certificate authority and certificates of a jointflow
# deployment (TLS with client certificates, docs/security.md).
#
# Usage:
#   make-certs.sh [--dir DIR] ca [COMMON_NAME]
#       A new CA in DIR (ca.pem, ca.key). Refuses to overwrite one.
#   make-certs.sh [--dir DIR] [--days N] [--expired] server NAME SAN [SAN ...]
#       The router's server certificate DIR/NAME.pem + DIR/NAME.key, signed by
#       DIR's CA. SANs are what clients connect to and verify
#       (verify_name_on_connect): DNS:router.clinic.example IP:192.0.2.10 IP:127.0.0.1
#       The common name is NAME.
#   make-certs.sh [--dir DIR] [--days N] [--expired] client COMMON_NAME [NAME]
#       A client certificate (extendedKeyUsage clientAuth) for one machine or
#       one subject's hub: DIR/NAME.pem + DIR/NAME.key (NAME defaults to the
#       common name). The router's access control matches the COMMON_NAME
#       (deploy/zenoh/router.json5, subjects/cert_common_names).
#
# Options:
#   --dir DIR    where the CA lives and certificates are written (default ./certs).
#                A second, unrelated CA for tests is just another --dir.
#   --days N     validity of a server or client certificate (default 397).
#                The CA is valid for 3650 days.
#   --expired    make a certificate whose validity ended yesterday (for tests:
#                the router must refuse it).
#
# Naming convention (docs/security.md): router `router.clinic`; clinic machines
# `clinic-server`, `wearable-hub.{site}`, `kinect-pc.{site}`; a home hub
# `hub.{site}.{subject}` (e.g. hub.home-0412.s-0412).
#
# Keys are EC P-256 in PKCS#8 PEM (what rustls, inside zenoh, reads), written
# with mode 600. The CA key never leaves the machine that runs this script:
# copy only ca.pem, NAME.pem and NAME.key to the machine NAME.
set -euo pipefail

usage() { sed -n '2,/^set -euo/p' "$0" | sed -e 's/^# \{0,1\}//' -e '/^set -euo/d' >&2; exit 2; }
die() { echo "make-certs.sh: $*" >&2; exit 1; }

command -v openssl >/dev/null || die "openssl is not installed"

dir=./certs
days=397
expired=0
while [[ $# -gt 0 ]]; do
    case "$1" in
        --dir) dir=${2:?--dir needs a directory}; shift 2 ;;
        --days) days=${2:?--days needs a number}; shift 2 ;;
        --expired) expired=1; shift ;;
        -h|--help) usage ;;
        --) shift; break ;;
        -*) die "unknown option $1 (see --help)" ;;
        *) break ;;
    esac
done
[[ $# -ge 1 ]] || usage
cmd=$1; shift
[[ "$days" =~ ^[1-9][0-9]*$ ]] || die "--days must be a positive integer, not '$days'"

# A common name or file name: no '/', no spaces, nothing the shell or the
# openssl -subj syntax would misread.
check_name() {
    [[ "$1" =~ ^[A-Za-z0-9][A-Za-z0-9._:-]*$ ]] \
        || die "$2 '$1' may hold only letters, digits, '.', '_', ':' and '-'"
}

newkey() {
    (umask 077 && openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null)
}

# openssl ca keeps a small database next to the CA; it lets us set exact
# start and end dates (an expired certificate for tests) and gives each
# certificate a unique serial.
ca_conf() {
    cat <<CONF
[ ca ]
default_ca = jf_ca
[ jf_ca ]
dir = $dir
database = \$dir/ca.index
new_certs_dir = \$dir/ca.issued
serial = \$dir/ca.serial
certificate = \$dir/ca.pem
private_key = \$dir/ca.key
default_md = sha256
policy = jf_policy
unique_subject = no
copy_extensions = none
email_in_dn = no
[ jf_policy ]
commonName = supplied
[ server_ext ]
basicConstraints = critical, CA:false
keyUsage = critical, digitalSignature
extendedKeyUsage = serverAuth
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
subjectAltName = \${ENV::JF_SAN}
[ client_ext ]
basicConstraints = critical, CA:false
keyUsage = critical, digitalSignature
extendedKeyUsage = clientAuth
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
CONF
}

sign() {  # sign NAME COMMON_NAME EXTENSION
    local name=$1 cn=$2 ext=$3
    [[ -f "$dir/ca.pem" && -f "$dir/ca.key" ]] || die "no CA in $dir (run: make-certs.sh --dir $dir ca)"
    [[ ! -e "$dir/$name.pem" ]] || die "$dir/$name.pem exists; remove it first to replace it"
    local start end
    if [[ $expired -eq 1 ]]; then
        start=$(date -u -d '-30 days' +%Y%m%d%H%M%SZ)
        end=$(date -u -d '-1 day' +%Y%m%d%H%M%SZ)
    else
        start=$(date -u -d '-5 minutes' +%Y%m%d%H%M%SZ)  # tolerate small clock skew
        end=$(date -u -d "+$days days" +%Y%m%d%H%M%SZ)
    fi
    newkey "$dir/$name.key"
    openssl req -new -key "$dir/$name.key" -subj "/CN=$cn" -out "$dir/$name.csr" 2>/dev/null
    openssl ca -batch -notext -config <(ca_conf) -extensions "$ext" \
        -startdate "$start" -enddate "$end" \
        -in "$dir/$name.csr" -out "$dir/$name.pem" 2>"$dir/$name.log" \
        || { cat "$dir/$name.log" >&2; die "signing $name failed"; }
    rm -f "$dir/$name.csr" "$dir/$name.log"
    echo "$dir/$name.pem ($cn, $(openssl x509 -in "$dir/$name.pem" -noout -enddate))"
}

case "$cmd" in
    ca)
        cn=${1:-jointflow CA}
        [[ ! -e "$dir/ca.key" ]] || die "$dir/ca.key exists; a new CA would invalidate every certificate"
        mkdir -p "$dir/ca.issued"
        chmod 700 "$dir"
        : >"$dir/ca.index"
        openssl rand -hex 16 >"$dir/ca.serial"
        newkey "$dir/ca.key"
        openssl req -x509 -new -key "$dir/ca.key" -sha256 -days 3650 -subj "/CN=$cn" \
            -addext "basicConstraints=critical,CA:true,pathlen:0" \
            -addext "keyUsage=critical,keyCertSign,cRLSign" \
            -addext "subjectKeyIdentifier=hash" \
            -out "$dir/ca.pem" 2>/dev/null
        echo "$dir/ca.pem ($cn)"
        ;;
    server)
        [[ $# -ge 2 ]] || die "server needs NAME and at least one SAN (DNS:host or IP:address)"
        name=$1; shift
        check_name "$name" "server name"
        san=""
        for s in "$@"; do
            [[ "$s" =~ ^(DNS|IP):[A-Za-z0-9.:_-]+$ ]] || die "SAN '$s' is not DNS:name or IP:address"
            san=${san:+$san,}$s
        done
        JF_SAN=$san sign "$name" "$name" server_ext
        ;;
    client)
        [[ $# -ge 1 && $# -le 2 ]] || die "client needs COMMON_NAME [NAME]"
        check_name "$1" "common name"
        name=${2:-$1}
        check_name "$name" "file name"
        JF_SAN=unused sign "$name" "$1" client_ext
        ;;
    *) die "unknown command '$cmd' (ca, server, client; see --help)" ;;
esac
