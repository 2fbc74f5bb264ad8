#!/usr/bin/env bash
# Real-time SITL for a ground station: the autopilot on its default ports (GCS 18570,
# streaming to 127.0.0.1:14550 where QGroundControl, MAVProxy and `udpin:` scripts listen),
# and the plant flying a scenario until Ctrl-C. Usage: sitl/run-realtime.sh [SCENARIO]
set -euo pipefail
cd "$(dirname "$0")/.."
scenario=${1:-sitl/scenarios/paper-1.toml}
# The README's build (the whole workspace, same features): nothing rebuilds after it.
cargo build --release --workspace -q
bin=target/release
"$bin/tern-autopilot" --scenario "$scenario" --mode realtime &
ap=$!
trap 'kill $ap 2>/dev/null; wait $ap 2>/dev/null' EXIT
"$bin/tern-plant" --scenario "$scenario" --mode realtime --forever \
  --autopilot udpout:127.0.0.1:14560
