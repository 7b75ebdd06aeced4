#!/usr/bin/env bash
# Accuracy measurements of issue 3 at reduced sizes (release build, 2 cores): each case is
# synthesised, reconstructed and scored with `afm eval` under environments the capture did
# not use. Usage: scripts/measure.sh OUT_DIR [SHARED_DIR]
set -euo pipefail
out=${1:?usage: scripts/measure.sh OUT_DIR [SHARED_DIR]}
shared=${2:-$(dirname "$0")/../../shared}
afm=${AFM:-target/release/afm}
mkdir -p "$out"
run() { # name points frames px synth-args... -- eval-args...
  local name=$1 pts=$2 frames=$3 px=$4; shift 4
  local synth=() evalargs=()
  while [[ $# -gt 0 && $1 != -- ]]; do synth+=("$1"); shift; done
  [[ $# -gt 0 ]] && shift
  evalargs=("$@")
  local d="$out/$name"
  local t0=$(date +%s)
  "$afm" synth --out "$d/capture" --force --shape sphere --axes 2 --frames "$frames" \
    --camera ortho --width "$px" --height "$px" --points "${pts}x${pts}" --backend cpu "${synth[@]}" >"$d.synth.log" 2>&1
  "$afm" reconstruct "$d/capture" --out "$d/result" --points "${pts}x${pts}" --iterations 4 >"$d.recon.log" 2>&1
  "$afm" eval "$d/result" --truth "$d/capture/truth" --env-n 64 --backend cpu "${evalargs[@]}" --out "$d/report.json" >"$d.eval.txt" 2>&1
  echo "== $name (${pts}x${pts} points, $frames frames, ${px}px): $(( $(date +%s) - t0 )) s"
  grep -v "XDG\|trace backend" "$d.eval.txt"
  grep "paper's breakdown" "$d.recon.log" || true
}
mkdir -p "$out"
run diffuse 24 96 96 --material diffuse-patchwork --env studio --env-n 64
run step-gauss-0.06 24 96 96 --material homogeneous --ndf gaussian --roughness 0.06 --rho-d 0.2,0.2,0.2 --rho-s 4,4,4 --env step:4 --env-n 64
run studio-exr 32 180 128 --material patchwork --env "$shared/data/envmaps/studio.exr" --env-n 64 -- \
  --env "$shared/data/envmaps/courtyard.exr" --env "$shared/data/envmaps/forest.exr"
