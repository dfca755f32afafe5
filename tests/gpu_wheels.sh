#!/usr/bin/env bash
# Saves to .whl/ (ignored by git) the wheels that tests/gpu_check.sh needs on the GPU machine and its image
# lacks (Python 3.12, x86-64; torch, numpy, h5py, jinja2, imageio, absl-py, etils and typer are there).
# Run it here, where pip reaches the package registries; the versions are requirements.txt's.
set -eu
cd "$(dirname "$0")/.."
rm -rf .whl && mkdir .whl
platforms="--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64"
pip=${PIP:-python3 -m pip}
# shellcheck disable=SC2086
$pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp $platforms -d .whl \
  gymnasium==1.4.0 gymnasium-robotics==1.4.2 mujoco==3.11.0 minari==0.5.4 tyro farama-notifications pettingzoo \
  glfw pyopengl docstring-parser typeguard
du -sh .whl && ls .whl
