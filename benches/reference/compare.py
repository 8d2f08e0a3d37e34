"""Prints the fpvnet / PyTorch table of `make bench-vs-torch` (standard library only).

Reads criterion's estimates for the ids of benches/policy.rs (target/criterion/**/new/) and the
JSON lines benches/reference/fpvnet_torch.py wrote, and prints a Markdown table with the ratio
ours / PyTorch (below 1: fpvnet is faster) and the issue-11 target for each row.

Usage: python3 compare.py CRITERION_DIR TORCH_JSONL
"""

import glob
import json
import os
import sys

# (label, criterion full id, torch (config, what, batch), target ratio ours / torch)
ROWS = [
    ("tiny training step, batch 32", "policy_train_step/tiny/Cpu/b32", ("tiny", "train", 32), 0.5),
    ("fpv_mlp training step, batch 8", "policy_train_step/fpv_mlp/Cpu/b8", ("fpv_mlp", "train", 8), 0.7),
    ("tiny inference, 1 obs, 4 DDIM steps", "policy_inference/tiny/Cpu/b1_4ddim", ("tiny", "infer", 1), 0.5),
    ("fpv_mlp inference, 1 obs, 4 DDIM steps", "policy_inference/fpv_mlp/Cpu/b1_4ddim", ("fpv_mlp", "infer", 1), 0.5),
]


def criterion_medians(root):
    """full id -> median seconds, from every benchmark.json / estimates.json pair under `root`."""
    out = {}
    for bj in glob.glob(os.path.join(root, "**", "new", "benchmark.json"), recursive=True):
        est = os.path.join(os.path.dirname(bj), "estimates.json")
        if not os.path.exists(est):
            continue
        with open(bj) as f:
            full_id = json.load(f)["full_id"]
        with open(est) as f:
            out[full_id] = json.load(f)["median"]["point_estimate"] * 1e-9
    return out


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: compare.py CRITERION_DIR TORCH_JSONL")
    ours = criterion_medians(sys.argv[1])
    torch = {}
    with open(sys.argv[2]) as f:
        for line in f:
            r = json.loads(line)
            torch[(r["config"], r["what"], r["batch"])] = r
    print("| what | fpvnet (ms) | PyTorch eager (ms) | ours / torch | target |")
    print("| --- | ---: | ---: | ---: | ---: |")
    missing = []
    for label, cid, tkey, target in ROWS:
        o, t = ours.get(cid), torch.get(tkey)
        if o is None or t is None:
            missing.append(cid if o is None else f"torch {tkey}")
            continue
        ratio = o * 1e3 / t["median_ms"]
        ok = "ok" if ratio <= target else "MISSED"
        print(f"| {label} | {o * 1e3:.1f} | {t['median_ms']:.1f} | {ratio:.2f} | <= {target} {ok} |")
    if torch:
        r = next(iter(torch.values()))
        print(f"\nPyTorch {r['torch']}, {r['threads']} threads, FPS via {r.get('fps', '?')}.")
    if missing:
        sys.exit(f"no measurement for: {', '.join(missing)}")


if __name__ == "__main__":
    main()
