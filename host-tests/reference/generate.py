#!/usr/bin/env python3
"""Deterministic golden generator for panoloc.

Builds the AE-CrossModal reference architecture exactly as described in
docs/reference-model.md (an independent re-implementation: module
structure and state-dict names follow the public reference code, the code
itself is written from the document), gives it realistic weights (measured BN
statistics, k-means NetVLAD clusters, then, for the small set, a brief
place-recognition training), saves checkpoints in the reference's dict format with
torch.save and writes inputs plus the expected eval-mode descriptors.

    python3 host-tests/reference/generate.py                 # small committed set -> host-tests/golden/
    python3 host-tests/reference/generate.py --paper --out DIR  # paper-size set + timing.json

Only torch, numpy and the standard library are used.
"""

import argparse
import contextlib
import copy
import hashlib
import json
import math
import os
import struct
import sys
import time
from collections import OrderedDict

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

SEED = 20240611

IMAGE_MEAN = [0.396197, 0.452953, 0.490031]
IMAGE_STD = [0.315778, 0.343629, 0.369563]

SMALL = {
    "image": {"H": 64, "W": 128, "widths": (8, 16, 32, 64), "K": 16, "D": 64,
              "n_test": 12, "n_calib_bn": 48, "n_calib": 48},
    "point": {"N": 512, "tnet": (16, 32, 128, 64, 32), "feat": (16, 16, 16, 32, 128),
              "K": 16, "D": 64, "n_test": 12, "n_calib": 32},
}
PAPER = {
    "image": {"H": 512, "W": 1024, "widths": (64, 128, 256, 512), "K": 64, "D": 256,
              "n_test": 2, "n_calib_bn": 4, "n_calib": 16},
    "point": {"N": 4096, "tnet": (64, 128, 1024, 512, 256), "feat": (64, 64, 64, 128, 1024),
              "K": 64, "D": 256, "n_test": 2, "n_calib": 12},
}

IMAGE_VARIANTS = [  # (name, spherical, attention)
    ("resnet", False, False),
    ("scnn", True, False),
    ("ae_resnet", False, True),
    ("ae_spherical", True, True),
]
POINT_VARIANTS = [("plain", False), ("ae", True)]

# Extra inputs for the int8 work (small set only): calibration + self-retrieval, no expected outputs.
# Drawn from their own Generator so no existing random draw changes.
EXTRA_SEED = SEED + 7
EXTRA_N = 80
EXTRA_N_CALIB = 24  # the first EXTRA_N_CALIB are for calibration, the rest for retrieval tests
NEAR_N = 16  # near-duplicates of one retrieval input (places sharing 7/8 of their surroundings)


# ----------------------------------------------------------------------------
# Spherical sampling grid (reference-model.md 2.2), float64 numpy
# ----------------------------------------------------------------------------

def sphere_grid(H, W, k, s):
    """Return the float32 grid (1, Ho*k, Wo*k, 2) laid out as (Ho, k, Wo, k)."""
    r = np.arange(-(k // 2), k // 2 + 1, dtype=np.float64)
    dlat = np.pi / H
    dlon = 2 * np.pi / W
    xs = np.tan(r * dlon)
    ys = np.tan(r * dlat) / np.cos(r * dlon)  # quirk: dlon in the row term
    kerX, kerY = np.meshgrid(xs, ys)  # kerX[i][j] = xs[j], kerY[i][j] = ys[i]
    rho = np.sqrt(kerX ** 2 + kerY ** 2)
    rho[k // 2, k // 2] = 1e-8
    nu = np.arctan(rho)
    cos_nu = np.cos(nu)
    sin_nu = np.sin(nu)

    h_range = np.arange(0, H, s)
    w_range = np.arange(0, W, s)
    lat_range = (h_range / H - 0.5) * np.pi
    lon_range = (w_range / W - 0.5) * (2 * np.pi)

    lat = np.array([np.arcsin(cos_nu * np.sin(la) + kerY * sin_nu * np.cos(la) / rho)
                    for la in lat_range])  # (Ho, k, k)
    lon = np.array([np.arctan(kerX * sin_nu / (rho * np.cos(la) * cos_nu - kerY * np.sin(la) * sin_nu))
                    for la in lat_range])  # (Ho, k, k)
    lon = np.array([lon + lo for lo in lon_range])  # (Wo, Ho, k, k)

    py = (lat / np.pi + 0.5) * H
    px = ((lon / (2 * np.pi) + 0.5) * W) % W

    gy = py / H * 2 - 1  # (Ho, k, k)
    gx = px / W * 2 - 1  # (Wo, Ho, k, k)
    Ho, Wo = len(h_range), len(w_range)
    gy_full = np.broadcast_to(gy[:, :, None, :], (Ho, k, Wo, k))
    gx_full = gx.transpose(1, 2, 0, 3)  # (Ho, k, Wo, k)
    grid = np.stack((gx_full, gy_full), axis=-1).reshape(1, Ho * k, Wo * k, 2)
    return torch.FloatTensor(grid)


class SphereConv2d(nn.Conv2d):
    """Spherical convolution: nearest grid_sample (align_corners=True) + conv with stride k."""

    def __init__(self, cin, cout, k, stride=1):
        super().__init__(cin, cout, k, stride=stride, padding=0, bias=False)
        self._grid_key = None
        self._grid = None

    def forward(self, x):
        B, C, H, W = x.shape
        if self._grid_key != (H, W):
            self._grid = sphere_grid(H, W, self.kernel_size[0], self.stride[0])
            self._grid_key = (H, W)
        grid = self._grid.repeat(B, 1, 1, 1)
        x = F.grid_sample(x, grid, mode="nearest", padding_mode="zeros", align_corners=True)
        return F.conv2d(x, self.weight, None, stride=self.kernel_size)


class SphereMaxPool2d(nn.Module):
    """Spherical max-pool 3x3 s2: bilinear grid_sample (align_corners=False) + max_pool2d(3, 3)."""

    def __init__(self, k=3, stride=2):
        super().__init__()
        self.k = k
        self.stride = stride
        self._grid_key = None
        self._grid = None

    def forward(self, x):
        B, C, H, W = x.shape
        if self._grid_key != (H, W):
            self._grid = sphere_grid(H, W, self.k, self.stride)
            self._grid_key = (H, W)
        grid = self._grid.repeat(B, 1, 1, 1)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return F.max_pool2d(x, kernel_size=self.k, stride=self.k)


# ----------------------------------------------------------------------------
# Image model
# ----------------------------------------------------------------------------

def make_conv(spherical, cin, cout, k, stride):
    if spherical:
        return SphereConv2d(cin, cout, k, stride)
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False)


class BasicBlock(nn.Module):
    def __init__(self, spherical, cin, cout, stride):
        super().__init__()
        self.conv1 = make_conv(spherical, cin, cout, 3, stride)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = make_conv(spherical, cout, cout, 3, 1)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(make_conv(spherical, cin, cout, 1, stride), nn.BatchNorm2d(cout))

    def forward(self, x):
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        res = x if self.downsample is None else self.downsample(x)
        return self.relu(out + res)


def make_layers(spherical, widths):
    layers = []
    cin = widths[0]
    for li, w in enumerate(widths):
        stride = 1 if li == 0 else 2
        layers.append(nn.Sequential(BasicBlock(spherical, cin, w, stride), BasicBlock(spherical, w, w, 1)))
        cin = w
    return layers


def plain_encoder(widths):
    """torchvision ResNet-18 children()[:-2] in an nn.Sequential -> names 0.*, 1.*, 4..7.*"""
    l1, l2, l3, l4 = make_layers(False, widths)
    return nn.Sequential(
        nn.Conv2d(3, widths[0], 7, stride=2, padding=3, bias=False),
        nn.BatchNorm2d(widths[0]),
        nn.ReLU(inplace=True),
        nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
        l1, l2, l3, l4)


class SphereResNet18(nn.Module):
    def __init__(self, widths):
        super().__init__()
        self.conv1 = SphereConv2d(3, widths[0], 7, 2)
        self.bn1 = nn.BatchNorm2d(widths[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = SphereMaxPool2d(3, 2)
        self.layer1, self.layer2, self.layer3, self.layer4 = make_layers(True, widths)

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class SEAttention(nn.Module):
    """Squeeze-and-excitation, reduction 8, no biases; mean over all positions."""

    def __init__(self, c, reduction=8):
        super().__init__()
        self.fc = nn.Sequential(nn.Linear(c, c // reduction, bias=False), nn.ReLU(inplace=True),
                                nn.Linear(c // reduction, c, bias=False), nn.Sigmoid())

    def forward(self, x):
        z = x.mean(dim=(2, 3))
        s = self.fc(z)
        return x * s[:, :, None, None]


class GatingContext(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.gating_weights = nn.Parameter(torch.zeros(d, d))
        self.bn1 = nn.BatchNorm1d(d)

    def forward(self, x):
        return x * torch.sigmoid(self.bn1(x @ self.gating_weights))


class NetVLAD(nn.Module):
    """Image NetVLAD (vladv1, no conv bias) + hidden1 + bn2 + context gating."""

    def __init__(self, K, C, D):
        super().__init__()
        self.K, self.C = K, C
        self.conv = nn.Conv2d(C, K, 1, bias=False)
        self.centroids = nn.Parameter(torch.zeros(K, C))
        self.hidden1_weights = nn.Parameter(torch.zeros(K * C, D))
        self.bn2 = nn.BatchNorm1d(D)
        self.context_gating = GatingContext(D)

    def vlad(self, x):
        B, C = x.shape[:2]
        x = F.normalize(x, p=2, dim=1)
        a = F.softmax(self.conv(x).view(B, self.K, -1), dim=1)  # (B, K, N)
        xf = x.view(B, C, -1)  # (B, C, N)
        v = torch.bmm(a, xf.transpose(1, 2)) - a.sum(-1).unsqueeze(-1) * self.centroids.unsqueeze(0)
        v = F.normalize(v, p=2, dim=2).reshape(B, -1)  # k-major
        return F.normalize(v, p=2, dim=1)

    def forward(self, x):
        y = self.bn2(self.vlad(x) @ self.hidden1_weights)
        return self.context_gating(y)


class ImageModel(nn.Module):
    def __init__(self, spherical, attention, widths, K, D):
        super().__init__()
        self.encoder = SphereResNet18(widths) if spherical else plain_encoder(widths)
        if attention:
            self.attention = SEAttention(widths[-1])
        self.pool = NetVLAD(K, widths[-1], D)

    def forward(self, x):
        x = self.encoder(x)
        if hasattr(self, "attention"):
            x = self.attention(x)
        return self.pool(x)


# ----------------------------------------------------------------------------
# Point model (PointNetVLAD, feature_transform=True, max_pool=False)
# ----------------------------------------------------------------------------

class STN(nn.Module):
    """Transform net without BN; k=3 works on raw (x,y,z) with conv1 [c1,1,1,3]."""

    def __init__(self, k, widths):
        super().__init__()
        c1, c2, c3, f1, f2 = widths
        self.k = k
        if k == 3:
            self.conv1 = nn.Conv2d(1, c1, (1, 3))
        else:
            self.conv1 = nn.Conv2d(k, c1, (1, 1))
        self.conv2 = nn.Conv2d(c1, c2, 1)
        self.conv3 = nn.Conv2d(c2, c3, 1)
        self.fc1 = nn.Linear(c3, f1)
        self.fc2 = nn.Linear(f1, f2)
        self.fc3 = nn.Linear(f2, k * k)

    def forward(self, x):
        x = F.relu(self.conv1(x))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        x = torch.amax(x, dim=(2, 3))  # max over points
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        x = self.fc3(x)
        iden = torch.eye(self.k, dtype=x.dtype).reshape(1, self.k * self.k)
        return (x + iden).view(-1, self.k, self.k)


class PointNetFeat(nn.Module):
    def __init__(self, tnet, feat):
        super().__init__()
        f1, f2, f3, f4, f5 = feat
        self.stn = STN(3, tnet)
        self.feature_trans = STN(f2, tnet)
        self.conv1 = nn.Conv2d(1, f1, (1, 3))
        self.conv2 = nn.Conv2d(f1, f2, 1)
        self.conv3 = nn.Conv2d(f2, f3, 1)
        self.conv4 = nn.Conv2d(f3, f4, 1)
        self.conv5 = nn.Conv2d(f4, f5, 1)
        self.bn1 = nn.BatchNorm2d(f1)
        self.bn2 = nn.BatchNorm2d(f2)
        self.bn3 = nn.BatchNorm2d(f3)
        self.bn4 = nn.BatchNorm2d(f4)
        self.bn5 = nn.BatchNorm2d(f5)

    def forward(self, x):  # x: (B, 1, N, 3)
        B, _, N, _ = x.shape
        T = self.stn(x)
        x = torch.matmul(x.view(B, N, 3), T).view(B, 1, N, 3)  # p' = p T
        x = F.relu(self.bn1(self.conv1(x)))  # (B, f1, N, 1)
        x = F.relu(self.bn2(self.conv2(x)))
        Tf = self.feature_trans(x)
        Fdim = x.shape[1]
        x = torch.matmul(x.view(B, Fdim, N).transpose(1, 2), Tf)  # f' = f T
        x = x.transpose(1, 2).contiguous().view(B, Fdim, N, 1)
        x = F.relu(self.bn3(self.conv3(x)))
        x = F.relu(self.bn4(self.conv4(x)))
        return self.bn5(self.conv5(x))  # no relu


class NetVLADLoupe(nn.Module):
    def __init__(self, C, K, D):
        super().__init__()
        self.C, self.K = C, K
        self.cluster_weights = nn.Parameter(torch.zeros(C, K))
        self.cluster_weights2 = nn.Parameter(torch.zeros(1, C, K))
        self.hidden1_weights = nn.Parameter(torch.zeros(C * K, D))
        self.bn1 = nn.BatchNorm1d(K)
        self.bn2 = nn.BatchNorm1d(D)  # present but NOT applied (quirk)
        self.context_gating = GatingContext(D)

    def vlad(self, x):  # x: (B, C, N, 1)
        B = x.shape[0]
        x = x.transpose(1, 3).contiguous().view(B, -1, self.C)  # (B, N, C)
        N = x.shape[1]
        act = torch.matmul(x, self.cluster_weights).view(-1, self.K)
        act = F.softmax(self.bn1(act).view(B, N, self.K), dim=-1)
        a = act.sum(-2, keepdim=True) * self.cluster_weights2  # (B, C, K)
        v = torch.matmul(act.transpose(2, 1), x).transpose(2, 1) - a  # (B, C, K)
        v = F.normalize(v, p=2, dim=1).contiguous().view(B, -1)  # c-major
        return F.normalize(v, p=2, dim=1)

    def forward(self, x):
        y = self.vlad(x) @ self.hidden1_weights
        return self.context_gating(y)


class PointSE(SEAttention):
    pass  # same math: mean over (N, 1)


class PointModel(nn.Module):
    def __init__(self, attention, tnet, feat, K, D):
        super().__init__()
        self.point_net = PointNetFeat(tnet, feat)
        if attention:
            self.attention = PointSE(feat[-1])
        self.net_vlad = NetVLADLoupe(feat[-1], K, D)

    def forward(self, x):
        x = self.point_net(x)
        if hasattr(self, "attention"):
            x = self.attention(x)
        return self.net_vlad(x)


# ----------------------------------------------------------------------------
# Synthetic data
# ----------------------------------------------------------------------------

def periodic_noise(rng, H, W, cells_y, cells_x):
    """Smooth noise, periodic in x (360 panorama), bilinear from a coarse grid."""
    g = rng.standard_normal((cells_y + 1, cells_x))
    yy = np.linspace(0, cells_y, H, endpoint=True)
    xx = np.arange(W) * cells_x / W
    y0 = np.floor(yy).astype(int).clip(0, cells_y - 1)
    fy = (yy - y0)[:, None]
    x0 = np.floor(xx).astype(int)
    fx = (xx - x0)[None, :]
    x1 = (x0 + 1) % cells_x
    # smoothstep
    fy = fy * fy * (3 - 2 * fy)
    fx = fx * fx * (3 - 2 * fx)
    a = g[y0][:, x0]
    b = g[y0][:, x1]
    c = g[y0 + 1][:, x0]
    d = g[y0 + 1][:, x1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def make_panorama(rng, H, W):
    img = np.zeros((H, W, 3), np.float64)
    yy = np.arange(H)[:, None] / H
    horizon = rng.uniform(0.38, 0.62)
    # horizon undulates slightly (periodic)
    hline = horizon + 0.03 * periodic_noise(rng, 1, W, 1, 4)[0]
    sky_top = rng.uniform([0.15, 0.3, 0.55], [0.45, 0.6, 0.95])
    sky_bot = rng.uniform([0.6, 0.65, 0.7], [0.95, 0.95, 1.0])
    gnd_top = rng.uniform([0.25, 0.25, 0.15], [0.6, 0.55, 0.45])
    gnd_bot = rng.uniform([0.05, 0.05, 0.05], [0.35, 0.3, 0.3])
    is_sky = yy < hline[None, :]
    ts = np.clip(yy / np.maximum(hline[None, :], 1e-3), 0, 1)[..., None]
    tg = np.clip((yy - hline[None, :]) / np.maximum(1 - hline[None, :], 1e-3), 0, 1)[..., None]
    sky = sky_top * (1 - ts) + sky_bot * ts
    gnd = gnd_top * (1 - tg) + gnd_bot * tg
    img[:] = np.where(is_sky[..., None], sky, gnd)
    # clouds
    cl = periodic_noise(rng, H, W, 4, 12) + 0.5 * periodic_noise(rng, H, W, 8, 24)
    img += (is_sky[..., None] * np.clip(cl, 0, None)[..., None] * 0.15)
    # buildings / walls: rectangles standing on the horizon
    nb = rng.integers(3, 9)
    for _ in range(nb):
        x0 = rng.integers(0, W)
        bw = rng.integers(W // 40 + 1, W // 6)
        top = horizon - rng.uniform(0.05, 0.35)
        bot = horizon + rng.uniform(0.0, 0.12)
        col = rng.uniform(0.1, 0.9, 3)
        y0i, y1i = int(max(top, 0) * H), int(min(bot, 1) * H)
        cols = (np.arange(x0, x0 + bw) % W)
        region = img[y0i:y1i][:, cols]
        region[:] = col
        # windows texture
        if rng.random() < 0.7 and y1i - y0i > 4:
            py = max(2, (y1i - y0i) // rng.integers(3, 8))
            px = max(2, bw // rng.integers(3, 10))
            wy = (np.arange(y1i - y0i) % py) < py // 2
            wx = (np.arange(bw) % px) < px // 2
            win = wy[:, None] & wx[None, :]
            region[win] = col * rng.uniform(0.2, 0.6)
        img[y0i:y1i, cols] = region
    # poles / trees
    for _ in range(rng.integers(2, 8)):
        x0 = rng.integers(0, W)
        pw = max(1, W // rng.integers(100, 300))
        top = horizon - rng.uniform(0.05, 0.3)
        col = rng.uniform(0.0, 0.5, 3)
        img[int(max(top, 0) * H):int(min(horizon + 0.1, 1) * H), np.arange(x0, x0 + pw) % W] = col
        if rng.random() < 0.5:  # foliage blob
            cy, cx = top * H, x0
            r = rng.uniform(0.03, 0.08) * H
            dy = np.arange(H)[:, None] - cy
            dx = (np.arange(W)[None, :] - cx + W / 2) % W - W / 2
            m = (dy ** 2 + (dx * 0.8) ** 2) < r ** 2
            img[m] = rng.uniform([0.05, 0.25, 0.05], [0.3, 0.6, 0.25])
    # road marking stripes on the ground
    if rng.random() < 0.6:
        yb = int((horizon + rng.uniform(0.15, 0.3)) * H)
        hgt = max(1, H // 64)
        xs = (np.arange(W) % (W // 8)) < W // 24
        img[yb:yb + hgt, xs] = 0.9
    # multi-scale smooth noise + fine texture
    for cy, cx, amp in ((2, 6, 0.06), (6, 16, 0.05), (16, 48, 0.04)):
        img += amp * periodic_noise(rng, H, W, cy, cx)[..., None] * rng.uniform(0.5, 1.5, 3)
    img += 0.025 * rng.standard_normal((H, W, 3))
    # random global illumination
    img = img * rng.uniform(0.75, 1.2) + rng.uniform(-0.05, 0.05)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def preprocess(imgs):
    mean = torch.tensor(IMAGE_MEAN, dtype=torch.float32)
    std = torch.tensor(IMAGE_STD, dtype=torch.float32)
    out = []
    for img in imgs:
        x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div(255)
        out.append((x - mean[:, None, None]) / std[:, None, None])
    return torch.stack(out)


def make_scene(rng, N, with_intensity=False):
    """Synthetic LiDAR-like scene in metres: noisy ground, walls/boxes, poles."""
    parts = []
    sensor_h = 1.73
    n_ground = int(N * rng.uniform(0.35, 0.5))
    r = 30 * np.sqrt(rng.random(n_ground)) + 2
    th = rng.uniform(0, 2 * np.pi, n_ground)
    slope = rng.normal(0, 0.02, 2)
    gx, gy = r * np.cos(th), r * np.sin(th)
    gz = -sensor_h + slope[0] * gx + slope[1] * gy + rng.normal(0, 0.03, n_ground)
    parts.append(np.stack([gx, gy, gz], 1))
    rest = N - n_ground
    n_obj = rng.integers(4, 10)
    weights = rng.dirichlet(np.ones(n_obj))
    counts = np.floor(weights * rest).astype(int)
    counts[0] += rest - counts.sum()
    for c in counts:
        if c <= 0:
            continue
        kind = rng.random()
        cx, cy = rng.uniform(-28, 28, 2)
        if kind < 0.45:  # wall / building facade
            L = rng.uniform(5, 25)
            Hh = rng.uniform(2.5, 10)
            ang = rng.uniform(0, np.pi)
            t = rng.uniform(-L / 2, L / 2, c)
            z = rng.uniform(0, Hh, c) - sensor_h
            p = np.stack([cx + t * np.cos(ang), cy + t * np.sin(ang), z], 1)
        elif kind < 0.8:  # box (car, hut): points on its faces
            sx, sy, sz = rng.uniform([1.5, 1.5, 1.2], [5, 3, 3])
            ang = rng.uniform(0, np.pi)
            u = rng.uniform(-0.5, 0.5, (c, 3)) * [sx, sy, sz]
            face = rng.integers(0, 3, c)
            sign = np.where(rng.random(c) < 0.5, -0.5, 0.5)
            u[face == 0, 0] = sign[face == 0] * sx
            u[face == 1, 1] = sign[face == 1] * sy
            u[face == 2, 2] = 0.5 * sz
            ca, sa = np.cos(ang), np.sin(ang)
            p = np.stack([cx + ca * u[:, 0] - sa * u[:, 1], cy + sa * u[:, 0] + ca * u[:, 1],
                          u[:, 2] + sz / 2 - sensor_h], 1)
        else:  # pole / tree trunk with crown
            rad = rng.uniform(0.1, 0.4)
            Hh = rng.uniform(3, 9)
            a = rng.uniform(0, 2 * np.pi, c)
            z = rng.uniform(0, Hh, c)
            rr = np.where(z > 0.7 * Hh, rad * rng.uniform(3, 8), rad)
            p = np.stack([cx + rr * np.cos(a), cy + rr * np.sin(a), z - sensor_h], 1)
        parts.append(p + rng.normal(0, 0.02, p.shape))
    pts = np.concatenate(parts, 0)
    pts = pts[rng.permutation(len(pts))][:N].astype(np.float32)
    if with_intensity:
        inten = rng.uniform(0, 1, (N, 1)).astype(np.float32)
        pts = np.concatenate([pts, inten], 1)
    return pts


def near_duplicates(base, donors, rng, N=None):
    """Places that share 7/8 of their surroundings with `base`: variant j takes the 45-degree
    sector starting at j * 360 / len(donors) degrees from donors[j] and keeps the rest."""
    out = []
    for j, donor in enumerate(donors):
        lo = j / len(donors)
        if N is None:  # panorama: a band of columns (azimuth is the column)
            W = base.shape[1]
            cols = (np.arange(W // 8) + int(lo * W)) % W
            v = base.copy()
            v[:, cols] = donor[:, cols]
        else:  # scan: the points whose azimuth falls in the sector
            inside = lambda p: ((np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi)) - lo) % 1.0 < 1 / 8
            v = np.concatenate([base[~inside(base)], donor[inside(donor)]])
            v = v[rng.choice(len(v), N, replace=len(v) < N)]
        out.append(v)
    return np.stack(out)


# ----------------------------------------------------------------------------
# Realistic weights
# ----------------------------------------------------------------------------

def t32(a):
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def kaiming(rng, shape, fan_in, gain=2.0):
    return rng.standard_normal(shape) * math.sqrt(gain / fan_in)


def kmeans(rng, X, K, iters=60):
    """Plain Lloyd k-means with k-means++ seeding (float64)."""
    X = X.astype(np.float64)
    n = X.shape[0]
    centres = [X[rng.integers(n)]]
    d2 = ((X - centres[0]) ** 2).sum(1)
    for _ in range(1, K):
        p = d2 / d2.sum()
        centres.append(X[rng.choice(n, p=p)])
        d2 = np.minimum(d2, ((X - centres[-1]) ** 2).sum(1))
    C = np.stack(centres)
    for _ in range(iters):
        dist = (X ** 2).sum(1)[:, None] - 2 * X @ C.T + (C ** 2).sum(1)[None, :]
        lab = dist.argmin(1)
        newC = C.copy()
        for k in range(K):
            m = lab == k
            if m.any():
                newC[k] = X[m].mean(0)
            else:  # re-seed an empty cluster at the worst-served point
                newC[k] = X[dist.min(1).argmax()]
        if np.allclose(newC, C):
            break
        C = newC
    return C


def init_random_weights(model, rng):
    """Kaiming convs, torch-like biases, random BN affine (stats measured later)."""
    for name, m in model.named_modules():
        if isinstance(m, nn.Conv2d):
            fan_in = m.weight[0].numel()
            m.weight.data.copy_(t32(kaiming(rng, tuple(m.weight.shape), fan_in)))
            if m.bias is not None:
                b = 1 / math.sqrt(fan_in)
                m.bias.data.copy_(t32(rng.uniform(-b, b, m.bias.shape)))
        elif isinstance(m, nn.Linear):
            fan_in = m.weight.shape[1]
            m.weight.data.copy_(t32(kaiming(rng, tuple(m.weight.shape), fan_in)))
            if m.bias is not None:
                b = 1 / math.sqrt(fan_in)
                m.bias.data.copy_(t32(rng.uniform(-b, b, m.bias.shape)))
        elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
            m.weight.data.copy_(t32(rng.uniform(0.5, 1.5, m.weight.shape)))
            m.bias.data.copy_(t32(rng.normal(0, 0.1, m.bias.shape)))
            m.reset_running_stats()
            m.momentum = None  # cumulative average


def add_bn_calibration_hooks(model, only=None):
    """Pre-hooks: on first call, a train-mode (momentum=None) update of the BN's running stats
    from its real input; the BN then runs in eval mode on the same input. Because BNs are
    reached in forward order, every BN sees inputs produced by already-calibrated layers."""
    handles = []
    for name, m in model.named_modules():
        if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)) and (only is None or only(name)):
            def hook(mod, inp):
                x = inp[0]
                mod.reset_running_stats()
                mod.momentum = None
                with torch.no_grad():
                    # training=True with fresh stats and factor 1/num_batches_tracked = 1 (what
                    # momentum=None does on the first batch): mean and unbiased variance of x
                    F.batch_norm(x, mod.running_mean, mod.running_var, None, None, True, 1.0, mod.eps)
                    mod.num_batches_tracked += 1
            handles.append(m.register_forward_pre_hook(hook))
    return handles


def calibrate_se(att, rng, target_std=1.1):
    """Pre-hook on the SE's second linear: scale it so the gate logits spread (sigmoid 0.1..0.9)."""
    c = att.fc[0].weight.shape[1]
    r = att.fc[0].weight.shape[0]
    att.fc[0].weight.data.copy_(t32(rng.standard_normal((r, c)) / math.sqrt(c)))
    att.fc[2].weight.data.copy_(t32(rng.standard_normal((c, r)) / math.sqrt(r)))

    def hook(mod, inp):
        h = inp[0]
        with torch.no_grad():
            logits = h @ mod.weight.t()
            s = logits.std().item()
            mod.weight.mul_(target_std / max(s, 1e-12))
    return att.fc[2].register_forward_pre_hook(hook)


def calibrate_tnet_fc3(fc3, rng, target):
    """Pre-hook on a transform net's fc3: mean ||T - I||_F over the calibration batch = target."""
    w = rng.standard_normal(tuple(fc3.weight.shape))
    b = rng.standard_normal(tuple(fc3.bias.shape))

    def hook(mod, inp):
        h = inp[0].double()
        with torch.no_grad():
            wd = torch.from_numpy(w)
            hw = h @ wd.t()
            hw = hw - hw.mean(0)  # input-dependent part, centred
            s_w = hw.norm(dim=1).mean().item()
            # half of the deviation is a fixed offset, half input dependent
            ww = w * (target * 0.8 / s_w)
            bb = b / np.linalg.norm(b) * target * 0.6 - (ww @ h.mean(0).numpy())
            mod.weight.copy_(t32(ww))
            mod.bias.copy_(t32(bb))
    return fc3.register_forward_pre_hook(hook)


def calibrate_image_pool(pool, rng, stats):
    """Pre-hook on pool: NetVLAD cluster init from real local features (reference init_params)."""
    K, C = pool.K, pool.C
    D = pool.hidden1_weights.shape[1]
    pool.hidden1_weights.data.copy_(t32(rng.standard_normal((K * C, D)) / math.sqrt(K * C)))
    pool.context_gating.gating_weights.data.copy_(t32(rng.standard_normal((D, D)) / math.sqrt(D)))

    def hook(mod, inp):
        x = inp[0]
        with torch.no_grad():
            desc = F.normalize(x, p=2, dim=1).permute(0, 2, 3, 1).reshape(-1, C).numpy().astype(np.float64)
            n = min(len(desc), 50000)
            desc = desc[rng.permutation(len(desc))[:n]]
            clsts = kmeans(rng, desc, K).astype(np.float32)
            assign = clsts / np.linalg.norm(clsts, axis=1, keepdims=True)
            dots = np.sort(assign @ desc.T.astype(np.float32), axis=0)[::-1]
            alpha = float(-np.log(0.01) / np.mean(dots[0] - dots[1]))
            mod.centroids.copy_(t32(clsts))
            mod.conv.weight.copy_(t32(alpha * assign)[:, :, None, None])
            stats["alpha"] = alpha
    return pool.register_forward_pre_hook(hook)


def calibrate_point_vlad(nv, rng, stats):
    C, K = nv.C, nv.K
    D = nv.hidden1_weights.shape[1]
    nv.cluster_weights2.data.copy_(t32(rng.standard_normal((1, C, K)) / math.sqrt(C)))
    nv.hidden1_weights.data.copy_(t32(rng.standard_normal((C * K, D)) / math.sqrt(C * K)))
    nv.context_gating.gating_weights.data.copy_(t32(rng.standard_normal((D, D)) / math.sqrt(D)))
    # sharper assignment than U(0.5,1.5): trained NetVLADLoupe bn1 gammas are large
    nv.bn1.weight.data.copy_(t32(rng.uniform(2.0, 4.0, K)))

    def hook(mod, inp):
        x = inp[0]
        with torch.no_grad():
            feats = x.transpose(1, 3).reshape(-1, C).numpy().astype(np.float64)
            sub = feats[rng.permutation(len(feats))[:min(len(feats), 20000)]]
            mu = sub.mean(0)
            cen = kmeans(rng, sub - mu, K)
            w = cen / np.linalg.norm(cen, axis=1, keepdims=True)
            mod.cluster_weights.copy_(t32(w.T / math.sqrt(C)))
    return nv.register_forward_pre_hook(hook)


def calibrate_point_bn2(nv):
    """net_vlad.bn2 is not applied; still give it measured stats on the hidden1 output."""
    def hook(mod, inp, out):
        with torch.no_grad():
            y = (mod.vlad(inp[0]) @ mod.hidden1_weights)
            mod.bn2.reset_running_stats()
            F.batch_norm(y, mod.bn2.running_mean, mod.bn2.running_var, None, None, True, 1.0, mod.bn2.eps)
            mod.bn2.num_batches_tracked += 1
    return nv.register_forward_hook(hook)


def build_image_model(cfg, spherical, attention, rng, calib_bn, calib_all, chunk=8):
    model = ImageModel(spherical, attention, cfg["widths"], cfg["K"], cfg["D"])
    model.eval()
    init_random_weights(model, rng)
    stats = {}
    with torch.no_grad():
        # 1) backbone BNs on the BN calibration batch (one train-mode pass, layer by layer)
        hs = add_bn_calibration_hooks(model.encoder)
        model.encoder(calib_bn)
        for h in hs:
            h.remove()
        # 2) backbone features of the whole calibration set (eval)
        feats = torch.cat([model.encoder(calib_all[i:i + chunk]) for i in range(0, len(calib_all), chunk)])
        # 3) SE, cluster init, bn2 and gating bn1 in one pass over the features
        hs = []
        if attention:
            hs.append(calibrate_se(model.attention, rng))
        hs.append(calibrate_image_pool(model.pool, rng, stats))
        hs += add_bn_calibration_hooks(model.pool)
        x = model.attention(feats) if attention else feats
        model.pool(x)
        for h in hs:
            h.remove()
        if attention:
            gates = model.attention.fc(feats.mean(dim=(2, 3)))
            stats["se_gate_p10_p90"] = [float(np.percentile(gates.numpy(), 10)),
                                        float(np.percentile(gates.numpy(), 90))]
    return model, stats


def build_point_model(cfg, attention, rng, calib):
    model = PointModel(attention, cfg["tnet"], cfg["feat"], cfg["K"], cfg["D"])
    model.eval()
    init_random_weights(model, rng)
    stats = {}
    with torch.no_grad():
        hs = [calibrate_tnet_fc3(model.point_net.stn.fc3, rng, 0.2),
              calibrate_tnet_fc3(model.point_net.feature_trans.fc3, rng, 0.3)]
        hs += add_bn_calibration_hooks(model.point_net)
        if attention:
            hs.append(calibrate_se(model.attention, rng))
        hs.append(calibrate_point_vlad(model.net_vlad, rng, stats))
        hs += add_bn_calibration_hooks(model.net_vlad, only=lambda n: n != "bn2")
        hs.append(calibrate_point_bn2(model.net_vlad))
        model(calib)
        for h in hs:
            h.remove()
    return model, stats


# ----------------------------------------------------------------------------
# Brief training (small set)
# ----------------------------------------------------------------------------
# Random (Kaiming) backbones with measured BN statistics are far more sensitive to small
# perturbations than trained networks: uniform noise of one int8 step at the stem output
# moves the descriptor of the untrained AE-Spherical by 8.8 % of its norm, of the trained
# one by 1.6 %. The checkpoints users bring are trained, so the small set is
# fine-tuned with a place-recognition objective: two re-captures of the same place must
# be each other's nearest descriptor among the batch (InfoNCE). BN statistics are then
# measured again on the calibration inputs, layer by layer, as before training.

TRAIN = {
    "image": {"steps": 2000, "batch": 32, "places": 256, "lr": 3e-4, "tau": 0.1},
    "point": {"steps": 1000, "batch": 32, "places": 256, "lr": 3e-4, "tau": 0.1},
}


def recapture_image(rng, img):
    """The same place photographed again: a few degrees of yaw, exposure, sensor noise."""
    x = np.roll(img, int(rng.integers(-6, 7)), axis=1).astype(np.float64)
    x = x * rng.uniform(0.9, 1.1) + rng.uniform(-8, 8) + rng.uniform(-3, 3, x.shape)
    return np.clip(x, 0, 255).round().astype(np.uint8)


def rescan_points(rng, scene, N):
    """The same place scanned again: other returns of the scene, small sensor motion, noise."""
    p = scene[rng.choice(len(scene), N, replace=False)].astype(np.float64)
    a = rng.uniform(-0.1, 0.1)  # yaw, rad
    c, s = math.cos(a), math.sin(a)
    xy = p[:, :2] @ np.array([[c, s], [-s, c]]) + rng.uniform(-0.5, 0.5, 2)
    p = np.concatenate([xy, p[:, 2:]], 1) + rng.normal(0, 0.02, p.shape)
    return p.astype(np.float32)


@contextlib.contextmanager
def training_threads():
    """Train on every core; the expected outputs are computed single-threaded afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(os.cpu_count() or 1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_contrastive(model, views, cfg, rng, label):
    """Adam with cosine decay on symmetric InfoNCE between two views of `batch` places."""
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg["steps"])
    target = torch.arange(cfg["batch"])
    model.train()
    t0 = time.time()
    for step in range(cfg["steps"]):
        idx = rng.choice(cfg["places"], cfg["batch"], replace=False)
        za = F.normalize(model(views(idx)), dim=1)
        zb = F.normalize(model(views(idx)), dim=1)
        logits = za @ zb.t() / cfg["tau"]
        loss = (F.cross_entropy(logits, target) + F.cross_entropy(logits.t(), target)) / 2
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 500 == 0 or step == cfg["steps"] - 1:
            print(f"  train {label}: step {step}, loss {loss.item():.3f} [{time.time() - t0:.0f}s]", flush=True)
    model.eval()


def train_image_model(model, rng, x_calib, H, W):
    cfg = TRAIN["image"]
    places = np.stack([make_panorama(rng, H, W) for _ in range(cfg["places"])])
    train_contrastive(model, lambda idx: preprocess([recapture_image(rng, places[i]) for i in idx]),
                      cfg, rng, "image")
    with torch.no_grad():
        hs = add_bn_calibration_hooks(model)
        model(x_calib)
        for h in hs:
            h.remove()


def train_point_model(model, rng, p_calib, N):
    cfg = TRAIN["point"]
    places = [make_scene(rng, 2 * N) for _ in range(cfg["places"])]

    def views(idx):
        v = np.stack([rescan_points(rng, places[i], N) for i in idx])
        return torch.from_numpy(v).view(len(idx), 1, N, 3)

    train_contrastive(model, views, cfg, rng, "point")
    with torch.no_grad():
        hs = add_bn_calibration_hooks(model.point_net)
        hs += add_bn_calibration_hooks(model.net_vlad, only=lambda n: n != "bn2")
        hs.append(calibrate_point_bn2(model.net_vlad))
        model(p_calib)
        for h in hs:
            h.remove()


# ----------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------

def adam_state(model, full, example_input, lr):
    """A real Adam state_dict: after one step on a copy (full) or fresh (empty state)."""
    m = copy.deepcopy(model)
    opt = torch.optim.Adam([p for p in m.parameters() if p.requires_grad], lr=lr)
    if full:
        m.eval()
        out = m(example_input)
        loss = (out ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return opt.state_dict()


def clean_state_dict(model):
    return OrderedDict((k, v.detach().clone().contiguous()) for k, v in model.state_dict().items())


def write_safetensors(path, sd):
    dt = {torch.float32: "F32", torch.int64: "I64", torch.float64: "F64", torch.int32: "I32"}
    header = {"__metadata__": {"format": "pt"}}
    blobs = []
    off = 0
    for k, v in sd.items():
        v = v.detach().contiguous().cpu()
        assert sys.byteorder == "little"
        b = np.ascontiguousarray(v.numpy()).tobytes()
        header[k] = {"dtype": dt[v.dtype], "shape": list(v.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    hj = json.dumps(header, separators=(",", ":")).encode("utf-8")
    hj += b" " * ((8 - len(hj) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(hj)))
        f.write(hj)
        for b in blobs:
            f.write(b)


# ----------------------------------------------------------------------------
# Checks
# ----------------------------------------------------------------------------

def spread_ratio(d):
    d = d.astype(np.float64)
    n = len(d)
    dist = [np.linalg.norm(d[i] - d[j]) for i in range(n) for j in range(i + 1, n)]
    return float(np.mean(dist) / np.mean(np.linalg.norm(d, axis=1)))


def nearest_index(g, size):
    """Emulate grid_sample nearest align_corners=True on a float32 grid coordinate."""
    g = g.astype(np.float32)
    i = ((g + np.float32(1)) / np.float32(2) * np.float32(size - 1)).astype(np.float32)
    return np.rint(i).astype(np.int64)  # rint = round half to even


def self_checks():
    ok = True
    # (a) 1x1 stride-2 spherical conv on 8x16 reads columns 0,2,4,6,8,9,11,13
    grid = sphere_grid(8, 16, 1, 2).numpy()[0]
    cols_emul = nearest_index(grid[0, :, 0], 16).tolist()
    conv = SphereConv2d(1, 1, 1, 2)
    conv.weight.data.fill_(1.0)
    x = torch.arange(16, dtype=torch.float32).view(1, 1, 1, 16).repeat(1, 1, 8, 1)
    cols_conv = conv(x)[0, 0, 0].round().int().tolist()
    rows_x = torch.arange(8, dtype=torch.float32).view(1, 1, 8, 1).repeat(1, 1, 1, 16)
    rows_conv = conv(rows_x)[0, 0, :, 0].round().int().tolist()
    want = [0, 2, 4, 6, 8, 9, 11, 13]
    print(f"check: 1x1 s2 spherical conv 8x16 columns {cols_conv} (emulated {cols_emul}), rows {rows_conv}")
    ok &= cols_conv == want and cols_emul == want
    # (b) plain encoder == independent functional ResNet-18 math from the state dict
    rng = np.random.default_rng(1)
    m = ImageModel(False, False, (8, 16, 32, 64), 16, 64)
    init_random_weights(m, rng)
    for mod in m.modules():
        if isinstance(mod, nn.BatchNorm2d):
            mod.running_mean.copy_(t32(rng.normal(0, 0.2, mod.running_mean.shape)))
            mod.running_var.copy_(t32(rng.uniform(0.5, 2, mod.running_var.shape)))
    m.eval()
    sd = m.state_dict()
    x = torch.randn(2, 3, 64, 128, generator=torch.Generator().manual_seed(0))

    def bn(t, p):
        return F.batch_norm(t, sd[p + ".running_mean"], sd[p + ".running_var"], sd[p + ".weight"],
                            sd[p + ".bias"], False, 0.0, 1e-5)

    with torch.no_grad():
        y = F.relu(bn(F.conv2d(x, sd["encoder.0.weight"], stride=2, padding=3), "encoder.1"))
        y = F.max_pool2d(y, 3, 2, 1)
        for li, stage in enumerate((4, 5, 6, 7)):
            for b in (0, 1):
                p = f"encoder.{stage}.{b}"
                s = 2 if (li > 0 and b == 0) else 1
                o = F.relu(bn(F.conv2d(y, sd[p + ".conv1.weight"], stride=s, padding=1), p + ".bn1"))
                o = bn(F.conv2d(o, sd[p + ".conv2.weight"], stride=1, padding=1), p + ".bn2")
                if p + ".downsample.0.weight" in sd:
                    r = bn(F.conv2d(y, sd[p + ".downsample.0.weight"], stride=s), p + ".downsample.1")
                else:
                    r = y
                y = F.relu(o + r)
        ref = m.encoder(x)
    err = (ref - y).abs().max().item()
    print(f"check: plain encoder vs functional ResNet-18 math: max abs diff {err:.3g}, shape {tuple(ref.shape)}")
    ok &= err < 1e-4 and tuple(ref.shape) == (2, 64, 2, 4)
    # (c) spherical conv == explicit gather formula out[o][ho][wo] = sum W x[iy][ix]
    conv = SphereConv2d(2, 3, 3, 2)
    conv.weight.data.copy_(t32(rng.standard_normal((3, 2, 3, 3))))
    xin = torch.randn(1, 2, 16, 32, generator=torch.Generator().manual_seed(1))
    g = sphere_grid(16, 32, 3, 2).numpy()[0]
    iy = nearest_index(g[..., 1], 16)
    ix = nearest_index(g[..., 0], 32)
    valid = (iy >= 0) & (iy < 16) & (ix >= 0) & (ix < 32)
    xs = xin[0].numpy()[:, iy.clip(0, 15), ix.clip(0, 31)] * valid
    Ho, Wo = 8, 16
    patches = xs.reshape(2, Ho, 3, Wo, 3)
    out_g = np.einsum("ocij,chiwj->ohw", conv.weight.detach().numpy(), patches)
    err = np.abs(conv(xin)[0].detach().numpy() - out_g).max()
    print(f"check: spherical conv vs explicit gather: max abs diff {err:.3g}")
    ok &= err < 1e-4
    # (d) iy depends only on (output row, tap); stem grid has no NaN
    g7 = sphere_grid(64, 128, 7, 2).numpy()[0]
    ok &= not np.isnan(g7).any()
    iy7 = nearest_index(g7[..., 1], 64).reshape(32, 7, 64, 7)
    ok &= bool((iy7 == iy7[:, :, :1, :]).all())
    print(f"check: stem grid finite, iy per (row, tap): {ok}")
    return ok


# ----------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------

def file_sha(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def time_forward(model, x, reps=5):
    with torch.no_grad():
        model(x)  # warm-up (also builds the spherical grids)
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            model(x)
            best = min(best, time.perf_counter() - t0)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paper", action="store_true", help="paper-size models (512x1024, 4096 points)")
    ap.add_argument("--out", default=None, help="output directory (default host-tests/golden)")
    ap.add_argument("--no-checks", action="store_true")
    args = ap.parse_args()

    here = os.path.dirname(os.path.abspath(__file__))
    out = args.out or os.path.normpath(os.path.join(here, "..", "golden"))
    os.makedirs(out, exist_ok=True)
    written = []

    def P(fn):  # path of an output file; records it (other files in `out` are not ours)
        if fn not in written:
            written.append(fn)
        return os.path.join(out, fn)

    cfg = PAPER if args.paper else SMALL
    if not args.paper:
        torch.set_num_threads(1)  # reproducible summation order for the committed set
    torch.manual_seed(SEED)

    if not args.no_checks and not self_checks():
        print("SELF-CHECK FAILED", file=sys.stderr)
        sys.exit(1)

    rng = np.random.default_rng(SEED)
    ic, pc = cfg["image"], cfg["point"]
    H, W = ic["H"], ic["W"]

    # ---------------- data ----------------
    data_rng = np.random.default_rng(SEED + 1)
    test_imgs = np.stack([make_panorama(data_rng, H, W) for _ in range(ic["n_test"])])
    calib_imgs = np.stack([make_panorama(data_rng, H, W) for _ in range(ic["n_calib"])])
    test_pts = np.stack([make_scene(data_rng, pc["N"]) for _ in range(pc["n_test"])])
    calib_pts = np.stack([make_scene(data_rng, pc["N"]) for _ in range(pc["n_calib"])])
    bin_pts = make_scene(data_rng, 1000, with_intensity=True)

    x_test = preprocess(test_imgs)
    x_calib = preprocess(calib_imgs)
    np.save(P("images.npy"), test_imgs)
    np.save(P("image_inputs.npy"), x_test[:2].numpy())  # two suffice to pin preprocessing
    np.save(P("points.npy"), test_pts)
    bin_pts.astype("<f4").tofile(P("points.bin"))
    p_test = torch.from_numpy(test_pts).view(len(test_pts), 1, pc["N"], 3)
    p_calib = torch.from_numpy(calib_pts).view(len(calib_pts), 1, pc["N"], 3)

    manifest = {
        "generator": "host-tests/reference/generate.py" + (" --paper" if args.paper else ""),
        "seed": SEED,
        "torch_version": torch.__version__,
        "numpy_version": np.__version__,
        "image_mean": IMAGE_MEAN,
        "image_std": IMAGE_STD,
        "inputs": {
            "images.npy": f"u8 {list(test_imgs.shape)} RGB HWC",
            "image_inputs.npy": f"f32 {list(x_test[:2].shape)} preprocessed network input of the first two images",
            "points.npy": f"f32 {list(test_pts.shape)} metres",
            "points.bin": "KITTI float32 x,y,z,intensity, 1000 points, no expected output",
        },
        "checkpoints": {},
        "expected": {},
    }

    # ---------------- extra data (int8 calibration / retrieval) ----------------
    if not args.paper:
        extra_rng = np.random.default_rng(EXTRA_SEED)  # independent of rng, data_rng and torch
        extra_imgs = np.stack([make_panorama(extra_rng, H, W) for _ in range(EXTRA_N)])
        extra_pts = np.stack([make_scene(extra_rng, pc["N"]) for _ in range(EXTRA_N)])
        seen_imgs = {a.tobytes() for a in np.concatenate([test_imgs, calib_imgs])}
        seen_pts = {a.tobytes() for a in np.concatenate([test_pts, calib_pts])}
        assert len({a.tobytes() for a in extra_imgs} - seen_imgs) == EXTRA_N, "extra images not distinct"
        assert len({a.tobytes() for a in extra_pts} - seen_pts) == EXTRA_N, "extra scenes not distinct"
        np.save(P("extra_images.npy"), extra_imgs)
        np.save(P("extra_points.npy"), extra_pts)
        # near-duplicates of the first retrieval input, donors from the next 16
        nc = EXTRA_N_CALIB
        near_rng = np.random.default_rng(EXTRA_SEED + 1)
        near_imgs = near_duplicates(extra_imgs[nc], extra_imgs[nc + 1:nc + 1 + NEAR_N], near_rng)
        near_pts = near_duplicates(extra_pts[nc], extra_pts[nc + 1:nc + 1 + NEAR_N], near_rng, pc["N"])
        np.save(P("near_images.npy"), near_imgs)
        np.save(P("near_points.npy"), near_pts.astype(np.float32))
        nc, nr = EXTRA_N_CALIB, EXTRA_N - EXTRA_N_CALIB
        manifest["inputs"]["extra_images.npy"] = (
            f"u8 {list(extra_imgs.shape)} RGB HWC, seed {EXTRA_SEED}; [0:{nc}] calibration, "
            f"[{nc}:{EXTRA_N}] retrieval tests ({nr}); no expected output")
        manifest["inputs"]["extra_points.npy"] = (
            f"f32 {list(extra_pts.shape)} metres, seed {EXTRA_SEED}; [0:{nc}] calibration, "
            f"[{nc}:{EXTRA_N}] retrieval tests ({nr}); no expected output")
        manifest["inputs"]["near_images.npy"] = (
            f"u8 {list(near_imgs.shape)}: extra_images[{nc}] with the 45-degree column band j*{360 // NEAR_N} "
            f"degrees taken from extra_images[{nc + 1}+j]; no expected output")
        manifest["inputs"]["near_points.npy"] = (
            f"f32 {list(near_pts.shape)}: extra_points[{nc}] with the 45-degree azimuth sector j*{360 // NEAR_N} "
            f"degrees taken from extra_points[{nc + 1}+j], resampled to {pc['N']} points; no expected output")
        manifest["extra_splits"] = {"calibration": [0, nc], "retrieval": [nc, EXTRA_N]}
    report = {}
    timing = {}
    models = {}

    # ---------------- image models ----------------
    for vi, (name, spherical, attention) in enumerate(IMAGE_VARIANTS):
        vrng = np.random.default_rng([SEED, 100 + vi])
        t0 = time.time()
        model, st = build_image_model(ic, spherical, attention, vrng, x_calib[:ic["n_calib_bn"]], x_calib)
        if not args.paper:
            with training_threads():
                train_image_model(model, np.random.default_rng([SEED, 300 + vi]), x_calib, H, W)
        with torch.no_grad():
            feats = model.encoder(x_test)
            if attention:
                feats = model.attention(feats)
            vl = model.pool.vlad(feats).numpy()
            y = model(x_test).numpy().astype(np.float32)
        assert np.isfinite(y).all()
        full = name == "ae_spherical"
        opt = adam_state(model, full, x_test[:1], 1e-4)
        ckpt = {
            "epoch": 12,
            "state_dict": clean_state_dict(model),
            "recalls": {1: 0.4623, 5: 0.6604, 10: 0.7207, 20: 0.7892, 50: 0.8611, 100: 0.9003},
            "best_score": 0.6604,
            "not_improved": 2,
            "optimizer": opt,
            "parallel": False,
        }
        fn = f"image_{name}.pth.tar"
        torch.save(ckpt, P(fn))
        np.save(P(f"expected_image_{name}.npy"), y)
        if name == "scnn":
            write_safetensors(P("image_scnn.safetensors"), ckpt["state_dict"])
            manifest["checkpoints"]["image_scnn.safetensors"] = {"same_as": "image_scnn.pth.tar"}
        nparam = sum(p.numel() for p in model.parameters())
        manifest["checkpoints"][fn] = {
            "branch": "image", "variant": name, "spherical": spherical, "attention": attention,
            "input_hw": [H, W], "widths": list(ic["widths"]), "K": ic["K"], "D": ic["D"],
            "parameters": nparam, "optimizer_state": "full" if full else "empty",
            "expected": f"expected_image_{name}.npy", "input": "image_inputs.npy",
            "torch_version": torch.__version__,
        }
        manifest["expected"][f"expected_image_{name}.npy"] = {"checkpoint": fn, "shape": list(y.shape)}
        r = spread_ratio(y)
        rv = spread_ratio(vl)
        report[f"image_{name}"] = {"ratio": r, "vlad_ratio": rv, **st}
        print(f"image {name:13s}: params {nparam}, dist/norm {r:.3f} (pre-FC vlad {rv:.3f}), "
              f"alpha {st['alpha']:.1f}" + (f", SE gates p10..p90 {st['se_gate_p10_p90'][0]:.2f}.."
                                            f"{st['se_gate_p10_p90'][1]:.2f}" if attention else "")
              + f"  [{time.time() - t0:.1f}s]")
        models[f"image_{name}"] = model

    # ---------------- point models ----------------
    for vi, (name, attention) in enumerate(POINT_VARIANTS):
        vrng = np.random.default_rng([SEED, 200 + vi])
        t0 = time.time()
        model, st = build_point_model(pc, attention, vrng, p_calib)
        if not args.paper:
            with training_threads():
                train_point_model(model, np.random.default_rng([SEED, 400 + vi]), p_calib, pc["N"])
        with torch.no_grad():
            T = model.point_net.stn(p_test).numpy()
            feats = model.point_net(p_test)
            if attention:
                feats = model.attention(feats)
            vl = model.net_vlad.vlad(feats).numpy()
            y = model(p_test).numpy().astype(np.float32)
            # feature transform deviation and assignment sharpness (diagnostics)
            B, N = p_test.shape[0], pc["N"]
            xx = torch.matmul(p_test.view(B, N, 3), torch.from_numpy(T)).view(B, 1, N, 3)
            pn = model.point_net
            f2 = F.relu(pn.bn2(pn.conv2(F.relu(pn.bn1(pn.conv1(xx))))))
            Tf = pn.feature_trans(f2).numpy()
            xv = feats.transpose(1, 3).reshape(-1, feats.shape[1])
            act = F.softmax(model.net_vlad.bn1(xv @ model.net_vlad.cluster_weights), dim=-1)
            maxp = act.max(-1).values.mean().item()
        assert np.isfinite(y).all()
        eye3, eyef = np.eye(3), np.eye(Tf.shape[1])
        dT = float(np.mean([np.linalg.norm(t - eye3) for t in T]))
        dTf = float(np.mean([np.linalg.norm(t - eyef) for t in Tf]))
        condT = float(max(np.linalg.cond(t) for t in T))
        condTf = float(max(np.linalg.cond(t) for t in Tf))
        full = False  # image_ae_spherical carries the full Adam state; keep goldens small
        opt = adam_state(model, full, p_test[:1], 5e-5)
        ckpt = {"epoch": 20, "state_dict": clean_state_dict(model), "optimizer": opt}
        fn = f"point_{name}.ckpt"
        torch.save(ckpt, P(fn))
        np.save(P(f"expected_point_{name}.npy"), y)
        nparam = sum(p.numel() for p in model.parameters())
        manifest["checkpoints"][fn] = {
            "branch": "point", "variant": name, "attention": attention,
            "num_points": pc["N"], "tnet_widths": list(pc["tnet"]), "feat_widths": list(pc["feat"]),
            "K": pc["K"], "D": pc["D"], "parameters": nparam,
            "optimizer_state": "full" if full else "empty",
            "expected": f"expected_point_{name}.npy", "input": "points.npy",
            "torch_version": torch.__version__,
        }
        manifest["expected"][f"expected_point_{name}.npy"] = {"checkpoint": fn, "shape": list(y.shape)}
        r = spread_ratio(y)
        rv = spread_ratio(vl)
        report[f"point_{name}"] = {"ratio": r, "vlad_ratio": rv, "T_minus_I": dT, "Tf_minus_I": dTf,
                                   "cond_T_max": condT, "cond_Tf_max": condTf, "mean_max_assign": maxp}
        print(f"point {name:5s}: params {nparam}, dist/norm {r:.3f} (vlad {rv:.3f}), ||T-I|| {dT:.3f} "
              f"(cond<={condT:.2f}), ||Tf-I|| {dTf:.3f} (cond<={condTf:.2f}), mean max assignment {maxp:.2f}"
              f"  [{time.time() - t0:.1f}s]")
        models[f"point_{name}"] = model

    manifest["diagnostics"] = report
    bad = [k for k, v in report.items() if v["ratio"] < 0.3]
    if bad:
        print(f"WARNING: descriptors too similar for {bad}", file=sys.stderr)

    if args.paper:
        torch.set_num_threads(1)
        for k, m in models.items():
            x = x_test[:1] if k.startswith("image") else p_test[:1]
            timing[k] = time_forward(m, x)
            print(f"timing (1 thread, best of 5): {k}: {timing[k]:.3f} s")
        timing["torch_version"] = torch.__version__
        with open(P("timing.json"), "w") as f:
            json.dump(timing, f, indent=2)

    manifest["sha256"] = {fn: file_sha(os.path.join(out, fn)) for fn in sorted(written)}
    with open(P("manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
    total = sum(os.path.getsize(os.path.join(out, fn)) for fn in written)
    print(f"wrote {out}: {total / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
