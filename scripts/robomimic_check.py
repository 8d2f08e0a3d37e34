#!/usr/bin/env python3
"""Loads a demo file written by `fpv collect` with robomimic's own `SequenceDataset` and checks
every sample against what our reader saw (the JSON of `examples/demo_json.rs`).

Run by `make test-robomimic` (scripts/robomimic_check.sh), inside `.venv-robomimic/` with
robomimic 0.3.0 from PyPI. Checks, each failing with a message naming the key and the step:
* `SequenceDataset` at its default settings (load_next_obs=True, seq_length=1, frame_stack=1, no
  cache) loads the file; one epoch through a torch DataLoader (in the torch-free mode, the same
  batches of 16 stacked by `collate` below) gives, for every step of every demo,
  obs / next_obs / actions / rewards / dones equal to ours (next_obs = obs of the next step, the
  last step repeated);
* `filter_by_attribute="train"` and `"valid"` give exactly the demos of our mask/train and
  mask/valid, which split the file;
* robomimic's recommended `hdf5_cache_mode="all"` and the issue's `seq_length=10` load too;
* `data.attrs["env_args"]` has env_name, env_kwargs and a type `EnvUtils.get_env_type` accepts.

Torch-free mode: when `torch` is the stand-in of scripts/robomimic_stub (its module says why),
robomimic's loader runs unchanged and only the DataLoader is replaced by `collate`, which stacks
the samples of a batch the way torch's default collate does (dicts key by key, arrays on a new
first axis); the values compared are the same.

Usage: python scripts/robomimic_check.py FILE.hdf5 OURS.json
"""

import json
import sys
import zlib

import h5py
import numpy as np
import torch.utils.data

import robomimic
import robomimic.envs.env_base as EB
import robomimic.utils.env_utils as EnvUtils
from robomimic.utils.dataset import SequenceDataset

DATASET_KEYS = ("actions", "rewards", "dones")
TORCH_FREE = getattr(torch, "FPV_STUB", False)


def as_np(x):
    return x.numpy() if hasattr(x, "numpy") else np.asarray(x)


def collate(samples):
    if isinstance(samples[0], dict):
        return {k: collate([s[k] for s in samples]) for k in samples[0]}
    return np.stack([np.asarray(s) for s in samples])


def batches(ds, batch_size):
    """One epoch in order, in batches: torch's DataLoader, or `collate` in the torch-free mode."""
    if not TORCH_FREE:
        yield from torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=0)
        return
    for start in range(0, len(ds), batch_size):
        yield collate([ds[i] for i in range(start, min(start + batch_size, len(ds)))])


def fail(msg):
    print("robomimic_check: FAIL: " + msg)
    sys.exit(1)


def expect(cond, msg):
    if not cond:
        fail(msg)


def step_hash(arr):
    # Our dump hashes f32 as little-endian bytes and u8 as is.
    a = np.asarray(arr)
    if a.dtype == np.float32:
        a = a.astype("<f4")
    return "%08x" % zlib.crc32(a.tobytes())


def check_sample(sample, prefix, demo, t, b):
    """Compares one batch row `b` of `sample[prefix]` with our demo at step t."""
    obs = sample[prefix]
    for k, rows in demo["obs"].items():
        got = as_np(obs[k][b])
        expect(got.shape[0] == 1, "%s/%s: sequence length %d, expected 1" % (prefix, k, got.shape[0]))
        want = np.asarray(rows[t], dtype=np.float32)
        expect(got[0].dtype == np.float32, "%s/%s: dtype %s, expected float32" % (prefix, k, got.dtype))
        expect(np.array_equal(got[0], want), "%s %s/%s step %d: robomimic %s, ours %s" % (demo["name"], prefix, k, t, got[0], want))
    for k, hashes in demo["hashes"].items():
        got = as_np(obs[k][b])[0]
        expect(step_hash(got) == hashes[t], "%s %s/%s step %d: bytes differ from ours (shape %s, dtype %s)"
               % (demo["name"], prefix, k, t, got.shape, got.dtype))


def one_epoch(path, obs_keys, ours, filter_key=None, **kw):
    ds = SequenceDataset(hdf5_path=path, obs_keys=obs_keys, dataset_keys=DATASET_KEYS, filter_by_attribute=filter_key, **kw)
    demos = ours["demos"]
    if filter_key is not None:
        keep = set(ours["mask"][filter_key])
        demos = [d for d in demos if d["name"] in keep]
    expect(ds.demos == [d["name"] for d in demos], "filter %r: robomimic demos %s, ours %s" % (filter_key, ds.demos, [d["name"] for d in demos]))
    n = sum(d["num_samples"] for d in demos)
    expect(len(ds) == n, "filter %r: %d samples, expected %d" % (filter_key, len(ds), n))
    index = [(d, t) for d in demos for t in range(d["num_samples"])]
    seen = 0
    for sample in batches(ds, 16):
        for b in range(sample["actions"].shape[0]):
            demo, t = index[seen]
            seen += 1
            if kw.get("seq_length", 1) != 1:
                continue  # shapes only (checked below); values at seq_length 1
            T = demo["num_samples"]
            check_sample(sample, "obs", demo, t, b)
            check_sample(sample, "next_obs", demo, min(t + 1, T - 1), b)
            for k in DATASET_KEYS:
                got = as_np(sample[k][b])
                want = np.asarray(demo[k][t], dtype=np.float32).reshape(got.shape[1:])
                expect(np.array_equal(got[0], want), "%s %s step %d: robomimic %s, ours %s" % (demo["name"], k, t, got[0], want))
    expect(seen == n, "one epoch gave %d samples, expected %d" % (seen, n))
    return ds, sample


def main():
    path, ours_path = sys.argv[1], sys.argv[2]
    with open(ours_path) as f:
        ours = json.load(f)
    expect(robomimic.__version__ == "0.3.0", "robomimic %s, expected 0.3.0" % robomimic.__version__)
    print("robomimic_check: torch %s%s" % (torch.__version__, " (torch-free mode, scripts/robomimic_stub)" if TORCH_FREE else ""))

    with h5py.File(path, "r") as f:
        env_meta = json.loads(f["data"].attrs["env_args"])
        obs_keys = sorted(f["data/demo_0/obs"].keys())
        expect(f["data/demo_0/actions"].shape[1] == 7, "actions are %s wide" % (f["data/demo_0/actions"].shape,))
    for k in ("env_name", "type", "env_kwargs"):
        expect(k in env_meta, "env_args has no %r: %s" % (k, sorted(env_meta)))
    expect(EnvUtils.get_env_type(env_meta=env_meta) == EB.EnvType.ROBOSUITE_TYPE, "env type %r" % env_meta["type"])

    # Default settings: everything SequenceDataset does unless told otherwise.
    ds, sample = one_epoch(path, obs_keys, ours)
    print("default: %d demos, %d samples, obs keys %s" % (ds.n_demos, len(ds), obs_keys))
    for k in obs_keys:
        print("  obs/%s %s %s" % (k, tuple(sample["obs"][k].shape), sample["obs"][k].dtype))

    train, _ = one_epoch(path, obs_keys, ours, filter_key="train")
    valid, _ = one_epoch(path, obs_keys, ours, filter_key="valid")
    expect(sorted(train.demos + valid.demos, key=lambda d: int(d[5:])) == [d["name"] for d in ours["demos"]],
           "mask/train %s and mask/valid %s do not split the file" % (train.demos, valid.demos))
    print("filter_by_attribute: train %d demos (%d samples), valid %d demos (%d samples)"
          % (train.n_demos, len(train), valid.n_demos, len(valid)))

    cached, _ = one_epoch(path, obs_keys, ours, hdf5_cache_mode="all")
    print("hdf5_cache_mode=all: %d samples" % len(cached))
    seq, s = one_epoch(path, obs_keys, ours, seq_length=10)
    expect(tuple(s["actions"].shape[1:]) == (10, 7), "seq_length=10: actions %s" % (tuple(s["actions"].shape),))
    print("seq_length=10: %d samples, actions %s" % (len(seq), tuple(s["actions"].shape)))
    print("robomimic_check: OK")


if __name__ == "__main__":
    main()
