#!/usr/bin/env bash
# Download the wheels a GPU device run needs that its image lacks (it has jax 0.11.2, flax,
# optax, orbax, chex, einops, numpy, imageio, msgpack; nothing else, and no network).
# Usage: launch/fetch_device_wheels.sh [--no-pygame] [DEST=.wheels]   then carry DEST to the device and run
#        pip install --no-index --no-deps DEST/*.whl && pip install --no-deps -e .
# --no-pygame leaves out pygame (14 MB; only gym-pusht's renderer, the cross-simulator reference, imports it),
# so that DEST + .official + the tracked tree fit a device call's 64 MiB carry (benchmarks/device/lease_speed.sh).
set -euo pipefail
no_pygame=0
if [ "${1:-}" = "--no-pygame" ]; then no_pygame=1; shift; fi
dest=${1:-.wheels}
mkdir -p "$dest"
py=$(.ci/find_python.sh)
# Exact pins from constraints.txt; pure-python wheels, plus the cp312 manylinux ones if needed.
pkgs=(ml_collections absl-py PyYAML tqdm pytest pluggy iniconfig pytest-xdist execnet packaging
  # simulation (uva_jax.envs) and the gym-pusht reference (its cv2 is not carried: 58 MB)
  mujoco mujoco-core mujoco-mjx brax jaxopt trimesh glfw etils
  gymnasium farama-notifications cloudpickle gym-pusht pymunk pygame shapely cffi pycparser
  # data loading / checkpointed iterators (uva_jax.data, uva_jax.training); protobuf is in the image
  grain array_record portpicker
  # jax.export serialisation (uva_jax.serving.export)
  flatbuffers
  # the dataset writer (data_pipelines.writer: TFDS splits / ArrayRecord); pyarrow, psutil, requests,
  # wrapt, attrs, six and protobuf are in the image
  tensorflow-datasets dm-tree immutabledict simple-parsing docstring_parser tensorflow-metadata
  googleapis-common-protos termcolor toml)
args=()
for p in "${pkgs[@]}"; do
  if [ "$no_pygame" = 1 ] && [ "$p" = pygame ]; then rm -f "$dest"/pygame-*.whl; continue; fi
  pin=$(grep -i -E "^${p//-/[-_]}==" constraints.txt || true)
  args+=("${pin:-$p}")
done
"$py" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_24_x86_64 \
  --platform manylinux_2_27_x86_64 --platform manylinux_2_28_x86_64 --platform any -d "$dest" "${args[@]}"
# promise (a tensorflow-datasets requirement) is published as an sdist only: build its pure-python wheel
pin=$(grep -i -E "^promise==" constraints.txt || echo promise)
"$py" -m pip wheel -q --no-deps -w "$dest" "$pin"
ls "$dest"
