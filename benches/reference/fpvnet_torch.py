"""PyTorch (eager, CPU) reference of the FPV-Net that `fpvnet` builds, for speed comparisons.

The network mirrors src/model/ layer by layer (fpvnet.rs, image.rs, point.rs, nn/transformer.rs,
diffusion/edm.rs, diffusion/sampler.rs) at the sizes of a config in configs/ (`tiny`, `fpv_mlp`):

* per view a FiLM-ResNet-18 (stem 7x7/2 + max-pool, 4 stages of 2 basic blocks, BN in train
  mode for the training step, FiLM (1 + gamma) x + beta after each stage from the projected
  language token), a global token from stage 4 and 8x8-style local tokens from stage 3;
* the CLS condition head (pre-norm transformer blocks, exact GELU) over the image tokens;
* the point-patch encoder: FPS to `num_points` (when the cloud is larger), FPS centres, KNN groups
  relative to their centre, per-point Linear + LayerNorm + ReLU, max-pool, Linear, plus a
  position MLP (GELU) of the centre;
* the DiT denoiser (AdaLN-Zero, tanh-GELU MLP) over [point tokens, language, proprio, actions],
  EDM preconditioning and loss weighting, the 4-step first-order DDIM sampler on the exponential
  schedule, encoders run once per chunk.

FPS is the `fpsample` package's QuickFPS (bucket KD-tree, C++, start index 0), what the issue's
figures used, since a Python loop of tensor ops costs ~0.4 ms per pick here (`--fps loop` times
that one instead); KNN is cdist + topk. Inputs are the deterministic patterns benches/policy.rs
uses. Only timing is compared; weights are seeded but not shared with the Rust model.

Usage: python fpvnet_torch.py --config tiny --what train --batch 32 [--iters N] [--json OUT]
Prints one JSON object per measurement (median and all samples in ms).
"""

import argparse
import json
import math
import os
import statistics
import sys
import time
import tomllib

import torch
import torch.nn as nn
import torch.nn.functional as F

# ModelConfig::default() + FpvNetConfig::default() / DiffusionConfig::default() of
# src/model/config.rs (the paper's values).
MODEL_DEFAULTS = dict(
    variant="cond_on_rgb", image_tokens="local8x8", cond_vector="cls", point_encoder="mlp",
    num_points=4096, num_groups=256, group_size=32, point_channels=3, point_mlp=[64, 128, 256],
    embed_dim=128, blocks=6, heads=4, mlp_ratio=4, cameras=3, image_size=128, resnet_width=64,
    cond_layers=2, text_dim=384, proprio_dim=9, action_dim=7, horizon=10,
)
DIFFUSION = dict(sigma_data=0.5, sigma_min=0.001, sigma_max=80.0, sigma_loc=math.log(0.5), sigma_scale=0.5, steps=4)


def load_config(root, name):
    """The [model] and [fpvnet] tables of configs/<name>.toml over the defaults (one flat dict, as
    the old flat [model] was); rejects what this reference does not model."""
    path = os.path.join(root, "configs", f"{name}.toml")
    with open(path, "rb") as f:
        t = tomllib.load(f)
    m = dict(MODEL_DEFAULTS)
    m.update(t.get("model", {}))
    m.update(t.get("fpvnet", {}))
    for key, want in [("variant", "cond_on_rgb"), ("point_encoder", "mlp"), ("image_tokens", "local8x8"), ("cond_vector", "cls")]:
        if m[key] != want:
            sys.exit(f"{path}: the reference models {key} = {want!r} only, found {m[key]!r}")
    if m["point_channels"] != 3:
        sys.exit(f"{path}: the reference models point_channels = 3 only, found {m['point_channels']}")
    return m


class Film(nn.Module):
    def __init__(self, cond_dim, channels):
        super().__init__()
        self.proj = nn.Linear(cond_dim, 2 * channels)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)
        self.c = channels

    def forward(self, x, lang):
        gb = self.proj(lang)
        gamma = gb[:, : self.c, None, None]
        beta = gb[:, self.c :, None, None]
        return x * (1 + gamma) + beta


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, 0, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        h = F.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        return F.relu(h + (x if self.down is None else self.down(x)))


class FilmResNet18(nn.Module):
    def __init__(self, w, cond_dim):
        super().__init__()
        self.widths = [w, 2 * w, 4 * w, 8 * w]
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        stages, films, cin = [], [], w
        for i, cout in enumerate(self.widths):
            stride = 1 if i == 0 else 2
            stages.append(nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)))
            films.append(Film(cond_dim, cout))
            cin = cout
        self.stages = nn.ModuleList(stages)
        self.films = nn.ModuleList(films)

    def forward(self, img, lang):
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(img))), 3, 2, 1)
        stage3 = None
        for i, (blocks, film) in enumerate(zip(self.stages, self.films)):
            x = film(blocks(x), lang)
            if i == 2:
                stage3 = x
        return stage3, x


class ImageEncoder(nn.Module):
    def __init__(self, m):
        super().__init__()
        d = m["embed_dim"]
        self.lang_proj = nn.Linear(m["text_dim"], d)
        self.nets = nn.ModuleList()
        self.global_proj = nn.ModuleList()
        self.local_proj = nn.ModuleList()
        for _ in range(m["cameras"]):
            net = FilmResNet18(m["resnet_width"], d)
            self.global_proj.append(nn.Linear(net.widths[3], d))
            self.local_proj.append(nn.Linear(net.widths[2], d))
            self.nets.append(net)
        total = m["cameras"] * (1 + (m["image_size"] // 16) ** 2)
        self.pos = nn.Parameter(torch.randn(1, total, d) * 0.02)

    def forward(self, images, lang):
        lang_tok = self.lang_proj(lang)
        views = []
        for v, net in enumerate(self.nets):
            s3, s4 = net(images[:, v], lang_tok)
            g = self.global_proj[v](s4.mean(dim=(2, 3)))[:, None]
            loc = self.local_proj[v](s3.flatten(2).transpose(1, 2))
            views.append(torch.cat([g, loc], 1))
        return torch.cat(views, 1) + self.pos


class Attention(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.h = heads

    def forward(self, x):
        b, l, d = x.shape
        qkv = self.qkv(x).reshape(b, l, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4)
        o = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(o.transpose(1, 2).reshape(b, l, d))


class Mlp(nn.Module):
    def __init__(self, d, hidden, approximate):
        super().__init__()
        self.fc1 = nn.Linear(d, hidden)
        self.fc2 = nn.Linear(hidden, d)
        self.approximate = approximate

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate=self.approximate))


class TransformerBlock(nn.Module):
    def __init__(self, d, heads, ratio):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.attn = Attention(d, heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        self.mlp = Mlp(d, d * ratio, "none")

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class CondHead(nn.Module):
    def __init__(self, d, heads, ratio, layers):
        super().__init__()
        self.cls = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.blocks = nn.ModuleList([TransformerBlock(d, heads, ratio) for _ in range(layers)])

    def forward(self, tokens):
        x = torch.cat([self.cls.expand(tokens.shape[0], -1, -1), tokens], 1)
        for blk in self.blocks:
            x = blk(x)
        return x[:, 0]


class DitBlock(nn.Module):
    def __init__(self, d, heads, ratio):
        super().__init__()
        self.attn = Attention(d, heads)
        self.mlp = Mlp(d, d * ratio, "tanh")
        self.ada = nn.Linear(d, 6 * d)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)
        self.d = d

    def forward(self, x, c):
        sh1, sc1, g1, sh2, sc2, g2 = self.ada(F.silu(c))[:, None].chunk(6, dim=-1)
        h = F.layer_norm(x, (self.d,), eps=1e-6) * (1 + sc1) + sh1
        x = x + g1 * self.attn(h)
        h = F.layer_norm(x, (self.d,), eps=1e-6) * (1 + sc2) + sh2
        return x + g2 * self.mlp(h)


FPS_IMPL = "fpsample"


def fps(xyz, n):
    """Farthest point sampling [B, M, 3] -> [B, n] indices, starting at index 0 (DESIGN.md §3)."""
    if FPS_IMPL == "fpsample":
        import fpsample
        import numpy as np

        h = 5 if xyz.shape[1] <= 2048 else 7  # the package's advice for medium workloads
        rows = [fpsample.bucket_fps_kdline_sampling(p.numpy(), n, h=h, start_idx=0).astype(np.int64) for p in xyz]
        return torch.from_numpy(np.stack(rows))
    b, m, _ = xyz.shape
    idx = torch.zeros(b, n, dtype=torch.long)
    dist = torch.full((b, m), float("inf"))
    cur = torch.zeros(b, dtype=torch.long)
    ar = torch.arange(b)
    for i in range(n):
        idx[:, i] = cur
        d = ((xyz - xyz[ar, cur][:, None]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        cur = dist.argmax(-1)
    return idx


def gather(x, idx):
    return torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[-1]))


class PointEncoder(nn.Module):
    def __init__(self, m):
        super().__init__()
        d = m["embed_dim"]
        layers, cin = [], 3
        for w in m["point_mlp"]:
            layers += [nn.Linear(cin, w), nn.LayerNorm(w, eps=1e-5), nn.ReLU()]
            cin = w
        self.psi = nn.Sequential(*layers)
        self.psi_out = nn.Linear(cin, d)
        self.pos = nn.Sequential(nn.Linear(3, d), nn.GELU(), nn.Linear(d, d))
        self.m = m

    def forward(self, cloud):
        m = self.m
        with torch.no_grad():
            pts = cloud[..., :3]
            if pts.shape[1] > m["num_points"]:
                pts = gather(pts, fps(pts, m["num_points"]))
            centres = gather(pts, fps(pts, m["num_groups"]))
            knn = torch.cdist(centres, pts).topk(m["group_size"], dim=-1, largest=False).indices  # [B, G, K]
            b, g, k = knn.shape
            groups = gather(pts, knn.reshape(b, g * k)).reshape(b, g, k, 3) - centres[:, :, None]
        h = self.psi(groups).amax(dim=2)
        return self.psi_out(h) + self.pos(centres)


class FpvNet(nn.Module):
    def __init__(self, m):
        super().__init__()
        d = m["embed_dim"]
        self.m = m
        self.points = PointEncoder(m)
        self.images = ImageEncoder(m)
        self.cond_head = CondHead(d, m["heads"], m["mlp_ratio"], m["cond_layers"])
        self.lang_proj = nn.Linear(m["text_dim"], d)
        self.proprio_proj = nn.Linear(m["proprio_dim"], d)
        self.action_in = nn.Linear(m["action_dim"], d)
        self.sigma_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.context_len = m["num_groups"] + 2
        self.pos_embed = nn.Parameter(torch.randn(1, self.context_len + m["horizon"], d) * 0.02)
        self.blocks = nn.ModuleList([DitBlock(d, m["heads"], m["mlp_ratio"]) for _ in range(m["blocks"])])
        self.final_norm = nn.LayerNorm(d, eps=1e-6)
        self.action_out = nn.Linear(d, m["action_dim"])
        nn.init.zeros_(self.action_out.weight)
        nn.init.zeros_(self.action_out.bias)

    def encode(self, obs):
        points, images, lang, proprio = obs
        pt = self.points(points)
        cond = self.cond_head(self.images(images, lang))
        ctx = torch.cat([pt, self.lang_proj(lang)[:, None], self.proprio_proj(proprio)[:, None]], 1)
        return ctx, cond

    def network(self, ctx, cond, x_in, c_noise):
        d = self.m["embed_dim"]
        x = torch.cat([ctx, self.action_in(x_in)], 1) + self.pos_embed
        half = d // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        arg = c_noise[:, None] * freqs[None]
        s = torch.cat([torch.cos(arg), torch.sin(arg)], -1)
        c = self.sigma_mlp(s) + cond
        for blk in self.blocks:
            x = blk(x, c)
        a = x[:, self.context_len : self.context_len + self.m["horizon"]]
        return self.action_out(self.final_norm(a))


def precond(sigma, sd=DIFFUSION["sigma_data"]):
    r = torch.sqrt(sigma**2 + sd**2)
    return sd**2 / r**2, sigma * sd / r, 1 / r, torch.log(sigma) / 4


def sample_sigmas(b):
    """Truncated log-logistic training sigmas by inverse CDF (diffusion/edm.rs)."""
    k = DIFFUSION
    cdf = lambda s: 1 / (1 + math.exp(-(math.log(s) - k["sigma_loc"]) / k["sigma_scale"]))
    lo, hi = cdf(k["sigma_min"]), cdf(k["sigma_max"])
    u = lo + torch.rand(b) * (hi - lo)
    return torch.exp(k["sigma_loc"] + k["sigma_scale"] * torch.log(u / (1 - u))).clamp(k["sigma_min"], k["sigma_max"])


def edm_loss(model, obs, x0):
    ctx, cond = model.encode(obs)
    sigma = sample_sigmas(x0.shape[0])
    c_skip, c_out, c_in, c_noise = (t[:, None, None] for t in precond(sigma))
    x = x0 + sigma[:, None, None] * torch.randn_like(x0)
    out = model.network(ctx, cond, c_in * x, c_noise[:, 0, 0])
    return ((out - (x0 - c_skip * x) / c_out) ** 2).mean()


@torch.no_grad()
def ddim_sample(model, obs):
    """4-step first-order DDIM on the exponential schedule; the encoders run once (sampler.rs)."""
    m, k = model.m, DIFFUSION
    ctx, cond = model.encode(obs)
    b = ctx.shape[0]
    n = k["steps"]
    lo, hi = math.log(k["sigma_min"]), math.log(k["sigma_max"])
    sigmas = [math.exp(hi + (lo - hi) * i / (n - 1)) for i in range(n)] + [0.0]
    x = torch.randn(b, m["horizon"], m["action_dim"]) * k["sigma_max"]
    for s, s_next in zip(sigmas[:-1], sigmas[1:]):
        c_skip, c_out, c_in, c_noise = precond(torch.full((b,), s))
        out = model.network(ctx, cond, c_in[:, None, None] * x, c_noise)
        den = c_skip[:, None, None] * x + c_out[:, None, None] * out
        x = den if s_next == 0 else (s_next / s) * x + (1 - s_next / s) * den
    return x


def pattern(shape, scale):
    """benches/policy.rs's input: ((i * 0.618).fract() - 0.5) * scale, row-major."""
    n = math.prod(shape)
    i = torch.arange(n, dtype=torch.float64) * 0.618
    return ((i - torch.floor(i) - 0.5) * scale).float().reshape(shape)


def observation(m, b):
    s = m["image_size"]
    return (
        pattern((b, 4096, 6), 1.0),
        pattern((b, m["cameras"], 3, s, s), 2.0),
        pattern((b, m["text_dim"]), 0.1),
        pattern((b, m["proprio_dim"]), 1.0),
    ), pattern((b, m["horizon"], m["action_dim"]), 1.0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--what", choices=["train", "infer"], required=True)
    ap.add_argument("--batch", type=int, required=True)
    ap.add_argument("--iters", type=int, default=10, help="timed iterations after 2 warm-up ones")
    ap.add_argument("--fps", choices=["fpsample", "loop"], default="fpsample", help="FPS kernel (see the module doc)")
    ap.add_argument("--json", help="append the result as one JSON line to this file")
    ap.add_argument("--root", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
    args = ap.parse_args()
    if args.batch < 1 or args.iters < 1:
        sys.exit(f"--batch and --iters must be >= 1, found {args.batch} and {args.iters}")
    global FPS_IMPL
    FPS_IMPL = args.fps
    torch.manual_seed(0)
    m = load_config(args.root, args.config)
    model = FpvNet(m)
    obs, actions = observation(m, args.batch)
    if args.what == "train":
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.05)

        def step():
            opt.zero_grad(set_to_none=True)
            edm_loss(model, obs, actions).backward()
            opt.step()
    else:
        model.eval()

        def step():
            ddim_sample(model, obs)

    for _ in range(2):
        step()
    times = []
    for _ in range(args.iters):
        t0 = time.perf_counter()
        step()
        times.append((time.perf_counter() - t0) * 1e3)
    res = dict(
        config=args.config, what=args.what, batch=args.batch, median_ms=statistics.median(times),
        samples_ms=[round(t, 3) for t in times], torch=torch.__version__, threads=torch.get_num_threads(),
        params=sum(p.numel() for p in model.parameters()), fps=args.fps,
    )
    line = json.dumps(res)
    print(line, flush=True)
    if args.json:
        with open(args.json, "a") as f:
            f.write(line + "\n")


if __name__ == "__main__":
    main()
