"""Streamed knife data vs the file path, side by side on one device: generator images/s and training images/s.

    python benchmarks/knife_stream.py --device cuda --out runs/bench_knife_stream.json
    python benchmarks/knife_stream.py --device cpu --quick

Rows (one process, the same card, the recipe's model and preprocessing):

- ``generator``: ``knife_net.stream_throughput`` — physics + geometry/scene randomization + render + sensor model,
  without and with the network preprocessing (``DevicePreprocess``), synchronized, after a warm-up; per-stage ms.
- ``file_generator``: the file path's data rate — ``write_stream_dataset`` (the same renders, copied to the host and
  written as PNG) images/s including writing.
- ``training``: images/s of the training loop for the same number of steps, fed from a dataset on disk loaded onto
  the device (``train(train_ds, …)``, the file path: per-step gather + normalization) and from the stream
  (``train(stream=…)``: every batch freshly rendered). ``end_to_end`` adds what each path needs before its first
  step (writing + loading the set; nothing for the stream).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

import knife_net as kn
from cfw_learn import atomic_write_json, resolve_device


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="auto")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--steps", type=int, default=300, help="training steps of each path")
    p.add_argument("--file-frames", type=int, default=8192, help="frames of the file path's set")
    a = p.parse_args(argv)
    dev = resolve_device(a.device)
    torch.set_num_threads(1 if not dev.is_cuda else torch.get_num_threads())
    cuda = dev.is_cuda
    B = 4096 if cuda else 16
    steps, n_file = (a.steps, a.file_frames) if not a.quick else (4, 64)
    recipe = kn.StreamRecipe()
    pp = recipe.preprocess if not a.quick else kn.PreprocessParams(input_size=64, blur_sigma_px=1.0)
    bs = recipe.train.batch_size if not a.quick else 16
    name = torch.cuda.get_device_name(dev.torch) if cuda else "cpu"
    res: dict = {"device": name, "batch_worlds": B, "batch_size": bs, "steps": steps}
    res["generator"] = kn.stream_throughput(dev, batch=B, frames_per_state=2, batches=2 if a.quick else 6,
                                            preprocess=False)  # fmt: skip
    res["generator_preprocessed"] = kn.stream_throughput(dev, batch=B, frames_per_state=2,
                                                         batches=2 if a.quick else 6, preprocess=True)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        w = kn.write_stream_dataset(Path(tmp) / "ds", "train", n_states=n_file // 2, frames_per_state=2, seed=99,
                                    split="train", device=dev, batch=min(B, n_file // 2))  # fmt: skip
        t_write = time.perf_counter() - t0
        res["file_generator"] = {"images_per_s_incl_writing": w["images_per_s_incl_writing"], "images": w["images"]}
        ds = kn.load_dataset(Path(tmp) / "ds", preprocess=pp)
        tcfg = dataclasses.replace(recipe.train, epochs=1, steps_per_epoch=steps, batch_size=bs, device=str(dev),
                                   time_budget_s=0.0, eval_every=1)  # fmt: skip
        t0 = time.perf_counter()
        rf = kn.train(tcfg, ds, None, Path(tmp) / "file", progress=False)
        t_file = time.perf_counter() - t0
        st = kn.KnifeStream("train", batch=B, frames_per_state=2, device=dev, seed=1, preprocess=pp)
        st.next()  # warm-up (kernels, graph capture), as the file path's loading is outside its step rate
        t0 = time.perf_counter()
        rs = kn.train(tcfg, None, None, Path(tmp) / "stream", progress=False, stream=st)
        t_stream = time.perf_counter() - t0
    imgs = steps * bs
    res["training"] = {
        "file_images_per_s": rf["train_images_per_s"],
        "stream_images_per_s": rs["train_images_per_s"],
        "stream_over_file": rs["train_images_per_s"] / rf["train_images_per_s"],
        "stream_generation_s": rs["stream_generation_s"],
        "end_to_end_file_images_per_s": imgs / (t_write + t_file),
        "end_to_end_stream_images_per_s": imgs / t_stream,
    }
    res["goals"] = {"generator_images_per_s": 200_000, "stream_over_file": 1.0}
    print(json.dumps(res, indent=2))
    if a.out:
        atomic_write_json(a.out, res)
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
