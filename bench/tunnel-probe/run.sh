#!/usr/bin/env bash
# iceoryx2's tunnel (iceoryx2-link-tunnel 0.10.0 + the zenoh link carrier 0.10.0) between two
# network namespaces joined by a veth pair (169.254.80.1/.2; nothing outside this machine is
# addressed), each with an iceoryx2 system of its own (prefixes l_ and a_): a publisher of
# HalfCheetah-sized chunks (32 rows × 44 f32, with sequence numbers) on the actor side, a
# subscriber counting arrivals and gaps on the learner side. Root only.
#   bench/tunnel-probe/run.sh [SECONDS]
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
seconds="${1:-5}"
[ "$(id -u)" = 0 ] || { echo "run.sh: network namespaces need root" >&2; exit 1; }
export CARGO_TARGET_DIR="$root/target/tunnel-probe"
cargo build --release -j"$(nproc)" --manifest-path "$here/Cargo.toml" >&2
probe="$CARGO_TARGET_DIR/release/shmrl-tunnel-probe"
l=shmrl-probe-l; a=shmrl-probe-a
cleanup() { ip netns del "$l" 2>/dev/null || true; ip netns del "$a" 2>/dev/null || true; }
trap cleanup EXIT
cleanup
ip netns add "$l"; ip netns add "$a"
ip link add shprobe-l type veth peer name shprobe-a
ip link set shprobe-l netns "$l"; ip link set shprobe-a netns "$a"
ip -n "$l" addr add 169.254.80.1/30 dev shprobe-l; ip -n "$a" addr add 169.254.80.2/30 dev shprobe-a
for ns in "$l" "$a"; do ip -n "$ns" link set lo up; done
ip -n "$l" link set shprobe-l up; ip -n "$a" link set shprobe-a up
measure() { # label, then the publisher's rate in chunks/s (0: as fast as it is taken)
  ip netns exec "$l" "$probe" tunnel l_ listen tcp/169.254.80.1:7448 2>/dev/null & tl=$!
  ip netns exec "$a" "$probe" tunnel a_ connect tcp/169.254.80.1:7448 2>/dev/null & ta=$!
  sleep 1
  ip netns exec "$l" "$probe" subscribe l_ "$((seconds + 6))" > "$CARGO_TARGET_DIR/sub.json" & sub=$!
  sleep 1
  pub=$(ip netns exec "$a" "$probe" publish a_ 32 44 "$seconds" "$2")
  wait "$sub"
  kill "$tl" "$ta" 2>/dev/null || true; wait "$tl" "$ta" 2>/dev/null || true
  echo "$1: publisher $pub; subscriber $(cat "$CARGO_TARGET_DIR/sub.json")"
}
measure "as fast as taken" 0
measure "an actor's pace (585 chunks/s = 18.7 k rows/s)" 585
