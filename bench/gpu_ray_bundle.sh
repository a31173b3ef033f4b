#!/usr/bin/env bash
# Ray for the GPU machine in one extra device call (issue 10's bench/ray_overhead.py): Ray and
# the wheels it needs that the image lacks (gpu-bundle resolves them), unpacked without Ray's
# Java jars and packed as one tar.xz under .gpu/mray (34 MiB for ray 2.61; the tree travels too).
#   bash bench/gpu_ray_bundle.sh
# On the device, after the bench/gpu_min_bundle.sh calls (any order; gpu_min_env.sh adds it):
#   carry [".gpu/mray"]: mkdir -p /tmp/mpray && tar -xJf .gpu/mray/ray.tar.xz -C /tmp/mpray \
#     && . bench/gpu_min_env.sh && STEPS=ray bash bench/gpu_next.sh
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
RAY=${RAY_VERSION:-$(python3 -c "import ray; print(ray.__version__)" 2>/dev/null || echo 2.61.0)}
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
mkdir -p "$work/proj" "$work/site"
printf '[project]\nname = "ray-part"\nversion = "0"\ndependencies = ["ray==%s"]\n' "$RAY" > "$work/proj/pyproject.toml"
(cd "$work/proj" && git init -q && "$root/../shared/tools/gpu-bundle" --project "$work/proj" --max-mb 46 > "$work/bundle.log")
for first in "$work"/proj/.gpu/[0-9]*/*.whl.part000; do  # wheels gpu-bundle split over its folders
  [ -e "$first" ] || continue
  name=$(basename "$first" .part000)
  printf '%s\n' "$work"/proj/.gpu/[0-9]*/"$name".part* | sed 's/.*\.part\([0-9]*\)$/\1 &/' | sort -n \
    | cut -d' ' -f2 | while read -r part; do cat "$part"; done > "$work/$name"
done
for w in "$work"/*.whl "$work"/proj/.gpu/[0-9]*/*.whl; do
  if [ -e "$w" ]; then unzip -q -o "$w" -d "$work/site"; fi
done
rm -rf "$work/site/ray/jars"
rm -rf .gpu/mray && mkdir -p .gpu/mray
(cd "$work" && tar -cf - site | xz -T0 -6 > "$root/.gpu/mray/ray.tar.xz")
du -sh .gpu/mray
