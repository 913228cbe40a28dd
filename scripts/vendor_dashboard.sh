#!/usr/bin/env bash
# Rebuild the dashboard's vendored JavaScript (service/dashboard/vendor/) from the npm
# registry: three.js with GLTFLoader + OrbitControls and GaussianSplats3D's DropInViewer
# (bundled by esbuild, sharing one three, into one minified script that defines the global
# `DM4D3D`) and uPlot (its own minified IIFE build and CSS), each with its licence. The versions are pinned here; bump them, run this, commit the
# files. Needs node + npm and the registry; nothing is fetched at run time (no CDN).
set -euo pipefail
THREE_VERSION=0.187.0
UPLOT_VERSION=1.6.32
ESBUILD_VERSION=0.28.2
SPLATS_VERSION=0.4.7  # @mkkellogg/gaussian-splats-3d

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="$here/service/dashboard/vendor"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$work"
npm init -y >/dev/null
npm install --no-audit --no-fund --save-exact \
  "three@$THREE_VERSION" "uplot@$UPLOT_VERSION" "esbuild@$ESBUILD_VERSION" \
  "@mkkellogg/gaussian-splats-3d@$SPLATS_VERSION" >/dev/null
cat > entry.js <<'JS'
export {
  AmbientLight, AnimationMixer, Box3, Clock, Color, DirectionalLight, GridHelper,
  LoopRepeat, PerspectiveCamera, Scene, SRGBColorSpace, Vector3, WebGLRenderer,
} from "three";
export { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
export { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
export { DropInViewer, SceneFormat } from "@mkkellogg/gaussian-splats-3d";
JS
mkdir -p "$out"
./node_modules/.bin/esbuild entry.js --bundle --minify --format=iife --global-name=DM4D3D \
  --legal-comments=none --target=es2020 --outfile="$out/three-viewer.min.js" --log-level=warning
cp node_modules/three/LICENSE "$out/LICENSE-three.txt"
cp node_modules/@mkkellogg/gaussian-splats-3d/LICENSE "$out/LICENSE-gaussian-splats-3d.txt"
cp node_modules/uplot/dist/uPlot.iife.min.js "$out/uplot.iife.min.js"
cp node_modules/uplot/dist/uPlot.min.css "$out/uplot.min.css"
cp node_modules/uplot/LICENSE "$out/LICENSE-uplot.txt"
cat > "$out/VERSIONS.txt" <<TXT
Built by scripts/vendor_dashboard.sh from the npm registry; do not edit by hand.
three@$THREE_VERSION (MIT), @mkkellogg/gaussian-splats-3d@$SPLATS_VERSION (MIT): three-viewer.min.js
  (three + GLTFLoader + OrbitControls + GaussianSplats3D DropInViewer, esbuild@$ESBUILD_VERSION)
uplot@$UPLOT_VERSION (MIT): uplot.iife.min.js, uplot.min.css
TXT
ls -l "$out"
