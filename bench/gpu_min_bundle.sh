#!/usr/bin/env bash
# A smaller GPU bundle for the benches and CUDA tests (not training, not USD): three device calls
# instead of gpu-bundle's five. gpu-bundle's wheels are deflate-zipped (warp alone is 149 MB in
# four calls); here the wheels the benches import are unpacked into one site folder and packed
# with the G1 assets and the sphere cache as one tar.xz (125 MB), split in 48 MiB parts under
# .gpu/m1 .gpu/m2 .gpu/m3 (the working tree, ~13 MiB, travels with each).
#   bash bench/gpu_min_bundle.sh          # after gpu-bundle wrote .gpu/1..5 and .gpu/pyt
# Device calls, back to back (the machine stays warm ~30 s):
#   carry [".gpu/m1"]: mkdir -p /tmp/mp && cp .gpu/m1/* /tmp/mp/
#   carry [".gpu/m2"]: cp .gpu/m2/* /tmp/mp/
#   carry [".gpu/m3"]: cp .gpu/m3/* /tmp/mp/ && . bench/gpu_min_env.sh && STEPS=... bash bench/gpu_next.sh
# Left out: usd-core, mujoco-studio, rsl-rl, tensordict, gitpython (training and USD need gpu-bundle's).
set -euo pipefail
cd "$(dirname "$0")/.."
G1=${HMG_G1_DIR:-$HOME/.cache/hmg_warp/g1/mjlab-1.6.0}
SPHERES=${HMG_CACHE_DIR:-$HOME/.cache/hmg_warp}/spheres
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
mkdir -p "$work/whl" "$work/pack/site" "$work/pack/hmg-cache"
cp .gpu/[0-9]*/*.whl .gpu/pyt/*.whl "$work/whl/"
ls .gpu/[0-9]*/warp_lang-*.whl.part* >/dev/null 2>&1 && cat .gpu/[0-9]*/warp_lang-*.whl.part* \
  > "$work/whl/$(basename "$(ls .gpu/[0-9]*/warp_lang-*.whl.part000)" .part000)"
for w in warp_lang mujoco-4 mujoco_core mujoco_warp newton-1 trimesh tyro docstring_parser typeguard \
         glfw pyopengl pytest pluggy iniconfig pygments packaging; do
  unzip -q -o "$work"/whl/"$w"*.whl -d "$work/pack/site"
done
rm -rf "$work/pack/site/warp/tests" "$work/pack/site/warp/examples"
cp -r "$G1" "$work/pack/g1"
[ -d "$SPHERES" ] && cp -r "$SPHERES" "$work/pack/hmg-cache/"
(cd "$work/pack" && tar -cf - site g1 hmg-cache | xz -T0 -6 > "$work/all.tar.xz")
rm -rf .gpu/m1 .gpu/m2 .gpu/m3 && mkdir -p .gpu/m1 .gpu/m2 .gpu/m3
(cd "$work" && split -b 48M -d -a 2 all.tar.xz all.part)
mv "$work/all.part00" .gpu/m1/; mv "$work/all.part01" .gpu/m2/; mv "$work"/all.part0[2-9] .gpu/m3/
sha256sum "$work/all.tar.xz" | cut -d' ' -f1 > .gpu/m3/sum
du -sh .gpu/m1 .gpu/m2 .gpu/m3
