#!/usr/bin/env bash
# The gpu-bundle wheels in fewer device calls: gpu-bundle's wheels are deflate-zipped (warp alone
# is 149 MB, four calls); here they are unpacked into one site folder and packed with the G1
# assets and the sphere cache as one tar.xz, split in 30 MiB parts under .gpu/m1, .gpu/m2, ...
# (the working tree, ~29 MiB with the demos and results, travels with each: 64 MiB a call). Every wheel gpu-bundle resolved goes in (a
# bundle built with ray carries Ray) except mujoco-studio (MuJoCo's new viewer, never imported).
#   bash bench/gpu_min_bundle.sh          # after gpu-bundle wrote .gpu/1..5 and .gpu/pyt
# Device calls, back to back (the machine stays warm ~30 s), the last one also starting the work:
#   carry [".gpu/m1"]: mkdir -p /tmp/mp && cp .gpu/m1/* /tmp/mp/
#   ... one per folder ...
#   carry [".gpu/mN"]: cp .gpu/mN/* /tmp/mp/ && . bench/gpu_min_env.sh && STEPS=... bash bench/gpu_next.sh
set -euo pipefail
cd "$(dirname "$0")/.."
G1=${HMG_G1_DIR:-$HOME/.cache/hmg_warp/g1/mjlab-1.6.0}
SPHERES=${HMG_CACHE_DIR:-$HOME/.cache/hmg_warp}/spheres
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
mkdir -p "$work/whl" "$work/pack/site" "$work/pack/hmg-cache"
cp .gpu/[0-9]*/*.whl "$work/whl/"
for w in .gpu/pyt/*.whl; do [ -e "$w" ] && cp "$w" "$work/whl/"; done  # older gpu-bundle versions kept pure-Python wheels there
for first in .gpu/[0-9]*/*.whl.part000; do  # the wheels gpu-bundle split over its folders
  [ -e "$first" ] || continue
  name=$(basename "$first" .part000)
  printf '%s\n' .gpu/[0-9]*/"$name".part* | sed 's/.*\.part\([0-9]*\)$/\1 &/' | sort -n | cut -d' ' -f2 \
    | while read -r part; do cat "$part"; done > "$work/whl/$name"
done
for w in "$work"/whl/*.whl; do
  case $(basename "$w") in mujoco_studio-*) continue ;; esac
  unzip -q -o "$w" -d "$work/pack/site"
done
rm -rf "$work/pack/site/warp/tests" "$work/pack/site/warp/examples"
cp -r "$G1" "$work/pack/g1"
[ -d "$SPHERES" ] && cp -r "$SPHERES" "$work/pack/hmg-cache/"
(cd "$work/pack" && tar -cf - site g1 hmg-cache | xz -T0 -6 > "$work/all.tar.xz")
rm -rf .gpu/m[0-9]*
(cd "$work" && split -b 30M -d -a 2 all.tar.xz all.part)
k=0
for part in "$work"/all.part*; do k=$((k + 1)); mkdir -p .gpu/m$k; mv "$part" .gpu/m$k/; done
sha256sum "$work/all.tar.xz" | cut -d' ' -f1 > .gpu/m$k/sum
du -sh .gpu/m[0-9]*
echo "gpu_min_bundle: $k calls; the last: cp .gpu/m$k/* /tmp/mp/ && . bench/gpu_min_env.sh && <command>"
