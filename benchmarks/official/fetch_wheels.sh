#!/usr/bin/env bash
# Download into .official/wheels/ the wheels that the official UVA model path needs beyond the GPU image
# (which already has torch, torchvision, numpy, scipy, einops, tqdm, pyyaml, pillow, transformers,
# huggingface_hub, safetensors, accelerate). Run it on a machine with package-registry access.
#
#   bash benchmarks/official/fetch_wheels.sh
#
# timm==0.9.7: the official conda_environment.yml pin. mar_con_unified.py builds its 24 transformer blocks
#   from timm.models.vision_transformer.Block; 0.9.7's fused attention also applies attn_drop (p=0.1) in eval
#   mode, which later timm versions (the GPU image has its own timm) no longer do. Pure python, ~2.2 MB;
#   its requirements (torch, torchvision, pyyaml, huggingface_hub, safetensors) are all in the image.
# Not downloaded, on purpose: zarr (only type hints / an isinstance in normalizer.py: stubbed by _common.py),
#   omegaconf/hydra (the yaml configs are read with PyYAML), diffusers (the LR schedule is re-stated in
#   train_step.py), dill/accelerate extras (not on the model path).
set -euo pipefail
cd "$(dirname "$0")/../.."

WHEELS=(
  "timm==0.9.7"
)

mkdir -p .official/wheels
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 \
  --platform any -d .official/wheels "${WHEELS[@]}"
ls -la .official/wheels
du -sh .official/wheels
