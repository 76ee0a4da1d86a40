#!/usr/bin/env bash
# Vendor the dashboard's chart library (Vega, Vega-Lite, vega-embed) into service/static: the exact
# versions below, their minified UMD builds and licenses, from the npm registry. Nothing is fetched at
# run time; the files are committed. To upgrade: change a version, run this, run the browser test
# (tests/service/test_dashboard_browser.py), commit service/static/ and this script.
#
#     scripts/vendor_js.sh            # needs npm and the registry; writes service/static/
set -euo pipefail

VEGA=6.4.0
VEGA_LITE=6.5.0
VEGA_EMBED=7.3.0

root="$(cd "$(dirname "$0")/.." && pwd)"
out="$root/service/static"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

cd "$work"
npm pack --silent "vega@$VEGA" "vega-lite@$VEGA_LITE" "vega-embed@$VEGA_EMBED" >/dev/null
for spec in "vega $VEGA" "vega-lite $VEGA_LITE" "vega-embed $VEGA_EMBED"; do
  read -r pkg version <<<"$spec"
  mkdir "$pkg"
  tar xzf "$pkg-$version.tgz" -C "$pkg" --strip-components=1
  # the builds name a source map that is not vendored: drop the comment so no browser asks for it
  sed '/^\/\/# sourceMappingURL=/d' "$pkg/build/$pkg.min.js" >"$out/$pkg.min.js"
  cp "$pkg/LICENSE" "$out/$pkg.LICENSE"
  echo "$pkg $version $(sha256sum "$out/$pkg.min.js" | cut -d' ' -f1)"
done | tee "$out/vendor.txt"
