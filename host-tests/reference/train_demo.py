"""Trains the demo models on demo towns, as the reference trains on KITTI-360.

    pip install torch numpy
    python3 host-tests/reference/train_demo.py            # both runs, writes examples/demo-world/models/

The protocol: the models train on every place of every drive of the training towns
(`demo-world --seed 101` to `108`, merged into one data set with the towns 100 km apart),
training is watched on the validation town (seed 100), and they are evaluated in towns
1-8, which neither training nor any choice sees (`--evaluate`). The towns are generated
under target/demo-towns/<seed> when missing. Two joint runs, each an image branch trained
together with an AE point branch with the reference's loss (mytrain.py /
mycode/train_epoch.py of the public code):

    loss = L_cm + 0.1 * L_sm + L_je
    L_cm = triplet(img_q, pts_pos, pts_neg) + triplet(pts_q, img_pos, img_neg)   (2D->3D, 3D->2D)
    L_sm = triplet(img_q, img_pos, img_neg) + triplet(pts_q, pts_pos, pts_neg)   (2D->2D, 3D->3D)
    L_je = || img_q - pts_q ||                                                    (same place)

with TripletMarginLoss(margin sqrt(0.1)) on the raw (not normalised) descriptors (mytrain.py
passes train.ini's margin 0.1 through `** 0.5`), 5 negatives per query summed and divided by
their count. The tuples are MSLS's: the query is a place of a query drive, its positive a
place of the same town's mapping drive within the world's positive radius (the MSLS
posDistThr of 20 m, scaled), its negatives random places of that mapping drive beyond 25 m
(negDistThr; train_epoch.py builds its cache with `update_subcache(net=None)`, so the
reference mines no hard negatives). Both branches train with Adam at lr 1e-5 in this stage
(the reference: SGD at 0.005 with 64 tuples accumulated for the image, Adam at 1e-4 for the
points; SGD at 0.005 wrecked the pretrained image branch here within 100 steps). Before it,
both branches are pretrained together with a symmetric InfoNCE loss over images and
sub-maps of the same places seen from two drives, each batch from one town (see
`pretrain`).

Runs: `ae_spherical` (AE-Spherical image + AE points, the paper's model) and `resnet` (ResNet
baseline image + AE points, the paper's baseline).

Writes, per run, the checkpoints in the reference's torch.save format (image: dict with
epoch, state_dict, recalls, best_score, not_improved, optimizer, parallel; points: epoch,
state_dict, optimizer), `eval_pytorch.json` (PyTorch's recall table in the validation town)
and, for the golden tests, `host-tests/golden/demo/` (a few query inputs of the validation
town, calibration inputs of its mapping drive, and PyTorch's single-threaded eval
descriptors of the queries for every committed checkpoint).
"""

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import time
import zlib
from collections import OrderedDict

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from generate import (  # noqa: E402  (the reference model definitions)
    IMAGE_MEAN, IMAGE_STD, ImageModel, PointModel, add_bn_calibration_hooks, build_image_model,
    build_point_model, clean_state_dict)

REPO = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
SEED = 20261214

# The demo models: sized so that the int8 image blob, the int8 point blob and the demo map's
# database fit in 2 MB of flash and an image inference costs far less than 250 M MACs.
IMAGE_CFG = {"widths": (16, 32, 64, 128), "K": 16, "D": 128}
POINT_CFG = {"tnet": (32, 64, 256, 128, 64), "feat": (32, 32, 32, 64, 128), "K": 16, "D": 128}
RUNS = [("ae_spherical", True, True), ("resnet", False, False)]  # (name, spherical, attention)

TRAIN = {"pretrain_steps": 3000, "pretrain_batch": 16, "tau": 0.1, "lr": 1e-3,
         "steps": 500, "batch": 4, "n_neg": 5, "margin": math.sqrt(0.1), "joint_lr": 1e-5,
         "weight_decay": 1e-4, "neg_dist_m": 25.0, "train_points": 512}
TRAIN_THREADS = 2  # the thread count of the committed run (see --threads)
# The towns (`demo-world --seed N`): the models train on TRAIN_TOWNS, training is watched on
# VAL_TOWN, and they are evaluated on TEST_TOWNS (town 1 is the main job's), which no training
# or choice ever sees. Each town is used whole: every pose of every drive, both splits.
TRAIN_TOWNS = tuple(range(101, 109))
VAL_TOWN = 100
TEST_TOWNS = tuple(range(1, 9))
TOWN_GAP_M = 1e5  # towns are placed this far apart in the merged data set
N_GOLDEN = 6  # held-out query inputs with PyTorch's descriptors
N_CALIB = 16  # training-split inputs for int8 calibration in the tests


# ----------------------------------------------------------------------------
# Data set
# ----------------------------------------------------------------------------

def read_png_rgb(path):
    """Minimal PNG reader (8-bit RGB or RGBA, non-interlaced), standard library only."""
    with open(path, "rb") as f:
        data = f.read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    pos, idat, w = 8, [], None
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            assert depth == 8 and ctype in (2, 6) and interlace == 0, path
            bpp = 3 if ctype == 2 else 4
        elif kind == b"IDAT":
            idat.append(body)
        pos += 12 + n
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), dtype=np.uint8).reshape(h, 1 + w * bpp)
    out = np.zeros((h, w * bpp), dtype=np.int32)
    for y in range(h):
        ft, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        prev = out[y - 1] if y else np.zeros(w * bpp, dtype=np.int32)
        if ft == 0:
            cur = line
        elif ft == 2:
            cur = (line + prev) & 255
        else:  # 1 (sub), 3 (average), 4 (paeth) depend on the left neighbour: byte loop
            cur = np.zeros_like(line)
            for x in range(w * bpp):
                a = cur[x - bpp] if x >= bpp else 0
                b = prev[x]
                c = prev[x - bpp] if x >= bpp else 0
                if ft == 1:
                    p = a
                elif ft == 3:
                    p = (a + b) // 2
                else:
                    pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                    p = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[x] = (line[x] + p) & 255
        out[y] = cur
    return out.reshape(h, w, bpp)[:, :, :3].astype(np.uint8)


def read_submap(path, n):
    pts = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    assert len(pts) == n, f"{path}: {len(pts)} points, world.json says {n}"
    return pts[:, :3].copy()


class DataSet:
    """The poses, images (u8 HWC) and sub-maps ([N, 3]) of one or more demo-world towns.

    Town k of `roots` is shifted TOWN_GAP_M * k metres along x, so that no place of one town
    is near a place of another; `town` holds each place's index into `roots`."""

    def __init__(self, roots):
        roots = [roots] if isinstance(roots, str) else list(roots)
        ids, xy, traversal, split, town, images, points = [], [], [], [], [], [], []
        t0 = time.time()
        for k, root in enumerate(roots):
            with open(os.path.join(root, "world.json")) as f:
                world = json.load(f)
            if k == 0:
                self.world = world
                self.H, self.W = world["image_size"]
                self.N = world["points"]
                self.radius = float(world["positive_radius_m"])
            assert world["image_size"] == [self.H, self.W] and world["points"] == self.N, root
            with open(os.path.join(root, "poses.csv")) as f:
                header = f.readline().strip().split(",")
                assert header[:6] == ["id", "x", "y", "heading", "traversal", "split"], header
                rows = [line.strip().split(",") for line in f]
            for r in rows:
                ids.append(int(r[0]))
                xy.append([float(r[1]) + TOWN_GAP_M * k, float(r[2])])
                traversal.append(r[4])
                split.append(r[5])
                town.append(k)
            images += [read_png_rgb(os.path.join(root, "images", f"{r[0]}.png")) for r in rows]
            points += [read_submap(os.path.join(root, "submaps", f"{r[0]}.bin"), self.N) for r in rows]
        self.ids, self.xy = np.array(ids), np.array(xy)
        self.traversal, self.split, self.town = np.array(traversal), np.array(split), np.array(town)
        self.images, self.points = np.stack(images), np.stack(points)
        assert self.images.shape[1:] == (self.H, self.W, 3)
        print(f"data set {', '.join(roots)}: {len(self.ids)} places, read in {time.time() - t0:.0f} s",
              flush=True)

    def select(self, split=None, traversal=None):
        """Indices of the places of `split` and `traversal` (a name or a list of names)."""
        m = np.ones(len(self.ids), bool)
        if split is not None:
            m &= self.split == split
        if traversal is not None:
            m &= np.isin(self.traversal, traversal)
        return np.nonzero(m)[0]

    def query_drives(self):
        """The names of the query drives (every traversal but the mapping drive)."""
        return sorted(set(self.traversal) - {"map"})


def town_dir(seed):
    """Where town `seed` is written (generated by demo-world when missing)."""
    path = os.path.join(REPO, "target", "demo-towns", str(seed))
    if not os.path.exists(os.path.join(path, "poses.csv")):
        subprocess.run(["cargo", "run", "--release", "-p", "demo-world", "--", "--seed", str(seed),
                        "--out", path], cwd=REPO, check=True)
    return path


def image_tensor(u8):
    """The reference's preprocessing: /255, then (x - mean) / std per channel; NCHW."""
    x = torch.from_numpy(u8).float().permute(0, 3, 1, 2) / 255.0
    mean = torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGE_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def point_tensor(pts):
    return torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32)).view(len(pts), 1, -1, 3)


# ----------------------------------------------------------------------------
# Descriptors, recall
# ----------------------------------------------------------------------------

@torch.no_grad()
def embed(model, ds, idx, kind, chunk=32):
    model.eval()
    out = []
    for s in range(0, len(idx), chunk):
        part = idx[s:s + chunk]
        x = image_tensor(ds.images[part]) if kind == "image" else point_tensor(ds.points[part])
        out.append(model(x))
    return torch.cat(out).numpy().astype(np.float32)


def recalls(q_desc, q_xy, db_desc, db_xy, radius, ns=(1, 5, 10, 20)):
    """recall@N with the radius rule, as the reference's evaluation (faiss IndexFlatL2):
    a query is found if one of its N nearest database entries lies within `radius`;
    @1% uses N = max(1, round(database size / 100))."""
    d2 = ((q_desc[:, None, :].astype(np.float64) - db_desc[None, :, :]) ** 2).sum(-1)
    order = np.argsort(d2, axis=1, kind="stable")
    near = np.linalg.norm(q_xy[:, None, :] - db_xy[None, :, :], axis=-1) <= radius
    found = lambda n: float(np.take_along_axis(near, order[:, :n], axis=1).any(1).mean() * 100)  # noqa: E731
    out = {f"@{n}": found(n) for n in ns}
    out["@1%"] = found(max(1, int(round(len(db_desc) / 100))))
    out["chance@1"] = float(near.mean() * 100)
    return out


def evaluate(img_model, pt_model, ds, queries=None):
    """The recall table of one town: every query drive (or the drives `queries`) against the
    town's whole mapping drive, as a user's map holds all of it."""
    q = ds.select(None, queries or ds.query_drives())
    d = ds.select(None, "map")
    qi, qp = embed(img_model, ds, q, "image"), embed(pt_model, ds, q, "points")
    di, dp = embed(img_model, ds, d, "image"), embed(pt_model, ds, d, "points")
    r = ds.radius
    res = {
        "2D->3D": recalls(qi, ds.xy[q], dp, ds.xy[d], r),
        "3D->2D": recalls(qp, ds.xy[q], di, ds.xy[d], r),
        "2D->2D": recalls(qi, ds.xy[q], di, ds.xy[d], r),
        "3D->3D": recalls(qp, ds.xy[q], dp, ds.xy[d], r),
    }
    return {"queries": int(len(q)), "database": int(len(d)), "radius_m": r, "recall": res}


# ----------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------

def build_models(ds, spherical, attention, rng):
    """The reference's initialisation as generate.py does it: Kaiming convs, BN statistics
    measured on real inputs, NetVLAD clusters from k-means of real local features."""
    pick = rng.choice(len(ds.ids), 64, replace=False)
    cfg_i = dict(IMAGE_CFG, H=ds.H, W=ds.W)
    x = image_tensor(ds.images[pick])
    img, _ = build_image_model(cfg_i, spherical, attention, rng, x[:32], x)
    cfg_p = dict(POINT_CFG, N=ds.N)
    pt, _ = build_point_model(cfg_p, True, rng, point_tensor(ds.points[pick[:32]]))
    for m in list(img.modules()) + list(pt.modules()):
        if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
            m.momentum = 0.1  # torch's default for training (the init used cumulative averages)
    return img, pt


def make_tuples(ds, train, rng, cfg):
    """B (query, positive, negatives) index tuples into `train`, as MSLS builds them without a
    network: the query from a query drive, a random positive of the mapping drive within the
    positive radius, and `n_neg` random places of the same town's mapping drive beyond
    neg_dist_m."""
    xy = ds.xy[train]
    town = ds.town[train]
    queries = np.nonzero(ds.traversal[train] != "map")[0]
    database = np.nonzero(ds.traversal[train] == "map")[0]
    tuples = []
    for a in rng.choice(queries, cfg["batch"], replace=False):
        dist = np.linalg.norm(xy[database] - xy[a], axis=1)
        pos = database[dist <= ds.radius]
        if len(pos) == 0:
            continue
        negs = database[(dist > cfg["neg_dist_m"]) & (town[database] == town[a])]
        tuples.append((a, rng.choice(pos), rng.choice(negs, cfg["n_neg"], replace=False)))
    return tuples


def report(name, when, img, pt, val):
    """Recall@1 of the validation town, whole map."""
    r = evaluate(img, pt, val)["recall"]
    print(f"  {name}: {when}: validation town " + ", ".join(f"{k} @1 {v['@1']:.1f}" for k, v in r.items()),
          flush=True)


def info_nce(za, zb, mask, tau):
    logits = (za @ zb.t() / tau).masked_fill(mask, -1e4)
    target = torch.arange(len(za))
    return (F.cross_entropy(logits, target) + F.cross_entropy(logits.t(), target)) / 2


def pretrain(img, pt, ds, val, train, cfg, rng, name):
    """Both branches first, on normalised descriptors: the reference starts its image encoder
    from a place-recognition model pretrained on Mapillary (train.ini resumepath), and random
    encoders trained with the joint loss alone collapse (the image descriptor goes constant,
    its triplets sit at their margin). Symmetric InfoNCE between an image and a sub-map of
    each place from two different drives within half the positive radius, across and
    within the modalities (places closer than neg_dist_m are not each other's negatives),
    plus the reference's L_je, which brings the two branches' raw descriptors of a place
    together: the evaluation compares raw descriptors by L2, so their norms must agree."""
    params = list(img.parameters()) + list(pt.parameters())
    opt = torch.optim.Adam(params, lr=cfg["lr"])
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg["pretrain_steps"])
    xy = ds.xy[train]
    trav = ds.traversal[train]
    # Each batch from one town, so that the in-batch negatives are places of the same town
    # (another town's places would be easy ones).
    by_town = [np.nonzero(ds.town[train] == t)[0] for t in np.unique(ds.town[train])]
    t0 = time.time()
    for step in range(cfg["pretrain_steps"]):
        a = rng.choice(by_town[rng.integers(len(by_town))], cfg["pretrain_batch"], replace=False)
        b = []
        for i in a:
            near = np.nonzero((np.linalg.norm(xy - xy[i], axis=1) <= ds.radius / 2) & (trav != trav[i]))[0]
            b.append(rng.choice(near) if len(near) else i)
        idx = train[np.concatenate([a, b])]
        n = len(a)
        images, points = augmented(ds, idx, [[k, n + k] for k in range(n)], rng)
        img.train()
        pt.train()
        vi = img(image_tensor(images))
        vp = pt(point_tensor(subsample(points, cfg, rng)))
        zi, zp = F.normalize(vi, dim=1), F.normalize(vp, dim=1)
        d = np.linalg.norm(xy[a][:, None] - xy[a][None], axis=-1)
        mask = torch.from_numpy((d <= cfg["neg_dist_m"]) & ~np.eye(n, dtype=bool))
        tau = cfg["tau"]
        loss = (info_nce(zi[:n], zp[n:], mask, tau) + info_nce(zp[:n], zi[n:], mask, tau)
                + info_nce(zi[:n], zi[n:], mask, tau) + info_nce(zp[:n], zp[n:], mask, tau)
                + (vi - vp).norm(dim=1).mean())  # the reference's L_je: the evaluation is raw L2
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        sched.step()
        if step % 100 == 0 or step == cfg["pretrain_steps"] - 1:
            print(f"  {name}: pretrain step {step}, loss {loss.item():.4f} [{time.time() - t0:.0f} s]", flush=True)
        if step % 500 == 499:
            report(name, f"pretrain step {step}", img, pt, val)


def turned(images, points, shift):
    """The views of a vehicle turned left by 360 * shift / W degrees: the panorama rolled by
    `shift` columns (column c looks 180 - 360 c / W degrees from the heading, counter-clockwise
    positive) and the sub-map, in the vehicle frame, rotated the other way about z."""
    W = images.shape[2]
    a = 2 * math.pi * shift / W
    c, s = math.cos(a), math.sin(a)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float32)  # p_new = p R(-a)^T
    return np.roll(images, shift, axis=2), points @ rot


def augmented(ds, idx, groups, rng):
    """Images and sub-maps of `idx`, each group of indices (the views that must match each
    other) turned by one random angle: headings the drives never took."""
    images, points = ds.images[idx].copy(), ds.points[idx].copy()
    for g in groups:
        images[g], points[g] = turned(images[g], points[g], int(rng.integers(ds.W)))
    return images, points


def subsample(points, cfg, rng):
    """A random `train_points` of each sub-map's points (PointNetVLAD is permutation
    invariant): halves the point branch's training cost and is an augmentation;
    evaluation uses every point."""
    keep = np.stack([rng.choice(points.shape[1], cfg["train_points"], replace=False) for _ in points])
    return np.take_along_axis(points, keep[:, :, None], axis=1)


def train_run(name, spherical, attention, ds, val, cfg, threads, joint_seed=None, seed=SEED,
              report_every=250):
    """Pretraining, then the paper's loss, on every place of `ds`; the recall of the validation
    town `val` is printed along the way (every `report_every` joint steps). `seed` seeds the
    whole run (initialisation, pretraining, joint stage) and `joint_seed` reseeds the random
    draws of the joint stage (tuples, turns, point subsets)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    torch.set_num_threads(threads)
    img, pt = build_models(ds, spherical, attention, rng)
    train = np.arange(len(ds.ids))
    pretrain(img, pt, ds, val, train, cfg, rng, name)
    report(name, "after pretraining", img, pt, val)
    if joint_seed is not None:
        torch.manual_seed(joint_seed)
        rng = np.random.default_rng(joint_seed)
    params = list(img.parameters()) + list(pt.parameters())
    opt_i = torch.optim.Adam(img.parameters(), lr=cfg["joint_lr"], weight_decay=cfg["weight_decay"])
    opt_p = torch.optim.Adam(pt.parameters(), lr=cfg["joint_lr"], weight_decay=cfg["weight_decay"])
    scheds = [torch.optim.lr_scheduler.CosineAnnealingLR(o, cfg["steps"]) for o in (opt_i, opt_p)]
    crit = nn.TripletMarginLoss(margin=cfg["margin"], p=2, reduction="sum")
    t0 = time.time()
    for step in range(cfg["steps"]):
        tuples = make_tuples(ds, train, rng, cfg)
        B, nn_ = len(tuples), cfg["n_neg"]
        order = [t[0] for t in tuples] + [t[1] for t in tuples] + [i for t in tuples for i in t[2]]
        idx = train[np.array(order)]
        # query, positive and negatives of a tuple turned together
        groups = [[k, B + k] + list(range(2 * B + k * nn_, 2 * B + (k + 1) * nn_)) for k in range(B)]
        images, points = augmented(ds, idx, groups, rng)
        img.train()
        pt.train()
        vi = img(image_tensor(images))
        vp = pt(point_tensor(subsample(points, cfg, rng)))
        iq, ip, ineg = torch.split(vi, [B, B, B * nn_])
        pq, pp, pneg = torch.split(vp, [B, B, B * nn_])
        rep = lambda t: t.repeat_interleave(nn_, dim=0)  # noqa: E731  (one row per negative)
        l_cm = crit(rep(iq), rep(pp), pneg) + crit(rep(pq), rep(ip), ineg)
        l_sm = crit(rep(iq), rep(ip), ineg) + crit(rep(pq), rep(pp), pneg)
        l_je = (iq - pq).norm(dim=1).sum()
        loss = (l_cm + 0.1 * l_sm + l_je) / (B * nn_)
        opt_i.zero_grad()
        opt_p.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt_i.step()
        opt_p.step()
        for s in scheds:
            s.step()
        if step % 100 == 0 or step == cfg["steps"] - 1:
            print(f"  {name}: step {step}, loss {loss.item():.4f} (cm {l_cm.item() / (B * nn_):.4f}, "
                  f"sm {l_sm.item() / (B * nn_):.4f}, je {l_je.item() / B:.4f}) [{time.time() - t0:.0f} s]",
                  flush=True)
        if step % report_every == report_every - 1:
            report(name, f"joint step {step + 1}", img, pt, val)
    img.eval()
    pt.eval()
    return img, pt, opt_i, opt_p, time.time() - t0


# ----------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------

def save_checkpoints(out, name, img, pt, opt_i, opt_p, result, steps):
    r = result["recall"]["2D->3D"]
    recalls_ = {1: r["@1"] / 100, 5: r["@5"] / 100, 10: r["@10"] / 100, 20: r["@20"] / 100}
    ckpt = {"epoch": steps, "state_dict": clean_state_dict(img), "recalls": recalls_,
            "best_score": r["@5"] / 100, "not_improved": 0, "optimizer": opt_i.state_dict(),
            "parallel": False}
    torch.save(ckpt, os.path.join(out, f"image_{name}.pth.tar"))
    torch.save({"epoch": steps, "state_dict": clean_state_dict(pt), "optimizer": opt_p.state_dict()},
               os.path.join(out, f"point_{name}.ckpt"))


def load_run(out, name, spherical, attention):
    """A run's checkpoints in `out` as eval-mode models."""
    img = ImageModel(spherical, attention, IMAGE_CFG["widths"], IMAGE_CFG["K"], IMAGE_CFG["D"])
    pt = PointModel(True, POINT_CFG["tnet"], POINT_CFG["feat"], POINT_CFG["K"], POINT_CFG["D"])
    for model, file in ((img, f"image_{name}.pth.tar"), (pt, f"point_{name}.ckpt")):
        model.load_state_dict(torch.load(os.path.join(out, file), map_location="cpu")["state_dict"])
    return img.eval(), pt.eval()


def write_goldens(ds, out_dir, models):
    """A few query inputs of the validation town `ds`, inputs for int8 calibration (places of
    its mapping drive) and PyTorch's single-threaded eval descriptors of the query inputs."""
    os.makedirs(out_dir, exist_ok=True)
    q = ds.select(None, "query")
    pick = q[np.linspace(0, len(q) - 1, N_GOLDEN).round().astype(int)]
    np.save(os.path.join(out_dir, "images.npy"), ds.images[pick])
    np.save(os.path.join(out_dir, "points.npy"), ds.points[pick].astype(np.float32))
    mapping = ds.select(None, "map")
    calib = mapping[np.linspace(0, len(mapping) - 1, N_CALIB).round().astype(int)]
    np.save(os.path.join(out_dir, "calib_images.npy"), ds.images[calib])
    np.save(os.path.join(out_dir, "calib_points.npy"), ds.points[calib].astype(np.float32))
    torch.set_num_threads(1)
    for name, (img, pt) in models.items():
        np.save(os.path.join(out_dir, f"expected_image_{name}.npy"), embed(img, ds, pick, "image"))
        np.save(os.path.join(out_dir, f"expected_point_{name}.npy"), embed(pt, ds, pick, "points"))
    with open(os.path.join(out_dir, "manifest.json"), "w") as f:
        json.dump({"town": ds.world["seed"], "ids": [int(i) for i in ds.ids[pick]],
                   "calib_ids": [int(i) for i in ds.ids[calib]], "torch": torch.__version__,
                   "image": dict(IMAGE_CFG, H=ds.H, W=ds.W), "point": dict(POINT_CFG, N=ds.N)},
                  f, indent=1)


def towns(spec):
    """Town seeds from "1-8" or "1,3,5"."""
    out = []
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        out += range(int(lo), int(hi or lo) + 1)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train-towns", default=f"{TRAIN_TOWNS[0]}-{TRAIN_TOWNS[-1]}",
                    help="seeds of the training towns (generated under target/demo-towns)")
    ap.add_argument("--val-town", type=int, default=VAL_TOWN, help="seed of the validation town")
    ap.add_argument("--out", default=os.path.join(REPO, "examples", "demo-world", "models"))
    ap.add_argument("--golden", default=os.path.join(REPO, "host-tests", "golden", "demo"))
    ap.add_argument("--steps", type=int, default=TRAIN["steps"])
    ap.add_argument("--pretrain-steps", type=int, default=TRAIN["pretrain_steps"])
    ap.add_argument("--runs", default=",".join(r[0] for r in RUNS))
    # torch's float sums depend on the thread count, so the committed models' thread count is
    # the default on any machine.
    ap.add_argument("--threads", type=int, default=TRAIN_THREADS)
    ap.add_argument("--joint-lr", type=float, default=TRAIN["joint_lr"])
    ap.add_argument("--seed", type=int, default=SEED,
                    help="seed of the whole run (default: the committed run's)")
    ap.add_argument("--joint-seed", type=int, help="reseed the joint stage's random draws")
    ap.add_argument("--evaluate", default=None, metavar="TOWNS", nargs="?",
                    const=f"{TEST_TOWNS[0]}-{TEST_TOWNS[-1]}",
                    help="print the recall tables of the checkpoints in --out in these towns "
                         f"(default {TEST_TOWNS[0]}-{TEST_TOWNS[-1]}, whole map, every query "
                         "drive); trains and writes nothing")
    ap.add_argument("--data", help="with --evaluate: a demo-world data set to evaluate instead")
    ap.add_argument("--goldens", action="store_true",
                    help="write host-tests/golden/demo/ for the checkpoints in --out; trains nothing")
    ap.add_argument("--validate", action="store_true",
                    help="train and print the validation town's recall every 100 joint steps; "
                         "writes no checkpoints or goldens")
    args = ap.parse_args()
    if args.evaluate is not None:
        torch.set_num_threads(1)
        dirs = [args.data] if args.data else [town_dir(t) for t in towns(args.evaluate)]
        for d in dirs:
            ds = DataSet(d)
            for name, spherical, attention in RUNS:
                if name in args.runs.split(","):
                    img, pt = load_run(args.out, name, spherical, attention)
                    result = dict(evaluate(img, pt, ds), town=ds.world["seed"])
                    print(json.dumps({name: result}, indent=1), flush=True)
        return
    if args.goldens:
        runs = [r for r in RUNS if r[0] in args.runs.split(",")]
        write_goldens(DataSet(town_dir(args.val_town)), args.golden,
                      {name: load_run(args.out, name, sph, att) for name, sph, att in runs})
        return
    ds = DataSet([town_dir(t) for t in towns(args.train_towns)])
    val = DataSet(town_dir(args.val_town))
    cfg = dict(TRAIN, steps=args.steps, pretrain_steps=args.pretrain_steps, joint_lr=args.joint_lr)
    if not args.validate:
        os.makedirs(args.out, exist_ok=True)
    models, summary = {}, {}
    for name, spherical, attention in RUNS:
        if name not in args.runs.split(","):
            continue
        print(f"run {name}: spherical={spherical} attention={attention}", flush=True)
        img, pt, opt_i, opt_p, secs = train_run(name, spherical, attention, ds, val, cfg, args.threads,
                                                args.joint_seed, args.seed,
                                                100 if args.validate else 250)
        if args.validate:
            continue
        torch.set_num_threads(1)
        result = dict(evaluate(img, pt, val), town=args.val_town, train_towns=towns(args.train_towns))
        result["train_seconds"] = secs
        result["steps"] = cfg["steps"]
        print(json.dumps(result, indent=1), flush=True)
        save_checkpoints(args.out, name, img, pt, opt_i, opt_p, result, cfg["steps"])
        models[name] = (img, pt)
        summary[name] = result
    if args.validate:
        return
    with open(os.path.join(args.out, "eval_pytorch.json"), "w") as f:
        json.dump(summary, f, indent=1)
    write_goldens(val, args.golden, models)


if __name__ == "__main__":
    main()
