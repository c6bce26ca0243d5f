"""Times the PyTorch reference at paper size, one thread, best of N, on the
checkpoints of `generate.py --paper --out DIR`, so that panoloc's benchmark
(`cargo bench -p host-tests --bench paper`) can be read as a ratio measured in
the same session on the same machine.

    python3 host-tests/reference/time_reference.py [DIR] [--reps N]
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import generate as g  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("dir", nargs="?", default=os.path.join(os.path.dirname(__file__), "..", "..", "target", "paper"))
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = g.PAPER
    ic, pc = cfg["image"], cfg["point"]
    img = np.load(os.path.join(args.dir, "images.npy"))[:1]
    x = g.preprocess(img)
    pts = torch.from_numpy(np.load(os.path.join(args.dir, "points.npy"))[:1]).view(1, 1, pc["N"], 3)
    result = {}
    for name, spherical, attention in g.IMAGE_VARIANTS:
        model = g.ImageModel(spherical, attention, ic["widths"], ic["K"], ic["D"])
        ckpt = torch.load(os.path.join(args.dir, f"image_{name}.pth.tar"), weights_only=True)
        model.load_state_dict(ckpt["state_dict"])
        result[f"image_{name}"] = g.time_forward(model.eval(), x, args.reps)
        print(f"image_{name}: {result[f'image_{name}']:.3f} s", flush=True)
    for name, attention in g.POINT_VARIANTS:
        model = g.PointModel(attention, pc["tnet"], pc["feat"], pc["K"], pc["D"])
        ckpt = torch.load(os.path.join(args.dir, f"point_{name}.ckpt"), weights_only=True)
        model.load_state_dict(ckpt["state_dict"])
        result[f"point_{name}"] = g.time_forward(model.eval(), pts, args.reps)
        print(f"point_{name}: {result[f'point_{name}']:.3f} s", flush=True)
    result["torch_version"] = torch.__version__
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
