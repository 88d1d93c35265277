#!/usr/bin/env python3
"""PyTorch eager peer of `fusionloc train`'s training step (issue 16).

An independent PyTorch implementation of the FusionLoc model family
(docs/MODEL.md, crates/model/src/*.rs), built to time one training step
(forward + loss + backward + Adam step) like for like with our Rust
trainer on the same CPU. fp32, eager mode, NCHW images in torch's default
memory format, no torch.compile, no autocast.

What it builds (same tensors and shapes as crates/model/src/):
  * image branch (atloc, concat, fusionloc): torchvision ResNet-18/34 with
    the classifier dropped (GAP output, C = 512), or our `small` backbone
    (the same BasicBlock ResNet, widths 8-16-32-64, one block per stage,
    C = 64; built here from torchvision's BasicBlock), then
    Linear(C, d_img) -> ReLU -> x + AtLoc attention(x).
  * AtLoc attention / FusionLoc MHSA: g, theta, phi = Linear(d, d/8),
    w = Linear(d/8, d); per head (dh = d / (8 N_h)) scalar tokens,
    A = softmax(phi theta^T) over keys, output A g, heads concatenated,
    no 1/sqrt(d_k) scale.
  * scan branch (pointloc, concat, fusionloc): three PointNet++ 2D set
    abstractions (Table II; for N < 1024 the centroid counts are capped at
    N/2, N/4, N/8 exactly as ModelConfig::set_num_points does; radii and
    nsample unchanged), PointLoc sigmoid attention (shared-MLP layer with BN
    + ReLU, then Linear with bias, sigmoid, multiply), group-all (absolute
    xy ++ features -> shared MLP [128, 256, d_scan] -> max over points).
    Shared MLP = Linear without bias on the channel-last rows + BatchNorm1d
    over channels (statistics over B x M x K) + ReLU, the same formulation
    as set_abstraction.rs; --mlp-layout conv uses the mathematically
    identical Conv2d 1x1 + BatchNorm2d on (B, C, M, K) of most PyTorch
    PointNet++ code instead (neither was consistently faster on the busy
    2-core VM, 2026-12-16).
  * FPS and ball query, under torch.no_grad(), as in the usual pure-torch
    PointNet++ implementation (yanx27/Pointnet_Pointnet2_pytorch):
    FPS is a Python loop over the npoint centroids, each iteration a
    vectorised distance update and argmax over the whole batch (B, N);
    it starts at point 0 (ours does too; yanx27 starts at a random point).
    Ball query computes the (B, M, N) squared distances, marks points with
    d^2 >= r^2 (ours keeps d^2 < r^2 strictly; yanx27 keeps d^2 <= r^2) as
    N, sorts each row, keeps the first nsample indices and pads missing
    slots with the first one found: the same indices as our ball_query.
    Grouping gathers with advanced indexing (gradients flow to every
    feature), relative xy (not divided by the radius) before the features;
    max over the group with torch.max (gradient to one maximal element).
  * fusion (fusionloc): concat [f_I, f_P], N_l pre-norm blocks
    x <- x + MHSA(Norm(x)) with BatchNorm1d(d) (bn) or LayerNorm(d) (ln).
  * dropout p = 0.5 on the feature before the heads, except fusionloc + bn.
  * heads: position and orientation, each Linear(d, 128) -> ReLU ->
    Linear(128, 2).
  * loss: L1 (mean over batch and coordinates) with learnable beta (0) and
    gamma (-3): |p-p^| e^-beta + beta + |q-q^| e^-gamma + gamma.
  * torch.optim.Adam(lr 1e-4, weight_decay 1e-4) over every parameter,
    beta and gamma included (running statistics are buffers, not trained).

Inputs are synthetic, built once before timing and reused every step (data
loading, decoding and preprocessing are excluded): images (B, 3, S, S)
standard normal (as after ImageNet normalisation), scans (B, N, 2) in
metres in the robot frame shaped like a 360-degree lidar sweep of a room
(ranges 1..12 m, points in angle order), targets: normalised positions and
(cos, sin). Our Rust trainer's samples/s (metrics.csv) counts every batch
of the epoch, including the first one and the loader; here the first
--warmup steps are not timed. The mean line below (samples over the total
time of the timed steps) is the one comparable with it when --warmup 0.

Thread count matters more than anything else on a loaded machine: on the
project's 2-core VM while other builds ran (load average ~3.4,
2026-12-16 18:19 UTC) the paper preset took 4.0 s per step with
--threads 1 and 9.1 s with --threads 2 (`--preset paper --steps 2
--warmup 1 --threads N --csv`), the small fusionloc-bn config 0.26-0.30 s
vs 0.58-2.9 s: with a busy second core every OpenMP parallel region waits
for a descheduled thread (a fusion block's batch norm took 73 ms instead of
microseconds). Time in a quiet window; compare at the same thread count.

Prints, per config, one line with samples/s (from the median step time)
and ms per step (median, min, max), plus the parameter count (running
statistics excluded, beta and gamma included: the same rule as
`fusionloc model summary` / spec::parameter_count). --csv prints
name,variant,params,batch,steps,ms_median,ms_min,ms_max,sps_median,sps_mean
instead.

Setup (a venv outside the repo; PyPI's torch also pulls CUDA wheels):
    python3 -m venv /tmp/peers-venv
    /tmp/peers-venv/bin/pip install torch torchvision
Run:
    /tmp/peers-venv/bin/python benches/peers/fusionloc_train.py --preset compare
    /tmp/peers-venv/bin/python benches/peers/fusionloc_train.py --preset paper --steps 3
    /tmp/peers-venv/bin/python benches/peers/fusionloc_train.py --variant atloc \
        --backbone resnet34 --image-size 256 --points 1024 --batch 8
"""
import argparse
import math
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

VARIANTS = ("atloc", "pointloc", "concat", "fusionloc", "fusionloc-bn", "fusionloc-ln")

# Table II (npoint, radius m, nsample, shared-MLP widths), meant for 1024 points.
DEFAULT_SA = [
    (256, 0.2, 32, [16, 16, 32]),
    (128, 0.4, 16, [32, 32, 64]),
    (64, 0.8, 8, [64, 64, 64]),
]
GROUP_ALL = [128, 256]
HEAD_HIDDEN = [128]
DROPOUT = 0.5
BETA0, GAMMA0 = 0.0, -3.0


def sa_configs(num_points):
    """ModelConfig::set_num_points: centroid counts capped at N/2, N/4, N/8."""
    return [(min(m, max(num_points >> (i + 1), 1)), r, k, mlp)
            for i, (m, r, k, mlp) in enumerate(DEFAULT_SA)]


# ---------------------------------------------------------------- image branch

def small_resnet():
    """Our `small` backbone: torchvision's ResNet layout (7x7/2 stem, BN,
    ReLU, 3x3/2 max pool, BasicBlocks, downsample = 1x1 conv + BN where the
    stride or width changes), widths 8-16-32-64, one block per stage, GAP.
    Returns (module, C)."""
    from torchvision.models.resnet import BasicBlock

    widths = [8, 16, 32, 64]
    layers = [nn.Conv2d(3, widths[0], 7, 2, 3, bias=False), nn.BatchNorm2d(widths[0]),
              nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1)]
    cin = widths[0]
    for i, w in enumerate(widths):
        stride = 2 if i > 0 else 1
        down = None
        if stride != 1 or cin != w:
            down = nn.Sequential(nn.Conv2d(cin, w, 1, stride, bias=False), nn.BatchNorm2d(w))
        layers.append(BasicBlock(cin, w, stride, down))
        cin = w
    layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten(1)]
    net = nn.Sequential(*layers)
    for m in net.modules():  # torchvision's init
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    return net, cin


def backbone(kind):
    if kind == "small":
        return small_resnet()
    import torchvision

    net = getattr(torchvision.models, kind)()  # random init (torchvision's)
    net.fc = nn.Identity()  # fc dropped: GAP output (B, 512)
    return net, 512


class SelfAttention(nn.Module):
    """AtLoc attention over scalar tokens, N_h heads (attention.rs)."""

    def __init__(self, d, heads=1):
        super().__init__()
        assert d % (8 * heads) == 0, f"width {d} is not a multiple of 8 * {heads}"
        inner = d // 8
        self.g = nn.Linear(d, inner)
        self.theta = nn.Linear(d, inner)
        self.phi = nn.Linear(d, inner)
        self.w = nn.Linear(inner, d)
        self.heads, self.dh = heads, inner // heads

    def forward(self, x):  # (B, d) -> (B, d), without the residual
        b, h, dh = x.shape[0], self.heads, self.dh
        g = self.g(x).view(b, h, dh, 1)
        q = self.phi(x).view(b, h, dh, 1)
        k = self.theta(x).view(b, h, 1, dh)
        a = torch.softmax(q @ k, dim=-1)  # (B, h, dh, dh), softmax over keys
        return self.w((a @ g).reshape(b, h * dh))


class ImageBranch(nn.Module):
    def __init__(self, kind, d_img):
        super().__init__()
        self.backbone, c = backbone(kind)
        self.fc = nn.Linear(c, d_img)
        self.attention = SelfAttention(d_img, 1)

    def forward(self, images):  # (B, 3, S, S) -> (B, d_img)
        x = F.relu(self.fc(self.backbone(images)))
        return x + self.attention(x)


# ----------------------------------------------------------------- scan branch

@torch.no_grad()
def farthest_point_sample(xy, npoint):
    """(B, N, 2) -> (B, npoint) indices; starts at point 0, then the point
    with the largest squared distance to the chosen set (argmax: first on
    ties)."""
    b, n, _ = xy.shape
    out = torch.zeros(b, npoint, dtype=torch.long)
    dist = torch.full((b, n), float("inf"), dtype=xy.dtype)
    far = torch.zeros(b, dtype=torch.long)
    rows = torch.arange(b)
    for i in range(npoint):
        out[:, i] = far
        c = xy[rows, far].unsqueeze(1)  # (B, 1, 2)
        d = ((xy - c) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        far = dist.argmax(-1)
    return out


@torch.no_grad()
def ball_query(xy, centres, radius, nsample):
    """First nsample points (index order) with d^2 < r^2 per centre, missing
    slots = the first one found. (B, N, 2), (B, M, 2) -> (B, M, nsample)."""
    b, n, _ = xy.shape
    m = centres.shape[1]
    d2 = ((centres.unsqueeze(2) - xy.unsqueeze(1)) ** 2).sum(-1)  # (B, M, N)
    idx = torch.arange(n).view(1, 1, n).repeat(b, m, 1)
    idx[d2 >= radius * radius] = n
    idx = idx.sort(dim=-1)[0][:, :, :nsample]
    first = idx[:, :, :1].expand(-1, -1, idx.shape[-1])
    idx = torch.where(idx == n, first, idx)
    if idx.shape[-1] < nsample:  # fewer than nsample points in the scan
        idx = torch.cat([idx, first[:, :, :1].expand(-1, -1, nsample - idx.shape[-1])], -1)
    return idx


def _reference_fps(xy, npoint):
    """Plain-loop transcription of set_abstraction.rs farthest_point_sample."""
    n = len(xy)
    dist, far, out = [math.inf] * n, 0, []
    for _ in range(npoint):
        out.append(far)
        cx, cy = xy[far]
        best = (0, -1.0)
        for j in range(n):
            d = (xy[j][0] - cx) ** 2 + (xy[j][1] - cy) ** 2
            dist[j] = min(dist[j], d)
            if dist[j] > best[1]:
                best = (j, dist[j])
        far = best[0]
    return out


def _reference_ball_query(xy, centres, radius, nsample):
    """Plain-loop transcription of set_abstraction.rs ball_query."""
    out = []
    for cx, cy in centres:
        g = [j for j, (x, y) in enumerate(xy) if (x - cx) ** 2 + (y - cy) ** 2 < radius * radius]
        g = g[:nsample]
        out.append(g + [g[0] if g else 0] * (nsample - len(g)))
    return out


def self_check():
    """FPS and ball query against the plain-loop references (float64 inputs
    so both sides see the same distances)."""
    gen = torch.Generator().manual_seed(1)
    for b, n, m, r, k in [(2, 64, 32, 0.5, 8), (3, 200, 50, 0.2, 32), (1, 10, 10, 5.0, 16)]:
        xy = (torch.rand(b, n, 2, generator=gen, dtype=torch.float64) * 4 - 2)
        xy[:, 5] = xy[:, 6]  # a duplicate point (ties)
        fps = farthest_point_sample(xy, m)
        cen = gather(xy, fps)
        bq = ball_query(xy, cen, r, k)
        for i in range(b):
            pts = xy[i].tolist()
            assert fps[i].tolist() == _reference_fps(pts, m), ("fps", b, n, m)
            assert bq[i].tolist() == _reference_ball_query(pts, cen[i].tolist(), r, k), ("bq", b, n)
    print("self-check: farthest_point_sample and ball_query equal the references")


def gather(x, idx):
    """x (B, N, C), idx (B, ...) -> (B, ..., C)."""
    b = x.shape[0]
    bidx = torch.arange(b).view(b, *([1] * (idx.dim() - 1))).expand_as(idx)
    return x[bidx, idx]


class SharedMlp(nn.Module):
    """Per layer: a 1x1 conv without bias + BN over channels (statistics over
    every other axis) + ReLU (set_abstraction.rs). layout "rows" (default,
    ours): Linear on the channel-last rows (..., C) + BatchNorm1d; "conv":
    the usual PyTorch PointNet++ form, Conv2d 1x1 + BatchNorm2d on the
    channel-first (B, C, M, K) (or (B, C, M, 1)). Same function, same
    parameter count."""

    def __init__(self, cin, widths, layout="rows"):
        super().__init__()
        self.layout = layout
        self.lin = nn.ModuleList()
        self.bn = nn.ModuleList()
        for w in widths:
            if layout == "rows":
                lin, bn = nn.Linear(cin, w, bias=False), nn.BatchNorm1d(w)
            else:
                lin, bn = nn.Conv2d(cin, w, 1, bias=False), nn.BatchNorm2d(w)
            bound = 1.0 / math.sqrt(cin)  # ours: U(-1/sqrt(in), 1/sqrt(in))
            nn.init.uniform_(lin.weight, -bound, bound)
            self.lin.append(lin)
            self.bn.append(bn)
            cin = w

    def forward(self, x):  # (..., Cin) -> (..., Cout)
        if self.layout == "rows":
            shape = x.shape[:-1]
            y = x.reshape(-1, x.shape[-1])
            for lin, bn in zip(self.lin, self.bn):
                y = F.relu(bn(lin(y)))
            return y.view(*shape, y.shape[-1])
        y = x.unsqueeze(2) if x.dim() == 3 else x  # (B, M, [1 | K], C)
        y = y.permute(0, 3, 1, 2)  # (B, C, M, K)
        for lin, bn in zip(self.lin, self.bn):
            y = F.relu(bn(lin(y)))
        y = y.permute(0, 2, 3, 1)  # (B, M, K, C') view
        return y.squeeze(2) if x.dim() == 3 else y


class SetAbstraction(nn.Module):
    def __init__(self, npoint, radius, nsample, mlp, cin, layout="rows"):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp = SharedMlp(cin + 2, mlp, layout)

    def forward(self, xy, feats):  # (B, N, 2), (B, N, C) | None
        centre = farthest_point_sample(xy, self.npoint)
        new_xy = gather(xy, centre)  # (B, M, 2)
        idx = ball_query(xy, new_xy, self.radius, self.nsample)  # (B, M, K)
        g = gather(xy, idx) - new_xy.unsqueeze(2)  # relative xy (B, M, K, 2)
        if feats is not None:
            g = torch.cat([g, gather(feats, idx)], -1)
        return new_xy, self.mlp(g).max(dim=2)[0]  # (B, M, C')


class PointAttention(nn.Module):
    """PointLoc: f * sigmoid(out(MLP(f)))."""

    def __init__(self, c, layout="rows"):
        super().__init__()
        self.mlp = SharedMlp(c, [c], layout)
        self.out = nn.Linear(c, c)

    def forward(self, f):
        return f * torch.sigmoid(self.out(self.mlp(f)))


class ScanBranch(nn.Module):
    def __init__(self, num_points, d_scan, group_all=GROUP_ALL, layout="rows"):
        super().__init__()
        self.sa = nn.ModuleList()
        c = 0
        for npoint, r, k, mlp in sa_configs(num_points):
            self.sa.append(SetAbstraction(npoint, r, k, mlp, c, layout))
            c = mlp[-1]
        self.attention = PointAttention(c, layout)
        self.group_all = SharedMlp(c + 2, list(group_all) + [d_scan], layout)

    def forward(self, xy):  # (B, N, 2) metres -> (B, d_scan)
        f = None
        for sa in self.sa:
            xy, f = sa(xy, f)
        f = self.attention(f)
        return self.group_all(torch.cat([xy, f], -1)).max(dim=1)[0]


# ------------------------------------------------------------------- the model

class FusionBlock(nn.Module):
    def __init__(self, d, heads, norm):
        super().__init__()
        self.norm = nn.BatchNorm1d(d) if norm == "bn" else nn.LayerNorm(d)
        self.attention = SelfAttention(d, heads)

    def forward(self, x):
        return x + self.attention(self.norm(x))


def branch(d, hidden):
    layers = []
    for w in hidden:
        layers += [nn.Linear(d, w), nn.ReLU()]
        d = w
    return nn.Sequential(*layers, nn.Linear(d, 2))


class PoseNet(nn.Module):
    def __init__(self, a):
        super().__init__()
        self.variant, self.norm = a.variant, a.norm
        self.image = ImageBranch(a.backbone, a.d_img) if a.variant != "pointloc" else None
        self.scan = ScanBranch(a.points, a.d_scan, a.group_all, a.mlp_layout) if a.variant != "atloc" else None
        d = {"atloc": a.d_img, "pointloc": a.d_scan}.get(a.variant, a.d_img + a.d_scan)
        n_blocks = a.layers if a.variant == "fusionloc" else 0
        self.fusion = nn.ModuleList(FusionBlock(d, a.heads, a.norm) for _ in range(n_blocks))
        self.dropout = 0.0 if (a.variant == "fusionloc" and a.norm == "bn") else DROPOUT
        self.position = branch(d, a.head_hidden)
        self.orientation = branch(d, a.head_hidden)

    def forward(self, images, points):
        f = [b(x) for b, x in ((self.image, images), (self.scan, points)) if b is not None]
        x = torch.cat(f, -1) if len(f) > 1 else f[0]
        for blk in self.fusion:
            x = blk(x)
        x = F.dropout(x, self.dropout, self.training)
        return self.position(x), self.orientation(x)


class PoseLoss(nn.Module):
    def __init__(self):
        super().__init__()
        self.beta = nn.Parameter(torch.full((1,), BETA0))
        self.gamma = nn.Parameter(torch.full((1,), GAMMA0))

    def forward(self, p, q, tp, tq):
        lp = F.l1_loss(p, tp)
        lq = F.l1_loss(q, tq)
        total = lp * torch.exp(-self.beta) + self.beta + lq * torch.exp(-self.gamma) + self.gamma
        return total.squeeze(0), lp, lq


# ----------------------------------------------------------------------- inputs

def synthetic_batch(a, gen):
    """Images (B, 3, S, S), scans (B, N, 2) metres (a room-like 360-degree
    sweep: ranges 1..12 m varying smoothly with the beam angle, points in
    angle order, as the scan preprocessing gives them), targets."""
    b, n = a.batch, a.points
    images = torch.randn(b, 3, a.image_size, a.image_size, generator=gen)
    ang = torch.linspace(-math.pi, math.pi, n + 1)[:-1].expand(b, n)
    phase = torch.rand(b, 3, 1, generator=gen) * 2 * math.pi
    k = torch.arange(1, 4).view(1, 3, 1)
    rng = 6.0 + (torch.sin(k * ang.unsqueeze(1) + phase) * 1.6).sum(1)  # 1.2..10.8
    rng = (rng + 0.05 * torch.randn(b, n, generator=gen)).clamp(1.0, 12.0)
    points = torch.stack([rng * torch.cos(ang), rng * torch.sin(ang)], -1).contiguous()
    tp = torch.randn(b, 2, generator=gen)
    th = torch.rand(b, generator=gen) * 2 * math.pi - math.pi
    tq = torch.stack([torch.cos(th), torch.sin(th)], -1)
    return images, points, tp, tq


# ----------------------------------------------------------------------- timing

def run(a, name):
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    net = PoseNet(a)
    loss_fn = PoseLoss()
    params = list(net.parameters()) + list(loss_fn.parameters())
    n_params = sum(p.numel() for p in params)
    opt = torch.optim.Adam(params, lr=a.lr, weight_decay=a.weight_decay)
    images, points, tp, tq = synthetic_batch(a, gen)
    images = images if net.image is not None else None
    points = points if net.scan is not None else None
    net.train()

    def step():
        opt.zero_grad(set_to_none=True)
        p, q = net(images, points)
        total, lp, lq = loss_fn(p, q, tp, tq)
        total.backward()
        opt.step()
        # the Rust trainer reads the three loss values back every step
        return total.item(), lp.item(), lq.item()

    for _ in range(a.warmup):
        step()
    times = []
    for _ in range(a.steps):
        t = time.perf_counter()
        total, _, _ = step()
        times.append(time.perf_counter() - t)
        if not math.isfinite(total):
            sys.exit(f"{name}: loss is {total}")
    med, lo, hi = statistics.median(times), min(times), max(times)
    sps_med = a.batch / med
    sps_mean = a.batch * len(times) / sum(times)
    if a.csv:
        print(f"{name},{a.variant}{'-' + a.norm if a.variant == 'fusionloc' else ''},"
              f"{n_params},{a.batch},{a.steps},{med * 1e3:.2f},{lo * 1e3:.2f},{hi * 1e3:.2f},"
              f"{sps_med:.3f},{sps_mean:.3f}", flush=True)
    else:
        print(f"{name:<28} {sps_med:8.2f} samples/s  {med * 1e3:9.1f} ms/step median "
              f"(min {lo * 1e3:.1f}, max {hi * 1e3:.1f}, {a.steps} steps after {a.warmup} warm-up; "
              f"mean {sps_mean:.2f} samples/s)  {n_params / 1e6:.3f} M params", flush=True)
    return n_params, med


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["paper", "compare", "r34"],
                    help="paper: ResNet-34, 256, 1024 points, d 256/256, N_h 2, N_l 6, "
                         "batch 8, fusionloc-bn; r34: atloc and fusionloc-bn at that scale "
                         "(scripts/train-throughput.sh's r34 lines); compare: the five "
                         "variants at scripts/train-throughput.sh's `small` config")
    ap.add_argument("--variant", default="fusionloc-bn", choices=VARIANTS)
    ap.add_argument("--norm", choices=["bn", "ln"], default=None,
                    help="norm of the fusion blocks (as `fusionloc train --norm`; "
                         "--variant fusionloc-bn/ln also sets it)")
    ap.add_argument("--backbone", default="resnet34", choices=["resnet34", "resnet18", "small"])
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--d-img", type=int, default=256)
    ap.add_argument("--d-scan", type=int, default=256)
    ap.add_argument("--heads", type=int, default=2)
    ap.add_argument("--layers", type=int, default=6)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=5, help="timed steps")
    ap.add_argument("--warmup", type=int, default=1, help="untimed steps first")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    widths = lambda s: [int(w) for w in s.split(",") if w]  # noqa: E731
    ap.add_argument("--group-all", type=widths, default=GROUP_ALL,
                    help="hidden widths of the group-all MLP (the CLI's default 128,256; "
                         "ModelConfig::tiny uses 64)")
    ap.add_argument("--head-hidden", type=widths, default=HEAD_HIDDEN,
                    help="hidden widths of each head (the CLI's default 128; tiny uses 32)")
    ap.add_argument("--mlp-layout", choices=["rows", "conv"], default="rows",
                    help="shared MLPs as Linear + BatchNorm1d on channel-last rows (ours) "
                         "or Conv2d 1x1 + BatchNorm2d on (B, C, M, K) (usual PointNet++ code)")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", help="label of the output line (default: from the config)")
    ap.add_argument("--csv", action="store_true", help="print CSV lines (no header)")
    ap.add_argument("--self-check", action="store_true",
                    help="check FPS and ball query against plain-loop transcriptions of "
                         "set_abstraction.rs, then exit")
    return ap.parse_args(argv)


def configs(a):
    """(name, namespace) per config the arguments ask for."""
    base = vars(a).copy()
    small = dict(backbone="small", image_size=64, points=256, d_img=128, d_scan=128,
                 heads=2, layers=2, batch=32)
    r34 = dict(backbone="resnet34", image_size=256, points=1024, d_img=256, d_scan=256,
               heads=2, layers=6, batch=8)
    if a.preset == "compare":
        todo = [(f"compare-{v}", dict(small, variant=v))
                for v in ("atloc", "pointloc", "concat", "fusionloc-ln", "fusionloc-bn")]
    elif a.preset == "paper":
        todo = [("paper-fusionloc-bn-b8", dict(r34, variant="fusionloc-bn"))]
    elif a.preset == "r34":
        todo = [("r34-atloc-b8", dict(r34, variant="atloc")),
                ("r34-fusionloc-bn-b8", dict(r34, variant="fusionloc-bn"))]
    else:
        todo = [(a.name, {})]
    out = []
    for name, over in todo:
        c = argparse.Namespace(**{**base, **over})
        if c.variant.startswith("fusionloc-"):
            c.variant, c.norm = "fusionloc", c.variant.split("-")[1]
        c.norm = c.norm or "bn"
        if name is None:
            v = c.variant + (f"-{c.norm}" if c.variant == "fusionloc" else "")
            name = f"torch-{v}-{c.backbone}-s{c.image_size}-n{c.points}-b{c.batch}"
        out.append((name, c))
    return out


def main(argv=None):
    a = parse(argv)
    torch.set_num_threads(a.threads)
    if a.self_check:
        self_check()
        return
    if not a.csv:
        print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads, "
              f"fp32 eager, synthetic inputs (data loading excluded)", flush=True)
    for name, c in configs(a):
        if not a.csv:
            sa = sa_configs(c.points) if c.variant != "atloc" else []
            print(f"# {name}: {c.variant}{'/' + c.norm if c.variant == 'fusionloc' else ''} "
                  f"{c.backbone} S={c.image_size} N={c.points} d={c.d_img}/{c.d_scan} "
                  f"N_h={c.heads} N_l={c.layers} B={c.batch} "
                  f"sa={[(m, r, k) for m, r, k, _ in sa]}", flush=True)
        run(c, name)


if __name__ == "__main__":
    main()
