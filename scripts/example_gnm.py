"""Write a small dataset in the GNM / ViNT / NoMaD folder layout from the simulator, to try the
"your own data" path of the README without a real robot:

    python scripts/example_gnm.py --out example_gnm --frames 300

One folder per trajectory with ``0.jpg, 1.jpg, ...`` (dual-fisheye frames, front lens left) and
``traj_data.pkl`` holding ``position`` (T, 2) m and ``yaw`` (T,) rad of the base, as GNM-style
datasets store them. ``exdof data import gnm example_gnm --out data/mine`` reads it back.
"""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path

import numpy as np
from PIL import Image


def main() -> None:
    import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
    from exdof.data.store import Dataset
    from exdof.sim.collect import RATE_HZ, SIZE, collect

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--worlds", nargs="+", default=["wheeled/7", "wheeled/8"])
    ap.add_argument("--frames", type=int, default=300, help="frames per trajectory")
    ap.add_argument("--size", type=int, default=SIZE, help=f"pixels per lens (default {SIZE})")
    args = ap.parse_args()
    sim = args.out / ".sim"
    collect("wheeled", args.worlds, args.frames, sim, size=args.size, rate_hz=RATE_HZ)
    ds = Dataset(sim)
    for i in range(len(ds)):
        ep = ds.episode(i)
        folder = args.out / f"traj_{i:03d}"
        folder.mkdir(parents=True, exist_ok=True)
        images = ep["images"][:]
        for k, img in enumerate(images):
            Image.fromarray(np.asarray(img)).save(folder / f"{k}.jpg", quality=95)
        base = np.asarray(ep["base_pose"][:])
        with open(folder / "traj_data.pkl", "wb") as f:
            pickle.dump({"position": base[:, :2], "yaw": base[:, 2]}, f)
        print(f"{folder}: {len(images)} frames")


if __name__ == "__main__":
    main()
