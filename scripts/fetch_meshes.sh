#!/usr/bin/env bash
# Copy meshes from pybullet's pybullet_data (zlib) and robosuite (MIT) wheels, without installing
# them. Usage: bash scripts/fetch_meshes.sh OUT_DIR [COUNT]   (COUNT random_urdfs, default 1000)
set -euo pipefail
out=${1:?usage: fetch_meshes.sh OUT_DIR [COUNT]}
count=${2:-1000}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m pip download -q --no-deps pybullet==3.2.7 -d "$tmp"
mkdir -p "$out"
python3 - "$tmp" "$out" "$count" <<'PY'
import sys, zipfile, pathlib
tmp, out, count = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), int(sys.argv[3])
wheel = next(tmp.glob("pybullet-*.whl"))
with zipfile.ZipFile(wheel) as z:
    for i in range(count):
        name = f"pybullet_data/random_urdfs/{i:03d}/{i:03d}.obj"
        (out / f"random_{i:03d}.obj").write_bytes(z.read(name))
print(f"copied {count} random_urdfs meshes to {out} (zlib licence, see meshes/NOTICE)")
PY
