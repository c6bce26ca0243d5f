#!/usr/bin/env python3
"""Torch goldens for the spherical sampling tables (reference-model.md 2.2, 2.3).

For each size (H, W, k, s) the sampling grid is built in numpy float64 exactly as
the reference GridGenerator does (same operations, same order), cast to float32,
and fed to torch's grid_sample:

* nearest_{H}x{W}_k{k}_s{s}.npy: int32 [Ho, taps, Wo], the flat input pixel index
  iy*W + ix read by grid_sample(mode='nearest', align_corners=True), -1 = outside.
  (The image's value at (y, x) is 1 + y*W + x, so 0 means outside.)
* grid_{H}x{W}_k{k}_s{s}.npy (small sizes only): float32 [Ho, taps, Wo, 2] = (gx, gy).
* bilinear_{H}x{W}_k{k}_s{s}_img.npy: float32 [2, H, W], two random images;
  bilinear_{H}x{W}_k{k}_s{s}.npy: float32 [2, Ho, taps, Wo], their
  grid_sample(mode='bilinear', align_corners=False, padding_mode='zeros').

Transcendentals: numpy >= 1.22 on AVX512 CPUs evaluates float64 tan, arctan and
arcsin with SIMD (SVML) code that differs from the system libm by an ulp at some
inputs; numpy before 1.22 (the PyTorch 1.7 era of the reference) and CPUs without
AVX512 use the libm. The goldens are written with numpy's AVX512 dispatch disabled
(NPY_DISABLE_CPU_FEATURES=X86_V4, set by re-executing this script), which makes
numpy's results equal the libm's (checked below). `--compare-simd` instead runs
with the default dispatch and only reports how many nearest indices differ from
the saved goldens.

Run from the repository root: python3 host-tests/reference/sphere_indices.py
"""

import math
import os
import sys

if "--compare-simd" not in sys.argv and os.environ.get("NPY_DISABLE_CPU_FEATURES") != "X86_V4":
    os.environ["NPY_DISABLE_CPU_FEATURES"] = "X86_V4"
    os.execv(sys.executable, [sys.executable] + sys.argv)

import numpy as np
import torch
import torch.nn.functional as F

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "golden", "sphere")

NEAREST_SIZES = [(8, 16, 1, 2), (64, 128, 7, 2), (32, 64, 3, 2), (16, 32, 3, 1), (32, 64, 1, 2), (96, 192, 7, 2)]
BILINEAR_SIZES = [(8, 16, 1, 2), (32, 64, 3, 2), (16, 32, 3, 1), (64, 128, 3, 2), (17, 40, 3, 2)]
GRID_MAX_SAMPLES = 20000


def kernel(h, w, k):
    """kerX, kerY as the reference's createKernel: meshgrid of the tap tangents."""
    delta_lat = np.pi / h
    delta_lon = 2 * np.pi / w
    r = np.arange(-(k // 2), k // 2 + 1)
    ker_x = np.tan(r * delta_lon)
    ker_y = np.tan(r * delta_lat) / np.cos(r * delta_lon)
    return np.meshgrid(ker_x, ker_y)  # (k, k): [i][j] = (kx[j], ky[i])


def reference_grid(h, w, k, s):
    """float32 [Ho, taps, Wo, 2] = (gx, gy), computed like the reference."""
    ker_x, ker_y = kernel(h, w, k)
    rho = np.sqrt(ker_x ** 2 + ker_y ** 2)
    rho[k // 2][k // 2] = 1e-8
    nu = np.arctan(rho)
    cos_nu = np.cos(nu)
    sin_nu = np.sin(nu)
    h_range = np.arange(0, h, s)
    w_range = np.arange(0, w, s)
    lat_range = ((h_range / h) - 0.5) * np.pi
    lon_range = ((w_range / w) - 0.5) * (2 * np.pi)
    lat = np.array([np.arcsin(cos_nu * np.sin(_lat) + ker_y * sin_nu * np.cos(_lat) / rho) for _lat in lat_range])
    lon = np.array(
        [np.arctan(ker_x * sin_nu / (rho * np.cos(_lat) * cos_nu - ker_y * np.sin(_lat) * sin_nu)) for _lat in lat_range]
    )  # (Ho, k, k)
    ho, wo, taps = len(h_range), len(w_range), k * k
    lat = np.broadcast_to(lat.reshape(ho, taps, 1), (ho, taps, wo))
    lon = lon.reshape(ho, taps, 1) + lon_range.reshape(1, 1, wo)  # (Ho, taps, Wo)
    py = (lat / np.pi + 0.5) * h
    px = ((lon / (2 * np.pi) + 0.5) * w) % w
    gy = (py / h) * 2 - 1
    gx = (px / w) * 2 - 1
    return np.stack((gx, gy), axis=-1).astype(np.float32), (lat, lon)


def libm_mismatch(h, w, k, s, lat, lon):
    """Counts grid values where numpy's transcendental results differ from Python's
    math module (the system libm, which the Rust emulation uses)."""
    delta_lat = math.pi / h
    delta_lon = 2 * math.pi / w
    r = range(-(k // 2), k // 2 + 1)
    kx = [math.tan(j * delta_lon) for j in r]
    ky = [math.tan(i * delta_lat) / math.cos(i * delta_lon) for i in r]
    diff = 0
    for a, ho in enumerate(range(0, h, s)):
        lat_h = ((ho / h) - 0.5) * math.pi
        for i in range(k):
            for j in range(k):
                rho = math.sqrt(kx[j] * kx[j] + ky[i] * ky[i])
                if i == k // 2 and j == k // 2:
                    rho = 1e-8
                nu = math.atan(rho)
                c, sn = math.cos(nu), math.sin(nu)
                la = math.asin(c * math.sin(lat_h) + ky[i] * sn * math.cos(lat_h) / rho)
                lo = math.atan(kx[j] * sn / (rho * math.cos(lat_h) * c - ky[i] * math.sin(lat_h) * sn))
                t = i * k + j
                diff += la != lat[a, t, 0]
                diff += (lo + ((0 / w) - 0.5) * (2 * math.pi)) != lon[a, t, 0]
    return diff


def nearest_indices(h, w, k, s):
    grid, (lat, lon) = reference_grid(h, w, k, s)
    ho, taps, wo, _ = grid.shape
    img = (1 + np.arange(h * w, dtype=np.float64)).astype(np.float32).reshape(1, 1, h, w)
    g = torch.from_numpy(np.ascontiguousarray(grid.reshape(1, ho * taps, wo, 2)))
    out = F.grid_sample(torch.from_numpy(img), g, mode="nearest", padding_mode="zeros", align_corners=True)
    idx = (out.numpy().reshape(ho, taps, wo).astype(np.int64) - 1).astype(np.int32)
    return grid, (lat, lon), idx


def compare_simd():
    for (h, w, k, s) in NEAREST_SIZES:
        _, _, idx = nearest_indices(h, w, k, s)
        name = f"{h}x{w}_k{k}_s{s}"
        saved = np.load(os.path.join(OUT, f"nearest_{name}.npy"))
        print(f"default-dispatch numpy vs golden {name}: {int((idx != saved).sum())} of {idx.size} indices differ")


def main():
    torch.set_num_threads(1)
    if "--compare-simd" in sys.argv:
        compare_simd()
        return
    os.makedirs(OUT, exist_ok=True)
    for (h, w, k, s) in NEAREST_SIZES:
        grid, (lat, lon), idx = nearest_indices(h, w, k, s)
        ho, taps, wo, _ = grid.shape
        name = f"{h}x{w}_k{k}_s{s}"
        np.save(os.path.join(OUT, f"nearest_{name}.npy"), idx)
        if ho * taps * wo <= GRID_MAX_SAMPLES:
            np.save(os.path.join(OUT, f"grid_{name}.npy"), grid)
        print(f"nearest {name}: {ho}x{taps}x{wo}, outside {int((idx < 0).sum())}, "
              f"numpy-vs-libm f64 lat/lon differences {libm_mismatch(h, w, k, s, lat, lon)}")
    rng = np.random.default_rng(20240611)
    for (h, w, k, s) in BILINEAR_SIZES:
        grid, _ = reference_grid(h, w, k, s)
        ho, taps, wo, _ = grid.shape
        img = rng.standard_normal((2, h, w)).astype(np.float32)
        g = torch.from_numpy(np.ascontiguousarray(grid.reshape(1, ho * taps, wo, 2)))
        out = F.grid_sample(torch.from_numpy(img).unsqueeze(0), g, mode="bilinear", padding_mode="zeros",
                            align_corners=False)
        name = f"{h}x{w}_k{k}_s{s}"
        np.save(os.path.join(OUT, f"bilinear_{name}_img.npy"), img)
        np.save(os.path.join(OUT, f"bilinear_{name}.npy"), out.numpy().reshape(2, ho, taps, wo))
        if ho * taps * wo <= GRID_MAX_SAMPLES:
            np.save(os.path.join(OUT, f"grid_{name}.npy"), grid)
        print(f"bilinear {name}: {ho}x{taps}x{wo}")
    total = sum(os.path.getsize(os.path.join(OUT, f)) for f in os.listdir(OUT))
    print(f"total {total} bytes in {OUT}")


if __name__ == "__main__":
    main()
