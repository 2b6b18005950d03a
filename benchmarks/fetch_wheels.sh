#!/usr/bin/env bash
# Wheels of the packages a bare CUDA machine lacks (its image has torch, numpy, scipy, matplotlib, tqdm, pyyaml,
# cloudpickle, packaging, zipp, typing-extensions), for Python 3.12 on x86-64, into ./.whl, for
# benchmarks/gpu_check.sh to install there. Run it where pip reaches a package index.
set -euo pipefail
dest=${1:-.whl}
mkdir -p "$dest"
platforms=()
for tag in manylinux_2_28 manylinux_2_27 manylinux_2_17 manylinux2014 manylinux_2_5 manylinux1; do
    platforms+=(--platform "${tag}_x86_64")
done
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp "${platforms[@]}" \
    -d "$dest" torchrl==0.14.1 tensordict==0.14.3 hoptorch pyvers orjson importlib_metadata lazy-importer \
    hydra-core==1.3.8 omegaconf==2.3.1 gymnasium==1.4.0 farama-notifications \
    mujoco==4.1.0 mujoco-core==4.1.0 mujoco-studio==4.1.0 mujoco-studio-wasm==4.1.0 websockets glfw pyopengl
# antlr4-python3-runtime (hydra's parser) is published as a source archive only: build its pure-Python wheel here
python3 -m pip wheel -q --no-deps -w "$dest" antlr4-python3-runtime==4.9.3
du -sh "$dest"
