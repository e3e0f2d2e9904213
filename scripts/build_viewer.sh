#!/usr/bin/env bash
# Rebuilds ponymitsuba/viewer/static/ (a development step: the built files are committed and shipped in the
# package, so neither installing nor viewing needs npm or a network). npm installs the pinned three.js and
# esbuild of ponymitsuba/viewer/js/package.json; esbuild bundles viewer.js with three.js, GLTFLoader and
# OrbitControls into one minified classic script; three.js's licence is copied beside it.
set -euo pipefail
cd "$(dirname "$0")/../ponymitsuba/viewer/js"
npm install --no-audit --no-fund
npx esbuild viewer.js --bundle --minify --format=iife --global-name=PonyViewer --target=es2020 \
    --legal-comments=eof --outfile=../static/ponymitsuba-viewer.min.js
cp node_modules/three/LICENSE ../static/LICENSE.three.txt
echo "build_viewer: wrote ponymitsuba/viewer/static/ponymitsuba-viewer.min.js ($(wc -c < ../static/ponymitsuba-viewer.min.js) bytes)"
