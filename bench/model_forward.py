"""Time and peak memory of one MVSFormer forward, per variant, size, number of source views and precision.

Every configuration runs in a fresh subprocess (``--one-process``: a variant's rows in one), so
each peak (``VmHWM`` from /proc/self/status: the process's resident-set high-water mark, baseline
included) is independent of the others. ``forward MB`` is the peak above what the process held
just before the measured forwards (CUDA: the allocator's peak), and ``predicted MB`` the memory
planner's prediction of it (``mvsrecon/depth/memory.py``). Weights are random (timing does not
depend on them); the scene is a synthetic ring of cameras around the reference. Sizes are HxW.

    python bench/model_forward.py                                   # both variants, 512x640, 4/10/20 sources
    python bench/model_forward.py --variants mvsformer-p --sources 4 20 --policies hybrid cache
    python bench/model_forward.py --sizes 1152x1536 --device cuda --precisions fp32 bf16 fp16 --one-process
    python bench/model_forward.py --fit-memory 24 --sources 10 --fit-verify   # largest size under 24 GiB
    python bench/model_forward.py --device cuda --fit-memory free --fit-verify  # ... in the GPU's free memory

``--policies`` picks how source features are kept between cascade stages (see
``mvsrecon/model/sources.py``); ``official-call`` runs our network through the official call
signature (all views in one tensor, every source's features cached); ``official-code`` runs the
official implementation itself from ``--official-ref`` (its optional imports timm, torchvision,
omegaconf and, when it is not installed, yaml are replaced by stand-ins), the baseline to compare
against on the same machine. ``--precisions bf16 fp16`` run under autocast.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_model as _cpu_model  # noqa: E402
from _common import emit, status_mb  # noqa: E402


def _scene(num_sources: int, height: int, width: int):
    """Reference at the origin and sources on a ring 0.1 away, looking at depth ~1.6 (proj at image res)."""
    import numpy as np  # noqa: PLC0415
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float32)
    poses = [np.eye(4, dtype=np.float32)]
    for i in range(num_sources):
        a = 2 * math.pi * i / max(1, num_sources)
        c = np.array([0.1 * math.cos(a), 0.1 * math.sin(a), 0.0])
        yaw, pitch = -c[0] / 1.6, c[1] / 1.6
        Ry = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]])
        Rx = np.array([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]])
        R = Rx @ Ry
        T = np.eye(4, dtype=np.float32)
        T[:3, :3], T[:3, 3] = R, -R @ c
        poses.append(T)
    return K, poses


_TIMM_SHIM = {  # stand-ins for the official code's optional imports (only these names are used)
    "timm/__init__.py": "",
    "timm/models/__init__.py": "",
    "timm/models/layers.py": (
        "import collections.abc, torch, torch.nn as nn\nfrom itertools import repeat\n"
        "def to_2tuple(x):\n    return x if isinstance(x, collections.abc.Iterable) else tuple(repeat(x, 2))\n"
        "class DropPath(nn.Module):\n    def __init__(self, p=None):\n        super().__init__()\n"
        "    def forward(self, x):\n        return x\n"
        "def trunc_normal_(t, mean=0., std=1., a=-2., b=2.):\n    with torch.no_grad():\n"
        "        return t.normal_(mean, std).clamp_(a, b)\n"),
    "timm/models/vision_transformer.py": (
        "import torch.nn as nn\n"
        "class Mlp(nn.Module):\n    def __init__(self, d, h, act_layer=nn.GELU, drop=0.):\n        super().__init__()\n"
        "        self.fc1, self.act, self.fc2, self.drop = nn.Linear(d, h), act_layer(), nn.Linear(h, d), nn.Dropout(drop)\n"
        "    def forward(self, x):\n        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))\n"
        "class Block(nn.Module):\n"
        "    def __init__(self, dim, num_heads, mlp_ratio=4., qkv_bias=False, qk_scale=None, drop=0., attn_drop=0.,\n"
        "                 drop_path=0., act_layer=nn.GELU, norm_layer=nn.LayerNorm):\n"
        "        super().__init__()\n        self.norm1, self.attn, self.drop_path = norm_layer(dim), nn.Identity(), nn.Identity()\n"
        "        self.norm2, self.mlp = norm_layer(dim), Mlp(dim, int(dim * mlp_ratio), act_layer, drop)\n"),
    "torchvision/__init__.py": "",
    "torchvision/utils.py": "",
    "omegaconf.py": "OmegaConf = None\n",
}
_YAML_SHIM = {"yaml.py": ""}  # imported by the official utils, never called by the network


def _official_model(variant: str, ref_dir: str):
    """The official network from a checkout of github.com/ewrfcas/MVSFormer (import shims in a temp dir)."""
    import importlib  # noqa: PLC0415
    import importlib.util  # noqa: PLC0415
    import tempfile  # noqa: PLC0415
    shim = tempfile.mkdtemp(prefix="mvsformer_shim_")
    shims = {**_TIMM_SHIM, **(_YAML_SHIM if importlib.util.find_spec("yaml") is None else {})}
    for rel, text in shims.items():
        path = os.path.join(shim, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            f.write(text)
    sys.path[:0] = [shim, ref_dir]
    mm = importlib.import_module("models.mvsformer_model")
    from mvsrecon.model import get_variant  # noqa: PLC0415
    cfg = get_variant(variant)
    vit = ({"twin": True, "vit_arch": "alt_gvt_small", "vit_ch": [64, 128, 256, 512]} if cfg.vit == "twins" else
           {"twin": False, "vit_arch": "vit_small", "vit_ch": 384})
    args = {"fix": cfg.freeze_vit, "depth_type": "ce", "fusion_type": "cnn", "inverse_depth": True, "base_ch": 8,
            "ndepths": [32, 16, 8, 4], "feat_chs": [8, 16, 32, 64], "depth_interals_ratio": [4.0, 2.67, 1.5, 1.0],
            "multi_scale": False, "vit_args": dict(vit, rescale=0.5, do_vit=True, patch_size=16, qk_scale="default",
                                                   vit_path=os.path.join(shim, "none"), out_ch=64, att_fusion=True,
                                                   nhead=6)}
    return (mm.TwinMVSNet if cfg.vit == "twins" else mm.DINOMVSNet)(args).eval()


def _reset_peak() -> bool:
    """Reset this process's VmHWM to its current resident size (Linux >= 4.0); False where refused."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def child(args) -> None:
    """Run ``--configs`` (a JSON list of [variant, H, W, sources, policy, precision]) one after the
    other in this process; one ``RESULT`` line each.

    A model is built once per (variant, policy) and primed with one forward at 64x64 with one
    source, so that library code and one-time buffers (oneDNN, cuDNN and cuBLAS handles) are in
    place before the measured forwards; ``forward_mb`` is the peak above what the process held
    before them (VmHWM reset through /proc/self/clear_refs on the CPU, the allocator's peak on
    CUDA): what the memory planner predicts. With several configs in one process, ``peak_mb``
    (VmHWM) covers every config so far; the CUDA peaks are reset for each.
    """
    import torch  # noqa: PLC0415

    from mvsrecon.depth.memory import free_memory  # noqa: PLC0415

    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    if dev.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    free_mb = free_memory(dev) / 2 ** 20  # before any model: what --fit-memory free means
    models: dict = {}
    for variant, H, W, S, policy, precision in json.loads(args.configs):
        try:
            res = _measure(args, dev, models, variant, H, W, S, policy, precision)
        except Exception as e:  # noqa: BLE001 - one row's failure (e.g. out of memory) is that row's result
            res = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"}
        emit(dict(variant=variant, H=H, W=W, sources=S, policy=policy, precision=precision, free_mb=free_mb, **res))
        if dev.type == "cuda":
            torch.cuda.empty_cache()


def _measure(args, dev, models: dict, variant: str, H: int, W: int, S: int, policy: str, precision: str) -> dict:
    import torch  # noqa: PLC0415

    from mvsrecon.depth.memory import predict_peak  # noqa: PLC0415
    from mvsrecon.model import build_mvsformer, make_proj  # noqa: PLC0415

    amp_dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]
    gen = torch.Generator().manual_seed(1)

    def inputs(h: int, w: int, n: int):
        K, poses = _scene(n, h, w)
        # on the device, where the estimator puts a view's images
        images = [torch.randn(1, 3, h, w, generator=gen).to(dev) for _ in range(2)]
        return images, [make_proj(K, T, device=dev) for T in poses]

    class LazySources:
        """Sources made on access (a shifted copy of one image), none held between accesses."""

        def __init__(self, images, projs):
            self.images, self.projs = images, projs

        def __len__(self):
            return len(self.projs) - 1

        def __getitem__(self, i):
            return self.images[1].roll(i * 7, dims=-1), self.projs[i + 1]

    def forward(images, projs):
        n = len(projs) - 1
        with torch.inference_mode():
            if policy in ("official-call", "official-code"):
                sources = [images[1].roll(i * 7, dims=-1) for i in range(n)]
                imgs = torch.stack([images[0]] + sources, dim=1)  # 1,V,3,H,W
                proj = {}
                for s in range(1, 5):
                    p = torch.cat(projs, dim=0).unsqueeze(0).clone()  # 1,V,2,4,4
                    p[:, :, 1, :2, :] *= 2.0 ** (s - 4)
                    proj[f"stage{s}"] = p
                dv = torch.linspace(1.0, 2.2, 192, device=dev).unsqueeze(0)
                if policy == "official-code":
                    with torch.autocast(dev.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
                        out = model(imgs, proj, dv, tmp=[5.0, 5.0, 5.0, 1.0])
                else:
                    out = model(imgs, proj, dv, tmp=[5.0, 5.0, 5.0, 1.0], autocast_dtype=amp_dtype)
            else:
                out = model.infer(images[0], projs[0], LazySources(images, projs), 1.0, 2.2,
                                  source_features=policy, autocast_dtype=amp_dtype)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            return out

    key = (variant, policy == "official-code")
    if key not in models:
        torch.manual_seed(0)
        models[key] = (_official_model(variant, args.official_ref) if policy == "official-code"
                       else build_mvsformer(variant)).to(dev)
        model = models[key]
        forward(*inputs(64, 64, 1))  # the prime (its outputs are dropped at once)
    model = models[key]
    images, projs = inputs(H, W, S)
    base_mb = status_mb("VmHWM")
    hwm_reset = _reset_peak()
    rss0 = status_mb("VmRSS")
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats(dev)
        alloc0, reserved0 = torch.cuda.memory_allocated(dev), torch.cuda.memory_reserved(dev)
    times, cpu = [], []
    for r in range(args.warmup + args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = forward(images, projs)
        if r >= args.warmup:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        del out
    res = dict(threads=args.threads, device=args.device, device_name=_device_name(args.device),
               seconds=min(times), seconds_all=times, cpu_seconds=min(cpu), peak_mb=status_mb("VmHWM"),
               baseline_mb=base_mb)
    if dev.type == "cuda":
        res["cuda_peak_mb"] = torch.cuda.max_memory_allocated(dev) / 2 ** 20
        res["forward_mb"] = (torch.cuda.max_memory_allocated(dev) - alloc0) / 2 ** 20
        res["cuda_reserved_mb"] = torch.cuda.max_memory_reserved(dev) / 2 ** 20
        res["reserved_growth_mb"] = (torch.cuda.max_memory_reserved(dev) - reserved0) / 2 ** 20
    elif hwm_reset:
        res["forward_mb"] = status_mb("VmHWM") - rss0
    if policy in ("recompute", "cache"):
        res["predicted_mb"] = predict_peak(variant, H, W, S, policy, dev.type) / 2 ** 20
    return res


def _device_name(device: str) -> str:
    import torch  # noqa: PLC0415
    if device.startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    return _cpu_model()


def run_configs(args, configs: list[tuple]) -> Iterator[dict]:
    """Run ``configs`` ([variant, H, W, sources, policy, precision] each) in one child process,
    yielding each row as it finishes (a row the child did not reach carries its last error line)."""
    cmd = [sys.executable, os.path.abspath(__file__), "--child", "--configs", json.dumps(configs),
           "--threads", str(args.threads), "--device", args.device, "--repeats", str(args.repeats),
           "--warmup", str(args.warmup), "--official-ref", args.official_ref]
    env = {**os.environ, **({"OMP_WAIT_POLICY": args.omp_wait_policy} if args.omp_wait_policy else {})}
    with tempfile.TemporaryFile("w+") as err:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env)
        done = 0
        for line in p.stdout:
            if line.startswith("RESULT "):
                done += 1
                yield json.loads(line[7:])
        p.wait()
        err.seek(0)
        last = (err.read().strip().splitlines() or [f"exit code {p.returncode}"])[-1]
    keys = ("variant", "H", "W", "sources", "policy", "precision")
    for cfg in configs[done:]:
        yield {**dict(zip(keys, cfg)), "error": last}


def run_config(args, variant, H, W, S, policy, precision="fp32") -> dict:
    """One configuration in its own process (its VmHWM is its own)."""
    return list(run_configs(args, [(variant, H, W, S, policy, precision)]))[0]


def _row(r: dict) -> str:
    head = f"| {r['variant']} | {r['H']}x{r['W']} | {r['sources']} | {r['policy']} | {r['precision']} |"
    if "error" in r:
        return head + f" error: {r['error']} | | | | | |"
    extra = f" (GPU {r['cuda_peak_mb']:.0f})" if "cuda_peak_mb" in r else ""
    fwd = f"{r['forward_mb']:.0f}" if "forward_mb" in r else ""
    pred = f"{r['predicted_mb']:.0f}" if "predicted_mb" in r else ""
    return (head + f" {r['seconds']:.3f} | {r['cpu_seconds']:.2f} | {r['peak_mb']:.0f}{extra} | "
            f"{r['baseline_mb']:.0f} | {fwd} | {pred} | {r['device_name']} |")


def machine_line(args) -> str:
    import torch  # noqa: PLC0415
    dev = args.device
    if dev.startswith("cuda") and torch.cuda.is_available():
        dev += f" ({torch.cuda.get_device_name(torch.device(dev))})"
    return (f"machine: {_cpu_model()}, {os.cpu_count()} cores visible, {args.threads} torch threads, "
            f"torch {torch.__version__}, python {platform.python_version()}, device {dev}, "
            f"OMP_WAIT_POLICY={args.omp_wait_policy or os.environ.get('OMP_WAIT_POLICY', '(unset)')}, "
            f"warmup {args.warmup}, repeats {args.repeats}")


def _metric(r: dict) -> float:
    """The memory a run needed from its device: the allocator's reserved peak on CUDA, VmHWM on the CPU."""
    return r["cuda_reserved_mb"] if "cuda_reserved_mb" in r else r["peak_mb"]


def fit_memory(args, variant: str, policy: str, S: int, precision: str) -> None:
    """Largest 4:5 size (multiples of 64) whose peak stays under ``--fit-memory`` (GiB, or ``free``:
    the device's free memory when the first run started).

    Peak memory is affine in the pixel count at a fixed number of views (every buffer is
    per-pixel or bounded: attention and correlation run in chunks), so two measured sizes
    give the line. With ``--fit-verify`` the predicted size is then run (stepping down until
    it fits); that needs a machine with that much memory and, on CPU, a long time.
    """
    pts = [run_config(args, variant, h, w, S, policy, precision) for h, w in args.fit_sizes]
    for r in pts:
        print(_row(r), flush=True)
    if any("error" in r for r in pts):
        return
    budget = pts[0]["free_mb"] if args.fit_memory == "free" else float(args.fit_memory) * 1024.0
    (p0, m0), (p1, m1) = [(r["H"] * r["W"], _metric(r)) for r in pts]
    slope = (m1 - m0) / (p1 - p0)
    k = int(math.sqrt((p0 + (budget - m0) / slope) / (64 * 80)))  # H = 64k, W = 80k
    print(f"fit: peak ~ {m0 - slope * p0:.0f} MB + {slope * 2 ** 20:.0f} B/pixel -> predicted largest 4:5 size "
          f"under {budget:.0f} MB: {64 * k}x{80 * k} ({m0 + slope * (5120 * k * k - p0):.0f} MB)", flush=True)
    while args.fit_verify and k > 0:
        h, w = 64 * k, 80 * k
        r = run_config(args, variant, h, w, S, policy, precision)
        print(_row(r) + f"  fit {m0 + slope * (h * w - p0):.0f} MB", flush=True)
        if "error" not in r and _metric(r) <= budget:
            print(f"largest 4:5 size under {budget:.0f} MB for {variant} ({S} sources, {policy}, {precision}): "
                  f"{h}x{w} on {r['device_name']}", flush=True)
            return
        k -= 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", nargs="+", default=["mvsformer", "mvsformer-p"], help="network variants")
    ap.add_argument("--sizes", nargs="+", default=["512x640"], help="HxW, e.g. 512x640 1200x1600")
    ap.add_argument("--sources", nargs="+", type=int, default=[4, 10, 20], help="numbers of source views")
    ap.add_argument("--policies", nargs="+", default=["recompute"],
                    help="source-feature policies: recompute, hybrid, cache, official-call, official-code")
    ap.add_argument("--precisions", nargs="+", default=["fp32"], choices=["fp32", "bf16", "fp16"],
                    help="arithmetic of the runs (bf16 / fp16: autocast)")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads in each run")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (TF32 is switched off)")
    ap.add_argument("--repeats", type=int, default=1, help="timed forwards per run (the fastest is shown)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed forwards first (oneDNN primitive creation)")
    ap.add_argument("--fit-memory", default=None, metavar="GIB",
                    help="find the largest 4:5 size whose peak fits in GIB, or in the device's free memory with "
                         "'free' (uses the first --sources, --policies and --precisions)")
    ap.add_argument("--fit-sizes", nargs=2, default=["512x640", "768x960"], metavar="HxW",
                    help="the two sizes --fit-memory measures")
    ap.add_argument("--fit-verify", action="store_true", help="with --fit-memory: also run the predicted size")
    ap.add_argument("--one-process", action="store_true",
                    help="run a variant's rows in one process (saves the start-ups on a GPU: CUDA peaks are reset "
                         "per row, VmHWM is not)")
    ap.add_argument("--omp-wait-policy", default="PASSIVE",
                    help="OMP_WAIT_POLICY of the runs: PASSIVE keeps a shared machine's numbers stable, ACTIVE "
                         "spins (a little faster on an idle machine); '' leaves the environment as it is")
    ap.add_argument("--official-ref", default="/work/ref/MVSFormer",
                    help="checkout of the official code, for --policies official-code (the baseline)")
    # child-only
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--configs", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    args.fit_sizes = [tuple(int(x) for x in size.lower().split("x")) for size in args.fit_sizes]
    args.sizes = [tuple(int(x) for x in size.lower().split("x")) for size in args.sizes]
    print(machine_line(args))
    print("peak = VmHWM of a fresh process per row (baseline: after building the model and one 64x64 forward); "
          "forward = the peak above what the process held before the measured forwards (CPU: VmHWM reset, "
          "CUDA: allocator peak); predicted = the memory planner's prediction of forward; "
          f"load average at start: {os.getloadavg()[0]:.1f}")
    print("| variant | size | sources | policy | precision | s / forward | CPU s | peak MB | baseline MB | "
          "forward MB | predicted MB | device |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    if args.fit_memory:
        for v in args.variants:
            fit_memory(args, v, args.policies[0], args.sources[0], args.precisions[0])
        return
    for v in args.variants:
        configs = [(v, H, W, S, policy, precision) for H, W in args.sizes for policy in args.policies
                   for precision in args.precisions for S in args.sources]
        if args.one_process:
            for r in run_configs(args, configs):
                print(_row(r), flush=True)
        else:
            for cfg in configs:
                print(_row(run_config(args, *cfg)), flush=True)


if __name__ == "__main__":
    main()
