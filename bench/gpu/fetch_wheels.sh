#!/bin/sh
# Download, here (where pip reaches PyPI), the wheels the GPU machine lacks to run LeRobot 0.6.1's
# PI0Pytorch, PI05Pytorch and VLAFlowMatching (bench/gpu/lerobot_peer.py). They land in .whl/ at
# the repository root (git-ignored by .gitignore's /.whl/) and travel with `carry: [".whl"]`.
#
# The GPU image already has torch 2.11.0, torchvision 0.26, numpy, huggingface_hub, safetensors,
# einops, opencv, requests, pyyaml, cloudpickle, typing-inspect and accelerate; those are NOT
# fetched. Installed there with --no-deps, so lerobot's own pins (numpy<2.3, ...) are not enforced
# and the image's numpy stays.
#
# transformers 5.5.4 (+ tokenizers 0.22.2, which its import-time version check demands) replaces
# the image's 5.17.0 on PYTHONPATH: LeRobot 0.6.1 declares transformers<5.6, the parity fixtures
# were made with 5.5.4, and its PI0/PI0.5 Gemma code fails on 5.17 (create_causal_mask() no longer
# takes cache_position).
set -eu
root=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
dest="$root/.whl"
git -C "$root" check-ignore -q .whl/x.whl || { echo "fetch_wheels.sh: .whl/ is not git-ignored (add /.whl/ to .gitignore)" >&2; exit 1; }
mkdir -p "$dest"
rm -f "$dest"/*.whl # one version of each, or pip refuses the whole install

# name==version, one per line: what the modeling imports need beyond the image (found by
# importing the three modules in a venv holding only the image's packages).
wheels="
lerobot==0.6.1
draccus==0.11.6
mergedeep==1.3.4
toml==0.10.2
gymnasium==1.4.0
farama-notifications==0.0.4
transformers==5.5.4
tokenizers==0.22.2
"
for w in $wheels; do
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        --platform manylinux1_x86_64 -d "$dest" "$w"
done
ls -l "$dest"
du -ch "$dest"/*.whl | tail -1
