"""The paper-scale DreamerBench: 256x256 images, 400-frame episodes, batched on one GPU."""

CONFIG = {
    "sim_preset": "paper",
    "episodes_per_scenario": 256,
    "episodes_per_archive": 64,
    # 64 envs x 400 frames x three 256x256x3 images ~ 15 GB of host memory per call.
    "batch_size": 64,
    "seed": 0,
    "compression": "deflate",
    "compress_level": 1,
    "validate": True,
    "sim": {},
}
