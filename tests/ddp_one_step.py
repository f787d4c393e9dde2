"""One optimizer step of ``knife_net.train`` on a toy set, for tests/test_knife_ddp.py (run alone or under torchrun).

``python tests/ddp_one_step.py DATA OUT DTYPE SYNC_BN``: DTYPE ``float32`` or ``float64`` (torch's default dtype, so
the model trains in it), SYNC_BN ``1`` or ``0``. Writes OUT/last.pt on rank 0.
"""

import sys

import torch

from knife_net import ModelConfig, TrainConfig, load_dataset, train

if __name__ == "__main__":
    data, out, dtype, sync = sys.argv[1:5]
    torch.set_num_threads(1)
    torch.set_default_dtype(getattr(torch, dtype))
    cfg = TrainConfig(epochs=1, batch_size=8, steps_per_epoch=1, lr=1e-3, warmup_epochs=0.0, device="cpu",
                      num_workers=1, seed=3, cache_frozen_gb=0.0, sync_bn=sync == "1",
                      model=ModelConfig(width_mult=0.35, head=(32, 16), trainable="all"))  # fmt: skip
    train(cfg, load_dataset(data, "train"), None, out, progress=False)
