"""The paper-scale DreamerBench: 256x256 images, 400-frame episodes, batched on one GPU."""

CONFIG = {
    "sim_preset": "paper",
    "episodes_per_scenario": 256,
    "episodes_per_archive": 128,
    # 128 envs x 400 frames x three 256x256x3 images ~ 30 GB of host memory per call; the
    # archives deflate ~30x (measured on the 64x64 demo renders), ~1 GB per 128 episodes.
    "batch_size": 128,
    "seed": 0,
    "compression": "deflate",
    "compress_level": 1,
    "validate": True,
    "sim": {},
}
