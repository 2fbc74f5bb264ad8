#!/usr/bin/env bash
# Builds static tern-plant, tern-autopilot and tern binaries and their FROM-scratch images
# (tern-plant:local, tern-autopilot:local, tern:local). Needs no registry: nothing is pulled.
set -euo pipefail
cd "$(dirname "$0")/.."
target=x86_64-unknown-linux-gnu
# PKG_CONFIG_ALL_STATIC: the figures' font libraries (freetype, fontconfig) link statically
# with what they need (zlib, libpng, brotli, expat), from Debian's -dev packages.
PKG_CONFIG_ALL_STATIC=1 RUSTFLAGS="-C target-feature=+crt-static -C strip=debuginfo" \
  cargo build --release --locked --target "$target" --target-dir target/static \
  -p tern-sitl -p tern-cli --bins
ctx=target/docker-context
rm -rf "$ctx" && mkdir -p "$ctx/data"
cp "target/static/$target/release/tern-plant" "target/static/$target/release/tern-autopilot" \
  "target/static/$target/release/tern" "$ctx/"
cp -r sitl/scenarios "$ctx/scenarios"
for name in plant autopilot; do
  docker build --quiet -f "docker/Dockerfile.$name" -t "tern-$name:local" "$ctx" >/dev/null
  echo "built tern-$name:local"
done
docker build --quiet -f docker/Dockerfile.tern -t tern:local "$ctx" >/dev/null
echo "built tern:local"
