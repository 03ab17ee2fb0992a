#!/usr/bin/env bash
# Re-vendor three.js from the npm registry into src/avalips/web/vendor/three/ so the viewer
# loads nothing from the internet. Usage: tools/vendor_three.sh [VERSION] (default: the
# version pinned below). Needs npm.
set -euo pipefail
VERSION="${1:-0.187.0}"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
DEST="$ROOT/src/avalips/web/vendor/three"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT

(cd "$TMP" && npm pack "three@$VERSION" --silent >/dev/null && tar xzf "three-$VERSION.tgz")
PKG="$TMP/package"
rm -rf "$DEST"
mkdir -p "$DEST/addons/loaders" "$DEST/addons/utils" "$DEST/addons/controls"
cp "$PKG/LICENSE" "$DEST/LICENSE"
cp "$PKG/build/three.module.js" "$PKG/build/three.core.js" "$DEST/"
cp "$PKG/examples/jsm/loaders/GLTFLoader.js" "$DEST/addons/loaders/"
cp "$PKG/examples/jsm/utils/BufferGeometryUtils.js" "$PKG/examples/jsm/utils/SkeletonUtils.js" \
  "$DEST/addons/utils/"
cp "$PKG/examples/jsm/controls/OrbitControls.js" "$DEST/addons/controls/"
printf 'three %s from the npm registry (MIT, see LICENSE); re-vendor with tools/vendor_three.sh\n' \
  "$VERSION" > "$DEST/VERSION"
echo "vendored three $VERSION into $DEST"
