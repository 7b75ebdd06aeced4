#!/usr/bin/env bash
# Issue 3's homogeneous-sphere sweep (the paper's Fig. 12) at a reduced size: twenty spheres
# spanning GGX/Beckmann roughness 0.02-0.5 and specular-to-diffuse ratios rho_s/rho_d from
# 0.05 to 20, captured under an environment, relit under others at novel poses.
# Usage: scripts/spheres.sh OUT_DIR [ENV] [POINTS] [FRAMES] [PX]
# (release build; ENV defaults to the procedural studio, relit under afm eval's defaults;
# CASES="0 5 9" runs a subset of the twenty; SHADING=samples renders the captures shading every
# pixel sample instead of each surface point with the radiance interpolated, tens of times slower;
# PARAMS=FILE passes a JSON file of parameter overrides to afm reconstruct --params)
set -euo pipefail
out=${1:?usage: scripts/spheres.sh OUT_DIR [ENV] [POINTS] [FRAMES] [PX]}
env=${2:-studio}
pts=${3:-24}
frames=${4:-96}
px=${5:-96}
afm=${AFM:-target/release/afm}
mkdir -p "$out"
# roughness, family, rho_d, rho_s: ratios 0.05, 0.5, 2 and 20 across the roughness range.
cases=(
  "0.02 ggx 0.10 2.0" "0.02 beckmann 0.40 0.8" "0.03 ggx 0.50 0.025" "0.04 beckmann 0.25 0.5"
  "0.05 ggx 0.40 0.2" "0.06 beckmann 0.10 2.0" "0.08 ggx 0.25 0.5" "0.10 beckmann 0.50 0.025"
  "0.12 ggx 0.10 2.0" "0.15 beckmann 0.40 0.8" "0.15 ggx 0.25 0.5" "0.20 beckmann 0.40 0.2"
  "0.20 ggx 0.50 0.025" "0.25 ggx 0.10 2.0" "0.30 beckmann 0.25 0.5" "0.35 ggx 0.40 0.8"
  "0.40 beckmann 0.10 2.0" "0.40 ggx 0.40 0.2" "0.50 ggx 0.25 0.5" "0.50 beckmann 0.50 0.025"
)
printf "%-4s %-9s %-6s %-6s %-6s %9s %9s %9s %7s %6s\n" "#" family rough rho_d rho_s "relit%" "diffuse%" "spec%" NDF seconds
pick=${CASES:-$(seq 0 $((${#cases[@]} - 1)))}
for i in $pick; do
  read -r rough fam rd rs <<<"${cases[$i]}"
  d="$out/s$i"; t0=$(date +%s)
  "$afm" synth --out "$d/capture" --force --shape sphere --axes 2 --frames "$frames" --camera ortho \
    --width "$px" --height "$px" --points "${pts}x${pts}" --backend cpu --material homogeneous \
    --ndf "$fam" --roughness "$rough" --rho-d "$rd,$rd,$rd" --rho-s "$rs,$rs,$rs" --env "$env" --env-n 64 \
    --shading "${SHADING:-points}" >"$d.synth.log" 2>&1
  "$afm" reconstruct "$d/capture" --out "$d/result" --points "${pts}x${pts}" --iterations 4 \
    ${PARAMS:+--params "$PARAMS"} >"$d.recon.log" 2>&1
  "$afm" eval "$d/result" --truth "$d/capture/truth" --env-n 64 --backend cpu --out "$d/report.json" >"$d.eval.txt" 2>&1
  read -r relit dif spec ndf < <(python3 -c "
import json,sys; r=json.load(open('$d/report.json'))
n=lambda v: float('nan') if v is None else v
e=lambda k: n((r.get(k) or {}).get('error'))
print(100*n(r.get('relight_mean')), 100*e('diffuse_albedo'), 100*e('specular_albedo'), n(r.get('ndf')))")
  printf "%-4s %-9s %-6s %-6s %-6s %9.1f %9.1f %9.1f %7.2f %6s\n" $i $fam $rough $rd $rs $relit $dif $spec $ndf $(( $(date +%s) - t0 ))
done | tee "$out/table.txt"
python3 - "$out/table.txt" <<'PY'
import sys
v=[float(l.split()[5]) for l in open(sys.argv[1]) if l.split()[0].isdigit()]
print(f"spheres {len(v)}: mean relit error {sum(v)/len(v):.1f}%, worst {max(v):.1f}% (targets 7% and 14%)")
PY
