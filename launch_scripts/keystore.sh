#!/usr/bin/env bash
# An SROS2-style DDS Security keystore for the ridematch nodes, made with openssl:
#   keystore.sh DIR [--deny NODE:TOPIC]...
# DIR/public/ca.cert.pem, DIR/private/ca.key.pem   one certificate authority (prime256v1), for
#                                                  identities and permissions alike, as SROS2 does
# DIR/enclaves/governance.{xml,p7s}               the domain's rules (ridematch security-documents)
# DIR/enclaves/ridematch/<node>/                  per node: cert.pem + key.pem (its identity,
#     CN=ridematch_<node>), identity_ca.cert.pem, permissions_ca.cert.pem, governance.p7s,
#     permissions.{xml,p7s} (exactly the topics the topic table gives the node)
# --deny NODE:TOPIC leaves a DDS topic (e.g. match_maker:rt/match/assignments) out of a node's
# permissions (the tests use it). Nodes use it with `--keystore DIR` (or ROS_SECURITY_KEYSTORE).
# The private keys are not encrypted (rustdds cannot read encrypted identity keys yet): protect DIR.
set -euo pipefail
[ $# -ge 1 ] || { echo "usage: $0 DIR [--deny NODE:TOPIC]..." >&2; exit 2; }
dir=$1
shift
deny=()
while [ $# -gt 0 ]; do
  case $1 in
    --deny) [ $# -ge 2 ] || { echo "--deny needs NODE:TOPIC" >&2; exit 2; }; deny+=(--deny "$2"); shift 2 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done
root=$(cd "$(dirname "$0")/.." && pwd)
bin=${RIDEMATCH_BIN:-$root/target/release/ridematch}
[ -x "$bin" ] || { echo "no ridematch binary at $bin (cargo build --release, or set RIDEMATCH_BIN)" >&2; exit 1; }
command -v openssl > /dev/null || { echo "keystore.sh needs openssl (apt-get install openssl)" >&2; exit 1; }

mkdir -p "$dir/public" "$dir/private" "$dir/enclaves"
chmod 700 "$dir/private"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
openssl ecparam -name prime256v1 -out "$work/ec.pem"
if [ ! -f "$dir/private/ca.key.pem" ]; then
  openssl req -x509 -newkey "ec:$work/ec.pem" -nodes -sha256 -days 3650 \
    -keyout "$dir/private/ca.key.pem" -out "$dir/public/ca.cert.pem" \
    -subj "/O=ridematch/CN=ridematch_ca" 2> "$work/log" || { cat "$work/log" >&2; exit 1; }
fi
ca=$dir/public/ca.cert.pem
cakey=$dir/private/ca.key.pem
sign() { openssl smime -sign -text -in "$1" -out "$2" -signer "$ca" -inkey "$cakey" 2> "$work/log" || { cat "$work/log" >&2; exit 1; }; }

"$bin" security-documents --out "$work/docs" "${deny[@]}"
cp "$work/docs/governance.xml" "$dir/enclaves/governance.xml"
sign "$dir/enclaves/governance.xml" "$dir/enclaves/governance.p7s"
serial=1
for subject_file in "$work"/docs/*.subject; do
  node=$(basename "$subject_file" .subject)
  enclave=$dir/enclaves/ridematch/$node
  mkdir -p "$enclave"
  # CN=ridematch_<node>,O=ridematch → /O=ridematch/CN=ridematch_<node> for openssl.
  cn=$(sed -n 's/^CN=\([^,]*\),O=\(.*\)$/\/O=\2\/CN=\1/p' "$subject_file")
  [ -n "$cn" ] || { echo "cannot read the subject in $subject_file" >&2; exit 1; }
  openssl req -newkey "ec:$work/ec.pem" -nodes -sha256 -keyout "$enclave/key.pem" \
    -out "$work/$node.csr" -subj "$cn" 2> "$work/log" || { cat "$work/log" >&2; exit 1; }
  openssl x509 -req -sha256 -days 3650 -in "$work/$node.csr" -CA "$ca" -CAkey "$cakey" \
    -set_serial $((serial++)) -out "$enclave/cert.pem" 2> "$work/log" || { cat "$work/log" >&2; exit 1; }
  chmod 600 "$enclave/key.pem"
  cp "$ca" "$enclave/identity_ca.cert.pem"
  cp "$ca" "$enclave/permissions_ca.cert.pem"
  cp "$dir/enclaves/governance.p7s" "$enclave/governance.p7s"
  cp "$work/docs/$node.permissions.xml" "$enclave/permissions.xml"
  sign "$enclave/permissions.xml" "$enclave/permissions.p7s"
done
echo "keystore in $dir: enclaves $(cd "$dir/enclaves" && find ridematch -mindepth 1 -maxdepth 1 -type d | sort | tr '\n' ' ')"
