# On the device, from the project root, after every part of bench/gpu_min_bundle.sh lies in
# /tmp/mp (the last call brings sum): checks and unpacks them (once per machine) and sets the environment of the benches.
#   . bench/gpu_min_env.sh && STEPS="ik collision planning" bash bench/gpu_next.sh
if [ ! -d /tmp/mp/site ]; then
  [ "$(cat /tmp/mp/all.part* | sha256sum | cut -d' ' -f1)" = "$(cat /tmp/mp/sum)" ] \
    || { echo "gpu_min_env: the parts in /tmp/mp do not match sum: make every call again" >&2; return 1; }
  (cd /tmp/mp && cat all.part* | xz -dc -T0 | tar -x)
  rm -rf /tmp/hmg-cache && cp -r /tmp/mp/hmg-cache /tmp/hmg-cache
fi
RAYSITE=""; [ -d /tmp/mpray/site ] && RAYSITE=/tmp/mpray/site  # bench/gpu_ray_bundle.sh's part
export PYTHONPATH=/tmp/mp/site${RAYSITE:+:$RAYSITE}:$PWD HMG_G1_DIR=/tmp/mp/g1 HMG_SPHERES_CACHE=/tmp/hmg-cache \
  WARP_CACHE_PATH=/tmp/warpcache PYTHONUNBUFFERED=1
